"""Atomic, resumable training checkpoints: one ``torch.save`` dict per file, plus RNG states.

A checkpoint is a plain dict (model and optimiser state dicts, counters, RNG states as tensors,
plain Python values) wrapped with a format tag, a version and the SHA-256 of its serialised bytes,
read back with ``weights_only=True`` so that no file can run code when it is loaded, and refused
when its bytes no longer match their checksum (``torch.save`` files carry none: a flipped bit in
a weight loads silently). :func:`save_checkpoint`
writes it to a temporary file in the target folder and renames it into place with
:func:`os.replace`, so a reader (or a resumed run after a crash) sees either the previous file or
the complete new one, never a torn write. Files are named ``<prefix>_<step>.pt`` so that
:func:`latest_checkpoint` finds the newest by its step number, not by modification time.

:func:`rng_state` / :func:`set_rng_state` capture and restore Python's, NumPy's and torch's
global generators (CUDA too when available), which is what a loop needs to continue exactly.
"""

from __future__ import annotations

import glob
import hashlib
import io
import os
import random
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sbp_rl._io import atomic_torch_save, load_versioned

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "checkpoint_path",
    "latest_checkpoint",
    "list_checkpoints",
    "load_checkpoint",
    "rng_state",
    "save_checkpoint",
    "set_rng_state",
]

CHECKPOINT_FORMAT = "sbp-rl/checkpoint"
CHECKPOINT_VERSION = 2
"""2: the state is stored as ``torch.save`` bytes with their SHA-256; 1 (still read): as it is."""


class CheckpointError(RuntimeError):
    """A checkpoint file is unreadable, not an sbp-rl checkpoint, or of a newer version."""


def rng_state() -> dict[str, Any]:
    """The states of Python's, NumPy's and torch's global generators (and those of accelerators
    this process has initialised): :class:`torchrl.checkpoint.GlobalRNGState`'s, which holds only
    tensors and plain values, so a checkpoint loads with ``weights_only=True``. A CUDA state is
    left out on restore where CUDA is not available.

    Examples:
        >>> import torch
        >>> state = rng_state()
        >>> a = torch.rand(2)
        >>> set_rng_state(state)
        >>> torch.equal(a, torch.rand(2))
        True
    """
    from torchrl.checkpoint import GlobalRNGState

    return GlobalRNGState().state_dict()


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore generator states captured by :func:`rng_state` (or by this module before it used
    TorchRL's: ``"python"``, ``"numpy"`` as a dict, ``"torch"``, ``"cuda"``).

    Raises:
        KeyError: if ``state`` lacks the Python, NumPy or torch generator's entry.
    """
    if "torch_cpu" in state:
        missing = [k for k in ("python", "numpy") if k not in state]
        if missing:
            raise KeyError(f"rng state lacks {missing}; expected a dict from rng_state()")
        from torchrl.checkpoint import GlobalRNGState

        # a checkpoint of a GPU run resumes on a machine without one: its CUDA state is left out
        absent = {"torch_cuda": torch.cuda.is_available()}
        GlobalRNGState().load_state_dict({k: v for k, v in state.items() if absent.get(k, True)})
        return
    missing = [k for k in ("python", "numpy", "torch") if k not in state]
    if missing:
        raise KeyError(f"rng state lacks {missing}; expected a dict from rng_state()")
    random.setstate(state["python"])
    n = state["numpy"]
    keys = n["keys"].numpy().astype(np.uint32)
    np.random.set_state((n["bit_generator"], keys, n["pos"], n["has_gauss"], n["cached_gaussian"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def checkpoint_path(folder: str | os.PathLike, step: int, prefix: str = "checkpoint") -> Path:
    """The file name of the checkpoint of ``step`` in ``folder``: ``<prefix>_<step:09d>.pt``.

    Examples:
        >>> checkpoint_path("runs/ckpt", 12).name
        'checkpoint_000000012.pt'
    """
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    return Path(folder) / f"{prefix}_{int(step):09d}.pt"


def list_checkpoints(folder: str | os.PathLike, prefix: str = "checkpoint") -> list[Path]:
    """The checkpoint files of ``folder`` named by :func:`checkpoint_path`, oldest step first."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    pattern = re.compile(rf"^{re.escape(prefix)}_(\d+)\.pt$")
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := pattern.match(p.name))]
    return [p for _, p in sorted(found)]


def latest_checkpoint(folder: str | os.PathLike, prefix: str = "checkpoint") -> Path | None:
    """The checkpoint of the highest step in ``folder``, or ``None`` when there is none."""
    files = list_checkpoints(folder, prefix)
    return files[-1] if files else None


def save_checkpoint(
    path: str | os.PathLike,
    state: dict[str, Any],
    *,
    keep: int | None = None,
    protect: Iterable[str | os.PathLike] = (),
) -> Path:
    """Write ``state`` to ``path`` atomically (temporary file in the same folder, then rename).

    Args:
        path (str or os.PathLike): the file; its folder is created if needed.
        state (dict): what to store (state dicts, counters, RNG states, plain Python values).

    Keyword Args:
        keep (int, optional): after writing, keep ``path`` and the ``keep - 1`` newest
            checkpoints of lower steps named like it (same folder and prefix, see
            :func:`checkpoint_path`), and delete the older ones. Checkpoints of higher steps are
            never deleted (they are not this run's past), nor the files in ``protect``. Defaults
            to ``None`` (keep all).
        protect (Iterable[str | os.PathLike]): checkpoints never deleted by ``keep`` (e.g. the
            one an ``eval.json`` names). Defaults to none.

    Returns:
        Path: ``path``.

    Examples:
        >>> import tempfile, torch
        >>> with tempfile.TemporaryDirectory() as d:
        ...     for step in (1, 2, 3):
        ...         _ = save_checkpoint(checkpoint_path(d, step), {"step": step}, keep=2)
        ...     print([p.name for p in list_checkpoints(d)], load_checkpoint(latest_checkpoint(d))["step"])
        ['checkpoint_000000002.pt', 'checkpoint_000000003.pt'] 3
    """
    if not isinstance(state, dict):
        raise TypeError(f"state must be a dict, got {type(state).__name__}")
    if keep is not None and keep < 1:
        raise ValueError(f"keep must be >= 1 or None, got {keep}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(state, buffer)
    data = buffer.getvalue()
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "sha256": hashlib.sha256(data).hexdigest(),
        "state_bytes": data,
    }
    atomic_torch_save(payload, path)
    match = re.match(r"^(.*)_(\d+)\.pt$", path.name)
    if match:  # a writer killed mid-write (kill -9) left its temporary file: one run per folder
        for stale in path.parent.glob(f".{glob.escape(match.group(1))}_*.pt.*.tmp"):
            stale.unlink(missing_ok=True)
    if keep is not None and match:
        step, kept = int(match.group(2)), {Path(p).resolve() for p in protect}
        older = [p for p in list_checkpoints(path.parent, match.group(1)) if _step_of(p) < step]
        for old in older[: max(0, len(older) - (keep - 1))]:
            if old.resolve() not in kept:
                old.unlink(missing_ok=True)
    return path


def _step_of(path: Path) -> int:
    return int(path.stem.rsplit("_", 1)[1])


def load_checkpoint(
    path: str | os.PathLike, *, map_location: torch.device | str | None = "cpu"
) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` and return its ``state`` dict.

    The file is read with ``weights_only=True``: tensors, plain Python values and containers
    only, so a crafted file cannot run code. Checkpoints written before the RNG states were
    stored that way (a pickled NumPy array) are refused with that reason, and so is a file whose
    state no longer matches its SHA-256 (a corrupted copy, a disk fault).

    Raises:
        FileNotFoundError: no file at ``path``.
        CheckpointError: the file is unreadable, corrupt, not an sbp-rl checkpoint, or of a newer
            version.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint file at {os.fspath(path)!r}")
    payload = load_versioned(
        path,
        file_format=CHECKPOINT_FORMAT,
        max_version=CHECKPOINT_VERSION,
        error=CheckpointError,
        what="checkpoint",
        map_location=map_location,
        weights_only=True,
    )
    if payload["version"] < 2:
        return _checked(payload["state"], path)
    data, digest = payload.get("state_bytes"), payload.get("sha256")
    if not isinstance(data, bytes) or hashlib.sha256(data).hexdigest() != digest:
        raise CheckpointError(
            f"checkpoint {os.fspath(path)!r} is corrupt: its state does not match its SHA-256"
        )
    try:
        state = torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except Exception as err:
        raise CheckpointError(
            f"cannot read checkpoint {os.fspath(path)!r} ({type(err).__name__}: {err})"
        ) from err
    return _checked(state, path)


def _checked(state: Any, path: Path) -> Any:
    """``state``, once nothing in it can reach outside the run: its saved ``config`` holds
    resolved values only (an ``${...}`` string would be resolved, ``${oc.env:...}`` reading
    the environment), and every logger ``exp_name`` is a plain folder name (the resumed logger
    rewrites the CSV files under it)."""

    def walk(node: Any, where: str, check) -> None:
        if isinstance(node, Mapping):
            for key, value in node.items():
                walk(value, f"{where}.{key}" if where else str(key), check)
                check(f"{where}.{key}" if where else str(key), key, value)
        elif isinstance(node, list | tuple):
            for i, value in enumerate(node):
                walk(value, f"{where}[{i}]", check)
                check(f"{where}[{i}]", None, value)

    def no_interpolation(where: str, key: Any, value: Any) -> None:
        if isinstance(value, str) and "${" in value:
            raise CheckpointError(
                f"checkpoint {os.fspath(path)!r}: its config holds an interpolation at {where} "
                f"({value!r}); a saved config holds resolved values only"
            )

    def plain_exp_name(where: str, key: Any, value: Any) -> None:
        if key == "exp_name" and (
            not isinstance(value, str)
            or value in ("", ".", "..")
            or any(c in value for c in ("/", "\\", "\0"))
        ):
            raise CheckpointError(
                f"checkpoint {os.fspath(path)!r}: its logger state's {where} ({value!r}) is "
                "not a plain folder name"
            )

    if isinstance(state, Mapping):
        walk(state.get("config"), "config", no_interpolation)
        walk(state.get("logger"), "logger", plain_exp_name)
    return state
