"""A checkpoint's state cannot reach outside its run: no interpolation in its saved config, no
path in its logger's experiment name (a resumed CSV logger rewrites the files under it)."""

from __future__ import annotations

import pytest

from sbp_rl.checkpoint import CheckpointError, load_checkpoint, save_checkpoint


def state(**changes):
    base = {
        "config": {"seed": 0, "logger": {"exp_name": "sbp_ppo"}, "env": {"kwargs": {"a": [1]}}},
        "logger": {
            "csv": {"exp_name": "PPO_run_1234", "log_dir": "/x/ppo_logging"},
            "backend": None,
        },
        "iteration": 3,
    }
    for key, value in changes.items():
        base[key] = value
    return base


def test_a_plain_checkpoint_loads(tmp_path):
    save_checkpoint(tmp_path / "ok.pt", state())
    assert load_checkpoint(tmp_path / "ok.pt")["iteration"] == 3


@pytest.mark.parametrize(
    "crafted, match",
    [
        ({"logger": {"csv": {"exp_name": "../../../../victim_exp"}}}, r"logger\.csv\.exp_name"),
        ({"logger": {"csv": None, "backend": {"exp_name": ".."}}}, r"logger\.backend\.exp_name"),
        ({"logger": {"exp_name": "/etc"}}, r"logger\.exp_name .*not a plain folder name"),
        ({"config": {"seed": "${oc.env:HOME}"}}, r"interpolation at config\.seed"),
        ({"config": {"env": {"kwargs": {"a": ["${seed}"]}}}}, r"config\.env\.kwargs\.a\[0\]"),
    ],
)
def test_a_crafted_state_is_refused_naming_the_key(tmp_path, crafted, match):
    save_checkpoint(tmp_path / "bad.pt", state(**crafted))
    with pytest.raises(CheckpointError, match=match):
        load_checkpoint(tmp_path / "bad.pt")
