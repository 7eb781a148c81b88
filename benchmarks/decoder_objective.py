"""One step of an online map fit through a frozen LatentDecoder: hand-written pass against autograd.

Times ``LatentDecoder.cosine_objective`` (the loss ``sum_i w_i (1 - cos(D(z_i), y_i))`` and its
gradient in the latents, built once per set of targets) against the same loss and gradient by
``torch.autograd.grad``, measured in the same run, for a few point counts and target sizes
(decoder 64 -> 240 -> 240 -> k, the transform's default; 41 points is one 128x128 frame of 8x8
patches with the robot left out).

    python benchmarks/decoder_objective.py [--threads 1]
"""

from __future__ import annotations

import argparse

import torch
import torch.nn.functional as F
from torch.utils.benchmark import Timer

from sbp_rl.modules.latent_map.decoder import LatentDecoder

CASES = ((41, 384), (41, 768), (256, 768), (1024, 1024))


def timed(fn, threads: int, min_run_time: float) -> float:
    """Median microseconds per call."""
    timer = Timer("fn()", globals={"fn": fn}, num_threads=threads)
    return timer.blocked_autorange(min_run_time=min_run_time).median * 1e6


def case(n: int, k: int, threads: int, min_run_time: float) -> tuple[float, float]:
    """Microseconds per step for ``n`` points and ``k``-d targets: autograd, then the objective."""
    torch.manual_seed(0)
    decoder = LatentDecoder(64, k).requires_grad_(False)
    z, targets, weight = torch.randn(n, 64), torch.randn(n, k), torch.full((n,), 1.0 / n)
    objective = decoder.cosine_objective(F.normalize(targets, dim=-1), weight)

    def autograd_step() -> torch.Tensor:
        leaf = z.clone().requires_grad_()
        loss = ((1 - F.cosine_similarity(decoder(leaf), targets, dim=-1)) * weight).sum()
        return torch.autograd.grad(loss, leaf)[0]

    return (
        timed(autograd_step, threads, min_run_time),
        timed(lambda: objective(z), threads, min_run_time),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--min-run-time", type=float, default=1.0, help="seconds per timing")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch threads={args.threads}; median us per step (loss and gradient in the latents)")
    print("| points | target dim | autograd | cosine_objective | speed-up |")
    print("|---|---|---|---|---|")
    for n, k in CASES:
        ref, ours = case(n, k, args.threads, args.min_run_time)
        print(f"| {n} | {k} | {ref:.0f} | {ours:.0f} | {ref / ours:.2f}x |")


if __name__ == "__main__":
    main()
