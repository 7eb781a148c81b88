"""Factories and checks of the collect_demos recipe: config validation, experts, env, episode plan, files."""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
from omegaconf import DictConfig

from sbp_rl.data import trajectory_paths
from sbp_rl.envs.config import task_kwargs
from sbp_rl.envs.registry import Expert, task_expert, task_spec, task_splits
from sbp_rl.errors import ConfigError
from sbp_rl.mapping.map_set import MapSet
from sbp_rl.paths import resolve_path
from sbp_rl.runs import check_known_keys, write_json

# ManiSkill observation modes: a named mode, or "+"-joined image textures (e.g. rgb+depth+segmentation).
OBS_MODES = ("none", "state", "state_dict", "sensor_data", "rgbd", "pointcloud")
TEXTURES = ("rgb", "depth", "segmentation", "normal", "albedo", "position")


@dataclass(frozen=True)
class Plan:
    """What the run will do, derived from the config by :func:`check_config` (no env built yet)."""

    env_id: str
    expert: Expert
    control_mode: str
    split: str | None  # the task's split (None: the task has no scenes)
    scene_ids: tuple[int, ...] | None  # cycled over the episodes (None: no scenes)
    seeds: tuple[int, ...]  # reset seed of each episode
    output: Path  # the final .h5 file
    maps: MapSet  # the scenes' map files (maps.root None without mapping.map_dir)

    def scene_of(self, episode: int) -> int | None:
        """The scene id episode ``episode`` is reset into (None for a task without scenes)."""
        return None if self.scene_ids is None else self.scene_ids[episode % len(self.scene_ids)]

    def map_file(self, scene_id: int | None) -> str | None:
        """The map file of a scene, relative to the map dir (None for a task without scenes)."""
        return None if scene_id is None else self.maps.name(self.split, scene_id)


# --------------------------------------------------------------------------------------------- #
# Config checks
# --------------------------------------------------------------------------------------------- #
def _check_obs_mode(obs_mode: str) -> None:
    if obs_mode in OBS_MODES:
        return
    parts = str(obs_mode).split("+")
    unknown = [p for p in parts if p not in TEXTURES]
    if unknown:
        raise ConfigError(
            f"env.obs_mode {obs_mode!r} is not a ManiSkill observation mode: use one of {list(OBS_MODES)} "
            f"or '+'-joined textures of {list(TEXTURES)} (e.g. 'rgb+depth+segmentation')"
        )


def _int_list(name: str, value: Any) -> list[int]:
    values = list(value)
    if not values or not all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        raise ConfigError(f"{name} must be a non-empty list of ints, got {values!r}")
    return values


def check_config(cfg: DictConfig) -> Plan:
    """Check everything that can be checked without building an env; return the run's plan.

    Raises:
        ConfigError: naming the key and the problem (unknown task, no expert for it, a split or
            scene the task lacks, a control mode the expert cannot drive, an existing output file
            without ``output.overwrite=true``, a missing map dir or map file, bad counts).
    """
    check_known_keys(cfg, "collect_demos")
    env_id = cfg.env.env_id
    task_spec(env_id, "env.env_id")
    if cfg.expert.name != "auto":
        raise ConfigError(
            f"expert.name must be 'auto' (the task's own expert), got {cfg.expert.name!r}"
        )
    expert = task_expert(env_id)
    if expert is None:
        raise ConfigError(
            f"no expert for {env_id}: a task names its expert on its class (expert = Expert(...)), "
            "ManiSkill's own in sbp_rl.envs.registry.MANISKILL_EXPERTS"
        )
    control_mode = cfg.env.control_mode or expert.control_modes[0]
    if control_mode not in expert.control_modes:
        raise ConfigError(
            f"env.control_mode {control_mode!r}: the {env_id} expert drives {list(expert.control_modes)}"
        )
    _check_obs_mode(cfg.env.obs_mode)
    if not isinstance(cfg.env.camera_size, int) or cfg.env.camera_size < 1:
        raise ConfigError(f"env.camera_size must be a positive int, got {cfg.env.camera_size!r}")

    splits = task_splits(env_id)
    split = cfg.env.split
    scene_ids: tuple[int, ...] | None = None
    if splits is None:
        if split is not None:
            raise ConfigError(
                f"env.split={split!r}: {env_id} has no scene splits; set env.split=null"
            )
        if cfg.episodes.scene_ids is not None:
            raise ConfigError(f"episodes.scene_ids: {env_id} has no scenes; set it to null")
    else:
        if split not in splits:
            raise ConfigError(
                f"env.split must be one of {sorted(splits)} for {env_id}, got {split!r}"
            )
        valid = splits[split]
        if cfg.episodes.scene_ids is None:
            scene_ids = valid
        else:
            scene_ids = tuple(_int_list("episodes.scene_ids", cfg.episodes.scene_ids))
            missing = [s for s in scene_ids if s not in valid]
            if missing:
                raise ConfigError(
                    f"episodes.scene_ids {missing} are not scenes of split {split!r} of {env_id} "
                    f"(it holds {min(valid)}..{max(valid)})"
                )

    n = cfg.episodes.num_episodes
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ConfigError(f"episodes.num_episodes must be a positive int, got {n!r}")
    seeds = tuple(int(cfg.seed) + i for i in range(n))

    maps = MapSet.from_config(cfg.mapping)  # refuses a map_file that is no pattern
    if maps.root is not None:
        if not maps.root.is_dir():
            raise ConfigError(f"mapping.map_dir {str(maps.root)!r} is not a folder")
        if scene_ids is not None:
            used = sorted({scene_ids[i % len(scene_ids)] for i in range(n)})
            absent = [s for s in used if not maps.path(split, s).is_file()]
            if absent:
                raise ConfigError(
                    f"mapping.map_dir {str(maps.root)!r} has no map file for scenes {absent} of split {split!r} "
                    f"(mapping.map_file={maps.pattern!r}); build them with recipes/build_maps or set mapping.map_dir=null"
                )

    output = resolve_path(cfg.output.path)
    if output.suffix != ".h5":
        raise ConfigError(f"output.path must name a .h5 file, got {str(output)!r}")
    existing = [p for p in trajectory_paths(output) if p.exists()]
    if existing and not cfg.output.overwrite:
        raise ConfigError(
            f"output {', '.join(map(str, existing))} exists; choose another output.path or set output.overwrite=true"
        )
    return Plan(env_id, expert, control_mode, split, scene_ids, seeds, output, maps)


# --------------------------------------------------------------------------------------------- #
# Env and expert
# --------------------------------------------------------------------------------------------- #
def partial_path(output: Path) -> Path:
    """Where an interrupted run keeps its episodes: ``<name>.partial.h5``, or ``.partial-2.h5``,
    ``-3`` ... when an earlier interrupted run's are there (they are never overwritten).

    Examples:
        >>> import tempfile
        >>> out = Path(tempfile.mkdtemp()) / "demos.h5"
        >>> partial_path(out).name
        'demos.partial.h5'
        >>> _ = partial_path(out).write_bytes(b"")
        >>> partial_path(out).name
        'demos.partial-2.h5'
    """
    n = 1
    while True:
        tag = "partial" if n == 1 else f"partial-{n}"
        candidate = output.with_suffix(f".{tag}.h5")
        if not any(p.exists() for p in trajectory_paths(candidate)):
            return candidate
        n += 1


def temp_name(output: Path) -> str:
    """A fresh hidden trajectory name beside ``output`` (RecordEpisode adds ``.h5`` / ``.json``)."""
    return f".{output.stem}.{uuid.uuid4().hex}.tmp"


def make_env(cfg: DictConfig, plan: Plan, trajectory_name: str) -> gym.Env:
    """The task as a CPU gym env (``num_envs=1``), recorded by ManiSkill's ``RecordEpisode``.

    Episodes are saved only through ``env.flush_trajectory(save=...)`` (``save_on_reset=False``), so
    the recipe decides which ones are kept. ``enhanced_determinism`` is on, as in
    :class:`sbp_rl.envs.ManiSkillEnv`, so a seed replays the same episode there.
    """
    from mani_skill.utils.wrappers import RecordEpisode

    kwargs = task_kwargs(cfg.env, plan.split)
    kwargs.setdefault("enhanced_determinism", True)
    env = gym.make(
        plan.env_id,
        num_envs=1,
        obs_mode=cfg.env.obs_mode,
        control_mode=plan.control_mode,
        sim_backend="cpu",
        **kwargs,
    )
    return RecordEpisode(
        env,
        str(plan.output.parent),
        trajectory_name=trajectory_name,
        save_video=False,
        save_on_reset=False,
        record_env_state=cfg.output.record_env_state,
        source_type=plan.expert.source_type,
        source_desc=f"sbp-rl collect_demos: {plan.expert.module}.{plan.expert.function}",
    )


@dataclass
class Outcome:
    """One expert episode: success, steps, the failed phase and the scene id the env really held."""

    success: bool
    steps: int
    failure: str | None
    scene_id: int | None


def run_expert(
    env: gym.Env, plan: Plan, solve: Callable[..., Any], seed: int, scene_id: int | None
) -> Outcome:
    """Reset ``env`` into ``(seed, scene_id)`` through the expert and let it act; never raises for a failed plan.

    An episode counts as solved only when the env reports success within the task's step limit.
    """
    from mani_skill.utils.gym_utils import find_max_episode_steps_value

    try:
        if plan.expert.takes_options:
            options = None if scene_id is None else {"scene_id": scene_id}
            result = solve(env, seed=seed, options=options)
            success, steps, failure, info = (
                result.success,
                result.steps,
                result.failure,
                result.info,
            )
        else:
            result = solve(env, seed=seed, debug=False, vis=False)
            info = result[-1] if isinstance(result, tuple) else {}
            success = bool(info["success"][0]) if "success" in info else False
            steps = int(env.unwrapped.elapsed_steps[0])
            failure = (
                None if success else ("plan failed" if not info else "final check: no success")
            )
            limit = find_max_episode_steps_value(env)
            if success and limit is not None and steps > limit:
                success, failure = False, f"time limit: {steps} > {limit} steps"
    except Exception as err:  # a crashing planner loses one episode, not the run
        success, failure, info = False, f"error: {type(err).__name__}: {err}", {}
        steps = int(env.unwrapped.elapsed_steps[0])
    real = scene_id
    if scene_id is not None and "scene_id" in info:
        real = int(info["scene_id"][0])
        if real != scene_id:
            raise RuntimeError(f"the env held scene {real} after a reset into scene {scene_id}")
    return Outcome(success, steps, failure, real)


# --------------------------------------------------------------------------------------------- #
# Files
# --------------------------------------------------------------------------------------------- #
def finalize(
    tmp_h5: Path,
    output: Path,
    records: Sequence[dict[str, Any]],
    header: dict[str, Any],
) -> tuple[Path, Path]:
    """Add sbp-rl's fields to the recorded JSON and move the pair onto ``output`` (atomic per file).

    ``records`` holds one dict (``seed``, ``scene_id``, ``split``, ``map_file``, ``solved``) per saved episode, in
    the order RecordEpisode saved them; ``header`` goes under the JSON's ``"collect_demos"`` key.
    """
    _, tmp_json = trajectory_paths(tmp_h5)
    with open(tmp_json) as f:
        data = json.load(f)
    episodes = data["episodes"]
    if len(episodes) != len(records):
        raise RuntimeError(
            f"{tmp_json} holds {len(episodes)} episodes, the recipe saved {len(records)}"
        )
    for entry, record in zip(episodes, records, strict=True):
        if entry.get("episode_seed") != record["seed"]:
            raise RuntimeError(
                f"episode {entry['episode_id']} has seed {entry.get('episode_seed')}, expected {record['seed']}"
            )
        entry.update({k: record[k] for k in ("scene_id", "split", "map_file", "solved")})
    data["collect_demos"] = header
    h5, js = trajectory_paths(output)
    js.unlink(missing_ok=True)  # never a new .h5 beside an old .json, even after a crash here
    os.replace(tmp_h5, h5)
    write_json(js, data)
    tmp_json.unlink()
    return h5, js
