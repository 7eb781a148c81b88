"""Learning curves from runs' CSV logs: read a metric, draw each method's seeds as mean and range.

The recipes log through TorchRL's CSV logger (always, :class:`~sbp_rl.run_logger.RunLogger`), one
file per metric: ``<run dir>/<recipe>_logging/<experiment>/scalars/<metric>.csv`` with
``step,value`` rows. ``recipes/evaluate`` and the quickstart's report draw their ``curves.png``
from them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from sbp_rl._io import atomic_write
from sbp_rl.train.eval_files import Result

__all__ = ["TRAIN_METRIC", "collect_curves", "curve_panels", "plot_curves", "read_scalar"]

TRAIN_METRIC = {"ppo": "train/reward", "bc": "train/loss_act"}
"""The training curve of each recipe: PPO's mean episode reward, BC's action loss."""

Curve = Sequence[tuple[int, float]]


def read_scalar(run_dir: str | Path, metric: str) -> list[tuple[int, float]]:
    """``(step, value)`` rows of ``metric`` (e.g. ``"eval/id/reward"``) in a run dir's CSV logs,
    sorted by step, from every experiment folder of every ``*_logging`` folder (a resumed or
    continued run may log into more than one); a step logged in two folders keeps the value of
    the folder that sorts last.

    Examples:
        >>> import tempfile
        >>> run = Path(tempfile.mkdtemp())
        >>> f = run / "ppo_logging" / "exp" / "scalars" / "train" / "reward.csv"
        >>> f.parent.mkdir(parents=True)
        >>> _ = f.write_text("2000,1.5\\n4000,2.5\\n")
        >>> read_scalar(run, "train/reward")
        [(2000, 1.5), (4000, 2.5)]
    """
    rows: list[tuple[int, float]] = []
    for path in sorted(Path(run_dir).glob(f"*_logging/*/scalars/{metric}.csv")):
        for line in path.read_text().splitlines():
            if line.strip():
                step, value = line.split(",")[:2]
                rows.append((int(float(step)), float(value)))
    return sorted(dict(rows).items())


def plot_curves(
    curves: Mapping[str, Mapping[str, Sequence[Curve]]],
    path: str | Path,
    panels: Mapping[str, str],
    xlabel: str = "frames",
    scale: Mapping[str, float] | None = None,
    columns: int = 2,
    dpi: int = 100,
) -> Path:
    """Draw one panel per ``panels`` key (its title the value) and, in each, one line per label
    of ``curves`` (a method): the mean over its seeds' curves at the steps every seed logged,
    their range shaded. ``curves[label][panel]`` is a list of ``(step, value)`` curves, one per
    seed; ``scale`` multiplies a panel's values (100 for a rate shown in percent).

    Returns:
        Path: ``path``, the png written (atomically).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    scale = dict(scale or {})
    rows = -(-len(panels) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(5 * columns, 3.5 * rows), squeeze=False)
    for ax in axes.flat[len(panels) :]:
        ax.axis("off")
    for i, (label, by_panel) in enumerate(curves.items()):
        for ax, key in zip(axes.flat, panels, strict=False):
            seeds = [dict(s) for s in by_panel.get(key, []) if s]
            if not seeds:
                continue
            steps = sorted(set.intersection(*(set(s) for s in seeds)))
            if not steps:
                continue
            values = np.array([[s[step] for step in steps] for s in seeds]) * scale.get(key, 1.0)
            ax.plot(steps, values.mean(0), color=f"C{i}", label=label, marker="o", markersize=3)
            if len(seeds) > 1:
                ax.fill_between(steps, values.min(0), values.max(0), color=f"C{i}", alpha=0.2)
    for ax, title in zip(axes.flat, panels.values(), strict=False):
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.set_xlabel(xlabel)
    first = axes.flat[0]
    if first.get_legend_handles_labels()[0]:
        first.legend(fontsize=8)
    fig.tight_layout()
    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi), suffix=".png")
    finally:
        plt.close(fig)


def curve_panels(recipes: Sequence[str]) -> tuple[dict[str, str], str]:
    """The panels of ``curves.png`` (key -> title) and its x label, for runs of ``recipes``."""
    kinds = set(recipes)
    train = {
        frozenset({"ppo"}): "training reward",
        frozenset({"bc"}): "training loss (ACT)",
    }.get(frozenset(kinds), "training: reward (PPO) / loss (BC)")
    xlabel = {frozenset({"ppo"}): "frames", frozenset({"bc"}): "optimisation steps"}.get(
        frozenset(kinds), "frames (PPO) / optimisation steps (BC)"
    )
    panels = {
        "train": train,
        "sr_id": "SR (%) ID",
        "sr_ood": "SR (%) OOD",
        "er_id": "ER ID",
        "er_ood": "ER OOD",
    }
    return panels, xlabel


def collect_curves(
    run_dirs: Sequence[Path | None], results: Sequence[Result], sr_metric: str = "success_once"
) -> tuple[dict[str, dict[str, list]], list[str]]:
    """Each run's curves from its CSV logs (``ppo_logging/`` or ``bc_logging/``, read by
    :func:`sbp_rl.curves.read_scalar`), grouped like the tables: per row (``method``, or
    ``method (task)`` when there are several tasks) and panel, one curve per run (seed). Runs
    without logs (a lone checkpoint) are left out.

    Returns:
        tuple: the curves, and the recipe of each run that has any.
    """
    several_tasks = len({r.task for r in results}) > 1
    curves: dict[str, dict[str, list]] = {}
    recipes = []
    for run_dir, result in zip(run_dirs, results, strict=True):
        logged = [
            r for r in TRAIN_METRIC if run_dir is not None and (run_dir / f"{r}_logging").is_dir()
        ]
        if not logged:
            continue
        recipe = logged[0]
        metrics = {
            "train": TRAIN_METRIC[recipe],
            "sr_id": f"eval/id/{sr_metric}",
            "sr_ood": f"eval/ood/{sr_metric}",
            "er_id": "eval/id/reward",
            "er_ood": "eval/ood/reward",
        }
        found = {key: read_scalar(run_dir, metric) for key, metric in metrics.items()}
        if not any(found.values()):
            continue
        recipes.append(recipe)
        label = f"{result.method} ({result.task})" if several_tasks else result.method
        for key, points in found.items():
            curves.setdefault(label, {}).setdefault(key, []).append(points)
    return curves, recipes
