"""ManiSkill3 as a native TorchRL environment."""

from __future__ import annotations

import contextlib
import difflib
import os
import weakref
from collections.abc import Iterator, Mapping
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs import EnvBase

from sbp_rl import keys as _keys
from sbp_rl.envs.camera_capture import CameraCapture
from sbp_rl.envs.errors import MissingAssetError, NoRenderDeviceError

__all__ = ["ManiSkillEnv"]

SimBackend = Literal["auto", "cpu", "gpu"]

_SETUP_HINT = (
    "run `bash scripts/setup.sh` (it installs Mesa's lavapipe >= 24.3 on machines without a GPU)"
)


def _asset_dir() -> str:
    return os.environ.get("MS_ASSET_DIR", os.path.join(os.path.expanduser("~"), ".maniskill"))


def _missing_asset_message(env_id: str, what: str) -> str:
    return (
        f"ManiSkill task {env_id!r} needs assets that are not on disk: {what}. "
        f"ManiSkill looks for them under MS_ASSET_DIR (now {_asset_dir()!r}). Download them on a machine "
        f"with internet access (`python -m mani_skill.utils.download_asset <id>`) and copy them there, "
        f"or point MS_ASSET_DIR at a copy."
    )


def _check_declared_assets(env_id: str) -> None:
    from mani_skill.utils import assets
    from mani_skill.utils.registration import REGISTERED_ENVS

    missing = []
    for asset_id in REGISTERED_ENVS[env_id].asset_download_ids or []:
        ids = (
            assets.expand_data_group_into_individual_data_source_ids(asset_id)
            if asset_id in assets.DATA_GROUPS
            else [asset_id]
        )
        missing += [i for i in ids if not assets.is_data_source_downloaded(i)]
    if missing:
        shown = ", ".join(missing[:5]) + (
            f" (and {len(missing) - 5} more)" if len(missing) > 5 else ""
        )
        raise MissingAssetError(_missing_asset_message(env_id, shown))


@contextlib.contextmanager
def _no_asset_prompt(env_id: str) -> Iterator[None]:
    """Turn ManiSkill's interactive download prompt (and its ``exit()``) into a :class:`MissingAssetError`."""
    from mani_skill.utils import download_asset

    def refuse(message: str) -> bool:
        raise MissingAssetError(_missing_asset_message(env_id, message))

    original = download_asset.prompt_yes_no
    download_asset.prompt_yes_no = refuse
    try:
        yield
    except SystemExit as err:  # ManiSkill calls exit() when assets are declined
        raise MissingAssetError(
            _missing_asset_message(env_id, "ManiSkill exited while loading")
        ) from err
    except FileNotFoundError as err:
        if isinstance(err, MissingAssetError):
            raise
        raise MissingAssetError(_missing_asset_message(env_id, str(err))) from err
    except RuntimeError as err:
        text = str(err)
        if "rendering device" in text or "vk::" in text or "Vulkan" in text:
            raise NoRenderDeviceError(f"SAPIEN could not render ({text}); {_SETUP_HINT}") from err
        if "not found" in text and ("dataset" in text or "download" in text):
            raise MissingAssetError(_missing_asset_message(env_id, text)) from err
        raise
    finally:
        download_asset.prompt_yes_no = original


def _torch_dtype(dtype: np.dtype) -> torch.dtype:
    return torch.from_numpy(np.zeros((), dtype=dtype)).dtype


def _space_to_spec(space: gym.Space, batch: torch.Size, device: torch.device) -> TensorSpec:
    """Convert an unbatched ManiSkill (gymnasium) space into a TorchRL spec with leading ``batch`` dims."""
    if isinstance(space, gym.spaces.Dict):
        return Composite(
            {k: _space_to_spec(v, batch, device) for k, v in space.spaces.items()},
            shape=batch,
            device=device,
        )
    if isinstance(space, gym.spaces.Box):
        shape = batch + torch.Size(space.shape)
        dtype = _torch_dtype(space.dtype)
        if dtype == torch.bool:
            return Categorical(2, shape=shape, dtype=torch.bool, device=device)
        low, high = (
            np.broadcast_to(space.low, space.shape),
            np.broadcast_to(space.high, space.shape),
        )
        if np.isfinite(low).all() and np.isfinite(high).all():
            low_t = torch.as_tensor(np.array(low), device=device).to(dtype).expand(shape)
            high_t = torch.as_tensor(np.array(high), device=device).to(dtype).expand(shape)
            return Bounded(low_t.clone(), high_t.clone(), shape=shape, dtype=dtype, device=device)
        return Unbounded(shape=shape, dtype=dtype, device=device)
    if isinstance(space, gym.spaces.Discrete):
        return Categorical(int(space.n), shape=batch, dtype=torch.int64, device=device)
    raise TypeError(f"ManiSkillEnv cannot convert a {type(space).__name__} space to a TorchRL spec")


def _first(data: Mapping[str, Any]) -> dict:
    return {k: _first(v) if isinstance(v, Mapping) else v[0] for k, v in data.items()}


def _clone(data: Mapping[str, Any]) -> dict:
    return {k: _clone(v) if isinstance(v, Mapping) else v.clone() for k, v in data.items()}


def _alive(ref: weakref.ref[CameraCapture] | None) -> CameraCapture | None:
    """The capture a weak reference holds, if any is still alive."""
    return ref() if ref is not None else None


def _info_spec(value: torch.Tensor, batch: torch.Size, device: torch.device) -> TensorSpec:
    shape = batch + value.shape[1:]
    if value.dtype == torch.bool:
        return Categorical(2, shape=shape, dtype=torch.bool, device=device)
    return Unbounded(shape=shape, dtype=value.dtype, device=device)


class ManiSkillEnv(EnvBase):
    """A ManiSkill3 task as a TorchRL environment, on CPU or GPU simulation, with the same class.

    One CPU env has ``batch_size=[]`` (batch several with :class:`~torchrl.envs.SerialEnv`,
    :class:`~torchrl.envs.ParallelEnv` or a multi-process collector); GPU simulation gives one env with
    ``batch_size=[num_envs]``. Tensors stay on the simulation device, with no numpy round trip.

    Observation keys keep ManiSkill's nested names: ``"observation"`` for ``obs_mode="state"``, otherwise
    ``("agent", "qpos")``, ``("extra", ...)``, ``("sensor_data", CAM, "rgb" | "depth" | "segmentation")`` and
    ``("sensor_param", CAM, "intrinsic_cv" | "extrinsic_cv" | "cam2world_gl")``. The entries of ManiSkill's
    ``evaluate()`` (``"success"``, ``"fail"``, ``"is_grasped"``, ...) are root keys with specs.
    A partial ``"_reset"`` mask becomes ``reset(options={"env_idx": ...})``.

    Args:
        env_id (str): a registered ManiSkill task, e.g. ``"PickCube-v1"`` (sbp-rl's own tasks register on import).
        num_envs (int, optional): parallel sub-scenes; more than one needs GPU simulation. Defaults to ``1``.
        obs_mode (str, optional): ManiSkill observation mode. Defaults to ``"state"``.
        control_mode (str, optional): controller, e.g. ``"pd_ee_delta_pose"``. Defaults to the task's default.
        sim_backend (str, optional): ``"auto"`` (GPU when CUDA is available and ``num_envs > 1``), ``"cpu"`` or
            ``"gpu"``. Defaults to ``"auto"``.
        device (torch.device, optional): where outputs live; defaults to the simulation device.

    Keyword Args:
        info_keys (list of str, optional): which ``evaluate()`` entries to expose; defaults to every
            per-env tensor entry found at construction (``success``, ``is_grasped``, ``scene_id``, ...).
        **env_kwargs: passed to ``gym.make`` (``reward_mode``, ``sensor_configs``, ``robot_uids``,
            ``max_episode_steps``, ...). ``enhanced_determinism`` defaults to ``True`` so that every reset
            after a seeded one is reproducible.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = ManiSkillEnv("PickCube-v1", obs_mode="state", sim_backend="cpu")
        >>> env.batch_size, env.observation_spec["observation"].shape
        (torch.Size([]), torch.Size([42]))
        >>> check_env_specs(env)
        >>> _ = env.set_seed(0)
        >>> rollout = env.rollout(3)
        >>> rollout["next", "reward"].shape, rollout["next", "success"].dtype
        (torch.Size([3, 1]), torch.bool)
        >>> env.close()
    """

    def __init__(
        self,
        env_id: str,
        num_envs: int = 1,
        obs_mode: str = "state",
        control_mode: str | None = None,
        sim_backend: SimBackend = "auto",
        device: torch.device | str | None = None,
        *,
        info_keys: list[str] | None = None,
        **env_kwargs: Any,
    ) -> None:
        backend = self._resolve_backend(sim_backend, num_envs)
        self.env_id = env_id
        self.num_envs = num_envs
        self.obs_mode = obs_mode
        self.sim_backend = backend
        self._env_kwargs = dict(env_kwargs)
        self._env = self._build(env_id, num_envs, obs_mode, control_mode, backend, env_kwargs)
        base = self._env.unwrapped
        sim_device = torch.device(base.device)
        batch = torch.Size([num_envs]) if backend == "gpu" else torch.Size([])
        super().__init__(device=device if device is not None else sim_device, batch_size=batch)
        self._sim_device = sim_device
        self._unbatch = backend != "gpu"
        self._pending_seed: int | None = None
        # request_camera_capture()'s handles, held weakly: one nobody holds is never rendered
        self._requested: weakref.ref[CameraCapture] | None = None  # for the next step's physics
        self._in_flight: weakref.ref[CameraCapture] | None = None  # rendering, not collected
        obs, info = self._env.reset()
        self._info_keys = self._select_info_keys(info, info_keys)
        self._make_specs(info)

    # ------------------------------------------------------------------ construction
    @staticmethod
    def _resolve_backend(sim_backend: str, num_envs: int) -> str:
        if sim_backend not in ("auto", "cpu", "gpu"):
            raise ValueError(f"sim_backend must be 'auto', 'cpu' or 'gpu', got {sim_backend!r}")
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if sim_backend == "auto":
            sim_backend = "gpu" if torch.cuda.is_available() and num_envs > 1 else "cpu"
        if sim_backend == "gpu" and not torch.cuda.is_available():
            raise RuntimeError(
                "sim_backend='gpu' needs a CUDA device, and torch sees none "
                f"(torch {torch.__version__}, cuda available: False). Use sim_backend='cpu' with one env per "
                "process (SerialEnv, ParallelEnv or MultiSyncCollector)."
            )
        if sim_backend == "cpu" and num_envs != 1:
            raise ValueError(
                f"ManiSkill's CPU simulation holds one env per process, got num_envs={num_envs}. Batch CPU envs "
                "with torchrl's SerialEnv/ParallelEnv or a MultiSyncCollector, or use sim_backend='gpu'."
            )
        return sim_backend

    @staticmethod
    def _build(
        env_id: str,
        num_envs: int,
        obs_mode: str,
        control_mode: str | None,
        backend: str,
        kwargs: dict,
    ) -> gym.Env:
        import mani_skill.envs  # noqa: F401  (registers ManiSkill's tasks)
        from mani_skill.utils.registration import REGISTERED_ENVS

        import sbp_rl.envs.tasks  # noqa: F401  (registers sbp-rl's tasks)

        if env_id not in REGISTERED_ENVS:
            close = difflib.get_close_matches(env_id, list(REGISTERED_ENVS), n=3)
            raise ValueError(
                f"unknown ManiSkill task {env_id!r}" + (f"; did you mean {close}?" if close else "")
            )
        _check_declared_assets(env_id)
        make_kwargs = {"enhanced_determinism": True, **kwargs}
        if control_mode is not None:
            make_kwargs["control_mode"] = control_mode
        with _no_asset_prompt(env_id):
            return gym.make(
                env_id, num_envs=num_envs, obs_mode=obs_mode, sim_backend=backend, **make_kwargs
            )

    def _select_info_keys(self, info: Mapping[str, Any], info_keys: list[str] | None) -> list[str]:
        if info_keys is not None:
            unknown = [k for k in info_keys if k not in info]
            if unknown:
                raise KeyError(
                    f"info_keys {unknown} are not in {self.env_id}'s info; it has {sorted(info)}"
                )
            return list(info_keys)
        return [
            k
            for k, v in info.items()
            if k not in ("elapsed_steps", "reconfigure")
            and isinstance(v, torch.Tensor)
            and v.ndim >= 1
            and v.shape[0] == self.num_envs
            and not v.is_complex()
        ]

    def _make_specs(self, info: Mapping[str, Any]) -> None:
        batch, device = self.batch_size, self.device
        base = self._env.unwrapped
        obs_spec = _space_to_spec(base.single_observation_space, batch, device)
        if not isinstance(obs_spec, Composite):
            obs_spec = Composite(observation=obs_spec, shape=batch, device=device)
        for key in self._info_keys:
            obs_spec[key] = _info_spec(info[key], batch, device)
        self.observation_spec = obs_spec
        action = _space_to_spec(base.single_action_space, batch, device)
        self.action_spec = action
        self.reward_spec = Unbounded(shape=(*batch, 1), dtype=torch.float32, device=device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=device),
            terminated=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=device),
            truncated=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=device),
            shape=batch,
            device=device,
        )

    # ------------------------------------------------------------------ data
    def _to_td(self, obs: Any, info: Mapping[str, Any]) -> dict:
        if isinstance(obs, torch.Tensor):
            out: dict = {"observation": obs}
        else:
            out = dict(obs)
        for key in self._info_keys:
            out[key] = info[key]
        return out

    def _finish(self, data: dict) -> TensorDict:
        if (
            _keys.SENSOR_PARAM in data
        ):  # ManiSkill hands out cached camera matrices: never alias them
            data[_keys.SENSOR_PARAM] = _clone(data[_keys.SENSOR_PARAM])
        if self._unbatch:  # one CPU env: drop ManiSkill's leading env dim of 1
            data = _first(data)
        td = TensorDict(data, batch_size=self.batch_size, device=self._sim_device)
        if self.device != self._sim_device:
            td = td.to(self.device)
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if action.device != self._sim_device:
            action = action.to(self._sim_device)
        obs, reward, terminated, truncated, info = self._env.step(action)
        data = self._to_td(obs, info)
        terminated = terminated.view(self.num_envs, 1)
        truncated = truncated.view(self.num_envs, 1)
        data["reward"] = reward.view(self.num_envs, 1).to(torch.float32)
        data["terminated"] = terminated
        data["truncated"] = truncated
        data["done"] = terminated | truncated
        return self._finish(data)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        options: dict[str, Any] = {}
        if tensordict is not None and not self._unbatch and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").view(self.num_envs)
            if not mask.all():
                options["env_idx"] = mask.nonzero().squeeze(-1).to(self._sim_device)
        seed, self._pending_seed = self._pending_seed, None
        self._drop_captures()
        obs, info = self._env.reset(seed=seed, options=options)
        data = self._to_td(obs, info)
        false = torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self._sim_device)
        data.update(done=false, terminated=false.clone(), truncated=false.clone())
        return self._finish(data)

    def _set_seed(self, seed: int | None) -> None:
        self._pending_seed = seed

    # ------------------------------------------------------------------ cameras and segmentation
    @property
    def unwrapped(self) -> Any:
        """The underlying ManiSkill ``BaseEnv``."""
        return self._env.unwrapped

    @property
    def camera_names(self) -> list[str]:
        """Names of the task's sensor cameras (``("sensor_data", CAM, ...)`` keys)."""
        from mani_skill.sensors.camera import Camera

        return [n for n, s in self.unwrapped.scene.sensors.items() if isinstance(s, Camera)]

    def render_cameras(self) -> TensorDict:
        """Capture every sensor camera now, whatever ``obs_mode`` is (e.g. every few steps from ``"state"``).

        Returns the same keys as the ``"rgb+depth+segmentation"`` observation mode:
        ``("sensor_data", CAM, "rgb" | "depth" | "segmentation")`` (uint8 / int16 mm / int16) and
        ``("sensor_param", CAM, "intrinsic_cv" | "extrinsic_cv" | "cam2world_gl")``, with the env's batch size.

        A capture from :meth:`request_camera_capture` that is still uncollected is collected into
        its handle first (waiting for its render), so that this one does not overwrite it.
        """
        self._capture()
        return self._collect(self.unwrapped.get_sensor_params())

    def request_camera_capture(self) -> CameraCapture | None:
        """Capture the sensor cameras as soon as the next step's physics is done.

        The capture runs on the renderer's own threads (lavapipe on a CPU), so it overlaps what
        the caller does next: the rest of that step (ManiSkill's ``evaluate()``, observation and
        reward, this wrapper) and any later steps. The returned :class:`CameraCapture` collects
        it: ``frames()`` gives what :meth:`render_cameras` would have given right after that
        step, camera poses included, however many steps later it is called. The picture stays
        valid until then (a later capture first collects it) or until the env resets. Only held
        handles count: a capture nobody holds is never rendered.

        Returns ``None`` on the GPU simulation, or when ``obs_mode`` renders the cameras every
        step: read the frames from the observation, or call :meth:`render_cameras`.

        For example, from ``obs_mode="state"``::

            capture = env.request_camera_capture()
            td = env.rand_step()  # the render starts right after this step's physics
            frames = capture.frames()  # waits for it
        """
        base = self.unwrapped
        if self.sim_backend == "gpu" or base._obs_mode not in ("none", "state", "state_dict"):
            return None
        self._install_capture_hooks()
        pending = _alive(self._requested)
        if pending is not None:
            return pending
        capture = CameraCapture()
        self._requested = weakref.ref(capture)
        return capture

    def _install_capture_hooks(self) -> None:
        """Hook ManiSkill's env (once per instance, and again on a new scene): start a requested
        capture right after the step's physics, and collect an uncollected one before anything
        renders the scene again (ManiSkill's own sensor renders, videos, ``render()``)."""
        base = self.unwrapped
        if "_after_control_step" not in vars(base):  # after the task's own hook
            task_hook = base._after_control_step

            def after_control_step() -> None:
                task_hook()
                self._start_requested_capture()

            base._after_control_step = after_control_step
        for owner, name in ((base, "capture_sensor_data"), (base.scene, "update_render")):
            if name not in vars(owner):
                render = getattr(owner, name)

                def settled(*args: Any, _render: Any = render, **kwargs: Any) -> Any:
                    self._settle_in_flight()
                    return _render(*args, **kwargs)

                setattr(owner, name, settled)

    def _start_requested_capture(self) -> None:
        capture, self._requested = _alive(self._requested), None
        if capture is None:
            return
        self._capture()
        # This step's camera poses: ManiSkill hands out cached matrices that later steps update.
        params = _clone(self.unwrapped.get_sensor_params())
        capture.start(lambda: self._collect(params))
        self._in_flight = weakref.ref(capture)

    def _settle_in_flight(self) -> None:
        """Collect an uncollected capture before the cameras render again (it would be lost)."""
        capture, self._in_flight = _alive(self._in_flight), None
        if capture is not None:
            capture.settle()

    def _drop_captures(self) -> None:
        for capture in (_alive(self._requested), _alive(self._in_flight)):
            if capture is not None:
                capture.drop()
        self._requested = self._in_flight = None

    def _capture(self) -> None:
        self._settle_in_flight()  # before the scene changes for this render
        base = self.unwrapped
        for obj in base._hidden_objects:
            obj.hide_visual()
        base.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        base.capture_sensor_data()

    def _collect(self, params: dict) -> TensorDict:
        """The cameras' pictures of the last capture (waits for it), with the given parameters."""
        from mani_skill.sensors.camera import Camera

        data: dict[str, dict] = {_keys.SENSOR_DATA: {}, _keys.SENSOR_PARAM: params}
        for name, sensor in self.unwrapped.scene.sensors.items():
            if isinstance(sensor, Camera):
                images = sensor.get_obs(rgb=True, depth=True, position=False, segmentation=True)
                images[_keys.SEGMENTATION] = images[_keys.SEGMENTATION].to(torch.int16)
                data[_keys.SENSOR_DATA][name] = images
        return self._finish(data)

    @property
    def robot_segmentation_ids(self) -> torch.Tensor:
        """Sorted per-pixel segmentation ids of the robot's links (int64, on the env's device)."""
        agent = self.unwrapped.agent
        agents = getattr(agent, "agents", [agent])
        ids = {
            obj.entity.per_scene_id for a in agents for link in a.robot.links for obj in link._objs
        }
        return torch.tensor(sorted(ids), dtype=torch.int64, device=self.device)

    @property
    def segmentation_names(self) -> dict[int, str]:
        """Segmentation id to actor or link name (e.g. ``{18: "cube", ...}``)."""
        return {int(i): obj.name for i, obj in self.unwrapped.segmentation_id_map.items()}

    def close(self, *, raise_if_closed: bool = True) -> None:
        if getattr(self, "_env", None) is not None:
            self._drop_captures()
            self._env.close()
            self._env = None
        super().close(raise_if_closed=raise_if_closed)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(env_id={self.env_id!r}, num_envs={self.num_envs}, obs_mode={self.obs_mode!r}, "
            f"sim_backend={self.sim_backend!r}, batch_size={self.batch_size}, device={self.device})"
        )
