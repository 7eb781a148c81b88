"""Motion-planning expert (mplib) for ``SequentialPickPlace-v1``."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import sapien
from mani_skill.examples.motionplanning.panda.motionplanner import PandaArmMotionPlanningSolver

from sbp_rl.envs.experts._result import ExpertResult, finish
from sbp_rl.envs.tasks.scene_splits import CLUTTER_HALF_SIZES
from sbp_rl.envs.tasks.sequential_pick_place import SequentialPickPlaceEnv

__all__ = ["solve_sequential_pick_place"]

_TRANSIT_Z = 0.24  # TCP height for moves above the clutter (tallest box top: 0.14 m)
_RELEASE_CLEARANCE = 0.03  # gap between the object's bottom and the basket rim at release
_SLOT_OFFSET = 0.035  # the two objects go to opposite halves of the basket
_PLAN_TRIES = 3
_SPEED = 1.6  # joint velocity (rad/s) and acceleration (rad/s^2) limits of the planned paths


class _Planner(PandaArmMotionPlanningSolver):
    """ManiSkill's Panda solver plus chained dry runs and a screw-then-RRT fallback."""

    def plan(self, pose: sapien.Pose, qpos: np.ndarray) -> dict | None:
        goal = np.concatenate([pose.p, pose.q])
        result = self.planner.plan_screw(
            goal,
            qpos,
            time_step=self.base_env.control_timestep,
            use_point_cloud=self.use_point_cloud,
        )
        if result["status"] == "Success":
            return result
        result = self.planner.plan_qpos_to_pose(
            goal,
            qpos,
            time_step=self.base_env.control_timestep,
            use_point_cloud=self.use_point_cloud,
            wrt_world=True,
        )
        return result if result["status"] == "Success" else None

    def current_qpos(self) -> np.ndarray:
        return self.robot.get_qpos().cpu().numpy()[0]

    def set_obstacles(self, boxes: list[tuple[np.ndarray, sapien.Pose]]) -> None:
        self.clear_collisions()
        self.add_collision_pts(np.concatenate([_box_surface_points(e, p) for e, p in boxes]))
        self.use_point_cloud = True


def _box_surface_points(
    extents: np.ndarray, pose: sapien.Pose, spacing: float = 0.01
) -> np.ndarray:
    """A regular grid of points on the faces of a box (deterministic, unlike random surface samples)."""
    half = np.asarray(extents, dtype=float) / 2
    axes = [np.linspace(-h, h, max(2, int(np.ceil(2 * h / spacing)) + 1)) for h in half]
    faces = []
    for a in range(3):
        b, c = [i for i in range(3) if i != a]
        gb, gc = np.meshgrid(axes[b], axes[c], indexing="ij")
        for sign in (-1.0, 1.0):
            face = np.zeros((gb.size, 3))
            face[:, a] = sign * half[a]
            face[:, b], face[:, c] = gb.ravel(), gc.ravel()
            faces.append(face)
    local = np.concatenate(faces)
    T = pose.to_transformation_matrix()
    return local @ T[:3, :3].T + T[:3, 3]


def _obstacles(
    env: SequentialPickPlaceEnv, skip_target: int
) -> list[tuple[np.ndarray, sapien.Pose]]:
    """Clutter, the other target and the basket walls as boxes for the planner."""
    boxes = []
    for actor, half in zip(env.clutter, CLUTTER_HALF_SIZES, strict=True):
        boxes.append((2 * np.array(half) + 0.01, actor.pose.sp))
    for k, actor in enumerate(env.targets):
        if k != skip_target:
            boxes.append((np.array([0.05, 0.05, 0.06]), actor.pose.sp))
    basket = env.basket.pose.sp
    h, t, top = env.basket_inner_half, 0.008, env.basket_wall_height
    for sx, sy, ex, ey in (
        (1, 0, t, 2 * h),
        (-1, 0, t, 2 * h),
        (0, 1, 2 * h, t),
        (0, -1, 2 * h, t),
    ):
        local = sapien.Pose(p=[sx * (h + t / 2), sy * (h + t / 2), top / 2])
        boxes.append((np.array([ex, ey, top]), basket * local))
    return boxes


def _grasp_candidates(env: SequentialPickPlaceEnv, k: int) -> list[sapien.Pose]:
    """Top-down grasps at the object's centre, closing along its side axes, best aligned first."""
    actor = env.targets[k]
    pose = actor.pose.sp
    yaw = 2 * math.atan2(pose.q[3], pose.q[0])
    tcp_closing = env.agent.tcp.pose.to_transformation_matrix()[0, :3, 1].cpu().numpy()
    approaching = np.array([0.0, 0.0, -1.0])
    closings = [np.array([math.cos(a), math.sin(a), 0.0]) for a in yaw + np.arange(4) * math.pi / 2]
    closings.sort(key=lambda c: -float(c @ tcp_closing))
    return [env.agent.build_grasp_pose(approaching, c, pose.p) for c in closings]


def solve_sequential_pick_place(
    env: gym.Env, seed: int | None = None, options: dict | None = None
) -> ExpertResult:
    """Reset ``env`` and solve ``SequentialPickPlace-v1`` with mplib screw / RRT-Connect motions.

    For each object in the episode's order: choose a collision-free top-down grasp (clutter, the other
    object and the basket walls are obstacles), move above it, descend, close, lift above the clutter,
    carry it over its half of the basket, release it just above the rim and lift again. Every action
    goes through ``env.step``, so recording wrappers capture the demonstration.

    Args:
        env (gym.Env): a ``SequentialPickPlace-v1`` env (possibly wrapped) with ``num_envs=1`` on the CPU
            backend and ``control_mode="pd_joint_pos"`` (or ``"pd_joint_pos_vel"``).
        seed (int, optional): reset seed. Defaults to None.
        options (dict, optional): reset options (e.g. ``{"scene_id": 3}``). Defaults to None.

    Returns:
        ExpertResult: success, steps taken, the failed phase if any, and the last info.

    Examples:
        >>> import gymnasium as gym
        >>> import sbp_rl.envs.tasks
        >>> env = gym.make(
        ...     "SequentialPickPlace-v1", obs_mode="none", control_mode="pd_joint_pos", sim_backend="cpu"
        ... )
        >>> result = solve_sequential_pick_place(env, seed=1)
        >>> result.success, int(result.info["stage"][0])
        (True, 2)
        >>> env.close()
    """
    base = env.unwrapped
    if not isinstance(base, SequentialPickPlaceEnv):
        raise TypeError(f"env must be a SequentialPickPlace-v1 env, got {type(base).__name__}")
    if base.num_envs != 1:
        raise ValueError(f"the motion planner drives one env; got num_envs={base.num_envs}")
    if base.control_mode not in ("pd_joint_pos", "pd_joint_pos_vel"):
        raise ValueError(
            f"control_mode must be 'pd_joint_pos' or 'pd_joint_pos_vel', got {base.control_mode!r}"
        )
    _, info = env.reset(seed=seed, options=options)

    def make_planner() -> _Planner:
        return _Planner(
            env,
            debug=False,
            vis=False,
            base_pose=base.agent.robot.pose,
            visualize_target_grasp_pose=False,
            print_env_info=False,
            joint_vel_limits=_SPEED,
            joint_acc_limits=_SPEED,
        )

    last = {"info": info}

    def run(result: dict) -> None:
        last["info"] = planner.follow_path(result)[-1]

    def gripper(close: bool) -> None:
        out = planner.close_gripper() if close else planner.open_gripper()
        last["info"] = out[-1]

    def fail(phase: str) -> ExpertResult:
        return finish(env, int(base.elapsed_steps[0]), last["info"], phase)

    for stage in range(base.num_stages):
        k = int(base.task_id[0])
        name = base.targets[k].name
        # a fresh planner per object: mplib 0.1.1's IK can fail for good after a few plans
        planner = make_planner()
        planner.set_obstacles(_obstacles(base, skip_target=k))
        # a grasp whose approach and descent are both collision-free
        chosen = None
        # IK and RRT-Connect are randomised: a failed candidate may plan on a second try
        for grasp in _grasp_candidates(base, k) * _PLAN_TRIES:
            above = sapien.Pose([grasp.p[0], grasp.p[1], _TRANSIT_Z], grasp.q)
            to_above = planner.plan(above, planner.current_qpos())
            if to_above is None:
                continue
            q_above = np.concatenate([to_above["position"][-1], planner.current_qpos()[7:]])
            down = planner.plan(grasp, q_above)
            if down is not None:
                chosen = (grasp, above, to_above)
                break
        if chosen is None:
            return fail(f"plan: grasp {name}")
        grasp, above, to_above = chosen
        run(to_above)
        down = planner.plan(grasp, planner.current_qpos())
        if down is None:
            return fail(f"plan: descend to {name}")
        run(down)
        gripper(close=True)
        lift = planner.plan(above, planner.current_qpos())
        if lift is None:
            return fail(f"plan: lift {name}")
        run(lift)
        if not bool(base.agent.is_grasping(base.targets[k])[0]):
            return fail(f"grasp: {name} slipped")
        half_height = float(base._target_z[k])
        slot = sapien.Pose(p=[(2 * stage - 1) * _SLOT_OFFSET, 0.0, 0.0])
        slot_p = (base.basket.pose.sp * slot).p
        release_z = base.basket_wall_height + _RELEASE_CLEARANCE + half_height
        carry_q = grasp.q
        over = sapien.Pose([slot_p[0], slot_p[1], _TRANSIT_Z], carry_q)
        to_over = planner.plan(over, planner.current_qpos())
        if to_over is None:
            return fail(f"plan: carry {name}")
        run(to_over)
        lower = planner.plan(
            sapien.Pose([slot_p[0], slot_p[1], release_z], carry_q), planner.current_qpos()
        )
        if lower is None:
            return fail(f"plan: lower {name}")
        run(lower)
        gripper(close=False)
        retreat = planner.plan(over, planner.current_qpos())
        if retreat is None:
            return fail(f"plan: retreat from {name}")
        run(retreat)
        last["info"] = base.get_info()
        if int(last["info"]["stage"][0]) != stage + 1:
            return fail(f"place: {name} not in the basket")
    return finish(env, int(base.elapsed_steps[0]), last["info"], None)
