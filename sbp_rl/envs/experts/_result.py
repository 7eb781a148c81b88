"""The outcome of one expert episode."""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym


@dataclass
class ExpertResult:
    """What an expert did in one episode.

    Attributes:
        success (bool): the env reported ``info["success"]`` at the last step the expert took.
        steps (int): env steps taken since the reset.
        failure (str | None): the phase that failed (e.g. ``"plan: grasp red cube"``), None on success.
        info (dict): the env's ``info`` at the last step (batched tensors, as ManiSkill returns them).

    Examples:
        >>> ExpertResult(success=True, steps=120)
        ExpertResult(success=True, steps=120, failure=None)
    """

    success: bool
    steps: int
    failure: str | None = None
    info: dict = field(default_factory=dict, repr=False)


def episode_limit(env: gym.Env) -> int | None:
    """The step limit of ``env``'s time-limit wrapper (or its registration), None when it has none."""
    e = env
    while e is not None:
        limit = getattr(e, "_max_episode_steps", None)
        if limit is not None:
            return int(limit)
        e = getattr(e, "env", None)
    from mani_skill.utils.registration import REGISTERED_ENVS

    spec = REGISTERED_ENVS.get(getattr(env.unwrapped.spec, "id", None) or "")
    return None if spec is None else spec.max_episode_steps


def finish(env: gym.Env, steps: int, info: dict, failure: str | None) -> ExpertResult:
    """An :class:`ExpertResult` that counts as a success only if the env says so within its step limit."""
    limit = episode_limit(env)
    success = failure is None and bool(info["success"][0])
    if success and limit is not None and steps > limit:
        success, failure = False, f"time limit: {steps} > {limit} steps"
    elif failure is None and not success:
        failure = "final check: no success"
    return ExpertResult(success, steps, failure, info)
