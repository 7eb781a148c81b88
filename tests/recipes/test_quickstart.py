"""The main job's stage logic, without running it: commands the recipes accept, skip / resume / redo
markers, the map layout, and failures that name their stage."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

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
    maps = Q.map_stages(cfg, out, "python")
    ppo = Q.ppo_stages(cfg, out, "python", "{split}/scene_{scene_id:03d}.pt")
    return [*maps, *ppo, Q.evaluate_stage(cfg, out, "python", [s.run_dir for s in ppo])]


def test_every_stage_command_composes_with_its_recipe_config(tmp_path):
    stages = all_stages(config(), tmp_path)
    assert [s.name for s in stages] == [
        "maps_train",
        "maps_ood",
        "ppo_stage1",
        "ppo_stage2",
        "evaluate",
    ]
    for stage in stages:
        script = Path(stage.command[1])
        assert script.is_file(), script
        overrides = [o for o in stage.command[2:] if not o.startswith("hydra.")]
        with initialize_config_dir(str(script.parent), version_base="1.3"):
            cfg = compose("config", overrides=overrides)  # an unknown key would raise here
        assert all(Path(p).is_relative_to(tmp_path) for p in stage.outputs)
        if stage.name == "ppo_stage2":
            assert cfg.mapping.map_file == "{split}/scene_{scene_id:03d}.pt"
            assert cfg.mapping.map_dir == str(tmp_path / "maps")
            assert list(cfg.mapping.grid.resolutions) == [0.2, 0.1]
            assert cfg.curriculum.init_from == str(tmp_path / "ppo_stage1" / "checkpoints")
            assert cfg.env.kwargs.scene_id == 0 and cfg.eval.random_baseline
        if stage.name == "maps_ood":
            assert cfg.decoder.load == str(tmp_path / "build_maps_train" / "decoder.pt")
            assert list(cfg.scenes.new_ids) == [0] and cfg.env.split == "ood"


def test_scene_must_be_mapped(tmp_path):
    with pytest.raises(ValueError, match="must hold scene_id=5"):
        Q.map_stages(config("scene_id=5"), tmp_path, "python")


def test_every_scene_variant(tmp_path):
    cfg = config("scene_id=null", "maps.pretrain_ids=[0,1]")
    assert Q.scene_ids(cfg) == {"train": list(range(100)), "ood": list(range(20))}
    train, ood = Q.map_stages(cfg, tmp_path, "python")
    assert f"scenes.new_ids=[{','.join(map(str, range(2, 100)))}]" in train.command
    assert f"scenes.new_ids=[{','.join(map(str, range(20)))}]" in ood.command
    stage1, _ = Q.ppo_stages(cfg, tmp_path, "python", None)
    assert not any("scene_id" in o for o in stage1.command)


def test_user_overrides_come_last_and_per_stage(tmp_path):
    cfg = config(
        "ppo.overrides=['collector.backend=single']", "ppo.stage2.overrides=['mapping.mode=online']"
    )
    stage1, stage2 = Q.ppo_stages(cfg, tmp_path, "python", None)
    assert stage1.command[-1] == "collector.backend=single"
    assert "mapping.mode=online" not in stage1.command
    assert stage2.command[-2:] == ("collector.backend=single", "mapping.mode=online")


def test_map_files_are_found_or_named(tmp_path):
    scenes = {"train": [0], "ood": [0]}
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "scene_000.pt").write_text("")
    with pytest.raises(Q.StageError, match="missing map files .*ood/scene_000.pt"):
        Q.map_file_pattern(tmp_path, scenes)
    (tmp_path / "ood").mkdir()
    (tmp_path / "ood" / "scene_000.pt").write_text("")
    assert Q.map_file_pattern(tmp_path, scenes) == "{split}/scene_{scene_id:03d}.pt"


def fake_stage(tmp_path: Path, code: str, resumable: bool = False) -> object:
    run_dir = tmp_path / "stage"
    out = run_dir / "out.txt"
    script = f"import pathlib; p = pathlib.Path({str(out)!r}); {code}"
    return Q.Stage(
        "fake", "a test stage", (sys.executable, "-c", script), run_dir, (out,), resumable
    )


def test_finished_stages_are_skipped_and_changed_ones_redone(tmp_path):
    log = tmp_path / "fake.log"
    stage = fake_stage(tmp_path, "p.write_text(p.read_text() + 'x' if p.exists() else 'x')")
    key = stage.key("upstream-a")
    assert Q.run_stage(stage, key, log) > 0
    assert Q.is_done(stage, key)
    assert Q.run_stage(stage, key, log) == 0.0  # skipped: nothing ran
    assert stage.outputs[0].read_text() == "x"
    other = stage.key("upstream-b")  # an earlier stage changed: this one starts afresh
    assert other != key and not Q.is_done(stage, other)
    Q.run_stage(stage, other, log)
    assert stage.outputs[0].read_text() == "x"
    stage.outputs[0].unlink()  # a lost output is not a finished stage
    assert not Q.is_done(stage, other)


def test_interrupted_resumable_stage_continues_in_its_folder(tmp_path):
    stage = fake_stage(tmp_path, "p.write_text(p.read_text() + 'x' if p.exists() else 'x')", True)
    key = stage.key()
    stage.run_dir.mkdir()
    (stage.run_dir / Q.MARKER).write_text(json.dumps({"key": key, "done": False}))
    stage.outputs[0].write_text("partial-")
    Q.run_stage(stage, key, tmp_path / "fake.log")
    assert stage.outputs[0].read_text() == "partial-x"


def test_failing_stage_is_named_with_its_log(tmp_path):
    log = tmp_path / "fake.log"
    stage = fake_stage(tmp_path, "print('something broke'); raise SystemExit(3)")
    with pytest.raises(Q.StageError, match=r"stage fake failed \(exit code 3\); log: .*fake.log"):
        Q.run_stage(stage, stage.key(), log)
    assert not Q.is_done(stage, stage.key())
    quiet = fake_stage(tmp_path, "pass")  # exits 0 but leaves no output
    with pytest.raises(Q.StageError, match="stage fake failed \\(missing outputs"):
        Q.run_stage(quiet, quiet.key(), log)


def test_summary_reads_policy_and_random_figures(tmp_path):
    path = tmp_path / "eval.json"
    data = {"eval/id/reward": 5.0, "eval/id/success_once": 0.1, "eval/id/random/reward": 1.0}
    path.write_text(json.dumps({**data, "eval/id/random/success_once": 0.0}))
    figures = Q.summarize(path)
    assert figures == {
        "ER ID policy": 5.0,
        "SR ID policy": 0.1,
        "ER ID random": 1.0,
        "SR ID random": 0.0,
    }
