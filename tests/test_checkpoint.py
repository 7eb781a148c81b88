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


def test_a_crafted_state_inside_a_checksummed_checkpoint_runs_no_code(tmp_path):
    import hashlib
    import io

    marker = tmp_path / "owned"
    buffer = io.BytesIO()
    torch.save({"x": _Payload(marker)}, buffer, pickle_protocol=pickle.HIGHEST_PROTOCOL)
    data = buffer.getvalue()
    payload = {
        "format": "sbp-rl/checkpoint",
        "version": 2,
        "sha256": hashlib.sha256(data).hexdigest(),
        "state_bytes": data,
    }
    path = tmp_path / "checkpoint_000000001.pt"
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        load_checkpoint(path)
    assert not marker.exists()


def test_a_corrupted_checkpoint_is_refused_and_an_older_format_still_loads(tmp_path):
    """A flipped bit in a weight loads silently from a bare torch.save file; not from these."""
    path = save_checkpoint(tmp_path / "checkpoint_000000001.pt", {"w": torch.arange(50_000.0)})
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    path.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="is corrupt: its state does not match its SHA-256"):
        load_checkpoint(path)
    old = tmp_path / "checkpoint_000000002.pt"
    torch.save({"format": "sbp-rl/checkpoint", "version": 1, "state": {"step": 2}}, old)
    assert load_checkpoint(old) == {"step": 2}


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


def test_rng_states_of_older_checkpoints_still_restore():
    """Checkpoints written before TorchRL's GlobalRNGState held NumPy's state as a dict."""
    random.seed(5)
    np.random.seed(6)
    torch.manual_seed(7)
    name, keys, pos, has_gauss, cached = np.random.get_state()
    old = {
        "python": random.getstate(),
        "numpy": {
            "bit_generator": str(name),
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "torch": torch.get_rng_state(),
    }
    expected = (random.random(), np.random.random(), torch.rand(1).item())
    set_rng_state(old)
    assert (random.random(), np.random.random(), torch.rand(1).item()) == expected
    with pytest.raises(KeyError, match="lacks"):
        set_rng_state({"torch_cpu": torch.get_rng_state()})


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
