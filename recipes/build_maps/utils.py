"""Factories and checks of the build_maps recipe: config validation, env, encoder, grid, reports."""

from __future__ import annotations

import inspect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from omegaconf import DictConfig, OmegaConf

from sbp_rl.envs.registry import task_spec, task_splits
from sbp_rl.errors import ConfigError
from sbp_rl.mapping import DecoderFileError, load_decoder
from sbp_rl.mapping.config import make_patch_encoder, patch_encoder_identity
from sbp_rl.mapping.exemplars import ExemplarFileError, exemplars_beside, load_exemplars
from sbp_rl.modules.encoders.patch import PatchEncoder
from sbp_rl.modules.latent_map.grid_config import GridConfig
from sbp_rl.modules.latent_map.hash_grid import HashGridMap
from sbp_rl.paths import resolve_path
from sbp_rl.runs import check_known_keys, check_values


@dataclass(frozen=True)
class PlannedScene:
    """One scene of the run: its id, its group (``"pretrain"`` or ``"new"``) and its map slot."""

    scene_id: int
    group: str
    slot: int


@dataclass(frozen=True)
class Plan:
    """What the run will do, derived from the config by :func:`check_config`."""

    scenes: tuple[PlannedScene, ...]
    scene_kwargs: bool  # the task takes split / scene_id (else a scene id is a reset seed)
    grid_config: GridConfig
    encoder_name: str
    embed_dim: int

    def group(self, name: str) -> tuple[PlannedScene, ...]:
        return tuple(s for s in self.scenes if s.group == name)


# --------------------------------------------------------------------------------------------- #
# Config checks
# --------------------------------------------------------------------------------------------- #
def _int_list(name: str, value: Any) -> list[int]:
    values = list(value) if value is not None else []
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in values):
        raise ConfigError(f"{name} must be a list of non-negative ints, got {values!r}")
    if len(set(values)) != len(values):
        raise ConfigError(f"{name} lists a scene twice: {values!r}")
    return values


def make_grid_config(cfg: DictConfig) -> GridConfig:
    """The grid geometry of ``cfg.grid`` (checked by building a one-map grid on the meta device)."""
    g = cfg.grid
    try:
        config = GridConfig.from_dict(
            {
                "bounds_min": list(g.bounds_min),
                "bounds_max": list(g.bounds_max),
                "resolutions": list(g.resolutions),
                "features_per_level": g.features_per_level,
                "hashed": g.hashed,
                "table_size": g.table_size if g.hashed else None,
                "spatial_hash": g.spatial_hash,
            }
        )
        HashGridMap.from_config(config, init_scale=0.0, device="meta")
    except ValueError as err:
        raise ConfigError(f"grid: {err}") from err
    return config


def init_parameters(cls: type) -> set[str]:
    """The keyword names ``cls(...)`` takes, following ``**kwargs`` up the class hierarchy (a
    task that subclasses another and forwards ``**kwargs`` takes its parent's ``scene_id``)."""
    names: set[str] = set()
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        params = inspect.signature(init).parameters
        names.update(n for n, p in params.items() if p.kind is not p.VAR_KEYWORD)
        if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
            break
    return names


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _span(cfg: DictConfig, key: str) -> tuple[float, float]:
    """``[lo, hi]`` at ``key``: two finite numbers, ``lo <= hi``."""
    span = OmegaConf.select(cfg, key)
    pair = list(span) if OmegaConf.is_list(span) else []
    if len(pair) != 2 or not all(map(_number, pair)) or pair[0] > pair[1]:
        raise ConfigError(f"{key} must be [lo, hi], two finite numbers with lo <= hi, got {span!r}")
    return float(pair[0]), float(pair[1])


def check_config(cfg: DictConfig) -> Plan:
    """Check everything that can be checked without building a scene; return the run's plan.

    Raises:
        ConfigError: naming the key and the problem (unknown task, missing scene, incompatible
            or unreadable decoder file, bad scan or grid settings).
    """
    check_known_keys(cfg, "build_maps")
    check_values(
        cfg,
        {
            "fit.pretrain_steps": (int, 0, None),
            "fit.new_steps": (int, 0, None),
            "fit.batch_size": (int, 1, None),
            "decoder.hidden_dim": (int, 1, None),
            "decoder.num_layers": (int, 1, None),
            "scan.num_views": (int, 1, None),
            "dataset.min_valid_fraction": (float, 0.0, 1.0),
            "scan.target_jitter": (float, 0.0, None),
        },
    )
    for key in ("fit.grid_lr", "fit.decoder_lr", "dataset.far"):  # strictly positive
        value = OmegaConf.select(cfg, key)
        if not _number(value) or value <= 0:
            raise ConfigError(f"{key} must be a finite number > 0, got {value!r}")
    if _span(cfg, "scan.radius")[0] <= 0:
        raise ConfigError(f"scan.radius must lie above 0 m, got {list(cfg.scan.radius)}")
    low, high = _span(cfg, "scan.elevation_deg")
    if low < -90 or high > 90:
        raise ConfigError(f"scan.elevation_deg must lie in [-90, 90], got {[low, high]}")
    _span(cfg, "scan.azimuth_deg")
    task = cfg.env.task
    params = init_parameters(task_spec(task, "env.task").cls)
    scene_kwargs = "scene_id" in params and "split" in params

    pretrain = _int_list("scenes.pretrain_ids", cfg.scenes.pretrain_ids)
    new = _int_list("scenes.new_ids", cfg.scenes.new_ids)
    both = sorted(set(pretrain) & set(new))
    if both:
        raise ConfigError(f"scenes {both} are in both scenes.pretrain_ids and scenes.new_ids")
    if not pretrain and not new:
        raise ConfigError("no scenes: scenes.pretrain_ids and scenes.new_ids are both empty")
    splits = task_splits(task) if scene_kwargs else None
    if splits is not None and cfg.env.split not in splits:
        raise ConfigError(
            f"env.split must be one of {sorted(splits)} for {task}, got {cfg.env.split!r}"
        )
    valid = splits[cfg.env.split] if splits is not None else None
    if valid is not None:
        missing = [s for s in pretrain + new if s not in valid]
        if missing:
            raise ConfigError(
                f"scenes {missing} do not exist in split {cfg.env.split!r} of {task} (it holds scene ids "
                f"{min(valid)}..{max(valid)})"
            )

    encoder_name, embed_dim = patch_encoder_identity(cfg.encoder)
    if cfg.encoder.name == "oracle" and cfg.env.image_size < cfg.encoder.patch_size:
        raise ConfigError(
            f"env.image_size ({cfg.env.image_size}) is smaller than encoder.patch_size ({cfg.encoder.patch_size})"
        )
    if not 0.0 < cfg.query.min_fraction <= 1.0:
        raise ConfigError(f"query.min_fraction must be in (0, 1], got {cfg.query.min_fraction}")
    grid_config = make_grid_config(cfg)
    latent_dim = len(grid_config.resolutions) * grid_config.features_per_level

    if cfg.decoder.load:
        if pretrain:
            raise ConfigError(
                f"decoder.load reuses a pre-trained decoder, so there is no pre-training: set "
                f"scenes.pretrain_ids=[] (got {pretrain}) and list the scenes in scenes.new_ids"
            )
        try:
            load_decoder(
                resolve_path(cfg.decoder.load),
                expect={
                    "in_dim": latent_dim,
                    "out_dim": embed_dim,
                    "encoder_name": encoder_name,
                    "resolutions": grid_config.resolutions,
                    "features_per_level": grid_config.features_per_level,
                },
            )
        except (FileNotFoundError, DecoderFileError) as err:
            raise ConfigError(f"decoder.load: {err}") from err
        if not uses_text(cfg) and cfg.query.objects:
            path = exemplars_path(cfg)
            try:
                names, _ = load_exemplars(path, encoder_name)
            except FileNotFoundError as err:
                raise ConfigError(f"query.exemplars: no exemplar file at {str(path)!r}") from err
            except ExemplarFileError as err:
                raise ConfigError(f"query.exemplars: {err}") from err
            lacking = [n for n in cfg.query.objects if n not in names]
            if lacking:
                raise ConfigError(f"query.exemplars: {str(path)!r} has no queries for {lacking}")
    elif not pretrain:
        raise ConfigError(
            "scenes.pretrain_ids is empty and decoder.load is null: nothing trains the decoder"
        )

    s = cfg.scan
    if not 0 <= s.held_out_views < s.num_views:
        raise ConfigError(
            f"scan.held_out_views must be in [0, scan.num_views={s.num_views}), got {s.held_out_views}"
        )
    if cfg.query.top_k < 1:
        raise ConfigError(f"query.top_k must be >= 1, got {cfg.query.top_k}")
    scenes = tuple(PlannedScene(sid, "pretrain", i) for i, sid in enumerate(pretrain)) + tuple(
        PlannedScene(sid, "new", i) for i, sid in enumerate(new)
    )
    drawn = cfg.pictures.scene_ids
    if drawn is not None:
        unknown = sorted(set(_int_list("pictures.scene_ids", drawn)) - {p.scene_id for p in scenes})
        if unknown:
            raise ConfigError(f"pictures.scene_ids {unknown} are not scenes of this run")
    if cfg.logger.backend not in (None, "", "csv", "wandb", "tensorboard"):
        raise ConfigError(
            f"logger.backend must be csv, wandb, tensorboard or empty, got {cfg.logger.backend!r}"
        )
    check_values(
        cfg,
        {"logger.log_interval": (int, 1, None), "dataset.max_excluded_fraction": (float, 0.0, 1.0)},
        optional=["dataset.max_excluded_fraction"],
    )
    return Plan(scenes, scene_kwargs, grid_config, encoder_name, embed_dim)


# --------------------------------------------------------------------------------------------- #
# Env, scenes and encoder
# --------------------------------------------------------------------------------------------- #
def make_env(cfg: DictConfig, plan: Plan):
    """A CPU ManiSkillEnv in ``obs_mode="state"`` whose sensor cameras render at the scan size."""
    from sbp_rl.envs import ManiSkillEnv

    sensors: dict[str, Any] = {"width": cfg.env.image_size, "height": cfg.env.image_size}
    if cfg.env.fov is not None:
        sensors["fov"] = float(cfg.env.fov)
    kwargs = {"split": cfg.env.split} if plan.scene_kwargs else {}
    return ManiSkillEnv(
        cfg.env.task, obs_mode="state", sim_backend="cpu", sensor_configs=sensors, **kwargs
    )


def reset_scene(env, plan: Plan, scene_id: int, seed: int) -> None:
    """Put ``env`` into scene ``scene_id`` (``options["scene_id"]``, or the reset seed itself)."""
    if plan.scene_kwargs:
        env.unwrapped.reset(seed=seed, options={"scene_id": scene_id})
    else:
        env.unwrapped.reset(seed=scene_id)


def make_encoder(cfg: DictConfig, env) -> PatchEncoder:
    """The patch encoder of ``encoder.name``: the oracle over the env's segmentation ids (names
    renamed by ``encoder.rename``), or the pretrained EfficientNet-Lite0 (RGB only)."""
    rename = OmegaConf.to_container(cfg.encoder.rename) if cfg.encoder.rename else {}
    return make_patch_encoder(cfg.encoder, env.unwrapped.segmentation_id_map, rename)


def uses_text(cfg: DictConfig) -> bool:
    """Whether the encoder's space is the text model's (the oracle: objects queried by name);
    else by exemplars (:mod:`sbp_rl.mapping.exemplars`)."""
    return cfg.encoder.name == "oracle"


def exemplars_path(cfg: DictConfig):
    """The exemplar file a run with ``decoder.load`` reads: ``query.exemplars``, or the one
    beside the loaded decoder."""
    if cfg.query.exemplars:
        return resolve_path(cfg.query.exemplars)
    return exemplars_beside(resolve_path(cfg.decoder.load))


def object_names(cfg: DictConfig, actors: Sequence[str]) -> dict[str, str]:
    """Query name -> actor name, for every ``query.objects`` entry; fails naming unknown objects."""
    rename = OmegaConf.to_container(cfg.encoder.rename) if cfg.encoder.rename else {}
    out, unknown = {}, []
    for name in cfg.query.objects:
        matches = [a for a in actors if rename.get(a, a) == name]
        if not matches:
            unknown.append(name)
        else:
            out[name] = matches[0]
    if unknown:
        known = sorted({rename.get(a, a) for a in actors})
        raise ConfigError(
            f"query.objects {unknown} are not objects of {cfg.env.task}; it has {known}"
        )
    return out


# --------------------------------------------------------------------------------------------- #
# Reports
# --------------------------------------------------------------------------------------------- #
def _cell(value: Any) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4f}"
    return str(value)


def format_table(rows: list[dict[str, Any]]) -> str:
    """A plain-text table of ``rows`` (same keys in every row)."""
    if not rows:
        return ""
    keys = list(rows[0])
    cells = [[_cell(r[k]) for k in keys] for r in rows]
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    line = lambda values: "  ".join(v.rjust(w) for v, w in zip(values, widths, strict=True))  # noqa: E731
    return "\n".join([line(keys), line(["-" * w for w in widths]), *(line(c) for c in cells)])


def slug(text: str) -> str:
    """A file-name-safe form of a name (``"red cube"`` -> ``"red_cube"``)."""
    return "".join(ch if ch.isalnum() else "_" for ch in text).strip("_")
