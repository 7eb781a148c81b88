"""Task look-up among the registered ManiSkill tasks (sbp_rl.envs.registry)."""

from __future__ import annotations

import pytest

from sbp_rl.envs.registry import registered_tasks, task_spec
from sbp_rl.errors import ConfigError


def test_task_spec_finds_maniskill_and_sbp_rl_tasks():
    tasks = registered_tasks()
    assert {"PickCube-v1", "SequentialPickPlace-v1", "OutOfViewPick-v1"} <= set(tasks)
    assert task_spec("SequentialPickPlace-v1", "env.env_id") is tasks["SequentialPickPlace-v1"]


def test_task_spec_names_the_key_and_suggests():
    with pytest.raises(ConfigError, match=r"env.task 'PickCub-v1' is not .* did you mean \['Pick"):
        task_spec("PickCub-v1", "env.task")
    with pytest.raises(ConfigError, match=r"env.env_id 'zzz' is not a registered ManiSkill task$"):
        task_spec("zzz", "env.env_id")
