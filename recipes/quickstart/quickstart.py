"""The main job, end to end: maps, two-stage Map-RL PPO, ID / OOD evaluation, paper-style table.

Stages, each a recipe run in a subprocess with Hydra overrides, all under this run's folder:

1. ``maps_train``: recipes/build_maps on the training scenes (decoder pre-training + their maps);
2. ``maps_ood``: recipes/build_maps on the OOD scene with that decoder frozen;
3. ``ppo_stage1``: recipes/ppo stage 1 (zero map token) on training scene ``scene_id``;
4. ``ppo_stage2``: recipes/ppo stage 2 (Map-RL, offline maps) from the stage-1 weights;
   both PPO stages end with a deterministic evaluation on the training scene (ID) and the OOD
   scene, next to a uniform random policy (``eval.json``);
5. ``evaluate``: recipes/evaluate prints Table II and draws the bar chart.

A finished stage leaves a marker with the key of its command (and of the stages before it); a
rerun skips the stages whose key still matches, resumes an interrupted PPO stage from its newest
checkpoint, and redoes (from scratch) a stage whose settings changed.

    python recipes/quickstart/quickstart.py
    python recipes/quickstart/quickstart.py hydra.run.dir=outputs/qs2 ppo.stage1.frames=60000
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf

from sbp_rl.mapping.config import MAP_FILE

ROOT = Path(__file__).resolve().parents[2]
MARKER = ".quickstart_stage.json"


class StageError(RuntimeError):
    """A stage of the main job failed; the message names the stage, its log and its last lines."""


@dataclass(frozen=True)
class Stage:
    """One step of the job: a subprocess command, the folder it owns and the files it must leave.

    Attributes:
        name (str): short name (``maps_train``, ``ppo_stage1`` ...), used in messages.
        what (str): one line saying what it does.
        command (tuple[str, ...]): the command line (interpreter first).
        run_dir (Path): the folder the stage writes (its Hydra run dir).
        outputs (tuple[Path, ...]): files that must exist once the stage has finished.
        resumable (bool): an interrupted run continues in its folder instead of starting afresh.
    """

    name: str
    what: str
    command: tuple[str, ...]
    run_dir: Path
    outputs: tuple[Path, ...]
    resumable: bool = False

    def key(self, upstream: str = "") -> str:
        """Digest of the command (interpreter left out) and of the stages it depends on."""
        text = json.dumps([upstream, *self.command[1:]])
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def override(key: str, value: Any) -> str:
    """A Hydra ``key=value`` override; lists become ``[a,b]``, strings with special characters are quoted.

    Examples:
        >>> override("scenes.pretrain_ids", [0, 1]), override("env.split", "train")
        ('scenes.pretrain_ids=[0,1]', 'env.split=train')
        >>> override("mapping.map_file", "{split}_{scene_id:03d}.pt")
        "mapping.map_file='{split}_{scene_id:03d}.pt'"
    """
    return f"{key}={_value(value)}"


def _value(value: Any) -> str:
    if isinstance(value, list | tuple):
        return "[" + ",".join(_value(v) for v in value) + "]"
    if isinstance(value, bool):
        return str(value).lower()
    if value is None:
        return "null"
    text = str(value)
    if isinstance(value, str | Path) and any(c in text for c in " {}:=,[]()'\"\\*?"):
        return "'" + text.replace("\\", "\\\\").replace("'", "\\'") + "'"
    return text


def _plain(node: Any) -> Any:
    return OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node


def recipe(name: str) -> str:
    """Path of ``recipes/<name>/<name>.py``."""
    return str(ROOT / "recipes" / name / f"{name}.py")


# --------------------------------------------------------------------------------------------- #
# The stages
# --------------------------------------------------------------------------------------------- #
def scene_ids(cfg: DictConfig) -> dict[str, list[int]]:
    """Split -> the scenes the policy meets: ``scene_id`` of each split, or (``scene_id: null``)
    every scene of the task's train and ood splits."""
    if cfg.scene_id is not None:
        return {"train": [int(cfg.scene_id)], "ood": [int(cfg.scene_id)]}
    from sbp_rl.envs.tasks.scene_splits import TABLETOP_NUM_SCENES

    if cfg.task != "SequentialPickPlace-v1":
        raise ValueError(
            f"scene_id=null (every scene) is only known for SequentialPickPlace-v1, not {cfg.task}"
        )
    return {split: list(range(TABLETOP_NUM_SCENES[split])) for split in ("train", "ood")}


def map_stages(cfg: DictConfig, out: Path, python: str) -> list[Stage]:
    """build_maps on the training scenes (with the decoder), then on the OOD scenes (decoder frozen)."""
    m = cfg.maps
    scenes = scene_ids(cfg)
    missing = [i for i in scenes["train"] if i not in m.pretrain_ids]
    if cfg.scene_id is not None and missing:
        raise ValueError(
            f"maps.pretrain_ids={list(m.pretrain_ids)} must hold scene_id={cfg.scene_id} (the "
            "training scene needs a map)"
        )
    common = [
        override("seed", cfg.seed),
        override("env.task", cfg.task),
        override("env.image_size", m.image_size),
        override("scan.num_views", m.num_views),
        override("scan.held_out_views", m.held_out_views),
        *(override(f"grid.{k}", _plain(v)) for k, v in m.grid.items()),
        override("grid.hashed", False),
        override("decoder.hidden_dim", m.decoder.hidden_dim),
        override("decoder.num_layers", m.decoder.num_layers),
        override("output.maps_dir", out / "maps"),
        *m.overrides,
    ]
    train_dir, ood_dir = out / "build_maps_train", out / "build_maps_ood"
    decoder = train_dir / "decoder.pt"
    train = Stage(
        "maps_train",
        f"offline maps of {len(m.pretrain_ids) + len(missing)} training scenes and the shared decoder",
        (
            python,
            recipe("build_maps"),
            override("hydra.run.dir", train_dir),
            override("env.split", "train"),
            override("scenes.pretrain_ids", list(m.pretrain_ids)),
            override("scenes.new_ids", missing),
            override("fit.pretrain_steps", m.pretrain_steps),
            override("fit.new_steps", m.new_steps),
            *common,
        ),
        train_dir,
        (decoder, train_dir / "summary.json"),
    )
    ood = Stage(
        "maps_ood",
        f"offline maps of {len(scenes['ood'])} OOD scene(s) with the decoder frozen",
        (
            python,
            recipe("build_maps"),
            override("hydra.run.dir", ood_dir),
            override("env.split", "ood"),
            override("scenes.pretrain_ids", []),
            override("scenes.new_ids", scenes["ood"]),
            override("decoder.load", decoder),
            override("fit.new_steps", m.new_steps),
            *common,
        ),
        ood_dir,
        (ood_dir / "summary.json",),
    )
    return [train, ood]


def map_file_pattern(maps_dir: Path, scenes: dict[str, Sequence[int]]) -> str:
    """The ``mapping.map_file`` pattern of build_maps' files, once every map of ``scenes`` (split -> ids)
    is there."""
    missing = [
        str(maps_dir / MAP_FILE.format(split=split, scene_id=i))
        for split, ids in scenes.items()
        for i in ids
        if not (maps_dir / MAP_FILE.format(split=split, scene_id=i)).is_file()
    ]
    if missing:
        raise StageError(f"maps: missing map files {missing}")
    return MAP_FILE


def ppo_stages(cfg: DictConfig, out: Path, python: str, map_file: str | None) -> list[Stage]:
    """recipes/ppo stage 1 (no map), then stage 2 (offline maps) from the stage-1 checkpoints.

    ``map_file`` is the map-file pattern (from :func:`map_file_pattern`; ``None`` while the maps
    are not built yet, which only affects the stage-2 command).
    """
    p, e = cfg.ppo, cfg.eval
    grid = [override(f"mapping.grid.{k}", _plain(v)) for k, v in cfg.maps.grid.items()]
    common = [
        override("seed", cfg.seed),
        override("env.env_id", cfg.task),
        override("env.obs_mode", "state_dict"),
        override("env.split", "train"),
        *([override("+env.kwargs.scene_id", cfg.scene_id)] if cfg.scene_id is not None else []),
        override("env.max_episode_steps", p.max_episode_steps),
        override("model.state_keys", list(p.state_keys)),
        override("model.task_embedding.dim", p.task_embedding_dim),
        override("model.hidden_dim", p.hidden_dim),
        override("model.num_layers", p.num_layers),
        override("model.map_token.pointnet.hidden_dims", list(p.map_token.pointnet_hidden)),
        override("model.map_token.pointnet.out_dim", p.map_token.pointnet_out),
        override("optim.lr", p.lr),
        override("loss.gamma", p.gamma),
        override("loss.mini_batch_size", p.mini_batch_size),
        override("collector.backend", "multi"),
        override("collector.num_workers", p.num_workers),
        override("collector.frames_per_batch", p.frames_per_batch),
        override("eval.seeds", list(e.seeds)),
        override("eval.episodes_per_seed", e.episodes_per_seed),
        override("eval.random_baseline", e.random_baseline),
        override("eval.ood_split", "ood"),
        override("logger.progress_bar", False),
        override("checkpoint.resume", True),
        *grid,
        *p.overrides,
    ]
    s1_dir, s2_dir = out / "ppo_stage1", out / "ppo_stage2"
    stage1 = Stage(
        "ppo_stage1",
        f"PPO stage 1 (zero map token), {p.stage1.frames} frames, then ID/OOD evaluation",
        (
            python,
            recipe("ppo"),
            override("hydra.run.dir", s1_dir),
            override("curriculum.stage", 1),
            override("collector.total_frames", p.stage1.frames),
            override("loss.ppo_epochs", p.stage1.ppo_epochs),
            *common,
            *p.stage1.overrides,
        ),
        s1_dir,
        (s1_dir / "eval.json",),
        resumable=True,
    )
    stage2 = Stage(
        "ppo_stage2",
        f"PPO stage 2 (Map-RL, offline maps), {p.stage2.frames} frames, then ID/OOD evaluation",
        (
            python,
            recipe("ppo"),
            override("hydra.run.dir", s2_dir),
            override("curriculum.stage", 2),
            override("curriculum.init_from", s1_dir / "checkpoints"),
            override("mapping.mode", "offline"),
            override("mapping.map_dir", out / "maps"),
            override("mapping.map_file", map_file or MAP_FILE),
            override("mapping.decoder.path", out / "build_maps_train" / "decoder.pt"),
            override("collector.total_frames", p.stage2.frames),
            override("loss.ppo_epochs", p.stage2.ppo_epochs),
            *common,
            *p.stage2.overrides,
        ),
        s2_dir,
        (s2_dir / "eval.json",),
        resumable=True,
    )
    return [stage1, stage2]


def evaluate_stage(cfg: DictConfig, out: Path, python: str, runs: Sequence[Path]) -> Stage:
    """recipes/evaluate on the PPO runs: the table, results.json and the bar chart."""
    run_dir = out / "evaluate"
    return Stage(
        "evaluate",
        "paper-style table and bar chart of the PPO runs",
        (
            python,
            recipe("evaluate"),
            override("hydra.run.dir", run_dir),
            override("runs", [str(r) for r in runs]),
            override("tasks", [cfg.task]),
        ),
        run_dir,
        (run_dir / "tables.md", run_dir / "results.json", run_dir / "bars.png"),
    )


# --------------------------------------------------------------------------------------------- #
# Running a stage
# --------------------------------------------------------------------------------------------- #
def read_marker(stage: Stage) -> dict[str, Any] | None:
    """The stage's marker (``{"key", "done", "seconds"}``), or ``None``."""
    path = stage.run_dir / MARKER
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def is_done(stage: Stage, key: str) -> bool:
    """The stage finished with this key and its outputs are all there."""
    marker = read_marker(stage)
    return bool(
        marker and marker.get("key") == key and marker.get("done") and _outputs_exist(stage)
    )


def _outputs_exist(stage: Stage) -> bool:
    return all(p.is_file() for p in stage.outputs)


def _write_marker(stage: Stage, key: str, done: bool, seconds: float | None = None) -> None:
    from sbp_rl._io import atomic_write

    text = json.dumps({"key": key, "done": done, "seconds": seconds, "command": stage.command})
    atomic_write(stage.run_dir / MARKER, lambda tmp: Path(tmp).write_text(text))


def run_stage(stage: Stage, key: str, log: Path, cwd: Path | None = None) -> float:
    """Run ``stage`` unless it is done with ``key``; return its seconds (0.0 when skipped).

    Output from earlier settings (a marker with another key) is removed first; an interrupted
    resumable stage with the same key continues in its folder. A failure raises
    :class:`StageError` naming the stage, the log and its last lines.
    """
    if is_done(stage, key):
        return 0.0
    marker = read_marker(stage)
    if marker is not None and (marker.get("key") != key or not stage.resumable):
        shutil.rmtree(stage.run_dir)
    stage.run_dir.mkdir(parents=True, exist_ok=True)
    _write_marker(stage, key, done=False)
    start = time.perf_counter()
    with open(log, "a") as f:  # a resumed stage keeps the output of its interrupted run
        f.write(f"==== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(stage.command)}\n")
        f.flush()
        proc = subprocess.run(
            list(stage.command), stdout=f, stderr=subprocess.STDOUT, cwd=cwd, check=False
        )
    seconds = time.perf_counter() - start
    missing = [str(p) for p in stage.outputs if not p.is_file()]
    if proc.returncode != 0 or missing:
        tail = "\n".join(log.read_text(errors="replace").splitlines()[-20:])
        why = f"exit code {proc.returncode}" if proc.returncode else f"missing outputs {missing}"
        raise StageError(f"stage {stage.name} failed ({why}); log: {log}\n{tail}")
    _write_marker(stage, key, done=True, seconds=seconds)
    return seconds


def summarize(eval_json: Path) -> dict[str, float]:
    """ER / SR of the policy and of the random policy, ID and OOD, from one eval.json."""
    data = json.loads(eval_json.read_text())
    out = {}
    for split in ("id", "ood"):
        for who, prefix in (("policy", f"eval/{split}/"), ("random", f"eval/{split}/random/")):
            for short, metric in (("ER", "reward"), ("SR", "success_once")):
                if prefix + metric in data:
                    out[f"{short} {split.upper()} {who}"] = float(data[prefix + metric])
    return out


@hydra.main(config_path="", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from hydra.utils import get_original_cwd

    from sbp_rl._io import atomic_write

    out = Path.cwd()
    python = cfg.python or sys.executable
    base = Path(get_original_cwd())
    timings: dict[str, float] = {}
    skipped: list[str] = []
    upstream = ""

    def execute(stage: Stage, index: int, total: int) -> None:
        nonlocal upstream
        key = stage.key(upstream)
        log = out / f"{stage.name}.log"
        head = f"[{index}/{total}] {stage.name}: {stage.what}"
        if is_done(stage, key):
            timings[stage.name] = float((read_marker(stage) or {}).get("seconds") or 0.0)
            skipped.append(stage.name)
            print(f"{head}: done already ({timings[stage.name]:.0f} s), skipped", flush=True)
        else:
            print(f"{head} (log: {log})", flush=True)
            timings[stage.name] = run_stage(stage, key, log, cwd=base)
            print(f"    {timings[stage.name]:.0f} s", flush=True)
        upstream = key

    maps = map_stages(cfg, out, python)
    total = len(maps) + 3
    for i, stage in enumerate(maps, 1):
        execute(stage, i, total)
    pattern = map_file_pattern(out / "maps", scene_ids(cfg))
    stages = ppo_stages(cfg, out, python, pattern)
    for i, stage in enumerate(stages, len(maps) + 1):
        execute(stage, i, total)
    report = evaluate_stage(cfg, out, python, [s.run_dir for s in stages])
    execute(report, total, total)

    figures = summarize(stages[-1].outputs[0])
    summary = {
        "timings_s": timings,
        "total_s": sum(timings.values()),
        "skipped": skipped,
        "map_rl": figures,
    }
    atomic_write(out / "quickstart.json", lambda tmp: Path(tmp).write_text(json.dumps(summary)))
    print()
    print((report.run_dir / "tables.md").read_text())
    print(
        "time per stage: "
        + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items())
        + (f" (skipped this time: {', '.join(skipped)})" if skipped else "")
    )
    er = {k: v for k, v in figures.items() if k.startswith("ER")}
    print("Map-RL vs random policy: " + ", ".join(f"{k} {v:.2f}" for k, v in er.items()))
    print(
        f"run dir: {out}\n"
        f"  table: {report.run_dir / 'tables.md'}  results: {report.run_dir / 'results.json'}\n"
        f"  bar chart: {report.run_dir / 'bars.png'}\n"
        f"  map pictures: {out / 'build_maps_train' / 'figures'}, {out / 'build_maps_ood' / 'figures'}\n"
        f"  PPO logs (CSV) and checkpoints: {stages[0].run_dir}, {stages[1].run_dir}"
    )


if __name__ == "__main__":
    main()
