"""Fixed per-feature standardisation of a policy input, fitted once from sample observations."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from sbp_rl.keys import PROPRIO, PROPRIO_NORMALIZED

__all__ = ["InputNorm"]


class InputNorm(TensorDictModuleBase):
    """``out = (x - loc) / scale`` of one entry, with ``loc`` and ``scale`` fitted once.

    State entries mix metres, radians and quaternions whose spreads differ by orders of magnitude
    (a 5 cm change in an object position next to a joint angle in radians), which slows a small
    MLP policy down. Fitted on observations of a few random episodes and then frozen, the
    statistics are persistent buffers: they travel with the checkpoint, so a stage-2 policy reads
    its state exactly as its stage-1 weights learnt to. Unlike a running normalisation (TorchRL's
    ``VecNorm``), nothing changes while collector workers hold copies of the policy.

    Args:
        dim (int): size of the last dimension of the entry.

    Keyword Args:
        in_key (NestedKey): the entry normalised. Defaults to ``"proprio"``.
        out_key (NestedKey): where the result goes (another key, so that a collected batch keeps
            the raw entry and is not normalised twice in training). Defaults to
            ``"proprio_normalized"``.
        eps (float): floor of the scale (constant features keep their offset only). Defaults to
            ``1e-3``.

    Examples:
        >>> from tensordict import TensorDict
        >>> norm = InputNorm(2).fit(torch.tensor([[0.0, 10.0], [2.0, 30.0]]))
        >>> norm(TensorDict({"proprio": torch.tensor([[1.0, 20.0], [2.0, 30.0]])}, [2]))["proprio_normalized"]
        tensor([[0.0000, 0.0000],
                [0.7071, 0.7071]])
    """

    def __init__(
        self,
        dim: int,
        *,
        in_key: NestedKey = PROPRIO,
        out_key: NestedKey = PROPRIO_NORMALIZED,
        eps: float = 1e-3,
    ) -> None:
        super().__init__()
        self.in_keys = [in_key]
        self.out_keys = [out_key]
        self.eps = eps
        self.register_buffer("loc", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))

    @torch.no_grad()
    def fit(self, samples: torch.Tensor) -> InputNorm:
        """Set ``loc`` and ``scale`` to the per-feature mean and standard deviation of ``samples``
        ``[N, dim]``; returns ``self``."""
        samples = samples.reshape(-1, self.loc.shape[0]).to(self.loc)
        if samples.shape[0] < 2:
            raise ValueError(f"InputNorm.fit needs at least 2 samples, got {samples.shape[0]}")
        self.loc.copy_(samples.mean(0))
        self.scale.copy_(samples.std(0).clamp_min(self.eps))
        return self

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x = tensordict.get(self.in_keys[0])
        return tensordict.set(self.out_keys[0], (x - self.loc) / self.scale)
