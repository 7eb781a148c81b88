"""What the studies share: the offline maps of every scene as stages, the per-seed results of a
method, the mean and 95 % confidence interval of a cell, the commit a study ran at, and the
report's files (``results.json``, ``tables.md``, ``curves.png``).

    >>> m, h = mean_ci([0.8, 0.9, 1.0])
    >>> round(m, 3), round(h, 3)
    (0.9, 0.248)
"""

from __future__ import annotations

import json
import math
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import DictConfig

from sbp_rl.mapping.map_set import MAP_FILE, MapSet
from sbp_rl.train.stages import Stage, StageError, override, plain, recipe

__all__ = [
    "MethodResult",
    "T_95",
    "format_table",
    "git_commit",
    "map_file_pattern",
    "map_stages",
    "mean_ci",
    "results_json",
    "scene_ids",
    "write_report_files",
]

ROOT = Path(__file__).resolve().parents[2]  # the checkout (its git commit goes into results.json)


def scene_ids(cfg: DictConfig) -> dict[str, list[int]]:
    """Split -> the scenes the policy meets: ``scene_id`` of each split, or (``scene_id: null``)
    every scene of the task's train and ood splits."""
    if cfg.scene_id is not None:
        return {"train": [int(cfg.scene_id)], "ood": [int(cfg.scene_id)]}
    from sbp_rl.envs.registry import task_splits

    splits = task_splits(cfg.task)
    if splits is None or not {"train", "ood"} <= set(splits):
        raise ValueError(
            f"scene_id=null (every scene) needs a task with train and ood scenes, not {cfg.task}"
        )
    return {split: list(splits[split]) for split in ("train", "ood")}


def map_stages(cfg: DictConfig, out: Path, python: str, ood_pictures: bool = False) -> list[Stage]:
    """build_maps on the training scenes (with the decoder), then on the OOD scenes (decoder
    frozen); with ``ood_pictures`` the OOD stage draws every OOD scene's pictures (PCA colours and
    each query's heat map), not only its first scene's."""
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
        *(override(f"grid.{k}", plain(v)) for k, v in m.grid.items()),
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
            *([override("pictures.scene_ids", scenes["ood"])] if ood_pictures else []),
            override("fit.new_steps", m.new_steps),
            *common,
        ),
        ood_dir,
        (ood_dir / "summary.json",),
        after=("maps_train",),
    )
    return [train, ood]


def map_file_pattern(maps_dir: Path, scenes: dict[str, Sequence[int]]) -> str:
    """The ``mapping.map_file`` pattern of build_maps' files, once every map of ``scenes`` (split -> ids)
    is there."""
    maps = MapSet(maps_dir)
    missing = [
        str(path)
        for split, ids in scenes.items()
        for path in maps.paths(split, ids).values()
        if not path.is_file()
    ]
    if missing:
        raise StageError(
            f"maps: missing map files {missing[:5]}{' ...' if len(missing) > 5 else ''}"
        )
    return MAP_FILE


T_95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}
"""Two-sided 95 % quantiles of Student's t by degrees of freedom (n - 1)."""


def mean_ci(values: Sequence[float]) -> tuple[float, float]:
    """Mean and half-width of its 95 % confidence interval (Student's t; 0 for one value).

    Examples:
        >>> m, h = mean_ci([0.8, 0.9, 1.0])
        >>> round(m, 3), round(h, 3)
        (0.9, 0.248)
    """
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, 0.0
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    return mean, T_95.get(n - 1, 1.96) * std / math.sqrt(n)


@dataclass
class MethodResult:
    """Per-seed results of one method (the shape of ``results.json``'s entries)."""

    seeds: list[int] = field(default_factory=list)
    sr_id: list[float] = field(default_factory=list)
    sr_ood: list[float] = field(default_factory=list)
    er_id: list[float] = field(default_factory=list)
    er_ood: list[float] = field(default_factory=list)

    def add(self, seed: int, metrics: Mapping[str, float], sr: str, prefix: str = "") -> None:
        self.seeds.append(int(seed))
        for split in ("id", "ood"):
            getattr(self, f"sr_{split}").append(float(metrics[f"eval/{split}/{prefix}{sr}"]))
            getattr(self, f"er_{split}").append(float(metrics[f"eval/{split}/{prefix}reward"]))


def git_commit() -> str:
    """The checkout's short commit, with ``-dirty`` when tracked files changed; ``unknown`` outside git."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def results_json(
    task: str, frames: int, results: Mapping[str, MethodResult], wall_s: float, command: str
) -> dict:
    """A study's ``results.json``: task, frames (or training steps), commit, command, wall time
    and per-method lists (:class:`MethodResult`)."""
    return {
        "task": task,
        "frames": int(frames),
        "commit": git_commit(),
        "command": command,
        "wall_s": round(float(wall_s), 1),
        "methods": {name: vars(r) for name, r in results.items()},
    }


def format_table(
    results: Mapping[str, MethodResult],
    sr_metric: str,
    paper: Mapping[str, tuple[float, float]],
    paper_note: str = "",
) -> str:
    """Markdown: SR (percent) and ER per method and split, mean ± 95 % CI half-width over seeds,
    and the paper's SR (ID, OOD) beside from ``paper``; ``paper_note`` ends the footnote.

    Examples:
        >>> r = MethodResult([0, 1], [0.8, 1.0], [0.6, 0.8], [5.0, 6.0], [4.0, 5.0])
        >>> print(format_table({"Map-BC": r}, "success_at_end", {"Map-BC": (0.33, 0.31)}).splitlines()[2])
        | Map-BC | 2 | 90.0 ± 127.1 | 70.0 ± 127.1 | 5.50 ± 6.35 | 4.50 ± 6.35 | 0.33 / 0.31 |
    """

    def cell(values: Sequence[float], scale: float, digits: int) -> str:
        m, h = mean_ci(values)
        return f"{m * scale:.{digits}f}" + (f" ± {h * scale:.{digits}f}" if len(values) > 1 else "")

    lines = [
        "| Method | seeds | SR ID (%) | SR OOD (%) | ER ID | ER OOD | paper SR ID / OOD |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        ref = f"{paper[name][0]:.2f} / {paper[name][1]:.2f}" if name in paper else "-"
        lines.append(
            f"| {name} | {len(r.seeds)} | {cell(r.sr_id, 100, 1)} | {cell(r.sr_ood, 100, 1)} | "
            f"{cell(r.er_id, 1, 2)} | {cell(r.er_ood, 1, 2)} | {ref} |"
        )
    lines.append("")
    lines.append(
        f"SR: `{sr_metric}` (success on an episode's last step), ER: episode return of the normalised "
        "dense reward; mean ± half-width of the 95 % confidence interval over seeds (Student's t)."
        + (f" {paper_note}" if paper_note else "")
    )
    return "\n".join(lines) + "\n"


def write_report_files(
    folder: Path,
    data: Mapping,
    table: str,
    curves: Mapping[str, Mapping[str, Sequence]],
    panels: Mapping[str, str],
    xlabel: str = "frames",
) -> None:
    """``results.json`` (``data``), ``tables.md`` (``table``) and ``curves.png`` (SR panels in
    percent) in ``folder``, each written atomically."""
    from sbp_rl._io import atomic_write
    from sbp_rl.curves import plot_curves

    folder.mkdir(parents=True, exist_ok=True)
    text = json.dumps(data, indent=2) + "\n"
    atomic_write(folder / "results.json", lambda tmp: Path(tmp).write_text(text))
    atomic_write(folder / "tables.md", lambda tmp: Path(tmp).write_text(table))
    scale = {k: 100.0 for k in panels if k.startswith("sr_")}
    plot_curves(curves, folder / "curves.png", panels, xlabel=xlabel, scale=scale)
