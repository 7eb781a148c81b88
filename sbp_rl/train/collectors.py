"""Collectors from a recipe's ``collector`` group: one process, one CPU env per worker process,
or Ray actors; and the reseeding that makes a batch depend only on the weights and the seed."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import EnvBase

__all__ = ["ReseedingCollector", "make_collector", "ray_session", "reseed"]


def make_collector(
    collector: DictConfig,
    make_env: Callable[[], EnvBase],
    policy: nn.Module,
    total_frames: int,
    *,
    policy_device: torch.device | None = None,
    storing_device: torch.device | None = None,
):
    """The collector of a recipe's ``collector`` group (``backend``, ``num_workers``,
    ``frames_per_batch``, ``ray``), every worker building its env with ``make_env`` (picklable).

    - ``single``: a ``Collector`` in this process (one CPU env, or one batched GPU env);
    - ``multi``: a ``MultiSyncCollector``, one CPU env per worker process, weights through
      shared memory;
    - ``ray``: TorchRL's ``RayCollector``, one :class:`ReseedingCollector` per Ray actor
      (``collector.num_workers`` of them, ``collector.ray.num_cpus`` / ``num_gpus`` each), on the
      Ray runtime of :func:`ray_session`; weights go out through ``RayWeightSyncScheme`` (a gloo
      process group). ``collector.ray.sync`` gathers ``frames_per_batch / num_workers`` frames
      from every worker per batch; async hands out each worker's batch of ``frames_per_batch``
      frames as it comes and updates that worker's weights right after.

    The envs come from ``make_env``, a picklable zero-argument factory; a function of a module
    the Ray workers cannot import (a recipe's ``utils.py``) travels to them by value.
    """
    from torchrl.collectors import MultiSyncCollector

    c = collector
    common = {
        "frames_per_batch": c.frames_per_batch,
        "total_frames": total_frames,
        "device": policy_device,
        "storing_device": storing_device,
        "auto_register_policy_transforms": False,
    }
    if c.backend == "single":
        return Collector(make_env, policy, **common)
    if c.backend == "multi":
        from torchrl.weight_update import SharedMemWeightSyncScheme

        return MultiSyncCollector(
            [make_env] * c.num_workers,
            policy,
            cat_results="stack",
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            **common,
        )
    from ray import cloudpickle
    from torchrl.collectors.distributed import RayCollector

    # The workers import sbp_rl, but not a recipe folder: its functions travel by value.
    module = getattr(getattr(make_env, "func", make_env), "__module__", None)
    if module in sys.modules and module.split(".")[0] not in ("sbp_rl", "torchrl"):
        cloudpickle.register_pickle_by_value(sys.modules[module])
    remote = {"num_cpus": c.ray.num_cpus, "num_gpus": c.ray.num_gpus or None}
    ray_collector = RayCollector(
        [make_env] * c.num_workers,
        policy,
        frames_per_batch=c.frames_per_batch,
        total_frames=total_frames,
        device=policy_device,
        collector_class=ReseedingCollector,
        collector_kwargs={"auto_register_policy_transforms": False},
        remote_configs=remote,
        sync=c.ray.sync,
        update_after_each_batch=not c.ray.sync,
    )
    ray_collector.update_policy_weights_()  # connects the weight transport before the first batch
    return ray_collector


@contextlib.contextmanager
def ray_session(collector: DictConfig) -> Iterator[None]:
    """The Ray runtime of a ``collector`` group with ``backend=ray``, shut down on exit if this
    call started it.

    ``collector.ray.address`` null starts a local cluster of ``collector.num_workers *
    collector.ray.num_cpus`` CPUs (no dashboard; ``collector.ray.object_store_memory``); an
    address (``auto`` for the cluster of ``ray start`` on this machine, ``ray://host:10001`` for
    a remote one) joins that cluster, and on exit only disconnects from it. Does nothing for the
    other backends, or when Ray is already initialised (its owner shuts it down).
    """
    if collector.backend != "ray":
        yield
        return
    import ray

    if ray.is_initialized():
        yield
        return
    r = collector.ray
    kwargs: dict[str, Any] = {"logging_level": "warning", "include_dashboard": False}
    if r.address is None:
        kwargs["num_cpus"] = collector.num_workers * r.num_cpus
        kwargs["num_gpus"] = collector.num_workers * r.num_gpus
        kwargs["object_store_memory"] = r.object_store_memory
    else:
        kwargs = {"address": r.address, "logging_level": "warning"}
    ray.init(**kwargs)
    try:
        yield
    finally:
        ray.shutdown()


class ReseedingCollector(Collector):
    """A ``Collector`` whose ``set_seed`` also seeds its process and resets its envs.

    What ``MultiSyncCollector`` does in each worker (seed the env, ``torch.manual_seed`` and
    ``np.random.seed`` with the same seed, then reset), for the Ray actors of
    :func:`make_collector`: there, ``set_seed`` is the only call that reaches the workers, so a
    batch after a reseed depends only on the weights and the seed, as with the other backends.
    """

    def __repr__(self) -> str:  # Ray prefixes every line a worker logs with its actor's repr
        return f"{type(self).__name__}(worker={self.worker_idx})"

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        out = super().set_seed(seed, static_seed=static_seed)
        torch.manual_seed(seed)
        np.random.seed(seed % 2**32)
        self.reset()
        return out


def reseed(collector, seed: int, backend: str) -> None:
    """Reseed every env of the collector and the exploration noise, then reset the envs."""
    torch.manual_seed(seed)
    collector.set_seed(seed)
    if backend == "single":  # the others reset their workers in set_seed (and seed their RNGs)
        collector.reset()
