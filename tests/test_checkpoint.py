"""Checkpoints: atomic writes, RNG states that restore exactly, and no code run by a crafted file."""

from __future__ import annotations

import os
import pickle
import random

import numpy as np
import pytest
import torch

from sbp_rl.checkpoint import (
    CheckpointError,
    checkpoint_path,
    list_checkpoints,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)


class _Payload:
    """Unpickling this calls ``os.system`` (the classic malicious pickle)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_crafted_checkpoint_runs_no_code(tmp_path):
    marker = tmp_path / "owned"
    path = tmp_path / "checkpoint_000000001.pt"
    payload = {"format": "sbp-rl/checkpoint", "version": 1, "state": {"x": _Payload(marker)}}
    torch.save(payload, path, pickle_protocol=pickle.HIGHEST_PROTOCOL)
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        load_checkpoint(path)
    assert not marker.exists()


def test_rng_states_round_trip_through_a_checkpoint(tmp_path):
    random.seed(1)
    np.random.seed(2)
    torch.manual_seed(3)
    np.random.standard_normal()  # a cached Gaussian in NumPy's state
    path = save_checkpoint(checkpoint_path(tmp_path, 4), {"rng": rng_state(), "step": 4})
    expected = (random.random(), np.random.standard_normal(), torch.rand(1).item())
    state = load_checkpoint(path)
    set_rng_state(state["rng"])
    assert (random.random(), np.random.standard_normal(), torch.rand(1).item()) == expected
    assert state["step"] == 4


def test_rotation_prunes_only_this_runs_past(tmp_path):
    """``keep`` never deletes the file just written, checkpoints of higher steps, or protected ones."""
    for step in (5, 6, 7):  # an earlier run's files
        save_checkpoint(checkpoint_path(tmp_path, step), {"step": step})
    torn = tmp_path / ".checkpoint_000000004.pt.0123abcd.tmp"  # a write killed by kill -9
    torn.write_bytes(b"half a file")
    for step in (1, 2, 3):
        save_checkpoint(checkpoint_path(tmp_path, step), {"step": step}, keep=2)
    steps = [load_checkpoint(p)["step"] for p in list_checkpoints(tmp_path)]
    assert steps == [2, 3, 5, 6, 7] and not torn.exists()
    evaluated = checkpoint_path(tmp_path, 8)
    save_checkpoint(evaluated, {"step": 8}, keep=1)
    for step in (9, 10):
        save_checkpoint(
            checkpoint_path(tmp_path, step), {"step": step}, keep=1, protect=[evaluated]
        )
    assert [p.name for p in list_checkpoints(tmp_path)] == [
        evaluated.name,
        checkpoint_path(tmp_path, 10).name,
    ]
