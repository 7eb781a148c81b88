"""Success rates of the demonstration experts, measured over seeded episodes.

    python benchmarks/experts.py                       # both tasks, 50 episodes each, training scenes
    python benchmarks/experts.py --task spp --episodes 20 --split ood

For each episode the expert resets the env with ``seed = i`` (``SequentialPickPlace-v1`` then draws the
scene arrangement and object order from that seed; for ``OutOfViewPick-v1`` the start pose is
``start_index = i % 8``, so every start pose of the layout is covered). An episode counts as a success
when the env reports ``success`` at the expert's last step and the expert stayed within the task's
``max_episode_steps``. Observations are off (``obs_mode="none"``), ``control_mode="pd_joint_pos"``,
CPU simulation, one env.
"""

from __future__ import annotations

import argparse
import collections
import statistics
import time

import gymnasium as gym

import sbp_rl.envs.tasks  # noqa: F401  (registers the tasks)
from sbp_rl.envs.experts import solve_out_of_view_pick, solve_sequential_pick_place
from sbp_rl.envs.tasks.scene_splits import NUM_START_POSES

TASKS = {
    "spp": ("SequentialPickPlace-v1", solve_sequential_pick_place),
    "oovp": ("OutOfViewPick-v1", solve_out_of_view_pick),
}


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", choices=[*TASKS, "all"], default="all", help="which expert")
    p.add_argument("--episodes", type=int, default=50, help="episodes (seeds 0..N-1) per task")
    p.add_argument(
        "--split", default="train", help="scene split: train or ood (oovp also: pretrain)"
    )
    p.add_argument("--verbose", action="store_true", help="print every episode")
    return p.parse_args()


def run(task: str, episodes: int, split: str, verbose: bool) -> dict:
    env_id, solve = TASKS[task]
    env = gym.make(
        env_id, obs_mode="none", control_mode="pd_joint_pos", sim_backend="cpu", split=split
    )
    results, times = [], []
    try:
        for seed in range(episodes):
            options = {"start_index": seed % NUM_START_POSES} if task == "oovp" else None
            t0 = time.perf_counter()
            result = solve(env, seed=seed, options=options)
            times.append(time.perf_counter() - t0)
            results.append(result)
            if verbose:
                scene = int(result.info["scene_id"][0]) if "scene_id" in result.info else -1
                print(
                    f"  {env_id} seed {seed:3d} scene {scene:3d}: {result.success} {result.steps} steps {result.failure or ''}"
                )
    finally:
        env.close()
    steps = [r.steps for r in results]
    return {
        "env_id": env_id,
        "split": split,
        "episodes": episodes,
        "successes": sum(r.success for r in results),
        "mean_steps": statistics.mean(steps),
        "max_steps": max(steps),
        "s_per_episode": statistics.mean(times),
        "failures": collections.Counter(r.failure for r in results if not r.success),
    }


def main() -> None:
    args = parse_args()
    tasks = list(TASKS) if args.task == "all" else [args.task]
    rows = [run(t, args.episodes, args.split, args.verbose) for t in tasks]
    print(
        f"{'env':24s} {'split':6s} {'success':>12s} {'rate':>6s} {'steps (mean/max)':>17s} {'s/episode':>9s}"
    )
    for r in rows:
        rate = r["successes"] / r["episodes"]
        print(
            f"{r['env_id']:24s} {r['split']:6s} {r['successes']:>5d} / {r['episodes']:<4d} {rate:6.0%} "
            f"{r['mean_steps']:10.1f} / {r['max_steps']:<5d} {r['s_per_episode']:9.2f}"
        )
        for failure, n in r["failures"].items():
            print(f"    failure x{n}: {failure}")


if __name__ == "__main__":
    main()
