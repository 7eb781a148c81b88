"""Pixel plumbing shared by the image encoders and the baselines: ManiSkill's channels-last
images to float ``NCHW``, and the stride-2 convolution stack of :class:`~sbp_rl.modules.SmallCNN`.

Examples:
    >>> x, lead = to_float_nchw(torch.full((2, 5, 4, 4, 3), 255, dtype=torch.uint8), torch.float32)
    >>> x.shape, tuple(lead), float(x.max())
    (torch.Size([10, 3, 4, 4]), (2, 5), 1.0)
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["stride2_convs", "to_float_nchw", "to_unit_float"]


def to_unit_float(colours: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """uint8 colours to ``dtype`` in ``[0, 1]``; floating-point ones are taken as already there."""
    if colours.dtype == torch.uint8:
        return colours.to(dtype) / 255.0
    if colours.is_floating_point():
        return colours.to(dtype)
    raise ValueError(f"images must be uint8 or floating point, got {colours.dtype}.")


def to_float_nchw(images: torch.Tensor, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Size]:
    """``[..., H, W, 3]`` (uint8 or float in [0, 1]) to float ``[N, 3, H, W]`` and the leading shape."""
    if images.ndim < 3 or images.shape[-1] != 3:
        raise ValueError(f"images must have shape [..., H, W, 3], got {list(images.shape)}.")
    lead = images.shape[:-3]
    x = images.reshape(-1, *images.shape[-3:]).permute(0, 3, 1, 2)
    return to_unit_float(x, dtype), lead


def stride2_convs(
    channels: Sequence[int],
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
) -> list[nn.Module]:
    """3x3 stride-2 convolutions from RGB to ``channels[i]`` channels, each followed by ReLU.

    Each halves the image side, rounding up: an ``H x W`` image gives
    ``ceil(H / 2^L) x ceil(W / 2^L)`` cells after ``L = len(channels)`` layers.
    """
    if not channels:
        raise ValueError("channels must name at least one convolution.")
    layers: list[nn.Module] = []
    width = 3
    for ch in channels:
        layers += [nn.Conv2d(width, ch, 3, stride=2, padding=1, device=device, dtype=dtype)]
        layers.append(nn.ReLU())
        width = ch
    return layers
