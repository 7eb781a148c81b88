"""Atomic file writes: a file either appears whole under its name or not at all."""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch


def atomic_write(
    path: str | os.PathLike, write: Callable[[str], None], suffix: str = ".tmp"
) -> Path:
    """Call ``write(tmp)`` on a fresh file beside ``path``, then rename it to ``path``.

    The temporary name ends with ``suffix`` (writers that pick a format from the name, such as
    matplotlib, need the real extension) and is created by the writer itself, so the file gets
    the usual permissions of the umask. On any error the temporary file is removed.

    Examples:
        >>> import tempfile
        >>> out = Path(tempfile.mkdtemp()) / "a" / "note.txt"
        >>> atomic_write(out, lambda tmp: Path(tmp).write_text("hi")).read_text()
        'hi'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = str(path.parent / f".{path.name}.{uuid.uuid4().hex}{suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` through :func:`atomic_write`, flushed to disk before the rename."""

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())

    return atomic_write(path, write)
