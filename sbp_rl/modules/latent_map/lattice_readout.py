"""Reading a map between its vertices: latents at fixed query points from the finest-vertex readout."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from sbp_rl.modules.latent_map.grid_config import GridConfig

__all__ = ["LatticeReadout", "table_slab_points"]


def table_slab_points(grid: GridConfig, spacing: float, heights: Sequence[float]) -> torch.Tensor:
    """``[Q, 3]`` points of a horizontal lattice of ``spacing`` metres over the grid's bounds, at
    each of ``heights`` (metres), e.g. a slab just above a table's objects.

    Examples:
        >>> grid = GridConfig((0.0, 0.0, 0.0), (0.2, 0.1, 0.1), (0.1,), 4, False, None)
        >>> table_slab_points(grid, 0.05, [0.04]).shape
        torch.Size([15, 3])
    """
    if spacing <= 0 or not heights:
        raise ValueError(f"spacing must be > 0 and heights non-empty, got {spacing}, {heights}")
    lo, hi = grid.bounds_min, grid.bounds_max
    bad = [z for z in heights if not lo[2] <= z <= hi[2]]
    if bad:
        raise ValueError(f"heights {bad} lie outside the grid's z bounds [{lo[2]}, {hi[2]}]")
    axes = [torch.arange(lo[a], hi[a] + 1e-6, spacing) for a in range(2)]
    xy = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
    return torch.cat(
        [torch.cat([xy, torch.full((len(xy), 1), float(z))], -1) for z in heights]
    ).float()


class LatticeReadout(nn.Module):
    """The map's latents at fixed points ``[Q, 3]``, interpolated from its finest-vertex readout.

    A policy receives a map as the latents of its finest lattice vertices (``[..., M, d]`` with
    their coords and mask: :class:`~sbp_rl.transforms.LatentMapTransform`'s readout, or a bank of
    offline maps). At 10 cm vertices a 4 cm object lies between them; this module reads the map
    where the object is. The latent at a point is the concatenation over levels of trilinear
    interpolations; when every coarser resolution is a whole multiple of the finest one (lattices
    share ``bounds_min``), interpolating the finest vertices' readout trilinearly gives exactly the
    map's latent there, since a multilinear function is its own interpolant on a sub-cell (an
    approximation otherwise). Unobserved vertices count as zero latents; a point is ``valid`` when
    at least one corner of its cell is observed.

    Args:
        grid (GridConfig): the maps' grid.
        points (torch.Tensor): ``[Q, 3]`` query points inside the grid's bounds (e.g.
            :func:`table_slab_points`).

    Examples:
        >>> from sbp_rl.modules.latent_map.hash_grid import HashGridMap
        >>> grid = HashGridMap((0, 0, 0), (1, 1, 1), (0.5, 0.25), 2, init_scale=1.0)
        >>> grid.mark_observed(torch.rand(1, 4000, 3))  # every vertex
        >>> latent, mask = grid.vertex_features(-1, [0])
        >>> coords = grid.vertex_coords(-1)[None]
        >>> points = torch.rand(30, 3)
        >>> readout = LatticeReadout(grid.config, points)
        >>> at_points, valid = readout(latent, coords, mask)
        >>> torch.allclose(at_points[0], grid(points)[0], atol=1e-5), bool(valid.all())
        (True, True)
    """

    def __init__(self, grid: GridConfig, points: torch.Tensor) -> None:
        super().__init__()
        points = torch.as_tensor(points, dtype=torch.float32).reshape(-1, 3)
        lo = torch.tensor(grid.bounds_min)
        hi = torch.tensor(grid.bounds_max)
        if not ((points >= lo - 1e-6) & (points <= hi + 1e-6)).all():
            raise ValueError("LatticeReadout: every query point must lie inside the grid's bounds")
        res = float(grid.resolutions[-1])
        shape = torch.tensor(grid.lattice_shapes[-1])
        rel = ((points - lo) / res).clamp_min(0)
        base = rel.floor().long().minimum(shape - 2)  # the upper face reads its last cell
        frac = rel - base
        corners = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        idx = base[:, None] + corners  # [Q, 8, 3]
        weights = torch.where(corners.bool(), frac[:, None], 1 - frac[:, None]).prod(-1)
        flat = (idx[..., 0] * shape[1] + idx[..., 1]) * shape[2] + idx[..., 2]
        self.register_buffer("points", points, persistent=False)
        self.register_buffer("corner_ids", flat, persistent=False)
        self.register_buffer("corner_weights", weights, persistent=False)
        self.register_buffer("lo", lo, persistent=False)
        self.resolution = res
        self.shape = tuple(int(s) for s in shape)

    def vertex_ids(self, coords: torch.Tensor) -> torch.Tensor:
        """Lattice ids ``[..., M]`` of vertex coords ``[..., M, 3]`` (x-major, as
        :meth:`~sbp_rl.modules.latent_map.hash_grid.HashGridMap.vertex_coords`)."""
        ijk = ((coords - self.lo) / self.resolution).round().long()
        for a, n in enumerate(self.shape):
            ijk[..., a].clamp_(0, n - 1)
        return (ijk[..., 0] * self.shape[1] + ijk[..., 1]) * self.shape[2] + ijk[..., 2]

    def forward(
        self, latent: torch.Tensor, coords: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Latents ``[..., Q, d]`` at the query points and their validity ``[..., Q]`` from the
        vertices' ``latent [..., M, d]``, ``coords [..., M, 3]`` and ``mask [..., M]``."""
        batch, d = latent.shape[:-2], latent.shape[-1]
        m = latent.shape[-2]
        lat = torch.where(mask.unsqueeze(-1), latent, 0.0).reshape(-1, m, d)
        ids = self.vertex_ids(coords).reshape(-1, m)
        seen = mask.reshape(-1, m).to(latent.dtype)
        n = len(lat)
        size = self.shape[0] * self.shape[1] * self.shape[2]
        dense = lat.new_zeros(n, size, d).scatter_add(1, ids[..., None].expand(n, m, d), lat)
        occupied = seen.new_zeros(n, size).scatter_add(1, ids, seen)
        q, eight = self.corner_ids.shape
        gathered = dense[:, self.corner_ids.flatten()].view(n, q, eight, d)
        out = (gathered * self.corner_weights[..., None]).sum(-2)
        valid = (occupied[:, self.corner_ids] > 0).any(-1)
        return out.reshape(*batch, q, d), valid.reshape(*batch, q)
