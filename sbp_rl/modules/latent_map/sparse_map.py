"""The observed part of one map, as map files hold it (:class:`SparseMap`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from sbp_rl.modules.latent_map.grid_config import GridConfig

__all__ = ["SparseMap"]


@dataclass(frozen=True)
class SparseMap:
    """The observed part of one map: per-level row ids and row values, plus observed vertices.

    A compact, device-movable snapshot that :meth:`HashGridMap.reset_maps` writes into a map slot
    (rows not listed get a fresh initialisation). Keep it in memory (``.to(device, dtype)`` once)
    to apply the same prior at every episode reset.

    Args:
        config (GridConfig): the grid the rows belong to.
        rows (tuple[Tensor, ...]): per level, int64 ``[n_l]`` sorted unique row ids inside that
            level's table (lattice vertex ids for dense grids, hash buckets for hashed grids).
        values (tuple[Tensor, ...]): per level, ``[n_l, c]`` row values.
        observed (tuple[Tensor, ...]): per level, int64 ``[m_l]`` sorted unique ids of the observed
            lattice vertices (dense lattice order, see :meth:`HashGridMap.vertex_coords`).
        encoder_name (str, optional): which patch encoder the latents encode. Defaults to ``None``.
        embed_dim (int, optional): that encoder's embedding size. Defaults to ``None``.
        decoder_fingerprint (str, optional): :meth:`LatentDecoder.fingerprint` of the decoder
            the map was fitted with. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> from sbp_rl.modules import HashGridMap
        >>> grid = HashGridMap((0, 0, 0), (1, 1, 1), resolutions=(0.5,), features_per_level=2)
        >>> grid.mark_observed(torch.tensor([[0.1, 0.1, 0.1]]))
        >>> sparse = grid.export_sparse(0)
        >>> sparse.rows[0].tolist(), sparse.num_rows
        ([0, 1, 3, 4, 9, 10, 12, 13], 8)
    """

    config: GridConfig
    rows: tuple[Tensor, ...]
    values: tuple[Tensor, ...]
    observed: tuple[Tensor, ...]
    encoder_name: str | None = None
    embed_dim: int | None = None
    decoder_fingerprint: str | None = field(default=None)

    @property
    def num_rows(self) -> int:
        """Total number of stored rows over all levels."""
        return sum(int(r.numel()) for r in self.rows)

    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> SparseMap:
        """A copy with tensors on ``device`` and values in ``dtype`` (ids stay int64)."""
        return SparseMap(
            config=self.config,
            rows=tuple(r.to(device=device) for r in self.rows),
            values=tuple(v.to(device=device, dtype=dtype) for v in self.values),
            observed=tuple(o.to(device=device) for o in self.observed),
            encoder_name=self.encoder_name,
            embed_dim=self.embed_dim,
            decoder_fingerprint=self.decoder_fingerprint,
        )
