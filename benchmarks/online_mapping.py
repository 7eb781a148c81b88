"""Env frames/s with no map, an offline map and an online map (T = 5, K = 20), for ManiSkillEnv.

    python benchmarks/online_mapping.py [--env-id PickCube-v1] [--frames 600] [--windows 3] [--breakdown]

In ``obs_mode="state"`` the online map renders the cameras on demand (one capture per T steps);
in ``"rgb+depth+segmentation"`` the env renders every step. Ratios are against the state-mode env
with no map, measured in the same run. Goal on 2 CPU cores: online mapping with on-demand
rendering at 80 frames/s or more on PickCube-sized scenes (rendering every step gives about 22).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torchrl.envs import TransformedEnv

from sbp_rl.envs import ManiSkillEnv
from sbp_rl.modules.decoder import LatentDecoder
from sbp_rl.modules.hash_grid import GridConfig
from sbp_rl.modules.patch_encoders import OracleSemanticEncoder
from sbp_rl.transforms import LatentMapTransform

TABLE = GridConfig((-1.0, -1.0, 0.0), (1.0, 1.0, 1.0), (0.24, 0.12), 32, False, None)


def rate(env, frames: int, windows: int = 1) -> float:
    """Frames/s: the median over ``windows`` consecutive windows of ``frames // windows`` frames
    (a multiple of T = 5, so that each holds the same updates)."""
    env.set_seed(0)
    td = env.reset()
    spec = env.full_action_spec
    for _ in range(6):  # warm-up: first render, first update
        td.update(spec.rand())
        _, td = env.step_and_maybe_reset(td)
    per_window = max(5, frames // windows // 5 * 5)
    rates = []
    for _ in range(windows):
        start = time.perf_counter()
        for _ in range(per_window):
            td.update(spec.rand())
            _, td = env.step_and_maybe_reset(td)
        rates.append(per_window / (time.perf_counter() - start))
    return statistics.median(rates)


def build(
    env_id: str, obs_mode: str, size: int, mapping: str | None, patch: int, hidden: int = 240
) -> TransformedEnv | ManiSkillEnv:
    base = ManiSkillEnv(
        env_id, obs_mode=obs_mode, sim_backend="cpu", sensor_configs={"width": size, "height": size}
    )
    if mapping is None:
        return base
    encoder = OracleSemanticEncoder.from_segmentation_id_map(
        base.unwrapped.segmentation_id_map, patch_size=patch
    )
    decoder = LatentDecoder(
        TABLE.features_per_level * len(TABLE.resolutions), encoder.embed_dim, hidden_dim=hidden
    )
    transform = LatentMapTransform(
        TABLE,
        decoder,
        encoder if mapping == "online" else None,
        cameras=base.camera_names,
        mode=mapping,
    )
    return TransformedEnv(base, transform)


PHASES = ("render", "dataset", "fit", "readout")


def breakdown(env: TransformedEnv, frames: int) -> dict[str, float]:
    """Median ms per update of each phase of the transform's update (its profiler ranges)."""
    from torch.profiler import profile

    with profile() as prof:
        rate(env, frames)
    times: dict[str, list[float]] = {phase: [] for phase in PHASES}
    for event in prof.events():
        phase = event.name.removeprefix("LatentMapTransform.")
        if phase in times:
            times[phase].append(event.cpu_time_total / 1e3)
    return {phase: torch.tensor(t).median().item() for phase, t in times.items() if t}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env-id", default="PickCube-v1")
    parser.add_argument("--frames", type=int, default=600, help="frames per state-mode measurement")
    parser.add_argument("--size", type=int, default=128, help="camera width and height")
    parser.add_argument(
        "--patch", type=int, default=16, help="oracle encoder patch size (pixels; 16: 8x8 patches)"
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (1, as in TorchRL's ParallelEnv workers; 2 is slower on 2 cores)",
    )
    parser.add_argument(
        "--decoder-hidden",
        type=int,
        default=240,
        help="decoder width (its K-step cost grows with it)",
    )
    parser.add_argument(
        "--windows",
        type=int,
        default=3,
        help="report the median over this many windows of each measurement (a VM's CPU share "
        "moves; one slow stretch then does not set the figure)",
    )
    parser.add_argument(
        "--breakdown", action="store_true", help="also time each phase of an online update"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    configs = [
        ("state", None),
        ("state", "offline"),
        ("state", "online"),
        ("rgb+depth+segmentation", None),
        ("rgb+depth+segmentation", "online"),
    ]
    for obs_mode, mapping in configs:
        env = build(args.env_id, obs_mode, args.size, mapping, args.patch, args.decoder_hidden)
        frames = args.frames if obs_mode == "state" else max(30, args.frames // 5)
        rows.append((obs_mode, mapping or "no map", rate(env, frames, args.windows)))
        env.close()
    reference = rows[0][2]
    print(
        f"\n{args.env_id}, {args.size}x{args.size} camera, patch {args.patch}, T=5, K=20, "
        f"decoder width {args.decoder_hidden}, torch threads={args.threads}"
    )
    print("| obs_mode | map | frames/s | ratio to state, no map |\n|---|---|---|---|")
    for obs_mode, mapping, fps in rows:
        print(f"| {obs_mode} | {mapping} | {fps:.1f} | {fps / reference:.3f} |")
    online = next(fps for m, mp, fps in rows if m == "state" and mp == "online")
    print(f"\nonline mapping with on-demand rendering: {online:.1f} frames/s (goal: >= 80)")
    if args.breakdown:
        env = build(args.env_id, "state", args.size, "online", args.patch, args.decoder_hidden)
        phases = breakdown(env, args.frames)
        env.close()
        print(
            "\nper update (median ms, under the profiler): "
            + ", ".join(f"{phase} {ms:.1f}" for phase, ms in phases.items())
        )


if __name__ == "__main__":
    main()
