"""The mapping dataset ``D``: world points ``x`` of image patches and their embeddings ``y``."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import tensorclass
from torch import Tensor

from sbp_rl.geometry import backproject_patches
from sbp_rl.mapping.scan import Scan
from sbp_rl.modules.encoders.patch import PatchEncoder

__all__ = ["MappingDataset", "build_dataset"]


@tensorclass
class MappingDataset:
    """``(x, y)`` pairs of one or many scenes, one row per image patch, batch size ``[N]``.

    A :func:`~tensordict.tensorclass`: index it with a mask or ids, ``torch.cat`` several, move it
    with ``.to(device)``.

    Attributes:
        points (Tensor): ``[N, 3]`` world positions ``x`` of the patch centres, metres.
        targets (Tensor): ``[N, k]`` patch embeddings ``y``.
        scene_ids (Tensor): int64 ``[N]``: the scene (map slot of the grid fitted to it).
        view_ids (Tensor): int64 ``[N]``: the view of that scene's scan the patch comes from.

    Examples:
        >>> data = MappingDataset(points=torch.zeros(4, 3), targets=torch.ones(4, 8),
        ...                       scene_ids=torch.tensor([0, 0, 1, 1]),
        ...                       view_ids=torch.tensor([0, 1, 0, 1]), batch_size=[4])
        >>> train, held_out = data.split_views([1])
        >>> len(train), len(held_out), held_out.view_ids.tolist(), data.embed_dim
        (2, 2, [1, 1], 8)
        >>> len(torch.cat([data, train])), data.scene(1).scene_ids.tolist()
        (6, [1, 1])
    """

    points: Tensor
    targets: Tensor
    scene_ids: Tensor
    view_ids: Tensor

    @property
    def embed_dim(self) -> int:
        """Embedding size ``k``."""
        return int(self.targets.shape[-1])

    def scene(self, scene_id: int) -> MappingDataset:
        """The rows of one scene."""
        return self[self.scene_ids == scene_id]

    def split_views(
        self, held_out: Tensor | Sequence[int]
    ) -> tuple[MappingDataset, MappingDataset]:
        """``(train, held_out)``: rows whose ``view_ids`` are not / are in ``held_out``."""
        ids = torch.as_tensor(held_out, dtype=torch.long, device=self.view_ids.device).reshape(-1)
        mask = torch.isin(self.view_ids, ids)
        return self[~mask], self[mask]


def build_dataset(
    scan: Scan,
    encoder: PatchEncoder,
    scene_id: int = 0,
    *,
    bounds_min: Sequence[float],
    bounds_max: Sequence[float],
    exclude_ids: Tensor | Sequence[int] | None = None,
    far: float | None = None,
    min_valid_fraction: float = 0.5,
    max_excluded_fraction: float | None = None,
    views_per_batch: int = 8,
) -> MappingDataset:
    """Encode every view of ``scan`` and back-project its patches: the dataset ``D`` of a scene.

    Each view goes through ``encoder`` (:meth:`~sbp_rl.modules.encoders.patch.PatchEncoder.encode`,
    ``[h, w, k]`` embeddings, each pooled over the patch's non-excluded pixels when the encoder
    can); each patch gets the world point
    of :func:`sbp_rl.geometry.backproject_patches` (patch-centre ray at the median depth of its
    valid pixels). A patch is kept when enough of its pixels have a real depth (``<= far``), are not
    of an excluded id (by default the robot's links, ``scan.exclude_ids``) and lie in the box, its
    point lies in the box and its embedding is finite.

    Args:
        scan (Scan): the frames (see :func:`sbp_rl.mapping.scan.scan_scene`).
        encoder (PatchEncoder): images to patch embeddings.
        scene_id (int): the value of ``scene_ids`` for these rows. Defaults to ``0``.

    Keyword Args:
        bounds_min (Sequence[float]): lower corner of the map's box, metres.
        bounds_max (Sequence[float]): upper corner, metres.
        exclude_ids (Tensor | Sequence[int], optional): segmentation ids to drop. Defaults to
            ``scan.exclude_ids``.
        far (float, optional): depths beyond this are invalid, metres. Defaults to no limit.
        min_valid_fraction (float): share of a patch's pixels that must be valid. Defaults to
            ``0.5``.
        max_excluded_fraction (float, optional): largest share of a patch's pixels that may be
            of an excluded id. Defaults to ``encoder.max_excluded_fraction``: ``1.0`` for an
            encoder that pools over the other pixels alone (such a patch's target shows no
            robot), else ``0.0`` (a ViT token mixes the robot in: a patch that shows it is
            left out).
        views_per_batch (int): views encoded at once. Defaults to ``8``.

    Returns:
        MappingDataset: the kept patches, ``view_ids`` numbering the scan's views.
    """
    if views_per_batch < 1:
        raise ValueError(f"views_per_batch must be >= 1, got {views_per_batch}")
    exclude = scan.exclude_ids if exclude_ids is None else torch.as_tensor(exclude_ids).long()
    if max_excluded_fraction is None:
        max_excluded_fraction = encoder.max_excluded_fraction
    rgb, depth, seg = scan.image("rgb"), scan.image("depth"), scan.image("segmentation")
    intrinsic, extrinsic = scan.image("intrinsic_cv"), scan.image("extrinsic_cv")
    parts = []
    for start in range(0, len(scan), views_per_batch):
        sl = slice(start, start + views_per_batch)
        with torch.no_grad():
            emb = encoder.encode(rgb[sl], seg[sl], exclude)
        device = emb.device
        patches = backproject_patches(
            depth[sl].to(device),
            intrinsic[sl].to(device),
            tuple(emb.shape[-3:-1]),
            extrinsic_cv=extrinsic[sl].to(device),
            segmentation=seg[sl].to(device),
            exclude_ids=exclude.to(device),
            far=far,
            bounds_min=bounds_min,
            bounds_max=bounds_max,
            min_valid_fraction=min_valid_fraction,
            max_excluded_fraction=max_excluded_fraction,
        )
        keep = patches.valid & torch.isfinite(emb).all(-1)
        views = torch.arange(start, start + emb.shape[0], device=device)
        views = views.view(-1, 1, 1).expand(keep.shape)
        n = int(keep.sum())
        parts.append(
            MappingDataset(
                points=patches.points[keep].float(),
                targets=emb[keep].float(),
                scene_ids=torch.full((n,), int(scene_id), dtype=torch.long, device=device),
                view_ids=views[keep],
                batch_size=[n],
            )
        )
    return torch.cat(parts)
