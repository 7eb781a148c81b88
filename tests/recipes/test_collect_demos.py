"""The collect_demos recipe end to end through Hydra: expert demos, their metadata, config errors.

Runs ``python recipes/collect_demos/collect_demos.py key=value ...`` in subprocesses with tiny
overrides (2 SequentialPickPlace episodes with 32-px cameras, ~6 s each on 2 CPU cores), then reads
the file back with :func:`sbp_rl.data.read_trajectories`.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from sbp_rl.data import read_trajectories
from tests.recipes import recipe_helpers
from tests.recipes.recipe_helpers import ROOT, compose_config, recipe_dir, run_script

pytestmark = pytest.mark.maniskill

RECIPE = recipe_dir("collect_demos") / "collect_demos.py"
SCENES = [3, 5]
TINY = [
    "episodes.num_episodes=2",
    f"episodes.scene_ids=[{','.join(map(str, SCENES))}]",
    "env.camera_size=32",
    "logger.progress_bar=false",
]


def run_recipe(run_dir: Path, *overrides: str, check: bool = True) -> subprocess.CompletedProcess:
    return run_script("collect_demos", run_dir, [*TINY, *overrides], check=check)


def load_utils():
    return recipe_helpers.load_utils("collect_demos")


def tiny_cfg(*overrides: str):
    return compose_config("collect_demos", [*TINY, *overrides])


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    root = tmp_path_factory.mktemp("collect")
    output = root / "demos" / "spp.h5"
    run_recipe(root / "run", f"output.path={output}")
    return root, output


def test_demos_hold_the_envs_scenes_and_successes(collected):
    root, output = collected
    td, meta = read_trajectories(output)
    assert len(meta) == 2
    assert [m["scene_id"] for m in meta] == SCENES
    assert [m["split"] for m in meta] == ["train", "train"]
    assert [m["map_file"] for m in meta] == [f"train/scene_{s:03d}.pt" for s in SCENES]
    assert [m["episode_seed"] for m in meta] == [0, 1]
    assert [m["reset_kwargs"]["options"]["scene_id"] for m in meta] == SCENES
    assert all(m["success"] and m["solved"] for m in meta)
    for index, entry in enumerate(meta):
        rows = td[td["episode"] == index]
        assert len(rows) == entry["elapsed_steps"]
        # what the env itself reported in every observation of the episode
        assert rows["extra", "scene_id"].unique().tolist() == [entry["scene_id"]]
        assert bool(rows["next", "success"][-1]) and bool(rows["next", "done"][-1])
        assert rows["step"].tolist() == list(range(len(rows)))
    rgb = td["sensor_data", "hand_camera", "rgb"]
    assert rgb.dtype == torch.uint8 and rgb.shape[1:] == torch.Size([32, 32, 3])
    assert td["sensor_data", "hand_camera", "depth"].dtype == torch.int16
    assert td["agent", "qpos"].shape[-1] == 9 and td["action"].shape[-1] == 8
    header = json.loads(output.with_suffix(".json").read_text())
    assert header["env_info"]["env_kwargs"]["control_mode"] == "pd_joint_pos"
    assert header["collect_demos"]["successes"] == 2 and header["collect_demos"]["complete"]
    assert sorted(p.name for p in output.parent.iterdir()) == [
        "spp.h5",
        "spp.json",
    ]  # no temp files
    summary = json.loads((root / "run" / "summary.json").read_text())
    assert summary["attempted"] == 2 and summary["success_rate"] == 1.0
    assert [e["scene_id"] for e in summary["episodes"]] == SCENES


def test_existing_output_fails_before_any_work(collected):
    root, output = collected
    before = output.stat().st_mtime_ns
    proc = run_recipe(root / "run2", f"output.path={output}", check=False)
    assert proc.returncode != 0
    assert "exists; choose another output.path or set output.overwrite=true" in proc.stderr
    assert "in check_config" in proc.stderr  # raised by the checks, before make_env
    assert output.stat().st_mtime_ns == before
    assert not (root / "run2" / "summary.json").exists()


def test_failed_episodes_are_dropped_or_kept_with_their_flags(tmp_path):
    # PickCube's motion planner needs ~75 steps: a 20-step limit makes every episode a failure
    common = [
        "env.env_id=PickCube-v1",
        "env.split=null",
        "episodes.scene_ids=null",
        "env.obs_mode=state",
        "env.max_episode_steps=20",
    ]
    kept = tmp_path / "kept.h5"
    run_recipe(tmp_path / "run", *common, f"output.path={kept}", "episodes.only_successful=false")
    td, meta = read_trajectories(kept)
    assert len(meta) == 2 and not any(m["solved"] for m in meta)
    for index in range(2):  # the env still reports its own flags, truncation at step 20 included
        rows = td[td["episode"] == index]
        assert rows["next", "truncated"].squeeze(-1).nonzero().flatten().tolist()[0] == 19
    assert [m["scene_id"] for m in meta] == [None, None]
    assert [m["map_file"] for m in meta] == [None, None]
    assert td["observation"].ndim == 2
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["successes"] == 0 and summary["kept"] == 2
    assert all("time limit" in e["failure"] for e in summary["episodes"])
    # dropping every (failed) episode writes nothing and says so
    dropped = tmp_path / "dropped.h5"
    proc = run_recipe(tmp_path / "run2", *common, f"output.path={dropped}", check=False)
    assert proc.returncode != 0 and "none of the 2 episodes was kept" in proc.stderr
    assert not dropped.exists() and not list(tmp_path.glob(".dropped*"))


def test_config_errors_name_the_problem(tmp_path):
    utils = load_utils()
    maps = tmp_path / "maps"
    (maps / "train").mkdir(parents=True)
    (maps / "train" / "scene_003.pt").write_bytes(b"")
    existing = tmp_path / "old.json"
    existing.write_text("{}")
    cases = [
        (["env.env_id=PickCub-v1"], "not a registered ManiSkill task; did you mean"),
        (
            ["env.env_id=PlaceSphere-v1", "env.split=null", "episodes.scene_ids=null"],
            "no expert for",
        ),
        (["env.split=pretrain"], "env.split must be one of \\['ood', 'test', 'train', 'val'\\]"),
        (["env.env_id=PickCube-v1", "episodes.scene_ids=null"], "has no scene splits"),
        (["episodes.scene_ids=[3,100]"], "\\[100\\] are not scenes of split 'train'"),
        (["env.env_id=OutOfViewPick-v1", "episodes.scene_ids=[1]"], "\\[1\\] are not scenes"),
        (["env.control_mode=pd_ee_delta_pose"], "expert drives"),
        (["env.obs_mode=rgb+dept"], "not a ManiSkill observation mode"),
        (["episodes.num_episodes=0"], "num_episodes must be a positive int"),
        ([f"mapping.map_dir={maps}"], "no map file for scenes \\[5\\]"),
        ([f"mapping.map_dir={tmp_path / 'none'}"], "is not a folder"),
        (["mapping.map_file='{scene}.pt'"], "mapping.map_file"),
        ([f"output.path={tmp_path / 'old.h5'}"], "old.json exists"),
        ([f"output.path={tmp_path / 'x.hdf5'}"], "must name a .h5 file"),
    ]
    for overrides, match in cases:
        if not any(o.startswith("output.path=") for o in overrides):
            overrides = [f"output.path={tmp_path / 'new.h5'}", *overrides]
        with pytest.raises(utils.ConfigError, match=match):
            utils.check_config(tiny_cfg(*overrides))
    plan = utils.check_config(
        tiny_cfg(f"output.path={tmp_path / 'old.h5'}", "output.overwrite=true")
    )
    assert [plan.scene_of(i) for i in range(3)] == [3, 5, 3]
    assert plan.seeds == (0, 1) and plan.control_mode == "pd_joint_pos"
    plan = utils.check_config(
        tiny_cfg(f"output.path={tmp_path / 'new.h5'}", "episodes.scene_ids=null", "env.split=ood")
    )
    assert plan.scene_ids == tuple(range(20))


def test_one_run_per_output_and_a_killed_runs_hidden_files_are_removed(tmp_path):
    """Two runs of one output.path (from any run dirs) would replace each other's episodes: the
    second is refused while the first lives. The hidden recording of a run killed outright
    (kill -9) is removed by the next run of that output, and nothing else is."""
    from sbp_rl.run_lock import RunLock

    output = tmp_path / "demos" / "spp.h5"
    output.parent.mkdir()
    killed = [output.parent / f".spp.{'a' * 32}.tmp.{ext}" for ext in ("h5", "json")]
    other = output.parent / f".spp.partial.{'b' * 32}.tmp.h5"  # another output's recording
    for path in (*killed, other):
        path.write_bytes(b"x")
    with RunLock(output.parent, ".spp.h5.lock"):
        proc = run_recipe(tmp_path / "run", f"output.path={output}", check=False)
    assert proc.returncode != 0 and f"run dir {str(output.parent)!r} is in use" in proc.stderr
    assert all(p.exists() for p in killed)
    run_recipe(tmp_path / "run2", f"output.path={output}")
    assert not any(p.exists() for p in killed) and other.exists()
    assert output.is_file() and not (output.parent / ".spp.h5.lock").exists()


def test_sigterm_keeps_the_finished_episodes(tmp_path):
    output = tmp_path / "demos" / "cut.h5"
    proc = subprocess.Popen(
        [
            sys.executable,
            str(RECIPE),
            f"hydra.run.dir={tmp_path / 'run'}",
            "env.env_id=PickCube-v1",
            "env.split=null",
            "env.obs_mode=state",
            "episodes.num_episodes=10000",
            "episodes.only_successful=false",
            "logger.progress_bar=false",
            f"output.path={output}",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        deadline = time.monotonic() + 240
        # RecordEpisode rewrites its (temporary) JSON after every saved episode
        while not list(output.parent.glob(".cut.*.tmp.json")) and proc.poll() is None:
            assert time.monotonic() < deadline, "no episode was saved"
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, stderr[-2000:]
    assert sorted(p.name for p in output.parent.iterdir()) == ["cut.partial.h5", "cut.partial.json"]
    td, meta = read_trajectories(output.with_suffix(".partial.h5"))
    header = json.loads(output.with_suffix(".partial.json").read_text())["collect_demos"]
    assert not header["complete"] and header["kept"] == len(meta) >= 1
    assert [m["episode_seed"] for m in meta] == list(range(len(meta)))
    assert len(td) == sum(m["elapsed_steps"] for m in meta)


def test_a_second_interrupted_run_keeps_the_first_ones_episodes(tmp_path):
    """Each interrupted run's partial output gets a free name: none overwrites another's."""
    partial_path = load_utils().partial_path
    output = tmp_path / "demos.h5"
    first = partial_path(output)
    assert first.name == "demos.partial.h5"
    first.with_suffix(".json").write_text("{}")  # either file of the pair holds the name
    second = partial_path(output)
    assert second.name == "demos.partial-2.h5"
    second.write_bytes(b"")
    assert partial_path(output).name == "demos.partial-3.h5"
