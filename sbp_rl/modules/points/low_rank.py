"""Per-point features held by their coordinates in a small basis: ``coeff @ basis + mean``.

A frozen decoder maps a map's ``d``-dimensional latents to ``k``-dimensional embeddings through a
hidden layer of width ``h``; its last layer is linear, so every decoded embedding lies in an
affine subspace of dimension at most ``h`` (33 of 384 dimensions for the RL study's decoder).
Stored by their coordinates in that subspace, the embeddings of a bank of static maps take
``h / k`` of the memory, and a linear layer applied to them folds into the basis: ``W f =
(W B^T) c + W mean``, so a point network's first layer costs ``r`` instead of ``k`` per point
and output, with the same result up to float rounding. :meth:`LowRankFeatures.fit` finds the
subspace by a singular value decomposition, so nothing about the decoder is assumed: a full-rank
set keeps all ``k`` directions.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = ["LowRankFeatures"]


@dataclass(frozen=True)
class LowRankFeatures:
    """Features ``[..., M, k]`` given as ``coeff [..., M, r] @ basis [r, k] + mean [k]``.

    Attributes:
        coeff (torch.Tensor): ``[..., M, r]`` each point's coordinates in the basis.
        basis (torch.Tensor): ``[r, k]`` orthonormal rows spanning the features (about their mean).
        mean (torch.Tensor): ``[k]`` the features' mean.

    Examples:
        >>> import torch
        >>> _ = torch.manual_seed(0)
        >>> decoder = torch.nn.Sequential(torch.nn.Linear(4, 6), torch.nn.ReLU(), torch.nn.Linear(6, 32))
        >>> with torch.no_grad():
        ...     features = decoder(torch.randn(2, 50, 4))
        >>> low = LowRankFeatures.fit(features, torch.ones(2, 50, dtype=torch.bool))
        >>> low.rank, low.shape
        (6, torch.Size([2, 50, 32]))
        >>> torch.allclose(low.dense(), features, atol=1e-5)
        True
        >>> weight = torch.randn(8, 32)
        >>> torch.allclose(low.linear(weight), features @ weight.T, atol=1e-4)
        True
    """

    coeff: torch.Tensor
    basis: torch.Tensor
    mean: torch.Tensor

    @classmethod
    @torch.no_grad()
    def fit(cls, features: torch.Tensor, mask: torch.Tensor, rtol: float = 1e-6) -> LowRankFeatures:
        """The smallest basis that holds the valid rows of ``features [..., M, k]`` (``mask [..., M]``
        bool) to float precision: the singular directions above ``rtol`` times the largest, fitted
        in double precision. Padded rows get zero coefficients (they read as ``mean``)."""
        if features.shape[:-1] != mask.shape or mask.dtype != torch.bool:
            raise ValueError(
                f"LowRankFeatures.fit: mask must be bool of shape {list(features.shape[:-1])}, "
                f"got {mask.dtype} of shape {list(mask.shape)}"
            )
        rows = features[mask].double()
        if rows.numel() == 0:
            mean = torch.zeros(features.shape[-1], dtype=torch.float64, device=features.device)
            basis = torch.zeros(0, features.shape[-1], dtype=torch.float64, device=features.device)
        else:
            mean = rows.mean(0)
            _, s, vh = torch.linalg.svd(rows - mean, full_matrices=False)
            basis = vh[s > rtol * s[0]]  # all of them dropped when every row is the mean
        coeff = (features.double() - mean) @ basis.T
        coeff = coeff.masked_fill(~mask.unsqueeze(-1), 0.0)
        dtype = features.dtype
        return cls(coeff.to(dtype), basis.to(dtype), mean.to(dtype))

    @property
    def rank(self) -> int:
        """``r``, the number of basis directions."""
        return self.basis.shape[0]

    @property
    def shape(self) -> torch.Size:
        """The shape of the features held, ``[..., M, k]``."""
        return torch.Size((*self.coeff.shape[:-1], self.basis.shape[-1]))

    def __getitem__(self, index) -> LowRankFeatures:
        """The features of ``coeff[index]`` (an index over the leading dimensions)."""
        return LowRankFeatures(self.coeff[index], self.basis, self.mean)

    def dense(self) -> torch.Tensor:
        """The features themselves, ``[..., M, k]``."""
        return self.coeff @ self.basis + self.mean

    def linear(self, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        """``F.linear(self.dense(), weight, bias)`` without forming the features: ``weight`` is
        ``[out, k]``; the product goes through the ``r``-dimensional coordinates."""
        folded_bias = weight @ self.mean
        if bias is not None:
            folded_bias = folded_bias + bias
        return F.linear(self.coeff, weight @ self.basis.T, folded_bias)

    def concat_linear(self, prefix: torch.Tensor, layer: torch.nn.Linear) -> torch.Tensor:
        """``layer(cat([prefix, self.dense()], -1))`` without forming the features: the input
        layer of a point network over ``(encoding(coords), features)``, folded into the basis.

        Examples:
            >>> low = LowRankFeatures(torch.randn(2, 5, 3), torch.eye(3, 6), torch.zeros(6))
            >>> layer, enc = torch.nn.Linear(4 + 6, 8), torch.randn(2, 5, 4)
            >>> ref = layer(torch.cat([enc, low.dense()], -1))
            >>> torch.allclose(low.concat_linear(enc, layer), ref, atol=1e-6)
            True
        """
        width = prefix.shape[-1]
        w_prefix, w_feat = layer.weight.split([width, layer.in_features - width], dim=-1)
        return F.linear(prefix, w_prefix, layer.bias) + self.linear(w_feat)
