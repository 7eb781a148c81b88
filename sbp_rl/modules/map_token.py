"""The map token e_m: frozen decoder, point aggregator and attention pool over map vertices."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

from sbp_rl._keys import MAP_COORDS, MAP_LATENT, MAP_MASK, MAP_TOKEN
from sbp_rl.modules.aggregators import PointSet
from sbp_rl.modules.attention_pool import AttentionPool

__all__ = ["MapTokenEncoder", "make_map_token_module"]


class MapTokenEncoder(nn.Module):
    """Decode map vertex latents with a frozen decoder, aggregate them and pool one map token.

    ``token = pool(aggregator(coords, decoder(latent), mask))``. The decoder ``D_theta`` is
    frozen: its parameters get ``requires_grad=False``, it stays in eval mode (also after
    ``.train()``), and it runs under :func:`torch.no_grad` on detached latents, so no gradient
    reaches it or the map latents. The aggregator and the pool are trained.

    Vertex counts may differ between envs: pad to a common ``M`` and mark real vertices in
    ``mask``. Padded vertices never change the token, and an all-``False`` row gives a zero token.

    Args:
        decoder (nn.Module): any module mapping ``[..., d]`` latents to ``[..., k]`` embeddings
            (e.g. :class:`sbp_rl.modules.decoder.LatentDecoder`); frozen in place.
        aggregator (nn.Module): a point aggregator taking ``(coords, features [..., M, k], mask)``
            and returning a :class:`~sbp_rl.modules.aggregators.PointSet`
            (:class:`~sbp_rl.modules.aggregators.PointNetAggregator`,
            :class:`~sbp_rl.modules.point_transformer.PointTransformerAggregator`).
        pool (AttentionPool): pools the aggregated set into the token.

    Examples:
        >>> import torch
        >>> from sbp_rl.modules.aggregators import PointNetAggregator
        >>> enc = MapTokenEncoder(
        ...     torch.nn.Linear(4, 8), PointNetAggregator(8, out_dim=16), AttentionPool(16, out_dim=12)
        ... )
        >>> latent, coords = torch.randn(2, 30, 4), torch.randn(2, 30, 3)
        >>> mask = torch.zeros(2, 30, dtype=torch.bool)
        >>> mask[0, :20] = True
        >>> token = enc(latent, coords, mask)
        >>> token.shape, token[1].abs().sum().item()
        (torch.Size([2, 12]), 0.0)
    """

    def __init__(self, decoder: nn.Module, aggregator: nn.Module, pool: AttentionPool) -> None:
        super().__init__()
        self.decoder = decoder
        self.aggregator = aggregator
        self.pool = pool
        self.decoder.requires_grad_(False)
        self.decoder.eval()
        self.out_dim = pool.get_out_dim()

    def get_out_dim(self) -> int:
        """Size of the map token."""
        return self.out_dim

    def train(self, mode: bool = True) -> MapTokenEncoder:
        """Set train mode on the aggregator and pool; the frozen decoder stays in eval mode."""
        super().train(mode)
        self.decoder.eval()
        return self

    def aggregate(self, latent: torch.Tensor, coords: torch.Tensor, mask: torch.Tensor) -> PointSet:
        """Decode (frozen, no grad) and aggregate the vertices; returns the aggregated set."""
        if latent.shape[:-1] != coords.shape[:-1]:
            raise ValueError(
                f"MapTokenEncoder: latent [..., M, d] and coords [..., M, 3] must share leading "
                f"dimensions, got {list(latent.shape)} and {list(coords.shape)}."
            )
        with torch.no_grad():
            features = self.decoder(latent.detach())
        return self.aggregator(coords.detach(), features, mask)

    def forward(
        self, latent: torch.Tensor, coords: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """The map token ``[..., D]`` from ``latent [..., M, d]``, ``coords [..., M, 3]``, ``mask [..., M]``."""
        points = self.aggregate(latent, coords, mask)
        return self.pool(points.features, points.mask)

    @torch.no_grad()
    def attention_map(
        self, latent: torch.Tensor, coords: torch.Tensor, mask: torch.Tensor
    ) -> PointSet:
        """Where the pool looks, for pictures.

        Returns:
            PointSet: the aggregated points' ``coords [..., S, 3]``, their attention weights
            ``[..., S, num_heads]`` as ``features``, and their ``mask [..., S]``.
        """
        points = self.aggregate(latent, coords, mask)
        _, weights = self.pool(points.features, points.mask, need_weights=True)
        return PointSet(points.coords, weights.transpose(-1, -2), points.mask)


def make_map_token_module(
    encoder: MapTokenEncoder,
    *,
    in_keys: Sequence[NestedKey] = (MAP_LATENT, MAP_COORDS, MAP_MASK),
    out_key: NestedKey = MAP_TOKEN,
) -> TensorDictModule:
    """Wrap a :class:`MapTokenEncoder` as a TensorDictModule reading latent, coords and mask.

    Args:
        encoder (MapTokenEncoder): the encoder.

    Keyword Args:
        in_keys (Sequence[NestedKey]): latent, coords and mask keys, in that order. Defaults to
            ``(("map", "latent"), ("map", "coords"), ("map", "mask"))``.
        out_key (NestedKey): where the token goes. Defaults to ``"map_token"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from sbp_rl.modules.aggregators import PointNetAggregator
        >>> enc = MapTokenEncoder(torch.nn.Linear(4, 8), PointNetAggregator(8, 16), AttentionPool(16))
        >>> module = make_map_token_module(enc)
        >>> td = TensorDict(
        ...     {"map": {"latent": torch.randn(2, 30, 4), "coords": torch.randn(2, 30, 3),
        ...              "mask": torch.ones(2, 30, dtype=torch.bool)}}, batch_size=[2]
        ... )
        >>> module(td)["map_token"].shape
        torch.Size([2, 16])
    """
    if len(in_keys) != 3:
        raise ValueError(f"in_keys must be (latent, coords, mask) keys, got {in_keys}.")
    return TensorDictModule(encoder, in_keys=list(in_keys), out_keys=[out_key])
