"""Versioned files of sparse maps: the observed rows of one map plus what is needed to trust them.

A file holds one map (one scene): the grid config, the encoder and decoder it was fitted for, and
per level the observed row ids, their values and the observed lattice vertices. It is a plain
``torch.save`` dict of Python values and CPU tensors, read back with ``weights_only=True``, and
written atomically (a temporary file in the same folder, then ``os.replace``)::

    {"format": "sbp-rl/sparse-map", "version": 1,
     "config": {"bounds_min": [x, y, z], "bounds_max": [...], "resolutions": [...],
                "features_per_level": c, "hashed": bool, "table_size": int | None},
     "encoder_name": str, "embed_dim": int, "decoder_fingerprint": str | None,
     "levels": [{"rows": int64 [n], "values": float [n, c], "observed": int64 [m]}, ...]}

Typical use: save each fitted scene with :func:`save_map`; at start-up :func:`load_map` each
scene's file once (checking it against the grid and the expected encoder / decoder) and keep the
returned :class:`~sbp_rl.modules.latent_map.hash_grid.SparseMap` on the grid's device; at every episode reset
``grid.reset_maps([env_id], prior)`` copies it into that env's map slot.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from sbp_rl._io import atomic_torch_save
from sbp_rl.modules.latent_map.grid_config import GridConfig, same_values
from sbp_rl.modules.latent_map.hash_grid import HashGridMap
from sbp_rl.modules.latent_map.sparse_map import SparseMap

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "MapFileError",
    "MapMismatchError",
    "load_map",
    "save_map",
]

FORMAT = "sbp-rl/sparse-map"
FORMAT_VERSION = 1
_META_FIELDS = ("encoder_name", "embed_dim", "decoder_fingerprint")
EXPECT_FIELDS = (*GridConfig.__dataclass_fields__, *_META_FIELDS)


class MapFileError(RuntimeError):
    """A map file cannot be used: unreadable, truncated, corrupt or of an unsupported version."""


class MapMismatchError(MapFileError):
    """A map file is valid but does not match the requested configuration.

    Attributes:
        differences (dict[str, tuple[Any, Any]]): ``{field: (expected, found)}``.
    """

    def __init__(self, path: str | os.PathLike, differences: dict[str, tuple[Any, Any]]) -> None:
        self.differences = differences
        detail = "; ".join(f"{k}: expected {a!r}, found {b!r}" for k, (a, b) in differences.items())
        super().__init__(f"map file {os.fspath(path)!r} does not match: {detail}")


def save_map(
    path: str | os.PathLike,
    source: HashGridMap | SparseMap,
    map_id: int = 0,
    *,
    encoder_name: str,
    embed_dim: int,
    decoder: Any = None,
) -> SparseMap:
    """Write one map's observed rows (see :meth:`HashGridMap.export_sparse`) to ``path``.

    Args:
        path (str | os.PathLike): the file to write (replaced atomically if it exists).
        source (HashGridMap | SparseMap): a grid (its map ``map_id`` is saved) or a sparse map.
        map_id (int): which map of a grid. Defaults to ``0``.

    Keyword Args:
        encoder_name (str): the patch encoder whose embeddings the map was fitted to.
        embed_dim (int): that encoder's embedding size.
        decoder (LatentDecoder | str, optional): the decoder the map was fitted with (or its
            :meth:`~sbp_rl.modules.latent_map.decoder.LatentDecoder.fingerprint`). Defaults to ``None``.

    Returns:
        SparseMap: what was written (CPU tensors, with the metadata filled in).

    Examples:
        >>> import tempfile, torch
        >>> from sbp_rl.modules.latent_map.hash_grid import HashGridMap
        >>> grid = HashGridMap((0, 0, 0), (1, 1, 1), resolutions=(0.5, 0.25), features_per_level=4)
        >>> grid.mark_observed(torch.rand(100, 3))
        >>> with tempfile.TemporaryDirectory() as d:
        ...     _ = save_map(f"{d}/scene.pt", grid, encoder_name="dinov2_vits14", embed_dim=384)
        ...     prior = load_map(f"{d}/scene.pt", expect={"encoder_name": "dinov2_vits14"})
        >>> fresh = HashGridMap.from_config(prior.config, num_maps=4)
        >>> fresh.reset_maps([2], prior)
        >>> torch.equal(fresh.table[2, prior.rows[0]], grid.table[0, prior.rows[0]])
        True
    """
    if not isinstance(encoder_name, str) or not encoder_name:
        raise ValueError(f"encoder_name must be a non-empty string, got {encoder_name!r}.")
    if isinstance(embed_dim, bool) or not isinstance(embed_dim, int) or embed_dim < 1:
        raise ValueError(f"embed_dim must be a positive int, got {embed_dim!r}.")
    if decoder is None or isinstance(decoder, str):
        fingerprint = decoder
    elif callable(getattr(decoder, "fingerprint", None)):
        fingerprint = decoder.fingerprint()
    else:
        raise TypeError(
            f"decoder must be a LatentDecoder, a fingerprint string or None, got {type(decoder)}."
        )
    if isinstance(source, HashGridMap):
        sparse = source.export_sparse(map_id)
    elif isinstance(source, SparseMap):
        sparse = source
    else:
        raise TypeError(f"source must be a HashGridMap or a SparseMap, got {type(source)}.")
    for level, values in enumerate(sparse.values):
        if not bool(torch.isfinite(values).all()):  # refused where it is made, not at the reader
            raise ValueError(
                f"save_map: level {level} of the map for {os.fspath(path)!r} holds NaN or inf "
                "values (a diverged fit?); nothing was written"
            )
    sparse = SparseMap(
        config=sparse.config,
        rows=tuple(_cpu(r) for r in sparse.rows),
        values=tuple(_cpu(v) for v in sparse.values),
        observed=tuple(_cpu(o) for o in sparse.observed),
        encoder_name=encoder_name,
        embed_dim=embed_dim,
        decoder_fingerprint=fingerprint,
    )
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "config": sparse.config.to_dict(),
        "encoder_name": encoder_name,
        "embed_dim": embed_dim,
        "decoder_fingerprint": fingerprint,
        "levels": [
            {"rows": r, "values": v, "observed": o}
            for r, v, o in zip(sparse.rows, sparse.values, sparse.observed, strict=True)
        ],
    }
    atomic_torch_save(payload, Path(path))
    return sparse


def load_map(
    path: str | os.PathLike,
    grid: HashGridMap | None = None,
    map_id: int | None = None,
    *,
    expect: Mapping[str, Any] | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
) -> SparseMap:
    """Read a map file, check it, and optionally write it into a map slot of ``grid``.

    Args:
        path (str | os.PathLike): the file.
        grid (HashGridMap, optional): the grid the map is for; its config must match the file's,
            and the result is moved to its device and dtype. Defaults to ``None``.
        map_id (int, optional): with ``grid``, also copy the map into this slot
            (``grid.reset_maps([map_id], prior)``). Defaults to ``None`` (no copy).

    Keyword Args:
        expect (Mapping[str, Any], optional): further required values, any of
            ``bounds_min, bounds_max, resolutions, features_per_level, hashed, table_size,
            encoder_name, embed_dim, decoder_fingerprint`` (e.g. ``{**config.to_dict(),
            "decoder_fingerprint": decoder.fingerprint()}``). Defaults to ``None``.
        device (torch.device, optional): where to put the tensors (default: the grid's, else CPU).
        dtype (torch.dtype, optional): dtype of the values (default: the grid's, else as saved).

    Returns:
        SparseMap: the map, with its metadata; keep it to re-apply it cheaply.

    Raises:
        FileNotFoundError: no file at ``path``.
        MapFileError: the file is unreadable, truncated, corrupt or of a newer format version.
        MapMismatchError: the file does not match ``grid`` / ``expect``; the message names every
            field that differs with the expected and the found value.
    """
    path = Path(path)
    unknown = sorted(set(expect or ()) - set(EXPECT_FIELDS))
    if unknown:
        raise ValueError(f"unknown expect fields {unknown}; use some of {list(EXPECT_FIELDS)}.")
    if map_id is not None and grid is None:
        raise ValueError("map_id needs a grid to write into.")
    if not path.is_file():
        raise FileNotFoundError(f"no map file at {os.fspath(path)!r}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated zip, bad pickle, foreign objects, ...
        raise MapFileError(
            f"cannot read map file {os.fspath(path)!r} ({type(err).__name__}: {err}); the file is "
            "truncated, corrupt or not an sbp-rl map file"
        ) from err
    sparse = _parse(payload, path)

    expected: dict[str, Any] = {}
    if grid is not None:
        expected.update((k, getattr(grid.config, k)) for k in GridConfig.__dataclass_fields__)
    expected.update(expect or {})
    found = {**sparse.config.__dict__, **{k: getattr(sparse, k) for k in _META_FIELDS}}
    differences = {
        k: (_plain(v), _plain(found[k]))
        for k, v in expected.items()
        if not same_values(_plain(v), _plain(found[k]))
    }
    if differences:
        raise MapMismatchError(path, differences)

    if grid is not None:
        device = grid.table.device if device is None else device
        dtype = grid.table.dtype if dtype is None else dtype
    sparse = sparse.to(device=device, dtype=dtype)
    if map_id is not None:
        grid.reset_maps([map_id], sparse)  # type: ignore[union-attr]
    return sparse


# ---------------------------------------------------------------------- internals
def _cpu(t: Tensor) -> Tensor:
    return t.detach().to("cpu").contiguous()


def _plain(value: Any) -> Any:
    return tuple(value) if isinstance(value, list | tuple) else value


def _parse(payload: Any, path: Path) -> SparseMap:
    """Check the structure of a loaded payload and build the :class:`SparseMap`."""

    def bad(why: str) -> MapFileError:
        return MapFileError(f"map file {os.fspath(path)!r} is corrupt or not an sbp-rl map: {why}")

    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise bad(f"expected a dict with format {FORMAT!r}")
    version = payload.get("version")
    if not isinstance(version, int) or version < 1:
        raise bad(f"invalid format version {version!r}")
    if version > FORMAT_VERSION:
        raise MapFileError(
            f"map file {os.fspath(path)!r} has format version {version}, newer than this sbp-rl "
            f"reads (up to {FORMAT_VERSION}); upgrade sbp-rl"
        )
    try:
        config = GridConfig.from_dict(payload["config"])
        encoder_name, embed_dim = payload["encoder_name"], payload["embed_dim"]
        fingerprint, levels = payload["decoder_fingerprint"], payload["levels"]
    except (KeyError, TypeError, ValueError) as err:
        raise bad(f"missing or invalid metadata ({type(err).__name__}: {err})") from err
    if (
        not isinstance(encoder_name, str)
        or not isinstance(embed_dim, int)
        or isinstance(embed_dim, bool)
        or embed_dim < 1
    ):
        raise bad(f"encoder_name must be a str and embed_dim an int >= 1, got {embed_dim!r}")
    if fingerprint is not None and not isinstance(fingerprint, str):
        raise bad("decoder_fingerprint must be a str or None")
    if not isinstance(levels, list) or len(levels) != len(config.resolutions):
        raise bad(f"expected {len(config.resolutions)} levels")
    rows_out, values_out, observed_out = [], [], []
    c = config.features_per_level
    for lvl, level in enumerate(levels):
        try:
            rows, values, observed = level["rows"], level["values"], level["observed"]
        except (KeyError, TypeError) as err:
            raise bad(f"level {lvl} lacks rows/values/observed") from err
        for name, t, limit in (
            ("rows", rows, config.rows_per_level[lvl]),
            ("observed", observed, config.vertices_per_level[lvl]),
        ):
            if not isinstance(t, Tensor) or t.dtype != torch.int64 or t.dim() != 1:
                raise bad(f"level {lvl} {name} must be a 1-D int64 tensor")
            if t.numel() and (
                int(t[0]) < 0 or int(t[-1]) >= limit or not bool((t[1:] > t[:-1]).all())
            ):
                raise bad(f"level {lvl} {name} must be sorted unique ids in [0, {limit})")
        if (
            not isinstance(values, Tensor)
            or not values.is_floating_point()
            or tuple(values.shape) != (rows.numel(), c)
        ):
            raise bad(f"level {lvl} values must be a float tensor of shape ({rows.numel()}, {c})")
        if not bool(torch.isfinite(values).all()):
            raise bad(f"level {lvl} values hold NaN or inf")
        rows_out.append(rows)
        values_out.append(values)
        observed_out.append(observed)
    return SparseMap(
        config,
        tuple(rows_out),
        tuple(values_out),
        tuple(observed_out),
        encoder_name,
        embed_dim,
        fingerprint,
    )
