"""Pieces of the evaluate recipe: find runs, re-evaluate checkpoints, build tables and figures.

Every function raises :class:`EvaluateError` naming the run, the file or the key at fault (an
eval.json that cannot be read: :class:`sbp_rl.train.eval_files.EvalFileError`).
"""

from __future__ import annotations

import glob as globlib
import os
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sbp_rl._io import atomic_write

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
        from sbp_rl.checkpoint import CheckpointError, load_checkpoint

        try:
            located.config = load_checkpoint(located.checkpoint).get("config")
        except (CheckpointError, OSError) as err:
            raise EvaluateError(f"{located.spec.label}: {err}") from err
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


def write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))
