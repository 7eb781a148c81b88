"""Losses, as TorchRL's ``torchrl.objectives``: :class:`ACTLoss` for the ACT policy."""

from sbp_rl.objectives.act import ACTLoss

__all__ = ["ACTLoss"]
