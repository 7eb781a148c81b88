"""A bank of static offline maps, one per scene, turned into each sample's map token by scene id."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from sbp_rl import _keys
from sbp_rl.modules.hash_grid import GridConfig, HashGridMap, SparseMap

__all__ = ["MapBankToken"]


class MapBankToken(TensorDictModuleBase):
    """The map token of each sample's scene, from a bank of the offline maps of one split.

    Offline maps are static per episode, so samples (demonstration steps, or env steps with
    offline priors) need to carry only ``("extra", "scene_id")``; this module holds the
    finest-level vertices of every scene's map (only the observed, in-bounds vertices, padded to
    the largest scene) and runs the map-token encoder (frozen decoder, aggregator, attention pool)
    once per distinct scene of a batch, then gathers the tokens to the samples: the same tokens as
    encoding each sample's map, at the cost of the scenes.

    The bank is a set of non-persistent buffers: checkpoints leave it out (the maps come from
    their files) and :meth:`load` swaps in another split's maps (OOD evaluation). A sample without
    a scene id reads scene 0 (a task without scenes has one map). In eval mode without gradients
    (rollouts) each scene's token is computed once and kept until the next :meth:`load` or
    ``train()``/``eval()`` call.

    Args:
        encoder (MapTokenEncoder): the map-token encoder
            (:class:`~sbp_rl.modules.map_token.MapTokenEncoder`), whose ``decoder`` reads the
            maps' latents.

    Examples:
        >>> from tensordict import TensorDict
        >>> from sbp_rl.modules.aggregators import PointNetAggregator
        >>> from sbp_rl.modules.attention_pool import AttentionPool
        >>> from sbp_rl.modules.map_token import MapTokenEncoder
        >>> _ = torch.manual_seed(0)
        >>> grid = HashGridMap((0, 0, 0), (1, 1, 1), (0.25,), 4, num_maps=2, init_scale=0.1)
        >>> grid.mark_observed(torch.rand(2, 10, 3))
        >>> maps = {0: grid.export_sparse(0), 3: grid.export_sparse(1)}
        >>> enc = MapTokenEncoder(
        ...     nn.Linear(4, 8), PointNetAggregator(8, out_dim=16), AttentionPool(16, out_dim=12)
        ... )
        >>> bank = MapBankToken(enc).load(maps, grid.config)
        >>> td = bank(TensorDict({"extra": {"scene_id": torch.tensor([3, 0, 3])}}, [3]))
        >>> td["map_token"].shape, torch.equal(td["map_token"][0], td["map_token"][2])
        (torch.Size([3, 12]), True)
    """

    in_keys = [_keys.SCENE_ID]
    out_keys = [_keys.MAP_TOKEN]

    def __init__(self, encoder: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder
        for name in ("latent", "coords", "mask", "rows"):
            self.register_buffer(name, torch.zeros(0), persistent=False)
        self._tokens: dict[int, torch.Tensor] = {}

    def train(self, mode: bool = True) -> MapBankToken:
        """Set the mode and forget the cached evaluation tokens (the weights may change)."""
        self._tokens.clear()
        return super().train(mode)

    @torch.no_grad()
    def load(self, maps: Mapping[int, SparseMap], grid_config: GridConfig) -> MapBankToken:
        """Fill the bank with ``{scene_id: map}`` (e.g. :func:`sbp_rl.mapping.load_map` results).

        Args:
            maps (Mapping[int, SparseMap]): one map per scene id (non-negative ints).
            grid_config (GridConfig): the grid the maps were fitted on.

        Returns:
            MapBankToken: ``self``.
        """
        if not maps:
            raise ValueError("MapBankToken.load: maps is empty, expected one map per scene id")
        if min(int(i) for i in maps) < 0:
            raise ValueError(f"MapBankToken.load: scene ids must be >= 0, got {sorted(maps)}")
        self._tokens.clear()
        grid = HashGridMap.from_config(grid_config, num_maps=1)
        coords = grid.vertex_coords(-1)
        latents, points = [], []
        for sparse in maps.values():
            grid.reset_maps([0], sparse)
            features, mask = grid.vertex_features(-1, [0])
            latents.append(features[0, mask[0]])
            points.append(coords[mask[0]])
        size = max(1, *(len(p) for p in points))
        device = self.latent.device
        self.latent = torch.zeros(len(maps), size, latents[0].shape[-1], device=device)
        self.coords = torch.zeros(len(maps), size, 3, device=device)
        self.mask = torch.zeros(len(maps), size, dtype=torch.bool, device=device)
        for row, (lat, pts) in enumerate(zip(latents, points, strict=True)):
            self.latent[row, : len(lat)] = lat
            self.coords[row, : len(pts)] = pts
            self.mask[row, : len(pts)] = True
        ids = [int(i) for i in maps]
        self.rows = torch.full((max(ids) + 1,), -1, dtype=torch.long, device=device)
        self.rows[torch.tensor(ids, device=device)] = torch.arange(len(ids), device=device)
        return self

    def lookup(self, scene: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Latents ``[..., M, d]``, coords ``[..., M, 3]`` and mask ``[..., M]`` of scene ids.

        Raises:
            KeyError: for a scene id the bank holds no map of.
        """
        ids = scene.long().to(self.rows.device)
        known = (ids >= 0) & (ids < len(self.rows))
        row = self.rows[ids.clamp(0, len(self.rows) - 1)]
        if not (known & (row >= 0)).all():
            bad = ids[~(known & (row >= 0))].unique().tolist()
            held = torch.nonzero(self.rows >= 0).flatten().tolist()
            shown = held[:10] + (["..."] if len(held) > 10 else [])
            raise KeyError(f"MapBankToken: no map for scene ids {bad} (the bank holds {shown})")
        return self.latent[row], self.coords[row], self.mask[row]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        scene = tensordict.get(_keys.SCENE_ID, None)
        if scene is None:  # a task without scenes: only a bank of one map can answer
            held = torch.nonzero(self.rows >= 0).flatten()
            if held.numel() != 1:
                raise KeyError(
                    f"MapBankToken: the input has no {_keys.SCENE_ID} entry, so which of the "
                    f"bank's {held.numel()} maps to read is unknown"
                )
            scene = held.expand(tensordict.shape)
        unique, inverse = torch.unique(scene.reshape(-1), return_inverse=True)
        if self.training or torch.is_grad_enabled():
            tokens = self.encoder(*self.lookup(unique))  # [U, D]: one encoding per distinct scene
        else:
            ids = unique.tolist()
            missing = [i for i in ids if i not in self._tokens]
            if missing:
                new = self.encoder(*self.lookup(torch.tensor(missing, device=unique.device)))
                self._tokens.update(zip(missing, new, strict=True))
            tokens = torch.stack([self._tokens[i] for i in ids])
        tensordict.set(_keys.MAP_TOKEN, tokens[inverse].reshape(*scene.shape, -1))
        return tensordict
