"""read_trajectories / action_chunks on files written by ManiSkill's own RecordEpisode wrapper."""

from __future__ import annotations

import json

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from sbp_rl.data import action_chunks, read_trajectories, trajectory_paths

OBS_MODE = "rgb+depth+segmentation"
CAMERA = {"width": 16, "height": 16}
SEEDS_STEPS = ((3, 4), (8, 3))  # (reset seed, random steps) per recorded episode
OBS_GROUPS = ("agent", "extra", "sensor_data", "sensor_param", "observation")


def _record(folder, obs_mode, seeds_steps, name="demo"):
    """Record episodes with RecordEpisode; return the actions and observations the env handed out."""
    import mani_skill.envs  # noqa: F401
    from mani_skill.utils.wrappers import RecordEpisode

    env = gym.make(
        "PickCube-v1",
        obs_mode=obs_mode,
        num_envs=1,
        sim_backend="cpu",
        sensor_configs=CAMERA,
        enhanced_determinism=True,
    )
    env = RecordEpisode(
        env, str(folder), trajectory_name=name, save_video=False, save_on_reset=False
    )
    env.action_space.seed(0)
    actions, observations = [], []
    for seed, steps in seeds_steps:
        obs, _ = env.reset(seed=seed)
        observations.append(obs)
        for _ in range(steps):
            action = env.action_space.sample()
            obs, *_ = env.step(action)
            actions.append(torch.as_tensor(action, dtype=torch.float32).reshape(-1))
            observations.append(obs)
        env.flush_trajectory()
    env.close()
    return torch.stack(actions), observations


def _leaf_obs_keys(td):
    return {
        k
        for k in td.keys(include_nested=True, leaves_only=True)
        if (k[0] if isinstance(k, tuple) else k) in OBS_GROUPS
    }


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    folder = tmp_path_factory.mktemp("demos")
    actions, observations = _record(folder, OBS_MODE, SEEDS_STEPS)
    return folder / "demo.h5", actions, observations


@pytest.mark.maniskill
def test_keys_dtypes_and_values_match_maniskill_env(recorded):
    from sbp_rl.envs import ManiSkillEnv

    path, actions, _ = recorded
    td, meta = read_trajectories(path)
    assert td.batch_size == torch.Size([sum(s for _, s in SEEDS_STEPS)])
    assert [m["episode_seed"] for m in meta] == [s for s, _ in SEEDS_STEPS]
    torch.testing.assert_close(td["action"], actions)

    env = ManiSkillEnv("PickCube-v1", obs_mode=OBS_MODE, sim_backend="cpu", sensor_configs=CAMERA)
    try:
        for index, (seed, steps) in enumerate(SEEDS_STEPS):
            env.set_seed(seed)
            rows = td[td["episode"] == index]
            assert rows["step"].tolist() == list(range(steps))
            current = env.reset()
            assert _leaf_obs_keys(rows) == _leaf_obs_keys(current)
            for t in range(steps):
                for key in _leaf_obs_keys(current):
                    assert rows[key].dtype == current[key].dtype, key
                    torch.testing.assert_close(rows[key][t], current[key], msg=str(key))
                step = env.step(current.set("action", rows["action"][t]))["next"]
                for key in ("done", "terminated", "truncated"):
                    assert rows["next", key][t].dtype == step[key].dtype
                    torch.testing.assert_close(rows["next", key][t], step[key])
                torch.testing.assert_close(rows["next", "success"][t], step["success"])
                torch.testing.assert_close(rows["next", "reward"][t], step["reward"])
                current = step.exclude("reward", "done", "terminated", "truncated")
    finally:
        env.close()
    assert td["sensor_data", "base_camera", "depth"].dtype == torch.int16
    assert td["sensor_data", "base_camera", "rgb"].shape[1:] == torch.Size([16, 16, 3])


@pytest.mark.maniskill
def test_obs_of_each_step_equals_what_the_env_returned(recorded):
    path, _, observations = recorded
    td, _ = read_trajectories(path, next_obs=True)
    offset = 0
    for index, (_, steps) in enumerate(SEEDS_STEPS):
        rows = td[td["episode"] == index]
        obs = observations[offset : offset + steps + 1]
        offset += steps + 1
        qpos = torch.stack([o["agent"]["qpos"][0] for o in obs])
        torch.testing.assert_close(rows["agent", "qpos"], qpos[:-1])
        torch.testing.assert_close(rows["next", "agent", "qpos"], qpos[1:])
        rgb = torch.stack([o["sensor_data"]["base_camera"]["rgb"][0] for o in obs])
        torch.testing.assert_close(rows["sensor_data", "base_camera", "rgb"], rgb[:-1])
        depth = torch.stack([o["sensor_data"]["base_camera"]["depth"][0] for o in obs])
        torch.testing.assert_close(rows["next", "sensor_data", "base_camera", "depth"], depth[1:])


@pytest.mark.maniskill
def test_select_episodes_and_obs_keys(recorded):
    path, actions, _ = recorded
    td, meta = read_trajectories(path, episodes=[1], obs_keys=["agent", ("extra", "tcp_pose")])
    assert [m["episode_id"] for m in meta] == [1]
    assert td["episode"].unique().tolist() == [0]
    assert _leaf_obs_keys(td) == {("agent", "qpos"), ("agent", "qvel"), ("extra", "tcp_pose")}
    torch.testing.assert_close(td["action"], actions[SEEDS_STEPS[0][1] :])
    with pytest.raises(KeyError, match="sensor_data/hand_camera/rgb.*sensor_data/base_camera/rgb"):
        read_trajectories(path, obs_keys=["sensor_data/hand_camera/rgb"])
    with pytest.raises(KeyError, match="episode 5 .*episode ids: \\[0, 1\\]"):
        read_trajectories(path, episodes=[5])


@pytest.mark.maniskill
def test_state_obs_mode_file(tmp_path):
    actions, observations = _record(tmp_path, "state", ((0, 3),), name="state")
    td, meta = read_trajectories(tmp_path / "state")
    assert meta[0]["elapsed_steps"] == 3
    torch.testing.assert_close(td["observation"], torch.cat(observations[:-1]))
    torch.testing.assert_close(td["action"], actions)


@pytest.mark.maniskill
def test_chunks_of_a_recorded_file_stay_in_their_episode(recorded):
    path, _, _ = recorded
    td, _ = read_trajectories(path, obs_keys=["agent/qpos"])
    horizon = 3
    chunks, is_pad = action_chunks(td, horizon)
    assert chunks.shape == (td.shape[0], horizon, td["action"].shape[-1])
    start = 0
    for _, steps in SEEDS_STEPS:
        ep = td["action"][start : start + steps]
        for t in range(steps):
            n_real = min(horizon, steps - t)
            torch.testing.assert_close(chunks[start + t, :n_real], ep[t : t + n_real])
            assert not is_pad[start + t, :n_real].any()
            assert is_pad[start + t, n_real:].all()
            torch.testing.assert_close(
                chunks[start + t, n_real:], ep[-1].expand(horizon - n_real, -1)
            )
        start += steps


def _tiny_file(folder, name="tiny"):
    h5, js = trajectory_paths(folder / name)
    with h5py.File(h5, "w") as f:
        g = f.create_group("traj_0")
        g["obs/agent/qpos"] = np.zeros((3, 2), np.float32)
        g["actions"] = np.ones((2, 1), np.float32)
    js.write_text(json.dumps({"episodes": [{"episode_id": 0, "elapsed_steps": 2}]}))
    return h5, js


def test_missing_files_and_bad_lengths(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.h5 does not exist"):
        read_trajectories(tmp_path / "nothing.h5")
    h5, js = _tiny_file(tmp_path)
    td, _ = read_trajectories(js)  # the .json name works too
    assert td.batch_size == torch.Size([2])
    assert not td["next", "done"].any()
    js.unlink()
    with pytest.raises(FileNotFoundError, match="tiny.json does not exist"):
        read_trajectories(h5)
    h5, js = _tiny_file(tmp_path, "short")
    with h5py.File(h5, "a") as f:
        del f["traj_0/actions"]
        f["traj_0/actions"] = np.ones((3, 1), np.float32)
    with pytest.raises(ValueError, match="T \\+ 1 = 4 observations for 3 actions"):
        read_trajectories(h5)


def test_episodes_must_agree(tmp_path):
    h5, js = _tiny_file(tmp_path)
    with h5py.File(h5, "a") as f:
        for i, (key, dtype, success) in enumerate(
            [("qvel", np.float32, False), ("qpos", np.float64, False), ("qpos", np.float32, True)]
        ):
            g = f.create_group(f"traj_{i + 1}")
            g[f"obs/agent/{key}"] = np.zeros((2, 2), dtype)
            g["actions"] = np.ones((1, 1), np.float32)
            if success:
                g["success"] = np.ones(1, bool)
    js.write_text(json.dumps({"episodes": [{"episode_id": i} for i in range(4)]}))
    with pytest.raises(KeyError, match="traj_1\\) has no obs/agent/qpos"):
        read_trajectories(h5, episodes=[0, 1])
    with pytest.raises(ValueError, match="traj_2\\): obs/agent/qpos is float64"):
        read_trajectories(h5, episodes=[0, 2])
    with pytest.raises(
        ValueError, match="traj_3\\) differs from the first .* \\['next/success'\\]"
    ):
        read_trajectories(h5, episodes=[0, 3])
    td, meta = read_trajectories(h5, episodes=[1, 0], obs_keys=[])
    assert td["episode"].tolist() == [0, 1, 1] and [m["episode_id"] for m in meta] == [1, 0]


def test_action_chunks_split_episodes_and_step_gaps():
    td = TensorDict(
        {
            "action": torch.arange(12.0).view(6, 2),
            "episode": torch.tensor([0, 0, 1, 1, 1, 1]),
            "step": torch.tensor([0, 1, 0, 1, 5, 6]),  # episode 1 resumes after a gap
        },
        batch_size=[6],
    )
    chunks, is_pad = action_chunks(td, 2)
    assert is_pad.tolist() == [
        [False, False],
        [False, True],
        [False, False],
        [False, True],
        [False, False],
        [False, True],
    ]
    torch.testing.assert_close(chunks[1], td["action"][[1, 1]])
    torch.testing.assert_close(chunks[3], td["action"][[3, 3]])
    torch.testing.assert_close(chunks[4], td["action"][[4, 5]])
    one, pad = action_chunks(td, 1)
    torch.testing.assert_close(one[:, 0], td["action"])
    assert not pad.any()
    with pytest.raises(ValueError, match="chunk_size must be a positive int"):
        action_chunks(td, 0)
    with pytest.raises(ValueError, match="one batch dimension"):
        action_chunks(td.view(2, 3), 2)


def test_episode_ids_missing_or_listed_twice(tmp_path):
    h5, js = _tiny_file(tmp_path)
    js.write_text(json.dumps({"episodes": [{"episode_id": 0}, {"episode_id": 4}]}))
    with pytest.raises(KeyError, match=r"episode 4 is not in .*tiny.h5 \(its episode ids: \[0\]\)"):
        read_trajectories(h5)  # the ids the h5 file holds, not the JSON's
    with pytest.raises(KeyError, match=r"episode 7 is not in .*tiny.json \(.*ids: \[0, 4\]\)"):
        read_trajectories(h5, episodes=[7])
    js.write_text(json.dumps({"episodes": [{"episode_id": 0}, {"episode_id": 0, "seed": 1}]}))
    with pytest.raises(ValueError, match=r"lists episode ids \[0\] more than once"):
        read_trajectories(h5)  # never silently keep one of the two entries
