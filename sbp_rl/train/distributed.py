"""Data-parallel training under ``torchrun``: the process group, and a check that every rank holds
the same weights."""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch

__all__ = ["init_distributed", "parameter_digests"]


def init_distributed() -> tuple[int, int, torch.device | None]:
    """Join the torchrun process group when ``WORLD_SIZE > 1``: ``(rank, world size, device)``.

    The backend is NCCL on CUDA (one GPU per local rank) and gloo on CPU; ``device`` is that
    rank's GPU, or ``None`` (let ``optim.device`` decide) when running alone.
    """
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, None
    cuda = torch.cuda.is_available()
    dist.init_process_group("nccl" if cuda else "gloo")
    device = None
    if cuda:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    return dist.get_rank(), world, device


def parameter_digests(params: Sequence[torch.Tensor], world: int) -> list[float]:
    """Every rank's sum of ``|p|`` over its parameters (all equal when the ranks are in sync)."""
    total = torch.stack([p.detach().double().abs().sum() for p in params]).sum()
    if world <= 1:
        return [total.item()]
    import torch.distributed as dist

    gathered = [torch.zeros_like(total) for _ in range(world)]
    dist.all_gather(gathered, total)
    return [g.item() for g in gathered]
