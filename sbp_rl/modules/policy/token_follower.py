"""A scripted controller that follows the map token: what the token alone allows, no learning."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from sbp_rl import keys as _keys
from sbp_rl.modules.policy.map_bank import MapBankToken

__all__ = ["TokenFollower"]


class TokenFollower(TensorDictModuleBase):
    """Moves the gripper a fraction ``gain`` of the way to where the map token's first semantic
    head finds its object, every step: the reference a learnt policy over the same token has to
    beat (if a straight line to the token's centroid succeeds as often, the policy adds nothing to
    the map).

    It reads the token ``bank`` writes (with ``centroid_origin`` the gripper and
    ``centroid_first`` the task id, the first centroid is the offset from the gripper to the
    requested object, in the units of
    :meth:`~sbp_rl.modules.policy.map_token.MapTokenEncoder.centroids_relative_to`), turns it back
    into metres and writes ``action``: ``clamp(gain * offset / max_step, -1, 1)`` on the first
    three action values (a delta-position controller normalised to ``[-1, 1]`` for ``max_step``
    metres, as ManiSkill's ``pd_ee_delta_pos`` and ``pd_ee_target_delta_pos``), 0 on the others
    (the gripper). Deterministic; nothing of it is trained.

    Args:
        bank (MapBankToken): the map token (a trained Map-RL policy's, so that the token is the
            one that policy reads), with ``centroid_origin`` and ``centroid_first`` set.
        action_dim (int): the env's action size (at least 3).

    Keyword Args:
        gain (float): the fraction of the offset moved per step. Defaults to ``0.3``.
        max_step (float): metres of a normalised action of 1. Defaults to ``0.1``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from sbp_rl.modules.points.attention_pool import AttentionPool
        >>> from sbp_rl.modules.points.pointnet import PointNetAggregator
        >>> from sbp_rl.modules.policy.map_token import MapTokenEncoder
        >>> from sbp_rl.modules.latent_map.decoder import LatentDecoder
        >>> enc = MapTokenEncoder(LatentDecoder(4, 8, hidden_dim=8), PointNetAggregator(8, 16),
        ...                       AttentionPool(16, out_dim=10), centroids=2)
        >>> bank = MapBankToken(enc, centroid_origin=("extra", "tcp_pose"),
        ...                     centroid_first=("extra", "task_id"))
        >>> follower = TokenFollower(bank, action_dim=4)
        >>> token = torch.zeros(1, 16)
        >>> token[0, 10:13] = torch.tensor([0.5, 0.0, 0.0])  # the first head's offset
        >>> td = TensorDict({_keys.MAP_TOKEN: token, "extra": {"task_id": torch.zeros(1)}}, [1])
        >>> follower.act(td)["action"]
        tensor([[1., 0., 0., 0.]])
    """

    def __init__(
        self, bank: MapBankToken, action_dim: int, *, gain: float = 0.3, max_step: float = 0.1
    ) -> None:
        super().__init__()
        encoder = bank.encoder
        if not encoder.centroids:
            raise ValueError("TokenFollower: the map token has no semantic heads (centroids=0)")
        if bank.centroid_origin is None or bank.centroid_first is None:
            raise ValueError(
                "TokenFollower: the token's centroids must be seen from the gripper with the "
                "requested object's first (centroid_origin and centroid_first set)"
            )
        if action_dim < 3:
            raise ValueError(f"TokenFollower: action_dim must be >= 3, got {action_dim}")
        if gain <= 0 or max_step <= 0:
            raise ValueError(
                f"TokenFollower: gain and max_step must be > 0, got {gain}, {max_step}"
            )
        self.bank, self.action_dim = bank, int(action_dim)
        self.gain, self.max_step = float(gain), float(max_step)
        self.in_keys = list(bank.in_keys)
        self.out_keys: list[NestedKey] = [_keys.MAP_TOKEN, "action"]

    def offset(self, token: torch.Tensor, head: torch.Tensor) -> torch.Tensor:
        """``[..., 3]`` metres from the gripper to the first centroid of ``token``, which is head
        ``head``'s (``[...]``, the task id: each head's offset has its own scale)."""
        encoder = self.bank.encoder
        start = token.shape[-1] - 3 * encoder.centroids
        scale = encoder.offset_scale.reshape(encoder.centroids, 3)[
            head.long().reshape(token.shape[:-1])
        ]
        return token[..., start : start + 3] * scale / encoder.coord_scale

    def act(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The action for a tensordict that already holds the map token."""
        token = tensordict.get(_keys.MAP_TOKEN)
        offset = self.offset(token, tensordict.get(self.bank.centroid_first))
        move = (self.gain * offset / self.max_step).clamp(-1, 1)
        rest = move.new_zeros(*move.shape[:-1], self.action_dim - 3)
        tensordict.set("action", torch.cat([move, rest], -1))
        return tensordict

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.act(self.bank(tensordict))
