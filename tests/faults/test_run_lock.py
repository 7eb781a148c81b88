"""RunLock: one owner per run dir, whatever the timing; a lock ends with its process."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import socket
import subprocess
import sys

import pytest

from sbp_rl.run_lock import LOCK_NAME, RunLock, RunLockError


def test_a_second_owner_is_refused_naming_the_absolute_run_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with RunLock(".") as lock:
        assert lock.held and json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == os.getpid()
        with pytest.raises(RunLockError) as info:
            RunLock(tmp_path).acquire()
        message = str(info.value)
        assert f"run dir {str(tmp_path)!r} is in use by pid {os.getpid()}" in message
        assert f"host {socket.gethostname()!r}" in message
    assert not (tmp_path / LOCK_NAME).exists()  # released
    RunLock(tmp_path).acquire().release()


@pytest.mark.parametrize(
    "content", ["", '{"pid": 12', '{"pid": 1, "host": "elsewhere", "started": 0}']
)
def test_a_lock_file_nobody_holds_is_free(tmp_path, content):
    """An empty file, a torn write, another host's record: no process holds the lock, so the
    file is free (its owner ended, however it ended)."""
    (tmp_path / LOCK_NAME).write_text(content)
    with RunLock(tmp_path):
        assert json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == os.getpid()


def _contend(run_dir: str, barrier, wins) -> None:
    barrier.wait()
    try:
        lock = RunLock(run_dir).acquire()
    except RunLockError:
        barrier.wait()
        return
    wins.put(os.getpid())
    barrier.wait()  # hold until every contender has tried
    lock.release()


@pytest.mark.parametrize("start", ["none", "empty file", "stale record"])
def test_thirty_races_of_three_launches_have_one_owner_each(tmp_path, start):
    ctx = mp.get_context("fork")
    for trial in range(30):
        run_dir = tmp_path / f"t{trial}"
        run_dir.mkdir()
        if start == "empty file":
            (run_dir / LOCK_NAME).write_text("")
        elif start == "stale record":
            (run_dir / LOCK_NAME).write_text('{"pid": 1, "host": "h", "started": 0}')
        barrier, wins = ctx.Barrier(3), ctx.Queue()
        procs = [ctx.Process(target=_contend, args=(str(run_dir), barrier, wins)) for _ in range(3)]
        for p in procs:
            p.start()
        for p in procs:
            p.join(30)
        owners = []
        while not wins.empty():
            owners.append(wins.get())
        assert len(owners) == 1, f"trial {trial}: {len(owners)} owners"


def test_a_lock_ends_with_its_process_and_a_clean_exit_removes_it(tmp_path):
    """kill -9: the kernel lets the lock go (the file stays, free). A clean exit after the cwd
    changed (Hydra changes back to the launch folder before exit hooks run) removes the file."""
    hold = (
        "import sys, time; from sbp_rl.run_lock import lock_run_dir; "
        f"lock_run_dir({str(tmp_path)!r}); print('held', flush=True); time.sleep(60)"
    )
    proc = subprocess.Popen([sys.executable, "-c", hold], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    with pytest.raises(RunLockError, match=f"pid {proc.pid}"):
        RunLock(tmp_path).acquire()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (tmp_path / LOCK_NAME).exists()
    RunLock(tmp_path).acquire().release()

    run_dir = tmp_path / "run"
    clean = (
        "import os; from sbp_rl.run_lock import lock_run_dir; "
        f"os.chdir({str(tmp_path)!r} + '/run'); lock_run_dir(); os.chdir('/')"
    )
    (run_dir).mkdir()
    subprocess.run([sys.executable, "-c", clean], check=True)
    assert not (run_dir / LOCK_NAME).exists()


def test_release_after_the_file_was_replaced_leaves_the_new_file(tmp_path):
    lock = RunLock(tmp_path).acquire()
    (tmp_path / LOCK_NAME).unlink()  # removed by hand while the run lived, then a new run took it
    other = RunLock(tmp_path).acquire()
    lock.release()
    assert (tmp_path / LOCK_NAME).exists() and other.held
    other.release()
