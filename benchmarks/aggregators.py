"""Map-token aggregators: PointNet against Point Transformer, forward and forward+backward.

Times ``AttentionPool(aggregator(coords, features, mask))`` (the map token without the frozen
decoder) on random vertex sets at table (M = 500) and room (M = 10,000) scale, and prints a table
with the Point Transformer / PointNet ratio measured in the same run.

"forward" runs under ``torch.no_grad`` (as in data collection); "fwd+bwd" is a training step's
forward and backward of the token's sum. On a small shared CPU, ``--threads 1`` can be faster
than more threads (the FPS loop issues many small ops). Examples:

    python benchmarks/aggregators.py --quick
    python benchmarks/aggregators.py --device cuda --batch 64 --vertices 500 10000
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import time

import torch

from sbp_rl.modules.points.attention_pool import AttentionPool
from sbp_rl.modules.points.point_transformer import PointTransformerAggregator
from sbp_rl.modules.points.pointnet import PointNetAggregator


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1, ...)")
    p.add_argument("--batch", type=int, default=64, help="envs per batch")
    p.add_argument("--vertices", type=int, nargs="+", default=[500, 10_000], help="padded M")
    p.add_argument("--valid-fraction", type=float, default=0.75, help="mean share of real vertices")
    p.add_argument("--feature-dim", type=int, default=128, help="decoded embedding size k")
    p.add_argument("--pointnet-dim", type=int, default=128, help="PointNet hidden and output width")
    p.add_argument("--pt-dims", type=int, nargs="+", default=[64, 128], help="PT stage widths")
    p.add_argument(
        "--pt-samples", type=int, nargs="+", default=[512, 128], help="PT FPS samples per stage"
    )
    p.add_argument("--neighbors", type=int, default=16, help="PT neighbours per point")
    p.add_argument("--chunk-elements", type=int, default=1 << 24, help="PT kNN distance block")
    p.add_argument("--repeats", type=int, default=5, help="timed repeats (median reported)")
    p.add_argument("--warmup", type=int, default=2, help="untimed warm-up runs")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--quick", action="store_true", help="1 warm-up and 2 repeats")
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args()


def make_inputs(batch: int, m: int, k: int, frac: float, device: torch.device, seed: int):
    g = torch.Generator().manual_seed(seed)
    coords = torch.rand(batch, m, 3, generator=g) * torch.tensor([7.0, 12.0, 3.0])  # a room, m
    feats = torch.randn(batch, m, k, generator=g)
    low = max(1, int(m * (2 * frac - 1))) if frac > 0.5 else 1
    counts = torch.randint(low, m + 1, (batch, 1), generator=g)
    mask = torch.arange(m).expand(batch, m) < counts
    return coords.to(device), feats.to(device), mask.to(device)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_ms(fn, device: torch.device, warmup: int, repeats: int) -> float:
    for _ in range(warmup):
        fn()
    sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync(device)
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def run(model, pool, inputs, backward: bool) -> None:
    """One map-token computation; with ``backward``, a training step's forward and backward."""
    if not backward:
        with torch.no_grad():
            pool(*model(*inputs)[1:])
        return
    model.zero_grad(set_to_none=True)
    pool.zero_grad(set_to_none=True)
    pool(*model(*inputs)[1:]).sum().backward()


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    warmup, repeats = (1, 2) if args.quick else (args.warmup, args.repeats)
    torch.manual_seed(args.seed)
    k = args.feature_dim
    models = {
        "PointNet": PointNetAggregator(k, args.pointnet_dim, (args.pointnet_dim,), device=device),
        "PointTransformer": PointTransformerAggregator(
            k,
            dims=args.pt_dims,
            num_samples=args.pt_samples,
            num_neighbors=args.neighbors,
            chunk_elements=args.chunk_elements,
            device=device,
        ),
    }
    pools = {name: AttentionPool(m.get_out_dim(), 4, device=device) for name, m in models.items()}
    print(
        f"device={device} threads={torch.get_num_threads()} batch={args.batch} k={k} "
        f"valid~{args.valid_fraction:.2f} PT dims={args.pt_dims} samples={args.pt_samples} "
        f"neighbours={args.neighbors} warmup={warmup} repeats={repeats} (median ms)"
    )
    print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    header = f"{'M':>7} | {'model':<16} | {'forward ms':>11} | {'fwd+bwd ms':>11} | {'params':>8}"
    if device.type == "cuda":
        header += f" | {'peak MiB':>9}"
    print(header)
    print("-" * len(header))
    for m in args.vertices:
        coords, feats, mask = make_inputs(args.batch, m, k, args.valid_fraction, device, args.seed)
        results = {}
        for name, model in models.items():
            pool = pools[name]

            forward = functools.partial(run, model, pool, (coords, feats, mask), False)
            forward_backward = functools.partial(run, model, pool, (coords, feats, mask), True)
            if device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(device)
            fwd = time_ms(forward, device, warmup, repeats)
            fb = time_ms(forward_backward, device, warmup, repeats)
            results[name] = (fwd, fb)
            params = sum(p.numel() for p in model.parameters()) + sum(
                p.numel() for p in pool.parameters()
            )
            row = f"{m:>7} | {name:<16} | {fwd:>11.1f} | {fb:>11.1f} | {params:>8,}"
            if device.type == "cuda":
                row += f" | {torch.cuda.max_memory_allocated(device) / 2**20:>9.0f}"
            print(row, flush=True)
        (pn_f, pn_b), (pt_f, pt_b) = results["PointNet"], results["PointTransformer"]
        print(f"{m:>7} | {'PT / PointNet':<16} | {pt_f / pn_f:>10.1f}x | {pt_b / pn_b:>10.1f}x |")
    print(f"load average at end: {os.getloadavg()[0]:.1f} (other jobs inflate CPU timings)")


if __name__ == "__main__":
    main()
