"""BC training steps per second: every method under each ACT preset, as ratios to Image-BC.

Builds each method's policy with the BC recipe's factory (``sbp_rl.train.bc_policy.make_bc_policy``), on
minibatches made from a real observation of the task's env (its camera frames jittered per
sample, every training scene's synthetic map in the Map-BC bank), and times full optimisation
steps (forward, ACT loss, backward, gradient clip, AdamW) at the recipe's batch size. Image-BC of
the same preset is the reference of each ratio, measured in the same run.

    python benchmarks/bc_throughput.py                       # both presets, every method
    python benchmarks/bc_throughput.py --presets cpu --steps 30
    python benchmarks/bc_throughput.py --presets cpu --setting study  # the BC study's maps and token
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

from sbp_rl.train.schemas import register_schemas

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("image_bc", "map_bc", "point_cloud", "uplifted", "proprio_bc")
PRESETS = {"paper": [], "cpu": ["preset=cpu"]}


STUDY = [
    "mapping.grid.bounds_min=[-0.4,-0.4,-0.02]",
    "mapping.grid.bounds_max=[0.3,0.4,0.18]",
    "mapping.grid.resolutions=[0.2,0.1]",
    "mapping.grid.features_per_level=8",
    "mapping.decoder.hidden_dim=32",
    "mapping.decoder.num_layers=2",
    "model.state_keys=[agent/qpos,agent/qvel,extra/tcp_pose]",
    "model.map_token.centroids=2",
    "model.map_token.centroid_scale=100.0",
    "model.map_token.learn_queries=false",
    "model.map_token.centroid_lattice={spacing:0.02,heights:[0.06]}",
    "model.map_token.centroid_origin=extra/tcp_pose",
    "model.map_token.centroid_first=extra/task_id",
    "model.map_token.normalize=true",
]
"""``--setting study``: the BC study's maps (tabletop grid, 32-wide decoder) and map token
(recipes/bc_study/config.yaml) instead of the recipe's defaults."""


def config(method: str, preset: str, extra: Sequence[str] = ()):
    overrides = [f"model.method={method}", "mapping.map_dir=/unused", *PRESETS[preset], *extra]
    with initialize_config_dir(str(ROOT / "recipes/bc"), version_base="1.3"):
        return compose("config", overrides=overrides)


def observation(cfg) -> TensorDict:
    """One reset observation of the recipe's eval env (every key any method reads)."""
    from sbp_rl.envs.config import make_env

    env = make_env(cfg.env, cfg.env.split)
    try:
        env.set_seed(0)
        return env.reset()
    finally:
        env.close()


def minibatch(obs: TensorDict, cfg, camera: str, generator: torch.Generator) -> TensorDict:
    b, h = cfg.data.batch_size, cfg.model.act.chunk_size
    td = obs.expand(b).clone()
    rgb = td["sensor_data", camera, "rgb"]
    noise = torch.randint(-8, 9, rgb.shape, generator=generator, dtype=torch.int16)
    td["sensor_data", camera, "rgb"] = (rgb.short() + noise).clamp(0, 255).to(torch.uint8)
    td["extra", "scene_id"] = torch.randint(0, 100, (b,), generator=generator)
    td["extra", "task_id"] = torch.randint(0, 2, td["extra", "task_id"].shape, generator=generator)
    td["action_chunk"] = torch.randn(b, h, 8, generator=generator)
    td["action_is_pad"] = torch.zeros(b, h, dtype=torch.bool)
    return td


def fill_bank(parts, cfg) -> None:
    """Every training scene's map in the bank: observed vertices over the table, random rows."""
    from sbp_rl.mapping.config import grid_config
    from sbp_rl.modules import HashGridMap

    grid_cfg = grid_config(cfg.mapping)
    grid = HashGridMap.from_config(grid_cfg, num_maps=1, init_scale=0.5)
    generator = torch.Generator().manual_seed(0)
    lo, hi = torch.tensor(grid_cfg.bounds_min), torch.tensor(grid_cfg.bounds_max)
    maps = {}
    for scene in range(100):
        grid.reset_maps([0])
        points = lo + torch.rand(300, 3, generator=generator) * (hi - lo) * torch.tensor(
            [1, 1, 0.3]
        )
        grid.mark_observed(points)
        maps[scene] = grid.export_sparse(0)
    parts["map_token"].load(maps, grid_cfg)


def steps_per_second(cfg, obs, steps: int, warmup: int) -> float:
    from sbp_rl.objectives import ACTLoss
    from sbp_rl.train.bc_data import state_keys
    from sbp_rl.train.bc_policy import make_bc_policy
    from sbp_rl.train.models import trainable

    camera = "hand_camera"
    dims = {"action": 8, "proprio": sum(int(obs[k].shape[-1]) for k in state_keys(cfg))}
    torch.manual_seed(0)
    parts, policy = make_bc_policy(cfg, dims, camera, torch.device("cpu"))
    if "map_token" in parts:
        from sbp_rl.train.models import init_map_queries

        fill_bank(parts, cfg)
        init_map_queries(cfg, parts)
    loss_module = ACTLoss(policy, decay=cfg.loss.decay, beta=cfg.loss.beta)
    params = trainable(parts)
    optim = torch.optim.AdamW(params, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    generator = torch.Generator().manual_seed(0)
    batches = [minibatch(obs, cfg, camera, generator) for _ in range(4)]
    start = None
    for step in range(warmup + steps):
        if step == warmup:
            start = time.perf_counter()
        loss = loss_module(batches[step % len(batches)])["loss_act"]
        optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.optim.max_grad_norm)
        optim.step()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", nargs="+", default=list(PRESETS), choices=list(PRESETS))
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--steps", type=int, default=20, help="timed steps per row")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the recipe's 1)")
    parser.add_argument(
        "--setting",
        choices=("recipe", "study"),
        default="recipe",
        help="recipe: recipes/bc's maps and token; study: the BC study's (docs/results/bc)",
    )
    args = parser.parse_args()
    extra = STUDY if args.setting == "study" else []
    torch.set_num_threads(args.threads)
    register_schemas()  # the recipe's config.yaml starts from its schema
    obs = observation(config("image_bc", "paper"))
    print(
        f"batch 64, {args.threads} torch thread(s), {args.steps} timed steps per row, "
        f"{args.setting} setting"
    )
    print("| preset | method | steps/s | ratio to Image-BC |\n|---|---|---|---|")
    for preset in args.presets:
        reference = None
        for method in ("image_bc", *[m for m in args.methods if m != "image_bc"]):
            cfg = config(method, preset, extra)
            rate = steps_per_second(cfg, obs, args.steps, args.warmup)
            reference = reference or rate
            if method in args.methods:
                print(f"| {preset} | {method} | {rate:.1f} | {rate / reference:.2f} |", flush=True)


if __name__ == "__main__":
    main()
