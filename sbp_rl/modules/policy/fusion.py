"""Gated fusion of the map token with image features, proprioception and the task embedding."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from sbp_rl.keys import EMBEDDING, IMAGE_FEATURES, MAP_TOKEN, PROPRIO, TASK_EMBEDDING

__all__ = ["GatedMapFusion"]


class GatedMapFusion(TensorDictModuleBase):
    """``h = [features..., sigmoid(g) * map_token]``, written to ``"embedding"``.

    The gate ``sigmoid(g)`` is learnable and element-wise over the token, starting near closed
    (``g = gate_bias = -4`` gives about 0.018), so a policy pre-trained without the map is barely
    disturbed when the token is switched on.

    With ``zero_token=True`` (stage 1 of the RL curriculum: image-only) the map is ignored
    entirely, as if the token were zeros: the token key is not among :attr:`in_keys`, never read,
    and the map-token module can be left out of the policy. Both modes have the same parameters
    and output size, so a stage-1 state dict loads into the stage-2 fusion.

    Args:
        token_dim (int): size ``D`` of the map token.
        feature_dims (Sequence[int]): last-dimension size of each ``feature_keys`` entry.

    Keyword Args:
        feature_keys (Sequence[NestedKey]): the other inputs, concatenated in this order before
            the token. Defaults to ``("image_features", "proprio", "task_embedding")``.
        token_key (NestedKey): the map token. Defaults to ``"map_token"``.
        out_key (NestedKey): the concatenation. Defaults to ``"embedding"``.
        zero_token (bool): ignore the map (stage 1). Defaults to ``False``.
        gate_bias (float): initial gate logit. Defaults to ``-4.0``.
        device (torch.device, optional): device of the gate. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the gate. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> fusion = GatedMapFusion(4, [6, 3, 2])
        >>> td = TensorDict(
        ...     {"image_features": torch.randn(5, 6), "proprio": torch.randn(5, 3),
        ...      "task_embedding": torch.randn(5, 2), "map_token": torch.ones(5, 4)}, [5]
        ... )
        >>> fusion.out_dim, fusion(td)["embedding"].shape
        (15, torch.Size([5, 15]))
        >>> round(fusion(td)["embedding"][0, -1].item(), 3)
        0.018
        >>> stage1 = GatedMapFusion(4, [6, 3, 2], zero_token=True)
        >>> stage1.in_keys
        ['image_features', 'proprio', 'task_embedding']
        >>> stage1(td.exclude("map_token"))["embedding"][:, -4:].abs().sum().item()
        0.0
    """

    def __init__(
        self,
        token_dim: int,
        feature_dims: Sequence[int],
        *,
        feature_keys: Sequence[NestedKey] = (IMAGE_FEATURES, PROPRIO, TASK_EMBEDDING),
        token_key: NestedKey = MAP_TOKEN,
        out_key: NestedKey = EMBEDDING,
        zero_token: bool = False,
        gate_bias: float = -4.0,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        feature_keys, feature_dims = list(feature_keys), [int(d) for d in feature_dims]
        if len(feature_keys) != len(feature_dims):
            raise ValueError(
                f"feature_dims must give one size per feature key: {len(feature_keys)} keys "
                f"{feature_keys}, {len(feature_dims)} sizes {feature_dims}."
            )
        if token_dim < 1 or any(d < 1 for d in feature_dims):
            raise ValueError(f"sizes must be >= 1, got token_dim={token_dim}, {feature_dims}.")
        self.token_dim = token_dim
        self.feature_dims = feature_dims
        self.feature_keys = feature_keys
        self.token_key = token_key
        self.zero_token = zero_token
        self.out_dim = sum(feature_dims) + token_dim
        self.in_keys = feature_keys + ([] if zero_token else [token_key])
        self.out_keys = [out_key]
        self.gate_logit = nn.Parameter(
            torch.full((token_dim,), float(gate_bias), device=device, dtype=dtype)
        )

    @property
    def gate(self) -> torch.Tensor:
        """The current gate values ``sigmoid(g)`` in ``(0, 1)``, shape ``[token_dim]``."""
        return torch.sigmoid(self.gate_logit)

    def get_out_dim(self) -> int:
        """Size of the embedding: ``sum(feature_dims) + token_dim``."""
        return self.out_dim

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``out_key`` = the concatenation along the last dimension."""
        parts = []
        for key, dim in zip(self.feature_keys, self.feature_dims, strict=True):
            value = tensordict.get(key)
            if value.shape[-1] != dim:
                raise ValueError(
                    f"GatedMapFusion: {key!r} must have last dimension {dim}, "
                    f"got shape {list(value.shape)}."
                )
            parts.append(value)
        dtype = parts[0].dtype if parts else self.gate_logit.dtype
        if self.zero_token:
            lead = parts[0].shape[:-1] if parts else tensordict.batch_size
            device = parts[0].device if parts else self.gate_logit.device
            parts.append(torch.zeros(*lead, self.token_dim, device=device, dtype=dtype))
        else:
            token = tensordict.get(self.token_key)
            if token.shape[-1] != self.token_dim:
                raise ValueError(
                    f"GatedMapFusion: {self.token_key!r} must have last dimension "
                    f"{self.token_dim}, got shape {list(token.shape)}."
                )
            parts.append(self.gate.to(token.dtype) * token)
        tensordict.set(self.out_keys[0], torch.cat(parts, dim=-1))
        return tensordict

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(in_keys={self.in_keys}, out_keys={self.out_keys}, "
            f"token_dim={self.token_dim}, out_dim={self.out_dim}, zero_token={self.zero_token})"
        )
