"""The evaluate recipe: tables from synthetic eval.json files, errors, and one real eval-only call."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from sbp_rl.curves import collect_curves, curve_panels
from sbp_rl.train.eval_files import EvalFileError, Result, read_eval_json
from sbp_rl.train.tables import aggregate, format_tables

ROOT = Path(__file__).resolve().parents[2]
RECIPE_DIR = ROOT / "recipes" / "evaluate"


def load_utils():
    spec = importlib.util.spec_from_file_location("evaluate_utils", RECIPE_DIR / "utils.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


U = load_utils()
TASK_A, TASK_B = "SequentialPickPlace-v1", "OutOfViewPick-v1"


def metrics(sr: float, er: float, splits=("id", "ood"), random: tuple[float, float] | None = None):
    out = {}
    for split in splits:
        values = {"success_once": sr, "success_at_end": sr / 2, "reward": er, "episodes": 4}
        values["reward_per_step"] = er  # the ER column
        out.update({f"eval/{split}/{k}": v for k, v in values.items()})
        if random is not None:
            rnd = {"success_once": random[0], "success_at_end": 0.0, "reward": random[1]}
            rnd["reward_per_step"] = random[1]
            out.update({f"eval/{split}/random/{k}": v for k, v in {**rnd, "episodes": 4}.items()})
    return out


def make_run(folder: Path, method: str | None, task: str | None, data: dict, **extra) -> Path:
    folder.mkdir(parents=True)
    payload = {**({"method": method} if method else {}), **({"task": task} if task else {})}
    payload.update(data, collected_frames=100, **extra)
    (folder / "eval.json").write_text(json.dumps(payload))
    return folder


def results_of(*folders: Path, **kw):
    specs = U.expand_runs([str(f) for f in folders], None, Path("/"))
    out = []
    for spec in specs:
        loc = U.locate(spec)
        out.append(read_eval_json(loc.eval_json, config=U.run_config(loc), **kw))
    return out


def table_rows(markdown: str, title: str) -> dict[str, list[str]]:
    block = markdown.split(f"### {title}")[1].split("###")[0]
    rows = [line.strip("|").split(" | ") for line in block.splitlines() if line.startswith("| ")]
    return {r[0].strip(): [c.strip() for c in r[1:]] for r in rows}


def test_layout_rows_columns_and_missing_cells(tmp_path):
    runs = [
        make_run(tmp_path / "a", "Image-RL", TASK_A, metrics(0.25, 3.0, random=(0.0, 1.0))),
        make_run(tmp_path / "b", "Map-RL (offline)", TASK_A, metrics(0.5, 5.0, splits=("id",))),
        make_run(tmp_path / "c", "Map-RL (online)", TASK_B, metrics(1.0, 7.5)),
        make_run(tmp_path / "d", "Map-BC", TASK_A, metrics(0.1, 2.0)),
    ]
    cells = aggregate(results_of(*runs))
    md = format_tables(cells, tasks=[TASK_B, TASK_A])

    rl = table_rows(md, "Table II: reinforcement learning")
    head = rl["Method"]
    assert head[:4] == [
        f"{TASK_B} SR ID",
        f"{TASK_B} SR OOD",
        f"{TASK_B} ER ID",
        f"{TASK_B} ER OOD",
    ]
    assert head[4:] == [
        f"{TASK_A} SR ID",
        f"{TASK_A} SR OOD",
        f"{TASK_A} ER ID",
        f"{TASK_A} ER OOD",
    ]
    assert list(rl)[1:] == [
        "---",
        "Privileged state",
        "No map",
        "Image-RL",
        "Map-RL (offline)",
        "Map-RL (online)",
        "Random policy",
    ]
    assert rl["Image-RL"] == ["-", "-", "-", "-", "25.0", "25.0", "3.00", "3.00"]
    assert rl["Map-RL (offline)"][4:] == ["50.0", "-", "5.00", "-"]  # no OOD evaluation
    assert rl["Map-RL (online)"] == ["100.0", "100.0", "7.50", "7.50", "-", "-", "-", "-"]
    assert rl["Random policy"][4:] == ["0.0", "0.0", "1.00", "1.00"]

    bc = table_rows(md, "Table I: behaviour cloning")
    assert list(bc)[2:] == [
        "Map-BC",
        "Image-BC",
        "Point Cloud",
        "Uplifted",
        "Proprio-BC",
    ]  # no random
    assert bc["Map-BC"] == ["10.0", "10.0", "2.00", "2.00"]
    assert bc["Uplifted"] == ["-"] * 4
    assert md.index("Table I") < md.index("Table II")


def test_seeds_pool_into_mean_and_std(tmp_path):
    runs = [
        make_run(tmp_path / f"s{i}", "Map-RL (online)", TASK_A, metrics(sr, er, random=(0.0, rnd)))
        for i, (sr, er, rnd) in enumerate([(0.5, 4.0, 1.0), (0.7, 6.0, 1.00001), (0.6, 5.0, 1.0)])
    ]
    cells = aggregate(results_of(*runs))
    sr = next(c for c in cells if (c.method, c.split, c.metric) == ("Map-RL (online)", "id", "sr"))
    assert sr.values == (0.5, 0.7, 0.6)
    torch.testing.assert_close(sr.mean, 0.6)
    torch.testing.assert_close(sr.std, 0.1)
    rl = table_rows(format_tables(cells), "Table II: reinforcement learning")
    assert rl["Map-RL (online)"] == ["60.0 ± 10.0", "60.0 ± 10.0", "5.00 ± 1.00", "5.00 ± 1.00"]
    # three equal random baselines (same eval seeds, simulation noise) are one measurement
    assert rl["Random policy"] == ["0.0", "0.0", "1.00", "1.00"]
    assert rl["Image-RL"] == ["-"] * 4
    other = make_run(tmp_path / "s3", "Image-RL", TASK_A, metrics(0.0, 1.0, random=(0.0, 3.0)))
    rl = table_rows(
        format_tables(aggregate(results_of(*runs, other))), "Table II: reinforcement learning"
    )
    assert rl["Random policy"] == ["0.0 ± 0.0", "0.0 ± 0.0", "2.00 ± 1.41", "2.00 ± 1.41"]


def test_success_at_end_as_sr(tmp_path):
    run = make_run(tmp_path / "a", "Image-RL", TASK_A, metrics(0.5, 3.0))
    cells = aggregate(results_of(run), sr_metric="success_at_end")
    rl = table_rows(format_tables(cells), "Table II: reinforcement learning")
    assert rl["Image-RL"][:2] == ["25.0", "25.0"]
    with pytest.raises(ValueError, match="metrics.sr must be one of"):
        aggregate(results_of(run), sr_metric="reward_sum")


def test_method_and_task_from_the_run_config(tmp_path):
    run = make_run(tmp_path / "a", None, None, metrics(0.0, 2.0))
    (run / ".hydra").mkdir()
    (run / ".hydra" / "config.yaml").write_text(
        "curriculum: {stage: 2}\nmapping: {mode: offline}\nenv: {env_id: PickCube-v1}\n"
    )
    (result,) = results_of(run)
    assert (result.method, result.task) == ("Map-RL (offline)", "PickCube-v1")
    (override,) = results_of(run, method="Map-RL (online)", task="X-v1")
    assert (override.method, override.task) == ("Map-RL (online)", "X-v1")


@pytest.mark.parametrize(
    "drop, named",
    [
        ("method", "'method'"),
        ("eval/ood/reward", "'eval/ood/reward'"),
        ("eval/id/random/episodes", "'eval/id/random/episodes'"),
    ],
)
def test_eval_json_lacking_keys_is_named(tmp_path, drop, named):
    data = {"method": "Image-RL", "task": TASK_A, **metrics(0.0, 1.0, random=(0.0, 0.5))}
    del data[drop]
    path = tmp_path / "eval.json"
    path.write_text(json.dumps(data))
    with pytest.raises(EvalFileError, match=f"lacks the keys .*{named}") as err:
        read_eval_json(path)
    assert str(path) in str(err.value)


def test_eval_json_without_id_and_unknown_names(tmp_path):
    path = tmp_path / "eval.json"
    data = {"method": "Image-RL", "task": TASK_A, **metrics(0.0, 1.0, splits=("ood",))}
    path.write_text(json.dumps(data))
    with pytest.raises(EvalFileError, match=r"'eval/id/\*'"):
        read_eval_json(path)
    path.write_text(json.dumps({**data, **metrics(0.0, 1.0, splits=("id", "val"))}))
    with pytest.raises(EvalFileError, match="unknown evaluation names"):
        read_eval_json(path)
    path.write_text(json.dumps({**data, **metrics(0.0, 1.0), "method": "Dreamer"}))
    with pytest.raises(EvalFileError, match="unknown method 'Dreamer'"):
        read_eval_json(path)
    path.write_text("{not json")
    with pytest.raises(EvalFileError, match="not a readable eval.json"):
        read_eval_json(path)


def test_paths_that_are_not_runs(tmp_path):
    with pytest.raises(U.EvaluateError, match=r"runs\[0\]: .*missing' does not exist"):
        U.locate(U.expand_runs(["missing"], None, tmp_path)[0])
    (tmp_path / "empty").mkdir()
    with pytest.raises(U.EvaluateError, match=r"runs\[0\]: .*empty' is not a run dir"):
        U.locate(U.expand_runs(["empty"], None, tmp_path)[0])
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(U.EvaluateError, match="neither a run dir, a checkpoint"):
        U.locate(U.expand_runs(["notes.txt"], None, tmp_path)[0])
    with pytest.raises(U.EvaluateError, match="glob='nothing/\\*' matches no run dir"):
        U.expand_runs([], "nothing/*", tmp_path)
    with pytest.raises(U.EvaluateError, match=r"runs\[0\]: unknown keys \['seed'\]"):
        U.expand_runs([{"path": "a", "seed": 1}], None, tmp_path)
    with pytest.raises(U.EvaluateError, match="no runs to evaluate"):
        U.expand_runs([], None, tmp_path)


def test_checkpoint_paths_and_recipe_detection(tmp_path):
    from sbp_rl.checkpoint import checkpoint_path, save_checkpoint

    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "hydra.yaml").write_text("hydra:\n  job:\n    name: bc\n")
    ckpt = checkpoint_path(run / "checkpoints", 3)
    save_checkpoint(ckpt, {"config": {"data": {}}})
    for given in (run, run / "checkpoints", ckpt):
        loc = U.locate(U.expand_runs([str(given)], None, tmp_path)[0])
        assert (loc.run_dir, loc.checkpoint, loc.eval_json) == (run, ckpt, None)
        assert U.detect_recipe(loc) == "bc"
    bare = tmp_path / "bare"
    save_checkpoint(checkpoint_path(bare, 1), {"config": {"curriculum": {"stage": 1}}})
    loc = U.locate(U.expand_runs([str(bare)], None, tmp_path)[0])
    assert loc.run_dir is None and U.detect_recipe(loc) == "ppo"
    junk = tmp_path / "junk"
    (junk / "checkpoints").mkdir(parents=True)
    (junk / "checkpoints" / "checkpoint_000000001.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(U.EvaluateError, match=r"runs\[0\]: .*checkpoint_000000001.pt"):
        U.detect_recipe(U.locate(U.expand_runs([str(junk)], None, tmp_path)[0]))
    cmd = U.eval_command("ppo", loc.checkpoint, tmp_path / "o", ["eval.seeds=[1]"], "py")
    assert cmd[1] == str(ROOT / "recipes" / "ppo" / "ppo.py")
    assert cmd[2:] == [
        f"eval.checkpoint='{loc.checkpoint}'",
        f"hydra.run.dir='{tmp_path / 'o'}'",
        "eval.seeds=[1]",
    ]


def test_failed_eval_only_run_names_the_run(tmp_path):
    from sbp_rl.checkpoint import checkpoint_path, save_checkpoint

    save_checkpoint(checkpoint_path(tmp_path / "ck", 1), {"config": {"curriculum": {}}})
    loc = U.locate(U.expand_runs(["ck"], None, tmp_path)[0])
    failing = tmp_path / "fail.sh"
    failing.write_text("#!/bin/sh\necho broken recipe\nexit 3\n")
    failing.chmod(0o755)
    with pytest.raises(U.EvaluateError, match=r"runs\[0\]: eval-only run of ppo .*exit code 3"):
        U.reevaluate(loc, tmp_path / "out", python=str(failing))
    assert "broken recipe" in (tmp_path / "out" / "eval_only.log").read_text()


def run_evaluate(run_dir: Path, *overrides: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(RECIPE_DIR / "evaluate.py"), f"hydra.run.dir={run_dir}", *overrides],
        capture_output=True,
        text=True,
        timeout=300,
    )


def write_log(run: Path, recipe: str, metric: str, rows) -> None:
    path = run / f"{recipe}_logging" / "exp" / "scalars" / f"{metric}.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{step},{value}\n" for step, value in rows))


def test_curves_group_runs_like_the_tables(tmp_path):
    """Seeds of a method pool into one row; the training curve is the recipe's own metric; a run
    without logs is left out; several tasks name each row's task."""
    runs = []
    for i, sr in enumerate((0.2, 0.4)):
        run = make_run(tmp_path / f"seed{i}", "Map-RL (offline)", TASK_A, metrics(sr, 4.0))
        write_log(run, "ppo", "train/reward", [(2000, 1.0 + i), (4000, 2.0 + i)])
        write_log(run, "ppo", "eval/id/success_once", [(4000, sr)])
        runs.append(run)
    bc = make_run(tmp_path / "bc", "Map-BC", TASK_A, metrics(0.5, 3.0))
    write_log(bc, "bc", "train/loss_act", [(10, 0.9), (20, 0.5)])
    runs.append(bc)
    runs.append(make_run(tmp_path / "bare", "Image-RL", TASK_A, metrics(0.1, 2.0)))
    located = [U.locate(s) for s in U.expand_runs([str(r) for r in runs], None, Path("/"))]
    results = [read_eval_json(loc.eval_json, config=None) for loc in located]
    curves, recipes = collect_curves([loc.run_dir for loc in located], results)
    assert sorted(curves) == ["Map-BC", "Map-RL (offline)"] and sorted(recipes) == [
        "bc",
        "ppo",
        "ppo",
    ]
    assert curves["Map-RL (offline)"]["train"] == [
        [(2000, 1.0), (4000, 2.0)],
        [(2000, 2.0), (4000, 3.0)],
    ]
    assert curves["Map-RL (offline)"]["sr_id"] == [[(4000, 0.2)], [(4000, 0.4)]]
    assert curves["Map-BC"]["train"] == [[(10, 0.9), (20, 0.5)]]
    panels, xlabel = curve_panels(recipes)
    assert panels["train"] == "training: reward (PPO) / loss (BC)" and "steps" in xlabel
    assert curve_panels(["ppo"]) == ({**panels, "train": "training reward"}, "frames")
    results[2] = Result(results[2].source, "Map-BC", TASK_B, results[2].metrics)
    assert (
        "Map-BC (OutOfViewPick-v1)" in collect_curves([loc.run_dir for loc in located], results)[0]
    )


def test_recipe_writes_tables_results_and_figure(tmp_path):
    for i, sr in enumerate((0.2, 0.4)):
        run = make_run(tmp_path / "runs" / f"seed{i}", "Map-RL (offline)", TASK_A, metrics(sr, 4.0))
        write_log(run, "ppo", "eval/id/success_once", [(2000, sr / 2), (4000, sr)])
    make_run(tmp_path / "img", "Image-RL", TASK_A, metrics(0.1, 2.0, random=(0.0, 1.0)))
    out = tmp_path / "report"
    proc = run_evaluate(out, f"glob={tmp_path}/runs/*", f"runs=[{tmp_path}/img]")
    assert proc.returncode == 0, proc.stderr[-2000:]
    tables = (out / "tables.md").read_text()
    assert tables in proc.stdout and f"figure: {out / 'bars.png'}" in proc.stdout
    rl = table_rows(tables, "Table II: reinforcement learning")
    assert rl["Map-RL (offline)"] == ["30.0 ± 14.1", "30.0 ± 14.1", "4.00 ± 0.00", "4.00 ± 0.00"]
    results = json.loads((out / "results.json").read_text())
    assert [r["method"] for r in results["runs"]] == ["Image-RL", *["Map-RL (offline)"] * 2]
    assert not any(r["reevaluated"] for r in results["runs"])
    cell = next(c for c in results["cells"] if c["method"] == "Map-RL (offline)")
    assert cell["n"] == 2 and cell["values"] == [0.2, 0.4]
    assert (out / "bars.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"curves: {out / 'curves.png'}" in proc.stdout
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.glob(".*tmp*")), "no temporary files left behind"

    bad = make_run(tmp_path / "bad", "Image-RL", TASK_A, {"eval/id/reward": 1.0})
    proc = run_evaluate(tmp_path / "report2", f"runs=[{bad}]")
    assert proc.returncode != 0
    assert "eval/id/success_once" in proc.stderr and str(bad / "eval.json") in proc.stderr
    assert not (tmp_path / "report2" / "tables.md").exists()


PPO_TINY = [
    "env.env_id=SequentialPickPlace-v1",
    "env.obs_mode=state_dict",
    "env.split=train",
    "env.max_episode_steps=10",
    "collector.total_frames=20",
    "collector.frames_per_batch=20",
    "loss.mini_batch_size=10",
    "loss.ppo_epochs=1",
    "model.hidden_dim=16",
    "model.num_layers=1",
    "model.task_embedding.dim=4",
    "eval.at_end=false",
    "logger.backend=",
    "logger.progress_bar=false",
]
"""A PPO stage-1 run of one 20-frame batch that leaves a checkpoint and no eval.json."""


@pytest.mark.maniskill
def test_run_without_eval_json_is_evaluated_by_its_recipe(tmp_path):
    train = tmp_path / "ppo_run"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "ppo" / "ppo.py"), f"hydra.run.dir={train}"]
        + PPO_TINY,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert not (train / "eval.json").exists()
    out = tmp_path / "report"
    proc = run_evaluate(
        out,
        f"runs=[{train}]",
        "eval_overrides=['eval.seeds=[7]','eval.episodes_per_seed=1','eval.ood_split=null',"
        "'eval.random_baseline=true']",
    )
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-3000:]
    (run,) = json.loads((out / "results.json").read_text())["runs"]
    assert run["reevaluated"] and run["method"] == "No map" and run["task"] == TASK_A
    assert run["eval_json"] == str(out / "reevaluated" / "00_ppo_run" / "eval.json")
    assert run["metrics"]["eval/id/episodes"] == 1
    assert "eval/id/random/reward" in run["metrics"] and "eval/ood/reward" not in run["metrics"]
    rl = table_rows((out / "tables.md").read_text(), "Table II: reinforcement learning")
    assert rl["No map"][1] == "-" and rl["No map"][2] != "-"  # proprioception only: not Image-RL
