"""The ``mapping`` config group of the policy recipes: grid, encoder, decoder and map files.

The PPO and BC recipes read offline maps through the same keys (``mapping.map_dir``,
``mapping.map_file``, ``mapping.grid``, ``mapping.encoder``, ``mapping.decoder``); the functions
here turn that group into the grid geometry, the frozen decoder and the map-file paths, and check
the files against them. Every function takes the ``mapping`` group itself (``cfg.mapping``, a
``DictConfig``, or a plain dict of it) and raises :class:`~sbp_rl.runs.ConfigError` naming the
``mapping.*`` key at fault.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn

from sbp_rl.modules.latent_map.grid_config import GridConfig
from sbp_rl.runs import ConfigError, resolve_path

__all__ = [
    "MAP_FILE",
    "check_map_files",
    "encoder_identity",
    "grid_config",
    "make_decoder",
    "map_expect",
    "map_file_name",
    "map_path",
]


def _group(mapping: DictConfig | Mapping[str, Any]) -> DictConfig:
    return mapping if isinstance(mapping, DictConfig) else OmegaConf.create(dict(mapping))


def grid_config(mapping: DictConfig | Mapping[str, Any]) -> GridConfig:
    """The :class:`~sbp_rl.modules.latent_map.hash_grid.GridConfig` of ``mapping.grid``.

    Examples:
        >>> m = {"grid": {"bounds_min": [0, 0, 0], "bounds_max": [1, 1, 1], "resolutions": [0.5],
        ...               "features_per_level": 4, "hashed": False, "table_size": 1024}}
        >>> grid_config(m).resolutions
        (0.5,)
    """
    g = _group(mapping).grid
    try:
        return GridConfig.from_dict(
            {
                "bounds_min": list(g.bounds_min),
                "bounds_max": list(g.bounds_max),
                "resolutions": list(g.resolutions),
                "features_per_level": g.features_per_level,
                "hashed": g.hashed,
                "table_size": g.table_size,
            }
        )
    except (TypeError, ValueError) as err:
        raise ConfigError(f"mapping.grid: {err}") from err


def encoder_identity(mapping: DictConfig | Mapping[str, Any]) -> tuple[str, int]:
    """Name and embedding size of the patch encoder of ``mapping.encoder`` (nothing is loaded).

    Only the oracle-semantic encoder needs no image-model weights, so it is the only type.

    Examples:
        >>> name, dim = encoder_identity({"encoder": {"type": "oracle"}})
        >>> name.startswith("oracle-semantic/"), dim > 0
        (True, True)
    """
    from sbp_rl.modules.encoders.text import TextEncoder

    kind = _group(mapping).encoder.type
    if kind != "oracle":
        raise ConfigError(
            f"mapping.encoder.type must be 'oracle' (the only encoder that needs no image model "
            f"weights), got {kind!r}"
        )
    text = TextEncoder()
    return f"oracle-semantic/{text.name}", text.embed_dim


def make_decoder(mapping: DictConfig | Mapping[str, Any]) -> nn.Module:
    """The frozen decoder ``D_theta`` of ``mapping.decoder``, in eval mode.

    From the decoder file ``mapping.decoder.path`` (:func:`sbp_rl.mapping.save_decoder`), which
    must decode latents of this grid's size (``levels * features_per_level`` of ``mapping.grid``)
    into this encoder's space (``mapping.encoder``; its own architecture replaces
    ``hidden_dim`` / ``num_layers``); without a path, seeded random weights
    (``mapping.decoder.seed``), so that every process builds the same decoder. Whether maps were
    fitted with it is checked by fingerprint (:func:`map_expect`).

    Examples:
        >>> m = {"grid": {"bounds_min": [0, 0, 0], "bounds_max": [1, 1, 1], "resolutions": [0.5],
        ...               "features_per_level": 4, "hashed": False, "table_size": None},
        ...      "encoder": {"type": "oracle"},
        ...      "decoder": {"path": None, "seed": 0, "hidden_dim": 16, "num_layers": 2}}
        >>> decoder = make_decoder(m)
        >>> decoder.in_dim, decoder.training, make_decoder(m).fingerprint() == decoder.fingerprint()
        (4, False, True)
    """
    from sbp_rl.mapping.decoder_file import DecoderFileError, load_decoder
    from sbp_rl.modules.latent_map.decoder import LatentDecoder

    m = _group(mapping)
    grid = grid_config(m)
    name, embed_dim = encoder_identity(m)
    d = m.decoder
    latent_dim = grid.features_per_level * len(grid.resolutions)
    if d.path is None:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(d.seed)
            decoder = LatentDecoder(latent_dim, embed_dim, d.hidden_dim, d.num_layers)
    else:
        path = resolve_path(d.path)
        expect = {"in_dim": latent_dim, "out_dim": embed_dim, "encoder_name": name}
        try:
            decoder = load_decoder(path, expect=expect)
        except FileNotFoundError as err:
            raise ConfigError(f"mapping.decoder.path: no decoder file at {str(path)!r}") from err
        except DecoderFileError as err:
            raise ConfigError(
                f"mapping.decoder.path: {err} (expected from mapping.grid and mapping.encoder)"
            ) from err
    decoder.requires_grad_(False)
    return decoder.eval()


def map_expect(mapping: DictConfig | Mapping[str, Any], decoder: nn.Module) -> dict[str, Any]:
    """What every map file must match (:func:`sbp_rl.mapping.load_map`'s ``expect``): the grid,
    the encoder and the decoder's fingerprint."""
    m = _group(mapping)
    name, embed_dim = encoder_identity(m)
    return {
        **grid_config(m).to_dict(),
        "encoder_name": name,
        "embed_dim": embed_dim,
        "decoder_fingerprint": decoder.fingerprint(),
    }


MAP_FILE = "{split}/scene_{scene_id:03d}.pt"
"""The default ``mapping.map_file`` pattern: what ``recipes/build_maps`` writes under its maps dir."""


def map_file_name(
    mapping: DictConfig | Mapping[str, Any], split: str | None, scene_id: int | None
) -> str:
    """The map file of one scene, relative to ``mapping.map_dir``, from ``mapping.map_file``.

    A task without splits reads split ``"train"``, one without scenes scene 0.

    Examples:
        >>> m = {"map_file": "{split}/scene_{scene_id:03d}.pt"}
        >>> map_file_name(m, "ood", 7), map_file_name(m, None, None)
        ('ood/scene_007.pt', 'train/scene_000.pt')
    """
    split_name = split if split is not None else "train"
    return _group(mapping).map_file.format(split=split_name, scene_id=int(scene_id or 0))


def map_path(
    mapping: DictConfig | Mapping[str, Any], split: str | None, scene_id: int | None
) -> Path:
    """The map file of one scene: ``mapping.map_dir`` (see :func:`sbp_rl.runs.resolve_path`) /
    :func:`map_file_name`.

    Examples:
        >>> m = {"map_dir": "/data/maps", "map_file": "{split}/scene_{scene_id:03d}.pt"}
        >>> map_path(m, "train", 3)
        PosixPath('/data/maps/train/scene_003.pt')
    """
    m = _group(mapping)
    return resolve_path(str(m.map_dir)) / map_file_name(m, split, scene_id)


def check_map_files(
    mapping: DictConfig | Mapping[str, Any],
    paths: Iterable[str | Path],
    split: str | None,
    expect: Mapping[str, Any],
) -> None:
    """Check the map files of one split: all present, and each matching ``expect``.

    Args:
        mapping (DictConfig or Mapping): the ``mapping`` group (its ``map_file`` is named in the
            error).
        paths (iterable of paths): the split's map files.
        split (str, optional): the split (named in the error; ``None`` reads ``"train"``).
        expect (Mapping): what every file must match (:func:`map_expect`).

    Raises:
        ConfigError: naming the first missing files (and how many are missing), or the first
            file that does not match and what differs.

    Examples:
        >>> m = {"map_file": "{split}/scene_{scene_id:03d}.pt"}
        >>> try:
        ...     check_map_files(m, ["/nowhere/train/scene_000.pt"], "train", {})
        ... except ConfigError as err:
        ...     print(str(err).split(";")[0])
        mapping.map_dir: missing map file '/nowhere/train/scene_000.pt' (1 of 1 scenes of split 'train'
    """
    from sbp_rl.mapping.map_file import MapFileError, load_map

    paths = [str(p) for p in paths]
    missing = [p for p in paths if not Path(p).is_file()]
    if missing:
        shown = ", ".join(repr(p) for p in missing[:3])
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise ConfigError(
            f"mapping.map_dir: missing map file {shown}{more} ({len(missing)} of {len(paths)} "
            f"scenes of split {split or 'train'!r}; files follow mapping.map_file="
            f"{_group(mapping).map_file!r})"
        )
    for path in paths:
        try:
            load_map(path, expect=expect)
        except MapFileError as err:
            raise ConfigError(
                f"mapping.map_dir: {err} (the grid comes from mapping.grid, the decoder from "
                "mapping.decoder, the encoder from mapping.encoder)"
            ) from err
