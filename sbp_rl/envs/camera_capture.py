"""A handle on a camera capture that started during an env step and is collected later."""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

from tensordict import TensorDictBase

__all__ = ["CameraCapture"]

CaptureStatus = Literal["requested", "rendering", "done", "dropped"]


class CameraCapture:
    """The frames of one capture of an env's cameras, taken right after one step's physics.

    An env hands one out from ``request_camera_capture()`` (:class:`~sbp_rl.envs.ManiSkillEnv`)
    before the step; the render then runs on the renderer's threads while the caller goes on
    (the rest of that step, later steps), and :meth:`frames` waits for it, once. The env keeps
    the picture valid until it is collected: a later capture or render of the same cameras first
    collects it into this handle, so the frames are always those of the step it was taken at
    (camera poses included). A reset drops it.

    ``status`` is ``"requested"`` (the step has not run yet), ``"rendering"``, ``"done"``
    (collected) or ``"dropped"`` (reset or closed before it was collected).

    Examples:
        >>> from tensordict import TensorDict
        >>> capture = CameraCapture()
        >>> capture.status
        'requested'
        >>> capture.start(lambda: TensorDict(step=3))
        >>> capture.frames()["step"].item(), capture.status
        (3, 'done')
    """

    def __init__(self) -> None:
        self._status: CaptureStatus = "requested"
        self._collect: Callable[[], TensorDictBase] | None = None
        self._frames: TensorDictBase | None = None

    @property
    def status(self) -> CaptureStatus:
        return self._status

    def start(self, collect: Callable[[], TensorDictBase]) -> None:
        """Mark the capture as rendering; ``collect()`` waits for it and returns its frames."""
        if self._status != "requested":
            raise RuntimeError(f"this capture has already started (status {self._status!r})")
        self._collect, self._status = collect, "rendering"

    def settle(self) -> None:
        """Collect the frames now if the capture is still rendering (the env calls it before the
        cameras render again)."""
        if self._status == "rendering":
            self._frames, self._collect = self._collect(), None
            self._status = "done"

    def drop(self) -> None:
        """Forget an uncollected capture (the env calls it at a reset)."""
        if self._status in ("requested", "rendering"):
            self._status, self._collect = "dropped", None

    def frames(self) -> TensorDictBase:
        """The captured frames (waits for the render the first time).

        Raises:
            RuntimeError: the env has not stepped since the request, or the capture was dropped.
        """
        self.settle()
        if self._frames is None:
            why = {
                "requested": "the env has not run the step it was requested for",
                "dropped": "the env was reset or closed before it was collected",
            }[self._status]
            raise RuntimeError(f"no frames in this camera capture: {why}")
        return self._frames

    def __repr__(self) -> str:
        return f"{type(self).__name__}(status={self._status!r})"
