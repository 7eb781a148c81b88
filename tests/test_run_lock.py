"""RunLock: one living owner per run dir; stale locks are taken over."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import pytest

from sbp_rl.run_lock import LOCK_NAME, RunLock, RunLockError


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def write_lock(folder, pid: int, host: str | None = None) -> None:
    owner = {"pid": pid, "host": host or socket.gethostname(), "started": 0.0}
    (folder / LOCK_NAME).write_text(json.dumps(owner))


def test_a_second_owner_is_refused_while_the_first_lives(tmp_path):
    with RunLock(tmp_path) as lock:
        assert lock.held and json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == os.getpid()
        with pytest.raises(RunLockError, match=rf"in use by pid {os.getpid()} on host"):
            RunLock(tmp_path).acquire()
    assert not (tmp_path / LOCK_NAME).exists()  # released
    RunLock(tmp_path).acquire().release()


@pytest.mark.parametrize("content", ["dead", "torn", "other host"])
def test_stale_locks_are_taken_over_and_other_hosts_refused(tmp_path, content):
    if content == "dead":
        write_lock(tmp_path, dead_pid())
    elif content == "torn":
        (tmp_path / LOCK_NAME).write_text('{"pid": 12')
    else:
        write_lock(tmp_path, os.getpid(), host="elsewhere")
        with pytest.raises(RunLockError, match="on host 'elsewhere'"):
            RunLock(tmp_path).acquire()
        return
    with RunLock(tmp_path):
        assert json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == os.getpid()


def test_release_leaves_another_owners_lock(tmp_path):
    lock = RunLock(tmp_path).acquire()
    write_lock(tmp_path, os.getppid())  # taken over meanwhile (its owner thought us dead)
    lock.release()
    assert (tmp_path / LOCK_NAME).exists()
