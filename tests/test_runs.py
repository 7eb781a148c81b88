"""sbp_rl.runs: config errors, paths, checkpoints, resume checks, seeds, loggers, tables."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from sbp_rl.checkpoint import checkpoint_path, save_checkpoint
from sbp_rl.errors import ConfigError
from sbp_rl.paths import resolve_path
from sbp_rl.runs import (
    check_resume,
    config_differences,
    derived_seed,
    make_logger,
    nested_key,
    resolve_checkpoint,
    resolve_device,
    write_json,
)
from sbp_rl.train.eval_files import eval_table, write_eval_json


def test_nested_key():
    assert nested_key("agent/qpos") == ("agent", "qpos")
    assert nested_key("/extra//scene_id/") == ("extra", "scene_id")
    assert nested_key("observation") == "observation"
    with pytest.raises(ConfigError, match="empty observation key"):
        nested_key("//")


def test_resolve_path_is_relative_to_the_launch_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_path("maps/a.pt") == tmp_path / "maps" / "a.pt"
    assert resolve_path(tmp_path / "x") == tmp_path / "x"
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert resolve_path("~/maps") == tmp_path / "home" / "maps"


def test_resolve_checkpoint_takes_a_file_or_a_folders_newest(tmp_path):
    for step in (2, 10):
        save_checkpoint(checkpoint_path(tmp_path / "ckpts", step), {"step": step})
    newest = checkpoint_path(tmp_path / "ckpts", 10)
    assert resolve_checkpoint(tmp_path / "ckpts", "eval.checkpoint") == newest
    oldest = checkpoint_path(tmp_path / "ckpts", 2)
    assert resolve_checkpoint(oldest, "eval.checkpoint") == oldest
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="curriculum.init_from: no checkpoint file in folder"):
        resolve_checkpoint(tmp_path / "empty", "curriculum.init_from")
    with pytest.raises(ConfigError, match="eval.checkpoint: no checkpoint at"):
        resolve_checkpoint(tmp_path / "gone.pt", "eval.checkpoint")


def test_config_differences_and_check_resume():
    saved = {"seed": 1, "optim": {"lr": 0.1, "total_steps": 4}, "model": {"a": {"b": 1}}, "x": 1}
    now = {"seed": 1, "optim": {"lr": 0.1, "total_steps": 8}, "model": {"a": {"b": 2, "c": 3}}}
    groups = ["seed", "optim", "model"]
    assert config_differences(saved, now, groups) == [
        "optim.total_steps: checkpoint 4, now 8",
        "model.a.b: checkpoint 1, now 2",
        "model.a.c: checkpoint None, now 3",
    ]
    assert config_differences(saved, now, ["seed", "optim"], ignore=["optim.total_steps"]) == []
    cfg = OmegaConf.create(now)
    check_resume(cfg, {"config": saved}, "c.pt", ["seed", "optim"], ignore=["optim.total_steps"])
    with pytest.raises(ConfigError, match=r"'c\.pt' was written with another config: model\.a\.b"):
        check_resume(cfg, {"config": saved}, "c.pt", groups, ignore=["optim.total_steps"])


def test_derived_seed_streams():
    seeds = {derived_seed(0, i) for i in range(100)}
    assert len(seeds) == 100 and all(0 <= s < 2**32 for s in seeds)
    assert derived_seed(0, 0, 0) != derived_seed(0, 1, 0)  # ranks draw different minibatches
    assert derived_seed(3, 5) == derived_seed(3, 5)
    assert derived_seed(0, 1) != derived_seed(1, 0)


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("") == resolve_device(None)
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device(None).type == expected


def logger_cfg(backend):
    return OmegaConf.create(
        {"logger": {"backend": backend, "offline": True, "project": "p", "group": None}}
    )


def test_make_logger_csv_and_none(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert make_logger(logger_cfg(""), "PPO", "run", "ppo_logging") is None
    logger = make_logger(logger_cfg("csv"), "PPO", "run", "ppo_logging")
    logger.log_scalar("train/loss", 1.5, step=3)
    (exp,) = (tmp_path / "ppo_logging").iterdir()
    assert exp.name.startswith("PPO_run_")
    assert (exp / "scalars" / "train/loss.csv").read_text().split() == ["3,1.5"]


def test_a_resumed_logger_writes_in_the_current_run_dir(tmp_path, monkeypatch):
    """A run that continues another from a copied checkpoint logs beside its own checkpoints,
    under the same experiment name, not into the folder the logger state was saved in."""
    first, second = tmp_path / "first", tmp_path / "second"
    first.mkdir()
    second.mkdir()
    monkeypatch.chdir(first)
    logger = make_logger(logger_cfg("csv"), "PPO", "run", "ppo_logging")
    logger.log_scalar("train/loss", 1.0, step=1)
    state = logger.state_dict()
    monkeypatch.chdir(second)
    resumed = make_logger(logger_cfg("csv"), "PPO", "run", "ppo_logging", state)
    resumed.log_scalar("train/loss", 2.0, step=2)
    (exp,) = (second / "ppo_logging").iterdir()
    assert exp.name == state["csv"]["exp_name"]
    assert (exp / "scalars" / "train/loss.csv").read_text().split() == ["2,2.0"]
    (old,) = (first / "ppo_logging").iterdir()
    assert (old / "scalars" / "train/loss.csv").read_text().split() == ["1,1.0"]


def test_make_logger_wandb_runs_offline_beside_the_csv_files(tmp_path, monkeypatch):
    """W&B (offline) gets the metrics, the hyperparameters and the media; the CSV files are
    written all the same, so the run's plain-text record never depends on the backend."""
    pytest.importorskip("wandb")
    monkeypatch.chdir(tmp_path)
    logger = make_logger(logger_cfg("wandb"), "BC", "run", "bc_logging")
    logger.log_metrics({"train/loss_act": 1.0}, step=1)
    image = tmp_path / "figure.png"
    import imageio.v3 as iio

    iio.imwrite(image, np.zeros((8, 8, 3), dtype=np.uint8))
    logger.log_image("maps/figure", image, step=1)
    logger.finish()
    (run,) = tmp_path.rglob("offline-run-*")
    assert (logger.log_dir / "scalars" / "train" / "loss_act.csv").read_text().split() == ["1,1.0"]
    assert logger.log_dir.parent == tmp_path / "bc_logging"
    assert f"1,maps/figure,{image}" in (logger.log_dir / "images.txt").read_text()
    assert any(p.suffix == ".wandb" for p in run.iterdir())
    (hparams,) = (logger.log_dir / "texts").glob("hparams*.txt")
    assert "logger.project: p" in hparams.read_text()


def test_hyperparameters_are_logged_once_per_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    logger = make_logger(logger_cfg("csv"), "PPO", "run", "ppo_logging")
    (hparams,) = (logger.log_dir / "texts").glob("hparams*.txt")
    assert "logger.backend: csv" in hparams.read_text()
    resumed = make_logger(logger_cfg("csv"), "PPO", "run", "ppo_logging", logger.state_dict())
    assert resumed.log_dir == logger.log_dir
    assert list((logger.log_dir / "texts").glob("hparams*.txt")) == [hparams]


def test_a_single_loggers_state_from_an_older_checkpoint_resumes(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    logger = make_logger(logger_cfg("csv"), "PPO", "run", "ppo_logging")
    logger.log_scalar("train/loss", 1.0, step=1)
    logger.log_scalar("train/loss", 2.0, step=2)
    old = copy.deepcopy(logger.csv.state_dict())  # as a checkpoint file holds it
    logger.log_scalar("train/loss", 3.0, step=3)  # after that checkpoint: rewound on resume
    resumed = make_logger(logger_cfg("csv"), "PPO", "run", "ppo_logging", old)
    rows = (resumed.log_dir / "scalars" / "train" / "loss.csv").read_text().split()
    assert rows == ["1,1.0", "2,2.0"]


def test_eval_table_rows_per_split_and_baseline():
    metrics = {}
    for name, value in (("eval/id/", 1.0), ("eval/ood/", 0.0), ("eval/id/random/", 0.5)):
        metrics |= {
            name + "success_once": value,
            name + "success_at_end": value,
            name + "reward": 2 * value,
            name + "episodes": 3,
            name + "episode_length": 9.0,
        }
    lines = eval_table(metrics).splitlines()
    assert lines[2:] == [
        "| id | 1.000 | 1.000 | 2.000 | 3 |",
        "| id/random | 0.500 | 0.500 | 1.000 | 3 |",
        "| ood | 0.000 | 0.000 | 0.000 | 3 |",
    ]


def test_write_json_is_atomic_and_indented(tmp_path):
    path = write_json(tmp_path / "a" / "summary.json", {"x": [1, 2]})
    assert json.loads(path.read_text()) == {"x": [1, 2]}
    assert path.read_text().endswith("}\n")
    write_json(path, {"x": 3})
    assert json.loads(path.read_text()) == {"x": 3}
    assert [p.name for p in path.parent.iterdir()] == ["summary.json"]  # no temporary left


def test_write_eval_json_flat_summary(tmp_path):
    ckpt = tmp_path / "checkpoints" / "checkpoint_000000004.pt"
    metrics = {"eval/id/success_once": 0.5, "eval/ood/random/reward": -1.0}
    path = write_eval_json(
        tmp_path / "eval.json",
        "Map-RL (online)",
        "SequentialPickPlace-v1",
        metrics,
        ckpt,
        collected_frames=80.0,
    )
    result = json.loads(path.read_text())
    assert list(result) == ["method", "task", *metrics, "collected_frames", "checkpoint"]
    assert result["collected_frames"] == 80 and isinstance(result["collected_frames"], int)
    assert result["checkpoint"] == str(ckpt.resolve()) and result["method"] == "Map-RL (online)"
    result = json.loads(write_eval_json(path, "Map-BC", "t", {}, None, train_steps=3).read_text())
    assert result == {"method": "Map-BC", "task": "t", "train_steps": 3, "checkpoint": None}
