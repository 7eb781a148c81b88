"""The outcome of one expert episode."""

from __future__ import annotations

from dataclasses import dataclass, field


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
