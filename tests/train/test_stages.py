"""The stage runner with stages at once: order by ``after``, failures, names."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from sbp_rl.train.stages import Stage, StageError, run_all


def stage(tmp_path: Path, name: str, code: str, after: tuple[str, ...] = ()) -> Stage:
    """A stage that runs ``code`` and then writes its output ``done``; ``out`` is its folder."""
    run_dir = tmp_path / name
    write = f"import time, pathlib; out = pathlib.Path({str(run_dir)!r}); {code}; "
    write += "(out / 'done').write_text(str(time.time()))"
    return Stage(
        name, name, (sys.executable, "-c", write), run_dir, (run_dir / "done",), after=after
    )


def started(s: Stage) -> float:
    return float((s.run_dir / "start").read_text())


def finished(s: Stage) -> float:
    return float((s.run_dir / "done").read_text())


START = "(out / 'start').write_text(str(time.time())); time.sleep(1.5)"


def test_two_at_once_and_a_stage_after_the_ones_it_reads(tmp_path):
    a, b = stage(tmp_path, "a", START), stage(tmp_path, "b", START)
    c = stage(tmp_path, "c", START, after=("a", "b"))
    timings = run_all([a, b, c], tmp_path, tmp_path, {}, lambda line: None, jobs=2)
    assert set(timings) == {"a", "b", "c"}
    assert started(b) < finished(a) and started(a) < finished(b)  # a and b overlapped
    assert started(c) >= max(finished(a), finished(b))  # c waited for both
    again = run_all([a, b, c], tmp_path, tmp_path, {}, lambda line: None, jobs=2)
    assert again == timings  # done already: the markers' seconds, nothing run


def test_a_failure_lets_the_running_stage_finish_and_starts_nothing_after_it(tmp_path):
    bad = stage(tmp_path, "bad", "raise SystemExit(3)")
    slow = stage(tmp_path, "slow", START)
    later = stage(tmp_path, "later", "pass", after=("bad",))
    with pytest.raises(StageError, match=r"stage bad failed \(exit code 3\)"):
        run_all([bad, slow, later], tmp_path, tmp_path, {}, lambda line: None, jobs=2)
    assert (slow.run_dir / "done").is_file()  # it was running: it finished
    assert not later.run_dir.exists()  # it reads the failed stage: never started


def test_stage_names_are_unique(tmp_path):
    a = stage(tmp_path, "a", "pass")
    with pytest.raises(ValueError, match=r"stages share a name: \['a'\]"):
        run_all([a, a], tmp_path, tmp_path, {}, lambda line: None, jobs=2)
