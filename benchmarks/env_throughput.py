"""Frames/s of the raw ManiSkill loop, ManiSkillEnv and TorchRL collectors, measured in one run.

    python benchmarks/env_throughput.py [--env-id PickCube-v1] [--frames 1000] [--modes state rgbd]

Goal: ManiSkillEnv costs at most 10 % over the raw loop. Both loops draw their random actions with
the same tensor expression (a policy's cost is not the wrapper's); each row's ratio is against the
raw loop of the same mode, measured in the same run (raw and wrapper alternate in rounds on one
env; their ratio is the median over rounds). The collectors sample with the action spec.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import torch
from torchrl.collectors import Collector, MultiSyncCollector

from sbp_rl.envs import ManiSkillEnv


def _action_sampler(raw: gym.Env, num_envs: int):
    """Uniform random actions in the task's box: the one "policy" of both loops, so that its cost is
    not counted as the wrapper's."""
    space = raw.unwrapped.single_action_space
    device = raw.unwrapped.device
    low = torch.as_tensor(space.low, device=device)
    high = torch.as_tensor(space.high, device=device)
    shape = (num_envs, *space.shape)
    return lambda: torch.rand(shape, device=device) * (high - low) + low


def _raw_steps(raw: gym.Env, steps: int, num_envs: int) -> float:
    sample = _action_sampler(raw, num_envs)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = raw.step(sample())
        done = terminated | truncated
        if done.any():
            raw.reset(options={"env_idx": done.nonzero().flatten()} if num_envs > 1 else None)
    return time.perf_counter() - start


def _wrapper_steps(env: ManiSkillEnv, td, steps: int):
    sample = _action_sampler(env._env, env.num_envs)
    shape = env.full_action_spec["action"].shape
    start = time.perf_counter()
    for _ in range(steps):
        td.set("action", sample().view(shape))
        _, td = env.step_and_maybe_reset(td)
    return time.perf_counter() - start, td


def raw_and_wrapper(make, frames: int, rounds: int = 5) -> tuple[float, float, float]:
    """Frames/s of the raw ManiSkill env and of ManiSkillEnv around that same env, in alternating rounds.

    Alternating rounds on one env instance cancels most of the drift of a shared machine; the ratio is
    the median of the per-round ratios.
    """
    env = make()
    env.set_seed(0)
    td = env.reset()
    n = max(1, env.batch_size.numel())
    steps = max(1, frames // (n * rounds))
    _wrapper_steps(env, td, 5)
    raw_t, wrap_t, ratios = 0.0, 0.0, []
    for _ in range(rounds):
        r = _raw_steps(env._env, steps, n)
        env.set_seed(0)
        td = env.reset()
        w, td = _wrapper_steps(env, td, steps)
        raw_t, wrap_t = raw_t + r, wrap_t + w
        ratios.append(r / w)
    env.close()
    total = steps * n * rounds
    return total / raw_t, total / wrap_t, sorted(ratios)[len(ratios) // 2]


def collector_rate(collector, frames_per_batch: int) -> float:
    it = iter(collector)
    next(it)  # warm-up batch (process start, first render)
    start = time.perf_counter()
    count = 0
    for batch in it:
        count += batch.numel()
    elapsed = time.perf_counter() - start
    collector.shutdown()
    return count / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env-id", default="PickCube-v1")
    parser.add_argument(
        "--frames", type=int, default=1000, help="frames per measurement (state mode)"
    )
    parser.add_argument("--modes", nargs="+", default=["state", "rgbd"])
    parser.add_argument("--num-envs", type=int, default=1, help=">1 uses GPU simulation")
    args = parser.parse_args()
    torch.set_num_threads(1)
    backend = "gpu" if args.num_envs > 1 else "cpu"
    rows = []
    for mode in args.modes:
        frames = args.frames if mode == "state" else max(50, args.frames // 10)

        def make(mode=mode):
            return ManiSkillEnv(
                args.env_id, num_envs=args.num_envs, obs_mode=mode, sim_backend=backend
            )

        raw, wrapped, ratio = raw_and_wrapper(make, frames)
        rows.append((mode, "raw ManiSkill loop (same env)", raw, 1.0))
        rows.append((mode, "ManiSkillEnv.step_and_maybe_reset", wrapped, ratio))
        fpb = max(frames // 4, args.num_envs)
        single = collector_rate(
            Collector(make, None, frames_per_batch=fpb, total_frames=fpb * 5), fpb
        )
        rows.append((mode, "Collector (1 env)", single, single / raw))
        if args.num_envs == 1:
            multi = collector_rate(
                MultiSyncCollector([make] * 2, None, frames_per_batch=fpb, total_frames=fpb * 5),
                fpb,
            )
            rows.append((mode, "MultiSyncCollector (2 workers)", multi, multi / raw))
    print(f"\n{args.env_id}, num_envs={args.num_envs}, sim_backend={backend}, torch threads=1")
    print("| obs_mode | loop | frames/s | ratio to raw |\n|---|---|---|---|")
    for mode, name, rate, ratio in rows:
        print(f"| {mode} | {name} | {rate:.1f} | {ratio:.2f} |")
    overhead = [1 - r for m, n, _, r in rows if n.startswith("ManiSkillEnv")]
    print(
        f"\nwrapper overhead over the raw loop: {', '.join(f'{o:+.1%}' for o in overhead)} (goal: at most 10 %)"
    )


if __name__ == "__main__":
    main()
