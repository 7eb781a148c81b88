"""Queries on a fitted map: decoded vertex features, similarity to a query embedding, localisation.

A query embedding lives in the patch encoder's space: for the oracle semantic encoder it is the
:class:`~sbp_rl.modules.encoders.text.TextEncoder` embedding of a name (``"red cube"``). The map answers
at the lattice vertices of its finest level: each vertex's latent ``F_psi(z)`` is decoded with
``D_theta`` and compared with the query by cosine similarity.

Localisation (:func:`localize`) returns the **similarity-weighted centroid of the ``top_k`` most
similar vertices**, with weights ``s_i - s_(k+1)`` (each similarity minus the best one left out,
so the weights fall to zero at the edge of the selection and the answer moves continuously as
similarities change). ``top_k=1`` gives the single most similar vertex. A centroid of a few
vertices lands inside a small object (the vertices around a cube surround it), where the single
best vertex sits on one of its corners, up to a finest-cell diagonal away.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sbp_rl.modules.latent_map.hash_grid import HashGridMap

__all__ = ["VertexFeatures", "decode_vertices", "localize", "vertex_similarity"]


class VertexFeatures(NamedTuple):
    """Decoded features of a map's lattice vertices.

    Attributes:
        coords (Tensor): ``[M, 3]`` vertex positions, metres.
        features (Tensor): ``[M, k]`` decoded embeddings ``D_theta(F_psi(z))``.
        vertex_ids (Tensor): int64 ``[M]`` lattice ids of the vertices (see
            :meth:`HashGridMap.vertex_coords`).
    """

    coords: Tensor
    features: Tensor
    vertex_ids: Tensor


@torch.no_grad()
def decode_vertices(
    grid: HashGridMap,
    decoder: nn.Module,
    map_id: int = 0,
    *,
    observed_only: bool = True,
    level: int = -1,
    chunk: int = 65536,
) -> VertexFeatures:
    """Decode the latents of one level's in-bounds vertices (by default the observed ones).

    Args:
        grid (HashGridMap): the maps.
        decoder (nn.Module): latents ``[..., d]`` to embeddings ``[..., k]``.
        map_id (int): which map. Defaults to ``0``.

    Keyword Args:
        observed_only (bool): keep only the vertices marked observed (what the map was fitted on;
            the others hold their initialisation). Defaults to ``True``.
        level (int): lattice level whose vertices are read (all levels contribute to each
            latent). Defaults to ``-1`` (finest).
        chunk (int): vertices decoded at once. Defaults to ``65536``.

    Returns:
        VertexFeatures: coords, decoded features and lattice ids, in lattice order.

    Examples:
        >>> from sbp_rl.modules.latent_map.decoder import LatentDecoder
        >>> grid = HashGridMap((0, 0, 0), (1, 1, 1), (0.5,), features_per_level=2)
        >>> grid.mark_observed(torch.tensor([[0.1, 0.1, 0.1]]))
        >>> out = decode_vertices(grid, LatentDecoder(2, 5, hidden_dim=4))
        >>> out.coords.tolist()[:2], out.features.shape, out.vertex_ids.tolist()
        ([[0.0, 0.0, 0.0], [0.0, 0.0, 0.5]], torch.Size([8, 5]), [0, 1, 3, 4, 9, 10, 12, 13])
    """
    if not 0 <= map_id < grid.num_maps:
        raise IndexError(f"map_id must be in [0, {grid.num_maps}), got {map_id}")
    keep = grid.vertex_in_bounds(level)
    if observed_only:
        keep = keep & grid.observed_mask(level)[map_id]
    ids = keep.nonzero().flatten()
    coords = grid.vertex_coords(level)[ids]
    parts = []
    for start in range(0, coords.shape[0], chunk):
        latents, _ = grid(coords[start : start + chunk], map_id)
        parts.append(decoder(latents))
    if parts:
        features = torch.cat(parts)
    else:
        out_dim = getattr(decoder, "out_dim", None)
        if out_dim is None:
            out_dim = decoder(torch.zeros(1, grid.get_out_dim(), device=coords.device)).shape[-1]
        features = coords.new_zeros(0, out_dim)
    return VertexFeatures(coords, features, ids)


def _query(query_embedding: Tensor) -> tuple[Tensor, bool]:
    if not isinstance(query_embedding, Tensor) or query_embedding.ndim not in (1, 2):
        shape = (
            list(query_embedding.shape)
            if isinstance(query_embedding, Tensor)
            else type(query_embedding).__name__
        )
        raise ValueError(f"query_embedding must have shape [k] or [Q, k], got {shape}")
    return query_embedding.reshape(-1, query_embedding.shape[-1]), query_embedding.ndim == 1


@torch.no_grad()
def vertex_similarity(
    grid: HashGridMap,
    decoder: nn.Module,
    query_embedding: Tensor,
    map_id: int = 0,
    *,
    observed_only: bool = True,
) -> tuple[Tensor, Tensor]:
    """Cosine similarity of every (observed) finest vertex's decoded feature with a query.

    Args:
        grid (HashGridMap): the maps.
        decoder (nn.Module): the decoder.
        query_embedding (Tensor): ``[k]`` or ``[Q, k]`` embeddings in the encoder's space.
        map_id (int): which map. Defaults to ``0``.

    Keyword Args:
        observed_only (bool): only observed vertices. Defaults to ``True``.

    Returns:
        tuple[Tensor, Tensor]: vertex coords ``[M, 3]`` and similarities ``[M]`` (``[Q, M]`` for
        ``[Q, k]`` queries).
    """
    queries, single = _query(query_embedding)
    coords, features, _ = decode_vertices(grid, decoder, map_id, observed_only=observed_only)
    q = F.normalize(queries.to(features), dim=-1)
    if q.shape[-1] != features.shape[-1]:
        raise ValueError(
            f"query_embedding has size {q.shape[-1]} but the decoder gives {features.shape[-1]}-d features"
        )
    sim = q @ F.normalize(features, dim=-1).T
    return coords, sim[0] if single else sim


@torch.no_grad()
def localize(
    grid: HashGridMap,
    decoder: nn.Module,
    query_embedding: Tensor,
    map_id: int = 0,
    observed_only: bool = True,
    *,
    top_k: int = 8,
) -> tuple[Tensor, Tensor]:
    """Where the map puts a query: the similarity-weighted centroid of its ``top_k`` best vertices.

    The weights are ``s_i - s_(k+1)`` over the ``top_k`` most similar finest vertices (``s_(k+1)``
    the best similarity left out; with no vertex left out the weights are ``s_i - min(s) + 1e-6``,
    and equal similarities give the plain mean). ``top_k=1`` returns the best vertex itself.

    Args:
        grid (HashGridMap): the maps.
        decoder (nn.Module): the decoder.
        query_embedding (Tensor): ``[k]`` or ``[Q, k]``.
        map_id (int): which map. Defaults to ``0``.
        observed_only (bool): search the observed vertices only. Defaults to ``True``.

    Keyword Args:
        top_k (int): vertices in the centroid (>= 1). Defaults to ``8``.

    Returns:
        tuple[Tensor, Tensor]: ``xyz`` ``[3]`` (``[Q, 3]``) in metres and ``score`` ``[]`` (``[Q]``),
        the best vertex's cosine similarity; NaN when the map has no (observed) vertex.

    Examples:
        >>> from sbp_rl.modules.latent_map.decoder import LatentDecoder
        >>> grid = HashGridMap((0, 0, 0), (1, 1, 1), (0.5,), features_per_level=3, init_scale=0)
        >>> decoder = LatentDecoder(3, 3, num_layers=1)
        >>> with torch.no_grad():
        ...     _ = decoder.net[0].weight.copy_(torch.eye(3)), decoder.net[0].bias.zero_()
        ...     grid.table[0, :, 0] = 0.1  # every vertex mostly "background" ...
        ...     grid.table[0, 13] = torch.tensor([0.0, 1.0, 0.0])  # ... but (0.5, 0.5, 0.5)
        >>> grid.mark_observed(torch.rand(200, 3))
        >>> xyz, score = localize(grid, decoder, torch.tensor([0.0, 1.0, 0.0]), top_k=1)
        >>> xyz.tolist(), round(float(score), 3)
        ([0.5, 0.5, 0.5], 1.0)
    """
    if isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 1:
        raise ValueError(f"top_k must be a positive int, got {top_k!r}")
    queries, single = _query(query_embedding)
    coords, sim = vertex_similarity(grid, decoder, queries, map_id, observed_only=observed_only)
    num_q, m = sim.shape
    if m == 0:
        xyz = coords.new_full((num_q, 3), torch.nan)
        score = coords.new_full((num_q,), torch.nan)
    else:
        k = min(top_k, m)
        best, idx = sim.topk(min(k + 1, m), dim=-1)
        floor = best[:, k : k + 1] if m > k else best.min(-1, keepdim=True).values - 1e-6
        weights = (best[:, :k] - floor).clamp_min(0)
        weights = torch.where(weights.sum(-1, keepdim=True) > 0, weights, torch.ones_like(weights))
        weights = weights / weights.sum(-1, keepdim=True)
        xyz = (weights[..., None] * coords[idx[:, :k]]).sum(1)
        score = best[:, 0]
    return (xyz[0], score[0]) if single else (xyz, score)
