"""What the studies share: the offline maps of every scene as stages, the per-seed results of a
method, the mean and 95 % interval of a cell (seeds and episodes bootstrapped), the commit a
study ran at, and the report's files (``results.json``, ``tables.md``, ``curves.png``).

    >>> m, lo, hi = interval([[1.0, 0.0, 1.0, 1.0]])   # one seed, 3 of 4 episodes succeed
    >>> m, round(lo, 3), round(hi, 3)
    (0.75, 0.194, 1.0)
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import DictConfig

from sbp_rl.mapping.map_set import MAP_FILE, MapSet
from sbp_rl.train.eval_files import SPLITS
from sbp_rl.train.paper import PaperTable
from sbp_rl.train.stages import Stage, StageError, override, plain, recipe

__all__ = [
    "MethodResult",
    "format_table",
    "git_commit",
    "interval",
    "map_file_pattern",
    "map_stages",
    "results_json",
    "scene_ids",
    "write_report_files",
]

ROOT = Path(__file__).resolve().parents[2]  # the checkout (its git commit goes into results.json)


def scene_ids(cfg: DictConfig, held_out: Sequence[str] = ("ood",)) -> dict[str, list[int]]:
    """Split -> the scenes the policy meets: ``scene_id`` of each split (``train`` and every
    ``held_out`` split), or (``scene_id: null``) every scene of those splits of the task."""
    names = ("train", *held_out)
    if cfg.scene_id is not None:
        return {split: [int(cfg.scene_id)] for split in names}
    from sbp_rl.envs.registry import task_splits

    splits = task_splits(cfg.task)
    if splits is None or not set(names) <= set(splits):
        raise ValueError(
            f"scene_id=null (every scene) needs a task with {' and '.join(names)} scenes, not "
            f"{cfg.task}"
        )
    return {split: list(splits[split]) for split in names}


def map_stages(
    cfg: DictConfig,
    out: Path,
    python: str,
    held_out: Sequence[str] = ("ood",),
    *,
    encoder: str | None = None,
    prefix: str = "",
    all_pictures: bool = False,
) -> list[Stage]:
    """build_maps on the training scenes (with the decoder), then on each ``held_out`` split's
    scenes (decoder frozen), all with the patch encoder ``encoder`` (default ``maps.encoder``),
    under ``out`` (``maps/``, ``build_maps_<split>/``), the stages named ``<prefix>maps_<split>``.
    With ``all_pictures`` the held-out stages draw every scene's pictures (PCA colours and each
    query's heat map), not only their first scene's."""
    m = cfg.maps
    scenes = scene_ids(cfg, held_out)
    missing = [i for i in scenes["train"] if i not in m.pretrain_ids]
    if cfg.scene_id is not None and missing:
        raise ValueError(
            f"maps.pretrain_ids={list(m.pretrain_ids)} must hold scene_id={cfg.scene_id} (the "
            "training scene needs a map)"
        )
    common = [
        override("seed", cfg.seed),
        override("env.task", cfg.task),
        override("encoder.name", encoder or m.encoder),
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
    train_dir = out / "build_maps_train"
    decoder = train_dir / "decoder.pt"
    stages = [
        Stage(
            f"{prefix}maps_train",
            f"offline maps of {len(m.pretrain_ids) + len(missing)} training scenes and the shared "
            "decoder",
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
    ]
    for split in held_out:
        run_dir = out / f"build_maps_{split}"
        stages.append(
            Stage(
                f"{prefix}maps_{split}",
                f"offline maps of {len(scenes[split])} {split} scene(s) with the decoder frozen",
                (
                    python,
                    recipe("build_maps"),
                    override("hydra.run.dir", run_dir),
                    override("env.split", split),
                    override("scenes.pretrain_ids", []),
                    override("scenes.new_ids", scenes[split]),
                    override("decoder.load", decoder),
                    *([override("pictures.scene_ids", scenes[split])] if all_pictures else []),
                    override("fit.new_steps", m.new_steps),
                    *common,
                ),
                run_dir,
                (run_dir / "summary.json",),
                after=(f"{prefix}maps_train",),
            )
        )
    return stages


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


def interval(
    groups: Sequence[Sequence[float]],
    *,
    level: float = 0.95,
    samples: int = 10_000,
    seed: int = 0,
    bounds: tuple[float, float] = (0.0, 1.0),
) -> tuple[float, float, float]:
    """Mean of every value of ``groups`` (one group per seed, its episodes' outcomes) and its
    ``level`` interval, clipped to ``bounds``.

    Several seeds: a two-level bootstrap (the seeds drawn with replacement, then each drawn seed's
    episodes with replacement; the percentile interval of the pooled mean), so that both the
    spread between seeds and the episodes' own noise widen it. One seed: its episodes
    bootstrapped. Outcomes of 0 / 1 (successes): never narrower than the exact (Clopper-Pearson)
    binomial interval of every episode pooled, which a bootstrap undercuts at 0 and 1 (20 / 20
    successes resample to 20 / 20 only). The same ``seed`` gives the same interval. Written
    here because the two-level resampling of unequal groups is not what
    ``scipy.stats.bootstrap`` does.

    Examples:
        >>> m, lo, hi = interval([[1.0] * 20])          # 20 / 20 successes, one seed
        >>> m, round(lo, 3), hi
        (1.0, 0.832, 1.0)
        >>> m, lo, hi = interval([[0.4, 0.6], [0.8, 0.8]])  # two seeds of ER values
        >>> m, round(lo, 2), round(hi, 2)
        (0.65, 0.45, 0.8)
    """
    import numpy as np

    groups = [np.asarray(g, dtype=float) for g in groups]
    if not groups or any(g.size == 0 for g in groups):
        raise ValueError("interval: every group (seed) needs at least one value")
    pooled = np.concatenate(groups)
    mean = float(pooled.mean())
    alpha = 1.0 - level
    rng = np.random.default_rng(seed)
    means = np.empty(samples)
    picks = rng.integers(len(groups), size=(samples, len(groups)))
    for i, pick in enumerate(picks):
        drawn = [groups[j][rng.integers(groups[j].size, size=groups[j].size)] for j in pick]
        means[i] = np.concatenate(drawn).mean()
    lo, hi = (float(q) for q in np.quantile(means, [alpha / 2, 1 - alpha / 2]))
    if np.isin(pooled, (0.0, 1.0)).all():
        from scipy.stats import beta

        k, n = int(pooled.sum()), pooled.size
        lo = min(lo, 0.0 if k == 0 else float(beta.ppf(alpha / 2, k, n - k + 1)))
        hi = max(hi, 1.0 if k == n else float(beta.ppf(1 - alpha / 2, k + 1, n - k)))
    clip = lambda v: min(max(v, bounds[0]), bounds[1])  # noqa: E731
    return mean, clip(lo), clip(hi)


@dataclass
class MethodResult:
    """Per-seed results of one method (the shape of ``results.json``'s entries): per split, the
    seed's SR, its ER on the paper's scale (the return divided by the episode's steps, in
    [0, 1]; ``None`` for an eval.json older than that metric), its episode count, and each
    episode's outcomes (``sr_episodes_<split>``, ``er_episodes_<split>``: one list per seed),
    which :func:`interval` resamples."""

    seeds: list[int] = field(default_factory=list)
    sr_id: list[float] = field(default_factory=list)
    sr_ood: list[float] = field(default_factory=list)
    er_id: list[float | None] = field(default_factory=list)
    er_ood: list[float | None] = field(default_factory=list)
    episodes_id: list[int] = field(default_factory=list)
    episodes_ood: list[int] = field(default_factory=list)
    sr_episodes_id: list[list[float]] = field(default_factory=list)
    sr_episodes_ood: list[list[float]] = field(default_factory=list)
    er_episodes_id: list[list[float]] = field(default_factory=list)
    er_episodes_ood: list[list[float]] = field(default_factory=list)

    def add(self, seed: int, metrics: Mapping, sr: str, prefix: str = "") -> None:
        """One seed's results from its eval.json ``metrics`` (``eval/<split>/<prefix><name>``
        entries and, where written, the ``episodes`` outcomes); ``sr`` names the SR metric."""
        self.seeds.append(int(seed))
        episodes = metrics.get("episodes") or {}
        for split in SPLITS:
            key = f"eval/{split}/{prefix}"
            rate, n = float(metrics[key + sr]), int(metrics[key + "episodes"])
            er = metrics.get(key + "reward_per_step")
            getattr(self, f"sr_{split}").append(rate)
            getattr(self, f"er_{split}").append(None if er is None else float(er))
            getattr(self, f"episodes_{split}").append(n)
            own = episodes.get(f"{split}/{prefix}".rstrip("/")) or {}
            if sr in own:
                outcomes = [float(v) for v in own[sr]]
            else:  # an older eval.json: 0 / 1 outcomes are given by the rate and the count
                k = round(rate * n)
                outcomes = [1.0] * k + [0.0] * (n - k)
            getattr(self, f"sr_episodes_{split}").append(outcomes)
            getattr(self, f"er_episodes_{split}").append(
                [float(v) for v in own.get("reward_per_step", [])]
            )

    def cell(self, metric: str, split: str) -> tuple[float, float, float] | None:
        """``(mean, low, high)`` of ``metric`` (``"sr"`` or ``"er"``) on ``split`` over seeds
        and episodes (:func:`interval`); ``None`` when a seed lacks it. ER without per-episode
        outcomes (an older eval.json) is bootstrapped over the seeds' means alone."""
        groups = getattr(self, f"{metric}_episodes_{split}")
        if all(groups):
            return interval(groups)
        means = getattr(self, f"{metric}_{split}")
        if not means or any(v is None for v in means):
            return None
        return interval([[v] for v in means]) if len(means) > 1 else (means[0], means[0], means[0])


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
    paper: PaperTable | None = None,
    held_out: str = "OOD",
) -> str:
    """Markdown: SR (percent) and ER (the paper's scale, [0, 1]) per method and split, the mean
    over seeds and episodes with its 95 % interval (:meth:`MethodResult.cell`), the episodes per
    split, and the paper's SR (ID, OOD) beside from ``paper``, its table and task named.
    ``held_out`` names the columns of eval.json's ``ood`` split (the split it was evaluated on).

    Examples:
        >>> r = MethodResult()
        >>> for seed, sr in ((0, 1.0), (1, 0.5)):
        ...     r.add(seed, {f"eval/{s}/{m}": v for s in SPLITS for m, v in
        ...                  (("success_at_end", sr), ("episodes", 2), ("reward_per_step", 0.5))},
        ...           "success_at_end")
        >>> print(format_table({"Map-BC": r}, "success_at_end").splitlines()[2])
        | Map-BC | 2 | 4 / 4 | 75.0 [19.4, 100.0] | 75.0 [19.4, 100.0] | 0.50 | 0.50 | - |
    """

    def cell(r: MethodResult, metric: str, split: str) -> str:
        c = r.cell(metric, split)
        if c is None:
            return "-"
        scale, digits = (100.0, 1) if metric == "sr" else (1.0, 2)
        m, lo, hi = (v * scale for v in c)
        return f"{m:.{digits}f}" + (f" [{lo:.{digits}f}, {hi:.{digits}f}]" if hi > lo else "")

    rows = paper.rows if paper is not None else {}
    lines = [
        f"| Method | seeds | episodes ID / {held_out} | SR ID (%) | SR {held_out} (%) | ER ID | "
        f"ER {held_out} | "
        + (f"paper SR ID / OOD ({paper.task}) |" if paper is not None else "paper SR ID / OOD |"),
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        ref = f"{rows[name][0]:.2f} / {rows[name][1]:.2f}" if name in rows else "-"
        lines.append(
            f"| {name} | {len(r.seeds)} | {sum(r.episodes_id)} / {sum(r.episodes_ood)} | "
            f"{cell(r, 'sr', 'id')} | {cell(r, 'sr', 'ood')} | {cell(r, 'er', 'id')} | "
            f"{cell(r, 'er', 'ood')} | {ref} |"
        )
    lines.append("")
    lines.append(
        f"SR: `{sr_metric}` (success on an episode's last step), %; ER: the episode's return of the "
        "normalised dense reward divided by its steps, in [0, 1] (the paper's ER); mean over "
        "seeds and episodes, [95 % interval]: seeds and episodes bootstrapped (SR: never narrower "
        "than the exact binomial interval of the pooled episodes), clipped to [0, 1]."
        + (f" {paper.note}" if paper is not None else "")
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
