"""The README's and the docs' code blocks run as written (those that need no prior run's outputs;
``python scripts/run_doc_examples.py --have main-job`` runs the rest after the main job)."""

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location(
    "run_doc_examples", ROOT / "scripts/run_doc_examples.py"
)
runner = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = runner
_spec.loader.exec_module(runner)

EXAMPLES = runner.examples()


def test_every_block_is_found_and_says_what_it_needs():
    names = {ex.path.name for ex in EXAMPLES}
    assert {"README.md", "tasks.md", "mapping.md", "collect_demos.md"} <= names
    assert {ex.needs for ex in EXAMPLES} <= {None, *runner.NEEDS}


@pytest.mark.maniskill
@pytest.mark.parametrize(
    "example", [ex for ex in EXAMPLES if ex.needs is None], ids=lambda ex: ex.name
)
def test_block_runs_as_written(example):
    proc = runner.run(example, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
