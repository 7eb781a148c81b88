"""``OutOfViewPick-v1``: a Fetch robot must find and pick an object that starts outside its view."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import sapien
import torch
from mani_skill.agents.robots import Fetch
from mani_skill.agents.robots.fetch import FETCH_WHEELS_COLLISION_BIT
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.building import actors
from mani_skill.utils.building.ground import build_ground
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from sbp_rl.envs.registry import Expert
from sbp_rl.envs.tasks._primitives import (
    build_counter,
    build_room_walls,
    build_shelf,
    build_table,
    yaw_to_quat,
)
from sbp_rl.envs.tasks.scene_splits import (
    FURNITURE,
    NUM_START_POSES,
    ROOM_HALF_EXTENT,
    ROOM_SPLITS,
    TARGET_HALF_SIZE,
    check_scene_id,
    room_layout,
)

__all__ = ["OutOfViewPickEnv", "TUCKED_ARM_QPOS"]

OUT_OF_VIEW_PICK_DOC_STRING = """**Task Description:**
A {robot_id} mobile manipulator stands in a 6 m x 6 m room furnished from primitives (a dining table,
a side table, a kitchen counter and a bookshelf) and must pick up a red cube lying on one piece of
furniture. The robot starts at least 2.2 m from the cube and facing away from it, so the cube is
outside the first egocentric view (head camera ``fetch_head``): the policy has to explore or
remember where the cube is.

**Randomizations:**
- the room layout (furniture poses, the cube's place, the set of start poses) is chosen by the
  ``split`` and ``scene_id`` env kwargs: split ``"train"`` holds layout 0, ``"ood"`` the novel layout 1
  (other arrangement, cube on another piece) and ``"pretrain"`` layouts 2-17 for map decoder
  pre-training; with ``scene_id=None`` a layout of the split is drawn per episode
- the robot's start base pose is drawn per episode from the layout's 8 start poses
  (``options["start_index"]`` picks one); each is >= 2.2 m from the cube, with the cube
  at least 123 degrees off the heading (the head camera's half field of view is 57 degrees)
- the arm starts tucked beside the body so it does not block the head camera

**Success Conditions:**
- the cube is grasped and lifted at least ``lift_thresh`` (default 0.05 m) above its resting height
"""

TARGET_NAME = "red cube"
"""Segmentation name of the target."""

TUCKED_ARM_QPOS = {
    "shoulder_pan_joint": 1.32,
    "shoulder_lift_joint": 1.40,
    "upperarm_roll_joint": -0.2,
    "elbow_flex_joint": 1.72,
    "forearm_roll_joint": 0.0,
    "wrist_flex_joint": 1.66,
    "wrist_roll_joint": 0.0,
}
"""Arm joint positions of the start pose: folded beside the base, out of the head camera's view."""

_FURNITURE_COLORS = {
    "dining table": (0.62, 0.45, 0.3),
    "side table": (0.35, 0.5, 0.62),
    "kitchen counter": (0.85, 0.85, 0.82),
    "bookshelf": (0.45, 0.3, 0.2),
}


@register_env("OutOfViewPick-v1", max_episode_steps=400)
class OutOfViewPickEnv(BaseEnv):
    SUPPORTED_ROBOTS = ["fetch"]
    SUPPORTED_REWARD_MODES = ["normalized_dense", "dense", "sparse", "none"]
    agent: Fetch

    scene_splits: ClassVar[dict[str, tuple[int, ...]] | None] = ROOM_SPLITS
    """Split -> layout ids (:func:`sbp_rl.envs.registry.task_splits`)."""
    expert: ClassVar[Expert | None] = Expert(
        "sbp_rl.envs.experts", "solve_out_of_view_pick", ("pd_joint_pos",), "scripted", True
    )
    """The demonstration expert (:func:`sbp_rl.envs.registry.task_expert`)."""

    lift_thresh = 0.05
    reach_radius = 0.8
    """Base-to-target distance (m) under which the navigation reward term is full."""

    def __init__(
        self,
        *args,
        robot_uids: str = "fetch",
        split: str = "train",
        scene_id: int | None = None,
        head_only: bool = True,
        **kwargs,
    ):
        if split not in ROOM_SPLITS:
            raise ValueError(f"split must be one of {tuple(ROOM_SPLITS)}, got {split!r}")
        all_ids = sorted(i for ids in ROOM_SPLITS.values() for i in ids)
        check_scene_id(scene_id)
        if scene_id is not None and int(scene_id) not in all_ids:
            raise ValueError(
                f"scene_id must be None or a layout id in 0..{all_ids[-1]}, got {scene_id!r}"
            )
        self.split = split
        self.scene_id = None if scene_id is None else int(scene_id)
        self.head_only = head_only
        self._layouts = [room_layout(i) for i in all_ids]
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # ----------------------------------------------------------------------------------------- #
    # Scene
    # ----------------------------------------------------------------------------------------- #
    @property
    def _default_sensor_configs(self):
        # the agent's head camera ("fetch_head") is the egocentric view
        return []

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(eye=[0.0, -4.6, 6.2], target=[0.0, -0.2, 0.0])
        return CameraConfig("render_camera", pose, 512, 512, 1.1, 0.01, 100)

    def _setup_sensors(self, options: dict):
        super()._setup_sensors(options)
        if self.head_only:
            # the hand camera doubles the render cost; the task's egocentric view is the head
            for table in (self._sensors, self._sensor_configs, self._agent_sensor_configs):
                table.pop("fetch_hand", None)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose())

    def _load_scene(self, options: dict):
        hx, hy = ROOM_HALF_EXTENT
        self.ground = build_ground(self.scene, floor_width=int(2 * max(hx, hy)) + 2)
        # the Fetch base is driven by joints, its wheels must not touch the floor
        self.ground.set_collision_group_bit(group=2, bit_idx=FETCH_WHEELS_COLLISION_BIT, bit=1)
        self.walls = build_room_walls(self.scene, (hx, hy))
        self.furniture = []
        for i, spec in enumerate(FURNITURE):
            color = _FURNITURE_COLORS[spec.name]
            pose = sapien.Pose(p=[10.0 + 3 * i, 10.0, 0.0])
            if spec.kind == "table":
                actor = build_table(
                    self.scene, spec.name, spec.half_size, spec.height, color, initial_pose=pose
                )
            elif spec.kind == "counter":
                actor = build_counter(
                    self.scene, spec.name, spec.half_size, spec.height, color, initial_pose=pose
                )
            else:
                actor = build_shelf(
                    self.scene,
                    spec.name,
                    spec.half_size,
                    spec.height,
                    (0.05, 0.45, 0.85),
                    color=color,
                    initial_pose=pose,
                )
            self.furniture.append(actor)
        self.target = actors.build_cube(
            self.scene,
            half_size=TARGET_HALF_SIZE,
            color=[0.9, 0.1, 0.1, 1],
            name=TARGET_NAME,
            initial_pose=sapien.Pose(p=[10.0, 14.0, TARGET_HALF_SIZE]),
        )
        as_tensor = lambda a: torch.as_tensor(np.array(a), dtype=torch.float32, device=self.device)  # noqa: E731
        self._cfg_furniture = as_tensor([lay.furniture for lay in self._layouts])
        self._cfg_target = as_tensor([lay.target for lay in self._layouts])
        self._cfg_starts = as_tensor([lay.start_poses for lay in self._layouts])
        self._split_ids = torch.tensor(
            ROOM_SPLITS[self.split], dtype=torch.long, device=self.device
        )
        n = self.num_envs
        self._scene_ids = torch.zeros(n, dtype=torch.long, device=self.device)
        self._start_index = torch.zeros(n, dtype=torch.long, device=self.device)
        self._target_rest_z = torch.zeros(n, device=self.device)
        names = [j.name for j in self.agent.robot.active_joints]
        self._tuck_idx = torch.tensor([names.index(j) for j in TUCKED_ARM_QPOS], device=self.device)
        self._tuck_qpos = as_tensor(list(TUCKED_ARM_QPOS.values()))

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b = len(env_idx)
            scene_id = options.get("scene_id", self.scene_id)
            if scene_id is None:
                ids = self._split_ids[torch.randint(len(self._split_ids), (b,))]
            else:
                ids = torch.as_tensor(scene_id, dtype=torch.long).reshape(-1).expand(b).clone()
                if ((ids < 0) | (ids >= len(self._layouts))).any():
                    raise ValueError(
                        f"options['scene_id'] must be a layout id in [0, {len(self._layouts)}), got {scene_id!r}"
                    )
            start = options.get("start_index")
            if start is None:
                starts = torch.randint(NUM_START_POSES, (b,))
            else:
                starts = torch.as_tensor(start, dtype=torch.long).reshape(-1).expand(b).clone()
                if ((starts < 0) | (starts >= NUM_START_POSES)).any():
                    raise ValueError(
                        f"options['start_index'] must lie in [0, {NUM_START_POSES}), got {start!r}"
                    )
            self._scene_ids[env_idx] = ids
            self._start_index[env_idx] = starts

            furniture = self._cfg_furniture[ids]
            for k, actor in enumerate(self.furniture):
                p = torch.cat([furniture[:, k, :2], torch.zeros(b, 1)], dim=1)
                actor.set_pose(Pose.create_from_pq(p, yaw_to_quat(furniture[:, k, 2])))
            target = self._cfg_target[ids]
            self.target.set_pose(Pose.create_from_pq(target[:, :3], yaw_to_quat(target[:, 3])))
            self._target_rest_z[env_idx] = target[:, 2]

            qpos = torch.as_tensor(self.agent.keyframes["rest"].qpos, dtype=torch.float32).repeat(
                b, 1
            )
            qpos[:, self._tuck_idx] = self._tuck_qpos
            qpos[:, :3] = self._cfg_starts[ids, starts]
            self.agent.reset(qpos)
            self.agent.robot.set_pose(sapien.Pose())

    # ----------------------------------------------------------------------------------------- #
    # Task logic
    # ----------------------------------------------------------------------------------------- #
    def evaluate(self):
        is_grasped = self.agent.is_grasping(self.target)
        lift = self.target.pose.p[:, 2] - self._target_rest_z
        success = is_grasped & (lift >= self.lift_thresh)
        return {
            "success": success,
            "is_grasped": is_grasped,
            "lift": lift,
            "scene_id": self._scene_ids.clone(),
            "task_id": torch.zeros_like(self._scene_ids),
            "start_index": self._start_index.clone(),
        }

    def _get_obs_extra(self, info: dict):
        obs = {
            "is_grasped": info["is_grasped"],
            "tcp_pose": self.agent.tcp_pose.raw_pose,
            "success": info["success"],
            "scene_id": info["scene_id"],
            "task_id": info["task_id"],
        }
        if "state" in self.obs_mode:
            obs.update(
                target_pose=self.target.pose.raw_pose,
                base_pose=self.agent.base_link.pose.raw_pose,
                tcp_to_target_pos=self.target.pose.p - self.agent.tcp_pose.p,
                base_to_target_pos=self.target.pose.p - self.agent.base_link.pose.p,
            )
        return obs

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        """Reward in ``[0, 5]``: approach the cube with the base, reach, grasp, lift; 5 on success."""
        target = self.target.pose.p
        base_dist = torch.linalg.norm(target[:, :2] - self.agent.base_link.pose.p[:, :2], dim=1)
        approach = 1 - torch.tanh((base_dist - self.reach_radius).clamp(min=0.0))
        reach = 1 - torch.tanh(5 * torch.linalg.norm(target - self.agent.tcp_pose.p, dim=1))
        grasped = info["is_grasped"].float()
        lift = (info["lift"] / self.lift_thresh).clamp(0.0, 1.0) * grasped
        reward = approach + reach + grasped + lift
        return torch.where(info["success"], torch.full_like(reward, 5.0), reward)

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        """:meth:`compute_dense_reward` divided by 5, so every step's reward lies in [0, 1]."""
        return self.compute_dense_reward(obs=obs, action=action, info=info) / 5.0


OutOfViewPickEnv.__doc__ = OUT_OF_VIEW_PICK_DOC_STRING.format(robot_id="Fetch")
