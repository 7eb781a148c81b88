"""The latent decoder ``D_theta``: grid features -> patch-embedding space, and its cosine loss."""

from __future__ import annotations

import hashlib

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["LatentDecoder", "cosine_loss"]


class LatentDecoder(nn.Module):
    """An MLP from grid latents to encoder embeddings (no positional encoding).

    ``num_layers`` linear layers; every one but the last is followed by LayerNorm and ReLU:
    ``in_dim -> hidden_dim -> ... -> hidden_dim -> out_dim``.

    Args:
        in_dim (int): latent size ``d`` (``HashGridMap.get_out_dim()``).
        out_dim (int): embedding size ``k`` of the patch encoder.
        hidden_dim (int): width of the hidden layers. Defaults to ``240``.
        num_layers (int): number of linear layers (>= 1). Defaults to ``3``.

    Keyword Args:
        device (torch.device, optional): device of the weights. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the weights. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> decoder = LatentDecoder(64, 768)
        >>> decoder(torch.zeros(2, 10, 64)).shape
        torch.Size([2, 10, 768])
        >>> len(decoder.fingerprint()), decoder.fingerprint() == LatentDecoder(64, 768).fingerprint()
        (16, False)
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden_dim: int = 240,
        num_layers: int = 3,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        for name, value in (("in_dim", in_dim), ("out_dim", out_dim), ("hidden_dim", hidden_dim)):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}.")
        if int(num_layers) < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}.")
        self.in_dim, self.out_dim = int(in_dim), int(out_dim)
        self.hidden_dim, self.num_layers = int(hidden_dim), int(num_layers)
        factory = {"device": device, "dtype": dtype}
        dims = [self.in_dim] + [self.hidden_dim] * (self.num_layers - 1) + [self.out_dim]
        layers: list[nn.Module] = []
        for i in range(self.num_layers):
            layers.append(nn.Linear(dims[i], dims[i + 1], **factory))
            if i < self.num_layers - 1:
                layers += [nn.LayerNorm(dims[i + 1], **factory), nn.ReLU()]
        self.net = nn.Sequential(*layers)

    def forward(self, latents: Tensor) -> Tensor:
        """Decode ``[..., in_dim]`` latents into ``[..., out_dim]`` embeddings."""
        if latents.shape[-1] != self.in_dim:
            raise ValueError(
                f"latents must have last dimension {self.in_dim}, got shape {tuple(latents.shape)}."
            )
        return self.net(latents)

    def fingerprint(self) -> str:
        """16 hex digits of a SHA-256 over the architecture and the weights (name, dtype, bytes).

        Equal for equal weights on any device; any change of a weight or of the architecture
        changes it. Map files record it to check that a map matches its decoder.
        """
        h = hashlib.sha256()
        h.update(
            f"LatentDecoder(in={self.in_dim},out={self.out_dim},hidden={self.hidden_dim},"
            f"layers={self.num_layers})".encode()
        )
        for name, tensor in self.state_dict().items():
            t = tensor.detach().to("cpu").contiguous().reshape(-1)
            h.update(f"{name}:{t.dtype}:{tuple(tensor.shape)}".encode())
            h.update(t.view(torch.uint8).numpy().tobytes())
        return h.hexdigest()[:16]

    def extra_repr(self) -> str:
        return (
            f"in_dim={self.in_dim}, out_dim={self.out_dim}, hidden_dim={self.hidden_dim}, "
            f"num_layers={self.num_layers}"
        )


def cosine_loss(
    pred: Tensor, target: Tensor, mask: Tensor | None = None, eps: float = 1e-8
) -> Tensor:
    """Mean of ``1 - cos(pred, target)`` over the last dimension, over valid entries only.

    Args:
        pred (Tensor): ``[..., k]`` predictions.
        target (Tensor): ``[..., k]`` targets (broadcastable to ``pred``).
        mask (Tensor, optional): ``[...]`` bool, the entries that count. Defaults to ``None``
            (all). With no valid entry the loss is ``0`` (and still differentiable).
        eps (float): lower bound of the vector norms. Defaults to ``1e-8``.

    Returns:
        Tensor: the scalar loss.

    Examples:
        >>> import torch
        >>> pred = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
        >>> target = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
        >>> cosine_loss(pred, target).item(), cosine_loss(pred, target, torch.tensor([True, False])).item()
        (0.5, 0.0)
    """
    per_entry = 1.0 - F.cosine_similarity(pred, target, dim=-1, eps=eps)
    if mask is None:
        return per_entry.mean()
    if mask.shape != per_entry.shape:
        raise ValueError(
            f"mask must have shape {tuple(per_entry.shape)} (pred without its last dim), got "
            f"{tuple(mask.shape)}."
        )
    # where (not a product) so that NaN predictions at masked-out entries do not leak in.
    total = torch.where(mask, per_entry, torch.zeros_like(per_entry)).sum()
    return total / mask.sum().clamp_min(1).to(per_entry.dtype)
