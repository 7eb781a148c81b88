"""Looking a task up among ManiSkill's registered tasks (ManiSkill's own and sbp-rl's): its class,
its scene splits and its expert.

A task declares what the library needs to know of it on its own class, next to its code: its
scene splits (``scene_splits``: split name -> scene ids, for tasks whose ``scene_id`` picks an
arrangement) and its demonstration expert (``expert``: an :class:`Expert`). Adding a task is one
new file under ``sbp_rl/envs/tasks/`` and its import in ``sbp_rl/envs/tasks/__init__.py``.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from sbp_rl.errors import ConfigError

__all__ = [
    "JOINT_POS",
    "MANISKILL_EXPERTS",
    "Expert",
    "registered_tasks",
    "task_expert",
    "task_scene_ids",
    "task_spec",
    "task_splits",
]


@dataclass(frozen=True)
class Expert:
    """A demonstration expert of one task: a ``solve(env, seed=..., options=...)`` function.

    Attributes:
        module (str): where the solver lives.
        function (str): its name.
        control_modes (tuple[str, ...]): controllers it can drive; the first is the default.
        source_type (str): ``RecordEpisode``'s ``source_type`` (``"motionplanning"``, ...).
        takes_options (bool): the solver accepts reset options (scene ids).

    Examples:
        >>> Expert("math", "sqrt", ("pd_joint_pos",), "scripted", False).load()(9.0)
        3.0
    """

    module: str
    function: str
    control_modes: tuple[str, ...]
    source_type: str
    takes_options: bool

    def load(self) -> Callable[..., Any]:
        """The solver function (imported now: motion planners are heavy)."""
        return getattr(importlib.import_module(self.module), self.function)


_MS_SOLUTIONS = "mani_skill.examples.motionplanning.panda.solutions"
JOINT_POS = ("pd_joint_pos", "pd_joint_pos_vel")
"""The joint-position controllers that motion-planning experts drive."""

MANISKILL_EXPERTS: Mapping[str, Expert] = {
    "PickCube-v1": Expert(_MS_SOLUTIONS, "solvePickCube", JOINT_POS, "motionplanning", False),
    "StackCube-v1": Expert(_MS_SOLUTIONS, "solveStackCube", JOINT_POS, "motionplanning", False),
    "PushCube-v1": Expert(_MS_SOLUTIONS, "solvePushCube", JOINT_POS, "motionplanning", False),
}
"""ManiSkill's own motion-planning solutions (no scenes; they reset with a seed only): their
classes are ManiSkill's, so they are named here rather than on the class."""


def registered_tasks() -> dict[str, Any]:
    """Task id -> ManiSkill ``EnvSpec`` of every registered task, sbp-rl's included.

    Importing this registers ManiSkill's tasks and :mod:`sbp_rl.envs.tasks`.

    Examples:
        >>> tasks = registered_tasks()
        >>> "PickCube-v1" in tasks, "SequentialPickPlace-v1" in tasks
        (True, True)
    """
    import mani_skill.envs  # noqa: F401  (registers ManiSkill's tasks)
    from mani_skill.utils.registration import REGISTERED_ENVS

    import sbp_rl.envs.tasks  # noqa: F401  (registers sbp-rl's tasks)

    return REGISTERED_ENVS


def task_spec(env_id: str, key: str) -> Any:
    """The ManiSkill ``EnvSpec`` of ``env_id`` (its ``cls`` is the task class).

    Args:
        env_id (str): the task id.
        key (str): the config key that named it (``"env.env_id"``), named in the error.

    Raises:
        ConfigError: ``env_id`` is not registered (the message suggests close ids).

    Examples:
        >>> task_spec("PickCube-v1", "env.env_id").cls.__name__
        'PickCubeEnv'
        >>> try:
        ...     task_spec("PickCub-v1", "env.task")
        ... except ConfigError as err:
        ...     print(str(err).split(";")[0])
        env.task 'PickCub-v1' is not a registered ManiSkill task
    """
    tasks = registered_tasks()
    if env_id not in tasks:
        close = difflib.get_close_matches(str(env_id), list(tasks), n=3)
        raise ConfigError(
            f"{key} {env_id!r} is not a registered ManiSkill task"
            + (f"; did you mean {close}?" if close else "")
        )
    return tasks[env_id]


def _task_class(env_id: str) -> type | None:
    spec = registered_tasks().get(env_id)
    return None if spec is None else spec.cls


def task_splits(env_id: str) -> dict[str, tuple[int, ...]] | None:
    """Split name -> scene ids of a task with scenes (its class's ``scene_splits``); ``None`` for
    any other task, or an id that is not registered.

    Examples:
        >>> {s: len(ids) for s, ids in task_splits("SequentialPickPlace-v1").items()}
        {'train': 100, 'ood': 20, 'val': 20, 'test': 20}
        >>> task_splits("OutOfViewPick-v1")["ood"]
        (1,)
        >>> task_splits("PickCube-v1") is None
        True
    """
    splits = getattr(_task_class(env_id), "scene_splits", None)
    return None if splits is None else {s: tuple(ids) for s, ids in splits.items()}


def task_scene_ids(env_id: str, split: str) -> tuple[int, ...] | None:
    """The scene ids of ``split`` of a task with scenes; ``None`` for any other task.

    Raises:
        ValueError: the task has scenes but no split ``split`` (the message lists its splits).

    Examples:
        >>> task_scene_ids("SequentialPickPlace-v1", "ood")[-3:]
        (17, 18, 19)
        >>> task_scene_ids("PickCube-v1", "train") is None
        True
    """
    splits = task_splits(env_id)
    if splits is None:
        return None
    if split not in splits:
        raise ValueError(f"{env_id} has no scene split {split!r}; its splits: {sorted(splits)}")
    return splits[split]


def task_expert(env_id: str) -> Expert | None:
    """The demonstration expert of a task: its class's ``expert``, else ManiSkill's own solution
    (:data:`MANISKILL_EXPERTS`); ``None`` when it has none.

    Examples:
        >>> task_expert("SequentialPickPlace-v1").function, task_expert("TabletopReach-v1").function
        ('solve_sequential_pick_place', 'solve_tabletop_reach')
        >>> task_expert("PushT-v1") is None
        True
        >>> task_expert("PickCube-v1").source_type
        'motionplanning'
    """
    expert = getattr(_task_class(env_id), "expert", None)
    return expert if expert is not None else MANISKILL_EXPERTS.get(env_id)
