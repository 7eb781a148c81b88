"""Videos of episodes: the policy's camera beside the task's overview camera, as mp4 files.

ManiSkill's ``RecordEpisode`` wraps a gym env for the whole run; an evaluation wants a few
episodes of an env that is already built (a TorchRL env, transforms and all), from whatever
``obs_mode`` it runs in. :class:`EpisodeVideo` renders both cameras on demand between steps
and writes the frames with imageio's ffmpeg (installed with ManiSkill).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["EpisodeVideo"]


class EpisodeVideo:
    """The frames of one episode of sub-env 0, and the mp4 file they make.

    Each frame is a sensor camera (the policy's egocentric view; the first camera by default)
    beside the task's human-render camera (ManiSkill's overview, the one its own videos show),
    both scaled to ``height`` pixels. The cameras render when :meth:`capture` is called (about
    40 ms for a 128 px sensor and 90 ms for the 512 px overview on a CPU), whatever the env's
    ``obs_mode``.

    Args:
        env: a :class:`~sbp_rl.envs.maniskill.ManiSkillEnv`, or a TorchRL env whose
            ``base_env`` is one.
        camera (str, optional): the sensor camera. Defaults to the env's first.
        height (int): the frames' height in pixels (even). Defaults to ``256``.

    Examples:
        >>> import tempfile
        >>> from sbp_rl.envs.maniskill import ManiSkillEnv
        >>> env = ManiSkillEnv("PickCube-v1", obs_mode="state", sim_backend="cpu")
        >>> video = EpisodeVideo(env, height=64)
        >>> td = env.reset()
        >>> video.capture()
        >>> for _ in range(2):
        ...     td = env.rand_step()
        ...     video.capture_step(td["next"])
        >>> len(video), video.frames[0].shape
        (3, (64, 128, 3))
        >>> video.write(Path(tempfile.mkdtemp()) / "episode.mp4").stat().st_size > 0
        True
        >>> env.close()
    """

    def __init__(self, env: Any, camera: str | None = None, height: int = 256) -> None:
        if height < 2 or height % 2:
            raise ValueError(f"EpisodeVideo: height must be an even number >= 2, got {height!r}")
        base = getattr(env, "base_env", env)
        if not hasattr(base, "render_cameras"):
            raise TypeError(
                f"EpisodeVideo: {type(base).__name__} is not a ManiSkillEnv (it has no "
                "render_cameras); videos need ManiSkill's cameras"
            )
        names = base.camera_names
        if camera is None and not names:
            raise ValueError("EpisodeVideo: the env has no sensor camera")
        if camera is not None and camera not in names:
            raise ValueError(f"EpisodeVideo: no camera {camera!r}; the env has {names}")
        self.env = base
        self.camera = camera if camera is not None else names[0]
        self.height = height
        self.frames: list[np.ndarray] = []
        self.finished = False

    def __len__(self) -> int:
        return len(self.frames)

    def capture_step(self, next_td: Any) -> None:
        """After a step: capture its frame unless sub-env 0's episode ended at an earlier step
        (``next_td`` is the step's ``"next"`` entry; its ``done`` ends the recording)."""
        if self.finished:
            return
        self.capture()
        done = next_td.get("done", None)
        self.finished = done is not None and bool(done.reshape(-1)[0])

    def capture(self) -> None:
        """Render both cameras now and keep the frame."""
        sensors = self.env.render_cameras()
        ego = _first(sensors["sensor_data", self.camera, "rgb"])
        overview = _first(self.env.unwrapped.render_rgb_array())
        self.frames.append(
            np.concatenate([_resize(ego, self.height), _resize(overview, self.height)], axis=1)
        )

    def write(self, path: str | Path, fps: int = 10) -> Path:
        """Write the frames as an H.264 mp4 file at ``path`` atomically (its folder is made);
        returns it."""
        import imageio.v2 as imageio

        from sbp_rl._io import atomic_write

        if not self.frames:
            raise ValueError("EpisodeVideo.write: no frames captured")

        def write(tmp: str) -> None:
            imageio.mimwrite(tmp, self.frames, fps=fps, macro_block_size=1)

        return atomic_write(path, write, suffix=".mp4")


def _first(image: Any) -> np.ndarray:
    """``[H, W, 3]`` uint8 of sub-env 0 (images may come batched, and on a GPU)."""
    array = image.cpu().numpy() if hasattr(image, "cpu") else np.asarray(image)
    return array[0] if array.ndim == 4 else array


def _resize(image: np.ndarray, height: int) -> np.ndarray:
    """Nearest-neighbour resize to ``height`` rows, the width scaled alike and kept even."""
    h, w = image.shape[:2]
    width = max(2, 2 * round(w * height / h / 2))
    rows = np.minimum((np.arange(height) * h) // height, h - 1)
    cols = np.minimum((np.arange(width) * w) // width, w - 1)
    return np.ascontiguousarray(image[rows][:, cols, :3])
