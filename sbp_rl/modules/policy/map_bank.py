"""A bank of static offline maps, one per scene, turned into each sample's map token by scene id."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from sbp_rl import keys as _keys
from sbp_rl.modules.latent_map.grid_config import GridConfig
from sbp_rl.modules.latent_map.hash_grid import HashGridMap
from sbp_rl.modules.latent_map.sparse_map import SparseMap
from sbp_rl.modules.points.low_rank import LowRankFeatures

__all__ = ["MapBankToken"]


class MapBankToken(TensorDictModuleBase):
    """The map token of each sample's scene, from banks of the offline maps of one or more splits.

    Offline maps are static per episode, so samples (demonstration steps, or env steps with
    offline priors) need to carry only ``("extra", "scene_id")``; this module holds the
    finest-level vertices of every scene's map (only the observed, in-bounds vertices, padded to
    the largest scene) and runs the map-token encoder (frozen decoder, aggregator, attention pool)
    once per distinct scene of a batch, then gathers the tokens to the samples: the same tokens as
    encoding each sample's map, at the cost of the scenes.

    A sample that carries its own map (``("map", "latent" | "coords" | "mask")``, as
    :class:`~sbp_rl.transforms.LatentMapTransform` writes in online mode) is encoded from it
    instead, so one policy (one state dict) reads offline maps through the bank and online maps
    from the env.

    The banks are non-persistent buffers: checkpoints leave them out (the maps come from their
    files). :meth:`load` fills a named bank (``"default"``) and :meth:`use` picks the one read,
    so that, say, the training and the OOD split's maps are both loaded before a policy is copied
    into collector workers, and evaluation switches between them. A sample without a scene id
    reads scene 0 (a task without scenes has one map).

    Without gradients (rollouts, collection) each scene's token is computed once and kept while
    the encoder's trainable weights stay the same: the cache compares them with a copy on each
    call, so weights written in place (a collector's shared-memory weight sync) are seen too.

    Args:
        encoder (MapTokenEncoder): the map-token encoder
            (:class:`~sbp_rl.modules.policy.map_token.MapTokenEncoder`), whose ``decoder`` reads the
            maps' latents.

    Keyword Args:
        read_maps (bool): list the map entries among :attr:`in_keys` (online maps), so that
            modules that select a policy's inputs (a value estimator, a loss) pass them on.
            Defaults to ``False`` (``in_keys`` is the scene id alone).
        centroid_origin (NestedKey, optional): an entry holding a position (or a pose whose first
            three values are one, e.g. ``("extra", "tcp_pose")``) from which the token's
            semantic-head centroids are seen
            (:meth:`~sbp_rl.modules.policy.map_token.MapTokenEncoder.centroids_relative_to`):
            each sample's offset to where the map shows each query. The scenes' tokens are
            still computed once; only that subtraction is per sample. Defaults to ``None``
            (the centroids in the map's frame).
        centroid_first (NestedKey, optional): an entry holding each sample's head index, e.g.
            ``("extra", "task_id")`` when the heads' queries are the task's objects in task-id
            order: that head's centroid comes first
            (:meth:`~sbp_rl.modules.policy.map_token.MapTokenEncoder.centroids_first`). Defaults
            to ``None`` (the heads in their order).

    Examples:
        >>> from tensordict import TensorDict
        >>> from sbp_rl.modules.points.pointnet import PointNetAggregator
        >>> from sbp_rl.modules.points.attention_pool import AttentionPool
        >>> from sbp_rl.modules.policy.map_token import MapTokenEncoder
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
        >>> _ = bank.load({0: grid.export_sparse(1)}, grid.config, name="ood")
        >>> bank.use("ood").active, sorted(bank.names)
        ('ood', ['default', 'ood'])
    """

    out_keys = [_keys.MAP_TOKEN]

    def __init__(
        self,
        encoder: nn.Module,
        *,
        read_maps: bool = False,
        centroid_origin: NestedKey | None = None,
        centroid_first: NestedKey | None = None,
    ) -> None:
        super().__init__()
        moved = [k for k in (centroid_origin, centroid_first) if k is not None]
        if moved and not getattr(encoder, "centroids", 0):
            raise ValueError(
                "MapBankToken: centroid_origin and centroid_first need an encoder with semantic "
                "heads (centroids > 0)"
            )
        self.encoder = encoder
        self.centroid_origin = centroid_origin
        self.centroid_first = centroid_first
        self.in_keys = (
            [_keys.SCENE_ID]
            + ([_keys.MAP_LATENT, _keys.MAP_COORDS, _keys.MAP_MASK] if read_maps else [])
            + moved
        )
        self.banks = nn.ModuleDict()
        self.active: str | None = None
        self._tokens: dict[tuple[str, int], torch.Tensor] = {}
        self._weights: list[torch.Tensor] = []

    @property
    def names(self) -> list[str]:
        """The names of the loaded banks."""
        return [key.removesuffix(_SUFFIX) for key in self.banks]

    def _bank(self) -> _Bank:
        if self.active is None:
            raise KeyError(
                "MapBankToken: no maps loaded (call load()), and the input carries no "
                f"{_keys.MAP_LATENT} entries to encode instead"
            )
        return self.banks[self.active + _SUFFIX]

    def use(self, name: str) -> MapBankToken:
        """Read the bank ``name`` from now on; returns ``self``."""
        if name + _SUFFIX not in self.banks:
            raise KeyError(f"MapBankToken: no bank named {name!r} (loaded: {self.names})")
        self.active = name
        return self

    def train(self, mode: bool = True) -> MapBankToken:
        """Set the mode and forget the cached tokens."""
        self._tokens.clear()
        return super().train(mode)

    @torch.no_grad()
    def load(
        self, maps: Mapping[int, SparseMap], grid_config: GridConfig, name: str = "default"
    ) -> MapBankToken:
        """Fill the bank ``name`` with ``{scene_id: map}`` (e.g. :func:`sbp_rl.mapping.load_map`
        results) and read it from now on.

        Args:
            maps (Mapping[int, SparseMap]): one map per scene id (non-negative ints).
            grid_config (GridConfig): the grid the maps were fitted on.
            name (str): the bank's name (see :meth:`use`). Defaults to ``"default"``.

        Returns:
            MapBankToken: ``self``.
        """
        if not maps:
            raise ValueError("MapBankToken.load: maps is empty, expected one map per scene id")
        if min(int(i) for i in maps) < 0:
            raise ValueError(f"MapBankToken.load: scene ids must be >= 0, got {sorted(maps)}")
        device = next(self.encoder.parameters(), torch.zeros(0)).device
        bank = _Bank(maps, grid_config).to(device)
        bank.set_features(self.encoder.decode(bank.latent, bank.coords))  # frozen: decoded once
        self.banks[name + _SUFFIX] = bank
        self._tokens = {k: v for k, v in self._tokens.items() if k[0] != name}
        self.active = name
        return self

    def lookup(self, scene: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Latents ``[..., M, d]``, coords ``[..., M, 3]`` and mask ``[..., M]`` of scene ids,
        from the bank in use.

        Raises:
            KeyError: for a scene id the bank holds no map of.
        """
        return self._bank().lookup(scene)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        token = self._token(tensordict)
        if self.centroid_origin is not None:
            origin = self._entry(tensordict, self.centroid_origin, "centroid_origin")
            token = self.encoder.centroids_relative_to(token, origin)
        if self.centroid_first is not None:
            head = self._entry(tensordict, self.centroid_first, "centroid_first")
            token = self.encoder.centroids_first(token, head)
        tensordict.set(_keys.MAP_TOKEN, token)
        return tensordict

    @staticmethod
    def _entry(tensordict: TensorDictBase, key: NestedKey, what: str) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"MapBankToken: {what} {key!r} is not in the input")
        return value

    def _token(self, tensordict: TensorDictBase) -> torch.Tensor:
        latent = tensordict.get(_keys.MAP_LATENT, None)
        if latent is not None:  # the sample's own map (online mapping)
            return self.encoder(
                latent, tensordict.get(_keys.MAP_COORDS), tensordict.get(_keys.MAP_MASK)
            )
        bank = self._bank()
        scene = tensordict.get(_keys.SCENE_ID, None)
        if scene is None:  # a task without scenes: only a bank of one map can answer
            held = torch.nonzero(bank.rows >= 0).flatten()
            if held.numel() != 1:
                raise KeyError(
                    f"MapBankToken: the input has no {_keys.SCENE_ID} entry, so which of the "
                    f"bank's {held.numel()} maps to read is unknown"
                )
            scene = held.expand(tensordict.shape)
        unique, inverse = torch.unique(scene.reshape(-1), return_inverse=True)
        if torch.is_grad_enabled():
            tokens = self._encode(bank, unique)  # [U, D]: once per distinct scene
        else:
            self._forget_if_weights_changed()
            ids = unique.tolist()
            missing = [i for i in ids if (self.active, i) not in self._tokens]
            if missing:
                new = self._encode(bank, torch.tensor(missing, device=unique.device))
                self._tokens.update(
                    ((self.active, i), t) for i, t in zip(missing, new, strict=True)
                )
            tokens = torch.stack([self._tokens[self.active, i] for i in ids])
        return tokens[inverse].reshape(*scene.shape, -1)

    def _encode(self, bank: _Bank, scenes: torch.Tensor) -> torch.Tensor:
        """Tokens ``[U, D]`` of distinct scene ids ``[U]``; fixed semantic heads' centroids are
        computed once per map and query (:meth:`_Bank.raw_centroids`)."""
        enc = self.encoder
        features, coords, mask = bank.lookup(scenes, decoded=True)
        centroids = None
        if enc.centroids and not enc.learn_queries:
            raw = bank.raw_centroids(enc)[bank.rows_of(scenes)]
            centroids = enc.standardize_centroids(raw)
        elif enc.centroids and enc.lattice is not None:
            centroids = enc.semantic_centroids(bank.lookup(scenes)[0], coords, mask)
        return enc.encode_features(features, coords, mask, centroids)

    def raw_centroids(self, name: str | None = None) -> torch.Tensor:
        """``[S, 3 * C]`` the semantic heads' unstandardised centroids of every map of the bank
        ``name`` (the active one by default), in row order: what
        :meth:`~sbp_rl.modules.policy.map_token.MapTokenEncoder.fit_centroid_norm` fits."""
        bank = self._bank() if name is None else self.banks[name + _SUFFIX]
        return bank.raw_centroids(self.encoder)

    def _forget_if_weights_changed(self) -> None:
        weights = [p for p in self.encoder.parameters() if p.requires_grad]
        same = len(weights) == len(self._weights) and all(
            a.shape == b.shape and torch.equal(a, b)
            for a, b in zip(weights, self._weights, strict=True)
        )
        if not same:
            self._tokens.clear()
            self._weights = [p.detach().clone() for p in weights]


_SUFFIX = "_maps"  # module names of the banks: "train" or "eval" alone would shadow nn.Module's


class _Bank(nn.Module):
    """The finest-level vertices of a set of scene maps: padded latents, their decoded
    embeddings (set by the owner, :meth:`set_features`), coords, mask, and rows.

    ``rows[scene_id]`` is the scene's row, -1 for a scene without a map. Buffers are
    non-persistent: a checkpoint never holds the maps.
    """

    def __init__(self, maps: Mapping[int, SparseMap], grid_config: GridConfig) -> None:
        super().__init__()
        grid = HashGridMap.from_config(grid_config, num_maps=1)
        coords = grid.vertex_coords(-1)
        latents, points = [], []
        for sparse in maps.values():
            grid.reset_maps([0], sparse)
            features, mask = grid.vertex_features(-1, [0])
            latents.append(features[0, mask[0]])
            points.append(coords[mask[0]])
        size = max(1, *(len(p) for p in points))
        latent = torch.zeros(len(maps), size, latents[0].shape[-1])
        xyz = torch.zeros(len(maps), size, 3)
        valid = torch.zeros(len(maps), size, dtype=torch.bool)
        for row, (lat, pts) in enumerate(zip(latents, points, strict=True)):
            latent[row, : len(lat)] = lat
            xyz[row, : len(pts)] = pts
            valid[row, : len(pts)] = True
        ids = [int(i) for i in maps]
        rows = torch.full((max(ids) + 1,), -1, dtype=torch.long)
        rows[torch.tensor(ids)] = torch.arange(len(ids))
        for name, value in (("latent", latent), ("coords", xyz), ("mask", valid), ("rows", rows)):
            self.register_buffer(name, value, persistent=False)
        for name in ("feature_coeff", "feature_basis", "feature_mean"):  # see set_features
            self.register_buffer(name, torch.zeros(0), persistent=False)
        self._centroid_key: tuple[torch.Tensor, ...] | None = None  # see raw_centroids
        self._raw_centroids = torch.zeros(0)

    def set_features(self, features: torch.Tensor) -> None:
        """Keep the decoded embeddings ``[S, M, k]`` of the vertices, by their coordinates in the
        smallest basis that holds them (:class:`~sbp_rl.modules.points.low_rank.LowRankFeatures`: the
        token's first layer then costs the decoder's hidden width per vertex, not ``k``)."""
        low = LowRankFeatures.fit(features, self.mask)
        self.feature_coeff, self.feature_basis, self.feature_mean = low.coeff, low.basis, low.mean

    def lookup(
        self, scene: torch.Tensor, decoded: bool = False
    ) -> tuple[torch.Tensor | LowRankFeatures, torch.Tensor, torch.Tensor]:
        row = self.rows_of(scene)
        if decoded:
            values = LowRankFeatures(self.feature_coeff, self.feature_basis, self.feature_mean)[row]
        else:
            values = self.latent[row]
        return values, self.coords[row], self.mask[row]

    def raw_centroids(self, encoder: nn.Module) -> torch.Tensor:
        """``[S, 3 * C]`` the encoder's fixed semantic heads' unstandardised centroids of every
        map, kept while the heads' queries and scale stay the same."""
        key = (encoder.semantic_query.detach(), encoder.semantic_log_scale.detach())
        held = self._centroid_key
        if held is None or not all(torch.equal(a, b) for a, b in zip(held, key, strict=True)):
            with torch.no_grad():  # a few maps at a time: a lattice decodes many points per map
                self._raw_centroids = torch.cat(
                    [
                        encoder.semantic_centroids(*parts, standardize=False)
                        for parts in zip(
                            *(x.split(16) for x in (self.latent, self.coords, self.mask)),
                            strict=True,
                        )
                    ]
                )
            self._centroid_key = tuple(k.clone() for k in key)
        return self._raw_centroids

    def rows_of(self, scene: torch.Tensor) -> torch.Tensor:
        """The bank's rows of scene ids (``KeyError`` for a scene without a map)."""
        ids = scene.long().to(self.rows.device)
        known = (ids >= 0) & (ids < len(self.rows))
        row = self.rows[ids.clamp(0, len(self.rows) - 1)]
        if not (known & (row >= 0)).all():
            bad = ids[~(known & (row >= 0))].unique().tolist()
            held = torch.nonzero(self.rows >= 0).flatten().tolist()
            shown = held[:10] + (["..."] if len(held) > 10 else [])
            raise KeyError(f"MapBankToken: no map for scene ids {bad} (the bank holds {shown})")
        return row
