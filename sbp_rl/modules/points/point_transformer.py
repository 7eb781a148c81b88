"""Point Transformer aggregator in pure PyTorch, for padded and masked point sets.

Hierarchical stages of farthest-point sampling (FPS), neighbourhood grouping (k nearest
neighbours, optionally limited to a radius) and vector self-attention (Point Transformer,
Zhao et al. 2021), with no compiled extension. Padded points (``mask == False``) are never
sampled by FPS and never used as neighbours, so they cannot change any valid output.

The whole pipeline is equivariant to the order of the input points (up to floating-point
summation order): FPS starts from the valid point farthest from the valid points' centroid
rather than from index 0, and neighbourhoods are sorted by distance.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from sbp_rl.modules.points.encoding import SinusoidalEncoding
from sbp_rl.modules.points.low_rank import LowRankFeatures
from sbp_rl.modules.points.pointnet import PointSet, check_point_set, zero_padding

__all__ = [
    "PointTransformerAggregator",
    "PointTransformerBlock",
    "TransitionDown",
    "farthest_point_sample",
    "gather_points",
    "knn_query",
]

_DEFAULT_CHUNK_ELEMENTS = 1 << 24


def _check_points(name: str, arg: str, coords: torch.Tensor, mask: torch.Tensor | None) -> None:
    """Raise a ``ValueError`` unless ``coords`` is ``[B, M, 3]`` and ``mask`` (if given) ``[B, M]`` bool."""
    if coords.ndim != 3 or coords.shape[-1] != 3:
        raise ValueError(f"{name}: {arg} must have shape [B, M, 3], got {list(coords.shape)}.")
    if mask is not None and (mask.dtype != torch.bool or mask.shape != coords.shape[:2]):
        raise ValueError(
            f"{name}: the mask of {arg} must be a bool tensor of shape {list(coords.shape[:2])}, "
            f"got {mask.dtype} of shape {list(mask.shape)}."
        )


def _distance_dtype(dtype: torch.dtype) -> torch.dtype:
    """Distances are compared in at least float32 (float64 inputs keep float64)."""
    return torch.promote_types(dtype, torch.float32)


def gather_points(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Gather rows of ``x [B, N, C]`` with ``index [B, *S]`` into ``[B, *S, C]``.

    Examples:
        >>> import torch
        >>> x = torch.arange(6.0).reshape(1, 3, 2)
        >>> gather_points(x, torch.tensor([[[2, 0]]])).tolist()
        [[[[4.0, 5.0], [0.0, 1.0]]]]
    """
    batch, channels = x.shape[0], x.shape[-1]
    flat = index.reshape(batch, -1, 1).expand(-1, -1, channels)
    return x.gather(1, flat).reshape(*index.shape, channels)


@torch.no_grad()
def farthest_point_sample(
    coords: torch.Tensor, mask: torch.Tensor, num_samples: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Farthest-point sampling of ``num_samples`` valid points per batch row.

    The first sample is the valid point farthest from the centroid of the valid points (so the
    result does not depend on the order of the points); each next sample is the valid point
    farthest from those already chosen. Padded points are never chosen. A row with ``n`` valid
    points and ``n < num_samples`` fills its last ``num_samples - n`` slots with repeats, which
    the returned mask marks ``False``.

    Args:
        coords (torch.Tensor): ``[B, M, 3]`` positions.
        mask (torch.Tensor): ``[B, M]`` bool, ``True`` for real points.
        num_samples (int): number ``S`` of samples per row.

    Returns:
        tuple[torch.Tensor, torch.Tensor]: indices ``[B, S]`` (int64) into the ``M`` points and
        their validity mask ``[B, S]`` (bool).

    Examples:
        >>> import torch
        >>> coords = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0.1, 0, 0], [5, 0, 0]]])
        >>> mask = torch.tensor([[True, True, True, False]])
        >>> idx, valid = farthest_point_sample(coords, mask, 2)
        >>> sorted(idx[0].tolist()), valid.tolist()
        ([0, 1], [[True, True]])
    """
    _check_points("farthest_point_sample", "coords", coords, mask)
    batch = coords.shape[0]
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}.")
    coords = coords.to(_distance_dtype(coords.dtype))
    maskf = mask.to(coords.dtype).unsqueeze(-1)
    num_valid = mask.sum(-1)
    centroid = (coords * maskf).sum(1, keepdim=True) / num_valid.clamp(min=1).view(-1, 1, 1)
    start_dist = ((coords - centroid) ** 2).sum(-1).masked_fill(~mask, -1.0)
    current = start_dist.argmax(-1)
    # Padded points sit at -1 forever, below any real distance, so argmax never picks them.
    # (Out-of-place updates only, so that the loop also runs under torch.vmap.)
    min_dist = torch.full_like(start_dist, float("inf")).masked_fill(~mask, -1.0)
    # Per-axis [B, M] rows: three contiguous subtractions beat a reduction over a last dim of 3.
    xyz = coords.transpose(1, 2).contiguous()
    x, y, z = xyz.unbind(1)
    chosen = []
    for _ in range(num_samples):
        chosen.append(current)
        centre = xyz.gather(2, current.view(batch, 1, 1).expand(batch, 3, 1)).squeeze(-1)
        dist = (x - centre[:, :1]).square() + (y - centre[:, 1:2]).square()
        min_dist = torch.minimum(min_dist, dist + (z - centre[:, 2:]).square())
        current = min_dist.argmax(-1)
    index = torch.stack(chosen, dim=1)
    valid = torch.arange(num_samples, device=coords.device) < num_valid.unsqueeze(-1)
    return index, valid


@torch.no_grad()
def knn_query(
    query: torch.Tensor,
    points: torch.Tensor,
    points_mask: torch.Tensor,
    k: int,
    radius: float | None = None,
    chunk_elements: int = _DEFAULT_CHUNK_ELEMENTS,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` nearest valid points to each query, sorted by distance, computed in chunks.

    Distances are computed ``chunk_elements`` at a time (``[B, rows, M]`` blocks of
    :func:`torch.cdist`), so memory stays bounded for large ``M``.

    Args:
        query (torch.Tensor): ``[B, S, 3]`` query positions.
        points (torch.Tensor): ``[B, M, 3]`` candidate positions.
        points_mask (torch.Tensor): ``[B, M]`` bool, ``True`` for real candidates.
        k (int): neighbours per query; clipped to ``M``.
        radius (float, optional): if given, neighbours farther than ``radius`` are dropped
            (ball query limited to the ``k`` nearest). Defaults to ``None`` (plain kNN).
        chunk_elements (int): largest distance block, in elements. Defaults to ``2**24``.

    Returns:
        tuple[torch.Tensor, torch.Tensor]: neighbour indices ``[B, S, k']`` (int64) and their
        validity ``[B, S, k']`` (bool), ``k' = min(k, M)``; invalid slots (padding, beyond the
        radius, or fewer than ``k`` valid points) hold arbitrary indices.

    Examples:
        >>> import torch
        >>> pts = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0.5, 0, 0]]])
        >>> m = torch.tensor([[True, True, True, False]])
        >>> idx, valid = knn_query(pts[:, :1], pts, m, k=2)
        >>> idx.tolist(), valid.tolist()
        ([[[0, 1]]], [[[True, True]]])
        >>> knn_query(pts[:, :1], pts, m, k=2, radius=0.5)[1].tolist()
        [[[True, False]]]
    """
    _check_points("knn_query", "query", query, None)
    _check_points("knn_query", "points", points, points_mask)
    if query.shape[0] != points.shape[0]:
        raise ValueError(
            f"knn_query: query {list(query.shape)} and points {list(points.shape)} must share "
            "the batch size B."
        )
    if k < 1:
        raise ValueError(f"knn_query: k must be >= 1, got {k}.")
    batch, num_queries, _ = query.shape
    num_points = points.shape[1]
    k = min(k, num_points)
    dtype = _distance_dtype(torch.promote_types(query.dtype, points.dtype))
    query, points = query.to(dtype), points.to(dtype)
    rows = max(1, chunk_elements // max(1, batch * num_points))
    padded = ~points_mask.unsqueeze(1)
    indices, dists = [], []
    for start in range(0, num_queries, rows):
        block = torch.cdist(query[:, start : start + rows], points).masked_fill(
            padded, float("inf")
        )
        if radius is not None:
            block = block.masked_fill(block > radius, float("inf"))
        dist, idx = block.topk(k, dim=-1, largest=False, sorted=True)
        indices.append(idx)
        dists.append(dist)
    index = torch.cat(indices, dim=1)
    return index, torch.cat(dists, dim=1).isfinite()


def _masked_softmax(logits: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """Softmax over ``dim`` that gives masked entries exactly zero, and all-masked rows zeros."""
    logits = logits.masked_fill(~mask, torch.finfo(logits.dtype).min)
    return torch.softmax(logits, dim=dim) * mask.to(logits.dtype)


class PointTransformerBlock(nn.Module):
    """Pre-norm residual block of vector self-attention over kNN neighbourhoods, then an MLP.

    For each point ``i`` with neighbours ``j`` and ``delta_ij = theta(p_i - p_j)``:
    ``y_i = sum_j softmax_j(gamma(q_i - k_j + delta_ij)) * (v_j + delta_ij)``, the softmax
    taken per channel over the valid neighbours (Zhao et al. 2021, eq. 3-4).

    Args:
        dim (int): feature width.
        hidden_ratio (float): width of the MLP relative to ``dim``. Defaults to ``2.0``.

    Keyword Args:
        device (torch.device, optional): device of the parameters. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the parameters. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> block = PointTransformerBlock(8)
        >>> x, pos = torch.randn(2, 5, 8), torch.randn(2, 5, 3)
        >>> idx = torch.arange(5).expand(2, 5, 5)
        >>> block(x, pos, idx, torch.ones(2, 5, 5, dtype=torch.bool)).shape
        torch.Size([2, 5, 8])
    """

    def __init__(
        self,
        dim: int,
        hidden_ratio: float = 2.0,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        factory = {"device": device, "dtype": dtype}
        self.norm = nn.LayerNorm(dim, **factory)
        self.to_qkv = nn.Linear(dim, 3 * dim, **factory)
        self.pos = nn.Sequential(
            nn.Linear(3, dim, **factory), nn.ReLU(), nn.Linear(dim, dim, **factory)
        )
        self.attn = nn.Sequential(
            nn.Linear(dim, dim, **factory), nn.ReLU(), nn.Linear(dim, dim, **factory)
        )
        self.proj = nn.Linear(dim, dim, **factory)
        hidden = max(1, int(dim * hidden_ratio))
        self.mlp = nn.Sequential(
            nn.LayerNorm(dim, **factory),
            nn.Linear(dim, hidden, **factory),
            nn.ReLU(),
            nn.Linear(hidden, dim, **factory),
        )

    def forward(
        self,
        x: torch.Tensor,
        coords: torch.Tensor,
        neighbours: torch.Tensor,
        neighbours_mask: torch.Tensor,
    ) -> torch.Tensor:
        """Update ``x [B, N, C]`` at ``coords [B, N, 3]`` from ``neighbours [B, N, k]`` (indices into N)."""
        q, k, v = self.to_qkv(self.norm(x)).chunk(3, dim=-1)
        rel = coords.unsqueeze(2) - gather_points(coords, neighbours)  # [B, N, k, 3]
        delta = self.pos(rel.to(x.dtype))
        logits = self.attn(q.unsqueeze(2) - gather_points(k, neighbours) + delta)
        weights = _masked_softmax(logits, neighbours_mask.unsqueeze(-1), dim=2)
        y = (weights * (gather_points(v, neighbours) + delta)).sum(2)
        x = x + self.proj(y)
        return x + self.mlp(x)


class TransitionDown(nn.Module):
    """Downsample a point set: FPS centres, group their kNN, MLP on (offset, features), max-pool.

    Args:
        in_dim (int): input feature width.
        out_dim (int): output feature width.
        num_samples (int): centres kept (all points when the set is not larger).
        num_neighbors (int): neighbours grouped per centre.
        radius (float, optional): ball radius limiting the neighbours. Defaults to ``None``.
        chunk_elements (int): largest distance block of the kNN, in elements. Defaults to ``2**24``.

    Keyword Args:
        device (torch.device, optional): device of the parameters. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the parameters. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> down = TransitionDown(8, 16, num_samples=4, num_neighbors=3)
        >>> out = down(torch.randn(2, 10, 3), torch.randn(2, 10, 8), torch.ones(2, 10, dtype=torch.bool))
        >>> out.coords.shape, out.features.shape, out.mask.shape
        (torch.Size([2, 4, 3]), torch.Size([2, 4, 16]), torch.Size([2, 4]))
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        num_samples: int,
        num_neighbors: int,
        radius: float | None = None,
        chunk_elements: int = _DEFAULT_CHUNK_ELEMENTS,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        factory = {"device": device, "dtype": dtype}
        self.num_samples = num_samples
        self.num_neighbors = num_neighbors
        self.radius = radius
        self.chunk_elements = chunk_elements
        # The first layer on concat(offset, features) is split into two linears, so the feature
        # part can run once per point before grouping rather than once per (centre, neighbour).
        self.feature_proj = nn.Linear(in_dim, out_dim, **factory)
        self.offset_proj = nn.Linear(3, out_dim, bias=False, **factory)
        self.mlp = nn.Sequential(
            nn.LayerNorm(out_dim, **factory),
            nn.ReLU(),
            nn.Linear(out_dim, out_dim, **factory),
        )

    def forward(self, coords: torch.Tensor, features: torch.Tensor, mask: torch.Tensor) -> PointSet:
        """Downsample ``[B, N, *]`` to ``[B, min(num_samples, N), *]``."""
        if self.num_samples < coords.shape[1]:
            index, sample_mask = farthest_point_sample(coords, mask, self.num_samples)
            centres = gather_points(coords, index)
            sample_mask = sample_mask & mask.gather(1, index)
        else:
            centres, sample_mask = coords, mask
        neighbours, neighbours_mask = knn_query(
            centres, coords, mask, self.num_neighbors, self.radius, self.chunk_elements
        )
        rel = gather_points(coords, neighbours) - centres.unsqueeze(2)
        if features.shape[1] <= neighbours.shape[1] * neighbours.shape[2]:
            grouped = gather_points(self.feature_proj(features), neighbours)
        else:  # fewer (centre, neighbour) pairs than points: project after grouping
            grouped = self.feature_proj(gather_points(features, neighbours))
        hidden = self.mlp(grouped + self.offset_proj(rel.to(features.dtype))).masked_fill(
            ~neighbours_mask.unsqueeze(-1), torch.finfo(features.dtype).min
        )
        pooled = hidden.amax(dim=2)
        out_mask = sample_mask & neighbours_mask.any(-1)
        return PointSet(centres, pooled.masked_fill(~out_mask.unsqueeze(-1), 0.0), out_mask)


class PointTransformerAggregator(nn.Module):
    """Hierarchical Point Transformer over a padded, masked point set.

    A per-point input layer embeds ``concat(encoding(coords), features)``; then each stage
    downsamples with :class:`TransitionDown` (FPS to ``num_samples[s]`` centres, kNN grouping,
    max-pool) and applies ``blocks_per_stage`` :class:`PointTransformerBlock` over the kNN
    graph of its centres. The output set is the last stage's centres.

    At room scale (``M = 10,000``) the first stage's FPS keeps the attention on a few hundred
    points: attention memory is ``B * num_samples[s] * num_neighbors * dims[s]`` per tensor,
    and kNN distances are computed in blocks of ``chunk_elements``.

    Args:
        feature_dim (int): size ``C`` of the per-point input features.
        dims (Sequence[int]): feature width of each stage. Defaults to ``(64, 128)``.
        num_samples (Sequence[int]): centres kept by each stage (same length as ``dims``).
            Defaults to ``(512, 128)``.
        num_neighbors (int): neighbours per point, for grouping and attention. Defaults to ``16``.
        radius (float or Sequence[float], optional): ball radius per stage (one value for all)
            limiting the grouping neighbours; ``None`` is plain kNN. Defaults to ``None``.
        blocks_per_stage (int): attention blocks after each downsampling. Defaults to ``1``.
        encoding (SinusoidalEncoding, optional): encoding of the coordinates for the input layer.
            Defaults to ``SinusoidalEncoding(3, num_frequencies=6)``.
        chunk_elements (int): largest kNN distance block, in elements. Defaults to ``2**24``.

    Keyword Args:
        device (torch.device, optional): device of the parameters. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the parameters. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> agg = PointTransformerAggregator(8, dims=(16, 32), num_samples=(32, 8), num_neighbors=4)
        >>> coords, feats = torch.randn(2, 50, 3), torch.randn(2, 50, 8)
        >>> mask = torch.arange(50).expand(2, 50) < torch.tensor([[50], [5]])
        >>> out = agg(coords, feats, mask)
        >>> out.features.shape, out.mask.sum(-1).tolist()
        (torch.Size([2, 8, 32]), [8, 5])
    """

    def __init__(
        self,
        feature_dim: int,
        dims: Sequence[int] = (64, 128),
        num_samples: Sequence[int] = (512, 128),
        num_neighbors: int = 16,
        radius: float | Sequence[float] | None = None,
        blocks_per_stage: int = 1,
        encoding: SinusoidalEncoding | None = None,
        chunk_elements: int = _DEFAULT_CHUNK_ELEMENTS,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        dims, num_samples = list(dims), list(num_samples)
        if not dims or len(dims) != len(num_samples):
            raise ValueError(
                f"dims and num_samples must be non-empty and of equal length, got {dims} "
                f"and {num_samples}."
            )
        if any(s < 1 for s in num_samples) or num_neighbors < 1:
            raise ValueError(
                f"num_samples and num_neighbors must be >= 1, got {num_samples} and {num_neighbors}."
            )
        radii = list(radius) if isinstance(radius, Sequence) else [radius] * len(dims)
        if len(radii) != len(dims):
            raise ValueError(f"radius must have one value per stage ({len(dims)}), got {radius}.")
        factory = {"device": device, "dtype": dtype}
        self.feature_dim = feature_dim
        self.out_dim = dims[-1]
        self.num_neighbors = num_neighbors
        self.chunk_elements = chunk_elements
        self.encoding = encoding if encoding is not None else SinusoidalEncoding(3, 6, **factory)
        self.embed = nn.Sequential(
            nn.Linear(self.encoding.out_dim + feature_dim, dims[0], **factory),
            nn.LayerNorm(dims[0], **factory),
            nn.ReLU(),
        )
        self.downs = nn.ModuleList()
        self.stages = nn.ModuleList()
        width = dims[0]
        for dim, samples, r in zip(dims, num_samples, radii, strict=True):
            self.downs.append(
                TransitionDown(width, dim, samples, num_neighbors, r, chunk_elements, **factory)
            )
            self.stages.append(
                nn.ModuleList(
                    PointTransformerBlock(dim, **factory) for _ in range(blocks_per_stage)
                )
            )
            width = dim

    def get_out_dim(self) -> int:
        """Size of the per-point output features (the last stage's width)."""
        return self.out_dim

    accepts_low_rank = True
    """:meth:`forward` takes :class:`~sbp_rl.modules.points.low_rank.LowRankFeatures` as they are:
    the input layer folds into their basis (a bank's decoded vertices: ``r`` instead of
    ``feature_dim`` per point and unit)."""

    def forward(
        self, coords: torch.Tensor, features: torch.Tensor | LowRankFeatures, mask: torch.Tensor
    ) -> PointSet:
        """Aggregate ``[..., M, *]`` points into the last stage's ``[..., S, out_dim]`` set.

        Args:
            coords (torch.Tensor): ``[..., M, 3]`` point positions.
            features (torch.Tensor or LowRankFeatures): ``[..., M, feature_dim]`` per-point
                features.
            mask (torch.Tensor): ``[..., M]`` bool, ``True`` for real points.

        Returns:
            PointSet: ``coords [..., S, 3]``, ``features [..., S, out_dim]`` (zero where masked),
            ``mask [..., S]``.
        """
        check_point_set(coords, features, mask, self.feature_dim, type(self).__name__)
        lead = coords.shape[:-2]
        low = features if isinstance(features, LowRankFeatures) else None
        values = low.coeff if low is not None else features
        coords = coords.reshape(-1, *coords.shape[-2:])
        values = values.reshape(-1, *values.shape[-2:])
        mask = mask.reshape(-1, mask.shape[-1])
        coords, values = zero_padding(coords, values, mask)
        if low is not None:
            folded = LowRankFeatures(values, low.basis, low.mean)
            x = self.embed[1:](folded.concat_linear(self.encoding(coords), self.embed[0]))
        else:
            x = self.embed(torch.cat([self.encoding(coords), values], dim=-1))
        x = x.masked_fill(~mask.unsqueeze(-1), 0.0)
        for down, blocks in zip(self.downs, self.stages, strict=True):
            coords, x, mask = down(coords, x, mask)
            if len(blocks):
                neighbours, neighbours_mask = knn_query(
                    coords, coords, mask, self.num_neighbors, None, self.chunk_elements
                )
                for block in blocks:
                    x = block(x, coords, neighbours, neighbours_mask)
                x = x.masked_fill(~mask.unsqueeze(-1), 0.0)
        return PointSet(
            coords.reshape(*lead, *coords.shape[-2:]),
            x.reshape(*lead, *x.shape[-2:]),
            mask.reshape(*lead, mask.shape[-1]),
        )
