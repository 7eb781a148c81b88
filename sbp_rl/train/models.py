"""Model pieces the policy recipes build alike: the map-token encoder from the config's groups,
and the parameters an optimiser trains."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf
from torch import nn

from sbp_rl.mapping.config import grid_config, make_decoder

__all__ = ["map_token_encoder", "trainable"]


def map_token_encoder(
    mapping: Mapping[str, Any], token: Mapping[str, Any], device: torch.device | str | None = None
) -> nn.Module:
    """A :class:`~sbp_rl.modules.policy.map_token.MapTokenEncoder` from a recipe's ``mapping`` and
    ``model.map_token`` groups: the frozen decoder of ``mapping.decoder``, the semantic heads'
    centroids in coordinates centred on the grid's box and scaled by 2 / its largest extent, and
    their lattice (if any) on the grid of ``mapping.grid``."""
    from sbp_rl.modules.policy.map_token import make_map_token_encoder

    decoder = make_decoder(mapping).to(device)
    token = (
        OmegaConf.to_container(token, resolve=True) if not isinstance(token, dict) else dict(token)
    )
    lo, hi = np.array(mapping["grid"]["bounds_min"]), np.array(mapping["grid"]["bounds_max"])
    token["coord_center"] = ((lo + hi) / 2).tolist()
    token["coord_scale"] = float(2 / (hi - lo).max())
    return make_map_token_encoder(decoder, token, device=device, grid=grid_config(mapping))


def trainable(parts: nn.Module) -> list[nn.Parameter]:
    """The parameters an optimiser trains: those that require grad (a frozen decoder is left
    out).

    Examples:
        >>> net = nn.Sequential(nn.Linear(2, 2), nn.Linear(2, 1))
        >>> net[0].requires_grad_(False)  # doctest: +ELLIPSIS
        Linear(...)
        >>> len(trainable(net))
        2
    """
    return [p for p in parts.parameters() if p.requires_grad]
