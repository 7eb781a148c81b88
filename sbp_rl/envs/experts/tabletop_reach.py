"""Scripted expert for ``TabletopReach-v1``: over the clutter to above the requested object, then down."""

from __future__ import annotations

import gymnasium as gym
import torch

from sbp_rl.envs.experts._result import ExpertResult, episode_limit, finish
from sbp_rl.envs.tasks.tabletop_reach import TabletopReachEnv

__all__ = ["solve_tabletop_reach"]

CRUISE_HEIGHT = 0.22
"""TCP height (m) of the moves across the table: above every clutter box and target."""
_DESCEND_RADIUS = 0.04  # horizontal distance to the goal (m) under which the TCP goes down to it


def solve_tabletop_reach(
    env: gym.Env, seed: int | None = None, options: dict | None = None
) -> ExpertResult:
    """Reset ``env`` and reach the requested object from privileged state (its goal point).

    Each step moves the TCP towards a waypoint by at most the controller's step (action 1 is
    ``pos_upper`` metres): the point above the goal at :data:`CRUISE_HEIGHT` while the TCP is
    more than 4 cm from it horizontally, then the goal itself. The gripper stays open. The
    episode runs to its step limit (success never ends a ``TabletopReach-v1`` episode, and its
    score is success on the last step), so the demonstration ends holding still at the goal.

    Args:
        env (gym.Env): a ``TabletopReach-v1`` env (possibly wrapped), ``num_envs=1``,
            ``control_mode="pd_ee_delta_pos"``.
        seed (int, optional): reset seed. Defaults to None.
        options (dict, optional): reset options (``scene_id``). Defaults to None.

    Returns:
        ExpertResult: success at the last step, the steps taken, and the last info.

    Examples:
        >>> import gymnasium as gym
        >>> import sbp_rl.envs.tasks
        >>> env = gym.make("TabletopReach-v1", obs_mode="none", control_mode="pd_ee_delta_pos",
        ...                sim_backend="cpu", arm_start_yaw=1.57, max_episode_steps=30)
        >>> result = solve_tabletop_reach(env, seed=0, options={"scene_id": 3})
        >>> result.success, result.steps
        (True, 30)
        >>> env.close()
    """
    base = env.unwrapped
    if not isinstance(base, TabletopReachEnv):
        raise TypeError(f"env must be a TabletopReach-v1 env, got {type(base).__name__}")
    if base.num_envs != 1:
        raise ValueError(f"the scripted expert drives one env; got num_envs={base.num_envs}")
    if base.control_mode != "pd_ee_delta_pos":
        raise ValueError(f"control_mode must be 'pd_ee_delta_pos', got {base.control_mode!r}")
    limit = episode_limit(env)
    if limit is None:
        raise ValueError("the expert runs to the episode's step limit: env has none")
    _, info = env.reset(seed=seed, options=options)
    step_size = float(base.agent.controller.configs["arm"].pos_upper)
    steps = 0
    while steps < limit:
        tcp, goal = base.agent.tcp_pose.p[0], base.goal_pos[0]
        waypoint = goal.clone()
        if torch.linalg.norm((goal - tcp)[:2]) > _DESCEND_RADIUS:
            waypoint[2] = max(float(goal[2]), CRUISE_HEIGHT)
        action = torch.ones(1, 4, device=tcp.device)  # the last entry: gripper open
        action[0, :3] = ((waypoint - tcp) / step_size).clamp(-1.0, 1.0)
        _, _, terminated, truncated, info = env.step(action)
        steps += 1
        if bool(terminated[0]) or bool(truncated[0]):
            break
    return finish(env, steps, info, None)
