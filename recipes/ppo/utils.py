"""Factories of the PPO recipe: config checks, envs, models, collectors, evaluation, checkpoints.

Everything the loop in ``ppo.py`` needs, in sections. Nothing here reads a hyperparameter that
is not in ``config.yaml``.
"""

from __future__ import annotations

import functools
import importlib.util
import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs import (
    CatTensors,
    Compose,
    EnvBase,
    ExcludeTransform,
    RewardSum,
    StepCounter,
    TransformedEnv,
)

from sbp_rl import keys as _keys
from sbp_rl.checkpoint import latest_checkpoint, load_checkpoint
from sbp_rl.envs.config import RGB_OBS_MODES
from sbp_rl.envs.registry import task_scene_ids
from sbp_rl.errors import ConfigError
from sbp_rl.mapping.config import grid_config, make_decoder, map_expect
from sbp_rl.mapping.map_set import MapSet
from sbp_rl.runs import check_device, check_values, nested_key, resolve_checkpoint
from sbp_rl.train import collectors, eval_files
from sbp_rl.train.evaluation import random_policy
from sbp_rl.train.models import map_token_encoder

# ------------------------------------------------------------------------------------------------
# Config checks: everything that can be wrong is found before an env, a model or a worker exists
# ------------------------------------------------------------------------------------------------

MAP_MODES = ("none", "offline", "online")
BACKENDS = ("single", "multi", "ray")
RESUME_GROUPS = ("seed", "env", "mapping", "model", "curriculum", "loss", "optim")
"""Config groups that must not change when a run resumes (the total frame count may)."""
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
}
"""Keys newer than some checkpoints, with the value those runs had in effect."""


def _scene_ids_of_task(env_id: str, split: str) -> list[int] | None:
    """The scene ids of ``split`` for sbp-rl's tasks; ``None`` for a task without scene ids."""
    try:
        ids = task_scene_ids(env_id, split)
    except ValueError as err:
        raise ConfigError(f"{env_id} has no scene split {split!r}") from err
    return None if ids is None else list(ids)


def shared_text_encoder(cfg: DictConfig) -> Any:
    """One text model for every env of this process (online oracle mapping), else ``None``."""
    if cfg.mapping.mode != "online":
        return None
    from sbp_rl.modules.encoders.text import TextEncoder

    return TextEncoder()


def evaluates(cfg: DictConfig) -> bool:
    """Whether the run evaluates: during or after training, or only (``eval.checkpoint``)."""
    return bool(cfg.eval.at_end or cfg.eval.interval_frames or cfg.eval.checkpoint is not None)


def eval_splits(cfg: DictConfig) -> dict[str, str | None]:
    """Evaluation name -> task split: ``id`` is the training split, ``ood`` the novel one.

    ``ood`` is there only when the run evaluates and the task has splits (``env.split``).
    """
    splits: dict[str, str | None] = {"id": cfg.env.split}
    if evaluates(cfg) and cfg.env.split is not None and cfg.eval.ood_split:
        splits["ood"] = cfg.eval.ood_split
    return splits


def prior_scene_ids(cfg: DictConfig, split: str | None) -> list[int] | None:
    """The scenes whose prior maps an env of ``split`` reads; ``None`` for a task without scenes
    (one map, scene 0's file)."""
    ids = list(cfg.mapping.scene_ids) if cfg.mapping.scene_ids is not None else None
    fixed = OmegaConf.select(cfg, "env.kwargs.scene_id", default=None)
    if ids is None and fixed is not None:
        ids = [int(fixed)]
    if ids is None:
        ids = _scene_ids_of_task(cfg.env.env_id, split if split is not None else "train")
    return None if ids is None else [int(i) for i in ids]


def map_priors(cfg: DictConfig, split: str | None) -> str | dict[int, str] | None:
    """The prior map files of ``split``: one path (task without scene ids) or ``{scene_id: path}``."""
    if cfg.mapping.mode == "none" or cfg.mapping.map_dir is None:
        return None
    maps, ids = MapSet.from_config(cfg.mapping), prior_scene_ids(cfg, split)
    if ids is None:
        return str(maps.path(split, 0))
    return {i: str(path) for i, path in maps.paths(split, ids).items()}


def _check_maps(cfg: DictConfig, decoder: nn.Module) -> None:
    expect = map_expect(cfg.mapping, decoder)
    maps = MapSet.from_config(cfg.mapping)
    for split in dict.fromkeys(eval_splits(cfg).values()):
        maps.check(split, prior_scene_ids(cfg, split) or [0], expect)


VALUE_RULES: dict[str, tuple[type, float | None, float | None]] = {
    "seed": (int, 0, None),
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
    check_values(cfg, VALUE_RULES, optional=["env.max_episode_steps"])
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
    if cfg.model.map_token.aggregator not in ("pointnet", "point_transformer"):
        raise ConfigError(
            "model.map_token.aggregator must be 'pointnet' or 'point_transformer', got "
            f"{cfg.model.map_token.aggregator!r}"
        )
    token = cfg.model.map_token
    for name in ("centroid_origin", "centroid_first"):
        if token.get(name) is not None and not token.centroids:
            raise ConfigError(
                f"model.map_token.{name}={token[name]!r} moves the semantic heads' centroids, and "
                f"model.map_token.centroids=0 gives none: set centroids >= 1 or {name}=null"
            )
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
    if m.mode != "none":
        grid_config(cfg.mapping)
        decoder = make_decoder(cfg.mapping)
        if m.map_dir is not None:
            _check_maps(cfg, decoder)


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
# Environment
# ------------------------------------------------------------------------------------------------


def state_keys(cfg_model: Mapping[str, Any], observation_keys: Sequence[NestedKey]) -> list:
    """The entries concatenated into ``"proprio"`` (see ``model.state_keys``)."""
    if cfg_model["state_keys"] is not None:
        return [nested_key(k) for k in cfg_model["state_keys"]]
    if "observation" in observation_keys:
        return ["observation"]
    return [_keys.QPOS, _keys.QVEL]


def make_env(
    cfg_env: Mapping[str, Any],
    cfg_mapping: Mapping[str, Any],
    cfg_model: Mapping[str, Any],
    split: str | None,
    priors: str | dict[int, str] | None,
    device: str | None = None,
    text_encoder: Any = None,
) -> TransformedEnv:
    """ManiSkillEnv with the recipe's transforms: step counter, episode reward, proprio, map.

    Plain dicts in, so that the factory pickles into collector workers
    (``functools.partial(make_env, ...)``). ``text_encoder`` (a
    :class:`~sbp_rl.modules.encoders.text.TextEncoder`) lets the envs of one process share the text model
    of the oracle patch encoder; it pickles without its weights, so each worker loads its own.

    Transforms, in order: :class:`~torchrl.envs.StepCounter`, :class:`~torchrl.envs.RewardSum`,
    :class:`~torchrl.envs.CatTensors` of the state keys into ``"proprio"``, then (online
    mapping) :class:`~sbp_rl.transforms.LatentMapTransform` and an
    :class:`~torchrl.envs.ExcludeTransform` of the depth and segmentation images it consumed.
    Offline maps are static per scene, so the env only passes the scene id on: the policy's
    :class:`~sbp_rl.modules.policy.map_bank.MapBankToken` holds the maps and encodes each scene once.
    """
    from sbp_rl.envs.config import make_env as make_maniskill_env

    base = make_maniskill_env(cfg_env, split, device)
    observation_keys = list(base.observation_spec.keys(True, True))
    keys = state_keys(cfg_model, observation_keys)
    missing = [k for k in keys if k not in observation_keys]
    if missing:
        base.close()
        raise ConfigError(
            f"model.state_keys: {missing} not in the observation of {cfg_env['env_id']} with "
            f"obs_mode={cfg_env['obs_mode']!r}; it has {observation_keys}"
        )
    transforms = [
        StepCounter(),
        RewardSum(),
        CatTensors(in_keys=keys, out_key=_keys.PROPRIO, del_keys=False, sort=False),
    ]
    if cfg_mapping["mode"] == "offline" and isinstance(priors, dict):
        if _keys.SCENE_ID not in observation_keys:
            base.close()
            raise ConfigError(
                f"per-scene prior maps need the scene id, which {cfg_env['env_id']} with obs_mode="
                f"{cfg_env['obs_mode']!r} does not expose: use env.obs_mode=state_dict (or an image mode)"
            )
    if cfg_mapping["mode"] == "online":
        transforms.append(_map_transform(base, cfg_mapping, priors, observation_keys, text_encoder))
        drop = [
            k
            for k in observation_keys
            if isinstance(k, tuple)
            and k[0] == _keys.SENSOR_DATA
            and k[-1] in (_keys.DEPTH, _keys.SEGMENTATION)
        ]
        if drop:
            transforms.append(ExcludeTransform(*drop))
    return TransformedEnv(base, Compose(*transforms))


def _map_transform(base, cfg_mapping, priors, observation_keys, text_encoder):
    from sbp_rl.modules.encoders.patch import OracleSemanticEncoder
    from sbp_rl.transforms import LatentMapTransform

    if isinstance(priors, dict):
        scene_key = next((k for k in (_keys.SCENE_ID, "scene_id") if k in observation_keys), None)
        if scene_key is None:
            base.close()
            raise ConfigError(
                f"per-scene prior maps need the scene id, which {base.env_id} with obs_mode="
                f"{base.obs_mode!r} does not expose: use env.obs_mode=state_dict (or an image mode)"
            )
    else:
        scene_key = _keys.SCENE_ID
    encoder = None
    if cfg_mapping["mode"] == "online":
        enc = cfg_mapping["encoder"]
        encoder = OracleSemanticEncoder.from_segmentation_id_map(
            base.unwrapped.segmentation_id_map,
            patch_size=enc["patch_size"],
            pooling=enc["pooling"],
            text_encoder=text_encoder,
        )
    return LatentMapTransform(
        grid_config(cfg_mapping),
        make_decoder(cfg_mapping),
        encoder,
        cameras=base.camera_names,
        update_every=cfg_mapping["update_every"],
        steps_per_update=cfg_mapping["steps_per_update"],
        update_delay=cfg_mapping.get("update_delay", 0),  # configs saved before it existed: 0
        lr=cfg_mapping["lr"],
        mode=cfg_mapping["mode"],
        priors=priors,
        pause_while_grasped=cfg_mapping["pause_while_grasped"],
        clear_free_space=cfg_mapping.get("clear_free_space", False),
        scene_key=scene_key,
    )


def env_factory(
    cfg: DictConfig, split: str | None, text_encoder: Any = None
) -> Callable[[], EnvBase]:
    """A picklable zero-argument factory of the recipe's env for ``split`` (see :func:`make_env`)."""
    plain = OmegaConf.to_container(cfg, resolve=True)
    return functools.partial(
        make_env,
        plain["env"],
        plain["mapping"],
        plain["model"],
        split,
        map_priors(cfg, split),
        None,
        text_encoder,
    )


# ------------------------------------------------------------------------------------------------
# Models
# ------------------------------------------------------------------------------------------------


def make_ppo_models(cfg: DictConfig, env: EnvBase, device: torch.device):
    """The policy's named parts plus the actor (policy operator) and critic (value operator).

    ``parts`` is an :class:`~torch.nn.ModuleDict` (``image``, ``state_norm`` with
    ``model.normalize_state``, ``task``, ``map_token`` in stage 2, ``fusion``, ``actor``, ``critic``) whose state-dict names do not depend on the stage, so a
    stage-1 checkpoint loads into a stage-2 model (only ``map_token.*`` is new there).

    The stage-2 ``map_token`` is a :class:`~sbp_rl.modules.policy.map_bank.MapBankToken`: with offline
    maps it holds every evaluated split's maps (banks ``id`` and ``ood``, see
    :func:`load_map_banks`) and encodes each scene once per weight update; with online maps it
    encodes the map each sample carries. Both read the same weights, so a policy trained on
    offline maps is evaluated on online ones unchanged.
    """
    from sbp_rl.modules.encoders.image import SmallCNN, make_image_encoder_module
    from sbp_rl.modules.policy.fusion import GatedMapFusion
    from sbp_rl.modules.policy.input_norm import InputNorm
    from sbp_rl.modules.policy.map_bank import MapBankToken
    from sbp_rl.modules.policy.ppo_heads import make_ppo_actor_critic
    from sbp_rl.modules.policy.task_embedding import TaskEmbedding, make_task_embedding_module

    mc = cfg.model
    spec = env.observation_spec
    keys = list(spec.keys(True, True))
    parts = nn.ModuleDict()
    feature_keys: list[NestedKey] = []
    feature_dims: list[int] = []
    if mc.use_image:
        camera = mc.camera if mc.camera is not None else env.base_env.camera_names[0]
        image_key = _keys.camera_key(camera, _keys.RGB)
        if image_key not in keys:
            raise ConfigError(
                f"model.camera: no image {image_key} in the observation; cameras: "
                f"{env.base_env.camera_names}"
            )
        cnn = SmallCNN(mc.image.out_dim, list(mc.image.channels), device=device)
        parts["image"] = make_image_encoder_module(cnn, camera)
        feature_keys.append(_keys.IMAGE_FEATURES)
        feature_dims.append(cnn.get_out_dim())
    proprio_dim = spec[_keys.PROPRIO].shape[-1]
    if mc.get("normalize_state", False):  # configs saved before it existed: false
        parts["state_norm"] = InputNorm(proprio_dim).to(device)
        feature_keys.append(_keys.PROPRIO_NORMALIZED)
    else:
        feature_keys.append(_keys.PROPRIO)
    feature_dims.append(proprio_dim)
    if mc.task_embedding.dim > 0:
        task_key = nested_key(mc.task_embedding.key)
        if task_key not in keys:
            raise ConfigError(
                f"model.task_embedding.key: no {task_key} in the observation (obs_mode "
                f"{cfg.env.obs_mode!r}); set model.task_embedding.dim=0 or another key"
            )
        emb = TaskEmbedding(mc.task_embedding.num_tasks, mc.task_embedding.dim, device=device)
        parts["task"] = make_task_embedding_module(emb, in_key=task_key)
        feature_keys.append(_keys.TASK_EMBEDDING)
        feature_dims.append(emb.get_out_dim())
    token = mc.map_token
    if cfg.curriculum.stage == 2:
        online = cfg.mapping.mode == "online"  # the env carries each sample's map
        entries = {}
        for name in ("centroid_origin", "centroid_first"):
            key = token.get(name)  # configs saved before they existed: None
            if key is not None and nested_key(key) not in keys:
                raise ConfigError(
                    f"model.map_token.{name}: no {nested_key(key)} in the observation; it has "
                    f"{keys}"
                )
            entries[name] = None if key is None else nested_key(key)
        parts["map_token"] = MapBankToken(
            map_token_encoder(cfg.mapping, cfg.model.map_token, device),
            read_maps=online,
            **entries,
        )
        if cfg.mapping.mode == "offline":
            load_map_banks(cfg, parts["map_token"])
    parts["fusion"] = GatedMapFusion(
        token.dim,
        feature_dims,
        feature_keys=feature_keys,
        zero_token=cfg.curriculum.stage == 1,
        gate_bias=token.gate_bias,
        device=device,
    )
    encoder = TensorDictSequential(*parts.values())
    avo = make_ppo_actor_critic(
        encoder,
        parts["fusion"].get_out_dim(),
        env.action_spec_unbatched,
        hidden_dim=mc.hidden_dim,
        num_layers=mc.num_layers,
        distribution=mc.distribution,
        init_scale=mc.get("init_scale", 1.0),  # configs saved before it existed: 1.0
        device=device,
    )
    parts["actor"] = avo.get_policy_head()
    parts["critic"] = avo.get_value_head()
    return parts, avo.get_policy_operator(), avo.get_value_operator()


def fit_state_norm(parts: nn.ModuleDict, env: EnvBase, steps: int, seed: int) -> None:
    """Fit ``parts["state_norm"]`` (if any) on ``"proprio"`` of ``steps`` random-policy steps of
    ``env``, seeded with ``seed`` (the global RNG is restored afterwards)."""
    if "state_norm" not in parts:
        return
    with torch.random.fork_rng(devices=[]), torch.no_grad():
        torch.manual_seed(seed)
        env.set_seed(seed)
        td = env.rollout(steps, random_policy(env), break_when_any_done=False)
    parts["state_norm"].fit(td[_keys.PROPRIO].reshape(-1, td[_keys.PROPRIO].shape[-1]))


def init_map_queries(cfg: DictConfig, parts: nn.ModuleDict) -> None:
    """Start the map token's semantic heads (``model.map_token.centroids``): the first at the
    names of ``model.map_token.queries`` embedded by the oracle encoder's text model (the map's
    own space), the others at clusters of the training maps' decoded vertices (offline maps);
    with offline maps, standardise their centroids with the training maps' statistics."""
    token = cfg.model.map_token
    if "map_token" not in parts or not token.centroids:
        return
    bank = parts["map_token"]
    queries = None
    if token.queries:
        from sbp_rl.modules.encoders.text import TextEncoder

        queries = TextEncoder()(list(token.queries))
    latent = None
    if bank.names:
        rows = bank.banks[bank.active + "_maps"]
        latent = rows.latent[rows.mask]
    bank.encoder.init_semantic_queries(latent, queries)
    if bank.names:  # offline maps: centroids standardised like the state, on the training maps
        bank.encoder.fit_centroid_norm(bank.raw_centroids("id"))


def load_map_banks(cfg: DictConfig, bank: nn.Module) -> None:
    """Load each evaluated split's offline maps into ``bank`` (named as :func:`eval_splits`: ``id``,
    ``ood``), then read ``id``, the training split. Every file is checked first (grid, encoder,
    decoder), and the banks are filled before any collector copies the policy."""
    from sbp_rl.mapping.map_file import load_map

    expect = map_expect(cfg.mapping, bank.encoder.decoder)
    for name, split in eval_splits(cfg).items():
        priors = map_priors(cfg, split)
        if priors is None:
            raise ConfigError("mapping.mode=offline reads prior maps: set mapping.map_dir")
        files = {0: priors} if isinstance(priors, str) else priors
        maps = {i: load_map(path, expect=expect) for i, path in files.items()}
        bank.load(maps, grid_config(cfg.mapping), name=name)
    bank.use("id")


def load_stage1(parts: nn.ModuleDict, path: Path) -> None:
    """Load a stage-1 checkpoint's policy into a stage-2 model: all but the new map-token module
    and the gate, which keeps this model's initial value."""
    state = load_checkpoint(path)
    if state.get("stage") != 1:
        warnings.warn(
            f"curriculum.init_from {str(path)!r} is a stage-{state.get('stage')} checkpoint, not stage 1",
            stacklevel=2,
        )
    gate = parts["fusion"].gate_logit.detach().clone()
    try:
        result = parts.load_state_dict(state["model"], strict=False)
    except RuntimeError as err:
        raise ConfigError(
            f"curriculum.init_from {str(path)!r} does not fit this model (compare the model group "
            f"with the stage-1 run's): {err}"
        ) from err
    missing = [k for k in result.missing_keys if not k.startswith("map_token.")]
    if missing or result.unexpected_keys:
        raise ConfigError(
            f"curriculum.init_from {str(path)!r} does not fit this model: missing {missing}, "
            f"unexpected {result.unexpected_keys}"
        )
    # Stage 1 never reads the token, so its gate logit is its untrained initial value: the
    # stage-2 model keeps its own (model.map_token.gate_bias of this run).
    parts["fusion"].gate_logit.data.copy_(gate)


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


def behaviour_log_ratio(actor: nn.Module, batch: TensorDictBase) -> float:
    """Mean ``|log pi(a|s) - log mu(a|s)|`` over ``batch``: ``pi`` the policy now, ``mu`` the one
    that collected it (its ``action_log_prob``).

    Before the first gradient step on a batch, 0 (up to float error) means the collector ran the
    current weights; with asynchronous workers it measures their policy lag.
    """
    with torch.no_grad():
        log_prob = actor.get_dist(batch.copy()).log_prob(batch["action"])
    return (log_prob - batch["action_log_prob"]).abs().mean().item()


def token_effect(parts: nn.ModuleDict, batch: TensorDictBase) -> float:
    """How much the map token moves the actor: mean ``|loc - loc_0|`` over ``batch`` and action
    dimensions, ``loc_0`` the actor's mean (before any squashing) with the gated token zeroed.

    0 means the policy ignores the map, whatever the gate; it is the measure of whether stage 2
    learnt to read it.
    """
    with torch.no_grad():
        td = batch.copy()
        for name, module in parts.items():
            if name not in ("actor", "critic"):
                td = module(td)
        head = parts["actor"]
        loc = head(td.copy())["loc"]
        embedding = td[_keys.EMBEDDING].clone()
        embedding[..., -parts["fusion"].token_dim :] = 0.0
        loc_0 = head(td.set(_keys.EMBEDDING, embedding))["loc"]
    return (loc - loc_0).abs().mean().item()


# ------------------------------------------------------------------------------------------------
# Run outputs
# ------------------------------------------------------------------------------------------------


def method_name(cfg: DictConfig) -> str:
    """The method the run trains, named by what its policy observes (:func:`sbp_rl.train.eval_files.ppo_method_name`)."""
    return eval_files.ppo_method_name(OmegaConf.to_container(cfg, resolve=True))


def write_eval_json(
    path: str | os.PathLike,
    cfg: DictConfig,
    metrics: Mapping[str, float],
    collected_frames: int,
    checkpoint: str | os.PathLike | None,
) -> Path:
    """Write ``eval.json`` (:func:`sbp_rl.train.eval_files.write_eval_json`) with the metrics of
    :data:`sbp_rl.train.eval_files.METRICS` and ``collected_frames``."""
    kept = {k: v for k, v in metrics.items() if k.rsplit("/", 1)[-1] in eval_files.METRICS}
    return eval_files.write_eval_json(
        path,
        method_name(cfg),
        cfg.env.env_id,
        kept,
        checkpoint,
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
