"""Scene ids by task and split (sbp_rl.envs.tasks.scene_splits.task_splits / task_scene_ids)."""

from __future__ import annotations

import pytest

from sbp_rl.envs.tasks.scene_splits import (
    ROOM_SPLITS,
    TABLETOP_NUM_SCENES,
    task_scene_ids,
    task_splits,
)


def test_task_splits():
    tabletop = task_splits("SequentialPickPlace-v1")
    assert tabletop == {s: tuple(range(n)) for s, n in TABLETOP_NUM_SCENES.items()}
    assert task_splits("OutOfViewPick-v1") == ROOM_SPLITS
    assert task_splits("PickCube-v1") is None


def test_task_scene_ids():
    assert task_scene_ids("SequentialPickPlace-v1", "train") == tuple(range(100))
    assert task_scene_ids("OutOfViewPick-v1", "pretrain") == tuple(range(2, 18))
    assert task_scene_ids("PickCube-v1", "anything") is None
    with pytest.raises(
        ValueError, match=r"has no scene split 'test'; its splits: \['ood', 'train'"
    ):
        task_scene_ids("SequentialPickPlace-v1", "test")
