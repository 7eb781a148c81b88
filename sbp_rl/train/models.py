"""Model pieces the policy recipes build alike: the map-token encoder from the config's groups,
the start of its semantic heads, and the parameters an optimiser trains."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn

from sbp_rl.mapping.config import grid_config, make_decoder

__all__ = ["check_semantic_heads", "init_map_queries", "map_token_encoder", "trainable"]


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


def init_map_queries(cfg: DictConfig, parts: nn.ModuleDict) -> None:
    """Start the map token's semantic heads (``model.map_token.centroids``): the first at the
    names of ``model.map_token.queries`` embedded by the oracle encoder's text model (the map's
    own space), the others at clusters of the training maps' decoded vertices (offline maps);
    with offline maps, standardise their centroids with the training maps' statistics (those of
    the bank in use, which must be the training split's)."""
    token = cfg.model.map_token
    if "map_token" not in parts or not token.centroids:
        return
    bank = parts["map_token"]
    queries = None
    if token.queries:
        from sbp_rl.modules.encoders.text import TextEncoder

        queries = TextEncoder()(list(token.queries))
    latent = None
    if bank.names:
        rows = bank.banks[bank.active + "_maps"]
        latent = rows.latent[rows.mask]
    bank.encoder.init_semantic_queries(latent, queries)
    if bank.names:  # offline maps: centroids standardised like the state, on the training maps
        bank.encoder.fit_centroid_norm(bank.raw_centroids())


def check_semantic_heads(cfg: DictConfig) -> None:
    """Raise :class:`~sbp_rl.errors.ConfigError` if ``model.map_token``'s semantic-head options
    contradict each other: ``centroid_origin`` or ``centroid_first`` without heads
    (``centroids=0``), or ``centroid_first`` with fewer heads than task ids."""
    from sbp_rl.errors import ConfigError

    token = cfg.model.map_token
    for name in ("centroid_origin", "centroid_first"):
        if token.get(name) is not None and not token.centroids:
            raise ConfigError(
                f"model.map_token.{name}={token[name]!r} moves the semantic heads' centroids, and "
                f"model.map_token.centroids=0 gives none: set centroids >= 1 or {name}=null"
            )
    tasks = cfg.model.task_embedding.num_tasks
    if token.get("centroid_first") is not None and 0 < token.centroids < tasks:
        raise ConfigError(
            f"model.map_token.centroid_first puts head <task id> first, and "
            f"model.map_token.centroids={token.centroids} < model.task_embedding.num_tasks={tasks}"
        )
