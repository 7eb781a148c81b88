"""Deterministic CPU stand-ins for a ManiSkill RGB-D env and a patch encoder, for transform tests.

``MockRGBDEnv`` films a floor (z = 0) with one box on it from a camera 1 m above, looking straight
down and sliding along +x by ``speed`` metres per step. A block of image pixels is "robot" (id 3,
0.5 m from the camera); the box is id 2, the floor id 1. The action's first entry > 0 means the
gripper holds something (``("extra", "is_grasped")``, and at the root ``"is_grasped"``, as
ManiSkillEnv's ``evaluate()`` entry; likewise ``scene_id``). Keys and dtypes follow ManiSkill
(``("sensor_data", CAM, ...)``, int16 mm depth, ``("sensor_param", CAM, ...)``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from sbp_rl.envs.camera_capture import CameraCapture
from sbp_rl.modules.encoders.patch import PatchEncoder

CAM = "cam"
FLOOR, BOX, ROBOT = 1, 2, 3
BOX_MIN, BOX_MAX, BOX_HEIGHT = (-0.15, -0.2), (0.25, 0.2), 0.2


def camera_pose(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``extrinsic_cv`` [..., 3, 4] and ``cam2world_gl`` [..., 4, 4] of cameras at (x, 0, 1) looking down."""
    r = torch.tensor([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # camera -> world (cv)
    t = torch.stack([x, torch.zeros_like(x), torch.ones_like(x)], -1)
    c2w = torch.eye(4).repeat(*x.shape, 1, 1)
    c2w[..., :3, :3] = r
    c2w[..., :3, 3] = t
    extrinsic = torch.linalg.inv(c2w)[..., :3, :]
    gl = c2w @ torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0]))
    return extrinsic, gl


class MockRGBDEnv(EnvBase):
    """A deterministic RGB-D "scan" env with ManiSkill's keys; ``obs_mode="state"`` renders on demand.

    Args:
        batch_size: env batch size, e.g. ``()`` or ``(3,)``.
        obs_mode: ``"rgbd"`` (camera keys in every observation) or ``"state"`` (only in
            :meth:`render_cameras`).
        size: image height and width.
        speed: camera motion along +x per step, metres.
        num_scenes: ``("extra", "scene_id")`` cycles through this many scenes, one per reset.
        float_depth: depth as float32 metres instead of int16 millimetres.
    """

    def __init__(
        self,
        batch_size=(),
        obs_mode: str = "rgbd",
        size: int = 16,
        speed: float = 0.02,
        num_scenes: int = 2,
        float_depth: bool = False,
        device: str = "cpu",
    ):
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self.obs_mode, self.size, self.speed, self.num_scenes = obs_mode, size, speed, num_scenes
        self.float_depth = float_depth
        self.render_calls = 0
        self.capture_requests: list[list[int]] = []  # the step counter ``t`` at each request
        self._requested: CameraCapture | None = None
        self._in_flight: CameraCapture | None = None
        self.reuse_frame_buffers = False  # write each step's frames into the same tensors
        self._frame_buffers: TensorDict | None = None
        self.depth_override: torch.Tensor | None = None  # e.g. all-NaN depth, for bad-input tests
        self.box_offset = 0.0  # move the box along +x (metres), e.g. to test a moved object
        self.register_buffer("t", torch.zeros(self.batch_size, dtype=torch.long))
        self.register_buffer("scene", torch.zeros(self.batch_size, dtype=torch.long))
        self.register_buffer("episodes", torch.zeros(self.batch_size, dtype=torch.long))
        self.register_buffer("grasped", torch.zeros(self.batch_size, dtype=torch.bool))
        b = self.batch_size
        extra = Composite(
            is_grasped=Categorical(2, shape=b, dtype=torch.bool),
            scene_id=Unbounded(shape=b, dtype=torch.int64),
            shape=b,
        )
        spec = Composite(
            agent=Composite(qpos=Unbounded(shape=(*b, 2)), shape=b),
            extra=extra,
            is_grasped=extra["is_grasped"].clone(),  # also at the root, as ManiSkillEnv's info
            scene_id=extra["scene_id"].clone(),
            shape=b,
        )
        if obs_mode == "rgbd":
            spec.update(self._camera_spec())
        self.observation_spec = spec
        self.action_spec = Bounded(-1.0, 1.0, shape=(*b, 2))
        self.reward_spec = Unbounded(shape=(*b, 1))

    def _camera_spec(self) -> Composite:
        b, s = self.batch_size, self.size
        depth = (
            Unbounded(shape=(*b, s, s, 1), dtype=torch.float32)
            if self.float_depth
            else Unbounded(shape=(*b, s, s, 1), dtype=torch.int16)
        )
        return Composite(
            sensor_data=Composite(
                {
                    CAM: Composite(
                        rgb=Bounded(0, 255, shape=(*b, s, s, 3), dtype=torch.uint8),
                        depth=depth,
                        segmentation=Unbounded(shape=(*b, s, s, 1), dtype=torch.int16),
                        shape=b,
                    )
                },
                shape=b,
            ),
            sensor_param=Composite(
                {
                    CAM: Composite(
                        intrinsic_cv=Unbounded(shape=(*b, 3, 3)),
                        extrinsic_cv=Unbounded(shape=(*b, 3, 4)),
                        cam2world_gl=Unbounded(shape=(*b, 4, 4)),
                        shape=b,
                    )
                },
                shape=b,
            ),
            shape=b,
        )

    @property
    def robot_segmentation_ids(self) -> torch.Tensor:
        return torch.tensor([ROBOT])

    @property
    def camera_x(self) -> torch.Tensor:
        return self.t.float() * self.speed

    def render_cameras(self) -> TensorDict:
        """Capture the camera now (counts calls)."""
        self.render_calls += 1
        return TensorDict(self._camera_data(), batch_size=self.batch_size)

    def request_camera_capture(self) -> CameraCapture | None:
        """The next step's frames, captured at the end of that step (as ManiSkillEnv's is); records
        the request. ``None`` in ``"rgbd"`` mode, where every observation holds them."""
        if self.obs_mode == "rgbd":
            return None
        self.capture_requests.append(self.t.flatten().tolist())
        if self._requested is None:
            self._requested = CameraCapture()
        return self._requested

    def _camera_data(self) -> dict:
        s, b = self.size, self.batch_size
        k = torch.tensor([[float(s), 0.0, s / 2], [0.0, float(s), s / 2], [0.0, 0.0, 1.0]])
        x = self.camera_x
        extrinsic, gl = camera_pose(x)
        # World xy of each pixel centre on the floor: u -> +x, v -> -y (camera looks down).
        uv = (torch.arange(s) + 0.5 - s / 2) / s  # at 1 m, one pixel is 1/s metres
        wx = x[..., None, None] + uv[None, :].expand(s, s)
        wy = -uv[:, None].expand(s, s).expand(*b, s, s)
        bx0, bx1 = BOX_MIN[0] + self.box_offset, BOX_MAX[0] + self.box_offset
        on_box = (wx >= bx0) & (wx <= bx1) & (wy >= BOX_MIN[1]) & (wy <= BOX_MAX[1])
        depth = torch.where(on_box, 1.0 - BOX_HEIGHT, 1.0)
        seg = torch.where(on_box, BOX, FLOOR)
        robot = torch.zeros(s, s, dtype=torch.bool)
        robot[-s // 4 :, : s // 4] = True
        depth = torch.where(robot, 0.5, depth)
        seg = torch.where(robot, ROBOT, seg)
        if self.depth_override is not None:
            depth = self.depth_override.expand_as(depth).clone()
        colours = torch.tensor(
            [[0, 0, 0], [120, 120, 120], [200, 30, 30], [30, 30, 200]], dtype=torch.uint8
        )
        depth = depth[..., None]
        return {
            "sensor_data": {
                CAM: {
                    "rgb": colours[seg],
                    "depth": depth.float()
                    if self.float_depth
                    else (depth * 1000).round().to(torch.int16),
                    "segmentation": seg[..., None].to(torch.int16),
                }
            },
            "sensor_param": {
                CAM: {
                    "intrinsic_cv": k.expand(*b, 3, 3).clone(),
                    "extrinsic_cv": extrinsic,
                    "cam2world_gl": gl,
                }
            },
        }

    def _obs(self) -> TensorDict:
        data = {
            "agent": {"qpos": torch.stack([self.camera_x, self.grasped.float()], -1)},
            "extra": {"is_grasped": self.grasped.clone(), "scene_id": self.scene.clone()},
            "is_grasped": self.grasped.clone(),
            "scene_id": self.scene.clone(),
        }
        td = TensorDict(data, batch_size=self.batch_size)
        if self.obs_mode == "rgbd":
            frames = TensorDict(self._camera_data(), batch_size=self.batch_size)
            if self.reuse_frame_buffers:  # as a batched env's shared buffers
                if self._frame_buffers is None:
                    self._frame_buffers = frames
                frames = self._frame_buffers.update_(frames)
            td.update(frames)
        return td

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        mask = torch.ones(self.batch_size, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.batch_size)
        for capture in (self._requested, self._in_flight):  # any reset drops them, as ManiSkill's
            if capture is not None:
                capture.drop()
        self._requested = self._in_flight = None
        self.t[mask] = 0
        self.grasped[mask] = False
        self.scene[mask] = self.episodes[mask] % self.num_scenes
        self.episodes[mask] += 1
        td = self._obs()
        td.set("done", torch.zeros(*self.batch_size, 1, dtype=torch.bool))
        td.set("terminated", torch.zeros(*self.batch_size, 1, dtype=torch.bool))
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.t += 1
        self.grasped = tensordict.get("action")[..., 0] > 0
        if self._requested is not None:  # this step's frames, whenever they are collected
            self.render_calls += 1
            frames = TensorDict(self._camera_data(), batch_size=self.batch_size)
            self._requested.start(lambda: frames)
            self._requested, self._in_flight = None, self._requested
        td = self._obs()
        td.set("reward", torch.zeros(*self.batch_size, 1))
        td.set("done", torch.zeros(*self.batch_size, 1, dtype=torch.bool))
        td.set("terminated", torch.zeros(*self.batch_size, 1, dtype=torch.bool))
        return td

    def _set_seed(self, seed: int | None) -> None:
        pass


class SegmentationPatchEncoder(PatchEncoder):
    """A fixed random embedding per segmentation id, averaged over ``patch x patch`` pixels (counts
    calls); with ``pools_pixel_mask`` the average is over a ``pixel_mask``'s pixels, as the oracle's."""

    needs_segmentation = True

    def __init__(
        self,
        embed_dim: int = 8,
        patch: int = 4,
        num_ids: int = 8,
        seed: int = 0,
        pools_pixel_mask: bool = False,
    ):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.register_buffer(
            "table",
            torch.nn.functional.normalize(torch.randn(num_ids, embed_dim, generator=g), dim=-1),
        )
        self.patch, self.calls, self.pools_pixel_mask = patch, 0, pools_pixel_mask

    @property
    def embed_dim(self) -> int:
        return self.table.shape[1]

    @property
    def name(self) -> str:
        return "mock-segmentation"

    def patch_grid(self, height: int, width: int) -> tuple[int, int]:
        return height // self.patch, width // self.patch

    def forward(self, rgb, segmentation=None, pixel_mask=None) -> torch.Tensor:
        self._check_inputs(rgb, segmentation, pixel_mask)
        self.calls += 1
        emb = self.table[segmentation[..., 0].long()]  # [..., H, W, k]
        if pixel_mask is not None:
            emb = emb * pixel_mask[..., None]
        *lead, h, w, k = emb.shape
        p = self.patch
        emb = emb.reshape(*lead, h // p, p, w // p, p, k).sum((-4, -2))
        return torch.nn.functional.normalize(emb, dim=-1)
