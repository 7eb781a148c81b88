"""The map is memory: the online map follows a moved object, the offline map keeps the stale place."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.maniskill, pytest.mark.slow]

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "memory_demo.py"


def test_online_map_follows_a_moved_cube(tmp_path):
    out = tmp_path / "memory.json"
    cmd = [sys.executable, str(SCRIPT), "--views", "12", "--fit-steps", "300", "--json", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| online + free-space clearing |" in proc.stdout
    r = json.loads(out.read_text())
    moved = r["moved_by_m"]
    assert moved > 0.2
    for name in ("offline", "online", "online_clear_free_space"):
        assert r[name]["before_error_m"] < 0.06, name  # all start from the same, good prior
    # The offline map still points at the old place; the clearing online map follows the cube.
    assert r["offline"]["after_error_m"] > moved - 0.06
    assert r["online_clear_free_space"]["after_error_m"] < 0.06
    # Algorithm 1 alone learns the new place but cannot forget the old one.
    assert r["online"]["after_error_m"] <= r["offline"]["after_error_m"] + 1e-6
