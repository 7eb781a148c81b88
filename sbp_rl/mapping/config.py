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
    "PATCH_ENCODERS",
    "encoder_identity",
    "grid_config",
    "make_decoder",
    "make_patch_encoder",
    "map_expect",
    "patch_encoder_identity",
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


PATCH_ENCODERS = ("oracle", "efficientnet_lite0")
"""The patch encoders a config names: ``oracle`` (the segmentation's object names embedded by the
text model: ground truth, the upper bound) and ``efficientnet_lite0`` (the pretrained backbone's
features from RGB alone, :class:`~sbp_rl.modules.encoders.efficientnet.EfficientNetPatchEncoder`)."""


def _encoder_kind(encoder: Mapping[str, Any], where: str) -> str:
    kind = encoder.get("type", encoder.get("name"))
    if kind not in PATCH_ENCODERS:
        raise ConfigError(
            f"{where}: the patch encoder must be one of {list(PATCH_ENCODERS)}, got {kind!r}"
        )
    return kind


def _efficientnet_options(encoder: Mapping[str, Any], where: str) -> dict[str, Any]:
    strides = tuple(int(s) for s in (encoder.get("strides") or (16, 32)))
    from sbp_rl.modules.encoders.efficientnet import EfficientNetPatchEncoder

    bad = [s for s in strides if s not in EfficientNetPatchEncoder.CHANNELS]
    if bad or not strides:
        raise ConfigError(
            f"{where}.strides: {list(strides)} must be of {sorted(EfficientNetPatchEncoder.CHANNELS)}"
        )
    size = encoder.get("image_size")
    if size is not None and int(size) < max(strides):
        raise ConfigError(f"{where}.image_size: {size} is smaller than the stride {max(strides)}")
    return {"strides": strides, "image_size": None if size is None else int(size)}


def patch_encoder_identity(
    encoder: DictConfig | Mapping[str, Any], where: str = "encoder"
) -> tuple[str, int]:
    """Name and embedding size of the patch encoder a config group describes (its ``type`` or
    ``name`` of :data:`PATCH_ENCODERS`, with ``strides`` and ``image_size`` for
    ``efficientnet_lite0``), without loading any weights; ``where`` names the group in errors.

    Examples:
        >>> patch_encoder_identity({"type": "efficientnet_lite0", "strides": [8, 16]})
        ('efficientnet-lite0/s8+s16', 152)
        >>> name, dim = patch_encoder_identity({"type": "oracle"})
        >>> name.startswith("oracle-semantic/"), dim
        (True, 384)
    """
    encoder = dict(encoder)
    if _encoder_kind(encoder, where) == "oracle":
        from sbp_rl.modules.encoders.text import TextEncoder

        text = TextEncoder()
        return f"oracle-semantic/{text.name}", text.embed_dim
    from sbp_rl.modules.encoders.efficientnet import EfficientNetPatchEncoder

    options = _efficientnet_options(encoder, where)
    return (
        EfficientNetPatchEncoder.describe(**options),
        sum(EfficientNetPatchEncoder.CHANNELS[s] for s in options["strides"]),
    )


def make_patch_encoder(
    encoder: DictConfig | Mapping[str, Any],
    segmentation_id_map: Mapping[int, Any] | None = None,
    rename: Mapping[str, str] | None = None,
    where: str = "encoder",
) -> nn.Module:
    """The patch encoder a config group describes (see :func:`patch_encoder_identity`): the
    oracle over ``segmentation_id_map`` (``rename``, or else the group's own ``rename``, applied;
    ``patch_size`` and ``pooling`` from the group), or the frozen, pretrained EfficientNet-Lite0
    (``strides``, ``image_size``), which reads RGB alone. The ``encoder`` group a map build
    recorded (``summary.json``'s ``config.encoder``) rebuilds the encoder of its maps.

    Examples:
        >>> enc = make_patch_encoder({"type": "efficientnet_lite0", "strides": [8]})
        >>> enc.name, enc.embed_dim, enc.needs_segmentation
        ('efficientnet-lite0/s8', 40, False)
    """
    encoder = dict(encoder)
    if _encoder_kind(encoder, where) == "oracle":
        from sbp_rl.modules.encoders.patch import OracleSemanticEncoder

        if segmentation_id_map is None:
            raise ConfigError(f"{where}: the oracle encoder needs the env's segmentation ids")
        return OracleSemanticEncoder.from_segmentation_id_map(
            segmentation_id_map,
            dict(encoder.get("rename") or {} if rename is None else rename),
            patch_size=encoder.get("patch_size", 8),
            pooling=encoder.get("pooling", "mean"),
        )
    from sbp_rl.modules.encoders.efficientnet import EfficientNetPatchEncoder

    return EfficientNetPatchEncoder(**_efficientnet_options(encoder, where))


def encoder_identity(mapping: DictConfig | Mapping[str, Any]) -> tuple[str, int]:
    """Name and embedding size of the patch encoder of ``mapping.encoder`` (nothing is loaded):
    :func:`patch_encoder_identity`.

    Examples:
        >>> name, dim = encoder_identity({"encoder": {"type": "oracle"}})
        >>> name.startswith("oracle-semantic/"), dim > 0
        (True, True)
    """
    return patch_encoder_identity(_group(mapping).encoder, "mapping.encoder")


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
