"""``SequentialPickPlace-v1``: put two objects into a basket, in an order drawn per episode."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import sapien
import torch
from mani_skill.agents.robots import PandaWristCam
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.building import actors
from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.pose import Pose

from sbp_rl.envs.registry import JOINT_POS, Expert
from sbp_rl.envs.tasks._grasp import grasped_objects
from sbp_rl.envs.tasks._primitives import (
    build_basket,
    build_upright_cylinder,
    hide_link_visual,
    yaw_to_quat,
)
from sbp_rl.envs.tasks.scene_splits import (
    BASKET_INNER_HALF,
    CLUTTER_HALF_SIZES,
    TABLETOP_NUM_SCENES,
    check_scene_id,
    tabletop_scene_set,
)

__all__ = ["SequentialPickPlaceEnv"]

SEQUENTIAL_PICK_PLACE_DOC_STRING = """**Task Description:**
A {robot_id} arm with a wrist camera (its only view, ``hand_camera``) must pick two objects, a red cube
and a blue cylinder, and place them into an open basket, one after the other, in an order drawn per
episode. ``("extra", "task_id")`` says which object to move now (0: red cube, 1: blue cylinder) and
``("extra", "stage")`` how many are already in the basket, in order. Three boxes (yellow, grey, green)
stand next to the objects and hide them from some viewpoints.

**Randomizations:**
- the scene arrangement (basket, objects and clutter poses) is one of the split's arrangements
  (100 training; 20 each for ood, val and test), chosen by the ``split`` and ``scene_id`` env kwargs
  (or ``options["scene_id"]`` at reset); with ``scene_id=None`` it is drawn uniformly per episode
  from the split, or from its subset ``scene_ids`` (fewer arrangements to train on). Training baskets stand beside
  the workspace, OOD baskets in its middle, so the splits never share an arrangement
- the order of the two objects is drawn uniformly per episode
- the robot's initial joint positions get Gaussian noise (std ``robot_init_qpos_noise``, default 0.02)

**Success Conditions:**
- the first object was released inside the basket before the second one
- both objects now rest inside the basket (centre within the interior, not grasped)
"""

TARGET_NAMES = ("red cube", "blue cylinder")
"""Segmentation names of the targets, in ``task_id`` order."""
CLUTTER_NAMES = ("yellow box", "gray box", "green box")
"""Segmentation names of the clutter boxes, in ``CLUTTER_HALF_SIZES`` order."""

_CLUTTER_COLORS = ((0.95, 0.8, 0.1), (0.5, 0.5, 0.52), (0.2, 0.65, 0.25))
_WALL_HEIGHT = 0.06
_WALL_THICKNESS = 0.008


@register_env("SequentialPickPlace-v1", max_episode_steps=400)
class SequentialPickPlaceEnv(BaseEnv):
    SUPPORTED_ROBOTS = ["panda_wristcam"]
    SUPPORTED_REWARD_MODES = ["normalized_dense", "dense", "sparse", "none"]
    agent: PandaWristCam

    scene_splits: ClassVar[dict[str, tuple[int, ...]] | None] = {
        s: tuple(range(n)) for s, n in TABLETOP_NUM_SCENES.items()
    }
    """Split -> scene ids (:func:`sbp_rl.envs.registry.task_splits`)."""
    expert: ClassVar[Expert | None] = Expert(
        "sbp_rl.envs.experts", "solve_sequential_pick_place", JOINT_POS, "motionplanning", True
    )
    """The demonstration expert (:func:`sbp_rl.envs.registry.task_expert`)."""

    cube_half_size = 0.02
    cylinder_radius = 0.02
    cylinder_half_height = 0.025
    basket_inner_half = BASKET_INNER_HALF
    basket_wall_height = _WALL_HEIGHT
    place_height = 0.1
    """Height above the basket floor at which the reward's placing target sits (m)."""
    num_stages = 2

    def __init__(
        self,
        *args,
        robot_uids: str = "panda_wristcam",
        split: str = "train",
        scene_id: int | None = None,
        scene_ids: Sequence[int] | None = None,
        robot_init_qpos_noise: float = 0.02,
        **kwargs,
    ):
        if split not in TABLETOP_NUM_SCENES:
            raise ValueError(f"split must be one of {tuple(TABLETOP_NUM_SCENES)}, got {split!r}")
        n = TABLETOP_NUM_SCENES[split]
        check_scene_id(scene_id)
        if scene_id is not None and not (0 <= int(scene_id) < n):
            raise ValueError(
                f"scene_id must be None or in [0, {n}) for split {split!r}, got {scene_id!r}"
            )
        if scene_ids is not None:
            if scene_id is not None:
                raise ValueError("give scene_id (one scene) or scene_ids (a subset), not both")
            if isinstance(scene_ids, str | int) or not len(scene_ids):
                raise ValueError(f"scene_ids must be a non-empty list of ids, got {scene_ids!r}")
            for i in scene_ids:
                check_scene_id(i)
            bad = sorted({int(i) for i in scene_ids if not 0 <= int(i) < n})
            if bad:
                raise ValueError(
                    f"scene_ids {bad} do not exist in split {split!r} (ids 0..{n - 1})"
                )
        self.split = split
        self.scene_id = None if scene_id is None else int(scene_id)
        self.scene_ids = None if scene_ids is None else tuple(int(i) for i in scene_ids)
        self.scene_set = tabletop_scene_set(split)
        self.robot_init_qpos_noise = robot_init_qpos_noise
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # ----------------------------------------------------------------------------------------- #
    # Scene
    # ----------------------------------------------------------------------------------------- #
    @property
    def _default_sensor_configs(self):
        # the agent's wrist camera ("hand_camera") is the only sensor
        return []

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(eye=[0.45, 0.65, 0.55], target=[-0.1, 0.0, 0.0])
        return CameraConfig("render_camera", pose, 512, 512, 1, 0.01, 100)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self.basket = build_basket(
            self.scene,
            name="basket",
            inner_half_size=(self.basket_inner_half, self.basket_inner_half),
            wall_height=self.basket_wall_height,
            wall_thickness=_WALL_THICKNESS,
            initial_pose=sapien.Pose(p=[0.0, 0.4, 0.0]),
        )
        self.red_cube = actors.build_cube(
            self.scene,
            half_size=self.cube_half_size,
            color=[0.9, 0.1, 0.1, 1],
            name=TARGET_NAMES[0],
            initial_pose=sapien.Pose(p=[0.0, -0.1, self.cube_half_size]),
        )
        self.blue_cylinder = build_upright_cylinder(
            self.scene,
            radius=self.cylinder_radius,
            half_height=self.cylinder_half_height,
            color=[0.1, 0.25, 0.9, 1],
            name=TARGET_NAMES[1],
            initial_pose=sapien.Pose(p=[0.0, 0.1, self.cylinder_half_height]),
        )
        self.targets = [self.red_cube, self.blue_cylinder]
        self.clutter = [
            actors.build_box(
                self.scene,
                half_sizes=list(half),
                color=[*color, 1],
                name=name,
                body_type="kinematic",
                initial_pose=sapien.Pose(p=[0.3 + 0.15 * i, -0.45, half[2]]),
            )
            for i, (half, color, name) in enumerate(
                zip(CLUTTER_HALF_SIZES, _CLUTTER_COLORS, CLUTTER_NAMES, strict=True)
            )
        ]
        s = self.scene_set
        as_tensor = lambda a: torch.as_tensor(np.array(a), dtype=torch.float32, device=self.device)  # noqa: E731
        self._cfg_basket = as_tensor(s.basket)
        self._cfg_targets = as_tensor(s.targets)
        self._cfg_clutter = as_tensor(s.clutter)
        self._target_z = as_tensor([self.cube_half_size, self.cylinder_half_height])
        self._clutter_z = as_tensor([h[2] for h in CLUTTER_HALF_SIZES])
        n = self.num_envs
        self._scene_ids = torch.zeros(n, dtype=torch.long, device=self.device)
        self._order = torch.tensor([[0, 1]] * n, dtype=torch.long, device=self.device)
        self._stage = torch.zeros(n, dtype=torch.long, device=self.device)
        self._wrong_order = torch.zeros(n, dtype=torch.bool, device=self.device)

    def _after_reconfigure(self, options: dict):
        # the wrist camera's own housing mesh (425k triangles) triples the render cost and is
        # invisible to the wrist camera itself
        hide_link_visual(self.agent.robot.links_map["camera_link"])

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b = len(env_idx)
            self.table_scene.initialize(env_idx)
            scene_id = options.get("scene_id", self.scene_id)
            n_scenes = len(self.scene_set)
            if scene_id is None and self.scene_ids is not None:
                pool = torch.tensor(self.scene_ids)
                ids = pool[torch.randint(len(pool), (b,))]
            elif scene_id is None:
                ids = torch.randint(n_scenes, (b,))
            else:
                ids = torch.as_tensor(scene_id, dtype=torch.long).reshape(-1).expand(b).clone()
                if ((ids < 0) | (ids >= n_scenes)).any():
                    raise ValueError(
                        f"options['scene_id'] must lie in [0, {n_scenes}), got {scene_id!r}"
                    )
            first = torch.randint(2, (b,))
            self._scene_ids[env_idx] = ids
            self._order[env_idx] = torch.stack([first, 1 - first], dim=1)
            self._stage[env_idx] = 0
            self._wrong_order[env_idx] = False

            basket = self._cfg_basket[ids]
            self.basket.set_pose(
                Pose.create_from_pq(
                    torch.cat([basket[:, :2], torch.zeros(b, 1)], dim=1), yaw_to_quat(basket[:, 2])
                )
            )
            targets = self._cfg_targets[ids]
            for k, actor in enumerate(self.targets):
                p = torch.cat([targets[:, k, :2], self._target_z[k].expand(b, 1)], dim=1)
                actor.set_pose(Pose.create_from_pq(p, yaw_to_quat(targets[:, k, 2])))
            clutter = self._cfg_clutter[ids]
            for k, actor in enumerate(self.clutter):
                p = torch.cat([clutter[:, k, :2], self._clutter_z[k].expand(b, 1)], dim=1)
                actor.set_pose(Pose.create_from_pq(p, yaw_to_quat(clutter[:, k, 2])))

    # ----------------------------------------------------------------------------------------- #
    # Task logic
    # ----------------------------------------------------------------------------------------- #
    @property
    def task_id(self) -> torch.Tensor:
        """``[num_envs]`` index of the object to move now (0: red cube, 1: blue cylinder)."""
        current = self._stage.clamp(max=self.num_stages - 1)
        return self._order.gather(1, current[:, None])[:, 0]

    @property
    def basket_goal_pos(self) -> torch.Tensor:
        """``[num_envs, 3]`` point above the basket centre that the placing reward pulls towards."""
        return self.basket.pose.p + torch.tensor([0.0, 0.0, self.place_height], device=self.device)

    def _target_positions(self) -> torch.Tensor:
        return torch.stack([t.pose.p for t in self.targets], dim=1)

    def _in_basket(self) -> torch.Tensor:
        """``[num_envs, num_targets]`` bool: each target's centre inside the basket's walls."""
        basket = self.basket.pose
        rotation = quaternion_to_matrix(basket.q)  # [b, 3, 3], basket -> world
        # In the basket's frame: R^T (p - c), for all targets at once.
        local = (self._target_positions() - basket.p[:, None]) @ rotation
        margin = self.basket_inner_half - 0.01
        return (
            (local[..., 0].abs() <= margin)
            & (local[..., 1].abs() <= margin)
            & (local[..., 2] >= 0.0)
            & (local[..., 2] <= self.basket_wall_height + 0.01)
        )

    def evaluate(self):
        grasped = grasped_objects(self.agent, self.targets)
        placed = self._in_basket() & ~grasped
        first_placed = placed.gather(1, self._order[:, :1])[:, 0]
        second_placed = placed.gather(1, self._order[:, 1:])[:, 0]
        # progress is sticky: a stage is reached once and stays reached; putting the second
        # object in first is an order violation that voids the episode
        self._wrong_order |= (self._stage == 0) & second_placed & ~first_placed
        stage = torch.where((self._stage == 0) & first_placed, 1, self._stage)
        stage = torch.where((stage == 1) & first_placed & second_placed, 2, stage)
        self._stage = stage
        task_id = self.task_id
        current_grasped = grasped.gather(1, task_id[:, None])[:, 0]
        success = (stage == self.num_stages) & first_placed & second_placed & ~self._wrong_order
        return {
            "success": success,
            "stage": stage.clone(),
            "is_grasped": grasped.any(dim=1),
            "is_current_grasped": current_grasped,
            "wrong_order": self._wrong_order.clone(),
            "scene_id": self._scene_ids.clone(),
            "task_id": task_id,
        }

    def _get_obs_extra(self, info: dict):
        obs = {
            "is_grasped": info["is_grasped"],
            "tcp_pose": self.agent.tcp_pose.raw_pose,
            "success": info["success"],
            "stage": info["stage"],
            "scene_id": info["scene_id"],
            "task_id": info["task_id"],
        }
        if "state" in self.obs_mode:
            positions = self._target_positions()
            current = positions[torch.arange(self.num_envs, device=self.device), info["task_id"]]
            obs.update(
                red_cube_pose=self.red_cube.pose.raw_pose,
                blue_cylinder_pose=self.blue_cylinder.pose.raw_pose,
                basket_pose=self.basket.pose.raw_pose,
                tcp_to_current_pos=current - self.agent.tcp_pose.p,
                current_to_goal_pos=self.basket_goal_pos - current,
            )
        return obs

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        """Staged reward in ``[0, 4 * num_stages + 1]``: per stage reach + grasp + carry, then success."""
        positions = self._target_positions()
        current = positions[torch.arange(self.num_envs, device=self.device), info["task_id"]]
        reach = 1 - torch.tanh(5 * torch.linalg.norm(current - self.agent.tcp_pose.p, dim=1))
        grasped = info["is_current_grasped"].float()
        carry = (
            1 - torch.tanh(5 * torch.linalg.norm(self.basket_goal_pos - current, dim=1))
        ) * grasped
        stage = info["stage"]
        reward = torch.where(
            stage < self.num_stages,
            4.0 * stage + reach + grasped + carry,
            torch.full_like(reach, 4.0 * self.num_stages),
        )
        return torch.where(
            info["success"], torch.full_like(reward, 4.0 * self.num_stages + 1), reward
        )

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        """:meth:`compute_dense_reward` divided by its maximum, so every step's reward lies in [0, 1]."""
        return self.compute_dense_reward(obs=obs, action=action, info=info) / (
            4.0 * self.num_stages + 1
        )


SequentialPickPlaceEnv.__doc__ = SEQUENTIAL_PICK_PLACE_DOC_STRING.format(robot_id="Panda")
