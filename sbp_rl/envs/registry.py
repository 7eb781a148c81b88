"""Looking a task up among ManiSkill's registered tasks (ManiSkill's own and sbp-rl's)."""

from __future__ import annotations

import difflib
from typing import Any

from sbp_rl.errors import ConfigError

__all__ = ["registered_tasks", "task_spec"]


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
