"""Bad files get a clear error naming the file (or the key), never a bare library error."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from sbp_rl.data import read_trajectories


def write_demo(folder, episodes=({"episode_id": 0},)):
    h5, meta = folder / "demo.h5", folder / "demo.json"
    with h5py.File(h5, "w") as f:
        f.create_dataset("traj_0/actions", data=np.zeros((2, 3), np.float32))
    meta.write_text(json.dumps({"env_info": {}, "episodes": list(episodes)}))
    return h5, meta


@pytest.mark.parametrize("damage", ["truncated", "random bytes"])
def test_an_unreadable_h5_names_the_file(tmp_path, damage):
    h5, _ = write_demo(tmp_path)
    data = h5.read_bytes()
    h5.write_bytes(data[: len(data) // 3] if damage == "truncated" else b"\x89junk" * 100)
    with pytest.raises(ValueError, match=r"demo\.h5 is not a readable HDF5 file"):
        read_trajectories(h5)


def test_truncated_json_and_a_missing_episode_id_name_the_file(tmp_path):
    h5, meta = write_demo(tmp_path)
    meta.write_text(meta.read_text()[:20])
    with pytest.raises(ValueError, match=r"demo\.json is not valid JSON"):
        read_trajectories(h5)
    write_demo(tmp_path, episodes=({"control_mode": "pd"},))
    with pytest.raises(ValueError, match=r"demo\.json: episodes\[0\] has no integer 'episode_id'"):
        read_trajectories(h5)


def test_a_non_numeric_metric_in_eval_json_names_file_and_key(tmp_path):
    from sbp_rl.train.eval_files import METRICS, EvalFileError, read_eval_json

    metrics = {f"eval/id/{m}": 0.5 for m in METRICS}
    metrics["eval/id/success_at_end"] = "high"
    path = tmp_path / "eval.json"
    path.write_text(json.dumps({"method": "No map", "task": "PickCube-v1", **metrics}))
    with pytest.raises(EvalFileError, match=r"eval\.json.*\['eval/id/success_at_end'\]"):
        read_eval_json(path)


def test_nan_actions_in_a_demonstration_name_the_episode(tmp_path):
    h5, meta = write_demo(tmp_path)
    with h5py.File(h5, "a") as f:
        f["traj_0/actions"][1, 2] = np.nan
    with pytest.raises(ValueError, match=r"demo\.h5 \(traj_0\): actions of steps \[1\] hold NaN"):
        read_trajectories(h5)


def test_singular_camera_intrinsics_are_named():
    import torch

    from sbp_rl.geometry import backproject

    depth = torch.full((2, 2, 1), 1000, dtype=torch.int16)
    with pytest.raises(ValueError, match="intrinsic_cv is singular"):
        backproject(depth, torch.zeros(3, 3), extrinsic_cv=torch.eye(4)[:3])


def test_a_checkpoint_dir_that_cannot_be_written_fails_before_any_work(tmp_path):
    import os

    from sbp_rl.errors import ConfigError
    from sbp_rl.runs import check_fresh_checkpoint_dir

    blocked = tmp_path / "a_file"
    blocked.write_text("")
    with pytest.raises(ConfigError, match=r"checkpoint.dir '.*a_file/ckpt' cannot be written"):
        check_fresh_checkpoint_dir(blocked / "ckpt", resume=True)
    if os.geteuid() != 0:  # root writes in read-only folders anyway
        read_only = tmp_path / "ro"
        read_only.mkdir(mode=0o555)
        with pytest.raises(ConfigError, match="cannot be written"):
            check_fresh_checkpoint_dir(read_only, resume=False)
    check_fresh_checkpoint_dir(tmp_path / "new" / "ckpt", resume=False)  # made, written, fine
    assert not any((tmp_path / "new" / "ckpt").iterdir())
