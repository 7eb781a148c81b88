"""What is the PPO recipe's own: its config checks, collector, checkpoint and eval files.

The env and the policy come from the library (:mod:`sbp_rl.train.ppo_env`,
:mod:`sbp_rl.train.ppo_models`), built from the same config groups.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torch import nn

from sbp_rl.checkpoint import latest_checkpoint, load_checkpoint
from sbp_rl.envs.config import RGB_OBS_MODES
from sbp_rl.errors import ConfigError
from sbp_rl.mapping.config import grid_config, make_decoder
from sbp_rl.modules.points.registry import AGGREGATORS
from sbp_rl.runs import (
    SEED_MAX,
    check_device,
    check_known_keys,
    check_seed_list,
    check_values,
    resolve_checkpoint,
)
from sbp_rl.train import collectors, eval_files
from sbp_rl.train.evaluation import EvalStats
from sbp_rl.train.models import check_semantic_heads
from sbp_rl.train.ppo_env import env_factory, evaluates
from sbp_rl.train.scene_maps import check_maps, eval_splits

# ------------------------------------------------------------------------------------------------
# Config checks: everything that can be wrong is found before an env, a model or a worker exists
# ------------------------------------------------------------------------------------------------

MAP_MODES = ("none", "offline", "online")
BACKENDS = ("single", "multi", "ray")
RESUME_GROUPS = ("seed", "env", "mapping", "model", "curriculum", "loss", "optim")
"""Config groups that must not change when a run resumes (the total frame count may)."""
EVAL_POLICIES = ("trained", "token_follower")
"""What ``eval.policy`` may name: the trained policy, or the scripted follower of its map token."""
EVAL_CONDITIONS = (
    "env.kwargs",
    "mapping.mode",
    "mapping.update_every",
    "mapping.steps_per_update",
    "mapping.update_delay",
    "mapping.lr",
    "mapping.clear_free_space",
)
"""Keys an evaluation-only run may change: the task's world (``env.kwargs``, e.g. displaced
objects) and how the map is kept (a stage-2 policy reads offline and online maps alike)."""
ADDED_KEYS = {
    "mapping.update_delay": 0,
    "model.init_scale": 1.0,
    "model.normalize_state": False,
    "model.state_norm_steps": 400,
    "mapping.clear_free_space": False,
    "model.map_token.normalize": False,
    "model.map_token.centroids": 0,
    "model.map_token.centroid_scale": 10.0,
    "model.map_token.queries": [],
    "model.map_token.learn_queries": True,
    "model.map_token.centroid_lattice": None,
    "model.map_token.centroid_origin": None,
    "model.map_token.centroid_first": None,
    "mapping.encoder.strides": [8, 16, 32],
    "mapping.encoder.image_size": None,
    "model.image.type": "small_cnn",
    "model.image.pool_size": 2,
    "model.image.hidden_dim": 256,
    "model.image.image_size": None,
}
"""Keys newer than some checkpoints, with the value those runs had in effect."""


VALUE_RULES: dict[str, tuple[type, float | None, float | None]] = {
    "seed": (int, 0, SEED_MAX),
    "env.max_episode_steps": (int, 1, None),
    "env.camera_size": (int, 1, None),
    "collector.total_frames": (int, 1, None),
    "collector.frames_per_batch": (int, 1, None),
    "collector.num_workers": (int, 1, None),
    "loss.gamma": (float, 0.0, 1.0),
    "loss.gae_lambda": (float, 0.0, 1.0),
    "loss.clip_epsilon": (float, 0.0, None),
    "loss.ppo_epochs": (int, 1, None),
    "loss.mini_batch_size": (int, 1, None),
    "loss.entropy_coeff": (float, 0.0, None),
    "loss.critic_coeff": (float, 0.0, None),
    "optim.lr": (float, 0.0, None),
    "optim.max_grad_norm": (float, 0.0, None),
    "eval.max_steps": (int, 1, None),
    "eval.episodes_per_seed": (int, 1, None),
    "eval.video_episodes": (int, 1, None),
    "mapping.update_every": (int, 1, None),
    "mapping.steps_per_update": (int, 1, None),
    "mapping.lr": (float, 0.0, None),
    "model.hidden_dim": (int, 1, None),
    "model.num_layers": (int, 1, None),
    "model.map_token.dim": (int, 1, None),
    "checkpoint.interval": (int, 1, None),
    "checkpoint.keep": (int, 1, None),
}
"""Numeric keys: type and range, checked before anything else (:func:`check_config`)."""


def check_config(cfg: DictConfig) -> None:
    """Raise :class:`ConfigError` naming the first problem of ``cfg`` (no env is built).

    Also checks every prior map file (present, and matching the grid, the encoder and the
    decoder) and the stage-1 checkpoint of stage 2.
    """
    check_known_keys(cfg, "ppo")
    check_values(cfg, VALUE_RULES, optional=["env.max_episode_steps"])
    check_seed_list(cfg, "eval.seeds")
    for key in ("optim.device", "collector.device", "env.device"):
        check_device(key, OmegaConf.select(cfg, key))
    m, c = cfg.mapping, cfg.collector
    if m.mode not in MAP_MODES:
        raise ConfigError(f"mapping.mode must be one of {MAP_MODES}, got {m.mode!r}")
    stage = cfg.curriculum.stage
    if stage not in (1, 2):
        raise ConfigError(f"curriculum.stage must be 1 or 2, got {stage!r}")
    if stage == 1 and m.mode != "none":
        raise ConfigError(
            f"curriculum.stage=1 trains with a zero map token (no map is read), but mapping.mode="
            f"{m.mode!r} would build one for nothing: set mapping.mode=none, or curriculum.stage=2"
        )
    if stage == 2:
        if m.mode == "none":
            raise ConfigError(
                "curriculum.stage=2 feeds the map token to the policy: set mapping.mode=offline or online"
            )
        eval_only = cfg.eval.checkpoint is not None  # the weights come from that checkpoint
        resumes = cfg.checkpoint.resume and latest_checkpoint(cfg.checkpoint.dir) is not None
        if cfg.curriculum.init_from is None and not resumes and not eval_only:
            raise ConfigError(
                "curriculum.stage=2 fine-tunes a stage-1 policy: set curriculum.init_from to a "
                "stage-1 checkpoint file or checkpoint folder (checkpoint.resume finds no "
                f"checkpoint in {cfg.checkpoint.dir!r} to continue)"
            )
        if cfg.curriculum.init_from is not None and not eval_only:
            resolve_checkpoint(cfg.curriculum.init_from, "curriculum.init_from")
    if m.mode == "offline" and m.map_dir is None:
        raise ConfigError("mapping.mode=offline reads prior maps: set mapping.map_dir")
    if not 0 <= m.update_delay <= m.update_every:
        raise ConfigError(
            f"mapping.update_delay must be in [0, mapping.update_every={m.update_every}], got "
            f"{m.update_delay}"
        )
    if c.backend not in BACKENDS:
        raise ConfigError(f"collector.backend must be one of {BACKENDS}, got {c.backend!r}")
    if c.backend == "multi":
        if cfg.env.sim_backend == "gpu" or cfg.env.num_envs != 1:
            raise ConfigError(
                "collector.backend=multi runs one CPU env per worker: set env.num_envs=1 and "
                "env.sim_backend=cpu (on GPU use collector.backend=single with a batched env)"
            )
    if c.backend == "ray":
        if importlib.util.find_spec("ray") is None:
            raise ConfigError(
                "collector.backend=ray needs Ray: pip install 'sbp-rl[distributed]' (or ray)"
            )
        if c.ray.num_cpus <= 0 or c.ray.num_gpus < 0:
            raise ConfigError("collector.ray.num_cpus must be > 0 and collector.ray.num_gpus >= 0")
    if c.backend == "multi" or (c.backend == "ray" and c.ray.sync):
        if c.frames_per_batch % c.num_workers:
            raise ConfigError(
                f"collector.frames_per_batch={c.frames_per_batch} must split evenly over "
                f"collector.num_workers={c.num_workers}"
            )
    if c.total_frames < c.frames_per_batch:
        raise ConfigError(
            f"collector.total_frames ({c.total_frames}) must be >= collector.frames_per_batch "
            f"({c.frames_per_batch})"
        )
    mbs = cfg.loss.mini_batch_size
    if c.frames_per_batch % mbs:
        raise ConfigError(
            f"loss.mini_batch_size={mbs} must divide collector.frames_per_batch={c.frames_per_batch}"
        )
    if cfg.model.use_image and cfg.env.obs_mode not in RGB_OBS_MODES:
        raise ConfigError(
            f"model.use_image=true needs a camera frame every step, which env.obs_mode="
            f"{cfg.env.obs_mode!r} does not give: set env.obs_mode=rgb (or rgb+depth+segmentation "
            "with mapping.mode=online, which then reuses the frames)"
        )
    if cfg.model.map_token.aggregator not in AGGREGATORS:
        raise ConfigError(
            f"model.map_token.aggregator must be one of {sorted(AGGREGATORS)}, got "
            f"{cfg.model.map_token.aggregator!r}"
        )
    check_semantic_heads(cfg)
    if cfg.model.distribution not in ("tanh_normal", "normal"):
        raise ConfigError(
            f"model.distribution must be tanh_normal or normal, got {cfg.model.distribution!r}"
        )
    if cfg.logger.backend not in (None, "", "csv", "wandb", "tensorboard"):
        raise ConfigError(
            f"logger.backend must be csv, wandb, tensorboard or empty, got {cfg.logger.backend!r}"
        )
    if evaluates(cfg) and not cfg.eval.seeds:
        raise ConfigError("eval.seeds must be non-empty")
    if cfg.eval.policy not in EVAL_POLICIES:
        raise ConfigError(f"eval.policy must be one of {EVAL_POLICIES}, got {cfg.eval.policy!r}")
    if cfg.eval.policy == "token_follower":
        token = cfg.model.map_token
        if (
            stage != 2
            or not token.centroids
            or None
            in (
                token.centroid_origin,
                token.centroid_first,
            )
        ):
            raise ConfigError(
                "eval.policy=token_follower follows the map token's first centroid: it needs "
                "curriculum.stage=2 with model.map_token.centroids >= 1, centroid_origin and "
                "centroid_first set (the requested object's offset from the gripper)"
            )
        if cfg.eval.follower_gain <= 0:
            raise ConfigError(f"eval.follower_gain must be > 0, got {cfg.eval.follower_gain}")
    if m.mode != "none":
        grid_config(cfg.mapping)
        decoder = make_decoder(cfg.mapping)
        if m.map_dir is not None:
            check_maps(cfg, decoder, eval_splits(cfg, evaluates(cfg)).values())


def load_eval_checkpoint(path: str | os.PathLike) -> tuple[Path, dict[str, Any]]:
    """The checkpoint file of ``eval.checkpoint`` (a file, or a folder's newest) and its state."""
    from sbp_rl.checkpoint import CheckpointError

    file = resolve_checkpoint(path, "eval.checkpoint")
    try:
        state = load_checkpoint(file)
    except CheckpointError as err:
        raise ConfigError(f"eval.checkpoint: {err}") from err
    missing = [k for k in ("config", "model", "stage", "collected_frames") if k not in state]
    if missing:
        raise ConfigError(
            f"eval.checkpoint: {str(file)!r} is not a PPO recipe checkpoint (it lacks {missing})"
        )
    return file, state


# ------------------------------------------------------------------------------------------------
# Collector
# ------------------------------------------------------------------------------------------------


def make_collector(
    cfg: DictConfig,
    policy: nn.Module,
    total_frames: int,
    policy_device: torch.device | None,
    storing_device: torch.device,
    text_encoder: Any = None,
):
    """The collector of ``collector.backend`` (:func:`sbp_rl.train.collectors.make_collector`),
    every worker building its env with :func:`env_factory`."""
    return collectors.make_collector(
        cfg.collector,
        env_factory(cfg, cfg.env.split, text_encoder),
        policy,
        total_frames,
        policy_device=policy_device,
        storing_device=storing_device,
    )


# ------------------------------------------------------------------------------------------------
# Run outputs
# ------------------------------------------------------------------------------------------------


def method_name(cfg: DictConfig) -> str:
    """The method the run trains, named by what its policy observes (:func:`sbp_rl.train.eval_files.ppo_method_name`)."""
    return eval_files.ppo_method_name(OmegaConf.to_container(cfg, resolve=True))


def write_eval_json(
    path: str | os.PathLike,
    cfg: DictConfig,
    metrics: EvalStats,
    collected_frames: int,
    checkpoint: str | os.PathLike | None,
) -> Path:
    """Write ``eval.json`` (:func:`sbp_rl.train.eval_files.write_eval_json`) with the metrics of
    :data:`sbp_rl.train.eval_files.METRICS` and ``ADDED_METRICS``, the episodes' outcomes and
    ``collected_frames``."""
    names = (*eval_files.METRICS, *eval_files.ADDED_METRICS)
    kept = {k: v for k, v in metrics.items() if k.rsplit("/", 1)[-1] in names}
    return eval_files.write_eval_json(
        path,
        method_name(cfg),
        cfg.env.env_id,
        kept,
        checkpoint,
        episodes=metrics.episodes,
        collected_frames=collected_frames,
    )


def episode_stats(data: TensorDictBase) -> dict[str, float]:
    """``train/`` statistics of the episodes that ended in a collected batch."""
    done = data["next", "done"]
    if not done.any():
        return {}
    out = {
        "train/reward": data["next", "episode_reward"][done].mean().item(),
        "train/episode_length": data["next", "step_count"][done].float().mean().item(),
        "train/episodes": int(done.sum().item()),
    }
    if "success" in data["next"].keys():
        out["train/success_at_end"] = (
            data["next", "success"].unsqueeze(-1)[done].float().mean().item()
        )
    return out
