"""sbp_rl.envs.config: the recipes' ``env`` group -> task kwargs (the env itself: recipe tests)."""

from __future__ import annotations

from omegaconf import OmegaConf

from sbp_rl.envs.config import task_kwargs


def test_task_kwargs_from_a_dict_or_a_dictconfig():
    group = {
        "kwargs": {"robot_init_qpos_noise": 0.0, "scene_id": 3},
        "reward_mode": "normalized_dense",
        "camera_size": 48,
        "max_episode_steps": 20,
    }
    expected = {
        "robot_init_qpos_noise": 0.0,
        "scene_id": 3,
        "reward_mode": "normalized_dense",
        "sensor_configs": {"width": 48, "height": 48},
        "max_episode_steps": 20,
        "split": "ood",
    }
    assert task_kwargs(group, "ood") == expected
    from_cfg = task_kwargs(OmegaConf.create(group), "ood")
    assert from_cfg == expected and type(from_cfg["sensor_configs"]) is dict
    assert all(not OmegaConf.is_config(v) for v in from_cfg.values())


def test_task_kwargs_leave_out_what_is_unset():
    group = OmegaConf.create({"kwargs": None, "camera_size": 16, "max_episode_steps": None})
    OmegaConf.set_struct(group, True)  # a composed config: no reward_mode key at all
    assert task_kwargs(group, None) == {"sensor_configs": {"width": 16, "height": 16}}
    assert "reward_mode" not in task_kwargs({**group, "reward_mode": None}, None)
