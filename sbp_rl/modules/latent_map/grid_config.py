"""The geometry and storage layout of a latent map grid (:class:`GridConfig`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["HASH_PRIMES", "SPATIAL_HASHES", "GridConfig", "floats3", "same_values"]

# Instant-NGP's spatial-hash primes (Mueller et al. 2022, eq. 4): h(x) = (XOR_i x_i * pi_i) mod T.
HASH_PRIMES = (1, 2654435761, 805459861)
SPATIAL_HASHES = ("xor", "linear")
"""How a hashed level combines the per-axis terms ``x_i * p_i``: XOR (Instant-NGP) or a sum."""
_FLOAT_TOL = 1e-9


def floats3(name: str, value: Sequence[float]) -> tuple[float, float, float]:
    """``value`` as 3 finite floats ``(x, y, z)``, or a ``ValueError`` naming ``name``."""
    vals = tuple(float(v) for v in value)
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{name} must be 3 finite numbers (x, y, z), got {value!r}.")
    return vals  # type: ignore[return-value]


def same_values(a: Any, b: Any) -> bool:
    """Equal, with numbers compared to 1e-9 (relative or absolute) and sequences item by item.

    Examples:
        >>> same_values((0.1 + 0.2, 1), [0.3, 1]), same_values(0.3, 0.31)
        (True, False)
    """
    if isinstance(a, float | int) and isinstance(b, float | int) and not isinstance(a, bool):
        return math.isclose(float(a), float(b), rel_tol=_FLOAT_TOL, abs_tol=_FLOAT_TOL)
    if isinstance(a, tuple | list) and isinstance(b, tuple | list):
        return len(a) == len(b) and all(same_values(x, y) for x, y in zip(a, b, strict=True))
    return a == b


@dataclass(frozen=True)
class GridConfig:
    """The geometry and storage layout of a :class:`HashGridMap` (everything but ``num_maps``).

    Two grids with equal configs have the same rows, vertices and features, so a map exported
    from one can be loaded into the other.

    Args:
        bounds_min (tuple[float, float, float]): lower corner of the box, in metres.
        bounds_max (tuple[float, float, float]): upper corner of the box, in metres.
        resolutions (tuple[float, ...]): voxel size of each level, coarse to fine, in metres.
        features_per_level (int): feature size ``c`` of every level.
        hashed (bool): rows are a spatial hash of the vertex coordinates.
        table_size (int, optional): rows per level when ``hashed``; ``None`` for dense grids.
        spatial_hash (str): the hash of a hashed grid's vertex ``(i, j, k)``: ``"xor"``
            (Instant-NGP's ``(i p0 ^ j p1 ^ k p2) mod T``) or ``"linear"`` (``(i p0 + j p1 + k p2)
            mod T``). Defaults to ``"xor"`` (what files without the field were written with).

    Examples:
        >>> cfg = GridConfig((-1.0, -1.0, 0.0), (1.0, 1.0, 1.0), (0.24, 0.12), 32, False, None)
        >>> cfg.differences(GridConfig((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0), (0.24, 0.12), 32, False, None))
        {'bounds_max': ((1.0, 1.0, 1.0), (1.0, 1.0, 2.0))}
    """

    bounds_min: tuple[float, float, float]
    bounds_max: tuple[float, float, float]
    resolutions: tuple[float, ...]
    features_per_level: int
    hashed: bool
    table_size: int | None
    spatial_hash: str = "xor"

    def __post_init__(self) -> None:
        """Refuse a geometry no grid can have, naming the field (every grid, map file and
        recipe config goes through here)."""
        lo, hi, res = self.bounds_min, self.bounds_max, self.resolutions
        if not all(math.isfinite(v) for v in (*lo, *hi)):
            raise ValueError(f"bounds must be finite, got {lo} and {hi}")
        if not all(h > low for low, h in zip(lo, hi, strict=True)):
            raise ValueError(f"bounds_max {hi} must exceed bounds_min {lo} on every axis")
        if not res or not all(math.isfinite(r) and r > 0 for r in res):
            raise ValueError(f"resolutions must be positive numbers, got {res}")
        if any(b >= a for a, b in zip(res, res[1:], strict=False)):
            raise ValueError(f"resolutions must be strictly decreasing (coarse to fine), got {res}")
        if isinstance(self.features_per_level, bool) or int(self.features_per_level) < 1:
            raise ValueError(f"features_per_level must be >= 1, got {self.features_per_level}")
        t = self.table_size
        if self.hashed and (t is None or t < 1 or t & (t - 1)):
            raise ValueError(f"table_size must be a power of two when hashed, got {t}")
        if self.spatial_hash not in SPATIAL_HASHES:
            raise ValueError(
                f"spatial_hash must be one of {SPATIAL_HASHES}, got {self.spatial_hash!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        """Plain Python values (lists, floats, ints, bools), e.g. for a file or a log."""
        return {
            "bounds_min": list(self.bounds_min),
            "bounds_max": list(self.bounds_max),
            "resolutions": list(self.resolutions),
            "features_per_level": self.features_per_level,
            "hashed": self.hashed,
            "table_size": self.table_size,
            "spatial_hash": self.spatial_hash,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GridConfig:
        """Inverse of :meth:`to_dict`."""
        return cls(
            bounds_min=floats3("bounds_min", data["bounds_min"]),
            bounds_max=floats3("bounds_max", data["bounds_max"]),
            resolutions=tuple(float(r) for r in data["resolutions"]),
            features_per_level=int(data["features_per_level"]),
            hashed=bool(data["hashed"]),
            table_size=None if data["table_size"] is None else int(data["table_size"]),
            spatial_hash=str(data.get("spatial_hash", "xor")),
        )

    @property
    def cells(self) -> tuple[tuple[int, int, int], ...]:
        """Voxels per axis and level: ``ceil(extent / res)`` (tolerant to float noise)."""
        extent = [h - lo for lo, h in zip(self.bounds_min, self.bounds_max, strict=True)]
        return tuple(
            tuple(max(1, math.ceil(e / r - 1e-6)) for e in extent)  # type: ignore[misc]
            for r in self.resolutions
        )

    @property
    def lattice_shapes(self) -> tuple[tuple[int, int, int], ...]:
        """Vertices per axis and level (voxels + 1)."""
        return tuple(tuple(n + 1 for n in c) for c in self.cells)  # type: ignore[misc]

    @property
    def vertices_per_level(self) -> tuple[int, ...]:
        """Lattice vertices per level."""
        return tuple(math.prod(s) for s in self.lattice_shapes)

    @property
    def rows_per_level(self) -> tuple[int, ...]:
        """Table rows per level: ``table_size`` when hashed, else one per lattice vertex."""
        if self.hashed:
            return (int(self.table_size),) * len(self.resolutions)  # type: ignore[arg-type]
        return self.vertices_per_level

    def differences(self, other: GridConfig) -> dict[str, tuple[Any, Any]]:
        """Fields that differ, as ``{name: (self's value, other's value)}`` (floats to 1e-9); the
        hash function of two dense grids does not count (neither hashes)."""
        out = {}
        for name in self.__dataclass_fields__:
            if name == "spatial_hash" and not (self.hashed or other.hashed):
                continue
            a, b = getattr(self, name), getattr(other, name)
            if not same_values(a, b):
                out[name] = (a, b)
        return out
