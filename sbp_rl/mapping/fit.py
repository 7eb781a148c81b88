"""Fitting latent maps to mapping datasets: decoder pre-training over many scenes, frozen-decoder fits.

Both are :func:`fit_maps`: the grid holds one map per scene (``HashGridMap(num_maps=S)``), every step
draws the same number of points from every scene, and the loss is ``1 - cos(D_theta(F_psi(x)), y)``
averaged over them. Pre-training (``train_decoder=True``) updates the grid with
:class:`~sbp_rl.modules.latent_map.row_adam.RowSparseAdam` and the shared decoder with
:class:`torch.optim.Adam`; fitting new scenes (``train_decoder=False``) updates the grid only and
leaves the decoder bit-identical.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sbp_rl.mapping.dataset import MappingDataset
from sbp_rl.modules.latent_map.decoder import cosine_loss
from sbp_rl.modules.latent_map.hash_grid import HashGridMap
from sbp_rl.modules.latent_map.row_adam import RowSparseAdam

__all__ = ["FitResult", "fit_maps", "reconstruction_cosine"]


@dataclass
class FitResult:
    """What a :func:`fit_maps` run did.

    Attributes:
        losses (list[float]): the loss of every step.
        seconds (float): wall time of the optimisation.
        num_points (list[int]): training points per map.
    """

    losses: list[float]
    seconds: float
    num_points: list[int]


def _check(grid: HashGridMap, decoder: nn.Module, dataset: MappingDataset) -> None:
    in_dim, out_dim = getattr(decoder, "in_dim", None), getattr(decoder, "out_dim", None)
    if in_dim is not None and in_dim != grid.get_out_dim():
        raise ValueError(
            f"decoder.in_dim ({in_dim}) must equal the grid's latent size get_out_dim() ({grid.get_out_dim()})"
        )
    if out_dim is not None and out_dim != dataset.embed_dim:
        raise ValueError(
            f"decoder.out_dim ({out_dim}) must equal the dataset's embed_dim ({dataset.embed_dim})"
        )
    if len(dataset) and (
        int(dataset.scene_ids.min()) < 0 or int(dataset.scene_ids.max()) >= grid.num_maps
    ):
        raise ValueError(
            f"dataset.scene_ids must index the grid's maps [0, {grid.num_maps}), got ids in "
            f"[{int(dataset.scene_ids.min())}, {int(dataset.scene_ids.max())}]"
        )


def fit_maps(
    grid: HashGridMap,
    decoder: nn.Module,
    dataset: MappingDataset,
    *,
    steps: int = 1000,
    batch_size: int = 4096,
    lr: float = 1e-2,
    decoder_lr: float = 1e-3,
    train_decoder: bool = True,
    generator: torch.Generator | None = None,
    callback: Callable[[int, float], None] | None = None,
) -> FitResult:
    """Fit map ``s`` of ``grid`` to the rows of ``dataset`` with ``scene_ids == s`` (and the decoder).

    Every map with points is marked observed at its points' corner vertices (so
    :meth:`HashGridMap.export_sparse` and observed-only queries cover exactly the fitted region),
    then each step draws ``batch_size // S`` points with replacement from each of the ``S`` maps
    that have points and takes one optimiser step on ``cosine_loss`` over all of them. Maps
    without points are left untouched.

    Args:
        grid (HashGridMap): ``num_maps`` > every ``dataset.scene_ids``; its table must use
            row-sparse gradients (the default) or dense ones.
        decoder (nn.Module): latents ``[..., d]`` to embeddings ``[..., k]``
            (:class:`~sbp_rl.modules.latent_map.decoder.LatentDecoder`).
        dataset (MappingDataset): training rows, on the grid's device.

    Keyword Args:
        steps (int): optimiser steps. Defaults to ``1000``.
        batch_size (int): points per step over all maps. Defaults to ``4096``.
        lr (float): learning rate of the grid (``RowSparseAdam``). Defaults to ``1e-2``.
        decoder_lr (float): learning rate of the decoder (``Adam``). Defaults to ``1e-3``.
        train_decoder (bool): also train the decoder; ``False`` leaves its weights, their
            ``requires_grad`` flags and its train/eval mode as they were. Defaults to ``True``.
        generator (torch.Generator, optional): random source of the minibatches.
        callback (Callable[[int, float], None], optional): called as ``callback(step, loss)``
            after every step (e.g. to advance a progress bar).

    Returns:
        FitResult: the loss of every step, the wall time and the points per map.

    Examples:
        >>> from sbp_rl.modules.latent_map.decoder import LatentDecoder
        >>> _ = torch.manual_seed(0)
        >>> x = torch.rand(512, 3)
        >>> y = F.normalize(torch.stack([x[:, 0], 1 - x[:, 0], x[:, 1]], -1), dim=-1)
        >>> data = MappingDataset(points=x, targets=y, scene_ids=torch.zeros(512, dtype=torch.long),
        ...                       view_ids=torch.zeros(512, dtype=torch.long), batch_size=[512])
        >>> grid = HashGridMap((0, 0, 0), (1, 1, 1), (0.5, 0.25), features_per_level=4)
        >>> decoder = LatentDecoder(8, 3, hidden_dim=16)
        >>> result = fit_maps(grid, decoder, data, steps=200, batch_size=256)
        >>> result.losses[-1] < 0.1 * result.losses[0], result.num_points
        (True, [512])
        >>> float(reconstruction_cosine(grid, decoder, data)[0]) > 0.95
        True
    """
    if steps < 0 or batch_size < 1:
        raise ValueError(f"steps must be >= 0 and batch_size >= 1, got {steps} and {batch_size}")
    _check(grid, decoder, dataset)
    device = grid.table.device
    dataset = dataset.to(device)
    counts = torch.bincount(dataset.scene_ids, minlength=grid.num_maps).tolist()
    maps = [m for m, n in enumerate(counts) if n > 0]
    if not maps:
        raise ValueError("dataset holds no points to fit")
    order = torch.argsort(dataset.scene_ids, stable=True)
    points, targets = dataset.points[order].to(grid.table.dtype), dataset.targets[order]
    starts = torch.tensor([sum(counts[:m]) for m in maps], device=device)
    sizes = torch.tensor([counts[m] for m in maps], device=device)
    for m, s, n in zip(maps, starts.tolist(), sizes.tolist(), strict=True):
        grid.mark_observed(points[s : s + n], map_ids=m)
    per_map = max(1, batch_size // len(maps))
    map_ids = torch.tensor(maps, device=device)

    grid_optim = RowSparseAdam([grid.table], lr=lr)
    decoder_params = list(decoder.parameters())
    saved_flags = [p.requires_grad for p in decoder_params]
    saved_mode = decoder.training
    decoder_optim = None
    if train_decoder:
        decoder_optim = torch.optim.Adam(decoder_params, lr=decoder_lr)
    else:
        decoder.requires_grad_(False)
    if train_decoder:
        decoder.train()
    losses: list[float] = []
    start_time = time.perf_counter()
    try:
        for step in range(steps):
            u = torch.rand(len(maps), per_map, generator=generator).to(device)
            idx = starts[:, None] + (u * sizes[:, None]).long().clamp_max(sizes[:, None] - 1)
            features, valid = grid(points[idx], map_ids)
            loss = cosine_loss(decoder(features), targets[idx], valid)
            grid_optim.zero_grad(set_to_none=True)
            if decoder_optim is not None:
                decoder_optim.zero_grad(set_to_none=True)
            loss.backward()
            grid_optim.step()
            if decoder_optim is not None:
                decoder_optim.step()
            losses.append(float(loss.detach()))
            if callback is not None:
                callback(step, losses[-1])
    finally:
        for p, flag in zip(decoder_params, saved_flags, strict=True):
            p.requires_grad_(flag)
        decoder.train(saved_mode)
        grid.table.grad = None
    return FitResult(losses, time.perf_counter() - start_time, counts)


@torch.no_grad()
def reconstruction_cosine(
    grid: HashGridMap, decoder: nn.Module, dataset: MappingDataset, *, chunk: int = 65536
) -> Tensor:
    """Mean cosine similarity between ``D_theta(F_psi(x))`` and ``y`` per map (e.g. on held-out views).

    Args:
        grid (HashGridMap): the fitted maps.
        decoder (nn.Module): the decoder.
        dataset (MappingDataset): rows to score; ``scene_ids`` select the maps.

    Keyword Args:
        chunk (int): rows decoded at once. Defaults to ``65536``.

    Returns:
        Tensor: float64 ``[num_maps]``, NaN for maps without rows. A point outside the grid's
        box reads zero latents and counts like any other.
    """
    _check(grid, decoder, dataset)
    device = grid.table.device
    total = torch.zeros(grid.num_maps, dtype=torch.float64, device=device)
    count = torch.zeros(grid.num_maps, dtype=torch.float64, device=device)
    for start in range(0, len(dataset), chunk):
        part = dataset[start : start + chunk].to(device)
        scenes = part.scene_ids
        for m in scenes.unique().tolist():
            sel = scenes == m
            features, _ = grid(part.points[sel].to(grid.table.dtype), m)
            cos = F.cosine_similarity(
                decoder(features), part.targets[sel].to(features.dtype), dim=-1
            )
            total[m] += cos.double().sum()
            count[m] += cos.numel()
    return torch.where(count > 0, total / count.clamp_min(1), torch.nan)
