"""PPO heads on the shared ``"embedding"``: a probabilistic actor, a critic, and their composition.

Sizes come from the fusion's ``out_dim`` and the env's ``action_spec_unbatched``, never from a
sample observation. A shared encoder (map token, image encoder, task embedding, fusion) plus the
two heads follows TorchRL's :class:`~torchrl.modules.ActorValueOperator` pattern.
"""

from __future__ import annotations

from typing import Literal

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, Composite, TensorSpec
from torchrl.modules import (
    MLP,
    ActorValueOperator,
    IndependentNormal,
    ProbabilisticActor,
    TanhNormal,
    ValueOperator,
)

from sbp_rl.keys import EMBEDDING

__all__ = ["make_ppo_actor", "make_ppo_actor_critic", "make_ppo_critic"]


def _action_leaf(action_spec: TensorSpec) -> TensorSpec:
    if isinstance(action_spec, Composite):
        leaves = list(action_spec.keys(True, True))
        if len(leaves) != 1:
            raise ValueError(
                f"action_spec must hold a single action; got a Composite with keys {leaves}."
            )
        action_spec = action_spec[leaves[0]]
    if action_spec.ndim != 1:
        raise ValueError(
            "action_spec must be the unbatched spec of a flat action ([A]), e.g. "
            f"env.action_spec_unbatched; got shape {list(action_spec.shape)}."
        )
    return action_spec


def make_ppo_actor(
    embedding_dim: int,
    action_spec: TensorSpec,
    *,
    hidden_dim: int = 256,
    num_layers: int = 2,
    distribution: Literal["tanh_normal", "normal"] = "tanh_normal",
    in_key: NestedKey = EMBEDDING,
    action_key: NestedKey = "action",
    scale_mapping: str = "biased_softplus_1.0",
    scale_lb: float = 1e-4,
    activation_class: type[nn.Module] = nn.Tanh,
    device: torch.device | str | None = None,
) -> ProbabilisticActor:
    """A PPO actor: MLP on ``"embedding"`` -> ``"loc"``/``"scale"`` -> action distribution.

    ``distribution="tanh_normal"`` squashes into the spec's bounds (:class:`~torchrl.modules.TanhNormal`
    with ``low``/``high`` from ``action_spec``); ``"normal"`` is an unbounded diagonal Gaussian
    (:class:`~torchrl.modules.IndependentNormal`, the env clips). The actor returns its log-prob
    (``"action_log_prob"``) for PPO.

    Args:
        embedding_dim (int): size of the embedding (e.g. ``GatedMapFusion.out_dim``).
        action_spec (TensorSpec): the env's ``action_spec_unbatched`` (shape ``[A]``; bounded for
            ``"tanh_normal"``).

    Keyword Args:
        hidden_dim (int): width of the hidden layers. Defaults to ``256``.
        num_layers (int): hidden layers. Defaults to ``2``.
        distribution (str): ``"tanh_normal"`` or ``"normal"``. Defaults to ``"tanh_normal"``.
        in_key (NestedKey): embedding key. Defaults to ``"embedding"``.
        action_key (NestedKey): action key. Defaults to ``"action"``.
        scale_mapping (str): :class:`~tensordict.nn.NormalParamExtractor` mapping. Defaults to
            ``"biased_softplus_1.0"``.
        scale_lb (float): lower bound of the scale. Defaults to ``1e-4``.
        activation_class (type[nn.Module]): hidden activation. Defaults to ``nn.Tanh``.
        device (torch.device, optional): device of the parameters. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> spec = Bounded(-torch.ones(3), torch.ones(3), (3,))
        >>> actor = make_ppo_actor(8, spec, hidden_dim=16)
        >>> td = actor(TensorDict({"embedding": torch.randn(4, 8)}, [4]))
        >>> td["action"].shape, td["action_log_prob"].shape, bool(td["action"].abs().le(1).all())
        (torch.Size([4, 3]), torch.Size([4]), True)
    """
    spec = _action_leaf(action_spec)
    action_dim = spec.shape[-1]
    if distribution == "tanh_normal":
        if not isinstance(spec, Bounded):
            raise ValueError(
                f"distribution='tanh_normal' needs a bounded action_spec, got {type(spec).__name__}."
            )
        low, high = spec.space.low, spec.space.high
        if device is not None:
            low, high = low.to(device), high.to(device)
        dist_class, dist_kwargs = TanhNormal, {"low": low, "high": high}
    elif distribution == "normal":
        dist_class, dist_kwargs = IndependentNormal, {}
    else:
        raise ValueError(f"distribution must be 'tanh_normal' or 'normal', got {distribution!r}.")
    net = nn.Sequential(
        MLP(
            in_features=embedding_dim,
            out_features=2 * action_dim,
            num_cells=[hidden_dim] * num_layers,
            activation_class=activation_class,
            device=device,
        ),
        NormalParamExtractor(scale_mapping=scale_mapping, scale_lb=scale_lb),
    )
    params = TensorDictModule(net, in_keys=[in_key], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        params,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=spec.to(device) if device is not None else spec,
        distribution_class=dist_class,
        distribution_kwargs=dist_kwargs,
        return_log_prob=True,
    )


def make_ppo_critic(
    embedding_dim: int,
    *,
    hidden_dim: int = 256,
    num_layers: int = 2,
    in_key: NestedKey = EMBEDDING,
    activation_class: type[nn.Module] = nn.Tanh,
    device: torch.device | str | None = None,
) -> ValueOperator:
    """A PPO critic: MLP on ``"embedding"`` -> ``"state_value"`` ``[..., 1]``.

    Keyword Args:
        hidden_dim (int): width of the hidden layers. Defaults to ``256``.
        num_layers (int): hidden layers. Defaults to ``2``.
        in_key (NestedKey): embedding key. Defaults to ``"embedding"``.
        activation_class (type[nn.Module]): hidden activation. Defaults to ``nn.Tanh``.
        device (torch.device, optional): device of the parameters. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> critic = make_ppo_critic(8, hidden_dim=16)
        >>> critic(TensorDict({"embedding": torch.randn(4, 8)}, [4]))["state_value"].shape
        torch.Size([4, 1])
    """
    net = MLP(
        in_features=embedding_dim,
        out_features=1,
        num_cells=[hidden_dim] * num_layers,
        activation_class=activation_class,
        device=device,
    )
    return ValueOperator(net, in_keys=[in_key])


def make_ppo_actor_critic(
    encoder: TensorDictModuleBase,
    embedding_dim: int,
    action_spec: TensorSpec,
    *,
    hidden_dim: int = 256,
    num_layers: int = 2,
    distribution: Literal["tanh_normal", "normal"] = "tanh_normal",
    init_scale: float = 1.0,
    in_key: NestedKey = EMBEDDING,
    device: torch.device | str | None = None,
) -> ActorValueOperator:
    """A shared encoder writing ``"embedding"`` plus PPO actor and critic heads.

    Use ``.get_policy_operator()`` for the collector and the loss's actor, and
    ``.get_value_operator()`` for the critic and the advantage module; the encoder's parameters
    are shared by both.

    Args:
        encoder (TensorDictModuleBase): e.g. a ``TensorDictSequential`` of the map-token,
            image-encoder, task-embedding modules and the :class:`~sbp_rl.modules.policy.fusion.GatedMapFusion`.
        embedding_dim (int): size of the embedding the encoder writes.
        action_spec (TensorSpec): the env's ``action_spec_unbatched``.

    Keyword Args:
        hidden_dim, num_layers, distribution, in_key, device: as in :func:`make_ppo_actor`.
        init_scale (float): the actor's scale for a zero network output
            (``scale_mapping="biased_softplus_{init_scale}"``). Defaults to ``1.0``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Bounded
        >>> encoder = TensorDictModule(torch.nn.Linear(5, 8), ["observation"], ["embedding"])
        >>> avo = make_ppo_actor_critic(encoder, 8, Bounded(-1.0, 1.0, (2,)), hidden_dim=16)
        >>> td = avo(TensorDict({"observation": torch.randn(3, 5)}, [3]))
        >>> td["action"].shape, td["state_value"].shape
        (torch.Size([3, 2]), torch.Size([3, 1]))
    """
    actor = make_ppo_actor(
        embedding_dim,
        action_spec,
        hidden_dim=hidden_dim,
        num_layers=num_layers,
        distribution=distribution,
        in_key=in_key,
        scale_mapping=f"biased_softplus_{float(init_scale)}",
        device=device,
    )
    critic = make_ppo_critic(
        embedding_dim, hidden_dim=hidden_dim, num_layers=num_layers, in_key=in_key, device=device
    )
    return ActorValueOperator(encoder, actor, critic)
