"""A set of map files: one per (split, scene) under a maps folder, named by one pattern.

``recipes/build_maps`` writes ``<maps_dir>/<split>/scene_<id>.pt``; PPO, BC, the demonstration
collector, the main job and the benchmarks read them through :class:`MapSet`, so the rule that
names a scene's file lives here alone.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sbp_rl.errors import ConfigError
from sbp_rl.paths import resolve_path

__all__ = ["MAP_FILE", "MapSet"]

MAP_FILE = "{split}/scene_{scene_id:03d}.pt"
"""The default ``mapping.map_file`` pattern: what ``recipes/build_maps`` writes under its maps dir."""


@dataclass(frozen=True)
class MapSet:
    """The map files of ``root``, one per scene of each split, named by ``pattern``.

    A task without splits reads split ``"train"``, one without scenes scene 0.

    Args:
        root (str or Path, optional): the maps folder; ``None`` for names only.
        pattern (str): ``str.format`` pattern with ``{split}`` and ``{scene_id}``. Defaults to
            :data:`MAP_FILE`.

    Examples:
        >>> maps = MapSet("/data/maps")
        >>> maps.name("ood", 7), maps.name(None, None)
        ('ood/scene_007.pt', 'train/scene_000.pt')
        >>> maps.path("train", 3)
        PosixPath('/data/maps/train/scene_003.pt')
        >>> sorted(maps.paths("ood", [1, 2]))
        [1, 2]
    """

    root: Path | None = None
    pattern: str = MAP_FILE

    def __post_init__(self) -> None:
        if self.root is not None:
            object.__setattr__(self, "root", Path(self.root).expanduser())
        try:
            self.pattern.format(split="train", scene_id=0)
        except (KeyError, IndexError, ValueError) as err:
            raise ConfigError(
                f"mapping.map_file must be a pattern of {{split}} and {{scene_id}}, got "
                f"{self.pattern!r} ({err!r})"
            ) from err

    @classmethod
    def from_config(cls, mapping: Mapping[str, Any]) -> MapSet:
        """From a recipe's ``mapping`` group: ``map_dir`` (may be null; relative to the launch
        folder, :func:`sbp_rl.paths.resolve_path`) and ``map_file``.

        Examples:
            >>> MapSet.from_config({"map_dir": "/data/maps", "map_file": "{split}_{scene_id}.pt"}).path("ood", 2)
            PosixPath('/data/maps/ood_2.pt')
        """
        root = mapping.get("map_dir")
        root = None if root is None else resolve_path(str(root))
        return cls(root, str(mapping.get("map_file") or MAP_FILE))

    def name(self, split: str | None, scene_id: int | None) -> str:
        """The file of one scene, relative to :attr:`root`."""
        split_name = split if split is not None else "train"
        return self.pattern.format(split=split_name, scene_id=int(scene_id or 0))

    def path(self, split: str | None, scene_id: int | None) -> Path:
        """The file of one scene."""
        if self.root is None:
            raise ConfigError("mapping.map_dir is not set: no map file can be named")
        return self.root / self.name(split, scene_id)

    def paths(self, split: str | None, scene_ids: Iterable[int]) -> dict[int, Path]:
        """``{scene_id: file}`` of ``split``."""
        return {int(i): self.path(split, i) for i in scene_ids}

    def check(
        self, split: str | None, scene_ids: Iterable[int], expect: Mapping[str, Any]
    ) -> dict[int, Path]:
        """The files of ``split``'s scenes, once all are present and each matches ``expect``.

        Args:
            split (str, optional): the split (``None`` reads ``"train"``).
            scene_ids (iterable of int): its scenes.
            expect (Mapping): what every file must match (see
                :func:`sbp_rl.mapping.map_file.load_map`).

        Raises:
            ConfigError: naming the first missing files (and how many are missing), or the
                first file that does not match and what differs.

        Examples:
            >>> try:
            ...     MapSet("/nowhere").check("train", [0], {})
            ... except ConfigError as err:
            ...     print(str(err).split(";")[0])
            mapping.map_dir: missing map file '/nowhere/train/scene_000.pt' (1 of 1 scenes of split 'train'
        """
        from sbp_rl.mapping.map_file import MapFileError, load_map

        files = self.paths(split, scene_ids)
        missing = [str(p) for p in files.values() if not p.is_file()]
        if missing:
            shown = ", ".join(repr(p) for p in missing[:3])
            more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
            raise ConfigError(
                f"mapping.map_dir: missing map file {shown}{more} ({len(missing)} of "
                f"{len(files)} scenes of split {split or 'train'!r}; files follow "
                f"mapping.map_file={self.pattern!r})"
            )
        for path in files.values():
            try:
                load_map(path, expect=expect)
            except MapFileError as err:
                raise ConfigError(
                    f"mapping.map_dir: {err} (the grid comes from mapping.grid, the decoder from "
                    "mapping.decoder, the encoder from mapping.encoder)"
                ) from err
        return files
