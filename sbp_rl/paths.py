"""Paths given in a config: absolute, or relative to the folder a recipe was launched from."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["resolve_path"]


def resolve_path(path: str | os.PathLike) -> Path:
    """A config path: absolute as it is, else relative to the folder the recipe was launched from.

    Inside a Hydra job (``hydra.job.chdir: true``) that is the original working directory, not the
    run dir; outside one, the current directory. ``~`` expands to the home folder.

    Examples:
        >>> resolve_path("/data/maps")
        PosixPath('/data/maps')
        >>> resolve_path("maps") == Path.cwd() / "maps"
        True
    """
    from hydra.utils import to_absolute_path

    return Path(to_absolute_path(str(Path(path).expanduser())))
