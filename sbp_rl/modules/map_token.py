"""The map token e_m: frozen decoder, point aggregator and attention pool over map vertices."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

from sbp_rl._keys import MAP_COORDS, MAP_LATENT, MAP_MASK, MAP_TOKEN
from sbp_rl.modules.aggregators import PointSet
from sbp_rl.modules.attention_pool import AttentionPool

__all__ = ["MapTokenEncoder", "make_map_token_encoder", "make_map_token_module"]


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
        """The map token ``[..., D]`` from ``latent [..., M, d]``, ``coords [..., M, 3]``, ``mask [..., M]``.

        Samples of a batch that hold the same map (an episode's offline prior, an online map
        between two updates) are encoded once: the token of each distinct map is computed and
        handed to all its samples, which equals encoding every sample (gradients included).
        """
        batch = latent.shape[:-2]
        if len(batch) >= 1 and latent.shape[:-1] == coords.shape[:-1] == mask.shape:
            flat = [x.reshape(-1, *x.shape[len(batch) :]) for x in (latent, coords, mask)]
            groups = _distinct_maps(*flat)
            if groups is not None:
                first, inverse = groups
                token = self._token(*(x[first] for x in flat))[inverse]
                return token.reshape(*batch, -1)
        return self._token(latent, coords, mask)

    def _token(
        self, latent: torch.Tensor, coords: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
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


def _distinct_maps(
    latent: torch.Tensor, coords: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The first sample of each distinct map ``[U]`` and each sample's map ``[B]`` (padded vertices
    do not count), or ``None`` when every map differs (or under vmap or torch.compile).

    A hash of each map's bits groups the samples; samples that share a hash are then compared
    exactly, so a collision never merges two maps (it only turns the grouping off).
    """
    b = latent.shape[0]
    if b < 2 or torch.compiler.is_compiling() or torch._C._functorch.is_batchedtensor(latent):
        return None
    keep = mask.unsqueeze(-1)
    parts = (
        torch.where(keep, latent.detach(), 0.0).flatten(1),
        torch.where(keep, coords.detach(), 0.0).flatten(1),
        mask.to(latent.dtype),
    )
    generator = torch.Generator(device=latent.device).manual_seed(0)
    fingerprint = sum(_bit_hash(x, generator) for x in parts)
    _, inverse = torch.unique(fingerprint, return_inverse=True)
    u = int(inverse.max()) + 1
    if u == b:
        return None
    order = torch.arange(b, device=latent.device)
    first = torch.full((u,), b, device=latent.device).scatter_reduce_(0, inverse, order, "amin")
    rep = first[inverse]
    dup = rep != order
    if not all(torch.equal(x[dup], x[rep[dup]]) for x in parts):
        return None
    return first, inverse


def _bit_hash(x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """``[B]`` int64 hash of the bits of each row of ``x`` ``[B, L]``: a random linear form mod
    ``2**64``, exact and independent of the summation order (equal rows, equal hashes)."""
    x = x.contiguous()
    bits = x.view({2: torch.int16, 4: torch.int32, 8: torch.int64}[x.element_size()]).long()
    weights = torch.randint(-(2**62), 2**62, (x.shape[1],), device=x.device, generator=generator)
    return (bits * weights).sum(1)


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


def make_map_token_encoder(
    decoder: nn.Module,
    token: Mapping[str, Any],
    *,
    device: torch.device | str | None = None,
) -> MapTokenEncoder:
    """A :class:`MapTokenEncoder` from a recipe's ``model.map_token`` group.

    Args:
        decoder (nn.Module): the frozen decoder ``D_theta`` (its ``out_dim`` is the point feature size).
        token (Mapping): ``dim`` (token size), ``aggregator`` (``"pointnet"`` or
            ``"point_transformer"``), ``num_heads`` (attention-pool heads), and the chosen
            aggregator's group: ``pointnet`` (``hidden_dims``, ``out_dim``) or ``point_transformer``
            (``dims``, ``num_samples``, ``num_neighbors``).

    Keyword Args:
        device (torch.device, optional): device of the new modules. Defaults to ``None``.

    Examples:
        >>> from sbp_rl.modules.decoder import LatentDecoder
        >>> token = {"dim": 8, "aggregator": "pointnet", "num_heads": 2,
        ...          "pointnet": {"hidden_dims": [16], "out_dim": 16}}
        >>> enc = make_map_token_encoder(LatentDecoder(4, 12, 16, 2), token)
        >>> enc(torch.randn(3, 20, 4), torch.randn(3, 20, 3), torch.ones(3, 20, dtype=torch.bool)).shape
        torch.Size([3, 8])
    """
    from sbp_rl.modules.aggregators import PointNetAggregator
    from sbp_rl.modules.point_transformer import PointTransformerAggregator

    k = decoder.out_dim
    if token["aggregator"] == "pointnet":
        pn = token["pointnet"]
        aggregator: nn.Module = PointNetAggregator(
            k, pn["out_dim"], list(pn["hidden_dims"]), device=device
        )
        width = pn["out_dim"]
    elif token["aggregator"] == "point_transformer":
        pt = token["point_transformer"]
        aggregator = PointTransformerAggregator(
            k, list(pt["dims"]), list(pt["num_samples"]), pt["num_neighbors"], device=device
        )
        width = pt["dims"][-1]
    else:
        raise ValueError(
            f"map_token.aggregator must be 'pointnet' or 'point_transformer', got "
            f"{token['aggregator']!r}."
        )
    pool = AttentionPool(width, token["num_heads"], out_dim=token["dim"], device=device)
    return MapTokenEncoder(decoder, aggregator, pool)
