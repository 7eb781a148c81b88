"""NeRF-style sinusoidal encoding of coordinates."""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["SinusoidalEncoding"]


class SinusoidalEncoding(nn.Module):
    """NeRF-style positional encoding: ``[x, sin(f_l x), cos(f_l x)]`` over frequencies ``f_l``.

    The frequencies are ``scale * 2 ** e_l`` with ``num_frequencies`` exponents ``e_l`` evenly
    spaced from ``min_freq_exp`` to ``max_freq_exp`` (Mildenhall et al. 2020 use ``scale = pi``
    and exponents ``0 .. L - 1`` on coordinates normalised to ``[-1, 1]``). Coordinates in metres
    over a room call for a smaller ``scale`` (or negative exponents) so that the lowest frequency
    spans the scene.

    Args:
        in_dim (int): size of the last input dimension. Defaults to ``3``.
        num_frequencies (int): number of frequencies ``L``; ``0`` keeps only the input.
            Defaults to ``6``.
        min_freq_exp (float): exponent of the lowest frequency. Defaults to ``0.0``.
        max_freq_exp (float, optional): exponent of the highest frequency. Defaults to
            ``min_freq_exp + num_frequencies - 1`` (octaves).
        include_input (bool): prepend the raw input to the features. Defaults to ``True``.
        scale (float): multiplier of every frequency. Defaults to ``math.pi``.

    Keyword Args:
        device (torch.device, optional): device of the frequency buffer. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the frequency buffer. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> enc = SinusoidalEncoding(in_dim=3, num_frequencies=4)
        >>> enc.out_dim
        27
        >>> enc(torch.zeros(2, 5, 3)).shape
        torch.Size([2, 5, 27])
    """

    def __init__(
        self,
        in_dim: int = 3,
        num_frequencies: int = 6,
        min_freq_exp: float = 0.0,
        max_freq_exp: float | None = None,
        include_input: bool = True,
        scale: float = math.pi,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if in_dim < 1:
            raise ValueError(f"in_dim must be >= 1, got {in_dim}.")
        if num_frequencies < 0:
            raise ValueError(f"num_frequencies must be >= 0, got {num_frequencies}.")
        if num_frequencies == 0 and not include_input:
            raise ValueError("num_frequencies=0 with include_input=False gives no features.")
        if max_freq_exp is None:
            max_freq_exp = min_freq_exp + max(num_frequencies - 1, 0)
        self.in_dim = in_dim
        self.num_frequencies = num_frequencies
        self.include_input = include_input
        exponents = torch.linspace(
            min_freq_exp, max_freq_exp, num_frequencies, device=device, dtype=torch.float64
        )
        frequencies = (scale * 2.0**exponents).to(dtype or torch.get_default_dtype())
        self.register_buffer("frequencies", frequencies, persistent=False)
        self.out_dim = in_dim * (2 * num_frequencies + int(include_input))

    def get_out_dim(self) -> int:
        """Size of the last output dimension: ``in_dim * (2 * L + include_input)``."""
        return self.out_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Encode ``x`` of shape ``[..., in_dim]`` into ``[..., out_dim]``."""
        if x.shape[-1] != self.in_dim:
            raise ValueError(
                f"SinusoidalEncoding expected x with last dimension {self.in_dim}, "
                f"got shape {tuple(x.shape)}."
            )
        freqs = self.frequencies.to(dtype=x.dtype)
        scaled = (x.unsqueeze(-1) * freqs).flatten(-2)  # [..., in_dim * L]
        parts = [x] if self.include_input else []
        if self.num_frequencies:
            parts += [torch.sin(scaled), torch.cos(scaled)]
        return torch.cat(parts, dim=-1)

    def extra_repr(self) -> str:
        return (
            f"in_dim={self.in_dim}, num_frequencies={self.num_frequencies}, "
            f"include_input={self.include_input}, out_dim={self.out_dim}"
        )
