"""Experts: they solve the tasks on a few seeds, and their base path planner keeps clear of furniture."""

import gymnasium as gym
import numpy as np
import pytest

import sbp_rl.envs.tasks  # noqa: F401  (registers the tasks)
from sbp_rl.envs.experts import ExpertResult, solve_out_of_view_pick, solve_sequential_pick_place
from sbp_rl.envs.experts.out_of_view_pick import plan_base_path
from sbp_rl.envs.tasks.scene_splits import ROOM_HALF_EXTENT, room_layout


@pytest.fixture(scope="module")
def spp_joint():
    env = gym.make(
        "SequentialPickPlace-v1", obs_mode="none", control_mode="pd_joint_pos", sim_backend="cpu"
    )
    yield env
    env.close()


@pytest.fixture(scope="module")
def oovp_joint():
    env = gym.make(
        "OutOfViewPick-v1", obs_mode="none", control_mode="pd_joint_pos", sim_backend="cpu"
    )
    yield env
    env.close()


@pytest.mark.maniskill
@pytest.mark.parametrize("seed", [0, 1])
def test_sequential_pick_place_expert_succeeds(spp_joint, seed):
    result = solve_sequential_pick_place(spp_joint, seed=seed)
    assert isinstance(result, ExpertResult)
    assert result.success, result.failure
    assert int(result.info["stage"][0]) == 2
    assert result.steps <= 400  # within the registered episode limit
    assert result.steps == int(spp_joint.unwrapped.elapsed_steps[0])


@pytest.mark.maniskill
@pytest.mark.parametrize(
    "options", [{"start_index": 0}, {"start_index": 5}, {"scene_id": 1, "start_index": 2}]
)
def test_out_of_view_pick_expert_succeeds(oovp_joint, options):
    result = solve_out_of_view_pick(oovp_joint, seed=0, options=options)
    assert result.success, result.failure
    assert bool(result.info["is_grasped"][0]) and float(result.info["lift"][0]) >= 0.05
    assert result.steps <= 400


@pytest.mark.maniskill
def test_experts_check_their_env():
    env = gym.make("SequentialPickPlace-v1", obs_mode="none", sim_backend="cpu")
    try:
        with pytest.raises(ValueError, match="control_mode must be"):
            solve_sequential_pick_place(env, seed=0)
        with pytest.raises(TypeError, match="OutOfViewPick-v1"):
            solve_out_of_view_pick(env, seed=0)
    finally:
        env.close()


def test_base_path_stays_clear_of_furniture():
    for layout_id in (0, 1, 5):
        lay = room_layout(layout_id)
        goal = lay.target[:2] + 1.0 * lay.front_normal()
        occ, res = lay.occupancy(0.3)
        hx, hy = ROOM_HALF_EXTENT
        for start in lay.start_poses[:, :2]:
            path = plan_base_path(lay, start, goal)
            np.testing.assert_allclose(path[0], start)
            np.testing.assert_allclose(path[-1], goal)
            for a, b in zip(path[:-1], path[1:], strict=True):
                for t in np.linspace(0, 1, 50):
                    x, y = a + t * (b - a)
                    assert not occ[int((x + hx) // res), int((y + hy) // res)]
