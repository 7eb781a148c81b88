"""Environments: ManiSkill3 as TorchRL envs, and sbp-rl's own ManiSkill tasks."""

from sbp_rl.envs.camera_capture import CameraCapture
from sbp_rl.envs.errors import MissingAssetError, NoRenderDeviceError
from sbp_rl.envs.maniskill import ManiSkillEnv

__all__ = ["CameraCapture", "ManiSkillEnv", "MissingAssetError", "NoRenderDeviceError"]
