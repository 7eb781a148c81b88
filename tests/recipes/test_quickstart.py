"""The main job's stage logic, without running it: commands the recipes accept, skip / resume / redo
markers, the map layout, and failures that name their stage."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from sbp_rl.train import stages as st
from sbp_rl.train import study

ROOT = Path(__file__).resolve().parents[2]
RECIPES = ROOT / "recipes"


def load_quickstart():
    spec = importlib.util.spec_from_file_location(
        "quickstart", RECIPES / "quickstart" / "quickstart.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


Q = load_quickstart()


def config(*overrides: str):
    with initialize_config_dir(str(RECIPES / "quickstart"), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def all_stages(cfg, out: Path):
    return [*Q.all_map_stages(cfg, out, "python"), *Q.ppo_stages(cfg, out, "python")]


def compose_stage(stage):
    script = Path(stage.command[1])
    assert script.is_file(), script
    overrides = [o for o in stage.command[2:] if not o.startswith("hydra.")]
    with initialize_config_dir(str(script.parent), version_base="1.3"):
        return compose("config", overrides=overrides)  # an unknown key would raise here


def test_every_stage_command_composes_with_its_recipe_config(tmp_path):
    stages = all_stages(config(), tmp_path)
    names = [s.name for s in stages]
    assert names == [
        "maps_train",
        "maps_val",
        "maps_test",
        "oracle/maps_train",
        "oracle/maps_val",
        "oracle/maps_test",
        "seed_0/stage1",
        "seed_0/no_map",
        "seed_0/test/no_map",
        "seed_0/map_offline",
        "seed_0/test/map_offline",
        "seed_0/oracle_map",
        "seed_0/test/oracle_map",
    ]
    maps = ("maps_train", "maps_val", "maps_test")
    for stage in stages:
        cfg = compose_stage(stage)
        assert all(Path(p).is_relative_to(tmp_path) for p in stage.outputs)
        if stage.name == "seed_0/map_offline":
            assert cfg.mapping.mode == "offline" and cfg.curriculum.stage == 2
            assert cfg.mapping.encoder.type == "efficientnet_lite0"  # the default: real perception
            assert cfg.mapping.map_dir == str(tmp_path / "maps")
            assert list(cfg.mapping.grid.resolutions) == [0.2, 0.1]
            assert cfg.curriculum.init_from == str(tmp_path / "seed_0" / "stage1" / "checkpoints")
            assert cfg.env.env_id == "TabletopReach-v1" and not cfg.eval.random_baseline
            assert cfg.env.split == "train" and cfg.eval.ood_split == "val"  # never test
            assert cfg.eval.video  # Map-RL's episodes are recorded
            # ... which changes no result: a finished stage of a job without videos is kept
            plain = tuple(a for a in stage.command if not a.startswith("eval.video="))
            assert len(plain) < len(stage.command)
            assert dataclasses.replace(stage, command=plain).key("x") == stage.key("x")
            assert stage.after == (*maps, "seed_0/stage1")
        if stage.name == "seed_0/oracle_map":  # the same run over the oracle's maps
            assert cfg.mapping.encoder.type == "oracle" and cfg.curriculum.stage == 2
            assert cfg.mapping.map_dir == str(tmp_path / "oracle" / "maps")
            oracle_decoder = tmp_path / "oracle" / "build_maps_train" / "decoder.pt"
            assert cfg.mapping.decoder.path == str(oracle_decoder)
            assert stage.after == tuple(f"oracle/{m}" for m in maps) + ("seed_0/stage1",)
        if stage.name == "seed_0/no_map":  # stage 1 continued from its newest checkpoint
            assert not cfg.eval.video
            assert stage.seed_checkpoint == tmp_path / "seed_0" / "stage1" / "checkpoints"
            assert cfg.collector.total_frames == 30_000 and cfg.checkpoint.resume
        if stage.name.startswith("seed_0/test/"):  # the final policy, once, on the test scenes
            run = stage.name.rsplit("/", 1)[-1]
            assert cfg.eval.checkpoint == str(tmp_path / "seed_0" / run / "checkpoints")
            assert cfg.eval.ood_split == "test" and not cfg.eval.video
            assert cfg.eval.random_baseline == (run == "no_map")
            assert stage.after[-1] == f"seed_0/{run}"
            assert stage.run_dir == tmp_path / "seed_0" / "test" / run
        if stage.name == "maps_val":
            assert cfg.decoder.load == str(tmp_path / "build_maps_train" / "decoder.pt")
            assert list(cfg.scenes.new_ids) == list(range(20)) and cfg.env.split == "val"
            assert cfg.encoder.name == "efficientnet_lite0"
        if stage.name == "oracle/maps_test":
            assert cfg.encoder.name == "oracle" and cfg.env.split == "test"
            assert cfg.output.maps_dir == str(tmp_path / "oracle" / "maps")


def test_the_study_runs_every_method_per_seed_with_the_same_ppo_and_perception(tmp_path):
    with initialize_config_dir(str(RECIPES / "quickstart"), version_base="1.3"):
        cfg = compose("rl_study")
    stages = all_stages(cfg, tmp_path)
    per_seed = [s.name.split("/", 1)[1] for s in stages if s.name.startswith("seed_0/")]
    assert per_seed == [  # each run's test evaluation right after it: a part reports it
        "stage1",
        "test/stage1",
        "no_map",
        "test/no_map",
        "map_offline",
        "test/map_offline",
        "test/token_follower",
        "test/map_online",
        "test/displaced_offline",
        "test/displaced_online",
        "paper_token",
        "test/paper_token",
        "oracle_map",
        "test/oracle_map",
    ]
    assert [s.name for s in stages].count("privileged") == 1
    ppo = [s for s in stages if "maps_" not in s.name]
    trained = {s.name: compose_stage(s) for s in ppo if "eval.checkpoint" not in str(s.command)}
    shared = (
        "optim",
        "loss",
        "env.control_mode",
        "env.obs_mode",
        "model.image",
        "model.use_image",
        "model.hidden_dim",
        "model.num_layers",
    )
    first = trained["seed_0/stage1"]
    for name, cfg_run in trained.items():
        if name == "privileged":  # the task's full state, no image: the ceiling
            continue
        for key in shared:
            assert OmegaConf.select(cfg_run, key) == OmegaConf.select(first, key), key
    # the paper's curriculum: every run sees the wrist image through the frozen backbone
    assert first.model.use_image and first.model.image.type == "efficientnet_lite0"
    assert "extra/red_cube_pose" in trained["privileged"].model.state_keys
    assert trained["privileged"].env.obs_mode == "state_dict"  # rgb modes leave the poses out
    assert not trained["privileged"].model.use_image
    assert "extra/red_cube_pose" not in trained["seed_1/no_map"].model.state_keys
    paper_token, heads = trained["seed_1/paper_token"], trained["seed_1/map_offline"]
    assert paper_token.model.map_token.centroids == 0 and heads.model.map_token.centroids == 2
    assert paper_token.model.map_token.centroid_origin is None
    assert Q.row_names(cfg)["no_map"] == "Image-RL, continued"
    online = next(s for s in stages if s.name == "seed_2/test/displaced_online")
    assert "+env.kwargs.displacement=[0.05,0.15]" in online.command
    assert "mapping.mode=online" in online.command and "eval.ood_split=test" in online.command
    assert online.after[-1] == "seed_2/map_offline"


def test_methods_are_checked(tmp_path):
    with pytest.raises(ValueError, match="unknown \\['mapless'\\]"):
        Q.ppo_stages(config("methods=[mapless]"), tmp_path, "python")
    with pytest.raises(ValueError, match="map_online evaluates the map_offline policy"):
        Q.ppo_stages(config("methods=[no_map,map_online]"), tmp_path, "python")
    with pytest.raises(ValueError, match="oracle_map compares the oracle's maps"):
        Q.ppo_stages(config("maps.encoder=oracle"), tmp_path, "python")
    with pytest.raises(ValueError, match="must be two held-out splits"):
        Q.ppo_stages(config("splits.val=test"), tmp_path, "python")


def test_scene_must_be_mapped(tmp_path):
    with pytest.raises(ValueError, match="must hold scene_id=5"):
        Q.all_map_stages(config("scene_id=5"), tmp_path, "python")


def test_user_overrides_come_last(tmp_path):
    cfg = config("ppo.overrides=['collector.backend=single']")
    for stage in Q.ppo_stages(cfg, tmp_path, "python"):
        if "/test/" in stage.name:  # an evaluation takes its checkpoint's config, refuses others
            assert "collector.backend=single" not in stage.command
        else:
            assert stage.command[-1] == "collector.backend=single"


def test_map_files_are_found_or_named(tmp_path):
    scenes = {"train": [0], "test": [0]}
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "scene_000.pt").write_text("")
    with pytest.raises(st.StageError, match="missing map files .*test/scene_000.pt"):
        study.map_file_pattern(tmp_path, scenes)
    (tmp_path / "test").mkdir()
    (tmp_path / "test" / "scene_000.pt").write_text("")
    assert study.map_file_pattern(tmp_path, scenes) == "{split}/scene_{scene_id:03d}.pt"


def fake_stage(tmp_path: Path, code: str, resumable: bool = False) -> object:
    run_dir = tmp_path / "stage"
    out = run_dir / "out.txt"
    script = f"import pathlib; p = pathlib.Path({str(out)!r}); {code}"
    return st.Stage(
        "fake", "a test stage", (sys.executable, "-c", script), run_dir, (out,), resumable
    )


def test_finished_stages_are_skipped_and_changed_ones_redone(tmp_path):
    log = tmp_path / "fake.log"
    stage = fake_stage(tmp_path, "p.write_text(p.read_text() + 'x' if p.exists() else 'x')")
    key = stage.key("upstream-a")
    assert st.run_stage(stage, key, log) > 0
    assert st.is_done(stage, key)
    assert st.run_stage(stage, key, log) == 0.0  # skipped: nothing ran
    assert stage.outputs[0].read_text() == "x"
    other = stage.key("upstream-b")  # an earlier stage changed: this one starts afresh
    assert other != key and not st.is_done(stage, other)
    st.run_stage(stage, other, log)
    assert stage.outputs[0].read_text() == "x"
    stage.outputs[0].unlink()  # a lost output is not a finished stage
    assert not st.is_done(stage, other)


def test_a_job_moved_to_another_folder_keeps_its_stage_keys(tmp_path):
    """Paths under the job's folder and the recipes' folder count relative to them: a job
    copied elsewhere (another checkout, a results archive) skips what it had finished; any
    other path is part of the key."""

    def stage(root: Path, data: str = "/data/a") -> st.Stage:
        command = (sys.executable, st.recipe("ppo"), f"mapping.map_dir={root / 'maps'}", data)
        return st.Stage("s", "a stage", command, root / "s", ())

    a, b = tmp_path / "a", tmp_path / "b"
    assert stage(a).key("u", a) == stage(b).key("u", b)
    assert stage(a).key("u", a) != stage(a, "/data/b").key("u", a)
    assert stage(a).key("u") != stage(b).key("u")  # no job folder given: absolute paths


def test_interrupted_resumable_stage_continues_in_its_folder(tmp_path):
    stage = fake_stage(tmp_path, "p.write_text(p.read_text() + 'x' if p.exists() else 'x')", True)
    key = stage.key()
    stage.run_dir.mkdir()
    (stage.run_dir / st.MARKER).write_text(json.dumps({"key": key, "done": False}))
    stage.outputs[0].write_text("partial-")
    st.run_stage(stage, key, tmp_path / "fake.log")
    assert stage.outputs[0].read_text() == "partial-x"


def test_failing_stage_is_named_with_its_log(tmp_path):
    log = tmp_path / "fake.log"
    stage = fake_stage(tmp_path, "print('something broke'); raise SystemExit(3)")
    with pytest.raises(st.StageError, match=r"stage fake failed \(exit code 3\); log: .*fake.log"):
        st.run_stage(stage, stage.key(), log)
    assert not st.is_done(stage, stage.key())
    quiet = fake_stage(tmp_path, "pass")  # exits 0 but leaves no output
    with pytest.raises(st.StageError, match="stage fake failed \\(missing outputs"):
        st.run_stage(quiet, quiet.key(), log)


def test_a_continued_run_starts_from_the_newest_checkpoint_of_the_one_it_continues(tmp_path):
    source = tmp_path / "stage1" / "checkpoints"
    source.mkdir(parents=True)
    for i in (1, 2):
        torch.save({"iteration": i}, source / f"checkpoint_{i:09d}.pt")
    stage = fake_stage(tmp_path, "p.write_text('x')")
    stage = st.Stage(**{**vars(stage), "seed_checkpoint": source})
    st.run_stage(stage, stage.key(), tmp_path / "fake.log")
    assert [p.name for p in (stage.run_dir / "checkpoints").iterdir()] == [
        "checkpoint_000000002.pt"
    ]


def write_eval(path: Path, sr: float, er: float, random: bool = False, n: int = 10) -> None:
    """An eval.json of ``n`` episodes per split: SR ``sr`` (its first successes), ER ``er``."""
    data, episodes = {}, {}
    for split in ("id", "ood"):
        data |= {f"eval/{split}/success_at_end": sr, f"eval/{split}/reward": 20 * er}
        data |= {f"eval/{split}/reward_per_step": er, f"eval/{split}/episodes": n}
        k = round(sr * n)
        episodes[split] = {
            "success_at_end": [1.0] * k + [0.0] * (n - k),
            "reward_per_step": [er] * n,
        }
        if random:
            data |= {f"eval/{split}/random/success_at_end": 0.0, f"eval/{split}/random/reward": 1.0}
            data |= {f"eval/{split}/random/episodes": n}
    data["episodes"] = episodes
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def test_stage_progress_shows_frames_from_the_logs_or_the_last_log_line(tmp_path, capsys):
    """The job is never silent while a stage runs (outside a terminal: a line per interval)."""
    cfg = config()
    stages = {s.name: s for s in Q.ppo_stages(cfg, tmp_path, "python")}
    stage = stages["seed_0/map_offline"]
    assert stage.frames == 20_000 and stages["seed_0/no_map"].frames == 30_000
    fps = stage.run_dir / "ppo_logging" / "x" / "scalars" / "time" / "fps.csv"
    fps.parent.mkdir(parents=True)
    fps.write_text("2000,150.0\n4000,151.0\n")
    log = tmp_path / "stage.log"
    log.write_text("fitting scene 3 / 20\rfitting scene 4 / 20\n")
    st.StageProgress(stage, log, interval=0.0)()
    maps = st.Stage("maps_ood", "maps", ("python",), tmp_path / "maps", ())
    st.StageProgress(maps, log, interval=0.0)()
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("    seed_0/map_offline, ") and lines[0].endswith(
        ": 4000 / 20000 frames"
    )
    assert lines[1].endswith(": fitting scene 4 / 20")

    def broken() -> None:
        raise ValueError("a half-written CSV line")

    code = "import time; time.sleep(2)"  # showing progress never ends the stage
    assert st._run_owned([sys.executable, "-c", code], None, None, broken) == 0


def test_report_has_the_results_shape_tables_and_curves(tmp_path):
    cfg = config(
        "seeds=[0,1]",
        "methods=[no_map,map_offline,oracle_map]",
        f"report_dir={tmp_path / 'docs'}",
        "ppo.stage1_frames=30000",
        "ppo.stage2_frames=40000",
    )
    out = tmp_path / "run"
    stages = Q.ppo_stages(cfg, out, "python")
    for seed in (0, 1):
        seed_dir = out / f"seed_{seed}"
        write_eval(seed_dir / "test" / "no_map" / "eval.json", 0.1 * seed, 0.1, random=True)
        write_eval(seed_dir / "test" / "map_offline" / "eval.json", 0.6 + 0.2 * seed, 0.45)
        write_eval(seed_dir / "test" / "oracle_map" / "eval.json", 0.9, 0.6)
        write_eval(seed_dir / "map_offline" / "eval.json", 0.3, 0.3)  # validation
        for run, frames in (("stage1", (10000, 20000)), ("map_offline", (10000,))):
            log = seed_dir / run / "ppo_logging" / "x" / "scalars" / "eval" / "id"
            log.mkdir(parents=True)
            (log / "reward_per_step.csv").write_text("".join(f"{f},{f / 1e4}\n" for f in frames))
    table = Q.write_report(cfg, out, stages, 12.5, "python recipes/quickstart/quickstart.py")
    data = json.loads((tmp_path / "docs" / "results.json").read_text())
    assert set(data) == {
        "task", "frames", "commit", "command", "wall_s", "methods", "validation", "splits"
    }  # fmt: skip
    assert data["task"] == "TabletopReach-v1" and data["frames"] == 70_000
    assert data["splits"] == {"ood": "test", "validation": "val"}
    names = ["No map", "Map-RL (offline)", "Oracle map (offline)", "Random policy"]
    assert list(data["methods"]) == names
    assert list(data["validation"]) == ["Map-RL (offline)"]  # the runs that have finished
    for entry in data["methods"].values():
        assert {"seeds", "sr_id", "sr_ood", "er_id", "er_ood", "sr_episodes_id"} <= set(entry)
        assert entry["seeds"] == [0, 1] and entry["episodes_id"] == [10, 10]
    mapped = data["methods"]["Map-RL (offline)"]
    assert mapped["sr_ood"] == [0.6, 0.8] and mapped["er_id"] == [0.45, 0.45]
    assert mapped["sr_episodes_ood"][1] == [1.0] * 8 + [0.0] * 2
    m, lo, hi = study.interval(mapped["sr_episodes_id"])
    assert (
        f"| Map-RL (offline) | 2 | 20 / 20 | {100 * m:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] |"
        in table
    )
    assert "| No map | 2 | 20 / 20 | 5.0 [0.0, 24.9] |" in table  # 1 / 20: never narrower than
    # the exact binomial interval, and inside [0, 1] where Student's t over 2 seeds gave 5 +- 64
    assert "Random policy | 2 | 20 / 20 | 0.0 [0.0, 16.8] | 0.0 [0.0, 16.8] | - | - |" in table
    test_part, val_part = table.split("## Validation")
    assert "SR test (%)" in test_part and "SR val (%)" in val_part
    assert "| Map-RL (offline) | 2 | 20 / 20 | 30.0" in val_part
    assert "val 6.3 cm at least" in test_part  # each split's distance to the training goals
    assert (tmp_path / "docs" / "curves.png").stat().st_size > 0
    curves = Q.curves(cfg, out, stages)["Map-RL (offline)"]["er_id"][0]
    assert curves == [(10000, 1.0), (20000, 2.0), (40000, 1.0)]  # stage 2 after the 30k of stage 1


@pytest.mark.parametrize("jobs", [1, 2])
@pytest.mark.parametrize("how", ["SIGKILL", "SIGINT"])
def test_a_killed_or_interrupted_job_ends_its_stage(tmp_path, how, jobs):
    """No orphan keeps writing a stage that a rerun would resume (stages one at a time, or two
    at once)."""
    import os
    import signal
    import subprocess
    import time

    pidfile = tmp_path / "stage.pid"
    sleeper = (
        f"import os, time; open({str(pidfile)!r}, 'w').write(str(os.getpid())); time.sleep(60)"
    )
    runner = (  # SIGINT raises KeyboardInterrupt even if the tests run in the background
        "import signal, sys\n"
        "from pathlib import Path\n"
        "from sbp_rl.train.stages import Stage, run_all\n"
        "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
        f"out = Path({str(tmp_path)!r})\n"
        f"stages = [Stage(n, n, (sys.executable, '-c', {sleeper!r}), out / n, ()) for n in 'ab']\n"
        f"run_all(stages[:{jobs}], out, out, {{}}, print, jobs={jobs})\n"
    )
    job = subprocess.Popen([sys.executable, "-c", runner])
    deadline = time.monotonic() + 60
    while not (pidfile.is_file() and pidfile.read_text()) and time.monotonic() < deadline:
        time.sleep(0.05)
    stage_pid = int(pidfile.read_text())
    job.send_signal(getattr(signal, how))
    job.wait(timeout=30)

    def alive(pid: int) -> bool:  # a zombie that no init reaps has ended too
        try:
            return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + 30
    while alive(stage_pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    if not alive(stage_pid):
        return
    os.kill(stage_pid, signal.SIGKILL)
    pytest.fail(f"the stage (pid {stage_pid}) outlived its job ({how})")


def test_an_interrupted_job_still_records_its_wall_clock_time(tmp_path):
    """A part that stops early (here its first stage fails at once) adds its time to
    quickstart.json, so that a report over several parts counts every one."""
    import subprocess

    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            str(RECIPES / "quickstart" / "quickstart.py"),
            "python=/bin/false",  # every stage's interpreter fails at once
            f"hydra.run.dir={run_dir}",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0 and "maps_train failed (exit code 1)" in proc.stderr
    summary = json.loads((run_dir / "quickstart.json").read_text())
    assert summary["wall_s"] > 0
