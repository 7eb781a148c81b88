"""Attention pooling of a masked set of features into one token."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["AttentionPool"]


class AttentionPool(nn.Module):
    """A learnable query attends over a masked set with multi-head attention, giving one token.

    Keys and values are projections of the layer-normalised inputs; padded entries get exactly
    zero attention (whatever they hold, even NaN). A row with no valid entry gives a zero token (never NaN).

    Args:
        dim (int): feature width of the inputs.
        num_heads (int): attention heads; must divide ``dim``. Defaults to ``4``.
        out_dim (int, optional): token width. Defaults to ``dim``.

    Keyword Args:
        device (torch.device, optional): device of the parameters. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the parameters. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> pool = AttentionPool(16, num_heads=2, out_dim=8)
        >>> x = torch.randn(3, 5, 16)
        >>> mask = torch.tensor([[True] * 5, [True, True, False, False, False], [False] * 5])
        >>> token, weights = pool(x, mask, need_weights=True)
        >>> token.shape, weights.shape
        (torch.Size([3, 8]), torch.Size([3, 2, 5]))
        >>> weights[1, :, 2:].abs().sum().item(), token[2].abs().sum().item()
        (0.0, 0.0)
    """

    def __init__(
        self,
        dim: int,
        num_heads: int = 4,
        out_dim: int | None = None,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if dim < 1 or num_heads < 1 or dim % num_heads:
            raise ValueError(
                f"dim must be a positive multiple of num_heads, got dim={dim}, num_heads={num_heads}."
            )
        factory = {"device": device, "dtype": dtype}
        self.dim = dim
        self.num_heads = num_heads
        self.out_dim = out_dim if out_dim is not None else dim
        self.query = nn.Parameter(torch.randn(dim, **factory) * 0.02)
        self.norm = nn.LayerNorm(dim, **factory)
        self.to_q = nn.Linear(dim, dim, **factory)
        self.to_kv = nn.Linear(dim, 2 * dim, **factory)
        self.out = nn.Linear(dim, self.out_dim, **factory)

    def get_out_dim(self) -> int:
        """Size of the token."""
        return self.out_dim

    def forward(
        self, x: torch.Tensor, mask: torch.Tensor, *, need_weights: bool = False
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Pool ``x [..., N, dim]`` over its valid entries ``mask [..., N]`` into ``[..., out_dim]``.

        Args:
            x (torch.Tensor): ``[..., N, dim]`` set features.
            mask (torch.Tensor): ``[..., N]`` bool, ``True`` for real entries.

        Keyword Args:
            need_weights (bool): also return the attention weights ``[..., num_heads, N]``
                (each head sums to 1 over the valid entries, 0 for an empty row). Defaults to
                ``False``.

        Returns:
            torch.Tensor or tuple[torch.Tensor, torch.Tensor]: the token, and the weights if asked.
        """
        if x.shape[-1] != self.dim or mask.shape != x.shape[:-1] or mask.dtype != torch.bool:
            raise ValueError(
                f"AttentionPool expected x [..., N, {self.dim}] and a bool mask [..., N], got x "
                f"{list(x.shape)} and mask {mask.dtype} {list(mask.shape)}."
            )
        heads, head_dim = self.num_heads, self.dim // self.num_heads
        x = torch.where(mask.unsqueeze(-1), x, torch.zeros((), dtype=x.dtype, device=x.device))
        keys, values = self.to_kv(self.norm(x)).chunk(2, dim=-1)
        keys = keys.unflatten(-1, (heads, head_dim))  # [..., N, H, Dh]
        values = values.unflatten(-1, (heads, head_dim))
        query = self.to_q(self.query).view(heads, head_dim)
        logits = torch.einsum("...nhd,hd->...hn", keys, query) * head_dim**-0.5
        valid = mask.unsqueeze(-2)  # [..., 1, N]
        logits = logits.masked_fill(~valid, torch.finfo(logits.dtype).min)
        weights = torch.softmax(logits, dim=-1) * valid.to(logits.dtype)
        pooled = torch.einsum("...hn,...nhd->...hd", weights, values).flatten(-2)
        token = self.out(pooled) * mask.any(-1, keepdim=True).to(pooled.dtype)
        if need_weights:
            return token, weights
        return token
