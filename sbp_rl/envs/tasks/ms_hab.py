"""Adapter for the MS-HAB subtasks the SBP paper also evaluates (``PickSubtaskTrain-v0`` and friends).

MS-HAB (ManiSkill-HAB) is not part of ``mani-skill`` 3.0.1: its envs are registered by the separate
``mshab`` package and need the ReplicaCAD scenes, MS-HAB's rearrange task plans and spawn data and
the YCB objects, all under ManiSkill's asset directory (``$MS_ASSET_DIR/data``, default
``~/.maniskill/data``). This adapter checks all of that *before* building anything, so a missing
piece gives a :class:`~sbp_rl.envs.maniskill.MissingAssetError` (or an ``ImportError`` for the
package) that names it, never ManiSkill's interactive download prompt.
"""

from __future__ import annotations

import contextlib
import importlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym

from sbp_rl.envs.errors import MissingAssetError

__all__ = [
    "MS_HAB_SUBTASKS",
    "MS_HAB_TASKS",
    "make_ms_hab_env",
    "ms_hab_env_kwargs",
    "ms_hab_paths",
]

MS_HAB_TASKS = ("tidy_house", "prepare_groceries", "set_table")
"""MS-HAB long-horizon tasks (each has its own task plans)."""

MS_HAB_SUBTASKS = {
    "pick": "PickSubtaskTrain-v0",
    "place": "PlaceSubtaskTrain-v0",
    "open": "OpenSubtaskTrain-v0",
    "close": "CloseSubtaskTrain-v0",
}
"""Env id of each MS-HAB subtask (the split is chosen by the task plan file, not the id)."""

_SPLITS = ("train", "val")
# ManiSkill data source id -> path under ASSET_DIR (as in mani_skill.utils.assets.data)
_ASSETS = {
    "ReplicaCAD": "scene_datasets/replica_cad_dataset",
    "ReplicaCADRearrange": "scene_datasets/replica_cad_dataset/rearrange",
    "ycb": "assets/mani_skill2_ycb",
}


def _asset_root() -> Path:
    base = os.environ.get("MS_ASSET_DIR", os.path.join(os.path.expanduser("~"), ".maniskill"))
    return Path(base) / "data"


def ms_hab_paths(
    task: str = "tidy_house", subtask: str = "pick", split: str = "train"
) -> dict[str, Path]:
    """Where MS-HAB's files for one task / subtask / split are expected (whether or not they exist).

    Args:
        task (str, optional): one of ``MS_HAB_TASKS``. Defaults to ``"tidy_house"``.
        subtask (str, optional): one of ``MS_HAB_SUBTASKS``. Defaults to ``"pick"``.
        split (str, optional): ``"train"`` or ``"val"``. Defaults to ``"train"``.

    Returns:
        dict[str, Path]: ``ReplicaCAD``, ``ReplicaCADRearrange``, ``ycb`` (asset folders), ``task_plan``
        and ``spawn_data`` (files).

    Examples:
        >>> paths = ms_hab_paths("set_table", "pick", "val")
        >>> paths["task_plan"].parts[-4:]
        ('set_table', 'pick', 'val', 'all.json')
    """
    if task not in MS_HAB_TASKS:
        raise ValueError(f"task must be one of {MS_HAB_TASKS}, got {task!r}")
    if subtask not in MS_HAB_SUBTASKS:
        raise ValueError(f"subtask must be one of {tuple(MS_HAB_SUBTASKS)}, got {subtask!r}")
    if split not in _SPLITS:
        raise ValueError(f"split must be one of {_SPLITS}, got {split!r}")
    root = _asset_root()
    paths = {name: root / rel for name, rel in _ASSETS.items()}
    rearrange = paths["ReplicaCADRearrange"]
    paths["task_plan"] = rearrange / "task_plans" / task / subtask / split / "all.json"
    paths["spawn_data"] = rearrange / "spawn_data" / task / subtask / split / "spawn_data.pt"
    return paths


def _check_assets(paths: dict[str, Path]) -> None:
    missing = [f"{name} ({path})" for name, path in paths.items() if not path.exists()]
    if missing:
        raise MissingAssetError(
            "MS-HAB needs assets that are not on disk: "
            + "; ".join(missing)
            + f". ManiSkill looks for them under MS_ASSET_DIR/data (now {str(_asset_root())!r}). Download "
            "them on a machine with internet access (`python -m mani_skill.utils.download_asset "
            "ReplicaCAD`, `... ReplicaCADRearrange`, `... ycb`) and copy them there, or point MS_ASSET_DIR "
            "at a copy."
        )


def _import_mshab():
    try:
        importlib.import_module("mshab.envs")
        return importlib.import_module("mshab.envs.planner")
    except ImportError as err:
        raise ImportError(
            "MS-HAB's envs live in the separate `mshab` package (ManiSkill-HAB), which is not installed: "
            "install it into this environment to run the MS-HAB subtasks."
        ) from err


@contextlib.contextmanager
def _no_prompt() -> Iterator[None]:
    """Turn ManiSkill's interactive download prompt into a MissingAssetError."""
    from mani_skill.utils import download_asset

    def refuse(message: str) -> bool:
        raise MissingAssetError(
            f"ManiSkill asked to download assets ({message}); MS_ASSET_DIR={_asset_root()}"
        )

    original = download_asset.prompt_yes_no
    download_asset.prompt_yes_no = refuse
    try:
        yield
    finally:
        download_asset.prompt_yes_no = original


def ms_hab_env_kwargs(
    task: str = "tidy_house", subtask: str = "pick", split: str = "train"
) -> tuple[str, dict[str, Any]]:
    """The env id and ``gym.make`` kwargs of an MS-HAB subtask, after checking package and assets.

    Importing ``mshab`` registers its envs, so the returned id also works with
    :class:`~sbp_rl.envs.ManiSkillEnv` (``ManiSkillEnv(env_id, robot_uids="fetch", **kwargs)``).

    Args:
        task (str, optional): one of ``MS_HAB_TASKS``. Defaults to ``"tidy_house"``.
        subtask (str, optional): one of ``MS_HAB_SUBTASKS``. Defaults to ``"pick"``.
        split (str, optional): ``"train"`` or ``"val"`` task plans. Defaults to ``"train"``.

    Raises:
        MissingAssetError: ReplicaCAD, its rearrange data, the task plan, the spawn data or YCB is missing.
        ImportError: the ``mshab`` package is not installed.
    """
    paths = ms_hab_paths(task, subtask, split)
    _check_assets(paths)
    planner = _import_mshab()
    plan_data = planner.plan_data_from_file(str(paths["task_plan"]))
    kwargs = {
        "task_plans": plan_data.plans,
        "scene_builder_cls": plan_data.dataset,
        "spawn_data_fp": str(paths["spawn_data"]),
    }
    return MS_HAB_SUBTASKS[subtask], kwargs


def make_ms_hab_env(
    task: str = "tidy_house", subtask: str = "pick", split: str = "train", **make_kwargs: Any
) -> gym.Env:
    """Build an MS-HAB subtask env (Fetch, ``normalized_dense`` reward) with ``gym.make``.

    Args:
        task (str, optional): one of ``MS_HAB_TASKS``. Defaults to ``"tidy_house"``.
        subtask (str, optional): one of ``MS_HAB_SUBTASKS``. Defaults to ``"pick"``.
        split (str, optional): ``"train"`` or ``"val"``. Defaults to ``"train"``.
        **make_kwargs: more ``gym.make`` kwargs (``num_envs``, ``obs_mode``, ``sim_backend``, ...).

    Examples:
        >>> import os
        >>> os.environ["MS_ASSET_DIR"] = "/nonexistent"
        >>> try:
        ...     make_ms_hab_env("tidy_house", "pick")
        ... except FileNotFoundError as err:
        ...     print("ReplicaCAD" in str(err), "MS_ASSET_DIR" in str(err))
        True True
        >>> del os.environ["MS_ASSET_DIR"]
    """
    env_id, kwargs = ms_hab_env_kwargs(task, subtask, split)
    kwargs = {
        "robot_uids": "fetch",
        "reward_mode": "normalized_dense",
        "max_episode_steps": 200,
        **kwargs,
        **make_kwargs,
    }
    with _no_prompt():
        return gym.make(env_id, **kwargs)
