"""One run per run dir: an exclusive ``flock`` on ``<run_dir>/.run.lock``, which names its owner.

Two processes writing one run dir (two launches of the same command, or a rerun while an orphaned
run still writes) mix their configs, logs and checkpoints, and both exit 0. :class:`RunLock` holds
an exclusive, non-blocking ``fcntl.flock`` on ``<run_dir>/.run.lock`` for the life of the run and
writes its pid, host and start time into the file for the message a second launch gets. The
kernel releases the lock with the process however it ends (``kill -9``, a crash), so a lock file
left behind is free by construction: no liveness guess, no pid reuse, no window in which a file
exists but names no owner. Written by hand because the message must name the owner, which
``flock`` alone does not say; the inode check after locking is what keeps a launch that opened
the file just before its owner released it from locking a file no longer at the path.
"""

from __future__ import annotations

import atexit
import fcntl
import json
import os
import socket
import time
from pathlib import Path
from types import TracebackType

__all__ = ["LOCK_NAME", "RunLock", "RunLockError", "lock_run_dir"]

LOCK_NAME = ".run.lock"


class RunLockError(RuntimeError):
    """The run dir is in use by another process."""


class RunLock:
    """Hold ``<run_dir>/.run.lock`` for the life of a ``with`` block (or :meth:`acquire` /
    :meth:`release`); the path is made absolute at once (a recipe's cwd changes under Hydra).

    Args:
        run_dir (str | os.PathLike): the run dir (created if needed).
        name (str): the lock file's name in it. Defaults to ``".run.lock"``; an output file
            shared by runs of different dirs takes its own (``".demos.h5.lock"``).

    Raises:
        RunLockError: on :meth:`acquire`, while another process holds the lock (the message
            names the absolute run dir and what the owner wrote: pid, host, start).

    Examples:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp()
        >>> with RunLock(folder):
        ...     try:
        ...         RunLock(folder).acquire()
        ...     except RunLockError as err:
        ...         print(str(err).split(" (")[0])
        run dir ... is in use by pid ...
    """

    def __init__(self, run_dir: str | os.PathLike, name: str = LOCK_NAME) -> None:
        self.path = Path(run_dir).resolve() / name
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        """Whether this object holds the lock."""
        return self._fd is not None

    def acquire(self) -> RunLock:
        """Take the lock; returns ``self``."""
        if self._fd is not None:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                owner = _read(fd)
                os.close(fd)
                raise RunLockError(
                    f"run dir {os.fspath(self.path.parent)!r} is in use by {_describe(owner)} "
                    f"(lock file {os.fspath(self.path)!r}); stop that run or use another run dir"
                ) from None
            if not _same_file(fd, self.path):  # released and removed meanwhile: lock the new one
                os.close(fd)
                continue
            me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(me).encode(), 0)
            self._fd = fd
            return self

    def release(self) -> None:
        """Remove the lock file and let the lock go (a no-op unless held)."""
        if self._fd is None:
            return
        if _same_file(self._fd, self.path):
            self.path.unlink(missing_ok=True)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.release()


def _same_file(fd: int, path: Path) -> bool:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    held = os.fstat(fd)
    return (st.st_dev, st.st_ino) == (held.st_dev, held.st_ino)


def _read(fd: int) -> dict | None:
    try:
        owner = json.loads(os.pread(fd, 4096, 0).decode())
        return {"pid": int(owner["pid"]), "host": str(owner["host"]), "started": owner["started"]}
    except (OSError, ValueError, KeyError, TypeError):
        return None  # its owner has locked the file and not yet written it


def _describe(owner: dict | None) -> str:
    if owner is None:
        return "a process that is starting"
    since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(owner["started"])))
    return f"pid {owner['pid']} on host {owner['host']!r} since {since}"


def lock_run_dir(run_dir: str | os.PathLike = ".", name: str = LOCK_NAME) -> RunLock:
    """Take ``run_dir``'s lock (``name`` in it) for the rest of this process (released at exit,
    and by the kernel whenever the process ends).

    Raises:
        RunLockError: another process holds it.
    """
    lock = RunLock(run_dir, name).acquire()
    atexit.register(lock.release)
    return lock
