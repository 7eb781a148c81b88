"""Camera geometry in ManiSkill's conventions: back-projection, projection, patch grids, masks.

Conventions (those of ManiSkill 3 and SAPIEN):

* ``intrinsic_cv`` ``[..., 3, 3]``: OpenCV intrinsics ``K`` in pixels. Pixel ``(u, v)`` (column,
  row) covers ``[u, u + 1) x [v, v + 1)`` in continuous image coordinates, so its centre is
  ``(u + 0.5, v + 0.5)``.
* ``extrinsic_cv`` ``[..., 3, 4]``: world -> camera in OpenCV axes (x right, y down, z forward).
* ``cam2world_gl`` ``[..., 4, 4]``: camera -> world in OpenGL axes (x right, y up, looking along
  -z); ``inv([extrinsic_cv; 0 0 0 1]) == cam2world_gl @ diag(1, -1, -1, 1)``.
* ``depth`` ``[..., H, W, 1]``: distance along the optical axis (camera z); integer tensors are
  millimetres (ManiSkill's int16), floating tensors metres. ``0`` means no hit.
* ``segmentation`` ``[..., H, W, 1]``: per-pixel actor/link id (``per_scene_id``).

A pixel with depth ``Z`` back-projects to ``x = R K^-1 [u + 0.5, v + 0.5, 1]^T Z + t``, with
``(R, t)`` the camera -> world pose in OpenCV axes. Every function is batched over leading
dimensions (the camera matrices broadcast against the image's leading dimensions), uses torch
only and runs on the device of its inputs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = [
    "Backprojection",
    "Projection",
    "backproject",
    "backproject_depth",
    "backproject_patches",
    "cam2world_cv",
    "depth_to_metres",
    "gather_patches",
    "in_bounds_mask",
    "patch_centres",
    "pixel_centres",
    "project",
    "segmentation_mask",
    "valid_depth_mask",
    "world2cam_cv",
]

# OpenGL camera axes -> OpenCV camera axes (flip y and z).
_GL_TO_CV = (1.0, -1.0, -1.0)


class Backprojection(NamedTuple):
    """World points and their validity, per pixel or per patch.

    Attributes:
        points (Tensor): ``[..., H, W, 3]`` (or ``[..., h, w, 3]``) world coordinates in metres;
            zero where ``valid`` is false.
        valid (Tensor): ``[..., H, W]`` (or ``[..., h, w]``) bool.
    """

    points: Tensor
    valid: Tensor


class Projection(NamedTuple):
    """World points seen by a camera.

    Attributes:
        uv (Tensor): ``[..., N, 2]`` continuous pixel coordinates ``(u, v)``; the pixel index is
            ``floor(uv)``, pixel centres are at ``index + 0.5``.
        depth (Tensor): ``[..., N]`` camera z in metres (negative behind the camera).
        in_view (Tensor): ``[..., N]`` bool: finite, in front of the camera (``depth > near``)
            and, when ``image_size`` was given, inside the image.
    """

    uv: Tensor
    depth: Tensor
    in_view: Tensor


def _float_dtype(*tensors: Tensor | None) -> torch.dtype:
    dtype = torch.float32
    for t in tensors:
        if t is not None and t.is_floating_point():
            dtype = torch.promote_types(dtype, t.dtype)
    return dtype


def _check_matrix(name: str, m: Tensor, rows: Sequence[int], cols: int) -> None:
    if not isinstance(m, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(m).__name__}")
    if m.ndim < 2 or m.shape[-2] not in rows or m.shape[-1] != cols:
        want = " or ".join(f"[..., {r}, {cols}]" for r in rows)
        raise ValueError(f"{name} must have shape {want}, got {list(m.shape)}")


def _check_image(name: str, x: Tensor) -> None:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim < 3 or x.shape[-1] != 1:
        raise ValueError(
            f"{name} must have shape [..., H, W, 1] (channels-last, as ManiSkill returns it), "
            f"got {list(x.shape)}"
        )


def _one_pose(extrinsic_cv: Tensor | None, cam2world_gl: Tensor | None) -> None:
    if (extrinsic_cv is None) == (cam2world_gl is None):
        raise ValueError("pass exactly one of extrinsic_cv or cam2world_gl")


def cam2world_cv(
    *, extrinsic_cv: Tensor | None = None, cam2world_gl: Tensor | None = None
) -> Tensor:
    """The camera -> world pose in OpenCV camera axes, from either of ManiSkill's poses.

    Args:
        extrinsic_cv (Tensor, optional): ``[..., 3, 4]`` (or ``[..., 4, 4]``) world -> camera,
            OpenCV axes.
        cam2world_gl (Tensor, optional): ``[..., 4, 4]`` (or ``[..., 3, 4]``) camera -> world,
            OpenGL axes.

    Pass exactly one of them.

    Returns:
        Tensor: ``[..., 4, 4]`` rigid transform, floating dtype of the input (at least float32).

    Examples:
        >>> gl = torch.eye(4)
        >>> cam2world_cv(cam2world_gl=gl).diagonal().tolist()
        [1.0, -1.0, -1.0, 1.0]
        >>> ext = torch.eye(4)[:3]
        >>> ext[:, 3] = torch.tensor([1.0, 2.0, 3.0])
        >>> cam2world_cv(extrinsic_cv=ext)[:3, 3].tolist()
        [-1.0, -2.0, -3.0]
    """
    _one_pose(extrinsic_cv, cam2world_gl)
    if extrinsic_cv is not None:
        _check_matrix("extrinsic_cv", extrinsic_cv, (3, 4), 4)
        m = extrinsic_cv.to(_float_dtype(extrinsic_cv))
        rot_t = m[..., :3, :3].transpose(-1, -2)
        trans = -(rot_t @ m[..., :3, 3:4])
    else:
        _check_matrix("cam2world_gl", cam2world_gl, (3, 4), 4)
        m = cam2world_gl.to(_float_dtype(cam2world_gl))
        flip = torch.tensor(_GL_TO_CV, device=m.device, dtype=m.dtype)
        rot_t = m[..., :3, :3] * flip
        trans = m[..., :3, 3:4]
    out = torch.zeros(*m.shape[:-2], 4, 4, device=m.device, dtype=m.dtype)
    out[..., :3, :3] = rot_t
    out[..., :3, 3:4] = trans
    out[..., 3, 3] = 1.0
    return out


def world2cam_cv(
    *, extrinsic_cv: Tensor | None = None, cam2world_gl: Tensor | None = None
) -> Tensor:
    """The world -> camera transform in OpenCV camera axes (the inverse of :func:`cam2world_cv`).

    Args:
        extrinsic_cv (Tensor, optional): ``[..., 3, 4]`` world -> camera, OpenCV axes.
        cam2world_gl (Tensor, optional): ``[..., 4, 4]`` camera -> world, OpenGL axes.

    Pass exactly one of them.

    Returns:
        Tensor: ``[..., 4, 4]``.

    Examples:
        >>> gl = torch.eye(4)
        >>> gl[:3, 3] = torch.tensor([0.0, 0.0, 2.0])
        >>> (world2cam_cv(cam2world_gl=gl)[:3, 3] + 0.0).tolist()
        [0.0, 0.0, 2.0]
    """
    _one_pose(extrinsic_cv, cam2world_gl)
    if extrinsic_cv is not None:
        _check_matrix("extrinsic_cv", extrinsic_cv, (3, 4), 4)
        m = extrinsic_cv.to(_float_dtype(extrinsic_cv))
        out = torch.zeros(*m.shape[:-2], 4, 4, device=m.device, dtype=m.dtype)
        out[..., :3, :] = m[..., :3, :]
        out[..., 3, 3] = 1.0
        return out
    c2w = cam2world_cv(cam2world_gl=cam2world_gl)
    rot_t = c2w[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(c2w)
    out[..., :3, :3] = rot_t
    out[..., :3, 3:4] = -(rot_t @ c2w[..., :3, 3:4])
    out[..., 3, 3] = 1.0
    return out


def depth_to_metres(depth: Tensor, *, depth_scale: float | None = None) -> Tensor:
    """Convert depth to metres: integer tensors are millimetres, floating tensors metres.

    Args:
        depth (Tensor): depth of any shape.
        depth_scale (float, optional): metres per unit, overriding the dtype rule. Defaults to
            ``0.001`` for integer dtypes and ``1.0`` for floating ones.

    Returns:
        Tensor: same shape, float32 (or the input's wider floating dtype).

    Examples:
        >>> depth_to_metres(torch.tensor([0, 1500], dtype=torch.int16)).tolist()
        [0.0, 1.5]
    """
    out = depth.to(_float_dtype(depth))
    if depth_scale is not None:
        return out * depth_scale
    # Dividing keeps whole millimetres exact where multiplying by 1e-3 would round.
    return out if depth.is_floating_point() else out / 1000.0


def valid_depth_mask(depth: Tensor, far: float | None = None) -> Tensor:
    """True where a depth (in metres) is a real hit: finite, ``> 0`` and, if given, ``<= far``.

    Args:
        depth (Tensor): depth in metres, any shape.
        far (float, optional): largest depth kept. Defaults to no limit.

    Returns:
        Tensor: bool, same shape.

    Examples:
        >>> d = torch.tensor([0.0, float("nan"), float("inf"), 0.5, 3.0])
        >>> valid_depth_mask(d, far=2.0).tolist()
        [False, False, False, True, False]
    """
    valid = torch.isfinite(depth) & (depth > 0)
    if far is not None:
        valid &= depth <= far
    return valid


def segmentation_mask(segmentation: Tensor, ids: Tensor | Sequence[int]) -> Tensor:
    """True where a pixel's segmentation id is one of ``ids`` (e.g. the robot's link ids).

    Args:
        segmentation (Tensor): ``[..., H, W, 1]`` integer ids.
        ids (Tensor or sequence of int): 1-D ids.

    Returns:
        Tensor: ``[..., H, W]`` bool.

    Examples:
        >>> seg = torch.tensor([[1, 16], [18, 3]]).reshape(2, 2, 1)
        >>> segmentation_mask(seg, torch.tensor([1, 2, 3])).tolist()
        [[True, False], [False, True]]
    """
    _check_image("segmentation", segmentation)
    if segmentation.is_floating_point() or segmentation.dtype == torch.bool:
        raise TypeError(f"segmentation must be an integer tensor, got {segmentation.dtype}")
    ids = torch.as_tensor(ids, device=segmentation.device)
    if ids.ndim != 1:
        raise ValueError(f"ids must be 1-D, got shape {list(ids.shape)}")
    seg, ids = segmentation[..., 0].long(), ids.long()
    if ids.numel() == 0:
        return torch.zeros_like(seg, dtype=torch.bool)
    lo, hi = (int(x) for x in torch.aminmax(ids))
    if lo < 0 or hi >= 1 << 20:  # the table is for small non-negative ids (e.g. link ids)
        return torch.isin(seg, ids)
    # A lookup table, 4x faster than torch.isin: rows 0..hi hold the ids; row hi + 1 (larger ids)
    # and row -1 (negative ids, after clamping) stay False.
    table = torch.zeros(hi + 3, dtype=torch.bool, device=seg.device)
    table[ids] = True
    return table[seg.clamp(-1, hi + 1)]


def in_bounds_mask(
    points: Tensor,
    bounds_min: Tensor | Sequence[float],
    bounds_max: Tensor | Sequence[float],
) -> Tensor:
    """True where a point lies inside the axis-aligned box ``[bounds_min, bounds_max]`` (inclusive).

    Args:
        points (Tensor): ``[..., 3]``.
        bounds_min (Tensor or sequence of float): ``[3]`` (or broadcastable ``[..., 3]``).
        bounds_max (Tensor or sequence of float): ``[3]`` (or broadcastable ``[..., 3]``).

    Returns:
        Tensor: ``[...]`` bool; NaN points are out of bounds.

    Examples:
        >>> p = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
        >>> in_bounds_mask(p, [-1, -1, -1], [1, 1, 1]).tolist()
        [True, False]
    """
    lo = torch.as_tensor(bounds_min, device=points.device, dtype=points.dtype)
    hi = torch.as_tensor(bounds_max, device=points.device, dtype=points.dtype)
    for name, b in (("bounds_min", lo), ("bounds_max", hi)):
        if b.ndim < 1 or b.shape[-1] != points.shape[-1]:
            raise ValueError(
                f"{name} must have shape [{points.shape[-1]}] (or [..., {points.shape[-1]}]), "
                f"got {list(b.shape)}"
            )
    return ((points >= lo) & (points <= hi)).all(dim=-1)


def pixel_centres(
    height: int,
    width: int,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
) -> Tensor:
    """Continuous coordinates ``(u + 0.5, v + 0.5)`` of every pixel centre.

    Args:
        height (int): image height ``H``.
        width (int): image width ``W``.
        device (torch.device, optional): output device.
        dtype (torch.dtype, optional): output dtype. Defaults to float32.

    Returns:
        Tensor: ``[H, W, 2]``, last dim ``(u, v)`` (column, row).

    Examples:
        >>> pixel_centres(2, 3)[1, 2].tolist()
        [2.5, 1.5]
    """
    return _grid_of(*_pixel_axes(height, width, device, dtype))


def _pixel_axes(height: int, width: int, device, dtype) -> tuple[Tensor, Tensor]:
    """``u`` ``[W]`` and ``v`` ``[H]`` of the pixel centres."""
    dtype = dtype or torch.float32
    u = torch.arange(width, device=device, dtype=dtype) + 0.5
    v = torch.arange(height, device=device, dtype=dtype) + 0.5
    return u, v


def _grid_of(u: Tensor, v: Tensor) -> Tensor:
    """``[len(v), len(u), 2]`` coordinates ``(u, v)`` of every pair."""
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack((uu, vv), dim=-1)


def _cell_edges(size: int, cells: int, name: str) -> tuple[list[int], list[int]]:
    if not 1 <= cells <= size:
        raise ValueError(f"{name} must be in [1, {size}] for an image of that size, got {cells}")
    starts = [(i * size) // cells for i in range(cells)]
    ends = [((i + 1) * size) // cells for i in range(cells)]
    return starts, ends


def _check_grid(grid: Sequence[int]) -> tuple[int, int]:
    if len(grid) != 2 or not all(isinstance(g, int) and g >= 1 for g in grid):
        raise ValueError(f"grid must be two positive ints (h, w), got {grid!r}")
    return int(grid[0]), int(grid[1])


def patch_centres(
    height: int,
    width: int,
    grid: Sequence[int],
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
) -> Tensor:
    """Continuous pixel coordinates of the centre of each cell of an ``h x w`` patch grid.

    The image is split into ``h`` rows of cells with edges ``floor(i * H / h)`` (and likewise for
    columns), so the cells partition the pixels exactly; when ``H`` is a multiple of ``h`` every
    cell is ``H / h`` pixels tall and its centre is ``(i + 0.5) * H / h``. This is the split a
    ViT sees after resizing the image to ``(h * p, w * p)``, up to under a pixel of rounding.

    Args:
        height (int): image height ``H``.
        width (int): image width ``W``.
        grid (tuple of int): ``(h, w)`` patch rows and columns.
        device (torch.device, optional): output device.
        dtype (torch.dtype, optional): output dtype. Defaults to float32.

    Returns:
        Tensor: ``[h, w, 2]``, last dim ``(u, v)``.

    Examples:
        >>> patch_centres(4, 6, (2, 3))[1, 2].tolist()
        [5.0, 3.0]
    """
    return _grid_of(*_patch_axes(height, width, grid, device, dtype))


def _patch_axes(
    height: int, width: int, grid: Sequence[int], device, dtype
) -> tuple[Tensor, Tensor]:
    """``u`` ``[w]`` and ``v`` ``[h]`` of the patch-cell centres (see :func:`patch_centres`)."""
    h, w = _check_grid(grid)
    dtype = dtype or torch.float32
    rs, re = _cell_edges(height, h, "grid[0]")
    cs, ce = _cell_edges(width, w, "grid[1]")
    u = torch.tensor([(a + b) / 2 for a, b in zip(cs, ce, strict=True)], device=device, dtype=dtype)
    v = torch.tensor([(a + b) / 2 for a, b in zip(rs, re, strict=True)], device=device, dtype=dtype)
    return u, v


def gather_patches(x: Tensor, grid: Sequence[int]) -> tuple[Tensor, Tensor]:
    """Group the pixels of the trailing ``[H, W]`` dims of ``x`` by patch-grid cell.

    The cells are those of :func:`patch_centres`. Each cell holds ``L = lh * lw`` slots, with
    ``lh``, ``lw`` the tallest cell's height and the widest cell's width; when ``H`` or ``W`` is not a multiple of the grid some cells are one row or column
    smaller, and their spare slots (repeats of an edge pixel) are flagged false in the returned
    mask.

    Args:
        x (Tensor): ``[..., H, W]``.
        grid (tuple of int): ``(h, w)``.

    Returns:
        tuple[Tensor, Tensor]: ``cells`` ``[..., h, w, L]`` (same dtype as ``x``; a view of ``x``
        where the layout allows, so do not write to it) and ``real`` ``[h, w, L]`` bool, false on
        padding slots.

    Examples:
        >>> x = torch.arange(16).reshape(4, 4)
        >>> cells, real = gather_patches(x, (2, 2))
        >>> cells[0, 1].tolist(), bool(real.all())
        ([2, 3, 6, 7], True)
        >>> cells, real = gather_patches(torch.arange(3).reshape(1, 3), (1, 2))
        >>> cells.tolist(), real.tolist()
        ([[[0, 0], [1, 2]]], [[[True, False], [True, True]]])
    """
    h, w = _check_grid(grid)
    if x.ndim < 2:
        raise ValueError(f"x must have shape [..., H, W], got {list(x.shape)}")
    height, width = x.shape[-2], x.shape[-1]
    if height % h == 0 and width % w == 0 and height >= h and width >= w:  # equal cells: a view
        lh, lw = height // h, width // w
        cells = x.unflatten(-1, (w, lw)).unflatten(-3, (h, lh)).transpose(-3, -2)
        real = torch.ones(h, w, lh * lw, dtype=torch.bool, device=x.device)
        return cells.reshape(*x.shape[:-2], h, w, lh * lw), real
    rows, row_real = _cell_index(height, h, "grid[0]", x.device)
    cols, col_real = _cell_index(width, w, "grid[1]", x.device)
    lh, lw = rows.shape[1], cols.shape[1]
    g = x.index_select(-2, rows.reshape(-1)).index_select(-1, cols.reshape(-1))
    g = g.reshape(*x.shape[:-2], h, lh, w, lw).movedim(-3, -2)
    cells = g.reshape(*x.shape[:-2], h, w, lh * lw)
    real = (row_real[:, None, :, None] & col_real[None, :, None, :]).reshape(h, w, lh * lw)
    return cells, real


def _cell_index(size: int, cells: int, name: str, device) -> tuple[Tensor, Tensor]:
    starts, ends = _cell_edges(size, cells, name)
    longest = max(e - s for s, e in zip(starts, ends, strict=True))
    s = torch.tensor(starts, device=device)[:, None]
    e = torch.tensor(ends, device=device)[:, None]
    idx = s + torch.arange(longest, device=device)
    real = idx < e
    return torch.minimum(idx, e - 1), real


def _unproject(u: Tensor, v: Tensor, z: Tensor, intrinsic_cv: Tensor, c2w: Tensor) -> Tensor:
    """World points ``[..., P, Q, 3]`` of the pixels ``(u_q, v_p)`` (``u`` ``[Q]``, ``v`` ``[P]``)
    at depths ``z`` ``[..., P, Q]``, for matrices ``[..., 3|4, 3|4]``."""
    k_inv, info = torch.linalg.inv_ex(intrinsic_cv)
    if bool((info != 0).any()):
        raise ValueError(
            "intrinsic_cv is singular (e.g. all zeros: a camera whose parameters were not set); "
            f"got {intrinsic_cv.reshape(-1, 3, 3)[0].tolist()}"
        )
    cols = (c2w[..., :3, :3] @ k_inv).mT  # rows: the columns of R K^-1
    cols = cols[..., None, None, :, :]
    # R K^-1 [u, v, 1] = u c0 + v c1 + c2: two broadcast products, no per-pixel matrix product.
    rays = cols[..., 0, :] * u[:, None] + (cols[..., 1, :] * v[:, None, None] + cols[..., 2, :])
    return torch.addcmul(c2w[..., None, None, :3, 3], rays, z[..., None])


def backproject_depth(
    depth: Tensor,
    intrinsic_cv: Tensor,
    *,
    extrinsic_cv: Tensor | None = None,
    cam2world_gl: Tensor | None = None,
    depth_scale: float | None = None,
) -> Tensor:
    """Back-project every pixel to a world point, with no masking.

    ``x = R K^-1 [u + 0.5, v + 0.5, 1]^T Z + t``. Invalid depths (0, NaN, inf) give meaningless
    points; use :func:`backproject` for points with a validity mask.

    Args:
        depth (Tensor): ``[..., H, W, 1]``; integer = millimetres, floating = metres.
        intrinsic_cv (Tensor): ``[..., 3, 3]``, broadcast against ``depth``'s leading dims.
        extrinsic_cv (Tensor, optional): ``[..., 3, 4]`` world -> camera (OpenCV).
        cam2world_gl (Tensor, optional): ``[..., 4, 4]`` camera -> world (OpenGL).
        depth_scale (float, optional): metres per depth unit (see :func:`depth_to_metres`).

    Pass exactly one of ``extrinsic_cv`` and ``cam2world_gl``.

    Returns:
        Tensor: ``[..., H, W, 3]`` world points.

    Examples:
        >>> K = torch.tensor([[2.0, 0.0, 2.0], [0.0, 2.0, 2.0], [0.0, 0.0, 1.0]])
        >>> depth = torch.full((4, 4, 1), 1000, dtype=torch.int16)  # 1 m
        >>> pts = backproject_depth(depth, K, extrinsic_cv=torch.eye(4)[:3])
        >>> pts.shape, pts[..., 2].unique().tolist(), pts[0, 0].tolist()
        (torch.Size([4, 4, 3]), [1.0], [-0.75, -0.75, 1.0])
    """
    _check_image("depth", depth)
    _check_matrix("intrinsic_cv", intrinsic_cv, (3,), 3)
    c2w = cam2world_cv(extrinsic_cv=extrinsic_cv, cam2world_gl=cam2world_gl)
    dtype = _float_dtype(intrinsic_cv, c2w, depth)
    z = depth_to_metres(depth[..., 0], depth_scale=depth_scale).to(dtype)
    u, v = _pixel_axes(depth.shape[-3], depth.shape[-2], depth.device, dtype)
    k = intrinsic_cv.to(device=depth.device, dtype=dtype)
    return _unproject(u, v, z, k, c2w.to(device=depth.device, dtype=dtype))


def _pixel_valid(
    z: Tensor,
    segmentation: Tensor | None,
    exclude_ids: Tensor | Sequence[int] | None,
    far: float | None,
) -> Tensor:
    valid = valid_depth_mask(z, far)
    if exclude_ids is not None:
        if segmentation is None:
            raise ValueError("exclude_ids needs segmentation")
        _check_image("segmentation", segmentation)
        if segmentation.shape[-3:-1] != z.shape[-2:]:
            raise ValueError(
                f"segmentation must have shape [..., {z.shape[-2]}, {z.shape[-1]}, 1] like "
                f"depth, got {list(segmentation.shape)}"
            )
        valid = valid & ~segmentation_mask(segmentation, exclude_ids)
    return valid


def backproject(
    depth: Tensor,
    intrinsic_cv: Tensor,
    *,
    extrinsic_cv: Tensor | None = None,
    cam2world_gl: Tensor | None = None,
    segmentation: Tensor | None = None,
    exclude_ids: Tensor | Sequence[int] | None = None,
    far: float | None = None,
    bounds_min: Tensor | Sequence[float] | None = None,
    bounds_max: Tensor | Sequence[float] | None = None,
    depth_scale: float | None = None,
) -> Backprojection:
    """Back-project every pixel and flag the usable ones.

    A pixel is valid when its depth is finite, ``> 0`` and ``<= far``; its id is not in
    ``exclude_ids``; and its point lies in ``[bounds_min, bounds_max]``.

    Args:
        depth (Tensor): ``[..., H, W, 1]``; integer = millimetres, floating = metres.
        intrinsic_cv (Tensor): ``[..., 3, 3]``.
        extrinsic_cv (Tensor, optional): ``[..., 3, 4]`` world -> camera (OpenCV).
        cam2world_gl (Tensor, optional): ``[..., 4, 4]`` camera -> world (OpenGL).
        segmentation (Tensor, optional): ``[..., H, W, 1]`` integer ids; needed with
            ``exclude_ids``.
        exclude_ids (Tensor or sequence of int, optional): 1-D ids whose pixels are dropped
            (e.g. the robot's links).
        far (float, optional): largest depth kept, in metres. Defaults to no limit.
        bounds_min (Tensor or sequence of float, optional): ``[3]`` lower corner of the box
            points must lie in (world frame). Both bounds or neither.
        bounds_max (Tensor or sequence of float, optional): ``[3]`` upper corner.
        depth_scale (float, optional): metres per depth unit (see :func:`depth_to_metres`).

    Pass exactly one of ``extrinsic_cv`` and ``cam2world_gl``.

    Returns:
        Backprojection: ``points`` ``[..., H, W, 3]`` (zero where invalid) and ``valid``
        ``[..., H, W]``.

    Examples:
        >>> K = torch.tensor([[2.0, 0.0, 1.0], [0.0, 2.0, 1.0], [0.0, 0.0, 1.0]])
        >>> depth = torch.tensor([[0, 500], [1000, 9000]], dtype=torch.int16).reshape(2, 2, 1)
        >>> seg = torch.tensor([[16, 3], [16, 16]]).reshape(2, 2, 1)
        >>> out = backproject(depth, K, extrinsic_cv=torch.eye(4)[:3], segmentation=seg,
        ...                   exclude_ids=[3], far=5.0)
        >>> out.valid.tolist()
        [[False, False], [True, False]]
        >>> out.points[1, 0].tolist()
        [-0.25, 0.25, 1.0]
    """
    if (bounds_min is None) != (bounds_max is None):
        raise ValueError("pass both bounds_min and bounds_max, or neither")
    points = backproject_depth(
        depth,
        intrinsic_cv,
        extrinsic_cv=extrinsic_cv,
        cam2world_gl=cam2world_gl,
        depth_scale=depth_scale,
    )
    z = depth_to_metres(depth[..., 0], depth_scale=depth_scale)
    valid = _pixel_valid(z, segmentation, exclude_ids, far)
    if bounds_min is not None:
        valid = valid & in_bounds_mask(points, bounds_min, bounds_max)
    shape = torch.broadcast_shapes(points.shape[:-1], valid.shape)
    points, valid = points.expand(*shape, 3), valid.expand(shape)
    return Backprojection(points.masked_fill(~valid[..., None], 0.0), valid)


def backproject_patches(
    depth: Tensor,
    intrinsic_cv: Tensor,
    grid: Sequence[int],
    *,
    extrinsic_cv: Tensor | None = None,
    cam2world_gl: Tensor | None = None,
    segmentation: Tensor | None = None,
    exclude_ids: Tensor | Sequence[int] | None = None,
    far: float | None = None,
    bounds_min: Tensor | Sequence[float] | None = None,
    bounds_max: Tensor | Sequence[float] | None = None,
    min_valid_fraction: float = 0.5,
    max_excluded_fraction: float = 0.0,
    depth_scale: float | None = None,
) -> Backprojection:
    """One world point per cell of an ``h x w`` patch grid, from the cell's valid pixels.

    Pixel validity is that of :func:`backproject` (depth, excluded ids, bounds). A patch is
    valid when at least ``min_valid_fraction`` of its pixels (and at least one) are valid; its
    point is the patch-centre ray (:func:`patch_centres`) at the **median depth of its valid
    pixels** (the lower median for an even count, so it is always one pixel's depth), and that
    point must itself be in bounds. The median keeps a patch that straddles a depth edge on the
    surface most of its valid pixels see rather than in the gap between two surfaces, and the
    fraction rule stops a patch half covered by the robot from getting a background point at a
    depth the robot hides.

    Args:
        depth (Tensor): ``[..., H, W, 1]``; integer = millimetres, floating = metres.
        intrinsic_cv (Tensor): ``[..., 3, 3]``.
        grid (tuple of int): ``(h, w)`` patch rows and columns (a patch encoder's
            ``patch_grid(H, W)``).
        extrinsic_cv (Tensor, optional): ``[..., 3, 4]`` world -> camera (OpenCV).
        cam2world_gl (Tensor, optional): ``[..., 4, 4]`` camera -> world (OpenGL).
        segmentation (Tensor, optional): ``[..., H, W, 1]`` integer ids.
        exclude_ids (Tensor or sequence of int, optional): 1-D ids whose pixels are invalid.
        far (float, optional): largest depth kept, in metres.
        bounds_min (Tensor or sequence of float, optional): ``[3]`` lower corner.
        bounds_max (Tensor or sequence of float, optional): ``[3]`` upper corner.
        min_valid_fraction (float): fraction of a patch's pixels that must be valid, in
            ``[0, 1]``. Defaults to ``0.5``.
        max_excluded_fraction (float): largest fraction of a patch's pixels that may be of an
            ``exclude_ids`` id, in ``[0, 1]``. A patch encoder's embedding is pooled over all of
            a patch's pixels, so the target of a patch that shows some robot mixes the robot in
            (and a learnt encoder's patch token cannot be re-pooled without them): by default any
            excluded pixel drops the patch. Defaults to ``0.0``.
        depth_scale (float, optional): metres per depth unit (see :func:`depth_to_metres`).

    Returns:
        Backprojection: ``points`` ``[..., h, w, 3]`` (zero where invalid) and ``valid``
        ``[..., h, w]``.

    Examples:
        >>> K = torch.tensor([[2.0, 0.0, 2.0], [0.0, 2.0, 2.0], [0.0, 0.0, 1.0]])
        >>> depth = torch.full((4, 4, 1), 2000, dtype=torch.int16)
        >>> depth[:2, :2] = 0  # top-left patch has no depth
        >>> depth[2, 2] = 0  # bottom-right patch keeps 3 of 4 pixels
        >>> out = backproject_patches(depth, K, (2, 2), extrinsic_cv=torch.eye(4)[:3])
        >>> out.valid.tolist()
        [[False, True], [True, True]]
        >>> out.points[1, 1].tolist()
        [1.0, 1.0, 2.0]
    """
    _check_image("depth", depth)
    _check_matrix("intrinsic_cv", intrinsic_cv, (3,), 3)
    if not 0.0 <= min_valid_fraction <= 1.0:
        raise ValueError(f"min_valid_fraction must be in [0, 1], got {min_valid_fraction}")
    if not 0.0 <= max_excluded_fraction <= 1.0:
        raise ValueError(f"max_excluded_fraction must be in [0, 1], got {max_excluded_fraction}")
    if (bounds_min is None) != (bounds_max is None):
        raise ValueError("pass both bounds_min and bounds_max, or neither")
    h, w = _check_grid(grid)
    c2w = cam2world_cv(extrinsic_cv=extrinsic_cv, cam2world_gl=cam2world_gl)
    dtype = _float_dtype(intrinsic_cv, c2w, depth)
    k = intrinsic_cv.to(device=depth.device, dtype=dtype)
    c2w = c2w.to(device=depth.device, dtype=dtype)
    z = depth_to_metres(depth[..., 0], depth_scale=depth_scale).to(dtype)
    valid = _pixel_valid(z, segmentation, exclude_ids, far)
    if bounds_min is not None:
        u, v = _pixel_axes(depth.shape[-3], depth.shape[-2], depth.device, dtype)
        valid = valid & in_bounds_mask(_unproject(u, v, z, k, c2w), bounds_min, bounds_max)

    z_cells, real = gather_patches(z, (h, w))
    valid_cells, _ = gather_patches(valid, (h, w))
    valid_cells = valid_cells & real
    count = valid_cells.sum(dim=-1)
    size = real.sum(dim=-1)
    patch_valid = (count > 0) & (count >= min_valid_fraction * size)
    if exclude_ids is not None and max_excluded_fraction < 1.0:
        excluded, _ = gather_patches(segmentation_mask(segmentation, exclude_ids), (h, w))
        shown = (excluded & real).sum(dim=-1)
        patch_valid = patch_valid & (shown <= max_excluded_fraction * size)
    z_patch = torch.where(valid_cells, z_cells, torch.nan).nanmedian(dim=-1).values
    z_patch = torch.where(patch_valid, z_patch, 1.0)

    u, v = _patch_axes(depth.shape[-3], depth.shape[-2], (h, w), depth.device, dtype)
    points = _unproject(u, v, z_patch, k, c2w)
    if bounds_min is not None:
        patch_valid = patch_valid & in_bounds_mask(points, bounds_min, bounds_max)
    shape = torch.broadcast_shapes(points.shape[:-1], patch_valid.shape)
    points, patch_valid = points.expand(*shape, 3), patch_valid.expand(shape)
    return Backprojection(points.masked_fill(~patch_valid[..., None], 0.0), patch_valid)


def project(
    points: Tensor,
    intrinsic_cv: Tensor,
    *,
    extrinsic_cv: Tensor | None = None,
    cam2world_gl: Tensor | None = None,
    image_size: Sequence[int] | None = None,
    near: float = 0.0,
) -> Projection:
    """Project world points into a camera (the inverse of back-projection).

    A pixel centre back-projected with :func:`backproject_depth` projects to ``index + 0.5``.

    Args:
        points (Tensor): ``[..., N, 3]`` world points; the camera matrices ``[..., 3, 3]``
            broadcast against the leading dims before ``N``.
        intrinsic_cv (Tensor): ``[..., 3, 3]``.
        extrinsic_cv (Tensor, optional): ``[..., 3, 4]`` world -> camera (OpenCV).
        cam2world_gl (Tensor, optional): ``[..., 4, 4]`` camera -> world (OpenGL).
        image_size (tuple of int, optional): ``(H, W)``; when given, ``in_view`` also requires
            ``0 <= u < W`` and ``0 <= v < H``.
        near (float): smallest camera z counted as in view, in metres. Defaults to ``0.0``.

    Pass exactly one of ``extrinsic_cv`` and ``cam2world_gl``.

    Returns:
        Projection: ``uv`` ``[..., N, 2]``, ``depth`` ``[..., N]``, ``in_view`` ``[..., N]``.

    Examples:
        >>> K = torch.tensor([[2.0, 0.0, 2.0], [0.0, 2.0, 2.0], [0.0, 0.0, 1.0]])
        >>> pts = torch.tensor([[-0.75, -0.75, 1.0], [0.0, 0.0, -1.0], [5.0, 0.0, 1.0]])
        >>> out = project(pts, K, extrinsic_cv=torch.eye(4)[:3], image_size=(4, 4))
        >>> out.uv[0].tolist(), out.depth.tolist(), out.in_view.tolist()
        ([0.5, 0.5], [1.0, -1.0, 1.0], [True, False, False])
    """
    if points.ndim < 2 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape [..., N, 3], got {list(points.shape)}")
    _check_matrix("intrinsic_cv", intrinsic_cv, (3,), 3)
    w2c = world2cam_cv(extrinsic_cv=extrinsic_cv, cam2world_gl=cam2world_gl)
    dtype = _float_dtype(points, intrinsic_cv, w2c)
    p = points.to(dtype)
    k = intrinsic_cv.to(device=p.device, dtype=dtype)[..., None, :, :]
    w2c = w2c.to(device=p.device, dtype=dtype)[..., None, :, :]
    cam = (w2c[..., :3, :3] @ p[..., None])[..., 0] + w2c[..., :3, 3]
    pix = (k @ cam[..., None])[..., 0]
    z = cam[..., 2]
    uv = pix[..., :2] / pix[..., 2:3]
    in_view = (z > near) & torch.isfinite(uv).all(dim=-1)
    if image_size is not None:
        height, width = image_size
        u, v = uv[..., 0], uv[..., 1]
        in_view &= (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return Projection(uv, z, in_view)
