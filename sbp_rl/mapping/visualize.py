"""Pictures of maps: PCA colours of decoded features, similarity heat maps, PNG views and PLY clouds.

The PNGs are matplotlib 3D scatters of the vertices (one panel per viewpoint), drawn off-screen
through a :class:`matplotlib.figure.Figure` (no pyplot state). The PLY files are written here, in
binary little-endian or ASCII, and open in MeshLab, CloudCompare or Open3D. Every file is written
atomically (a temporary file in the same folder, then ``os.replace``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from sbp_rl._io import atomic_write

__all__ = ["pca_colors", "render_points_png", "similarity_colors", "write_ply"]

DEFAULT_VIEWPOINTS = ((35.0, -60.0), (35.0, 30.0), (85.0, -90.0))
"""``(elevation, azimuth)`` in degrees of the three default panels: two obliques and a top view."""
_MARKER_COLORS = ("cyan", "lime", "magenta", "white")


def _check_points(coords: Tensor, colors: Tensor | None = None) -> None:
    if not isinstance(coords, Tensor) or coords.ndim != 2 or coords.shape[-1] != 3:
        raise ValueError(
            f"coords must have shape [M, 3], got {getattr(coords, 'shape', type(coords))}"
        )
    if colors is not None and (colors.ndim != 2 or tuple(colors.shape) != (coords.shape[0], 3)):
        raise ValueError(f"colors must have shape [{coords.shape[0]}, 3], got {list(colors.shape)}")


def pca_colors(features: Tensor, *, quantile: float = 0.01) -> Tensor:
    """RGB colours from the first three principal components of ``features``.

    Each component is centred between its ``quantile`` and ``1 - quantile`` quantiles and all are
    divided by the widest such range, so the first component spans ``[0, 1]`` and weaker ones
    (noise, when the features hold fewer than three directions) stay near grey instead of being
    stretched; values outside are clipped. Component signs are fixed so that each component's
    largest loading is positive, so the same features always get the same colours.

    Args:
        features (Tensor): ``[M, k]`` (``M >= 1``).

    Keyword Args:
        quantile (float): tail share clipped on each side, in ``[0, 0.5)``. Defaults to ``0.01``.

    Returns:
        Tensor: float32 ``[M, 3]`` in ``[0, 1]`` (components missing for ``k < 3`` are ``0.5``).

    Examples:
        >>> x = torch.randn(100, 8, generator=torch.Generator().manual_seed(0))
        >>> rgb = pca_colors(x)
        >>> rgb.shape, bool(rgb.min() >= 0 and rgb.max() <= 1)
        (torch.Size([100, 3]), True)
    """
    if features.ndim != 2 or features.shape[0] < 1:
        raise ValueError(f"features must have shape [M, k] with M >= 1, got {list(features.shape)}")
    if not 0 <= quantile < 0.5:
        raise ValueError(f"quantile must be in [0, 0.5), got {quantile}")
    x = features.detach().double().cpu()
    x = x - x.mean(0)
    _, vectors = torch.linalg.eigh(x.T @ x)
    vectors = vectors.flip(-1)[:, :3]  # descending eigenvalues
    rows = vectors.abs().argmax(0)
    vectors = vectors * vectors[rows, torch.arange(vectors.shape[1])].sign()
    comps = x @ vectors
    lo = torch.quantile(comps, quantile, dim=0)
    hi = torch.quantile(comps, 1 - quantile, dim=0)
    scale = (hi - lo).max().clamp_min(1e-12)  # one scale: weak components stay near grey
    rgb = (0.5 + (comps - (lo + hi) / 2) / scale).clamp(0, 1)
    out = torch.full((x.shape[0], 3), 0.5, dtype=torch.float64)
    out[:, : rgb.shape[1]] = rgb
    return out.float()


def similarity_colors(
    values: Tensor, *, cmap: str = "inferno", vmin: float | None = None, vmax: float | None = None
) -> Tensor:
    """Colours of a scalar per point (e.g. query similarity) through a matplotlib colormap.

    Args:
        values (Tensor): ``[M]``.

    Keyword Args:
        cmap (str): a matplotlib colormap name. Defaults to ``"inferno"``.
        vmin (float, optional): value mapped to the colormap's start. Defaults to ``values.min()``.
        vmax (float, optional): value mapped to its end. Defaults to ``values.max()``.

    Returns:
        Tensor: float32 ``[M, 3]`` in ``[0, 1]``.

    Examples:
        >>> similarity_colors(torch.tensor([0.0, 1.0]), cmap="gray").tolist()
        [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]
    """
    from matplotlib import colormaps

    v = values.detach().double().cpu().reshape(-1)
    lo = vmin if vmin is not None else (float(v.min()) if v.numel() else 0.0)
    hi = vmax if vmax is not None else (float(v.max()) if v.numel() else 1.0)
    t = ((v - lo) / max(hi - lo, 1e-12)).clamp(0, 1).numpy()
    return torch.from_numpy(colormaps[cmap](t)[:, :3]).float()


def render_points_png(
    path: str | os.PathLike,
    coords: Tensor,
    colors: Tensor,
    *,
    viewpoints: Sequence[tuple[float, float]] = DEFAULT_VIEWPOINTS,
    point_size: float = 8.0,
    title: str | None = None,
    markers: Mapping[str, Tensor] | None = None,
    panel_inches: float = 3.0,
    dpi: int = 100,
) -> Path:
    """Save a PNG of coloured points seen from several viewpoints, one panel each.

    Args:
        path (str | os.PathLike): the PNG to write.
        coords (Tensor): ``[M, 3]`` positions, metres.
        colors (Tensor): ``[M, 3]`` RGB in ``[0, 1]``.

    Keyword Args:
        viewpoints (Sequence[tuple[float, float]]): ``(elevation, azimuth)`` in degrees per panel.
            Defaults to :data:`DEFAULT_VIEWPOINTS`.
        point_size (float): marker area in points^2. Defaults to ``8``.
        title (str, optional): figure title. Defaults to ``None``.
        markers (Mapping[str, Tensor], optional): label -> ``[3]`` position drawn on top as a
            large cross, named in a legend (e.g. a localisation result and the true position).
            Defaults to ``None``.
        panel_inches (float): size of each panel. Defaults to ``3``.
        dpi (int): resolution. Defaults to ``100``.

    Returns:
        Path: ``path``.

    Examples:
        >>> import tempfile
        >>> pts = torch.rand(50, 3, generator=torch.Generator().manual_seed(0))
        >>> with tempfile.TemporaryDirectory() as d:
        ...     out = render_points_png(f"{d}/points.png", pts, pca_colors(pts), viewpoints=[(30, 45)])
        ...     print(out.name, out.stat().st_size > 1000)
        points.png True
    """
    from matplotlib.figure import Figure

    _check_points(coords, colors)
    if not viewpoints:
        raise ValueError("viewpoints must hold at least one (elevation, azimuth) pair")
    xyz = coords.detach().double().cpu().numpy()
    rgb = colors.detach().double().cpu().clamp(0, 1).numpy()
    fig = Figure(
        figsize=(panel_inches * len(viewpoints), panel_inches + (0.3 if title else 0)), dpi=dpi
    )
    lo, hi = (xyz.min(0), xyz.max(0)) if len(xyz) else (np.zeros(3), np.ones(3))
    extent = np.maximum(hi - lo, 1e-3)
    for i, (elev, azim) in enumerate(viewpoints):
        ax = fig.add_subplot(1, len(viewpoints), i + 1, projection="3d", computed_zorder=False)
        ax.scatter(
            xyz[:, 0],
            xyz[:, 1],
            xyz[:, 2],
            c=rgb,
            s=point_size,
            marker="s",
            linewidths=0,
            depthshade=False,
        )
        for j, (label, pos) in enumerate((markers or {}).items()):
            p = pos.detach().double().cpu().reshape(3).numpy()
            ax.scatter(
                [p[0]],
                [p[1]],
                [p[2]],
                c=_MARKER_COLORS[j % len(_MARKER_COLORS)],
                s=60,
                marker="X",
                edgecolors="black",
                linewidths=0.8,
                depthshade=False,
                label=label,
            )
        if markers and i == 0:
            ax.legend(loc="upper left", fontsize=7, frameon=False)
        ax.view_init(elev=elev, azim=azim)
        ax.set_xlim(lo[0], lo[0] + extent[0])
        ax.set_ylim(lo[1], lo[1] + extent[1])
        ax.set_zlim(lo[2], lo[2] + extent[2])
        ax.set_box_aspect(tuple(extent))
        ax.set_axis_off()
    if title:
        fig.suptitle(title, fontsize=9)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.92 if title else 1, wspace=0)
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi), ".png.tmp")


def write_ply(
    path: str | os.PathLike, coords: Tensor, colors: Tensor, *, binary: bool = True
) -> Path:
    """Write coloured points as a PLY file (float32 ``x y z``, uint8 ``red green blue``).

    Args:
        path (str | os.PathLike): the file to write.
        coords (Tensor): ``[M, 3]`` positions.
        colors (Tensor): ``[M, 3]`` RGB in ``[0, 1]`` (rounded to 0-255).

    Keyword Args:
        binary (bool): binary little-endian (compact) or ASCII. Defaults to ``True``.

    Returns:
        Path: ``path``.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     out = write_ply(f"{d}/map.ply", torch.zeros(2, 3), torch.ones(2, 3), binary=False)
        ...     print(out.read_text().splitlines()[-1])
        0 0 0 255 255 255
    """
    _check_points(coords, colors)
    xyz = coords.detach().cpu().float().numpy()
    rgb = (colors.detach().cpu().double().clamp(0, 1) * 255).round().to(torch.uint8).numpy()
    header = (
        "ply\n"
        f"format {'binary_little_endian' if binary else 'ascii'} 1.0\n"
        f"element vertex {len(xyz)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        "end_header\n"
    )

    def write(tmp: str) -> None:
        with open(tmp, "xb") as f:
            f.write(header.encode("ascii"))
            if binary:
                rows = np.empty(len(xyz), dtype=[("p", "<f4", 3), ("c", "u1", 3)])
                rows["p"], rows["c"] = xyz, rgb
                f.write(rows.tobytes())
            else:
                lines = (
                    " ".join(f"{v:.6g}" for v in p) + " " + " ".join(str(int(c)) for c in col)
                    for p, col in zip(xyz, rgb, strict=True)
                )
                f.write(("\n".join(lines) + ("\n" if len(xyz) else "")).encode("ascii"))
            f.flush()
            os.fsync(f.fileno())

    return atomic_write(path, write, ".ply.tmp")
