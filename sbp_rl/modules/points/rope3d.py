"""3D rotary position encoding (RoPE) and a pre-norm transformer encoder that applies it.

RoPE (Su et al. 2021) rotates pairs of query and key channels by angles proportional to a
token's position, so that the attention score of tokens ``i`` and ``j`` depends on their
positions only through the offset ``p_j - p_i``: ``<R(p_i) q, R(p_j) k> = <q, R(p_j - p_i) k>``.
In 3D the head channels are split in three equal groups, one per axis (x, y, z), each rotated
by its own coordinate at ``head_dim / 6`` frequencies (the uplifted-token baseline's attention).
Tokens without a position (``rotate == False``) are left as they are.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["RoPE3D", "RoPETransformerEncoder", "RoPETransformerEncoderLayer"]


class RoPE3D(nn.Module):
    """Rotate ``[..., T, head_dim]`` channels by the tokens' 3D positions ``[..., T, 3]`` (metres).

    Channels ``[0, head_dim / 3)`` rotate with x, the next third with y, the last with z; within a
    third, consecutive pairs rotate at angular frequencies ``2 pi / lambda_i`` with the
    wavelengths ``lambda_i`` spaced geometrically from ``max_wavelength`` down to
    ``min_wavelength``.

    Args:
        head_dim (int): channels per attention head; a multiple of 6.
        min_wavelength (float): shortest wavelength, in position units. Defaults to ``0.02``.
        max_wavelength (float): longest wavelength. Defaults to ``4.0``.

    Keyword Args:
        device (torch.device, optional): device of the frequency buffer. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the frequency buffer. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> rope = RoPE3D(12)
        >>> q, k = torch.randn(5, 12, dtype=torch.float64), torch.randn(5, 12, dtype=torch.float64)
        >>> pos = torch.rand(5, 3, dtype=torch.float64)
        >>> scores = rope(q, pos) @ rope(k, pos).T  # depends on positions via p_j - p_i only
        >>> moved = rope(q, pos + 1.5) @ rope(k, pos + 1.5).T
        >>> torch.allclose(scores, moved)
        True
    """

    def __init__(
        self,
        head_dim: int,
        min_wavelength: float = 0.02,
        max_wavelength: float = 4.0,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if head_dim < 6 or head_dim % 6:
            raise ValueError(f"RoPE3D: head_dim must be a positive multiple of 6, got {head_dim}.")
        if not 0 < min_wavelength <= max_wavelength:
            raise ValueError(
                f"RoPE3D: need 0 < min_wavelength <= max_wavelength, got {min_wavelength} and "
                f"{max_wavelength}."
            )
        self.head_dim = head_dim
        n = head_dim // 6
        exponents = torch.linspace(0.0, 1.0, n, dtype=torch.float64)  # [0.0] when n == 1
        wavelengths = max_wavelength * (min_wavelength / max_wavelength) ** exponents
        frequencies = (2 * math.pi / wavelengths).to(dtype or torch.get_default_dtype())
        self.register_buffer("frequencies", frequencies.to(device), persistent=False)

    def forward(
        self, x: torch.Tensor, positions: torch.Tensor, rotate: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Rotate ``x [..., T, head_dim]`` by ``positions [..., T, 3]`` (broadcast).

        Args:
            x (torch.Tensor): ``[..., T, head_dim]`` queries or keys.
            positions (torch.Tensor): ``[..., T, 3]`` positions, broadcast against ``x``'s
                leading dimensions.
            rotate (torch.Tensor, optional): ``[..., T]`` bool; ``False`` leaves a token
                unrotated (no position). Defaults to rotating every token.

        Returns:
            torch.Tensor: the rotated channels, shaped like ``x`` (and of its dtype; the angles
            are computed in at least float32, as reduced precision would wreck the fast
            frequencies' phases).
        """
        if x.shape[-1] != self.head_dim:
            raise ValueError(
                f"RoPE3D: x must have last dimension {self.head_dim}, got {list(x.shape)}."
            )
        if positions.shape[-1] != 3:
            raise ValueError(f"RoPE3D: positions must be [..., T, 3], got {list(positions.shape)}.")
        if rotate is not None and rotate.dtype != torch.bool:
            raise ValueError(f"RoPE3D: rotate must be a bool tensor, got {rotate.dtype}.")
        compute = torch.promote_types(x.dtype, torch.float32)
        freqs = self.frequencies.to(device=x.device, dtype=compute)
        # [..., T, 3, head_dim/6] -> [..., T, head_dim/2]: x's angles, then y's, then z's.
        angles = (positions.to(compute).unsqueeze(-1) * freqs).flatten(-2)
        if rotate is not None:
            angles = angles * rotate.unsqueeze(-1).to(compute)
        cos, sin = torch.cos(angles), torch.sin(angles)
        pairs = x.to(compute).unflatten(-1, (-1, 2))  # channel pairs (2i, 2i + 1)
        a, b = pairs[..., 0], pairs[..., 1]
        out = torch.stack((a * cos - b * sin, a * sin + b * cos), dim=-1).flatten(-2)
        return out.to(x.dtype)


class RoPETransformerEncoderLayer(nn.Module):
    """A pre-norm transformer encoder layer whose self-attention rotates queries and keys by 3D RoPE.

    The same computation as ``nn.TransformerEncoderLayer(norm_first=True, batch_first=True,
    activation="relu")`` (and the same parameter names: ``self_attn.in_proj_weight``,
    ``self_attn.out_proj``, ``linear1``, ``linear2``, ``norm1``, ``norm2``), except that each
    head's queries and keys are rotated by :class:`RoPE3D` before the scores. Without positions
    it equals the standard layer.

    Args:
        d_model (int): token width.
        nhead (int): attention heads; ``d_model / nhead`` must be a multiple of 6.
        dim_feedforward (int): feed-forward width. Defaults to ``1024``.
        dropout (float): dropout. Defaults to ``0.1``.
        min_wavelength (float): :class:`RoPE3D`'s shortest wavelength. Defaults to ``0.02``.
        max_wavelength (float): :class:`RoPE3D`'s longest wavelength. Defaults to ``4.0``.

    Keyword Args:
        device (torch.device, optional): device of the parameters. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the parameters. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> layer = RoPETransformerEncoderLayer(24, 2, 48, dropout=0.0)
        >>> x, pos = torch.randn(3, 5, 24), torch.randn(3, 5, 3)
        >>> layer(x, pos).shape
        torch.Size([3, 5, 24])
    """

    def __init__(
        self,
        d_model: int,
        nhead: int,
        dim_feedforward: int = 1024,
        dropout: float = 0.1,
        min_wavelength: float = 0.02,
        max_wavelength: float = 4.0,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if d_model % nhead or (d_model // nhead) % 6:
            raise ValueError(
                f"RoPETransformerEncoderLayer: d_model / nhead must be a whole multiple of 6 (3D "
                f"RoPE splits each head over x, y and z), got d_model={d_model}, nhead={nhead}."
            )
        factory = {"device": device, "dtype": dtype}
        self.nhead = nhead
        self.dropout_p = float(dropout)
        # nn.MultiheadAttention only as a holder of in_proj / out_proj (same names and init).
        self.self_attn = nn.MultiheadAttention(d_model, nhead, batch_first=True, **factory)
        self.rope = RoPE3D(d_model // nhead, min_wavelength, max_wavelength, **factory)
        self.linear1 = nn.Linear(d_model, dim_feedforward, **factory)
        self.dropout = nn.Dropout(dropout)
        self.linear2 = nn.Linear(dim_feedforward, d_model, **factory)
        self.norm1 = nn.LayerNorm(d_model, **factory)
        self.norm2 = nn.LayerNorm(d_model, **factory)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)

    def _check_inputs(
        self,
        x: torch.Tensor,
        positions: torch.Tensor | None,
        rotate: torch.Tensor | None,
        key_padding_mask: torch.Tensor | None,
    ) -> None:
        name = type(self).__name__
        width = self.norm1.normalized_shape[0]
        if x.ndim != 3 or x.shape[-1] != width:
            raise ValueError(f"{name}: x must have shape [B, T, {width}], got {list(x.shape)}.")
        lead = list(x.shape[:2])
        for arg, value, shape, is_mask in (
            ("positions", positions, [*lead, 3], False),
            ("rotate", rotate, lead, True),
            ("key_padding_mask", key_padding_mask, lead, True),
        ):
            if value is None:
                continue
            right_dtype = value.dtype == torch.bool if is_mask else value.is_floating_point()
            if list(value.shape) != shape or not right_dtype:
                kind = "bool" if is_mask else "floating-point"
                raise ValueError(
                    f"{name}: {arg} must be a {kind} tensor of shape {shape}, got "
                    f"{value.dtype} of shape {list(value.shape)}."
                )
        if rotate is not None and positions is None:
            raise ValueError(f"{name}: rotate needs positions.")

    def attention(
        self,
        x: torch.Tensor,
        positions: torch.Tensor | None = None,
        rotate: torch.Tensor | None = None,
        key_padding_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Multi-head self-attention over ``x [B, T, E]`` with RoPE on queries and keys.

        Arguments as in :meth:`forward` (unchecked here).
        """
        batch, tokens, width = x.shape
        q, k, v = F.linear(x, self.self_attn.in_proj_weight, self.self_attn.in_proj_bias).chunk(
            3, dim=-1
        )
        q, k, v = (t.view(batch, tokens, self.nhead, -1).transpose(1, 2) for t in (q, k, v))
        if positions is not None:
            pos = positions.unsqueeze(1)
            rot = rotate.unsqueeze(1) if rotate is not None else None
            q, k = self.rope(q, pos, rot), self.rope(k, pos, rot)
        mask = None
        if key_padding_mask is not None:
            mask = ~key_padding_mask[:, None, None, :]  # True: attend
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout_p if self.training else 0.0
        )
        return self.self_attn.out_proj(out.transpose(1, 2).reshape(batch, tokens, width))

    def forward(
        self,
        x: torch.Tensor,
        positions: torch.Tensor | None = None,
        rotate: torch.Tensor | None = None,
        key_padding_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Encode ``x [B, T, E]``.

        Args:
            x (torch.Tensor): ``[B, T, E]`` tokens.
            positions (torch.Tensor, optional): ``[B, T, 3]`` token positions. Defaults to no
                rotation.
            rotate (torch.Tensor, optional): ``[B, T]`` bool, which tokens have a position.
                Defaults to all.
            key_padding_mask (torch.Tensor, optional): ``[B, T]`` bool, ``True`` for tokens
                nobody attends to (as in PyTorch). Defaults to none.

        Returns:
            torch.Tensor: ``[B, T, E]`` encoded tokens.
        """
        self._check_inputs(x, positions, rotate, key_padding_mask)
        x = x + self.dropout1(self.attention(self.norm1(x), positions, rotate, key_padding_mask))
        return x + self.dropout2(self.linear2(self.dropout(F.relu(self.linear1(self.norm2(x))))))


class RoPETransformerEncoder(nn.Module):
    """A stack of :class:`RoPETransformerEncoderLayer` with a final LayerNorm.

    Like ``nn.TransformerEncoder(layer, num_layers, norm=nn.LayerNorm(d_model))`` over pre-norm
    layers, with 3D RoPE in every layer's self-attention.

    Args:
        num_layers (int): number of layers.
        d_model (int): token width.
        nhead (int): attention heads.
        dim_feedforward (int): feed-forward width. Defaults to ``1024``.
        dropout (float): dropout. Defaults to ``0.1``.
        min_wavelength (float): :class:`RoPE3D`'s shortest wavelength. Defaults to ``0.02``.
        max_wavelength (float): :class:`RoPE3D`'s longest wavelength. Defaults to ``4.0``.

    Keyword Args:
        device (torch.device, optional): device of the parameters. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the parameters. Defaults to ``None``.

    .. seealso:: :class:`RoPETransformerEncoderLayer` for what each layer computes and the
        constraint on ``d_model / nhead``.

    Examples:
        >>> import torch
        >>> enc = RoPETransformerEncoder(2, 12, 2, 24)
        >>> enc(torch.randn(4, 6, 12), torch.randn(4, 6, 3)).shape
        torch.Size([4, 6, 12])
    """

    def __init__(
        self,
        num_layers: int,
        d_model: int,
        nhead: int,
        dim_feedforward: int = 1024,
        dropout: float = 0.1,
        min_wavelength: float = 0.02,
        max_wavelength: float = 4.0,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        factory = {"device": device, "dtype": dtype}
        self.layers = nn.ModuleList(
            RoPETransformerEncoderLayer(
                d_model, nhead, dim_feedforward, dropout, min_wavelength, max_wavelength, **factory
            )
            for _ in range(num_layers)
        )
        self.norm = nn.LayerNorm(d_model, **factory)

    def forward(
        self,
        x: torch.Tensor,
        positions: torch.Tensor | None = None,
        rotate: torch.Tensor | None = None,
        key_padding_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Encode ``x [B, T, E]`` (arguments as in :meth:`RoPETransformerEncoderLayer.forward`)."""
        for layer in self.layers:
            x = layer(x, positions, rotate, key_padding_mask)
        return self.norm(x)
