"""Every command a user types, run as a command: each recipe and each of its config names and
presets composes through its own ``@hydra.main`` (``python recipes/<r>/<r>.py --cfg job`` and
``sbp-rl <r> --cfg job``), and the main job and the BC study run end to end from a fresh folder
with their smoke configs. A recipe that lost its decorator, an import that broke or a config that
no longer composes fails here."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from sbp_rl.cli import recipe_commands
from tests.recipes.recipe_helpers import run_command

ROOT = Path(__file__).resolve().parents[2]
RECIPES = ROOT / "recipes"
SBP_RL = Path(sys.executable).parent / "sbp-rl"
"""The installed command (``pip install -e .`` puts it beside the interpreter)."""


def run(args: list[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess:
    return run_command(args, cwd, timeout)


def config_variants(folder: Path) -> list[list[str]]:
    """The command-line forms of a recipe's configs: its default, every other config name in its
    folder (``--config-name rl_study``) and every option of its config groups (``preset=cpu``)."""
    variants: list[list[str]] = [[]]
    variants += [
        ["--config-name", p.stem] for p in sorted(folder.glob("*.yaml")) if p.stem != "config"
    ]
    variants += [
        [f"{p.parent.name}={p.stem}"]
        for p in sorted(folder.glob("*/*.yaml"))
        if p.parent.name != "__pycache__"
    ]
    return variants


def command_lines() -> list[list[str]]:
    """``python recipes/<r>/<r>.py [variant] --cfg job`` for every recipe and config variant,
    and ``sbp-rl <command> --cfg job`` for every recipe."""
    lines = []
    for command, name in sorted(recipe_commands().items()):
        folder = RECIPES / name
        for variant in config_variants(folder):
            lines.append([sys.executable, str(folder / f"{name}.py"), *variant, "--cfg", "job"])
        lines.append([str(SBP_RL), command, "--cfg", "job"])
    return lines


def test_the_variants_cover_the_shipped_configs():
    forms = {" ".join(v) for v in config_variants(RECIPES / "quickstart")}
    assert {"", "--config-name rl_study", "--config-name smoke"} <= forms
    assert "preset=cpu" in {" ".join(v) for v in config_variants(RECIPES / "bc")}
    assert len(recipe_commands()) == len(list(RECIPES.glob("*/config.yaml")))


def test_every_config_name_the_docs_mention_exists():
    docs = [ROOT / "README.md", *(ROOT / "docs").rglob("*.md")]
    named = {
        (m.group(1), m.group(2))
        for doc in docs
        for m in re.finditer(
            r"(?:sbp-rl|recipes/)([\w-]+)[^\n`]*?--config-name[ =](\w+)", doc.read_text()
        )
    }
    assert ("quickstart", "rl_study") in named
    for command, config in named:
        folder = RECIPES / command.replace("-", "_").split("/")[0]
        assert (folder / f"{config}.yaml").is_file(), f"docs name {command} --config-name {config}"


def test_every_recipe_composes_as_a_command(tmp_path):
    assert SBP_RL.is_file(), (
        f"{SBP_RL}: the sbp-rl command is not installed beside {sys.executable}"
    )
    lines = command_lines()
    with ThreadPoolExecutor(max_workers=4) as pool:
        done = list(pool.map(lambda args: run(args, tmp_path, timeout=120), lines))
    failed = [
        f"{' '.join(p.args[1:] if p.args[0] == sys.executable else p.args)} -> rc {p.returncode}\n"
        f"{p.stderr[-1500:]}"
        for p in done
        if p.returncode != 0 or not re.search(r"^\w+:", p.stdout, re.M)  # a YAML config printed
    ]
    assert not failed, "\n\n".join(failed)
    assert not list(tmp_path.iterdir())  # --cfg job writes nothing


def table_rows(tables_md: Path) -> list[str]:
    """The method names of a report's first table (its first column, header and rule left out)."""
    first = tables_md.read_text().split("\n\n## ")[0]  # the main job's test table, then others
    lines = [line for line in first.splitlines() if line.startswith("| ")]
    return [line.split("|")[1].strip() for line in lines[1:] if not line.startswith("|---")]


@pytest.mark.slow
@pytest.mark.maniskill
def test_the_main_job_and_the_bc_study_run_end_to_end_as_commands(tmp_path):
    """``sbp-rl quickstart`` and ``sbp-rl bc-study`` with their smoke configs from an empty folder
    (both at once, one core each): exit 0, and the report's three files with every method's row."""
    jobs = {
        "quickstart": ["No map", "Map-RL (offline)", "Oracle map (offline)", "Random policy"],
        "bc-study": [
            "Map-BC",
            "Image-BC",
            "Point Cloud",
            "Uplifted",
            "Proprio-BC",
            "Random policy",
        ],
    }

    def one(command: str) -> subprocess.CompletedProcess:
        folder = tmp_path / command
        folder.mkdir()
        args = [str(SBP_RL), command, "--config-name", "smoke", f"hydra.run.dir={folder / 'run'}"]
        return run(args, folder, timeout=480)

    with ThreadPoolExecutor(max_workers=2) as pool:
        done = dict(zip(jobs, pool.map(one, jobs), strict=True))
    for command, rows in jobs.items():
        proc, out = done[command], tmp_path / command / "run"
        assert proc.returncode == 0, f"sbp-rl {command} --config-name smoke:\n{proc.stderr[-4000:]}"
        for name in ("tables.md", "results.json", "curves.png"):
            assert (out / name).is_file(), f"sbp-rl {command}: no {name}"
        assert table_rows(out / "tables.md") == rows
        results = json.loads((out / "results.json").read_text())
        assert list(results["methods"]) == rows
        for method in results["methods"].values():  # the paper's scale
            assert all(0.0 <= v <= 1.0 for v in method["er_id"] + method["sr_ood"])
