"""Multi-resolution voxel feature grids (dense or spatially hashed), one or many maps per module.

The map ``F_psi`` of SBP: ``L`` levels from coarse to fine, each a lattice of feature vectors of
size ``c`` over an axis-aligned box; a query point reads the trilinear interpolation of the 8
corner vertices of its voxel at every level, and the levels are concatenated (``d = L * c``).

Speed notes (CPU, pure PyTorch; see ``benchmarks/hash_grid.py``): every per-point quantity is
kept axis- and level-major (``[3, L, P]``) so elementwise ops stay contiguous; the corner row ids
are combined from per-axis terms into ``[P * L, 8]`` int32 (never ``(N, 8, 3)`` int64
coordinates); the weighted gather is one ``F.embedding_bag(mode="sum")`` over all levels and
maps; the backward sorts the touched row ids once and reduces each row's contributions with a
second ``embedding_bag``, so the gradient is row-sparse (unique rows + summed row gradients) and
never a dense tensor the size of the table (the kernels: :mod:`sbp_rl.modules.latent_map.trilinear`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sbp_rl.modules.latent_map.grid_config import HASH_PRIMES, GridConfig, floats3
from sbp_rl.modules.latent_map.huge_pages import empty_table
from sbp_rl.modules.latent_map.sparse_map import SparseMap
from sbp_rl.modules.latent_map.trilinear import RowPlan, TrilinearGather, corner_table

__all__ = ["HashGridMap", "MapIds"]

_INT32_MAX = 2**31 - 1

MapIds = Tensor | Sequence[int] | int | None


class HashGridMap(nn.Module):
    """Multi-resolution trilinear feature grids over a box, ``num_maps`` independent maps at once.

    Level ``l`` (coarse to fine) has voxels of ``resolutions[l]`` metres, ``n_l = ceil(extent /
    res)`` voxels per axis from ``bounds_min`` and a lattice of ``(n_x + 1)(n_y + 1)(n_z + 1)``
    vertices (the lattice may reach past ``bounds_max`` by less than a voxel). A point reads the
    trilinear blend of its voxel's 8 corner vertices at every level; the levels are concatenated,
    so features have ``d = L * c`` channels (:meth:`get_out_dim`).

    Storage: one parameter ``table`` of shape ``[num_maps, R, c]`` holding every level's rows one
    after the other (level ``l`` at ``level_offsets[l] : level_offsets[l + 1]``, see
    :meth:`level_table`). A dense level has one row per lattice vertex (row id = lattice vertex id,
    x-major order); a hashed level has ``table_size`` rows and vertex ``(i, j, k)`` (integer
    coordinates from ``bounds_min``) lives in row ``(i * p0 ^ j * p1 ^ k * p2) mod table_size``
    (``spatial_hash="linear"``: ``(i * p0 + j * p1 + k * p2) mod table_size``)
    with Instant-NGP's primes ``(1, 2654435761, 805459861)``.

    Points outside ``[bounds_min, bounds_max]`` (inclusive) or with a NaN/inf coordinate give zero
    features, a ``False`` validity flag and no gradient, in both modes; pad ragged batches with NaN.

    Gradients reach the table only (not the points). By default they are row-sparse
    ``torch.sparse_coo`` tensors (rows touched by valid points only), meant for
    :class:`~sbp_rl.modules.latent_map.row_adam.RowSparseAdam`; ``sparse_grad=False`` gives dense gradients
    for any optimiser (a dense gradient of a ``2**21``-row table is ~0.5 GB per step).

    The observed-vertex masks (:meth:`observed_mask`) are only updated on request: call
    :meth:`mark_observed` (or ``forward(..., observe=True)``) with the points used for fitting.

    Args:
        bounds_min (Sequence[float]): lower corner ``(x, y, z)`` of the box, in metres.
        bounds_max (Sequence[float]): upper corner, in metres (each > ``bounds_min``).
        resolutions (Sequence[float]): voxel size per level, strictly decreasing (coarse to fine),
            in metres. Defaults to ``(0.24, 0.12)``.
        features_per_level (int): feature size ``c`` of each level. Defaults to ``32``.
        num_maps (int): independent maps in the module (one per env or scene). Defaults to ``1``.
        hashed (bool): hash vertices into ``table_size`` rows per level instead of one row per
            vertex. Defaults to ``False``.
        table_size (int): rows per hashed level, a power of two. Defaults to ``2**21``.
        init_scale (float): rows start uniform in ``[-init_scale, init_scale]`` (Instant-NGP uses
            ``1e-4``). ``0`` gives zeros: unobserved space then reads exactly zero, and
            :meth:`reset_maps` is a memset rather than a random draw (a hashed ``2**21 x 2 x 32``
            map: ~0.06 s against ~0.5-1 s on 2 CPU cores); fitting converges the same. Defaults
            to ``0.0``.
        sparse_grad (bool): row-sparse COO gradients for ``table``. Defaults to ``True``.

    Keyword Args:
        spatial_hash (str): ``"xor"`` or ``"linear"``, how a hashed level combines the axes
            (:class:`GridConfig`). Defaults to ``"xor"``.
        device (torch.device, optional): device of the table and buffers. Defaults to ``None``.
        dtype (torch.dtype, optional): ``torch.float32`` or ``torch.float64``. Defaults to
            ``None`` (the default dtype).

    Examples:
        >>> import torch
        >>> grid = HashGridMap((-1, -1, 0), (1, 1, 1), resolutions=(0.5, 0.25),
        ...                    features_per_level=4, num_maps=2)
        >>> grid.get_out_dim(), tuple(grid.table.shape)
        (8, (2, 480, 4))
        >>> points = torch.tensor([[[0.1, 0.2, 0.3], [5.0, 0.0, 0.0]],
        ...                        [[0.0, 0.0, 0.0], [float("nan"), 0.0, 0.0]]])
        >>> with torch.no_grad():
        ...     _ = grid.table.fill_(1.0)  # every vertex holds ones
        >>> features, valid = grid(points)
        >>> features.shape, valid.tolist()
        (torch.Size([2, 2, 8]), [[True, False], [True, False]])
        >>> torch.allclose(features[valid], torch.ones(2, 8)), features[~valid].abs().max().item()
        (True, 0.0)
        >>> features.sum().backward()  # row-sparse: only the 2 x 8 corners of 2 points, 2 levels
        >>> grid.table.grad.is_sparse, grid.table.grad._nnz()
        (True, 32)
        >>> grid.mark_observed(points)
        >>> grid.vertex_coords().shape, grid.observed_mask().sum(-1).tolist()
        (torch.Size([405, 3]), [8, 8])
    """

    def __init__(
        self,
        bounds_min: Sequence[float],
        bounds_max: Sequence[float],
        resolutions: Sequence[float] = (0.24, 0.12),
        features_per_level: int = 32,
        num_maps: int = 1,
        hashed: bool = False,
        table_size: int = 2**21,
        init_scale: float = 0.0,
        sparse_grad: bool = True,
        *,
        spatial_hash: str = "xor",
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        lo, hi = floats3("bounds_min", bounds_min), floats3("bounds_max", bounds_max)
        res = tuple(float(r) for r in resolutions)
        table_size = int(table_size)
        GridConfig(lo, hi, res, int(features_per_level), bool(hashed), table_size, spatial_hash)
        if int(num_maps) < 1:
            raise ValueError(f"num_maps must be >= 1, got {num_maps}.")
        if not (init_scale >= 0 and math.isfinite(init_scale)):
            raise ValueError(f"init_scale must be a finite number >= 0, got {init_scale}.")
        dtype = torch.get_default_dtype() if dtype is None else dtype
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}.")

        self.bounds_min, self.bounds_max, self.resolutions = lo, hi, res
        self.features_per_level = int(features_per_level)
        self.num_maps = int(num_maps)
        self.hashed = bool(hashed)
        self.table_size = table_size if self.hashed else None
        self.spatial_hash = spatial_hash
        self.init_scale = float(init_scale)
        self.sparse_grad = bool(sparse_grad)

        # Lattice geometry, derived once from the config.
        cfg = self.config
        self.cells, self.lattice_shapes = cfg.cells, cfg.lattice_shapes
        self.vertices_per_level, self.rows_per_level = cfg.vertices_per_level, cfg.rows_per_level
        self.level_offsets = tuple(sum(self.rows_per_level[:i]) for i in range(len(res) + 1))
        self.vertex_offsets = tuple(sum(self.vertices_per_level[:i]) for i in range(len(res) + 1))
        rows, verts = self.level_offsets[-1], self.vertex_offsets[-1]
        self._index_dtype = torch.int32 if self.num_maps * rows < _INT32_MAX else torch.int64
        self._vertex_index_dtype = (
            torch.int32 if self.num_maps * verts < _INT32_MAX else torch.int64
        )

        factory = {"device": device, "dtype": dtype}
        table = empty_table(self.num_maps, rows, self.features_per_level, **factory)
        self.table = nn.Parameter(table)
        self.register_buffer(
            "observed", torch.zeros(self.num_maps, verts, dtype=torch.bool, device=device)
        )
        self.register_buffer("_lo", torch.tensor(lo, **factory), persistent=False)
        self.register_buffer("_hi", torch.tensor(hi, **factory), persistent=False)
        self.register_buffer(
            "_inv_res", torch.tensor([1.0 / r for r in res], **factory), persistent=False
        )
        # Largest voxel index per (axis, level), for the clamp at the upper faces.
        self.register_buffer(
            "_max_cell",
            torch.tensor([[c[a] - 1 for c in self.cells] for a in range(3)], **factory)[..., None],
            persistent=False,
        )
        # Per-(axis, level) multipliers: lattice strides (x-major) and hash primes.
        strides = [(s[1] * s[2], s[2], 1) for s in self.lattice_shapes]
        long = {"device": device, "dtype": torch.long}
        self.register_buffer(
            "_strides",
            torch.tensor([[st[a] for st in strides] for a in range(3)], **long)[..., None],
            persistent=False,
        )
        self.register_buffer(
            "_primes", torch.tensor(HASH_PRIMES, **long)[:, None, None], persistent=False
        )
        self.register_buffer(
            "_row_level_offsets", torch.tensor(self.level_offsets[:-1], **long), persistent=False
        )
        self.register_buffer(
            "_vertex_level_offsets",
            torch.tensor(self.vertex_offsets[:-1], **long),
            persistent=False,
        )
        self._vertex_bag_cache: dict[int, tuple[tuple, tuple[Tensor, Tensor, Tensor]]] = {}
        self.reset_maps()

    # ------------------------------------------------------------------ configuration
    @classmethod
    def from_config(
        cls,
        config: GridConfig,
        num_maps: int = 1,
        *,
        init_scale: float = 0.0,
        sparse_grad: bool = True,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> HashGridMap:
        """A grid with ``config``'s geometry (e.g. ``load_map(path).config``) and ``num_maps`` maps."""
        return cls(
            config.bounds_min,
            config.bounds_max,
            config.resolutions,
            config.features_per_level,
            num_maps=num_maps,
            hashed=config.hashed,
            table_size=config.table_size or 2**21,
            init_scale=init_scale,
            sparse_grad=sparse_grad,
            spatial_hash=config.spatial_hash,
            device=device,
            dtype=dtype,
        )

    @property
    def config(self) -> GridConfig:
        """This grid's :class:`GridConfig`."""
        return GridConfig(
            self.bounds_min,
            self.bounds_max,
            self.resolutions,
            self.features_per_level,
            self.hashed,
            self.table_size,
            self.spatial_hash,
        )

    @property
    def num_levels(self) -> int:
        """Number of levels ``L``."""
        return len(self.resolutions)

    def get_out_dim(self) -> int:
        """Feature size ``d = L * c`` of a query."""
        return self.num_levels * self.features_per_level

    def level_table(self, level: int = -1) -> Tensor:
        """The rows of one level, a view ``[num_maps, rows_per_level[level], c]`` of ``table``."""
        lvl = self._level(level)
        return self.table[:, self.level_offsets[lvl] : self.level_offsets[lvl + 1]]

    def extra_repr(self) -> str:
        mode = f"hashed, table_size={self.table_size}" if self.hashed else "dense"
        return (
            f"bounds_min={self.bounds_min}, bounds_max={self.bounds_max}, "
            f"resolutions={self.resolutions}, lattices={self.lattice_shapes}, "
            f"features_per_level={self.features_per_level}, num_maps={self.num_maps}, {mode}"
        )

    # ------------------------------------------------------------------ queries
    def forward(
        self, points: Tensor, map_ids: MapIds = None, *, observe: bool = False
    ) -> tuple[Tensor, Tensor]:
        """Interpolated features of ``points``.

        Args:
            points (Tensor): ``[K, N, 3]`` points in metres, row ``k`` read from map
                ``map_ids[k]`` (``K = num_maps`` when ``map_ids`` is ``None``); or ``[N, 3]`` for
                a single map (``map_ids`` an int, or ``None`` with ``num_maps == 1``).
            map_ids (Tensor | Sequence[int] | int, optional): which maps the rows read. Defaults
                to ``None`` (all maps, in order).

        Keyword Args:
            observe (bool): also mark the corner vertices of the valid points as observed
                (:meth:`mark_observed`). Defaults to ``False``.

        Returns:
            tuple[Tensor, Tensor]: features ``[K, N, d]`` (zero for invalid points) and the
            validity mask ``[K, N]`` (in bounds and finite); ``[N, d]`` and ``[N]`` for ``[N, 3]``
            input.
        """
        pts, maps, squeeze = self._check_points(points, map_ids)
        with torch.no_grad():
            valid, base, frac = self._locate(pts)
            ids = self._corner_ids(base, maps, lattice=False)
            weights = self._corner_weights(frac, valid)
            if observe:
                self._mark(valid, base, maps, ids if not self.hashed else None)
        out = TrilinearGather.apply(self.table, ids, weights, valid, self.sparse_grad)
        shape = pts.shape[1:2] if squeeze else pts.shape[:2]  # views: no select in the graph
        return out.view(*shape, self.get_out_dim()), valid.view(shape)

    @torch.no_grad()
    def plan(self, points: Tensor, map_ids: MapIds = None) -> RowPlan:
        """Locate ``points`` once, for repeated reads of the same points (see :class:`RowPlan`).

        Args:
            points (Tensor): ``[K, N, 3]`` points, as in :meth:`forward` (``[N, 3]`` is read as
                ``K = 1``).
            map_ids (Tensor | Sequence[int] | int, optional): as in :meth:`forward`.

        Returns:
            RowPlan: the rows the valid points read and how to blend them.

        Examples:
            >>> import torch
            >>> grid = HashGridMap((0, 0, 0), (1, 1, 1), resolutions=(1.0,), features_per_level=2)
            >>> plan = grid.plan(torch.tensor([[0.5, 0.5, 0.5], [9.0, 0.0, 0.0]]))
            >>> plan.rows.numel(), plan.valid.tolist()  # the 8 corners of one voxel
            (8, [[True, False]])
            >>> rows = grid.table.detach().view(-1, 2)[plan.rows]
            >>> torch.equal(grid.interpolate(rows, plan), grid(torch.tensor([[[0.5, 0.5, 0.5],
            ...                                                            [9.0, 0.0, 0.0]]]))[0])
            True
        """
        pts, maps, _ = self._check_points(points, map_ids)
        valid, base, frac = self._locate(pts)
        ids = self._corner_ids(base, maps, lattice=False)
        weights = self._corner_weights(frac, valid)
        per_point = ids.view(valid.numel(), -1)
        read = per_point if bool(valid.all()) else per_point[valid]
        rows, inverse = torch.unique(read.reshape(-1).long(), return_inverse=True)
        local = torch.zeros(per_point.shape, dtype=torch.long, device=ids.device)
        local[valid] = inverse.view(-1, per_point.shape[1])
        shape = pts.shape[:2]
        return RowPlan(rows, local.view_as(ids), weights, valid.view(shape))

    def interpolate(self, rows: Tensor, plan: RowPlan) -> Tensor:
        """Features ``[K, N, d]`` of a :meth:`plan`'s points from its gathered rows ``[R, c]``.

        Differentiable in ``rows`` (a dense ``[R, c]`` gradient): the inner loop of fitting many
        steps on the same points (:meth:`RowSparseAdam.fit_rows
        <sbp_rl.modules.latent_map.row_adam.RowSparseAdam.fit_rows>`). Invalid points read zeros.

        Args:
            rows (Tensor): ``[R, c]``, e.g. ``table.view(-1, c)[plan.rows]``.
            plan (RowPlan): from :meth:`plan`.
        """
        c = self.features_per_level
        if rows.shape != (plan.rows.numel(), c):
            raise ValueError(
                f"rows must have shape [{plan.rows.numel()}, {c}] (the plan's rows), got "
                f"{tuple(rows.shape)}."
            )
        out = F.embedding_bag(plan.local_ids, rows, per_sample_weights=plan.weights, mode="sum")
        return out.view(*plan.valid.shape, self.get_out_dim())

    @torch.no_grad()
    def interpolate_grad(self, grad: Tensor, plan: RowPlan) -> Tensor:
        """The rows' gradient ``[R, c]`` from the features' gradient ``[K, N, d]`` (the adjoint of
        :meth:`interpolate`), for a backward pass written by hand.

        Invalid points read nothing, so their entries of ``grad`` (which must be finite) count
        for nothing.

        Examples:
            >>> import torch
            >>> grid = HashGridMap((0, 0, 0), (1, 1, 1), resolutions=(0.5,), features_per_level=2)
            >>> plan = grid.plan(torch.rand(1, 6, 3))
            >>> rows = torch.randn(plan.rows.numel(), 2, requires_grad=True)
            >>> g = torch.randn(1, 6, 2)
            >>> (auto,) = torch.autograd.grad((grid.interpolate(rows, plan) * g).sum(), rows)
            >>> torch.allclose(grid.interpolate_grad(g, plan), auto)
            True
        """
        c = self.features_per_level
        if grad.shape != (*plan.valid.shape, self.get_out_dim()):
            raise ValueError(
                f"grad must have shape {[*plan.valid.shape, self.get_out_dim()]} (the plan's "
                f"points), got {list(grad.shape)}."
            )
        per_entry = grad.reshape(-1, 1, c) * plan.weights.unsqueeze(-1).to(grad.dtype)
        out = grad.new_zeros(plan.rows.numel(), c)
        return out.index_add_(0, plan.local_ids.reshape(-1), per_entry.view(-1, c))

    @torch.no_grad()
    def mark_observed(self, points: Tensor, map_ids: MapIds = None) -> None:
        """Mark the 8 corner vertices, at every level, of each valid point as observed.

        Call it with the points used to fit the maps (it costs about a third of a forward).

        Args:
            points (Tensor): ``[K, N, 3]`` or ``[N, 3]`` points, as in :meth:`forward`.
            map_ids (Tensor | Sequence[int] | int, optional): as in :meth:`forward`.
        """
        pts, maps, _ = self._check_points(points, map_ids)
        valid, base, _ = self._locate(pts)
        self._mark(valid, base, maps, None)

    def observed_mask(self, level: int = -1) -> Tensor:
        """``[num_maps, M]`` bool: the level's lattice vertices marked observed (lattice order)."""
        lvl = self._level(level)
        return self.observed[:, self.vertex_offsets[lvl] : self.vertex_offsets[lvl + 1]]

    def vertex_coords(self, level: int = -1) -> Tensor:
        """``[M, 3]`` positions of the level's lattice vertices, x-major (id = (i * ny + j) * nz + k).

        In hashed mode the lattice is the same; reading its features goes through the hash.
        Vertices of the last layer may lie past ``bounds_max`` (see :meth:`vertex_in_bounds`).
        """
        lvl = self._level(level)
        axes = [
            torch.arange(n, device=self.table.device, dtype=self.table.dtype)
            * self.resolutions[lvl]
            + self.bounds_min[a]
            for a, n in enumerate(self.lattice_shapes[lvl])
        ]
        coords = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        # a vertex on the upper face, lo + n * res in float32, may land a few ulps past
        # bounds_max (0.2 as 0.20000002): it is on the face, and in bounds
        near = (coords - self._hi).abs() <= 1e-4 * self.resolutions[lvl]
        return torch.where(near, self._hi, coords)

    def vertex_in_bounds(self, level: int = -1) -> Tensor:
        """``[M]`` bool: lattice vertices inside the bounds (only those give nonzero features)."""
        coords = self.vertex_coords(level)
        return ((coords >= self._lo) & (coords <= self._hi)).all(-1)

    def vertex_features(self, level: int = -1, map_ids: MapIds = None) -> tuple[Tensor, Tensor]:
        """Features at the level's lattice vertices, and which of them to use.

        The readout of a map for a policy: ``F(z)`` at every vertex ``z`` of
        :meth:`vertex_coords` (all levels, so ``d`` channels), with the mask of vertices that
        are observed and inside the bounds.

        Args:
            level (int): which lattice. Defaults to ``-1`` (the finest).
            map_ids (Tensor | Sequence[int] | int, optional): maps to read. Defaults to ``None``
                (all).

        Returns:
            tuple[Tensor, Tensor]: features ``[K, M, d]`` and mask ``[K, M]`` (bool).
        """
        maps = list(range(self.num_maps)) if map_ids is None else self._map_list(map_ids)
        ids, weights, inside = self._vertex_bags(level)
        offsets = torch.tensor(maps, device=ids.device, dtype=ids.dtype) * self.level_offsets[-1]
        out = TrilinearGather.apply(
            self.table,
            (ids + offsets[:, None, None]).view(-1, 8),
            weights.expand(len(maps), -1, -1).reshape(-1, 8),
            inside.expand(len(maps), -1).reshape(-1),
            self.sparse_grad,
        )
        features = out.view(len(maps), inside.numel(), self.get_out_dim())
        return features, inside & self.observed_mask(level)[maps]

    @torch.no_grad()
    def _vertex_bags(self, level: int) -> tuple[Tensor, Tensor, Tensor]:
        """Map 0's corner rows and weights ``[M * L, 8]`` and the in-bounds mask ``[M]`` of a level's
        vertices, cached: the lattice never moves, and map ``m`` reads rows ``+ m * R``."""
        lvl, where = self._level(level), (self.table.device, self.table.dtype)
        cached = self._vertex_bag_cache.get(lvl)
        if cached is None or cached[0] != where:  # first read, or the table moved (.to())
            valid, base, frac = self._locate(self.vertex_coords(level))
            ids = self._corner_ids(
                base, torch.zeros(1, dtype=torch.long, device=base.device), lattice=False
            )
            cached = (where, (ids, self._corner_weights(frac, valid), valid))
            self._vertex_bag_cache[lvl] = cached
        return cached[1]

    # ------------------------------------------------------------------ map management
    @torch.no_grad()
    def reset_maps(
        self,
        map_ids: MapIds = None,
        values: SparseMap | Sequence[SparseMap | None] | Tensor | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> None:
        """Re-initialise maps; every other map stays bit-identical.

        The rows get a fresh initialisation (zeros, or uniform in ``[-init_scale, init_scale]``),
        then the rows of ``values`` are copied in; the observed masks are cleared, then set from
        ``values``. Gradients and optimiser state are left alone: pair it with
        :meth:`RowSparseAdam.reset_state(map_ids) <sbp_rl.modules.latent_map.row_adam.RowSparseAdam.reset_state>`.

        Args:
            map_ids (Tensor | Sequence[int] | int, optional): maps to reset. Defaults to ``None``
                (all).
            values (SparseMap | Sequence[SparseMap | None] | Tensor, optional): a prior for every
                reset map, one prior (or ``None``: fresh) per map, or full tables
                ``[len(map_ids), R, c]`` (observed masks then stay cleared). Defaults to ``None``
                (fresh maps).

        Keyword Args:
            generator (torch.Generator, optional): random source of the initialisation.
        """
        ids = self._map_list(map_ids)
        if isinstance(values, Tensor):
            expected = (len(ids), *self.table.shape[1:])
            if tuple(values.shape) != expected:
                raise ValueError(f"values must have shape {expected}, got {tuple(values.shape)}.")
            priors: list[SparseMap | None] = [None] * len(ids)
        elif values is None or isinstance(values, SparseMap):
            priors = [values] * len(ids)
        else:
            priors = list(values)
            if len(priors) != len(ids):
                raise ValueError(f"got {len(priors)} priors for {len(ids)} maps.")
        for prior in priors:
            if prior is not None:
                self._check_prior(prior)
        for i, (m, prior) in enumerate(zip(ids, priors, strict=True)):
            slot = self.table.data[m]
            self.observed[m] = False
            if isinstance(values, Tensor):
                slot.copy_(values[i])
                continue
            if self.init_scale > 0:
                slot.uniform_(-self.init_scale, self.init_scale, generator=generator)
            else:
                slot.zero_()
            if prior is None:
                continue
            for lvl in range(self.num_levels):
                rows = prior.rows[lvl].to(slot.device) + self.level_offsets[lvl]
                slot.index_copy_(0, rows, prior.values[lvl].to(slot))
                obs = prior.observed[lvl].to(slot.device) + self.vertex_offsets[lvl]
                self.observed[m].index_fill_(0, obs, True)

    @torch.no_grad()
    def export_sparse(self, map_id: int = 0) -> SparseMap:
        """The observed rows of one map (rows of the observed vertices), as a :class:`SparseMap`."""
        (m,) = self._map_list(map_id)
        rows, values, observed = [], [], []
        for lvl in range(self.num_levels):
            verts = self.observed_mask(lvl)[m].nonzero().flatten()
            if self.hashed:
                r = torch.unique(self._hash_vertices(verts, lvl))
            else:
                r = verts
            rows.append(r)
            values.append(self.table.data[m, r + self.level_offsets[lvl]])  # a copy
            observed.append(verts)
        return SparseMap(self.config, tuple(rows), tuple(values), tuple(observed))

    # ------------------------------------------------------------------ internals
    def _level(self, level: int) -> int:
        if not -self.num_levels <= level < self.num_levels:
            raise IndexError(
                f"level must be in [-{self.num_levels}, {self.num_levels}), got {level}."
            )
        return level % self.num_levels

    def _map_list(self, map_ids: MapIds) -> list[int]:
        if map_ids is None:
            return list(range(self.num_maps))
        if isinstance(map_ids, Tensor):
            ids = map_ids.reshape(-1).tolist()
        elif isinstance(map_ids, int):
            ids = [map_ids]
        else:
            ids = [int(i) for i in map_ids]
        bad = [i for i in ids if not 0 <= i < self.num_maps]
        if bad:
            raise IndexError(f"map_ids must be in [0, {self.num_maps}), got {bad}.")
        return ids

    def _check_points(self, points: Tensor, map_ids: MapIds) -> tuple[Tensor, Tensor, bool]:
        if not isinstance(points, Tensor) or points.dim() not in (2, 3) or points.shape[-1] != 3:
            shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
            raise ValueError(f"points must have shape [K, N, 3] or [N, 3], got {shape}.")
        if self.table.dtype not in (torch.float32, torch.float64):
            raise TypeError(f"table dtype must be float32 or float64, got {self.table.dtype}.")
        squeeze = points.dim() == 2
        if squeeze:
            if map_ids is None and self.num_maps != 1:
                raise ValueError(
                    f"points [N, 3] need an int map_ids with num_maps={self.num_maps} (or pass "
                    "[num_maps, N, 3])."
                )
            points = points[None]
            map_ids = 0 if map_ids is None else map_ids
        device = self.table.device
        if map_ids is None:
            if points.shape[0] != self.num_maps:
                raise ValueError(
                    f"points has {points.shape[0]} rows of maps but num_maps={self.num_maps}; "
                    "pass map_ids to read a subset."
                )
            maps = torch.arange(self.num_maps, device=device)
        elif isinstance(map_ids, Tensor) and map_ids.device.type != "cpu":
            maps = map_ids.reshape(-1).to(device=device, dtype=torch.long)  # unchecked, no sync
        else:
            maps = torch.tensor(self._map_list(map_ids), device=device, dtype=torch.long)
        if maps.numel() != points.shape[0]:
            raise ValueError(
                f"map_ids has {maps.numel()} entries but points has {points.shape[0]} rows of maps."
            )
        return points.to(device=device, dtype=self.table.dtype), maps, squeeze

    def _locate(self, pts: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Validity ``[P]``, voxel index ``[3, L, P]`` (float) and fractions ``[3, L, P]``.

        Axis- and level-major layouts keep every elementwise op contiguous (broadcasting over a
        trailing size-2 or size-3 dim is ~10x slower on CPU); the bags are reordered point-major
        only when the ``[P, L, 8]`` ids and weights are written.
        """
        q = torch.stack(pts.reshape(-1, 3).unbind(-1))  # [3, P] (3x faster than .t().contiguous())
        lo = self._lo[:, None]
        inside = (q >= lo) & (q <= self._hi[:, None])  # NaN compares False
        valid = inside[0] & inside[1] & inside[2]
        q = torch.where(valid, q - lo, 0.0)
        u = q[:, None, :] * self._inv_res[:, None]  # [3, L, P]
        base = torch.minimum(u.floor(), self._max_cell)
        frac = u.sub_(base).clamp_(0.0, 1.0)
        return valid, base, frac

    def _corner_ids(self, base: Tensor, maps: Tensor, *, lattice: bool) -> Tensor:
        """``[P * L, 8]`` row ids (or lattice vertex ids when ``lattice``) of the 8 corners."""
        if lattice or not self.hashed:
            if lattice:
                per_map, level_off = self.vertex_offsets[-1], self._vertex_level_offsets
                dtype = self._vertex_index_dtype
            else:
                per_map, level_off = self.level_offsets[-1], self._row_level_offsets
                dtype = self._index_dtype
            strides = self._strides.to(dtype)  # every partial sum fits in dtype
            t0 = base.to(dtype) * strides
            t1 = t0 + strides
            op = torch.add
            off_axis = 0
        else:
            per_map, level_off = self.level_offsets[-1], self._row_level_offsets
            dtype = self._index_dtype
            b = base.long()  # products with the primes need 64 bits before the mask
            mask = self.table_size - 1
            t0 = ((b * self._primes) & mask).to(dtype)
            t1 = (b.add_(1).mul_(self._primes) & mask).to(dtype)
            if self.spatial_hash == "linear":  # the sum needs its own mask, then the offsets
                return self._linear_corner_ids(t0, t1, maps, mask, level_off, per_map)
            op = torch.bitwise_xor  # offsets are multiples of table_size: add them on one axis
            off_axis = 2
        num_levels, k = base.shape[1], maps.numel()
        offset = level_off[:, None, None] + (maps * per_map)[None, :, None]  # [L, K, 1]
        offset = offset.to(dtype)
        for t in (t0, t1):
            t[off_axis].view(num_levels, k, -1).add_(offset)
        return corner_table(op, t0, t1)

    def _linear_corner_ids(
        self, t0: Tensor, t1: Tensor, maps: Tensor, mask: int, level_off: Tensor, per_map: int
    ) -> Tensor:
        """Corner rows of a linear hash: ``(sum of the masked axis terms) mod T`` plus offsets."""
        num_levels, k = t0.shape[1], maps.numel()
        ids = corner_table(torch.add, t0, t1).bitwise_and_(mask)  # [P * L, 8], sums < 3 T
        offset = level_off[:, None, None] + (maps * per_map)[None, :, None]  # [L, K, 1]
        per_bag = offset.expand(num_levels, k, t0.shape[2] // k).reshape(num_levels, -1)
        return ids.add_(per_bag.t().reshape(-1, 1).to(ids.dtype))

    def _corner_weights(self, frac: Tensor, valid: Tensor) -> Tensor:
        """``[P * L, 8]`` trilinear weights, zero for invalid points."""
        w1 = frac
        w0 = 1.0 - frac
        v = valid.to(frac.dtype)
        w0[0].mul_(v)
        w1[0].mul_(v)
        return corner_table(torch.mul, w0, w1)

    def _mark(self, valid: Tensor, base: Tensor, maps: Tensor, vertex_ids: Tensor | None) -> None:
        if vertex_ids is None:
            vertex_ids = self._corner_ids(base, maps, lattice=True)
        per_point = vertex_ids.view(valid.numel(), -1)
        if not bool(valid.all()):
            per_point = per_point[valid]
        self.observed.view(-1).index_fill_(0, per_point.reshape(-1).long(), True)

    def _hash_vertices(self, verts: Tensor, level: int) -> Tensor:
        """Hash rows (inside the level's table) of lattice vertex ids ``verts``."""
        _, ny, nz = self.lattice_shapes[level]
        ijk = torch.stack((verts // (ny * nz), (verts // nz) % ny, verts % nz))
        h = (ijk * self._primes[:, 0]) & (self.table_size - 1)
        if self.spatial_hash == "linear":
            return (h[0] + h[1] + h[2]) & (self.table_size - 1)
        return h[0] ^ h[1] ^ h[2]

    def _check_prior(self, prior: SparseMap) -> None:
        diff = self.config.differences(prior.config)
        if diff:
            detail = "; ".join(f"{k}: expected {a!r}, found {b!r}" for k, (a, b) in diff.items())
            raise ValueError(f"the prior's grid config does not match this grid: {detail}.")
        if len(prior.rows) != self.num_levels or len(prior.observed) != self.num_levels:
            raise ValueError(f"the prior must have {self.num_levels} levels of rows and vertices.")
        for lvl in range(self.num_levels):
            n = prior.rows[lvl].numel()
            if tuple(prior.values[lvl].shape) != (n, self.features_per_level):
                raise ValueError(
                    f"prior level {lvl}: values must have shape ({n}, {self.features_per_level}), "
                    f"got {tuple(prior.values[lvl].shape)}."
                )
