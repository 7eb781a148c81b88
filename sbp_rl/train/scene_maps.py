"""Which scenes a run reads maps of, and where those files are: what the PPO and BC recipes share.

A run evaluates on its training split (``id``) and, for a task with scene splits, a novel one
(``ood``). Each scene of a split has one map file (:class:`~sbp_rl.mapping.map_set.MapSet`,
``mapping.map_dir`` / ``mapping.map_file``); a task without scene ids has one map, scene 0's.

Examples:
    >>> from omegaconf import OmegaConf
    >>> cfg = OmegaConf.create({"env": {"env_id": "TabletopReach-v1", "split": "train",
    ...     "kwargs": {"scene_id": 7}}, "eval": {"ood_split": "ood"},
    ...     "mapping": {"scene_ids": None}})
    >>> eval_splits(cfg), scene_ids(cfg, "train")
    ({'id': 'train', 'ood': 'ood'}, [7])
"""

from __future__ import annotations

from collections.abc import Iterable

from omegaconf import DictConfig, OmegaConf
from torch import nn

from sbp_rl.envs.registry import task_scene_ids
from sbp_rl.errors import ConfigError
from sbp_rl.mapping.config import map_expect
from sbp_rl.mapping.map_set import MapSet

__all__ = ["check_maps", "eval_splits", "scene_ids"]


def eval_splits(cfg: DictConfig, evaluates: bool = True) -> dict[str, str | None]:
    """Evaluation name -> task split: ``id`` is the training split (``env.split``), ``ood`` the
    novel one (``eval.ood_split``), there only when the run ``evaluates`` and the task has
    splits."""
    splits: dict[str, str | None] = {"id": cfg.env.split}
    if evaluates and cfg.env.split is not None and cfg.eval.ood_split:
        splits["ood"] = cfg.eval.ood_split
    return splits


def scene_ids(cfg: DictConfig, split: str | None, *, listed: bool = True) -> list[int] | None:
    """The scenes of ``split`` that need a map: ``mapping.scene_ids`` (with ``listed``), else
    the one ``env.kwargs.scene_id`` fixes, else every scene of the task's split; ``None`` for a
    task without scene ids (one map, scene 0's file).

    Raises:
        ConfigError: for a split the task does not have.
    """
    if listed and cfg.mapping.scene_ids is not None:
        return [int(i) for i in cfg.mapping.scene_ids]
    fixed = OmegaConf.select(cfg, "env.kwargs.scene_id", default=None)
    if fixed is not None:
        return [int(fixed)]
    name = split if split is not None else "train"
    try:
        ids = task_scene_ids(cfg.env.env_id, name)
    except ValueError as err:
        raise ConfigError(f"{cfg.env.env_id} has no scene split {name!r}") from err
    return None if ids is None else [int(i) for i in ids]


def check_maps(cfg: DictConfig, decoder: nn.Module, splits: Iterable[str | None]) -> None:
    """Check every map file ``splits`` need (present; fitted on the run's grid, encoder and
    ``decoder``), before any work.

    Raises:
        ConfigError: naming the first missing or mismatching file.
    """
    expect, maps = map_expect(cfg.mapping, decoder), MapSet.from_config(cfg.mapping)
    for split in dict.fromkeys(splits):
        maps.check(split, scene_ids(cfg, split) or [0], expect)
