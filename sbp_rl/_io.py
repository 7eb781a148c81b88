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


def load_versioned(
    path: str | os.PathLike,
    *,
    file_format: str,
    max_version: int,
    error: type[Exception],
    what: str,
    map_location: Any = "cpu",
    weights_only: bool = True,
) -> dict:
    """``torch.load`` a ``{"format", "version", ...}`` payload, or raise ``error`` saying what is wrong.

    Args:
        path: the file (it must exist).
        file_format (str): the ``"format"`` string the payload must carry.
        max_version (int): the newest ``"version"`` this code reads.
        error (type): exception raised for an unreadable, foreign or too new file.
        what (str): the kind of file, for messages (e.g. ``"decoder file"``).

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "x.pt"
        >>> _ = atomic_torch_save({"format": "demo", "version": 2}, path)
        >>> load_versioned(path, file_format="demo", max_version=1, error=ValueError, what="demo file")
        Traceback (most recent call last):
        ...
        ValueError: demo file '...x.pt' has format version 2; this sbp-rl reads up to 1
    """
    name = os.fspath(path)
    try:
        payload = torch.load(path, map_location=map_location, weights_only=weights_only)
    except Exception as err:  # truncated zip, bad pickle, foreign objects, ...
        raise error(f"cannot read {what} {name!r} ({type(err).__name__}: {err})") from err
    if not isinstance(payload, dict) or payload.get("format") != file_format:
        raise error(f"{name!r} is not an sbp-rl {what} (format {file_format!r})")
    version = payload.get("version")
    if not isinstance(version, int) or version > max_version:
        raise error(
            f"{what} {name!r} has format version {version!r}; this sbp-rl reads up to {max_version}"
        )
    return payload
