"""Factories of the BC recipe: config checks, demonstrations, map banks, models, evaluation, outputs.

Everything the loop in ``bc.py`` needs, in sections. Nothing here reads a hyperparameter that is
not in ``config.yaml``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn

from sbp_rl import keys as _keys
from sbp_rl.envs.config import DEPTH_OBS_MODES, RGB_OBS_MODES
from sbp_rl.errors import ConfigError
from sbp_rl.mapping.config import grid_config, make_decoder, map_expect
from sbp_rl.mapping.map_set import MapSet
from sbp_rl.modules.policy.map_bank import MapBankToken
from sbp_rl.paths import resolve_path
from sbp_rl.runs import check_values, nested_key
from sbp_rl.train.eval_files import BC_METHODS
from sbp_rl.train.models import map_token_encoder
from sbp_rl.train.scene_maps import check_maps, eval_splits, scene_ids

# ------------------------------------------------------------------------------------------------
# Config checks: everything that can be wrong is found before the data, a model or an env exists
# ------------------------------------------------------------------------------------------------

RESUME_GROUPS = ("seed", "env", "data", "mapping", "model", "loss", "optim")
"""Config groups that must not change when a run resumes (the step count may)."""
"""Command-line overrides that apply on top of a checkpoint's config in eval-only mode."""


def key_path(key: NestedKey) -> str:
    """``("agent", "qpos")`` -> ``"agent/qpos"`` (how the demo file names it)."""
    return key if isinstance(key, str) else "/".join(key)


def uses_image(cfg: DictConfig) -> bool:
    """Methods with a global image token (all but Uplifted, whose patch tokens are the image)."""
    return cfg.model.method in ("map_bc", "image_bc", "point_cloud")


def uses_depth(cfg: DictConfig) -> bool:
    """Methods that back-project the policy camera's depth."""
    return cfg.model.method in ("point_cloud", "uplifted")


def state_keys(cfg: DictConfig) -> list[NestedKey]:
    """The entries concatenated into ``"proprio"`` (``model.state_keys``)."""
    return [nested_key(k) for k in cfg.model.state_keys]


def task_key(cfg: DictConfig) -> NestedKey | None:
    """The task-id entry of the task embedding, or ``None`` without one."""
    te = cfg.model.task_embedding
    return nested_key(te.key) if te.dim > 0 else None


def demo_meta(cfg: DictConfig) -> tuple[Path, dict, dict[str, tuple[int, ...]]]:
    """The demo file, its JSON metadata and the shapes of its first episode's observation entries."""
    import h5py

    from sbp_rl.data import open_h5, trajectory_paths

    if not cfg.data.path:
        raise ConfigError(
            "data.path: set the demonstration file (.h5 of ManiSkill's RecordEpisode)"
        )
    h5_path, json_path = trajectory_paths(resolve_path(str(cfg.data.path)))
    for path in (h5_path, json_path):
        if not path.is_file():
            raise ConfigError(f"data.path: no demonstration file {str(path)!r}")
    try:
        meta = json.loads(json_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"data.path: {str(json_path)!r} is not valid JSON ({err})") from err
    if not isinstance(meta, dict) or not meta.get("episodes"):
        raise ConfigError(f"data.path: {str(json_path)!r} lists no episodes")
    if not isinstance(meta["episodes"][0], dict) or "episode_id" not in meta["episodes"][0]:
        raise ConfigError(f"data.path: {str(json_path)!r}: episodes[0] has no 'episode_id'")
    shapes: dict[str, tuple[int, ...]] = {}
    try:
        f = open_h5(h5_path)
    except ValueError as err:
        raise ConfigError(f"data.path: {err}") from err
    with f:
        first = f"traj_{meta['episodes'][0]['episode_id']}"
        if first not in f or "obs" not in f[first] or "actions" not in f[first]:
            raise ConfigError(
                f"data.path: {str(h5_path)!r} has no obs and actions for episode {first}"
            )

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset):
                shapes[name] = tuple(obj.shape[1:])

        f[first]["obs"].visititems(visit)
        shapes["__actions__"] = tuple(f[first]["actions"].shape[1:])
    return h5_path, meta, shapes


def policy_camera(cfg: DictConfig, shapes: Mapping[str, tuple[int, ...]]) -> str:
    """``model.camera``, or the demo file's first camera."""
    if cfg.model.camera is not None:
        return str(cfg.model.camera)
    cameras = sorted({k.split("/")[1] for k in shapes if k.startswith("sensor_data/")})
    if not cameras:
        raise ConfigError(
            "data.path: the demonstrations hold no camera frames (sensor_data); record them with "
            "an image obs_mode (rgb, or rgb+depth+segmentation for Point Cloud and Uplifted)"
        )
    return cameras[0]


def required_obs(cfg: DictConfig, camera: str | None) -> list[NestedKey]:
    """Observation entries the method reads from each step (the demo file must hold them)."""
    keys: list[NestedKey] = list(state_keys(cfg))
    if task_key(cfg) is not None:
        keys.append(task_key(cfg))
    if camera is not None and (uses_image(cfg) or uses_depth(cfg)):
        keys.append(_keys.camera_key(camera, _keys.RGB))
    if camera is not None and uses_depth(cfg):
        keys.append(_keys.camera_key(camera, _keys.DEPTH))
        keys.append(_keys.camera_key(camera, _keys.INTRINSIC_CV, _keys.SENSOR_PARAM))
        keys.append(_keys.camera_key(camera, _keys.EXTRINSIC_CV, _keys.SENSOR_PARAM))
    return list(dict.fromkeys(keys))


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
    "seed": (int, 0, None),
    "env.num_envs": (int, 1, None),
    "env.max_episode_steps": (int, 1, None),
    "env.camera_size": (int, 1, None),
    "data.num_episodes": (int, 1, None),
    "data.batch_size": (int, 1, None),
    "model.image.out_dim": (int, 1, None),
    "model.task_embedding.dim": (int, 0, None),
    "model.map_token.dim": (int, 1, None),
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
    check_values(cfg, VALUE_RULES, optional=["env.max_episode_steps", "data.num_episodes"])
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
    if m.map_token.aggregator not in ("pointnet", "point_transformer"):
        raise ConfigError(
            "model.map_token.aggregator must be 'pointnet' or 'point_transformer', got "
            f"{m.map_token.aggregator!r}"
        )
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
# Demonstrations
# ------------------------------------------------------------------------------------------------


def load_demos(cfg: DictConfig, device: torch.device | str = "cpu"):
    """The training samples: per step the observation entries the method reads, the expert chunk
    ``"action_chunk" [H, A]``, its padding ``"action_is_pad" [H]`` and the scene id.

    Images stay uint8 and depth int16 (as recorded); the per-episode map is not copied into the
    samples, the policy's map bank looks it up by ``("extra", "scene_id")``.

    Returns:
        tuple: the samples (a TensorDict ``[N]``), the episode metadata, the model dimensions
        ``{"action": A, "proprio": P}`` and the policy camera (``None`` when no frame is read).
    """
    from sbp_rl.data import action_chunks, read_trajectories

    h5_path, _, shapes = demo_meta(cfg)
    camera = policy_camera(cfg, shapes) if (uses_image(cfg) or uses_depth(cfg)) else None
    keys = required_obs(cfg, camera)
    episodes = None
    if cfg.data.num_episodes is not None:
        meta = json.loads(h5_path.with_suffix(".json").read_text())
        episodes = [int(ep["episode_id"]) for ep in meta["episodes"][: cfg.data.num_episodes]]
    td, meta = read_trajectories(h5_path, episodes=episodes, obs_keys=[key_path(k) for k in keys])
    chunk, is_pad = action_chunks(td, cfg.model.act.chunk_size)
    samples = td.select(*keys)
    samples.set("action_chunk", chunk)
    samples.set("action_is_pad", is_pad)
    ids = torch.tensor([int(ep.get("scene_id") or 0) for ep in meta], dtype=torch.int64)
    samples.set(_keys.SCENE_ID, ids[td["episode"]])
    proprio = sum(int(np.prod(shapes[key_path(k)])) for k in state_keys(cfg))
    dims = {"action": int(chunk.shape[-1]), "proprio": proprio}
    return samples.to(device), meta, dims, camera


def make_replay_buffer(samples: TensorDictBase, batch_size: int, generator: torch.Generator):
    """A TorchRL replay buffer over the samples (uniform minibatches drawn with ``generator``)."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers import RandomSampler

    rb = ReplayBuffer(
        storage=LazyTensorStorage(samples.shape[0], device=samples.device),
        sampler=RandomSampler(),
        batch_size=batch_size,
        generator=generator,
    )
    rb.extend(samples)
    return rb


# ------------------------------------------------------------------------------------------------
# Models
# ------------------------------------------------------------------------------------------------


class Concat(nn.Module):
    """Concatenate ``[..., S_i]`` state entries along the last dimension, as float32."""

    def forward(self, *xs: torch.Tensor) -> torch.Tensor:
        return torch.cat([x.float() for x in xs], dim=-1)


def make_bc_policy(
    cfg: DictConfig, dims: Mapping[str, int], camera: str | None, device: torch.device
) -> tuple[nn.ModuleDict, TensorDictSequential]:
    """The policy's named parts and the policy (parts in order, ending in the ACT head).

    Tokens, by method (the ACT transformer and its hyperparameters are shared):

    - Image-BC: image features, proprio, task embedding;
    - Map-BC: those plus the map token (bank lookup by scene id -> frozen decoder ->
      aggregator -> attention pool, :class:`MapBankToken`);
    - Point Cloud: those plus the egocentric point-cloud token;
    - Uplifted: the image's patch tokens at their 3D positions (3D RoPE), proprio, task embedding.
    """
    from sbp_rl.modules.baselines.point_cloud import PointCloudEncoder, make_point_cloud_module
    from sbp_rl.modules.baselines.uplift import (
        UPLIFT_COORDS,
        UPLIFT_MASK,
        UPLIFT_TOKENS,
        UpliftedPatchTokens,
        make_uplift_module,
    )
    from sbp_rl.modules.encoders.image import SmallCNN, make_image_encoder_module
    from sbp_rl.modules.policy.act import ACTPolicy
    from sbp_rl.modules.policy.task_embedding import TaskEmbedding, make_task_embedding_module

    mc, method = cfg.model, cfg.model.method
    parts = nn.ModuleDict()
    keys: list[NestedKey] = []
    token_dims: list[int] = []
    seq: dict[str, Any] = {}
    parts["proprio"] = TensorDictModule(Concat(), in_keys=state_keys(cfg), out_keys=[_keys.PROPRIO])
    if uses_image(cfg):
        cnn = SmallCNN(mc.image.out_dim, list(mc.image.channels), device=device)
        parts["image"] = make_image_encoder_module(cnn, camera)
        keys.append(_keys.IMAGE_FEATURES)
        token_dims.append(cnn.get_out_dim())
    if method == "uplifted":
        up = mc.uplift
        enc = UpliftedPatchTokens(
            up.dim, list(mc.image.channels), up.far, up.min_valid_fraction, device=device
        )
        parts["uplift"] = make_uplift_module(enc, camera)
        keys.append(UPLIFT_TOKENS)
        token_dims.append(enc.get_out_dim())
        seq = {
            "sequence_keys": [UPLIFT_TOKENS],
            "mask_keys": {UPLIFT_TOKENS: UPLIFT_MASK},
            "position_keys": {UPLIFT_TOKENS: UPLIFT_COORDS},
            "rope_wavelengths": (up.rope_min_wavelength, up.rope_max_wavelength),
        }
    keys.append(_keys.PROPRIO)
    token_dims.append(int(dims["proprio"]))
    if task_key(cfg) is not None:
        emb = TaskEmbedding(mc.task_embedding.num_tasks, mc.task_embedding.dim, device=device)
        parts["task"] = make_task_embedding_module(emb, in_key=task_key(cfg))
        keys.append(_keys.TASK_EMBEDDING)
        token_dims.append(emb.get_out_dim())
    if method == "map_bc":
        parts["map_token"] = MapBankToken(
            map_token_encoder(cfg.mapping, cfg.model.map_token, device)
        ).to(device)
        keys.append(_keys.MAP_TOKEN)
        token_dims.append(mc.map_token.dim)
    if method == "point_cloud":
        pc = mc.point_cloud
        enc = PointCloudEncoder(
            pc.dim,
            list(pc.hidden_dims),
            pc.point_dim,
            pc.stride,
            pc.use_rgb,
            pc.frame,
            pc.far,
            device=device,
        )
        parts["point_cloud"] = make_point_cloud_module(enc, camera)
        keys.append(("pointcloud", "embedding"))
        token_dims.append(enc.get_out_dim())
    a = mc.act
    parts["act"] = ACTPolicy(
        token_dims,
        int(dims["action"]),
        token_keys=keys,
        chunk_size=a.chunk_size,
        d_model=a.d_model,
        num_heads=a.num_heads,
        num_encoder_layers=a.num_encoder_layers,
        num_decoder_layers=a.num_decoder_layers,
        dim_feedforward=a.dim_feedforward,
        dropout=a.dropout,
        device=device,
        **seq,
    )
    return parts, TensorDictSequential(*parts.values())


def load_map_bank(parts: nn.ModuleDict, cfg: DictConfig, split: str | None) -> None:
    """Fill the Map-BC bank with the maps of ``split`` (no-op for the other methods).

    Every map file is checked against the grid, the encoder and the bank's decoder.
    """
    from sbp_rl.mapping.map_file import load_map

    if "map_token" not in parts:
        return
    bank = parts["map_token"]
    expect = map_expect(cfg.mapping, bank.encoder.decoder)
    files = MapSet.from_config(cfg.mapping).paths(split, scene_ids(cfg, split) or [0])
    maps = {i: load_map(path, expect=expect) for i, path in files.items()}
    bank.load(maps, grid_config(cfg.mapping))


# ------------------------------------------------------------------------------------------------
# Evaluation
# ------------------------------------------------------------------------------------------------


def make_eval_env(cfg: DictConfig, split: str | None):
    """The ManiSkillEnv of ``env.*`` on ``split`` (the policy builds its own inputs)."""
    from sbp_rl.envs.config import make_env

    return make_env(cfg.env, split)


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


class ChunkActor:
    """ACT at evaluation: a chunk predicted every step (on the policy's parameters' device; the
    env may simulate elsewhere), the executed action the temporal ensemble of every chunk that
    covers the step (``ensemble_m`` its temperature; ``None`` executes each chunk's first
    action). :meth:`reset` clears the ensemble; both go to :func:`sbp_rl.train.evaluation.evaluate`
    (``act=actor, on_reset=actor.reset``)."""

    def __init__(self, policy: nn.Module, env, ensemble_m: float | None) -> None:
        from sbp_rl.modules.policy.act import TemporalEnsemble

        self.policy, self.env, self.ensemble_m = policy, env, ensemble_m
        self.ensemble = TemporalEnsemble(ensemble_m if ensemble_m is not None else 0.0)
        self.device = next(iter(policy.parameters())).device

    def reset(self) -> None:
        self.ensemble.reset()

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        n = max(1, self.env.batch_size.numel())
        chunk = self.policy(td.clone(False).to(self.device))["action_chunk"]
        flat = chunk.reshape(n, *chunk.shape[-2:])
        act = self.ensemble(flat) if self.ensemble_m is not None else flat[:, 0]
        return td.set("action", act.reshape(*chunk.shape[:-2], -1).to(self.env.device))


# ------------------------------------------------------------------------------------------------
# Run outputs and distribution
# ------------------------------------------------------------------------------------------------


def init_distributed() -> tuple[int, int, torch.device | None]:
    """Join the torchrun process group when ``WORLD_SIZE > 1``: ``(rank, world size, device)``.

    The backend is NCCL on CUDA (one GPU per local rank) and gloo on CPU; ``device`` is that
    rank's GPU, or ``None`` (let ``optim.device`` decide) when running alone.
    """
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, None
    cuda = torch.cuda.is_available()
    dist.init_process_group("nccl" if cuda else "gloo")
    device = None
    if cuda:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    return dist.get_rank(), world, device


def parameter_digests(params: Sequence[torch.Tensor], world: int) -> list[float]:
    """Every rank's sum of ``|p|`` over its parameters (all equal when the ranks are in sync)."""
    total = torch.stack([p.detach().double().abs().sum() for p in params]).sum()
    if world <= 1:
        return [total.item()]
    import torch.distributed as dist

    gathered = [torch.zeros_like(total) for _ in range(world)]
    dist.all_gather(gathered, total)
    return [g.item() for g in gathered]
