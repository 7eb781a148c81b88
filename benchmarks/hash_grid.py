"""Throughput of HashGridMap against a straightforward reference, measured in the same run.

Prints points/s for the query forward, forward+backward, and the whole map-update step (query,
frozen LatentDecoder(d -> 240 -> 768, 3 layers), cosine loss, optimiser step on the grid) at table
scale (0.24/0.12 m, c = 32, 2 x 2 x 1 m) and room scale (0.4/0.2 m, c = 64, 7.2 x 12.8 x 3.1 m),
dense and hashed (2**21 rows per level), for several batch sizes, with ratios to the reference:
per-point (N, 8, 3) int64 corner indices, a gather of (N, 8, c) features, weights, dense autograd
gradients and torch.optim.Adam over the whole table. It also measures memory bandwidth and prints
the fraction of the bandwidth ceiling that the forward reaches.

Timings are medians (and minima) of several repeats after warm-up; ``other`` is how many cores
other processes kept busy meanwhile (timings with other > 0.2 are upper bounds).

    python benchmarks/hash_grid.py            # full run (a few minutes on 2 cores)
    python benchmarks/hash_grid.py --quick    # N = 256 and 4096, fewer repeats
    python benchmarks/hash_grid.py --threads 1 --cpu-time   # on a busy shared machine
"""

from __future__ import annotations

import argparse
import gc
import itertools
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from sbp_rl.modules.latent_map.decoder import LatentDecoder, cosine_loss
from sbp_rl.modules.latent_map.grid_config import HASH_PRIMES
from sbp_rl.modules.latent_map.hash_grid import HashGridMap
from sbp_rl.modules.latent_map.row_adam import RowSparseAdam

TABLE_SIZE = 2**21


@dataclass(frozen=True)
class Config:
    name: str
    bounds_min: tuple[float, float, float]
    bounds_max: tuple[float, float, float]
    resolutions: tuple[float, float]
    c: int
    hashed: bool


CONFIGS = [
    Config("table d32 dense", (-1, -1, 0), (1, 1, 1), (0.24, 0.12), 32, False),
    Config("table d32 hash", (-1, -1, 0), (1, 1, 1), (0.24, 0.12), 32, True),
    Config("room d64 dense", (-2.6, -8.1, 0), (4.6, 4.7, 3.1), (0.4, 0.2), 64, False),
    Config("room d64 hash", (-2.6, -8.1, 0), (4.6, 4.7, 3.1), (0.4, 0.2), 64, True),
]


# ---------------------------------------------------------------------- measurement
def _busy_jiffies() -> int:
    with open("/proc/stat") as f:
        fields = [int(x) for x in f.readline().split()[1:]]
    return sum(fields) - fields[3] - fields[4]  # all but idle and iowait


def _own_seconds() -> float:
    t = os.times()
    return t.user + t.system


def timeit(
    fn: Callable[[], object], reps: int, warmup: int, budget_s: float = 20.0, retries: int = 2
):
    """(median ms, min ms, other cores busy) of ``fn`` over ``reps`` runs after ``warmup``.

    A measurement during which other processes kept more than 0.2 of a core busy is repeated
    (up to ``retries`` times) and the least contended one is kept.
    """
    best = None
    for _ in range(retries + 1):
        result = _measure(fn, reps, warmup, budget_s)
        if best is None or result[2] < best[2]:
            best = result
        if best[2] <= 0.2:
            break
        warmup = 1
    return best


CLOCK = time.perf_counter  # --cpu-time switches to time.process_time


def _measure(fn: Callable[[], object], reps: int, warmup: int, budget_s: float):
    for _ in range(warmup):
        fn()
    hz = os.sysconf("SC_CLK_TCK")
    times = []
    busy0, own0, wall0 = _busy_jiffies(), _own_seconds(), time.perf_counter()
    for i in range(reps):
        t = CLOCK()
        fn()
        times.append(CLOCK() - t)
        if i >= 2 and time.perf_counter() - wall0 > budget_s:
            break
    wall = time.perf_counter() - wall0
    other = max(0.0, ((_busy_jiffies() - busy0) / hz - (_own_seconds() - own0)) / wall)
    return statistics.median(times) * 1e3, min(times) * 1e3, other


def bandwidth(mb: int = 512) -> dict[str, float]:
    """GB/s of a big copy (read + write), sum (read) and fill (write), min time of 5."""
    n = mb * 2**20 // 4
    src, dst = torch.ones(n), torch.empty(n)
    out = {}
    for name, fn, nbytes in (
        ("copy", lambda: dst.copy_(src), 2 * 4 * n),
        ("sum", lambda: src.sum(), 4 * n),
        ("fill", lambda: dst.fill_(1.0), 4 * n),
    ):
        _, best, _ = timeit(fn, reps=5, warmup=1)
        out[name] = nbytes / (best * 1e-3) / 1e9
    return out


# ---------------------------------------------------------------------- reference
class ReferenceGrid(nn.Module):
    """The straightforward formulation: (N, 8, 3) int64 corners, (N, 8, c) gather, dense grads."""

    def __init__(self, grid: HashGridMap) -> None:
        super().__init__()
        self.grid_cfg = grid
        self.tables = nn.ParameterList(
            [
                nn.Parameter(grid.level_table(lvl)[0].detach().clone())
                for lvl in range(grid.num_levels)
            ]
        )
        corners = torch.tensor(list(itertools.product((0, 1), repeat=3)))
        self.register_buffer("corners", corners)
        self.register_buffer("lo", torch.tensor(grid.bounds_min))
        self.register_buffer("hi", torch.tensor(grid.bounds_max))

    def forward(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        g = self.grid_cfg
        valid = torch.isfinite(p).all(-1) & (p >= self.lo).all(-1) & (p <= self.hi).all(-1)
        p = torch.where(valid[:, None], p, self.lo)
        outs = []
        for lvl, table in enumerate(self.tables):
            u = (p - self.lo) / g.resolutions[lvl]
            base = torch.minimum(u.floor(), torch.tensor(g.cells[lvl]) - 1.0)
            frac = u - base
            corners = base.long()[:, None, :] + self.corners  # (N, 8, 3) int64
            if g.hashed:
                ids = (
                    corners[..., 0] * HASH_PRIMES[0]
                    ^ corners[..., 1] * HASH_PRIMES[1]
                    ^ corners[..., 2] * HASH_PRIMES[2]
                ) % g.table_size
            else:
                _, ny, nz = g.lattice_shapes[lvl]
                ids = (corners[..., 0] * ny + corners[..., 1]) * nz + corners[..., 2]
            w = torch.where(self.corners.bool(), frac[:, None, :], 1 - frac[:, None, :]).prod(-1)
            outs.append((table[ids] * w[..., None]).sum(1))
        return torch.cat(outs, -1) * valid[:, None], valid


# ---------------------------------------------------------------------- the benchmark
def forward_fn(module: nn.Module, p: torch.Tensor) -> Callable[[], object]:
    def fwd():
        with torch.no_grad():
            return module(p)

    return fwd


def forward_backward_fn(module: nn.Module, p: torch.Tensor, g: torch.Tensor) -> Callable[[], None]:
    def fb():
        for t in module.parameters():
            t.grad = None
        (module(p)[0] * g).sum().backward()

    return fb


def run_config(cfg: Config, sizes, reps, warmup, decoder_cache) -> list[dict]:
    torch.manual_seed(0)
    grid = HashGridMap(
        cfg.bounds_min,
        cfg.bounds_max,
        cfg.resolutions,
        cfg.c,
        hashed=cfg.hashed,
        table_size=TABLE_SIZE,
    )
    with torch.no_grad():
        grid.table.uniform_(-1e-2, 1e-2)  # non-zero rows, so that the check below means something
    ref = ReferenceGrid(grid)
    d = grid.get_out_dim()
    if d not in decoder_cache:
        decoder_cache[d] = LatentDecoder(d, 768).requires_grad_(False)
    decoder = decoder_cache[d]
    lo, hi = torch.tensor(cfg.bounds_min), torch.tensor(cfg.bounds_max)
    points = {n: torch.rand(n, 3) * (hi - lo) + lo for n in sizes}
    targets = {n: torch.nn.functional.normalize(torch.randn(n, 768), dim=-1) for n in sizes}
    upstream = {n: torch.randn(n, d) for n in sizes}

    with torch.no_grad():
        check = points[sizes[-1]][:4096]
        diff = (grid(check)[0] - ref(check)[0]).abs().max().item()
    rows = {n: {"cfg": cfg.name, "N": n, "check": diff} for n in sizes}

    # Forward (no grad) and forward + backward, ours and reference side by side.
    for n in sizes:
        for key, module in (("", grid), ("_ref", ref)):
            rows[n]["fwd" + key] = timeit(forward_fn(module, points[n]), reps, warmup)
        for key, module in (("", grid), ("_ref", ref)):
            rows[n]["fb" + key] = timeit(
                forward_backward_fn(module, points[n], upstream[n]), reps, warmup
            )
    grid.table.grad = None
    for t in ref.tables:
        t.grad = None
    gc.collect()

    def update_fn(module, opt, n):
        p, y = points[n], targets[n]

        def step():
            feats, valid = module(p)
            loss = cosine_loss(decoder(feats), y, valid)
            opt.zero_grad()
            loss.backward()
            opt.step()

        return step

    # Update steps: ours (row-sparse grads + RowSparseAdam), then the reference (torch Adam).
    opt = RowSparseAdam(grid.parameters(), lr=1e-3)
    for n in sizes:
        rows[n]["step"] = timeit(update_fn(grid, opt, n), reps, warmup)
    del opt
    gc.collect()
    if not cfg.hashed:  # dense grids: the dense-gradient path with torch Adam, for comparison
        dense = HashGridMap(
            cfg.bounds_min, cfg.bounds_max, cfg.resolutions, cfg.c, sparse_grad=False
        )
        opt = torch.optim.Adam(dense.parameters(), lr=1e-3)
        for n in sizes:
            rows[n]["step_dense"] = timeit(update_fn(dense, opt, n), reps, warmup)
        del opt, dense
    del grid
    gc.collect()
    opt = torch.optim.Adam(ref.parameters(), lr=1e-3)
    for n in sizes:
        rows[n]["step_ref"] = timeit(
            update_fn(ref, opt, n), max(3, reps // 2), 1, budget_s=10, retries=1
        )
    del opt, ref
    gc.collect()
    return [rows[n] for n in sizes]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="N = 256, 4096; fewer repeats")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--only", default="", help="run configs whose name contains this")
    parser.add_argument(
        "--cpu-time",
        action="store_true",
        help="time with this process's CPU time instead of wall time: on a shared machine, "
        "with --threads 1, it approximates the uncontended wall time",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    global CLOCK
    if args.cpu_time:
        CLOCK = time.process_time
    sizes = (256, 4096) if args.quick else (256, 4096, 65536)
    reps, warmup = (3, 1) if args.quick else (7, 2)

    bw = bandwidth()
    clock = "process CPU time" if args.cpu_time else "wall time"
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cpus, "
        f"timed with {clock}"
    )
    print(
        "memory bandwidth: copy {copy:.1f} GB/s (read+write), sum {sum:.1f} GB/s (read), "
        "fill {fill:.1f} GB/s (write)".format(**bw)
    )
    print(
        "forward ceiling: read 12 B of xyz + write L*c*4 B of features per point (gathers from "
        "cache); 'bw%' is the forward's share of it\n"
    )
    header = (
        f"{'config':<16} {'N':>6} | {'fwd Mpt/s':>9} {'ref':>6} {'x':>5} {'bw%':>5} | "
        f"{'f+b Mpt/s':>9} {'ref':>6} {'x':>5} | {'step ms':>8} {'min':>7} {'ref ms':>8} {'x':>6}"
        f" | {'dense-grad step ms':>18} | {'other':>5} {'|diff|':>7}"
    )
    print(header)
    print("-" * len(header))
    results = []
    decoders: dict[int, LatentDecoder] = {}
    for cfg in CONFIGS:
        if args.only not in cfg.name:
            continue
        for r in run_config(cfg, sizes, reps, warmup, decoders):
            n = r["N"]
            out_bytes = 12 + 2 * cfg.c * 4
            ceiling = 1.0 / (12 / (bw["sum"] * 1e9) + (out_bytes - 12) / (bw["fill"] * 1e9))
            mpts = {k: n / (r[k][0] * 1e-3) / 1e6 for k in ("fwd", "fwd_ref", "fb", "fb_ref")}
            other = max(v[2] for k, v in r.items() if isinstance(v, tuple))
            dense_step = f"{r['step_dense'][0]:8.2f}" if "step_dense" in r else "-"
            print(
                f"{r['cfg']:<16} {n:>6} | {mpts['fwd']:9.2f} {mpts['fwd_ref']:6.2f} "
                f"{r['fwd_ref'][0] / r['fwd'][0]:5.1f} {100 * mpts['fwd'] * 1e6 / ceiling:5.1f} | "
                f"{mpts['fb']:9.2f} {mpts['fb_ref']:6.2f} {r['fb_ref'][0] / r['fb'][0]:5.1f} | "
                f"{r['step'][0]:8.2f} {r['step'][1]:7.2f} {r['step_ref'][0]:8.1f} "
                f"{r['step_ref'][0] / r['step'][0]:6.1f} | {dense_step:>18} | {other:5.2f} "
                f"{r['check']:7.1e}",
                flush=True,
            )
            results.append(r)

    print("\ngoals (median ratios against the reference, this run):")
    big = max(sizes)
    for what, key, cond, goal in (
        ("forward", "fwd", lambda r: r["N"] == big, 6.0),
        ("forward+backward", "fb", lambda r: r["N"] == big, 3.0),
        ("hashed update step", "step", lambda r: r["N"] == 256 and "hash" in r["cfg"], 30.0),
    ):
        for r in filter(cond, results):
            ratio = r[f"{key}_ref"][0] / r[key][0]
            verdict = "met" if ratio >= goal else "MISSED"
            print(
                f"  {what:<19} {r['cfg']:<16} N={r['N']:<6} {ratio:6.1f}x (goal {goal:.0f}x) {verdict}"
            )


if __name__ == "__main__":
    main()
