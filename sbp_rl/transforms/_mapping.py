"""Online latent mapping (the paper's Algorithm 1) as a TorchRL transform."""

from __future__ import annotations

import copy
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from tensordict import NestedKey, TensorDictBase
from torch import Tensor, nn
from torch.profiler import record_function
from torchrl.data import Categorical, TensorSpec, Unbounded
from torchrl.envs import EnvBase, Transform
from torchrl.envs.transforms.utils import _get_reset

from sbp_rl import keys as _keys
from sbp_rl.envs.camera_capture import CameraCapture
from sbp_rl.geometry import backproject_patches, depth_to_metres, project
from sbp_rl.modules.encoders.patch import PatchEncoder
from sbp_rl.modules.latent_map.decoder import LatentDecoder
from sbp_rl.modules.latent_map.grid_config import GridConfig
from sbp_rl.modules.latent_map.hash_grid import HashGridMap
from sbp_rl.modules.latent_map.row_adam import RowSparseAdam
from sbp_rl.modules.latent_map.sparse_map import SparseMap
from sbp_rl.modules.latent_map.trilinear import RowPlan

__all__ = ["LatentMapTransform"]

PriorLike = SparseMap | str | os.PathLike
Priors = PriorLike | Mapping[int, PriorLike] | Sequence[PriorLike] | None

_CAMERA_ENTRIES = (
    (_keys.SENSOR_DATA, _keys.RGB),
    (_keys.SENSOR_DATA, _keys.DEPTH),
    (_keys.SENSOR_DATA, _keys.SEGMENTATION),
    (_keys.SENSOR_PARAM, _keys.INTRINSIC_CV),
    (_keys.SENSOR_PARAM, _keys.EXTRINSIC_CV),
)


def _valid_first(points: Tensor, targets: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Each map's valid points first (in order), cut to the most valid points of any map."""
    most = int(valid.sum(-1).max())
    if most == valid.shape[1]:
        return points, targets, valid
    order = torch.argsort((~valid).to(torch.uint8), dim=1, stable=True)[:, :most]
    return (
        points.gather(1, order[..., None].expand(-1, -1, points.shape[-1])),
        targets.gather(1, order[..., None].expand(-1, -1, targets.shape[-1])),
        valid.gather(1, order),
    )


def _load_prior(prior: PriorLike) -> SparseMap:
    if isinstance(prior, SparseMap):
        return prior
    from sbp_rl.mapping.map_file import load_map

    return load_map(prior)


@dataclass
class _PendingUpdate:
    """An update whose frame is taken but not fitted yet."""

    steps_left: int
    ids: Tensor  # the envs it updates
    frames: TensorDictBase | CameraCapture


class LatentMapTransform(Transform):
    """Give an RGB-D environment a persistent latent map, refined online from what its cameras see.

    Each env ``i`` owns a map ``psi_i`` (one slot of a :class:`~sbp_rl.modules.HashGridMap`). At
    its reset the map starts from the offline prior of that env's scene (``scene_key``) and its
    optimiser state and step counter ``tau_i`` restart. In ``mode="online"``, on steps
    ``tau_i = T, 2T, ...`` (``T = update_every``) the transform builds ``D_tau`` from that step's
    RGB-D frames (patch embeddings from ``encoder``, back-projected patch centres) and runs
    exactly ``K = steps_per_update`` :class:`~sbp_rl.modules.RowSparseAdam` steps on ``psi`` only,
    minimising ``1 - cos(D_theta(F_psi(x)), y)`` with the decoder frozen. No update is built from
    a frame taken while the env grasps (``pause_while_grasped``) or with no valid point, and no
    pixel with an excluded segmentation id (the robot's links by default) enters ``D_tau``: a
    patch's target is pooled over its other pixels when the encoder can
    (``encoder.pools_pixel_mask``, the oracle), and a patch that shows the robot is left out
    when it cannot (a ViT token), as :func:`~sbp_rl.mapping.dataset.build_dataset` does offline.
    All updating envs take their optimiser steps together; each map's loss is the mean over its
    own points, so the result equals per-env steps. The K steps read only the rows ``D_tau``
    touches; with a frozen :class:`~sbp_rl.modules.latent_map.decoder.LatentDecoder` they use its
    hand-written backward pass (:meth:`~sbp_rl.modules.latent_map.decoder.LatentDecoder.cosine_objective`,
    about 2x faster than autograd on CPU), any other decoder goes through autograd.

    Camera frames come from the step's observation when it holds every camera key, otherwise from
    the env's ``render_cameras()`` (ManiSkillEnv in ``obs_mode="state"``), only on update steps.
    Before such a step an env with ``request_camera_capture()`` (ManiSkillEnv, CPU simulation) is
    asked to start the capture right after the step's physics, so the render overlaps the rest of
    the step. A batched env renders at the update step instead: for the overlap, give each worker
    its own transform (``ParallelEnv(n, lambda: TransformedEnv(ManiSkillEnv(...), ...))``).

    ``update_delay=d`` fits ``D_tau`` (still built from step ``tau``'s frame) ``d`` steps later,
    at step ``tau + d``, whose outputs are the first to show it, as a mapping thread beside a
    robot's control loop would. With captures ahead and ``d = T`` the render of each update's
    frame runs while the env takes a whole period of steps and fits the previous update, instead
    of stalling the update step (PickCube on 2 CPU cores: 110 frames/s instead of 65,
    ``benchmarks/online_mapping.py``). An env reset before its pending update lands drops it.

    Outputs, for the finest level's ``M`` vertices (``d = L * c``): ``("map", "coords")``
    ``[*B, M, 3]``, ``("map", "latent")`` ``[*B, M, d]`` (detached: the policy objective never
    optimises ``psi``) and ``("map", "mask")`` ``[*B, M]`` (observed and in bounds).
    The map lives in the transform's buffers, never in the tensordict; the readouts are shared,
    read-only tensors (replaced, never modified in place, when a map changes), so steps between
    updates copy nothing.

    Args:
        grid (HashGridMap or GridConfig): the map geometry; a config builds ``num_maps`` maps
            (one per env) on the data's device at the first reset.
        decoder (nn.Module): ``D_theta``, latents ``[..., d]`` to embeddings ``[..., k]``.
        encoder (PatchEncoder, optional): images to patch embeddings; needed for ``"online"``.
        cameras (sequence of str): camera names read under ``"sensor_data"``/``"sensor_param"``.

    Keyword Args:
        update_every (int): ``T``. Defaults to ``5``.
        steps_per_update (int): ``K``. Defaults to ``20``.
        update_delay (int): ``d`` in ``[0, T]``, steps between a frame and the update it builds.
            Defaults to ``0`` (Algorithm 1 as published: the update step's outputs show it).
        lr (float): learning rate of the map optimiser. Defaults to ``1e-2``.
        mode (str): ``"online"`` or ``"offline"`` (the prior as it is: no updates, no camera
            work). Defaults to ``"online"``.
        priors: ``None`` (fresh maps), one :class:`~sbp_rl.modules.latent_map.hash_grid.SparseMap` or map
            file for every env, or a mapping / sequence from scene id to map (file).
        exclude_ids: ``"robot"`` (the env's ``robot_segmentation_ids``), a 1-D tensor of ids, or
            ``None``. Defaults to ``"robot"``.
        pause_while_grasped (bool): no update from a frame taken while ``grasp_key`` is true.
            Defaults to ``True``.
        grasp_key (NestedKey): whether the gripper holds something. Defaults to
            ``"is_grasped"``, the task's ``evaluate()`` entry that
            :class:`~sbp_rl.envs.ManiSkillEnv` writes in every obs mode (``("extra",
            "is_grasped")`` holds the same in the ``state_dict`` and camera modes).
        scene_key (NestedKey): the scene id that selects each env's prior. Defaults to
            ``"scene_id"``, the task's ``evaluate()`` entry (``("extra", "scene_id")`` in the
            ``state_dict`` and camera modes).
        out_keys (sequence of 3 NestedKey): coords, latent and mask keys.
        train_decoder (bool): also train the decoder online (a plain Adam, ``decoder_lr``).
            Defaults to ``False``.
        far (float, optional): depth beyond this (metres) is invalid.
        min_valid_fraction (float): fraction of a patch's pixels that must be valid. Defaults to
            ``0.5``.
        clear_free_space (bool): beyond the paper: on each update, finest vertices that the frame
            sees through (in front of the observed depth by more than half a finest cell) are
            marked unobserved, so the old place of a moved object leaves ``("map", "mask")`` and
            the map's queries. Defaults to ``False`` (Algorithm 1 as published).
        num_maps (int, optional): number of maps when ``grid`` is a config; defaults to the
            env's batch size.

    Examples:
        >>> from torchrl.data import Composite
        >>> from sbp_rl.modules.latent_map.decoder import LatentDecoder
        >>> from sbp_rl.modules.latent_map.hash_grid import GridConfig
        >>> from sbp_rl.modules.encoders.patch import OracleSemanticEncoder
        >>> grid = GridConfig((-1, -1, 0), (1, 1, 1), (0.24, 0.12), 32, False, None)
        >>> encoder = OracleSemanticEncoder({16: "table", 18: "cube"})
        >>> t = LatentMapTransform(grid, LatentDecoder(64, encoder.embed_dim), encoder, cameras=["base_camera"])
        >>> t.num_vertices, t.latent_dim
        (3240, 64)
        >>> spec = t.transform_observation_spec(Composite(shape=(4,)))
        >>> spec["map", "latent"].shape, spec["map", "mask"].dtype
        (torch.Size([4, 3240, 64]), torch.bool)

        Wrap any env whose observations (or ``render_cameras()``) hold the cameras:
        ``TransformedEnv(ManiSkillEnv("PickCube-v1"), t)``; the map is refreshed every
        ``update_every`` steps and read out as ``("map", ...)`` entries.
    """

    def __init__(
        self,
        grid: HashGridMap | GridConfig,
        decoder: nn.Module,
        encoder: PatchEncoder | None = None,
        cameras: Sequence[str] = ("base_camera",),
        *,
        update_every: int = 5,
        steps_per_update: int = 20,
        update_delay: int = 0,
        lr: float = 1e-2,
        mode: Literal["online", "offline"] = "online",
        priors: Priors = None,
        exclude_ids: Literal["robot"] | Tensor | Sequence[int] | None = "robot",
        pause_while_grasped: bool = True,
        grasp_key: NestedKey = "is_grasped",
        scene_key: NestedKey = "scene_id",
        out_keys: Sequence[NestedKey] = (_keys.MAP_COORDS, _keys.MAP_LATENT, _keys.MAP_MASK),
        train_decoder: bool = False,
        decoder_lr: float = 1e-4,
        far: float | None = None,
        min_valid_fraction: float = 0.5,
        clear_free_space: bool = False,
        num_maps: int | None = None,
        reset_key: NestedKey | None = None,
    ) -> None:
        if mode not in ("online", "offline"):
            raise ValueError(f"mode must be 'online' or 'offline', got {mode!r}")
        if mode == "online" and encoder is None:
            raise ValueError("mode='online' needs a patch encoder (encoder=...)")
        if update_every < 1 or steps_per_update < 1:
            raise ValueError(
                f"update_every and steps_per_update must be >= 1, got {update_every} and {steps_per_update}"
            )
        if not 0 <= update_delay <= update_every:
            raise ValueError(
                f"update_delay must be in [0, update_every={update_every}], got {update_delay}"
            )
        if not isinstance(grid, HashGridMap | GridConfig):
            raise TypeError(
                f"grid must be a HashGridMap or a GridConfig, got {type(grid).__name__}"
            )
        if len(out_keys) != 3:
            raise ValueError(f"out_keys must be (coords, latent, mask) keys, got {out_keys}")
        cameras = [cameras] if isinstance(cameras, str) else list(cameras)
        in_keys = [(group, cam, name) for cam in cameras for group, name in _CAMERA_ENTRIES]
        super().__init__(in_keys=in_keys, out_keys=list(out_keys))
        self.config = grid.config if isinstance(grid, HashGridMap) else grid
        self.grid: HashGridMap | None = grid if isinstance(grid, HashGridMap) else None
        self.decoder = decoder
        self.encoder = encoder
        self.cameras = cameras
        self.update_every, self.steps_per_update, self.lr = (
            int(update_every),
            int(steps_per_update),
            lr,
        )
        self.update_delay = int(update_delay)
        self.mode = mode
        self.pause_while_grasped = pause_while_grasped
        self.grasp_key = grasp_key
        self.scene_key = scene_key
        self.train_decoder = train_decoder
        self.decoder_lr = decoder_lr
        self.far, self.min_valid_fraction = far, min_valid_fraction
        self.clear_free_space = clear_free_space
        self.num_maps = grid.num_maps if isinstance(grid, HashGridMap) else num_maps
        self._exclude = exclude_ids
        self._priors = priors
        self._prior_cache: dict[Any, SparseMap] = {}
        self._optim: RowSparseAdam | None = None
        self._decoder_optim: torch.optim.Optimizer | None = None
        self._latent: Tensor | None = None
        self.register_buffer("tau", torch.zeros(0, dtype=torch.long))
        if reset_key is not None:
            self.reset_key = reset_key
        self.decoder.requires_grad_(train_decoder)
        self.num_updates = 0  # map-update rounds run (any env), for tests and logs
        self._captures_ahead: bool | None = None  # set at the first reset
        self._capture: CameraCapture | None = None  # the coming step's capture, when asked ahead
        self._pending: list[_PendingUpdate] = []

    # ------------------------------------------------------------------ specs
    @property
    def num_vertices(self) -> int:
        """``M``: vertices of the finest level."""
        return self.config.vertices_per_level[-1]

    @property
    def latent_dim(self) -> int:
        """``d = L * c``."""
        return len(self.config.resolutions) * self.config.features_per_level

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        batch, device = observation_spec.shape, observation_spec.device
        m, d = self.num_vertices, self.latent_dim
        coords, latent, mask = self.out_keys
        observation_spec[coords] = Unbounded(shape=(*batch, m, 3), device=device)
        observation_spec[latent] = Unbounded(shape=(*batch, m, d), device=device)
        observation_spec[mask] = Categorical(2, shape=(*batch, m), dtype=torch.bool, device=device)
        return observation_spec

    # ------------------------------------------------------------------ lazy state
    @property
    def reset_key(self) -> NestedKey:
        key = self.__dict__.get("_reset_key")
        if key is None:
            keys = self.parent.reset_keys
            if len(keys) > 1:
                raise RuntimeError(
                    f"{type(self).__name__}: several reset keys {keys}; pass reset_key=..."
                )
            key = self._reset_key = keys[0]
        return key

    @reset_key.setter
    def reset_key(self, value: NestedKey) -> None:
        self._reset_key = value

    def _maps_for(self, td: TensorDictBase) -> int:
        n = max(1, td.batch_size.numel())
        if self.num_maps is not None and self.num_maps != n:
            raise ValueError(
                f"the transform holds {self.num_maps} maps but the env batch has {n} envs"
            )
        return n

    def _initialise(self, td: TensorDictBase) -> None:
        n = self._maps_for(td)
        device = td.device if td.device is not None else torch.device("cpu")
        if self.grid is None:
            self.grid = HashGridMap.from_config(
                self.config, num_maps=n, init_scale=0.0, device=device
            )
        self.num_maps = n
        self.decoder.to(device)
        if self.encoder is not None:
            self.encoder.to(device)
        self.tau = torch.zeros(n, dtype=torch.long, device=device)
        self._optim = RowSparseAdam([self.grid.table], lr=self.lr)
        if self.train_decoder:
            self._decoder_optim = torch.optim.Adam(self.decoder.parameters(), lr=self.decoder_lr)
        self._coords = self.grid.vertex_coords(-1)
        self._latent = torch.zeros(n, self._coords.shape[0], self.grid.get_out_dim(), device=device)
        self._mask = torch.zeros(n, self._coords.shape[0], dtype=torch.bool, device=device)

    @property
    def initialised(self) -> bool:
        return self._optim is not None

    def _exclude_ids(self) -> Tensor | None:
        if isinstance(self._exclude, str):
            if self._exclude != "robot":
                raise ValueError(
                    f"exclude_ids must be 'robot', a tensor of ids or None, got {self._exclude!r}"
                )
            base = self.parent.base_env if self.parent is not None else None
            ids = getattr(base, "robot_segmentation_ids", None)
            if ids is None:
                raise AttributeError(
                    "exclude_ids='robot' needs the env to expose robot_segmentation_ids "
                    "(ManiSkillEnv does); pass exclude_ids=None or a tensor of ids"
                )
            if not isinstance(ids, Tensor | list):  # ParallelEnv: a dispatcher over the workers
                ids = list(ids)
            if isinstance(ids, list):  # a batched env's workers each answer
                ids = torch.cat([torch.as_tensor(i).flatten() for i in ids]).unique()
            self._exclude = torch.as_tensor(ids).flatten().long().cpu()
        if self._exclude is None:
            return None
        return torch.as_tensor(self._exclude).flatten().long()

    def _grasped(self, td: TensorDictBase) -> Tensor:
        grasped = td.get(self.grasp_key, None)
        if grasped is None:
            raise KeyError(
                f"{type(self).__name__}: pause_while_grasped=True but the env has no "
                f"{self.grasp_key!r} entry; pass grasp_key=... (e.g. ('extra', 'is_grasped')) or "
                "pause_while_grasped=False"
            )
        return grasped

    # ------------------------------------------------------------------ priors
    def _prior(self, scene: Any) -> SparseMap | None:
        priors = self._priors
        if priors is None:
            return None
        if isinstance(priors, SparseMap | str | os.PathLike):
            key, source = "all", priors
        else:
            key = int(scene) if scene is not None else None
            if key is None:
                raise KeyError(
                    f"priors are indexed by scene id but the env provides no {self.scene_key!r} entry"
                )
            try:
                source = priors[key]
            except (KeyError, IndexError) as err:
                known = sorted(priors) if isinstance(priors, Mapping) else f"0..{len(priors) - 1}"
                raise KeyError(
                    f"no offline map prior for scene id {key}; priors cover {known}"
                ) from err
        if key not in self._prior_cache:
            prior = _load_prior(source)
            self._check_prior(key, prior)
            self._prior_cache[key] = prior.to(self.grid.table.device, self.grid.table.dtype)
        return self._prior_cache[key]

    def _check_prior(self, key: Any, prior: SparseMap) -> None:
        problems = dict(prior.config.differences(self.config))
        fingerprint = getattr(self.decoder, "fingerprint", None)
        if prior.decoder_fingerprint is not None and fingerprint is not None:
            if prior.decoder_fingerprint != fingerprint():
                problems["decoder_fingerprint"] = (prior.decoder_fingerprint, fingerprint())
        if (
            prior.encoder_name is not None
            and self.encoder is not None
            and prior.encoder_name != self.encoder.name
        ):
            problems["encoder_name"] = (prior.encoder_name, self.encoder.name)
        if problems:
            detail = ", ".join(
                f"{k}: prior {a!r} vs transform {b!r}" for k, (a, b) in problems.items()
            )
            raise ValueError(
                f"offline map prior for scene {key} does not fit this transform: {detail}"
            )

    # ------------------------------------------------------------------ hooks
    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        if not self.initialised:
            self._initialise(tensordict_reset)
        if self._captures_ahead is None:
            self._captures_ahead = self._find_captures_ahead(tensordict_reset)
        reset = _get_reset(self.reset_key, tensordict).reshape(-1)
        if reset.numel() == 1 and self.num_maps > 1:
            reset = reset.expand(self.num_maps)
        ids = reset.nonzero().flatten().to(self.grid.table.device)
        if ids.numel():
            flat = tensordict_reset.reshape(-1)
            scenes = flat.get(self.scene_key, None)
            priors = [self._prior(None if scenes is None else scenes[i]) for i in ids.tolist()]
            self.grid.reset_maps(ids, values=priors if any(p is not None for p in priors) else None)
            self._optim.reset_state(ids)
            self.tau[ids] = 0
            for update in self._pending:  # a frame of the ended episode never reaches the new map
                update.ids = update.ids[~torch.isin(update.ids, ids)]
            self._refresh_latents(ids)
        return self._write(tensordict_reset)

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._reset(tensordict, tensordict_reset)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        # Before a step that will update a map, an env that renders on demand starts that step's
        # capture as soon as its physics is done, so the render overlaps the rest of the step.
        if self._captures_ahead:
            due = (self.tau + 1) % self.update_every == 0
            if self.pause_while_grasped and due.any():
                grasped = tensordict.get(self.grasp_key, None)
                if grasped is not None:  # grasping now: most likely still grasping, so paused
                    due &= ~grasped.reshape(-1).to(due.device).bool()
            if due.any():
                self._capture = self.parent.base_env.request_camera_capture()
        return tensordict

    def set_container(self, container: Transform | EnvBase) -> None:
        self._captures_ahead = None  # found again at the next reset, for the new parent
        self._capture, self._pending = None, []  # the old parent's frames
        super().set_container(container)

    def _find_captures_ahead(self, tensordict_reset: TensorDictBase) -> bool:
        """Whether this transform renders its frames on demand from an env that can start a
        step's capture early (``request_camera_capture``, e.g. ManiSkillEnv in state mode).

        Asked of the env's class: a batched env answers any attribute with a dispatcher to its
        workers, and one that has no such method would fail inside them.
        """
        keys = tensordict_reset.keys(True)
        if self.mode != "online" or all(k in keys for k in self.in_keys) or self.parent is None:
            return False
        return callable(getattr(type(self.parent.base_env), "request_camera_capture", None))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if not self.initialised:
            raise RuntimeError(f"{type(self).__name__}: reset the env before stepping it")
        self.tau += 1
        capture, self._capture = self._capture, None
        if self.mode == "online":
            due = self.tau % self.update_every == 0
            if self.pause_while_grasped and due.any():
                due &= ~self._grasped(next_tensordict).reshape(-1).to(due.device).bool()
            if due.any():
                frames = self._frames_now(next_tensordict, capture)
                self._pending.append(
                    _PendingUpdate(self.update_delay, due.nonzero().flatten(), frames)
                )
            self._run_pending()
        return self._write(next_tensordict)

    def _frames_now(
        self, next_tensordict: TensorDictBase, capture: CameraCapture | None
    ) -> TensorDictBase | CameraCapture:
        """This step's frames, or the capture that holds them (collected when its update runs)."""
        if capture is not None:
            return capture
        with record_function("LatentMapTransform.render"):
            frames = self._frames(next_tensordict)
        # A delayed update keeps them past this step: batched envs reuse their observation
        # buffers, and a GPU renderer hands out views of its own.
        return frames.clone() if self.update_delay else frames

    def _run_pending(self) -> None:
        """Fit the updates whose delay is over, oldest first."""
        ready = [update for update in self._pending if update.steps_left == 0]
        self._pending = [update for update in self._pending if update.steps_left > 0]
        for update in self._pending:
            update.steps_left -= 1
        for update in ready:
            frames = update.frames
            if not update.ids.numel():  # every env of it was reset
                continue
            if isinstance(frames, CameraCapture):
                if frames.status == "dropped":  # a batched env's reset dropped it for all its envs
                    continue
                with record_function("LatentMapTransform.render"):  # waits for the render
                    frames = frames.frames()
            self._update(frames, update.ids)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(
            f"{type(self).__name__} maps a live env's frames in order; it cannot run on replay or "
            "shuffled data. Store the ('map', ...) outputs it writes during collection instead."
        )

    # ------------------------------------------------------------------ mapping
    def _frames(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        """The camera entries of the step's observation, or a render of the env's cameras."""
        keys = next_tensordict.keys(True)
        if all(k in keys for k in self.in_keys):
            return next_tensordict.select(*self.in_keys)
        base = self.parent.base_env if self.parent is not None else None
        render = getattr(base, "render_cameras", None)
        if render is None:
            missing = [k for k in self.in_keys if k not in keys]
            raise KeyError(
                f"{type(self).__name__} needs camera entries {missing} (e.g. rgb [H, W, 3] uint8, depth "
                "[H, W, 1], segmentation [H, W, 1], intrinsic_cv [3, 3], extrinsic_cv [3, 4]) in the "
                "observation, or an env with render_cameras()"
            )
        frames = render()
        if isinstance(frames, list):  # SerialEnv / ParallelEnv dispatch
            frames = torch.stack(frames)
        return frames

    def _camera(
        self, frames: TensorDictBase, cam: str, name: str, group: str, shape: tuple
    ) -> Tensor:
        key = (group, cam, name)
        value = frames.get(key, None)
        if value is None:
            raise KeyError(
                f"{type(self).__name__}: missing {key}, expected shape [*batch, {', '.join(map(str, shape))}]"
            )
        trailing = value.shape[frames.batch_dims :]
        if len(trailing) != len(shape) or any(
            s != -1 and s != t for s, t in zip(shape, trailing, strict=True)
        ):
            want = ", ".join("*" if s == -1 else str(s) for s in shape)
            raise ValueError(
                f"{type(self).__name__}: {key} has shape {list(value.shape)}, expected [*batch, {want}]"
            )
        return value.reshape(-1, *trailing)

    def _dataset(self, frames: TensorDictBase, ids: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``D_tau`` of the envs ``ids``: points ``[u, P, 3]`` (NaN where invalid), targets ``[u, P, k]``, valid."""
        exclude = self._exclude_ids()
        device = self.grid.table.device
        points, targets, valid = [], [], []
        for cam in self.cameras:
            rgb = self._camera(frames, cam, _keys.RGB, _keys.SENSOR_DATA, (-1, -1, 3))
            h, w = rgb.shape[1:3]
            depth = self._camera(frames, cam, _keys.DEPTH, _keys.SENSOR_DATA, (h, w, 1))
            seg = self._camera(frames, cam, _keys.SEGMENTATION, _keys.SENSOR_DATA, (h, w, 1))
            k = self._camera(frames, cam, _keys.INTRINSIC_CV, _keys.SENSOR_PARAM, (3, 3))
            ext = self._camera(frames, cam, _keys.EXTRINSIC_CV, _keys.SENSOR_PARAM, (3, 4))
            sel = ids.to(rgb.device)
            rgb, depth, seg, k, ext = (
                x.index_select(0, sel).to(device) for x in (rgb, depth, seg, k, ext)
            )
            with torch.no_grad():
                emb = self.encoder.encode(rgb, seg, exclude)
                patch = backproject_patches(
                    depth,
                    k,
                    emb.shape[-3:-1],
                    extrinsic_cv=ext,
                    segmentation=seg,
                    exclude_ids=exclude,
                    far=self.far,
                    bounds_min=self.config.bounds_min,
                    bounds_max=self.config.bounds_max,
                    min_valid_fraction=self.min_valid_fraction,
                    max_excluded_fraction=self.encoder.max_excluded_fraction,
                )
            ok = patch.valid.flatten(1) & torch.isfinite(emb).all(-1).flatten(1)
            pts = patch.points.flatten(1, 2).to(self.grid.table.dtype)
            points.append(torch.where(ok[..., None], pts, torch.nan))
            targets.append(torch.nan_to_num(emb.flatten(1, 2)).to(self.grid.table.dtype))
            valid.append(ok)
        return torch.cat(points, 1), torch.cat(targets, 1), torch.cat(valid, 1)

    def _update(self, frames: TensorDictBase, ids: Tensor) -> None:
        # Each phase is a torch.profiler range (e.g. benchmarks/online_mapping.py --breakdown).
        with record_function("LatentMapTransform.dataset"):
            points, targets, valid = self._dataset(frames, ids)
        has_points = valid.any(-1)
        if not has_points.all():  # a frame with no valid point gives no update for that env
            ids, points, targets, valid = (
                ids[has_points],
                points[has_points],
                targets[has_points],
                valid[has_points],
            )
        if ids.numel() == 0:
            return
        points, targets, valid = _valid_first(points, targets, valid)
        weight = valid / valid.sum(-1, keepdim=True).clamp_min(1)  # mean over each map's own points
        self.decoder.train(self.train_decoder)
        with record_function("LatentMapTransform.fit"), torch.enable_grad():
            # enable_grad: collectors and batched-env workers step under no_grad
            self._fit(ids, points, targets, weight)
        with record_function("LatentMapTransform.readout"):
            if self.clear_free_space:
                self._clear_free_space(frames, ids)
            self.grid.mark_observed(points, ids)
            self._refresh_latents(ids)
        self.num_updates += 1

    def _loss(self, features: Tensor, targets: Tensor, weight: Tensor) -> Tensor:
        cos = F.cosine_similarity(self.decoder(features), targets, dim=-1)
        return ((1.0 - cos) * weight).sum()

    def _loss_and_grad(
        self, plan: RowPlan, targets: Tensor, weight: Tensor
    ) -> Callable[[Tensor], tuple[Tensor, Tensor]]:
        """:meth:`_loss` of the plan's rows and its gradient in them, for a frozen LatentDecoder."""
        shape = (*plan.valid.shape, self.grid.get_out_dim())
        unit = F.normalize(targets, dim=-1, eps=1e-8).flatten(0, 1)
        objective = self.decoder.cosine_objective(unit, weight.flatten())

        def loss_and_grad(rows: Tensor) -> tuple[Tensor, Tensor]:
            loss, grad = objective(self.grid.interpolate(rows, plan).flatten(0, 1))
            return loss, self.grid.interpolate_grad(grad.view(shape), plan)

        return loss_and_grad

    def _fit(self, ids: Tensor, points: Tensor, targets: Tensor, weight: Tensor) -> None:
        if self._decoder_optim is None:
            # The same points for all K steps: locate them once and step only the rows they read.
            plan = self.grid.plan(points, ids)
            if type(self.decoder) is LatentDecoder:  # its backward pass by hand: no autograd
                self._optim.fit_rows(
                    self.grid.table,
                    plan.rows,
                    self._loss_and_grad(plan, targets, weight),
                    self.steps_per_update,
                    returns_grad=True,
                )
                return
            self._optim.fit_rows(
                self.grid.table,
                plan.rows,
                lambda rows: self._loss(self.grid.interpolate(rows, plan), targets, weight),
                self.steps_per_update,
            )
            return
        for _ in range(self.steps_per_update):
            loss = self._loss(self.grid(points, ids)[0], targets, weight)
            self._optim.zero_grad(set_to_none=True)
            self._decoder_optim.zero_grad(set_to_none=True)
            loss.backward()
            self._optim.step()
            self._decoder_optim.step()

    @torch.no_grad()
    def _clear_free_space(self, frames: TensorDictBase, ids: Tensor) -> None:
        margin = 0.5 * self.config.resolutions[-1]
        device = self.grid.table.device
        free = torch.zeros(ids.numel(), self._coords.shape[0], dtype=torch.bool, device=device)
        for cam in self.cameras:
            depth = self._camera(frames, cam, _keys.DEPTH, _keys.SENSOR_DATA, (-1, -1, 1))
            k = self._camera(frames, cam, _keys.INTRINSIC_CV, _keys.SENSOR_PARAM, (3, 3))
            ext = self._camera(frames, cam, _keys.EXTRINSIC_CV, _keys.SENSOR_PARAM, (3, 4))
            sel = ids.to(depth.device)
            depth, k, ext = (x.index_select(0, sel).to(device) for x in (depth, k, ext))
            h, w = depth.shape[1:3]
            metres = depth_to_metres(depth[..., 0]).to(self._coords.dtype).flatten(1)  # [u, H*W]
            seen = project(
                self._coords.expand(ids.numel(), -1, -1),
                k,
                extrinsic_cv=ext,
                image_size=(h, w),
                near=1e-3,
            )
            u = seen.uv[..., 0].floor().clamp(0, w - 1).long()
            v = seen.uv[..., 1].floor().clamp(0, h - 1).long()
            surface = metres.gather(1, v * w + u)
            hit = seen.in_view & torch.isfinite(surface) & (surface > 0)
            free |= hit & (seen.depth < surface - margin)
        observed = self.grid.observed_mask(-1)  # a view of the grid's buffer
        observed[ids] = observed[ids] & ~free

    @torch.no_grad()
    def _refresh_latents(self, ids: Tensor) -> None:
        # Functional updates: tensors already written to tensordicts are never modified in place,
        # so each step can hand out the cached readouts without copying them.
        features, mask = self.grid.vertex_features(-1, ids)
        self._latent = self._latent.index_put((ids,), features)
        self._mask = self._mask.index_put((ids,), mask)

    def _write(self, td: TensorDictBase) -> TensorDictBase:
        coords_key, latent_key, mask_key = self.out_keys
        batch, m = td.batch_size, self._coords.shape[0]
        td.set(coords_key, self._coords.to(td.device).expand(*batch, m, 3))
        td.set(latent_key, self._latent.reshape(*batch, m, -1).to(td.device))
        td.set(mask_key, self._mask.reshape(*batch, m).to(td.device))
        return td

    # ------------------------------------------------------------------ state
    def get_extra_state(self) -> dict:
        return {
            "optim": None if self._optim is None else self._optim.state_dict(),
            "decoder_optim": None
            if self._decoder_optim is None
            else self._decoder_optim.state_dict(),
            "num_updates": self.num_updates,
        }

    def set_extra_state(self, state: dict) -> None:
        if state["optim"] is not None:
            if self._optim is None:
                raise RuntimeError(
                    f"{type(self).__name__}: reset the env once before load_state_dict"
                )
            # Optimizer.load_state_dict keeps the given tensors: copy them, as Module.load_state_dict does.
            self._optim.load_state_dict(copy.deepcopy(state["optim"]))
            self._pending.clear()  # frames taken before the load are not the loaded maps' to fit
            self._refresh_latents(torch.arange(self.num_maps, device=self.grid.table.device))
        if state["decoder_optim"] is not None and self._decoder_optim is not None:
            self._decoder_optim.load_state_dict(copy.deepcopy(state["decoder_optim"]))
        self.num_updates = state["num_updates"]

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(mode={self.mode!r}, cameras={self.cameras}, update_every={self.update_every}, "
            f"steps_per_update={self.steps_per_update}, maps={self.num_maps}, vertices={self.num_vertices}, "
            f"latent_dim={self.latent_dim}, out_keys={self.out_keys})"
        )
