"""Point aggregators by name: what a config's ``map_token.aggregator`` picks.

An aggregator maps a map's vertices ``(coords [..., M, 3], features [..., M, k], mask [..., M])``
to a :class:`~sbp_rl.modules.points.pointnet.PointSet` that the attention pool reads. Each name
has a factory ``(in_dim, group, device) -> (module, out_width)``, ``group`` being the config
group of the same name (``map_token.<name>``). A new aggregator is one file whose factory is
decorated with :func:`register_aggregator`; importing that file makes the name known to
:func:`~sbp_rl.modules.policy.map_token.make_map_token_encoder` and to the recipes' checks.

Examples:
    >>> import torch
    >>> from sbp_rl.modules.points.pointnet import PointNetAggregator
    >>> @register_aggregator("tiny_pointnet")
    ... def _tiny(in_dim, group, device=None):
    ...     return PointNetAggregator(in_dim, group["width"], [], device=device), group["width"]
    >>> module, width = make_aggregator("tiny_pointnet", 12, {"width": 4})
    >>> width, "pointnet" in AGGREGATORS and "tiny_pointnet" in AGGREGATORS
    (4, True)
    >>> _ = AGGREGATORS.pop("tiny_pointnet")  # (an example: leave the table as it was)
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import nn

__all__ = ["AGGREGATORS", "make_aggregator", "register_aggregator"]

AggregatorFactory = Callable[
    [int, Mapping[str, Any], "torch.device | str | None"], tuple[nn.Module, int]
]

AGGREGATORS: dict[str, AggregatorFactory] = {}
"""Every known aggregator's factory, by name."""


def register_aggregator(name: str) -> Callable[[AggregatorFactory], AggregatorFactory]:
    """Decorate a factory ``(in_dim, group, device) -> (module, out_width)`` to make ``name`` an
    aggregator (a name already taken is refused)."""

    def register(factory: AggregatorFactory) -> AggregatorFactory:
        if name in AGGREGATORS and AGGREGATORS[name] is not factory:
            raise ValueError(f"an aggregator named {name!r} is registered already")
        AGGREGATORS[name] = factory
        return factory

    return register


def make_aggregator(
    name: str, in_dim: int, group: Mapping[str, Any], device: torch.device | str | None = None
) -> tuple[nn.Module, int]:
    """The aggregator ``name`` over ``in_dim``-dimensional point features, from its config
    ``group``, and its output width.

    Raises:
        ValueError: for a name no factory is registered under, listing the known ones.
    """
    if name not in AGGREGATORS:
        raise ValueError(f"map_token.aggregator must be one of {sorted(AGGREGATORS)}, got {name!r}")
    return AGGREGATORS[name](in_dim, group, device)


@register_aggregator("pointnet")
def _pointnet(in_dim: int, group: Mapping[str, Any], device=None) -> tuple[nn.Module, int]:
    from sbp_rl.modules.points.pointnet import PointNetAggregator

    module = PointNetAggregator(in_dim, group["out_dim"], list(group["hidden_dims"]), device=device)
    return module, int(group["out_dim"])


@register_aggregator("point_transformer")
def _point_transformer(in_dim: int, group: Mapping[str, Any], device=None) -> tuple[nn.Module, int]:
    from sbp_rl.modules.points.point_transformer import PointTransformerAggregator

    module = PointTransformerAggregator(
        in_dim,
        list(group["dims"]),
        list(group["num_samples"]),
        group["num_neighbors"],
        device=device,
    )
    return module, int(group["dims"][-1])
