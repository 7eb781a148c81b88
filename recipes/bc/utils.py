"""What is the BC recipe's own: its config checks (demonstrations, maps, methods) and its eval
env.

The data and the policy come from the library (:mod:`sbp_rl.train.bc_data`,
:mod:`sbp_rl.train.bc_policy`), built from the same config groups.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from omegaconf import DictConfig
from tensordict.utils import NestedKey

from sbp_rl import keys as _keys
from sbp_rl.envs.config import DEPTH_OBS_MODES, RGB_OBS_MODES
from sbp_rl.errors import ConfigError
from sbp_rl.mapping.config import grid_config, make_decoder
from sbp_rl.mapping.map_set import MapSet
from sbp_rl.modules.points.registry import AGGREGATORS
from sbp_rl.runs import SEED_MAX, check_known_keys, check_seed_list, check_values
from sbp_rl.train.bc_data import (
    demo_meta,
    key_path,
    policy_camera,
    required_obs,
    uses_depth,
    uses_image,
)
from sbp_rl.train.eval_files import BC_METHODS
from sbp_rl.train.models import check_semantic_heads
from sbp_rl.train.scene_maps import check_maps, eval_splits, scene_ids

# ------------------------------------------------------------------------------------------------
# Config checks: everything that can be wrong is found before the data, a model or an env exists
# ------------------------------------------------------------------------------------------------

RESUME_GROUPS = ("seed", "env", "data", "mapping", "model", "loss", "optim")
"""Config groups that must not change when a run resumes (the step count may)."""
ADDED_KEYS = {
    "model.image.pool_size": 2,
    "model.map_token.normalize": False,
    "model.map_token.centroids": 0,
    "model.map_token.centroid_scale": 10.0,
    "model.map_token.learn_queries": True,
    "model.map_token.queries": [],
    "model.map_token.centroid_lattice": None,
    "model.map_token.centroid_origin": None,
    "model.map_token.centroid_first": None,
    "mapping.encoder.strides": [8, 16, 32],
    "mapping.encoder.image_size": None,
    "model.image.type": "small_cnn",
    "model.image.hidden_dim": 256,
    "model.image.image_size": None,
}
"""Keys newer than some checkpoints, with the value those runs had in effect (a resume of such a
run is compared as if the checkpoint held them)."""


def _check_demos(cfg: DictConfig) -> None:
    h5_path, meta, shapes = demo_meta(cfg)
    where = f"data.path: {str(h5_path.with_suffix('.json'))!r}"
    env_id = (meta.get("env_info") or {}).get("env_id")
    if env_id is None:
        raise ConfigError(
            f"{where} has no env_info.env_id (ManiSkill's RecordEpisode writes it): which task "
            "the demonstrations are of cannot be checked"
        )
    if env_id != cfg.env.env_id:
        raise ConfigError(
            f"data.path: the demonstrations are of {env_id!r}, env.env_id is {cfg.env.env_id!r}"
        )
    unknown = [ep.get("episode_id") for ep in meta["episodes"] if ep.get("control_mode") is None]
    if unknown:
        raise ConfigError(
            f"{where}: episodes {unknown[:10]} name no control_mode, so what their actions mean "
            "cannot be checked against env.control_mode"
        )
    modes = {ep["control_mode"] for ep in meta["episodes"]}
    if modes != {cfg.env.control_mode}:
        raise ConfigError(
            f"data.path: the demonstrations use control_mode {sorted(modes)}, env.control_mode is "
            f"{cfg.env.control_mode!r} (the policy's actions must mean the same)"
        )
    camera = policy_camera(cfg, shapes) if (uses_image(cfg) or uses_depth(cfg)) else None
    missing = [key_path(k) for k in required_obs(cfg, camera) if key_path(k) not in shapes]
    if missing:
        raise ConfigError(
            f"data.path: {str(h5_path)!r} lacks observation entries {missing} that "
            f"model.method={cfg.model.method!r} reads; it has {sorted(shapes)[:12]}"
        )
    if camera is not None:
        height, width = shapes[key_path(_keys.camera_key(camera, _keys.RGB))][:2]
        size = cfg.env.camera_size
        if (height, width) != (size, size):
            raise ConfigError(
                f"env.camera_size={size} but the demonstrations' {camera} frames are "
                f"{height}x{width}: evaluate with the camera the policy was trained on"
            )
    if cfg.model.method == "map_bc":
        held = set(scene_ids(cfg, cfg.env.split) or [0])
        scenes = len(held) > 1  # a task without scenes has one map: scene 0
        for ep in meta["episodes"]:
            if scenes and ep.get("scene_id") is None:
                raise ConfigError(
                    f"{where}: episode {ep['episode_id']} has no scene_id, so which of the "
                    f"{len(held)} scene maps it saw is unknown (collect_demos records it)"
                )
            if int(ep.get("scene_id") or 0) not in held:
                raise ConfigError(
                    f"data.path: episode {ep['episode_id']} is of scene {ep.get('scene_id')}, "
                    f"which the map bank (scenes {sorted(held)}) leaves out"
                )
            expected = MapSet.from_config(cfg.mapping).name(ep.get("split"), ep.get("scene_id"))
            if ep.get("split", cfg.env.split) != cfg.env.split:
                raise ConfigError(
                    f"data.path: episode {ep['episode_id']} is of split {ep.get('split')!r}, "
                    f"env.split is {cfg.env.split!r} (the map bank holds one split's scenes)"
                )
            if ep.get("map_file") is not None and ep["map_file"] != expected:
                raise ConfigError(
                    f"data.path: episode {ep['episode_id']} names map file {ep['map_file']!r}, "
                    f"mapping.map_file gives {expected!r}"
                )


VALUE_RULES: dict[str, tuple[type, float | None, float | None]] = {
    "seed": (int, 0, SEED_MAX),
    "env.num_envs": (int, 1, None),
    "env.max_episode_steps": (int, 1, None),
    "env.camera_size": (int, 1, None),
    "data.num_episodes": (int, 1, None),
    "data.batch_size": (int, 1, None),
    "model.image.out_dim": (int, 1, None),
    "model.image.pool_size": (int, 1, None),
    "model.task_embedding.dim": (int, 0, None),
    "model.map_token.dim": (int, 1, None),
    "model.map_token.centroids": (int, 0, None),
    "model.act.chunk_size": (int, 1, None),
    "model.act.d_model": (int, 1, None),
    "model.act.num_heads": (int, 1, None),
    "model.act.num_encoder_layers": (int, 1, None),
    "model.act.num_decoder_layers": (int, 1, None),
    "model.act.dim_feedforward": (int, 1, None),
    "model.act.dropout": (float, 0.0, 1.0),
    "loss.decay": (float, 0.0, None),
    "loss.beta": (float, 0.0, None),
    "optim.total_steps": (int, 1, None),
    "optim.lr": (float, 0.0, None),
    "optim.weight_decay": (float, 0.0, None),
    "optim.max_grad_norm": (float, 0.0, None),
    "eval.interval_steps": (int, 0, None),
    "eval.episodes_per_seed": (int, 1, None),
    "eval.max_steps": (int, 1, None),
    "eval.ensemble_m": (float, 0.0, None),
    "eval.video_episodes": (int, 1, None),
    "checkpoint.interval": (int, 1, None),
    "checkpoint.keep": (int, 1, None),
}
"""Numeric keys: type and range, checked before anything else (:func:`check_config`)."""


def check_config(cfg: DictConfig, *, train: bool = True) -> None:
    """Raise :class:`ConfigError` naming the first problem of ``cfg`` (nothing is built).

    With ``train`` also checks the demonstration file (present, same task and controller, holding
    every entry the method reads); for Map-BC every map file of the training and evaluated
    splits (present, matching the grid, the encoder and the decoder).
    """
    check_known_keys(cfg, "bc")
    check_values(cfg, VALUE_RULES, optional=["env.max_episode_steps", "data.num_episodes"])
    check_seed_list(cfg, "eval.seeds")
    m = cfg.model
    if m.method not in BC_METHODS:
        raise ConfigError(f"model.method must be one of {list(BC_METHODS)}, got {m.method!r}")
    if uses_depth(cfg) and cfg.env.obs_mode not in DEPTH_OBS_MODES:
        raise ConfigError(
            f"model.method={m.method!r} back-projects depth, which env.obs_mode="
            f"{cfg.env.obs_mode!r} does not give: set env.obs_mode=rgb+depth+segmentation"
        )
    if uses_image(cfg) and cfg.env.obs_mode not in RGB_OBS_MODES:
        raise ConfigError(
            f"model.method={m.method!r} reads camera frames, which env.obs_mode="
            f"{cfg.env.obs_mode!r} does not give: set env.obs_mode=rgb"
        )
    if m.map_token.aggregator not in AGGREGATORS:
        raise ConfigError(
            f"model.map_token.aggregator must be one of {sorted(AGGREGATORS)}, got "
            f"{m.map_token.aggregator!r}"
        )
    check_semantic_heads(cfg)
    if m.point_cloud.frame not in ("world", "camera"):
        raise ConfigError(
            f"model.point_cloud.frame must be world or camera, got {m.point_cloud.frame!r}"
        )
    a = m.act
    if m.method == "uplifted" and (a.d_model % a.num_heads or (a.d_model // a.num_heads) % 6):
        raise ConfigError(
            f"model.method=uplifted rotates each attention head by 3D RoPE: model.act.d_model / "
            f"model.act.num_heads must be a multiple of 6, got {a.d_model} / {a.num_heads}"
        )
    if a.chunk_size < 1:
        raise ConfigError(f"model.act.chunk_size must be >= 1, got {a.chunk_size}")
    if cfg.data.batch_size < 1 or cfg.optim.total_steps < 1:
        raise ConfigError("data.batch_size and optim.total_steps must be >= 1")
    if cfg.logger.backend not in (None, "", "csv", "wandb", "tensorboard"):
        raise ConfigError(
            f"logger.backend must be csv, wandb, tensorboard or empty, got {cfg.logger.backend!r}"
        )
    if (cfg.eval.at_end or cfg.eval.interval_steps or cfg.eval.checkpoint) and (
        not cfg.eval.seeds or cfg.eval.episodes_per_seed < 1
    ):
        raise ConfigError("eval.seeds must be non-empty and eval.episodes_per_seed >= 1")
    if cfg.checkpoint.interval < 1 or cfg.checkpoint.keep < 1:
        raise ConfigError("checkpoint.interval and checkpoint.keep must be >= 1")
    if train:
        _check_demos(cfg)
    if m.method == "map_bc":
        if cfg.mapping.map_dir is None:
            raise ConfigError("model.method=map_bc reads offline maps: set mapping.map_dir")
        grid_config(cfg.mapping)
        decoder = make_decoder(cfg.mapping)
        splits = [cfg.env.split]
        if evaluates(cfg):
            splits += list(eval_splits(cfg).values())
            for split in eval_splits(cfg).values():
                every = scene_ids(cfg, split, listed=False) or [0]
                left_out = sorted(set(every) - set(scene_ids(cfg, split) or [0]))
                if left_out:
                    shown = left_out[:5] + (["..."] if len(left_out) > 5 else [])
                    raise ConfigError(
                        f"mapping.scene_ids={list(cfg.mapping.scene_ids)} leaves scenes {shown} of "
                        f"split {split or 'train'!r} without a map, but the evaluation env draws "
                        "them: set mapping.scene_ids=null, or fix one scene with "
                        "+env.kwargs.scene_id=<id>"
                    )
        check_maps(cfg, decoder, splits)


def evaluates(cfg: DictConfig) -> bool:
    """Whether this run evaluates at all."""
    return bool(cfg.eval.at_end or cfg.eval.interval_steps or cfg.eval.checkpoint)


# ------------------------------------------------------------------------------------------------
# Evaluation
# ------------------------------------------------------------------------------------------------


def make_eval_env(cfg: DictConfig, split: str | None, camera: str | None = None):
    """The ManiSkillEnv of ``env.*`` on ``split`` (the policy builds its own inputs), with the
    frozen backbone's features (or, for Uplifted, patch features) of ``camera`` written each step
    when the policy reads them (``model.image.type=efficientnet_lite0``)."""
    from torchrl.envs import TransformedEnv

    from sbp_rl.envs.config import make_env
    from sbp_rl.train.bc_data import uses_image
    from sbp_rl.train.models import (
        image_backbone_transform,
        pretrained_image,
        uplift_patches_transform,
    )

    env = make_env(cfg.env, split)
    if uses_image(cfg) and pretrained_image(cfg.model.image):
        env = TransformedEnv(env, image_backbone_transform(cfg.model.image, camera))
    if cfg.model.method == "uplifted" and pretrained_image(cfg.model.image):
        env = TransformedEnv(env, uplift_patches_transform(cfg.model.image, camera))
    return env


def check_env(env, dims: Mapping[str, int], needed: Sequence[NestedKey]) -> None:
    """Raise :class:`ConfigError` if the eval env does not give what the policy was trained on."""
    action = env.action_spec_unbatched.shape[-1]
    if action != dims["action"]:
        raise ConfigError(
            f"env: actions of size {action}, the policy predicts {dims['action']} (check "
            "env.control_mode against the demonstrations')"
        )
    keys = list(env.observation_spec.keys(True, True))
    missing = [k for k in needed if k not in keys]
    if missing:
        raise ConfigError(f"env.obs_mode={env.obs_mode!r} does not give {missing}")
