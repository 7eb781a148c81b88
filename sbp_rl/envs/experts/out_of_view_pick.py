"""Scripted expert for ``OutOfViewPick-v1``: plan a base path on the layout's floor plan, drive, then pick with IK."""

from __future__ import annotations

import heapq
import math

import gymnasium as gym
import numpy as np
import sapien

from sbp_rl.envs.experts._result import ExpertResult, finish
from sbp_rl.envs.tasks.out_of_view_pick import OutOfViewPickEnv
from sbp_rl.envs.tasks.scene_splits import ROOM_HALF_EXTENT, RoomLayout, room_layout

__all__ = ["plan_base_path", "solve_out_of_view_pick"]

_ARM_JOINTS = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "upperarm_roll_joint",
    "elbow_flex_joint",
    "forearm_roll_joint",
    "wrist_flex_joint",
    "wrist_roll_joint",
)
_IK_SEED = (0.0, -0.7, 0.0, 1.3, 0.0, 1.0, 0.0)  # arm raised in front, gripper pointing down
_PARK_DISTANCE = 0.65  # base centre to target, horizontally, when grasping (m)
_BACK_OFF = 0.35  # the arm unfolds this far before the park pose, clear of the furniture (m)
_PATH_INFLATE = 0.45  # base radius (about 0.3 m) plus margin, for the floor plan (m)
_PREGRASP_HEIGHT = 0.15  # gripper above the grasp point before descending (m)
_GRASP_OFFSET = 0.015  # gripper_link above the cube centre at the grasp (m)
_LIFT_HEIGHT = 0.15
_MAX_JOINT_STEP = 0.1  # rad per control step for scripted arm motions
_ANGLE_TOL = 0.03
_POS_TOL = 0.04
_MAX_V = 0.8  # m/s
_MAX_W = 2.0  # rad/s
_BASE_V_SCALE = 1.0  # the base controller maps action 1 to 1 m/s ...
_BASE_W_SCALE = 3.14  # ... and to 3.14 rad/s


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def plan_base_path(layout: RoomLayout, start_xy: np.ndarray, goal_xy: np.ndarray) -> np.ndarray:
    """Shortest 8-connected grid path on the layout's floor plan, pruned to line-of-sight waypoints.

    Args:
        layout (RoomLayout): the room (furniture footprints are inflated by the robot's radius).
        start_xy (np.ndarray): ``[2]`` start position (m).
        goal_xy (np.ndarray): ``[2]`` goal position (m).

    Returns:
        np.ndarray: ``[P, 2]`` waypoints from start to goal (both included).

    Raises:
        RuntimeError: if no collision-free path exists.

    Examples:
        >>> lay = room_layout(0)
        >>> path = plan_base_path(lay, lay.start_poses[0, :2], lay.target[:2] + 0.65 * lay.front_normal())
        >>> bool(np.allclose(path[0], lay.start_poses[0, :2]))
        True
    """
    occ, res = layout.occupancy(_PATH_INFLATE)
    hx, hy = ROOM_HALF_EXTENT

    def cell(xy):
        i = min(max(int((xy[0] + hx) // res), 0), occ.shape[0] - 1)
        j = min(max(int((xy[1] + hy) // res), 0), occ.shape[1] - 1)
        return i, j

    def centre(c):
        return np.array([-hx + (c[0] + 0.5) * res, -hy + (c[1] + 0.5) * res])

    start, goal = cell(start_xy), cell(goal_xy)
    # the robot may start or stop inside the inflated margin: let those cells be free
    free = ~occ
    free[start] = free[goal] = True
    steps = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)]
    dist = {start: 0.0}
    parent = {start: None}
    heap = [(0.0, start)]
    while heap:
        _, c = heapq.heappop(heap)
        if c == goal:
            break
        for di, dj in steps:
            n = (c[0] + di, c[1] + dj)
            if not (0 <= n[0] < occ.shape[0] and 0 <= n[1] < occ.shape[1]) or not free[n]:
                continue
            nd = dist[c] + math.hypot(di, dj)
            if nd < dist.get(n, math.inf):
                dist[n] = nd
                parent[n] = c
                heapq.heappush(heap, (nd + math.hypot(goal[0] - n[0], goal[1] - n[1]), n))
    if goal not in parent:
        raise RuntimeError(f"no collision-free base path from {start_xy} to {goal_xy}")
    cells = [goal]
    while parent[cells[-1]] is not None:
        cells.append(parent[cells[-1]])
    cells.reverse()

    def visible(a, b):
        n = int(max(abs(b[0] - a[0]), abs(b[1] - a[1])) * 2) + 1
        for t in np.linspace(0.0, 1.0, n + 1):
            c = (round(a[0] + t * (b[0] - a[0])), round(a[1] + t * (b[1] - a[1])))
            if not free[c]:
                return False
        return True

    keep = [cells[0]]
    i = 0
    while i < len(cells) - 1:
        j = len(cells) - 1
        while j > i + 1 and not visible(cells[i], cells[j]):
            j -= 1
        keep.append(cells[j])
        i = j
    points = [np.asarray(start_xy, dtype=float)] + [centre(c) for c in keep[1:-1]]
    return np.stack([*points, np.asarray(goal_xy, dtype=float)])


class _FetchDriver:
    """Sends ``pd_joint_pos`` actions: absolute arm targets, gripper, zero body delta, base velocities."""

    def __init__(self, env: gym.Env):
        self.env = env
        self.base: OutOfViewPickEnv = env.unwrapped
        robot = self.base.agent.robot
        names = [j.name for j in robot.active_joints]
        self.arm_idx = [names.index(j) for j in _ARM_JOINTS]
        self.limits = robot.get_qlimits()[0].cpu().numpy()
        self.pinocchio = robot._objs[0].create_pinocchio_model()
        self.gripper_link = [link.name for link in robot.get_links()].index("gripper_link")
        self.mask = np.zeros(len(names), dtype=bool)
        self.mask[self.arm_idx] = True
        self.arm_target = self.qpos()[self.arm_idx].copy()
        self.gripper = 1.0
        self.steps = 0
        self.info: dict = {}
        self.rng = np.random.default_rng(0)

    def qpos(self) -> np.ndarray:
        return self.base.agent.robot.get_qpos()[0].cpu().numpy()

    def base_pose(self) -> np.ndarray:
        return self.qpos()[:3]

    def step(self, v: float = 0.0, w: float = 0.0) -> None:
        action = np.concatenate(
            [
                self.arm_target,
                [self.gripper],
                np.zeros(3),
                [np.clip(v / _BASE_V_SCALE, -1, 1), np.clip(w / _BASE_W_SCALE, -1, 1)],
            ]
        ).astype(np.float32)
        _, _, _, _, self.info = self.env.step(action)
        self.steps += 1

    # ------------------------------------------------------------------------------------- base
    def turn_to(self, yaw: float, max_steps: int = 80) -> bool:
        for _ in range(max_steps):
            err = _wrap(yaw - self.base_pose()[2])
            if abs(err) < _ANGLE_TOL:
                return True
            self.step(0.0, float(np.clip(3.0 * err, -_MAX_W, _MAX_W)))
        return False

    def follow(self, path: np.ndarray, max_steps: int = 400) -> bool:
        goal = path[-1]
        k = 1
        for _ in range(max_steps):
            x, y, yaw = self.base_pose()
            pos = np.array([x, y])
            to_goal = float(np.linalg.norm(goal - pos))
            if to_goal < _POS_TOL:
                return True
            # advance along the path to the first waypoint that is not reached yet
            while k < len(path) - 1 and np.linalg.norm(path[k] - pos) < 0.3:
                k += 1
            aim = path[k]
            err = _wrap(math.atan2(aim[1] - y, aim[0] - x) - yaw)
            w = float(np.clip(3.0 * err, -_MAX_W, _MAX_W))
            if abs(err) > 0.5:
                self.step(0.0, w)
                continue
            v = min(_MAX_V, 1.2 * to_goal + 0.05) * math.cos(err)
            self.step(v, w)
        return False

    def settle(self, n: int) -> None:
        for _ in range(n):
            self.step()

    # ------------------------------------------------------------------------------------- arm
    def ik(self, pose: sapien.Pose, seed_arm: np.ndarray, tries: int = 20) -> np.ndarray | None:
        """Arm joint positions that put ``gripper_link`` at ``pose`` (world frame), within the limits."""
        q = self.qpos().copy()
        q[self.arm_idx] = seed_arm
        for _ in range(tries):
            sol, ok, _ = self.pinocchio.compute_inverse_kinematics(
                self.gripper_link, pose, initial_qpos=q, active_qmask=self.mask, max_iterations=300
            )
            arm = np.asarray(sol)[self.arm_idx].copy()
            lo, hi = self.limits[self.arm_idx].T
            cont = np.isinf(lo)
            arm[cont] = (arm[cont] + np.pi) % (2 * np.pi) - np.pi
            if (
                ok
                and np.all(arm[~cont] >= lo[~cont] - 1e-6)
                and np.all(arm[~cont] <= hi[~cont] + 1e-6)
            ):
                return arm
            q[self.arm_idx] = self.rng.uniform(np.maximum(lo, -np.pi), np.minimum(hi, np.pi))
        return None

    def move_arm(self, arm: np.ndarray, v: float = 0.0, settle: int = 3) -> None:
        start = self.arm_target.copy()
        n = max(1, int(np.ceil(np.abs(arm - start).max() / _MAX_JOINT_STEP)))
        for t in range(1, n + 1):
            self.arm_target = start + (arm - start) * t / n
            self.step(v)
        self.settle(settle)

    def move_line(self, poses: list[sapien.Pose]) -> bool:
        """Follow a Cartesian line of gripper poses, each IK seeded by the previous solution."""
        arm = self.arm_target.copy()
        for pose in poses:
            sol = self.ik(pose, arm, tries=1)
            if sol is None:
                return False
            self.move_arm(sol, settle=0)
            arm = sol
        self.settle(3)
        return True

    def set_gripper(self, value: float, n: int = 8) -> None:
        self.gripper = value
        self.settle(n)


def _top_down(xyz: np.ndarray, closing_angle: float) -> sapien.Pose:
    # gripper_link: x is the approach direction, y the closing direction
    x = np.array([0.0, 0.0, -1.0])
    y = np.array([math.cos(closing_angle), math.sin(closing_angle), 0.0])
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, np.cross(x, y)], axis=1)
    T[:3, 3] = xyz
    return sapien.Pose(T)


def solve_out_of_view_pick(
    env: gym.Env, seed: int | None = None, options: dict | None = None
) -> ExpertResult:
    """Reset ``env`` and solve ``OutOfViewPick-v1`` from privileged state.

    1. Plan a base path (A* on the layout's floor plan, furniture inflated by the base radius) to a
       point in front of the target's furniture, then turn and drive along it.
    2. Face the furniture, unfold the arm to a top-down pre-grasp above the cube (IK, joint limits
       respected) while still clear of the furniture, then drive the last ``0.35 m`` in.
    3. Descend in a straight line, close the gripper, lift.

    Args:
        env (gym.Env): an ``OutOfViewPick-v1`` env (possibly wrapped), ``num_envs=1``, CPU backend,
            ``control_mode="pd_joint_pos"``.
        seed (int, optional): reset seed. Defaults to None.
        options (dict, optional): reset options (``scene_id``, ``start_index``). Defaults to None.

    Returns:
        ExpertResult: success, steps taken, the failed phase if any, and the last info.

    Examples:
        >>> import gymnasium as gym
        >>> import sbp_rl.envs.tasks
        >>> env = gym.make(
        ...     "OutOfViewPick-v1", obs_mode="none", control_mode="pd_joint_pos", sim_backend="cpu"
        ... )
        >>> result = solve_out_of_view_pick(env, seed=0, options={"start_index": 2})
        >>> result.success, bool(result.info["is_grasped"][0])
        (True, True)
        >>> env.close()
    """
    base = env.unwrapped
    if not isinstance(base, OutOfViewPickEnv):
        raise TypeError(f"env must be an OutOfViewPick-v1 env, got {type(base).__name__}")
    if base.num_envs != 1:
        raise ValueError(f"the scripted expert drives one env; got num_envs={base.num_envs}")
    if base.control_mode != "pd_joint_pos":
        raise ValueError(f"control_mode must be 'pd_joint_pos', got {base.control_mode!r}")
    _, info = env.reset(seed=seed, options=options)
    drv = _FetchDriver(env)
    drv.info = info

    def fail(phase: str) -> ExpertResult:
        return finish(env, drv.steps, drv.info, phase)

    layout = room_layout(int(info["scene_id"][0]))
    target = base.target.pose.sp
    target_xy = np.asarray(target.p[:2], dtype=float)
    normal = layout.front_normal()
    park = target_xy + _PARK_DISTANCE * normal
    staging = target_xy + (_PARK_DISTANCE + _BACK_OFF) * normal
    facing = math.atan2(-normal[1], -normal[0])

    try:
        path = plan_base_path(layout, drv.base_pose()[:2], staging)
    except RuntimeError:
        return fail("plan: base path")
    first = path[1] - path[0]
    if not drv.turn_to(math.atan2(first[1], first[0])):
        return fail("drive: initial turn")
    if not drv.follow(path):
        return fail("drive: follow path")
    if not drv.turn_to(facing):
        return fail("drive: face the furniture")
    drv.settle(5)

    # the grasp, closing along the cube face closest to the robot's left (least wrist roll)
    cube_yaw = 2 * math.atan2(target.q[3], target.q[0])
    left = facing + math.pi / 2
    closing = min(
        (cube_yaw + k * math.pi / 2 for k in range(4)), key=lambda a: abs(_wrap(a - left))
    )
    grasp_xyz = np.array([*target_xy, target.p[2] + _GRASP_OFFSET])
    pre_xyz = grasp_xyz + [0.0, 0.0, _PREGRASP_HEIGHT]
    # unfold in free space: the pre-grasp configuration as seen from the staging pose
    x, y, yaw = drv.base_pose()
    offset = park - np.array([x, y])
    staged_pre = _top_down(pre_xyz - np.array([*offset, 0.0]), _wrap(closing))
    arm_pre = drv.ik(staged_pre, np.array(_IK_SEED))
    if arm_pre is None:
        return fail("ik: pre-grasp")
    # lift first, then swing to the front: the folded arm starts beside the base
    lifted = drv.arm_target.copy()
    lifted[1] = _IK_SEED[1]
    drv.move_arm(lifted)
    drv.move_arm(arm_pre)
    drv.set_gripper(1.0, n=2)
    # drive in, keeping the heading
    for _ in range(60):
        x, y, yaw = drv.base_pose()
        to_park = park - np.array([x, y])
        dist = float(to_park @ np.array([math.cos(yaw), math.sin(yaw)]))
        if dist < 0.01:
            break
        drv.step(
            float(np.clip(1.5 * dist, 0.05, 0.3)), float(np.clip(3.0 * _wrap(facing - yaw), -1, 1))
        )
    drv.settle(8)

    # re-solve from where the base actually stopped
    arm_pre = drv.ik(_top_down(pre_xyz, _wrap(closing)), drv.arm_target)
    if arm_pre is None:
        return fail("ik: pre-grasp at the park pose")
    drv.move_arm(arm_pre)
    down = [
        _top_down(pre_xyz + (grasp_xyz - pre_xyz) * t, _wrap(closing))
        for t in np.linspace(0.1, 1.0, 10)
    ]
    if not drv.move_line(down):
        return fail("ik: descend")
    drv.set_gripper(-1.0, n=10)
    up = [
        _top_down(grasp_xyz + [0.0, 0.0, _LIFT_HEIGHT * t], _wrap(closing))
        for t in np.linspace(0.1, 1.0, 10)
    ]
    if not drv.move_line(up):
        return fail("ik: lift")
    return finish(env, drv.steps, drv.info, None)
