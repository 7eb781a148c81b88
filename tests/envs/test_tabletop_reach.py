"""TabletopReach-v1: the tabletop scenes, one reach to the requested object, success at the end."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import sbp_rl.envs.tasks  # noqa: F401  (registers the tasks)
from sbp_rl.envs.registry import task_scene_ids
from sbp_rl.envs.tasks import TabletopReachEnv
from sbp_rl.envs.tasks.scene_splits import tabletop_scene_set

pytestmark = pytest.mark.maniskill


def make(**kwargs):
    return gym.make(
        "TabletopReach-v1",
        obs_mode="state_dict",
        control_mode="pd_ee_target_delta_pos",
        sim_backend="cpu",
        **kwargs,
    )


def scripted_episode(env, seed: int, gain: float = 0.3):
    """A controller that knows the goal: rewards, successes and terminations of one episode."""
    obs, _ = env.reset(seed=seed)
    rewards, successes, terminated = [], [], []
    for _ in range(20):
        d = obs["extra"]["tcp_to_goal_pos"][0]
        action = torch.zeros(1, 4)
        action[0, :3] = (gain * d / 0.1).clamp(-1, 1)
        obs, reward, term, trunc, info = env.step(action)
        rewards.append(float(reward))
        successes.append(bool(info["success"]))
        terminated.append(bool(term))
    return rewards, successes, terminated, bool(trunc)


def target_xy(env) -> np.ndarray:
    u = env.unwrapped
    return np.stack([t.pose.p[0, :2].numpy() for t in u.targets])


def test_shares_the_tabletop_scenes_and_splits():
    assert task_scene_ids("TabletopReach-v1", "train") == tuple(range(100))
    assert task_scene_ids("TabletopReach-v1", "ood") == tuple(range(20))


def test_scene_id_places_the_objects_and_the_object_to_reach_varies():
    env = make(split="ood", scene_id=7)
    try:
        env.reset(seed=0)
        np.testing.assert_allclose(
            target_xy(env), tabletop_scene_set("ood").targets[7, :, :2], atol=1e-5
        )
        tasks = {int(env.reset(seed=s)[0]["extra"]["task_id"]) for s in range(8)}
        assert tasks == {0, 1}
        obs, _ = env.reset(seed=3)
        u = env.unwrapped
        goal = u.targets[int(obs["extra"]["task_id"])].pose.p[0] + torch.tensor(
            [0, 0, u.hover_height]
        )
        torch.testing.assert_close(obs["extra"]["tcp_to_goal_pos"][0], goal - u.agent.tcp_pose.p[0])
    finally:
        env.close()
    env = make(split="train")  # scene_id None: drawn per episode
    try:
        scenes = {int(env.reset(seed=s)[0]["extra"]["scene_id"]) for s in range(6)}
        assert len(scenes) > 1
    finally:
        env.close()


def test_success_at_the_goal_never_ends_the_episode_and_a_blind_policy_fails():
    env = make(split="train", scene_id=3)
    try:
        rewards, successes, terminated, truncated = scripted_episode(env, seed=0)
        assert successes[-1] and not any(terminated) and truncated  # runs its 20 steps
        assert all(0.0 <= r <= 1.0 for r in rewards) and rewards[-1] > 0.9
        _, blind, _, _ = scripted_episode(env, seed=0, gain=0.0)  # stays at its start
        assert not blind[-1]
    finally:
        env.close()


def test_displacement_moves_the_objects_away_from_their_mapped_place():
    base = tabletop_scene_set("train").targets[5, :, :2]
    env = make(split="train", scene_id=5, displacement=(0.05, 0.15))
    try:
        moved = []
        for seed in range(4):
            env.reset(seed=seed)
            moved.append(np.linalg.norm(target_xy(env) - base, axis=1))
        moved = np.concatenate(moved)
        assert moved.min() >= 0.05 - 1e-4 and moved.max() <= 0.15 + 1e-4
        env.reset(seed=0)
        first = target_xy(env)
        env.reset(seed=0)
        np.testing.assert_allclose(target_xy(env), first)  # seeded
    finally:
        env.close()
    with pytest.raises(ValueError, match="displacement must be"):
        TabletopReachEnv(displacement=(0.2, 0.1))


def test_arm_turned_away_hides_the_objects_and_the_expert_still_reaches_them():
    from sbp_rl.envs.experts import solve_tabletop_reach

    env = gym.make(
        "TabletopReach-v1",
        obs_mode="rgb+segmentation",
        control_mode="pd_ee_delta_pos",
        sim_backend="cpu",
        sensor_configs={"width": 64, "height": 64},
        max_episode_steps=30,
        arm_start_yaw=np.pi / 2,
    )
    try:
        u = env.unwrapped
        ids = [int(t.per_scene_id[0]) for t in u.targets]
        for scene in (0, 5, 13):
            obs, _ = env.reset(seed=scene, options={"scene_id": scene})
            assert u.agent.robot.get_qpos()[0, 0] == pytest.approx(np.pi / 2, abs=0.1)
            seg = obs["sensor_data"]["hand_camera"]["segmentation"][0, ..., 0]
            assert not any((seg == i).any() for i in ids)  # neither object in the first view
            result = solve_tabletop_reach(env, seed=scene, options={"scene_id": scene})
            assert result.success and result.steps == 30  # to the episode's end, at the goal
            seg = env.unwrapped.get_obs()["sensor_data"]["hand_camera"]["segmentation"][0, ..., 0]
            assert (seg == ids[int(result.info["task_id"][0])]).any()  # in view at the goal
    finally:
        env.close()


def test_expert_refuses_another_controller():
    from sbp_rl.envs.experts import solve_tabletop_reach

    env = make()
    try:
        with pytest.raises(ValueError, match="control_mode must be 'pd_ee_delta_pos'"):
            solve_tabletop_reach(env, seed=0)
    finally:
        env.close()
