"""The ACT loss: exponentially weighted smooth-L1 on predicted action chunks (Zhao et al. 2023)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from sbp_rl.modules.policy.act import chunk_step_weights

__all__ = ["ACTLoss"]


class ACTLoss(LossModule):
    """Exponentially weighted smooth-L1 loss on predicted action chunks, masked beyond episode end.

    ``loss = sum_{b,i} w_i m_bi l_bi / sum_{b,i} w_i m_bi`` with ``w_i = exp(-decay * i)`` over the
    future steps ``i`` of the chunk, ``l_bi`` the smooth-L1 error averaged over action dimensions,
    and ``m_bi = not pad_mask[b, i]`` (a batch with every step padded gives ``0``).

    The expert chunk and the actor's prediction share the ``action`` key (as in TorchRL's
    :class:`~torchrl.objectives.BCLoss`): the actor runs on a shallow copy of the data.

    Args:
        actor_network (TensorDictModuleBase): writes the predicted chunk ``[..., H, A]`` at the
            ``action`` key (e.g. :class:`~sbp_rl.modules.ACTPolicy`).

    Keyword Args:
        decay (float): ``w`` in ``exp(-w * i)``. Defaults to ``0.3``.
        beta (float): smooth-L1 threshold. Defaults to ``1.0``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from sbp_rl.modules import ACTPolicy
        >>> policy = ACTPolicy([3], 2, token_keys=["proprio"], chunk_size=4, d_model=16, num_heads=2,
        ...                    num_encoder_layers=1, num_decoder_layers=1, dim_feedforward=32)
        >>> loss = ACTLoss(policy, decay=0.3)
        >>> data = TensorDict({"proprio": torch.randn(5, 3), "action_chunk": torch.randn(5, 4, 2),
        ...                    "action_is_pad": torch.zeros(5, 4, dtype=torch.bool)}, [5])
        >>> out = loss(data)
        >>> out["loss_act"].shape
        torch.Size([])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (change them with :meth:`set_keys`).

        Attributes:
            action (NestedKey): the expert chunk ``[..., H, A]`` in the data, and where the actor
                writes its prediction. Defaults to ``"action_chunk"``.
            pad_mask (NestedKey): ``[..., H]`` bool, ``True`` for padded steps (beyond the
                episode end). Missing from the data means no padding. Defaults to
                ``"action_is_pad"``.
        """

        action: NestedKey = "action_chunk"
        pad_mask: NestedKey = "action_is_pad"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_act"]

    actor_network: TensorDictModuleBase
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(
        self, actor_network: TensorDictModuleBase, *, decay: float = 0.3, beta: float = 1.0
    ) -> None:
        super().__init__()
        self._in_keys = None
        self.convert_to_functional(actor_network, "actor_network")
        self.decay = float(decay)
        self.beta = float(beta)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        if self._in_keys is None:
            keys = [self.tensor_keys.action, self.tensor_keys.pad_mask, *self.actor_network.in_keys]
            self._in_keys = list(dict.fromkeys(keys))
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        self._in_keys = None

    def step_weights(
        self,
        chunk_size: int,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> torch.Tensor:
        """The weights ``exp(-decay * i)`` of the ``chunk_size`` future steps."""
        return chunk_step_weights(chunk_size, self.decay, device=device, dtype=dtype)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Compute ``"loss_act"`` on a batch of expert chunks."""
        tensordict = tensordict.copy()
        expert = tensordict.get(self.tensor_keys.action)
        if expert.ndim < 2:
            raise ValueError(
                f"ACTLoss: {self.tensor_keys.action!r} must be a chunk [..., H, A], "
                f"got {list(expert.shape)}."
            )
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            tensordict = self.actor_network(tensordict)
        pred = tensordict.get(self.tensor_keys.action)
        if pred is expert or pred.shape != expert.shape:
            raise RuntimeError(
                f"ACTLoss: the actor must write a prediction of shape {list(expert.shape)} at "
                f"{self.tensor_keys.action!r}; got {'none' if pred is expert else list(pred.shape)}."
            )
        per_step = F.smooth_l1_loss(pred, expert, reduction="none", beta=self.beta).mean(-1)
        weights = self.step_weights(per_step.shape[-1], device=pred.device, dtype=pred.dtype)
        pad = tensordict.get(self.tensor_keys.pad_mask, default=None)
        weights = weights.expand_as(per_step)
        if pad is not None:
            if pad.shape != per_step.shape:
                raise ValueError(
                    f"ACTLoss: {self.tensor_keys.pad_mask!r} must have shape "
                    f"{list(per_step.shape)}, got {list(pad.shape)}."
                )
            weights = weights * (~pad).to(weights.dtype)
        loss = (weights * per_step).sum() / weights.sum().clamp_min(torch.finfo(weights.dtype).tiny)
        return TensorDict({"loss_act": loss})
