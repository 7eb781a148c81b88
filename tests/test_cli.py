"""The ``sbp-rl`` command: recipes by name from any folder, their help, and errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from sbp_rl import cli

ROOT = Path(__file__).resolve().parents[1]


def test_every_recipe_command_names_its_script_and_the_package_ships_them():
    assert (Path(cli.__file__).parent / "recipes").resolve() == ROOT / "recipes"
    commands = cli.recipe_commands()
    assert sorted(commands.values()) == sorted(cli.GUIDES)  # each shipped recipe has a guide
    assert commands["build-maps"] == "build_maps"
    for command, name in commands.items():
        assert cli.recipe_script(command) == ROOT / "recipes" / name / f"{name}.py"
        assert (ROOT / cli.GUIDES[name]).is_file(), name
    with pytest.raises(KeyError, match="no recipe 'ppo2'"):
        cli.recipe_script("ppo2")


def test_a_new_recipe_is_one_folder(tmp_path, monkeypatch):
    """A toy recipe (a Hydra script, its utils.py and config.yaml in one new folder) runs as
    ``sbp-rl toy-recipe key=value`` with nothing else named anywhere."""
    (tmp_path / "ppo").symlink_to(ROOT / "recipes" / "ppo")
    toy = tmp_path / "toy_recipe"
    toy.mkdir()
    (toy / "config.yaml").write_text("greeting: hello  # what it prints\nrepeat: 1\n")
    (toy / "utils.py").write_text(
        "def line(cfg):\n    return ' '.join([cfg.greeting] * cfg.repeat)\n"
    )
    (toy / "toy_recipe.py").write_text(
        '"""A toy recipe: prints its greeting."""\n'
        "import hydra\n"
        "from utils import line\n\n\n"
        '@hydra.main(config_path="", config_name="config", version_base="1.3")\n'
        "def main(cfg):\n"
        "    print(line(cfg))\n\n\n"
        'if __name__ == "__main__":\n'
        "    main()\n"
    )
    monkeypatch.setenv("SBP_RL_RECIPES", str(tmp_path))
    assert "toy-recipe" in cli.recipe_commands()
    proc = subprocess.run(
        [sys.executable, "-m", "sbp_rl.cli", "toy-recipe", "repeat=2", "hydra.run.dir=."],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().endswith("hello hello")
    assert "A toy recipe" in cli.recipe_help("toy-recipe")


def test_recipe_help_has_the_purpose_the_guide_and_every_commented_option(capsys):
    assert cli.main(["ppo", "--help"]) == 0
    text = capsys.readouterr().out
    assert "PPO with a persistent 3D latent map" in text and "Guide: docs/ppo.md" in text
    assert "eval:\n  interval_frames: 0           # evaluate every this many" in text
    assert cli.main(["build-maps", "-h"]) == 0
    assert "log_interval: 10  # log the fit loss" in capsys.readouterr().out


def test_a_recipe_runs_from_any_folder_with_its_overrides(tmp_path):
    """``sbp-rl evaluate`` outside the checkout: the recipe runs, Hydra reads the overrides (here
    a run that does not exist, so it stops at once with the recipe's own error)."""
    proc = subprocess.run(
        [sys.executable, "-m", "sbp_rl.cli", "evaluate", f"runs=[{tmp_path / 'nothing'}]"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    assert "runs[0]" in proc.stderr and str(tmp_path / "nothing") in proc.stderr


def test_a_missing_recipes_folder_is_named(tmp_path, monkeypatch):
    monkeypatch.setenv("SBP_RL_RECIPES", str(tmp_path))
    with pytest.raises(FileNotFoundError, match="no recipes in .*SBP_RL_RECIPES"):
        cli.recipe_script("ppo")
