"""What the envs raise when the machine cannot run a task: missing assets, no render device.

Their own module, so that the env wrapper and the tasks both import them and neither imports
the other.
"""

from __future__ import annotations

__all__ = ["MissingAssetError", "NoRenderDeviceError"]


class MissingAssetError(FileNotFoundError):
    """A ManiSkill task needs assets that are not on disk (ManiSkill would otherwise prompt or exit)."""


class NoRenderDeviceError(RuntimeError):
    """SAPIEN found no Vulkan device to render with."""
