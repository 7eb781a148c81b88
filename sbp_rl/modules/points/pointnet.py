"""Per-point aggregators over padded, masked point sets (map vertices).

An aggregator maps ``(coords [..., M, 3], features [..., M, C], mask [..., M])`` to a
:class:`PointSet` of (possibly fewer) points with new features; an
:class:`~sbp_rl.modules.points.attention_pool.AttentionPool` then pools that set into one token.
Padded points (``mask == False``) never influence any valid output: their inputs are zeroed on
entry, they are never sampled nor used as neighbours, and their outputs are zeroed.

:class:`PointNetAggregator` lives here; :class:`~sbp_rl.modules.points.point_transformer.PointTransformerAggregator`
in :mod:`sbp_rl.modules.points.point_transformer`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import nn

from sbp_rl.modules.points.encoding import SinusoidalEncoding
from sbp_rl.modules.points.low_rank import LowRankFeatures

__all__ = ["PointNetAggregator", "PointSet", "check_point_set", "zero_padding"]


class PointSet(NamedTuple):
    """A padded point set: ``coords [..., N, 3]``, ``features [..., N, C]``, ``mask [..., N]`` bool."""

    coords: torch.Tensor
    features: torch.Tensor
    mask: torch.Tensor


def check_point_set(
    coords: torch.Tensor,
    features: torch.Tensor | LowRankFeatures,
    mask: torch.Tensor,
    feature_dim: int,
    name: str = "aggregator",
) -> None:
    """Raise a ``ValueError`` naming the argument if the shapes or dtypes of a point set are wrong.

    Args:
        coords (torch.Tensor): ``[..., M, 3]`` point positions.
        features (torch.Tensor or LowRankFeatures): ``[..., M, feature_dim]`` per-point features.
        mask (torch.Tensor): ``[..., M]`` bool, ``True`` for real points.
        feature_dim (int): expected size of the last dimension of ``features``.
        name (str): who checks, for the message. Defaults to ``"aggregator"``.

    Examples:
        >>> import torch
        >>> check_point_set(torch.zeros(2, 5, 3), torch.zeros(2, 5, 8), torch.ones(2, 5, dtype=torch.bool), 8)
        >>> try:
        ...     check_point_set(torch.zeros(2, 5, 3), torch.zeros(2, 5, 4), torch.ones(2, 5, dtype=torch.bool), 8)
        ... except ValueError as err:
        ...     print(err)
        aggregator: features must have shape [..., M, 8] matching coords [2, 5, 3], got [2, 5, 4].
    """
    if coords.ndim < 2 or coords.shape[-1] != 3:
        raise ValueError(f"{name}: coords must have shape [..., M, 3], got {list(coords.shape)}.")
    if features.shape[:-1] != coords.shape[:-1] or features.shape[-1] != feature_dim:
        raise ValueError(
            f"{name}: features must have shape [..., M, {feature_dim}] matching coords "
            f"{list(coords.shape)}, got {list(features.shape)}."
        )
    if mask.dtype != torch.bool or mask.shape != coords.shape[:-1]:
        raise ValueError(
            f"{name}: mask must be a bool tensor of shape {list(coords.shape[:-1])}, "
            f"got {mask.dtype} of shape {list(mask.shape)}."
        )


def zero_padding(
    coords: torch.Tensor, features: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Zero the coordinates and features of padded points (they may hold anything, even NaN)."""
    keep = mask.unsqueeze(-1)
    zero = torch.zeros((), dtype=coords.dtype, device=coords.device)
    return torch.where(keep, coords, zero), torch.where(keep, features, zero.to(features.dtype))


class PointNetAggregator(nn.Module):
    """A shared per-point MLP over ``concat(encoding(coords), features)``, masked.

    Each point is processed independently (PointNet, Qi et al. 2017, without its global max:
    the pooling is left to :class:`~sbp_rl.modules.points.attention_pool.AttentionPool`). The output
    set has the input's points; padded points get zero features. Features may come as
    :class:`~sbp_rl.modules.points.low_rank.LowRankFeatures` (a bank of static maps' decoded vertices):
    the first layer then folds into their basis, and costs ``r`` instead of ``feature_dim`` per
    point and unit.

    Args:
        feature_dim (int): size ``C`` of the per-point input features.
        out_dim (int): size of the per-point output features. Defaults to ``128``.
        hidden_dims (Sequence[int]): widths of the hidden layers (each Linear, LayerNorm, ReLU).
            Defaults to ``(128,)``.
        encoding (SinusoidalEncoding, optional): encoding of the coordinates. Defaults to
            ``SinusoidalEncoding(3, num_frequencies=6)``.

    Keyword Args:
        device (torch.device, optional): device of the parameters. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the parameters. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> agg = PointNetAggregator(feature_dim=8, out_dim=16, hidden_dims=(32,))
        >>> coords, feats = torch.randn(2, 10, 3), torch.randn(2, 10, 8)
        >>> mask = torch.arange(10).expand(2, 10) < torch.tensor([[10], [4]])
        >>> out = agg(coords, feats, mask)
        >>> out.features.shape, bool(out.features[1, 4:].eq(0).all())
        (torch.Size([2, 10, 16]), True)
    """

    def __init__(
        self,
        feature_dim: int,
        out_dim: int = 128,
        hidden_dims: Sequence[int] = (128,),
        encoding: SinusoidalEncoding | None = None,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if feature_dim < 1 or out_dim < 1:
            raise ValueError(
                f"feature_dim and out_dim must be >= 1, got {feature_dim} and {out_dim}."
            )
        factory = {"device": device, "dtype": dtype}
        self.feature_dim = feature_dim
        self.out_dim = out_dim
        self.encoding = encoding if encoding is not None else SinusoidalEncoding(3, 6, **factory)
        layers: list[nn.Module] = []
        width = self.encoding.out_dim + feature_dim
        for hidden in hidden_dims:
            layers += [nn.Linear(width, hidden, **factory), nn.LayerNorm(hidden, **factory)]
            layers.append(nn.ReLU())
            width = hidden
        layers.append(nn.Linear(width, out_dim, **factory))
        self.mlp = nn.Sequential(*layers)

    def get_out_dim(self) -> int:
        """Size of the per-point output features."""
        return self.out_dim

    accepts_low_rank = True
    """:meth:`forward` takes :class:`~sbp_rl.modules.points.low_rank.LowRankFeatures` as they are."""

    def forward(
        self, coords: torch.Tensor, features: torch.Tensor | LowRankFeatures, mask: torch.Tensor
    ) -> PointSet:
        """Apply the shared MLP to every point.

        Args:
            coords (torch.Tensor): ``[..., M, 3]`` point positions.
            features (torch.Tensor or LowRankFeatures): ``[..., M, feature_dim]`` per-point
                features.
            mask (torch.Tensor): ``[..., M]`` bool, ``True`` for real points.

        Returns:
            PointSet: the same points with ``[..., M, out_dim]`` features (zero where masked).
        """
        check_point_set(coords, features, mask, self.feature_dim, type(self).__name__)
        if isinstance(features, LowRankFeatures):
            coords, coeff = zero_padding(coords, features.coeff, mask)
            low = LowRankFeatures(coeff, features.basis, features.mean)
            out = self.mlp[1:](low.concat_linear(self.encoding(coords), self.mlp[0]))
        else:
            coords, features = zero_padding(coords, features, mask)
            out = self.mlp(torch.cat([self.encoding(coords), features], dim=-1))
        return PointSet(coords, out.masked_fill(~mask.unsqueeze(-1), 0.0), mask)
