"""Scanning a ManiSkill scene: camera poses around the workspace and the RGB-D frames they see.

A scan moves one of the env's sensor cameras (a fixed one or one mounted on the robot: both work,
see :func:`scan_scene`) through a set of look-at poses and captures it with the env's
``render_cameras()`` at each pose, so the scene can stay in ``obs_mode="state"``. The frames keep
ManiSkill's keys (``("sensor_data", CAM, "rgb" | "depth" | "segmentation")`` and
``("sensor_param", CAM, "intrinsic_cv" | "extrinsic_cv" | "cam2world_gl")``) stacked along a view
dimension, ready for :func:`sbp_rl.mapping.dataset.build_dataset`.

Rendering dominates the cost: about 35-40 ms per view on a 2-core CPU with lavapipe, whatever the
resolution (:attr:`Scan.render_seconds` records it per view). The first frame of a process costs
far more (5-20 s: lavapipe compiles the renderer's shaders); the compiled shaders live as long as
some env is open, so scan many scenes with one env (reset it to each scene) rather than one env per
scene.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import torch
from tensordict import TensorDict
from torch import Tensor

from sbp_rl import keys as _keys

__all__ = ["Scan", "ViewPoses", "object_positions", "sample_views", "scan_scene"]


class ViewPoses(NamedTuple):
    """Look-at camera poses: where each camera stands and the point it looks at.

    Attributes:
        eye (Tensor): ``[V, 3]`` camera positions, world frame, metres.
        target (Tensor): ``[V, 3]`` points looked at (the camera's optical axis goes through them).
    """

    eye: Tensor
    target: Tensor


def _pair(name: str, value: float | Sequence[float]) -> tuple[float, float]:
    vals = (float(value), float(value)) if isinstance(value, int | float) else tuple(value)
    if len(vals) != 2 or not all(math.isfinite(v) for v in vals) or vals[0] > vals[1]:
        raise ValueError(
            f"{name} must be a number or a (low, high) pair with low <= high, got {value!r}"
        )
    return float(vals[0]), float(vals[1])


def sample_views(
    num_views: int,
    centre: Sequence[float],
    *,
    radius: float | Sequence[float] = (0.6, 0.8),
    elevation_deg: float | Sequence[float] = (25.0, 60.0),
    azimuth_deg: Sequence[float] = (-180.0, 180.0),
    target_jitter: float = 0.0,
    generator: torch.Generator | None = None,
) -> ViewPoses:
    """Camera poses on a band of a hemisphere around ``centre``, all looking at (near) it.

    Azimuths are stratified: ``[azimuth_deg[0], azimuth_deg[1])`` is cut into ``num_views`` equal
    sectors and each view takes a uniform azimuth inside its own sector, so any number of views
    covers the ring evenly. Radius and elevation (above the horizontal plane through ``centre``)
    are uniform in their ranges; the look-at target is ``centre`` plus a uniform offset in
    ``[-target_jitter, target_jitter]^3``. Azimuth 0 looks from ``+x`` towards ``-x``.

    Args:
        num_views (int): number of poses ``V`` (>= 1).
        centre (Sequence[float]): ``(x, y, z)`` the cameras look at, metres.

    Keyword Args:
        radius (float | tuple[float, float]): distance from ``centre``, metres, or a range.
            Defaults to ``(0.6, 0.8)``.
        elevation_deg (float | tuple[float, float]): elevation in degrees, in ``(-90, 90)``.
            Defaults to ``(25, 60)``.
        azimuth_deg (tuple[float, float]): azimuth range in degrees (e.g. ``(-140, 140)`` to keep
            cameras out of a robot standing at ``-x``). Defaults to the full circle.
        target_jitter (float): half width of the target offsets, metres. Defaults to ``0``.
        generator (torch.Generator, optional): random source. Defaults to ``None`` (global RNG).

    Returns:
        ViewPoses: ``eye`` and ``target``, ``[V, 3]`` float32 each.

    Examples:
        >>> views = sample_views(4, (0.0, 0.0, 0.1), radius=1.0, elevation_deg=30.0,
        ...                      generator=torch.Generator().manual_seed(0))
        >>> views.eye.shape, views.target[0].tolist()
        (torch.Size([4, 3]), [0.0, 0.0, 0.10000000149011612])
        >>> round(float((views.eye - views.target).norm(dim=-1).max()), 4)
        1.0
        >>> [round(float(z), 2) for z in views.eye[:, 2]]
        [0.6, 0.6, 0.6, 0.6]
    """
    if isinstance(num_views, bool) or not isinstance(num_views, int) or num_views < 1:
        raise ValueError(f"num_views must be a positive int, got {num_views!r}")
    c = torch.tensor([float(v) for v in centre], dtype=torch.float32)
    if c.shape != (3,) or not torch.isfinite(c).all():
        raise ValueError(f"centre must be 3 finite numbers (x, y, z), got {centre!r}")
    r_lo, r_hi = _pair("radius", radius)
    e_lo, e_hi = _pair("elevation_deg", elevation_deg)
    a_lo, a_hi = _pair("azimuth_deg", azimuth_deg)
    if r_lo <= 0:
        raise ValueError(f"radius must be positive, got {radius!r}")
    if e_lo <= -90 or e_hi >= 90:
        raise ValueError(
            f"elevation_deg must lie in (-90, 90) (a look-at needs an up vector), got {elevation_deg!r}"
        )
    if not target_jitter >= 0:
        raise ValueError(f"target_jitter must be >= 0, got {target_jitter!r}")

    def uniform(lo: float, hi: float, n: int) -> Tensor:
        return lo + (hi - lo) * torch.rand(n, generator=generator)

    sector = (a_hi - a_lo) / num_views
    azimuth = torch.deg2rad(
        a_lo + sector * (torch.arange(num_views) + uniform(0.0, 1.0, num_views))
    )
    elevation = torch.deg2rad(uniform(e_lo, e_hi, num_views))
    dist = uniform(r_lo, r_hi, num_views)
    offset = (torch.rand(num_views, 3, generator=generator) * 2 - 1) * target_jitter
    target = c + offset
    direction = torch.stack(
        (elevation.cos() * azimuth.cos(), elevation.cos() * azimuth.sin(), elevation.sin()), -1
    )
    return ViewPoses(eye=target + dist[:, None] * direction, target=target)


@dataclass
class Scan:
    """The frames of one scene seen from many poses, and what is known about the scene.

    Attributes:
        frames (TensorDict): batch ``[V]``; ``("sensor_data", camera, "rgb" | "depth" |
            "segmentation")`` (``[V, H, W, 3]`` uint8, ``[V, H, W, 1]`` int16 millimetres,
            ``[V, H, W, 1]`` int16 ids) and ``("sensor_param", camera, "intrinsic_cv" |
            "extrinsic_cv" | "cam2world_gl")``, as ManiSkill's ``render_cameras()`` gives them.
        camera (str): the camera name in the keys.
        segmentation_names (dict[int, str]): segmentation id -> actor or link name.
        exclude_ids (Tensor): int64 ``[n]`` ids whose pixels never enter a dataset (the robot's).
        object_positions (dict[str, Tensor]): actor name -> ``[3]`` world position of its pose
            (the centre of a cube, the base of a basket) when the scene was scanned.
        render_seconds (Tensor): float64 ``[V]`` wall time of each view's capture.
    """

    frames: TensorDict
    camera: str
    segmentation_names: dict[int, str] = field(default_factory=dict)
    exclude_ids: Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.long))
    object_positions: dict[str, Tensor] = field(default_factory=dict)
    render_seconds: Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.float64))

    def __len__(self) -> int:
        return int(self.frames.batch_size[0])

    def __post_init__(self) -> None:
        if self.frames.batch_dims != 1:
            raise ValueError(f"frames must have batch size [V], got {list(self.frames.batch_size)}")
        keys = self.frames.keys(True)
        missing = [
            (group, self.camera, name)
            for group, name in _FRAME_ENTRIES
            if (group, self.camera, name) not in keys
        ]
        if missing:
            raise KeyError(f"frames lack {missing} for camera {self.camera!r}")

    def select(self, views: Tensor | Sequence[int] | slice) -> Scan:
        """The scan restricted to some views (indices, a bool mask or a slice)."""
        idx = (
            views if isinstance(views, slice | Tensor) else torch.as_tensor(views, dtype=torch.long)
        )
        seconds = self.render_seconds[idx] if self.render_seconds.numel() else self.render_seconds
        return Scan(
            self.frames[idx],
            self.camera,
            dict(self.segmentation_names),
            self.exclude_ids.clone(),
            dict(self.object_positions),
            seconds,
        )

    def image(self, name: str) -> Tensor:
        """One frame entry of the scan camera, e.g. ``scan.image("depth")`` ``[V, H, W, 1]``."""
        group = (
            _keys.SENSOR_DATA
            if name in (_keys.RGB, _keys.DEPTH, _keys.SEGMENTATION)
            else _keys.SENSOR_PARAM
        )
        return self.frames.get((group, self.camera, name))


_FRAME_ENTRIES = (
    (_keys.SENSOR_DATA, _keys.RGB),
    (_keys.SENSOR_DATA, _keys.DEPTH),
    (_keys.SENSOR_DATA, _keys.SEGMENTATION),
    (_keys.SENSOR_PARAM, _keys.INTRINSIC_CV),
    (_keys.SENSOR_PARAM, _keys.EXTRINSIC_CV),
    (_keys.SENSOR_PARAM, _keys.CAM2WORLD_GL),
)


def object_positions(env: Any) -> dict[str, Tensor]:
    """World positions of the scene's visible actors (not robot links), by name.

    Args:
        env: a ManiSkill env (``ManiSkillEnv`` or a gym env); its ``unwrapped`` holds the actors.

    Returns:
        dict[str, Tensor]: name -> ``[3]`` float32 position of the actor's pose (CPU).
    """
    from mani_skill.utils.structs import Actor

    base = env.unwrapped
    hidden = {id(obj) for obj in getattr(base, "_hidden_objects", [])}
    out = {}
    for _, obj in sorted(base.segmentation_id_map.items()):
        if isinstance(obj, Actor) and id(obj) not in hidden:
            out[obj.name] = obj.pose.p.reshape(-1, 3)[0].detach().to("cpu", torch.float32).clone()
    return out


def _camera_sensor(env: Any, camera: str | None) -> tuple[str, Any]:
    from mani_skill.sensors.camera import Camera

    sensors = {n: s for n, s in env.unwrapped.scene.sensors.items() if isinstance(s, Camera)}
    if not sensors:
        raise ValueError(
            f"{type(env.unwrapped).__name__} has no sensor camera to scan with; add one through the task's "
            "sensor configs"
        )
    if camera is None:
        camera = next(iter(sensors))
    if camera not in sensors:
        raise KeyError(
            f"camera {camera!r} is not one of the env's sensor cameras {sorted(sensors)}"
        )
    return camera, sensors[camera]


def scan_scene(
    env: Any,
    views: ViewPoses,
    *,
    camera: str | None = None,
    progress: Callable[[int], None] | None = None,
) -> Scan:
    """Capture the env's current scene from every pose of ``views``.

    One sensor camera is moved to each pose in turn (``camera.set_local_pose``; for a camera
    mounted on a robot link the local pose is the link pose's inverse times the view pose, which
    holds because nothing is simulated during the scan) and all sensor cameras are captured with
    ``env.render_cameras()``; only the moved camera's entries are kept. The camera's own pose is
    restored afterwards, so the env can go on as before. The physics is not stepped.

    Args:
        env: a single CPU-simulated ManiSkill env with ``render_cameras()``, ``unwrapped``,
            ``robot_segmentation_ids`` and ``segmentation_names``
            (:class:`~sbp_rl.envs.ManiSkillEnv` with ``sim_backend="cpu"``), already reset to
            the scene to scan. Image size and field of view are the sensor's (set them with
            ``sensor_configs=dict(width=..., height=..., fov=...)`` when building the env).
        views (ViewPoses): the poses (see :func:`sample_views`).

    Keyword Args:
        camera (str, optional): which sensor camera to move. Defaults to the first one.
        progress (Callable[[int], None], optional): called with ``1`` after each view (e.g. a
            ``tqdm`` bar's ``update``).

    Returns:
        Scan: the frames, the robot's segmentation ids (to exclude), the names of the ids, the
        actors' positions and the capture time of every view.
    """
    import sapien
    from mani_skill.utils import sapien_utils

    if tuple(getattr(env, "batch_size", ())) != ():
        raise ValueError(
            f"scan_scene needs a single CPU env (batch_size []), got batch_size {list(env.batch_size)}"
        )
    eye, target = views
    if eye.ndim != 2 or eye.shape[-1] != 3 or eye.shape != target.shape or eye.shape[0] < 1:
        raise ValueError(
            f"views must hold eye and target of shape [V, 3], got {list(eye.shape)} and {list(target.shape)}"
        )
    name, sensor = _camera_sensor(env, camera)
    render_camera = sensor.camera
    original = render_camera.get_local_pose().sp
    mount = sensor.entity
    frames, seconds = [], []
    try:
        for v in range(eye.shape[0]):
            pose: sapien.Pose = sapien_utils.look_at(eye[v].tolist(), target[v].tolist()).sp
            if mount is not None:
                pose = mount.pose.sp.inv() * pose
            render_camera.set_local_pose(pose)
            start = time.perf_counter()
            td = env.render_cameras()
            seconds.append(time.perf_counter() - start)
            frames.append(td.select(*((g, name, e) for g, e in _FRAME_ENTRIES)).to("cpu"))
            if progress is not None:
                progress(1)
    finally:
        render_camera.set_local_pose(original)
    return Scan(
        frames=torch.stack(frames),
        camera=name,
        segmentation_names=dict(env.segmentation_names),
        exclude_ids=torch.as_tensor(env.robot_segmentation_ids).flatten().long().cpu(),
        object_positions=object_positions(env),
        render_seconds=torch.tensor(seconds, dtype=torch.float64),
    )
