"""``TabletopReach-v1``: bring the gripper above the requested object of a tabletop scene.

The scenes of ``SequentialPickPlace-v1`` (100 training, 20 OOD arrangements of a basket, two
targets and clutter) with a task a CPU PPO budget can learn: one reach per episode instead of two
picks and places. Which object to reach is in the observation (``("extra", "task_id")``); where it
is, is not (in ``obs_mode="state"`` and ``"state_dict"`` the object poses are there only for a
privileged reference, and a policy that should find the objects reads proprioception and the task
id alone). The map, or an image, is then the only way to know where to go.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from sbp_rl.envs.registry import Expert
from sbp_rl.envs.tasks._grasp import grasped_objects
from sbp_rl.envs.tasks.sequential_pick_place import SequentialPickPlaceEnv

__all__ = ["TabletopReachEnv"]


@register_env("TabletopReach-v1", max_episode_steps=20)
class TabletopReachEnv(SequentialPickPlaceEnv):
    """**Task Description:**
    A Panda arm with a wrist camera must bring its TCP to ``hover_height`` above the centre of the
    requested object (``("extra", "task_id")``: 0 the red cube, 1 the blue cylinder), drawn per
    episode, in the scenes of ``SequentialPickPlace-v1``.

    **Randomizations:**
    - the scene arrangement, from the ``split`` and ``scene_id`` kwargs (as ``SequentialPickPlace-v1``)
    - the requested object, uniformly per episode
    - with ``displacement=(lo, hi)``, both objects are moved at reset by a distance drawn uniformly
      in ``[lo, hi]`` metres in a random direction on the table, away from where the scene's
      arrangement (and so its offline map) puts them
    - the robot's initial joint positions get Gaussian noise (std ``robot_init_qpos_noise``); with
      ``arm_start_yaw=a`` the first arm joint then turns by ``a`` radians, so that the wrist camera
      starts looking at the table beside the workspace (``pi / 2``: no requested object is in the
      first view of any scene; it comes into view after 5 to 15 steps of the expert)

    **Success Conditions:**
    - the TCP is within ``success_radius`` of the point ``hover_height`` above the object's centre.
      Success never ends an episode (every episode runs its ``max_episode_steps``, 20 by default),
      and the score is success on the last step (``success_at_end``): a policy that sweeps the
      table passes through the goal, but only one that knows where it is stops there

    Rewards (``normalized_dense``, per step in ``[0, 1]``): ``(1 - tanh(5 d) + success) / 2``,
    with ``d`` the TCP's distance to that point.

    Examples:
        >>> import gymnasium as gym
        >>> import sbp_rl.envs.tasks
        >>> env = gym.make("TabletopReach-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pos",
        ...                scene_id=3, sim_backend="cpu")
        >>> obs, _ = env.reset(seed=0)
        >>> sorted(k for k in obs["extra"] if k.endswith("_pos") or k.endswith("_id"))
        ['scene_id', 'task_id', 'tcp_to_goal_pos']
        >>> env.close()
    """

    expert: ClassVar[Expert | None] = Expert(
        "sbp_rl.envs.experts", "solve_tabletop_reach", ("pd_ee_delta_pos",), "scripted", True
    )
    """The demonstration expert (:func:`sbp_rl.envs.registry.task_expert`)."""

    SUPPORTED_REWARD_MODES = ["normalized_dense", "dense", "sparse", "none"]

    def __init__(
        self,
        *args,
        hover_height: float = 0.08,
        success_radius: float = 0.05,
        displacement: tuple[float, float] | None = None,
        arm_start_yaw: float = 0.0,
        **kwargs,
    ):
        if success_radius <= 0:
            raise ValueError(f"success_radius must be > 0, got {success_radius!r}")
        if displacement is not None:
            lo, hi = (float(x) for x in displacement)
            if not 0.0 <= lo <= hi:
                raise ValueError(
                    f"displacement must be (lo, hi) with 0 <= lo <= hi, got {displacement!r}"
                )
            displacement = (lo, hi)
        self.hover_height = float(hover_height)
        self.success_radius = float(success_radius)
        self.displacement = displacement
        self.arm_start_yaw = float(arm_start_yaw)
        super().__init__(*args, **kwargs)

    def step(self, action):
        """ManiSkill's step, without ending the episode on success (see the success conditions)."""
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, torch.zeros_like(terminated), truncated, info

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        if self.arm_start_yaw:
            qpos = self.agent.robot.get_qpos()[env_idx].clone()
            qpos[:, 0] += self.arm_start_yaw
            self.agent.robot.set_qpos(qpos)
        if self.displacement is None:
            return
        with torch.device(self.device):
            b = len(env_idx)
            lo, hi = self.displacement
            for actor in self.targets:
                pose = actor.pose
                p = pose.p[env_idx].clone()
                angle = torch.rand(b) * 2 * torch.pi
                dist = lo + (hi - lo) * torch.rand(b)
                p[:, 0] += dist * torch.cos(angle)
                p[:, 1] += dist * torch.sin(angle)
                actor.set_pose(Pose.create_from_pq(p, pose.q[env_idx]))

    @property
    def goal_pos(self) -> torch.Tensor:
        """``[num_envs, 3]`` the point above the requested object that the TCP must reach."""
        current = self._target_positions()[
            torch.arange(self.num_envs, device=self.device), self.task_id
        ]
        return current + torch.tensor([0.0, 0.0, self.hover_height], device=self.device)

    def evaluate(self):
        distance = torch.linalg.norm(self.goal_pos - self.agent.tcp_pose.p, dim=1)
        grasped = grasped_objects(self.agent, self.targets)
        return {
            "success": distance <= self.success_radius,
            "distance": distance,
            "stage": self._stage.clone(),
            "is_grasped": grasped.any(dim=1),
            "is_current_grasped": grasped.gather(1, self.task_id[:, None])[:, 0],
            "wrong_order": self._wrong_order.clone(),
            "scene_id": self._scene_ids.clone(),
            "task_id": self.task_id,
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
                red_cube_pose=self.red_cube.pose.raw_pose,
                blue_cylinder_pose=self.blue_cylinder.pose.raw_pose,
                tcp_to_goal_pos=self.goal_pos - self.agent.tcp_pose.p,
            )
        return obs

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        """``1 - tanh(5 d) + success``, in ``[0, 2]``."""
        return 1 - torch.tanh(5 * info["distance"]) + info["success"].float()

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        """:meth:`compute_dense_reward` halved: every step's reward lies in ``[0, 1]``."""
        return self.compute_dense_reward(obs=obs, action=action, info=info) / 2
