"""The ``mapping`` config group of the policy recipes: grid, encoder, decoder and map files.

The PPO and BC recipes read offline maps through the same keys (``mapping.map_dir``,
``mapping.map_file``, ``mapping.grid``, ``mapping.encoder``, ``mapping.decoder``); the functions
here turn that group into the grid geometry, the frozen decoder and what every map file must
match (the files themselves: :class:`~sbp_rl.mapping.map_set.MapSet`). Every function takes the ``mapping`` group itself (``cfg.mapping``, a
``DictConfig``, or a plain dict of it) and raises :class:`~sbp_rl.errors.ConfigError` naming the
``mapping.*`` key at fault.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn

from sbp_rl.errors import ConfigError
from sbp_rl.modules.latent_map.grid_config import GridConfig
from sbp_rl.paths import resolve_path

__all__ = [
    "encoder_identity",
    "grid_config",
    "make_decoder",
    "map_expect",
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
                "spatial_hash": g.get("spatial_hash", "xor"),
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
