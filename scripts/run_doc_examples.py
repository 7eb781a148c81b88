"""Run every ``python`` code block of README.md and docs/*.md as written, each in a fresh process
from the repository root, and report which failed.

A block preceded by ``<!-- needs: <what> -->`` runs only when ``--have <what>`` says it is there:
``main-job`` (the outputs of ``sbp-rl quickstart``, in ``outputs/quickstart``), ``demos`` (a
``recipes/collect_demos`` run's default file), ``ms-hab-assets`` (ManiSkill's ReplicaCAD and
MS-HAB data). Every other block must run on a fresh clone.

    python scripts/run_doc_examples.py                       # the blocks that need nothing
    python scripts/run_doc_examples.py --have main-job       # after the main job, as a new user would
    python scripts/run_doc_examples.py --list
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NEEDS = ("main-job", "demos", "ms-hab-assets")
_BLOCK = re.compile(r"(?:<!-- needs: (?P<needs>[\w-]+) -->\n)?```python\n(?P<code>.*?)```", re.S)


@dataclass(frozen=True)
class Example:
    """One ``python`` code block: where it is, what it needs, its code."""

    path: Path
    line: int
    needs: str | None
    code: str

    @property
    def name(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def examples(root: Path = ROOT) -> list[Example]:
    """Every ``python`` block of README.md and docs/*.md, in file order."""
    found = []
    for path in [root / "README.md", *sorted((root / "docs").glob("*.md"))]:
        text = path.read_text()
        for m in _BLOCK.finditer(text):
            needs = m.group("needs")
            if needs is not None and needs not in NEEDS:
                raise ValueError(f"{path}: unknown 'needs: {needs}' (known: {NEEDS})")
            line = text.count("\n", 0, m.start("code"))
            found.append(Example(path, line, needs, m.group("code")))
    return found


def run(example: Example, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run one block with this interpreter, from the repository root."""
    return subprocess.run(
        [sys.executable, "-c", example.code],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--have", nargs="*", default=[], choices=NEEDS)
    parser.add_argument("--list", action="store_true", help="list the blocks and what they need")
    args = parser.parse_args()
    failed = 0
    for ex in examples():
        if args.list:
            print(f"{ex.name}  needs: {ex.needs or '-'}")
            continue
        if ex.needs is not None and ex.needs not in args.have:
            print(f"skip  {ex.name} (needs {ex.needs})")
            continue
        proc = run(ex)
        print(f"{'ok  ' if proc.returncode == 0 else 'FAIL'}  {ex.name}", flush=True)
        if proc.returncode:
            failed += 1
            print(proc.stderr[-3000:])
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
