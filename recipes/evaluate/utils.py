"""Pieces of the evaluate recipe: find runs, re-evaluate checkpoints, build tables and figures.

Every function raises :class:`EvaluateError` naming the run, the file or the key at fault (an
eval.json that cannot be read: :class:`sbp_rl.train.eval_files.EvalFileError`).
"""

from __future__ import annotations

import glob as globlib
import math
import os
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sbp_rl._io import atomic_write
from sbp_rl.train.eval_files import METRICS, RANDOM, SPLITS, TABLES, Result, table_of

RECIPE_ROOT = Path(__file__).resolve().parents[1]  # recipes/ (in a wheel: sbp_rl/recipes)
"""The repository root (``recipes/<recipe>/<recipe>.py`` live below it)."""

RECIPES = ("ppo", "bc")
"""Recipes with an eval-only mode (``eval.checkpoint=...``)."""

ENTRY_KEYS = ("path", "method", "task", "recipe")
"""Keys of one ``runs`` entry (only ``path`` is required)."""


class EvaluateError(ValueError):
    """A run, a file or a config value the evaluate recipe cannot use; says which."""


# --------------------------------------------------------------------------------------------- #
# Runs
# --------------------------------------------------------------------------------------------- #
@dataclass(frozen=True)
class RunSpec:
    """One run to tabulate, as given: a path plus optional names that override the run's own.

    Attributes:
        path (Path): a run dir, its ``eval.json``, a checkpoint file or a checkpoint folder.
        label (str): how messages name it (``runs[2]`` or ``glob match ...``).
        method (str | None): the table row; ``None``: from eval.json (or the run's config).
        task (str | None): the task column; ``None``: from eval.json (or the run's config).
        recipe (str | None): ``ppo`` or ``bc`` for re-evaluation; ``None``: from the run.
    """

    path: Path
    label: str
    method: str | None = None
    task: str | None = None
    recipe: str | None = None


def expand_runs(runs: Sequence[Any] | None, pattern: str | None, base: Path) -> list[RunSpec]:
    """The runs of ``runs`` (paths or ``{path, method?, task?, recipe?}``) and of ``pattern``.

    Relative paths and the glob pattern are taken from ``base`` (the launch folder).

    Examples:
        >>> import tempfile
        >>> base = Path(tempfile.mkdtemp())
        >>> [s.method for s in expand_runs([{"path": "a", "method": "Image-RL"}, "b"], None, base)]
        ['Image-RL', None]
    """
    specs: list[RunSpec] = []
    for i, entry in enumerate(runs or []):
        label = f"runs[{i}]"
        if isinstance(entry, str | os.PathLike):
            entry = {"path": entry}
        if not isinstance(entry, Mapping):
            raise EvaluateError(f"{label}: expected a path or a mapping with 'path', got {entry!r}")
        unknown = sorted(set(entry) - set(ENTRY_KEYS))
        if unknown:
            raise EvaluateError(f"{label}: unknown keys {unknown}; allowed: {list(ENTRY_KEYS)}")
        if not entry.get("path"):
            raise EvaluateError(f"{label}: 'path' is missing (a run dir or a checkpoint)")
        recipe = entry.get("recipe")
        if recipe is not None and recipe not in RECIPES:
            raise EvaluateError(f"{label}.recipe must be one of {RECIPES}, got {recipe!r}")
        specs.append(
            RunSpec(
                _absolute(entry["path"], base),
                label,
                entry.get("method"),
                entry.get("task"),
                recipe,
            )
        )
    if pattern:
        matches = sorted(globlib.glob(str(_absolute(pattern, base))))
        dirs = [Path(m) for m in matches if Path(m).is_dir()]
        if not dirs:
            raise EvaluateError(f"glob={pattern!r} matches no run dir (from {base})")
        specs.extend(RunSpec(d, f"glob match {str(d)!r}") for d in dirs)
    if not specs:
        raise EvaluateError(
            "no runs to evaluate: set runs=[...] (run dirs or checkpoints) or glob=..."
        )
    return specs


def _absolute(path: str | os.PathLike, base: Path) -> Path:
    p = Path(os.path.expanduser(str(path)))
    return p if p.is_absolute() else base / p


@dataclass
class Located:
    """What a run path holds: its run dir, eval.json and newest checkpoint (each may be absent)."""

    spec: RunSpec
    run_dir: Path | None
    eval_json: Path | None
    checkpoint: Path | None
    config: dict[str, Any] | None = field(default=None, repr=False)


def locate(spec: RunSpec) -> Located:
    """Find the run dir, eval.json, newest checkpoint and saved config behind ``spec.path``.

    A path is a run dir (it holds ``eval.json``, ``.hydra/`` or ``checkpoints/``), a folder of
    checkpoints (``checkpoint_<n>.pt``), a checkpoint file (``.pt``) or an ``eval.json``.
    """
    from sbp_rl.checkpoint import latest_checkpoint

    p = spec.path
    if not p.exists():
        raise EvaluateError(f"{spec.label}: {str(p)!r} does not exist")
    run_dir = eval_json = checkpoint = None
    if p.is_file():
        if p.name == "eval.json":
            run_dir, eval_json = p.parent, p
        elif p.suffix == ".pt":
            checkpoint = p
            run_dir = _run_dir_above(p.parent)
        else:
            raise EvaluateError(
                f"{spec.label}: {str(p)!r} is neither a run dir, a checkpoint (.pt) nor an eval.json"
            )
    elif (p / "eval.json").is_file() or (p / ".hydra").is_dir() or (p / "checkpoints").is_dir():
        run_dir = p
    else:
        checkpoint = latest_checkpoint(p)
        if checkpoint is None:
            raise EvaluateError(
                f"{spec.label}: {str(p)!r} is not a run dir (no eval.json, .hydra/ or "
                "checkpoints/) and holds no checkpoint_<n>.pt file"
            )
        run_dir = _run_dir_above(p)
    config = _read_yaml(run_dir / ".hydra" / "config.yaml") if run_dir is not None else None
    if run_dir is not None:
        if eval_json is None and (run_dir / "eval.json").is_file():
            eval_json = run_dir / "eval.json"
        if checkpoint is None:
            folder = (config or {}).get("checkpoint", {}).get("dir", "checkpoints")
            checkpoint = (
                latest_checkpoint(run_dir / folder) if (run_dir / folder).is_dir() else None
            )
    return Located(spec, run_dir, eval_json, checkpoint, config)


def _run_dir_above(folder: Path) -> Path | None:
    for d in (folder, folder.parent):
        if (d / ".hydra").is_dir() or (d / "eval.json").is_file():
            return d
    return None


def _read_yaml(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    from omegaconf import OmegaConf

    return OmegaConf.to_container(OmegaConf.load(path), resolve=False)


def _hydra_job_name(run_dir: Path | None) -> str | None:
    if run_dir is None:
        return None
    hydra = _read_yaml(run_dir / ".hydra" / "hydra.yaml") or {}
    return hydra.get("hydra", {}).get("job", {}).get("name")


def run_config(located: Located) -> dict[str, Any] | None:
    """The run's config: ``.hydra/config.yaml`` of its run dir, else the one saved in its checkpoint."""
    if located.config is None and located.checkpoint is not None:
        from sbp_rl.checkpoint import load_checkpoint

        located.config = load_checkpoint(located.checkpoint).get("config")
    return located.config


def detect_recipe(located: Located) -> str:
    """``ppo`` or ``bc``: the entry's ``recipe``, the run's Hydra job name, else its config groups
    (``curriculum`` is PPO's, ``data`` is BC's)."""
    spec = located.spec
    if spec.recipe is not None:
        return spec.recipe
    name = _hydra_job_name(located.run_dir)
    if name in RECIPES:
        return name
    config = run_config(located) or {}
    if "curriculum" in config:
        return "ppo"
    if "data" in config:
        return "bc"
    raise EvaluateError(
        f"{spec.label}: cannot tell which recipe made {str(spec.path)!r} (no .hydra/hydra.yaml "
        f"job name in {RECIPES} and no recognisable config): set recipe: ppo or bc in its entry"
    )


# --------------------------------------------------------------------------------------------- #
# Eval-only mode in a subprocess
# --------------------------------------------------------------------------------------------- #
def hydra_quote(value: str | os.PathLike) -> str:
    r"""A Hydra override value quoted so that any path survives the override grammar.

    Examples:
        >>> hydra_quote("/runs/a=b/it's")
        "'/runs/a=b/it\\'s'"
    """
    text = str(value).replace("\\", "\\\\").replace("'", "\\'")
    return f"'{text}'"


def eval_command(
    recipe: str,
    checkpoint: Path,
    out_dir: Path,
    overrides: Sequence[str] = (),
    python: str | None = None,
) -> list[str]:
    """The eval-only call of ``recipe`` on ``checkpoint``, writing its run dir (and eval.json) to ``out_dir``.

    Examples:
        >>> cmd = eval_command("ppo", Path("/r/ck.pt"), Path("/o/0"), ["eval.random_baseline=true"], "py")
        >>> cmd[1].endswith("recipes/ppo/ppo.py"), cmd[2:]
        (True, ["eval.checkpoint='/r/ck.pt'", "hydra.run.dir='/o/0'", 'eval.random_baseline=true'])
    """
    if recipe not in RECIPES:
        raise EvaluateError(f"recipe must be one of {RECIPES}, got {recipe!r}")
    script = RECIPE_ROOT / recipe / f"{recipe}.py"
    return [
        python or sys.executable,
        str(script),
        f"eval.checkpoint={hydra_quote(checkpoint)}",
        f"hydra.run.dir={hydra_quote(out_dir)}",
        *overrides,
    ]


def reevaluate(
    located: Located,
    out_dir: Path,
    overrides: Sequence[str] = (),
    python: str | None = None,
    cwd: Path | None = None,
) -> Path:
    """Run the recipe's eval-only mode on the run's newest checkpoint; return the new eval.json.

    The subprocess's output goes to ``<out_dir>/eval_only.log``; a failure raises with its tail.
    """
    spec = located.spec
    if located.checkpoint is None:
        raise EvaluateError(
            f"{spec.label}: {str(spec.path)!r} has no checkpoint to evaluate (checkpoints/ is "
            "empty or missing) and no eval.json"
        )
    recipe = detect_recipe(located)
    cmd = eval_command(recipe, located.checkpoint, out_dir, overrides, python)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = out_dir / "eval_only.log"
    with open(log, "w") as f:
        proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=cwd, check=False)
    result = out_dir / "eval.json"
    if proc.returncode != 0 or not result.is_file():
        tail = "\n".join(log.read_text(errors="replace").splitlines()[-15:])
        why = f"exit code {proc.returncode}" if proc.returncode else "no eval.json written"
        raise EvaluateError(
            f"{spec.label}: eval-only run of {recipe} on {str(located.checkpoint)!r} failed "
            f"({why}); log {log}:\n{tail}"
        )
    return result


# --------------------------------------------------------------------------------------------- #
# Aggregation and tables
# --------------------------------------------------------------------------------------------- #
@dataclass(frozen=True)
class Cell:
    """Values of one table cell: a method's metric on a task's split, one value per run."""

    table: str
    method: str
    task: str
    split: str
    metric: str  # "sr" or "er"
    values: tuple[float, ...]

    @property
    def mean(self) -> float:
        return sum(self.values) / len(self.values)

    @property
    def std(self) -> float:
        """Sample standard deviation over runs (0 for a single run)."""
        n = len(self.values)
        if n < 2:
            return 0.0
        m = self.mean
        return math.sqrt(sum((v - m) ** 2 for v in self.values) / (n - 1))


def aggregate(results: Sequence[Result], sr_metric: str = "success_once") -> list[Cell]:
    """Group runs into cells: SR (``sr_metric``) and ER (``reward``) per method, task and split.

    Runs that share a method and a task (seeds) pool their values. A random-policy row is added per
    table and task from the ``random/`` baselines; baselines equal to 3 decimals (the same eval
    seeds in several runs, up to simulation noise) count once.
    """
    if sr_metric not in METRICS:
        raise EvaluateError(f"metrics.sr must be one of {METRICS}, got {sr_metric!r}")
    pooled: dict[tuple[str, str, str, str, str], list[float]] = {}
    seen_random: set[tuple] = set()
    for r in results:
        table = table_of(r.method, where=str(r.source))
        for split in SPLITS:
            for row, prefix in ((r.method, f"eval/{split}/"), (RANDOM, f"eval/{split}/random/")):
                if prefix + sr_metric not in r.metrics:
                    continue
                if row == RANDOM:
                    key = (
                        table,
                        r.task,
                        split,
                        *(round(r.metrics[prefix + m], 3) for m in METRICS),
                    )
                    if key in seen_random:
                        continue
                    seen_random.add(key)
                for metric, name in (("sr", sr_metric), ("er", "reward")):
                    pooled.setdefault((table, row, r.task, split, metric), []).append(
                        r.metrics[prefix + name]
                    )
    return [Cell(*key, tuple(values)) for key, values in pooled.items()]


def format_value(cell: Cell | None, decimals: int = 2) -> str:
    """``"-"`` for no data, ``mean`` for one run, ``mean ± std`` for several; SR in percent.

    Examples:
        >>> format_value(Cell("T", "Image-RL", "t", "id", "sr", (0.5, 0.7)))
        '60.0 ± 14.1'
        >>> format_value(Cell("T", "Image-RL", "t", "id", "er", (3.14159,))), format_value(None)
        ('3.14', '-')
    """
    if cell is None:
        return "-"
    scale, digits = (100.0, 1) if cell.metric == "sr" else (1.0, decimals)
    text = f"{cell.mean * scale:.{digits}f}"
    if len(cell.values) > 1:
        text += f" ± {cell.std * scale:.{digits}f}"
    return text


def columns(tasks: Sequence[str]) -> list[tuple[str, str, str]]:
    """``(task, metric, split)`` per column: tasks x SR/ER x ID/OOD, the paper's order."""
    return [(t, m, s) for t in tasks for m in ("sr", "er") for s in SPLITS]


def task_order(cells: Sequence[Cell], preferred: Sequence[str] | None = None) -> list[str]:
    """Tasks in ``preferred`` order first, then in order of appearance."""
    seen = list(dict.fromkeys(c.task for c in cells))
    first = [t for t in (preferred or []) if t in seen]
    return first + [t for t in seen if t not in first]


def format_tables(
    cells: Sequence[Cell], tasks: Sequence[str] | None = None, decimals: int = 2
) -> str:
    """Markdown tables in the paper's layout: one per table with data, every method row shown
    (``-`` where a run is missing), the random policy last, tasks x SR/ER x ID/OOD as columns."""
    index = {(c.table, c.method, c.task, c.split, c.metric): c for c in cells}
    blocks = []
    for table, methods in TABLES.items():
        own = [c for c in cells if c.table == table]
        if not own:
            continue
        order = task_order(own, tasks)
        cols = columns(order)
        head = ["Method", *(f"{t} {m.upper()} {s.upper()}" for t, m, s in cols)]
        rows = list(methods) + ([RANDOM] if any(c.method == RANDOM for c in own) else [])
        lines = [f"### {table}", "", _row(head), _row(["---"] * len(head))]
        for method in rows:
            values = [format_value(index.get((table, method, *col[::2], col[1]))) for col in cols]
            lines.append(_row([method, *values]))
        runs = {len(c.values) for c in own if c.method != RANDOM}
        n = f"{min(runs)}" if len(runs) == 1 else f"{min(runs)} to {max(runs)}"
        lines += [
            "",
            f"SR: success rate (success once), %; ER: episode return (normalised dense reward); "
            f"ID: training scenes, OOD: novel scenes; mean ± std over runs (seeds) where several "
            f"share a cell ({n} per cell here); -: no run.",
        ]
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks) + "\n"


def _row(values: Sequence[str]) -> str:
    return "| " + " | ".join(values) + " |"


def results_payload(
    results: Sequence[Result], cells: Sequence[Cell], reevaluated: Sequence[bool]
) -> dict[str, Any]:
    """What results.json holds: the runs read and every cell with its values, mean, std and n."""
    return {
        "runs": [
            {
                "eval_json": str(r.source),
                "method": r.method,
                "task": r.task,
                "reevaluated": bool(again),
                "metrics": r.metrics,
            }
            for r, again in zip(results, reevaluated, strict=True)
        ],
        "cells": [
            {
                "table": c.table,
                "method": c.method,
                "task": c.task,
                "split": c.split,
                "metric": c.metric,
                "mean": c.mean,
                "std": c.std,
                "n": len(c.values),
                "values": list(c.values),
            }
            for c in cells
        ],
    }


def write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def plot_bars(
    cells: Sequence[Cell], path: Path, tasks: Sequence[str] | None = None, dpi: int = 100
) -> Path:
    """Bar chart: per task, SR (top) and ER (bottom) of every method with data, ID and OOD bars
    side by side, std over runs as error bars. Written atomically (PNG, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    order = task_order(cells, tasks)
    index = {(c.method, c.task, c.split, c.metric): c for c in cells}
    known = [m for ms in TABLES.values() for m in ms] + [RANDOM]
    fig, axes = plt.subplots(
        2, len(order), figsize=(1.0 + 4.0 * len(order), 6.5), squeeze=False, dpi=dpi
    )
    for j, task in enumerate(order):
        methods = [m for m in known if any((m, task, s, "sr") in index for s in SPLITS)]
        for i, (metric, label, scale) in enumerate(
            (("sr", "SR (%)", 100.0), ("er", "ER (return)", 1.0))
        ):
            ax = axes[i][j]
            width = 0.38
            for k, split in enumerate(SPLITS):
                xs, ys, errs = [], [], []
                for x, m in enumerate(methods):
                    cell = index.get((m, task, split, metric))
                    if cell is not None:
                        xs.append(x + (k - 0.5) * width)
                        ys.append(cell.mean * scale)
                        errs.append(cell.std * scale)
                yerr = errs if any(errs) else None
                color = ("tab:blue", "tab:orange")[k]
                ax.bar(xs, ys, width, yerr=yerr, capsize=3, color=color, label=split.upper())
            ax.set_xticks(range(len(methods)), methods, rotation=20, ha="right", fontsize=8)
            ax.set_ylabel(label)
            if metric == "sr":
                ax.set_ylim(0.0, 100.0)
            if i == 0:
                ax.set_title(task)
                ax.legend(fontsize=8)
            ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp), suffix=Path(path).suffix)
    finally:
        plt.close(fig)


# --------------------------------------------------------------------------------------------- #
# Learning curves
# --------------------------------------------------------------------------------------------- #
TRAIN_METRIC = {"ppo": "train/reward", "bc": "train/loss_act"}
"""The training curve of each recipe: PPO's mean episode reward, BC's action loss."""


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
    located: Sequence[Located], results: Sequence[Result], sr_metric: str = "success_once"
) -> tuple[dict[str, dict[str, list]], list[str]]:
    """Each run's curves from its CSV logs (``ppo_logging/`` or ``bc_logging/``, read by
    :func:`sbp_rl.curves.read_scalar`), grouped like the tables: per row (``method``, or
    ``method (task)`` when there are several tasks) and panel, one curve per run (seed). Runs
    without logs (a lone checkpoint) are left out.

    Returns:
        tuple: the curves, and the recipe of each run that has any.
    """
    from sbp_rl.curves import read_scalar

    several_tasks = len({r.task for r in results}) > 1
    curves: dict[str, dict[str, list]] = {}
    recipes = []
    for loc, result in zip(located, results, strict=True):
        logged = [
            r
            for r in RECIPES
            if loc.run_dir is not None and (loc.run_dir / f"{r}_logging").is_dir()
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
        found = {key: read_scalar(loc.run_dir, metric) for key, metric in metrics.items()}
        if not any(found.values()):
            continue
        recipes.append(recipe)
        label = f"{result.method} ({result.task})" if several_tasks else result.method
        for key, points in found.items():
            curves.setdefault(label, {}).setdefault(key, []).append(points)
    return curves, recipes
