"""Tasks declare their scene splits and expert on their class; the registry finds them
(sbp_rl.envs.registry.task_splits / task_scene_ids / task_expert)."""

from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import pytest
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.utils.registration import REGISTERED_ENVS, register_env

from sbp_rl.envs.registry import (
    MANISKILL_EXPERTS,
    Expert,
    task_expert,
    task_scene_ids,
    task_splits,
)
from sbp_rl.envs.tasks.scene_splits import ROOM_SPLITS, TABLETOP_NUM_SCENES


def test_task_splits():
    tabletop = task_splits("SequentialPickPlace-v1")
    assert tabletop == {s: tuple(range(n)) for s, n in TABLETOP_NUM_SCENES.items()}
    assert task_splits("TabletopReach-v1") == tabletop  # the same scenes (and maps)
    assert task_splits("OutOfViewPick-v1") == ROOM_SPLITS
    assert task_splits("PickCube-v1") is None
    assert task_splits("NoSuchTask-v9") is None


def test_task_scene_ids():
    assert task_scene_ids("SequentialPickPlace-v1", "train") == tuple(range(100))
    assert task_scene_ids("OutOfViewPick-v1", "pretrain") == tuple(range(2, 18))
    assert task_scene_ids("PickCube-v1", "anything") is None
    assert task_scene_ids("TabletopReach-v1", "test") == tuple(range(20))
    with pytest.raises(
        ValueError, match=r"has no scene split 'bogus'; its splits: \['ood', 'test', 'train', 'val'"
    ):
        task_scene_ids("SequentialPickPlace-v1", "bogus")


def test_task_experts():
    assert task_expert("SequentialPickPlace-v1").takes_options
    assert task_expert("OutOfViewPick-v1").control_modes == ("pd_joint_pos",)
    reach = task_expert("TabletopReach-v1")  # its own, not SequentialPickPlace's
    assert reach.function == "solve_tabletop_reach" and reach.control_modes == ("pd_ee_delta_pos",)
    assert task_expert("PickCube-v1") is MANISKILL_EXPERTS["PickCube-v1"]
    assert task_expert("PushT-v1") is None


def test_a_new_task_is_one_class_and_one_registration():
    """What a newcomer writes in one new file: the task, its splits and its expert."""
    env_id = "ToyScenes-v0"

    @register_env(env_id, max_episode_steps=10)
    class ToyScenesEnv(BaseEnv):
        scene_splits: ClassVar = {"train": (0, 1, 2), "ood": (3,)}
        expert: ClassVar = Expert("math", "floor", ("pd_joint_pos",), "scripted", True)

    try:
        assert task_splits(env_id) == {"train": (0, 1, 2), "ood": (3,)}
        assert task_scene_ids(env_id, "ood") == (3,)
        assert task_expert(env_id).load()(2.5) == 2
    finally:
        REGISTERED_ENVS.pop(env_id, None)
        gym.registry.pop(env_id, None)
