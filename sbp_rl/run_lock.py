"""One run per run dir: a lock file holding its owner's pid and host.

Two processes writing one run dir (two launches of the same command, or a rerun while an orphaned
run still writes) mix their configs, logs and checkpoints, and both exit 0. :class:`RunLock`
creates ``<run_dir>/.run.lock`` atomically and refuses a second owner while the first lives; a
lock left by a process that died (``kill -9``, a crash, a reboot) is taken over. Written by hand:
``fcntl`` locks vanish with their process but say nothing about who holds them, and the owner's
pid and host are what the error must name.
"""

from __future__ import annotations

import atexit
import json
import os
import socket
import time
from pathlib import Path
from types import TracebackType

__all__ = ["RunLock", "RunLockError", "lock_run_dir"]

LOCK_NAME = ".run.lock"


class RunLockError(RuntimeError):
    """The run dir is in use by another living process."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


class RunLock:
    """Hold ``<run_dir>/.run.lock`` for the life of a ``with`` block (or :meth:`acquire` /
    :meth:`release`).

    Args:
        run_dir (str | os.PathLike): the run dir (created if needed).

    Raises:
        RunLockError: on :meth:`acquire`, while another living process holds the lock (on this
            host), or when a process of another host holds it (its liveness cannot be checked
            from here: remove the file once that run has ended).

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

    def __init__(self, run_dir: str | os.PathLike) -> None:
        self.path = Path(run_dir) / LOCK_NAME
        self.held = False

    def acquire(self) -> RunLock:
        """Take the lock (taking over one whose owner is dead); returns ``self``."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                owner = self._owner()
                if owner is not None and self._lives(owner):
                    since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(owner["started"]))
                    raise RunLockError(
                        f"run dir {os.fspath(self.path.parent)!r} is in use by pid "
                        f"{owner['pid']} on host {owner['host']!r} since {since} (lock file "
                        f"{os.fspath(self.path)!r}); stop that run or use another run dir"
                    ) from None
                self.path.unlink(missing_ok=True)  # its owner is dead: take it over
                continue
            with os.fdopen(fd, "w") as f:
                json.dump(me, f)
            self.held = True
            return self
        raise RunLockError(f"could not take the lock file {os.fspath(self.path)!r}")

    def _owner(self) -> dict | None:
        try:
            owner = json.loads(self.path.read_text())
            return {
                "pid": int(owner["pid"]),
                "host": str(owner["host"]),
                "started": float(owner["started"]),
            }
        except (OSError, ValueError, KeyError, TypeError):
            return None  # unreadable (a torn write of a dead owner): stale

    @staticmethod
    def _lives(owner: dict) -> bool:
        if owner["host"] != socket.gethostname():
            return True  # cannot tell: refuse rather than mix two runs
        return _alive(owner["pid"])

    def release(self) -> None:
        """Remove the lock file if this object holds it."""
        if self.held:
            owner = self._owner()
            if owner is not None and owner["pid"] == os.getpid():
                self.path.unlink(missing_ok=True)
            self.held = False

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.release()


def lock_run_dir(run_dir: str | os.PathLike = ".") -> RunLock:
    """Take ``run_dir``'s lock for the rest of this process (released at exit; a process killed
    outright leaves a stale lock that the next run takes over).

    Raises:
        RunLockError: another living process holds it.
    """
    lock = RunLock(run_dir).acquire()
    atexit.register(lock.release)
    return lock
