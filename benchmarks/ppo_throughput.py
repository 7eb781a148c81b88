"""PPO frames per second: stage 1 (no map), stage 2 with offline maps, stage 2 with online maps.

Runs ``recipes/ppo`` three times in one invocation on ``TabletopReach-v1`` (2 collector workers,
the RL study's network and map token) with prior maps written for every scene, and prints each
run's collection and overall frames/s as ratios to stage 1's, measured in the same run.
Collection is where the map costs: offline maps are encoded once per scene and weight update
(the policy's bank), online maps are refitted every ``T`` steps from rendered frames. Training
adds the map token's forward and backward on each minibatch's distinct scenes.

    python benchmarks/ppo_throughput.py                 # about 20 minutes on 2 CPU cores (the online
                                                        # run trains at about 10 frames/s)
    python benchmarks/ppo_throughput.py --frames 20000
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
COMMON = [
    "env.env_id=TabletopReach-v1",
    "env.obs_mode=state_dict",
    "env.control_mode=pd_ee_target_delta_pos",
    "env.split=train",
    "model.state_keys=[agent/qpos,agent/qvel,extra/tcp_pose]",
    "model.task_embedding.dim=16",
    "model.normalize_state=true",
    "loss.ppo_epochs=10",
    "loss.mini_batch_size=250",
    "collector.backend=multi",
    "collector.num_workers=2",
    "collector.frames_per_batch=2000",
    "eval.at_end=false",
    "logger.progress_bar=false",
    "mapping.grid.bounds_min=[-0.4,-0.4,-0.02]",
    "mapping.grid.bounds_max=[0.3,0.4,0.18]",
    "mapping.grid.resolutions=[0.2,0.1]",
    "mapping.grid.features_per_level=8",
    "mapping.decoder.hidden_dim=32",
    "mapping.decoder.num_layers=2",
    "model.hidden_dim=256",
    "model.num_layers=3",
    "model.map_token.dim=64",
    "model.map_token.num_heads=4",
    "model.map_token.pointnet.hidden_dims=[64]",
    "model.map_token.pointnet.out_dim=64",
    "model.map_token.gate_bias=0",
    "model.map_token.normalize=true",
    "model.map_token.centroids=2",
    "model.map_token.centroid_lattice={spacing:0.02,heights:[0.06]}",
    "model.map_token.queries=['red cube','blue cylinder']",
    "model.map_token.learn_queries=false",
]


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--frames", type=int, default=10_000, help="frames of each run")
    return p.parse_args()


def write_maps(folder: Path) -> None:
    """A prior map per tabletop scene: the finest vertices over the table observed, random latents."""
    from omegaconf import OmegaConf

    from sbp_rl.envs.tasks.scene_splits import TABLETOP_NUM_SCENES
    from sbp_rl.mapping.config import encoder_identity, grid_config, make_decoder
    from sbp_rl.mapping.map_file import save_map
    from sbp_rl.mapping.map_set import MapSet
    from sbp_rl.modules.latent_map.hash_grid import HashGridMap

    overrides = [o for o in COMMON if o.startswith("mapping.")]
    cfg = OmegaConf.load(ROOT / "recipes" / "ppo" / "config.yaml")
    cfg.merge_with_dotlist(overrides)
    grid = HashGridMap.from_config(grid_config(cfg.mapping), num_maps=1, init_scale=0.5)
    name, dim = encoder_identity(cfg.mapping)
    decoder = make_decoder(cfg.mapping)
    generator = torch.Generator().manual_seed(0)
    for split, n in TABLETOP_NUM_SCENES.items():
        for scene in range(n):
            grid.reset_maps([0])
            points = torch.rand(200, 3, generator=generator) * torch.tensor([0.6, 0.7, 0.1])
            grid.mark_observed(points + torch.tensor([-0.35, -0.35, 0.0]))
            path = MapSet(folder, cfg.mapping.map_file).path(split, scene)
            save_map(path, grid.export_sparse(0), encoder_name=name, embed_dim=dim, decoder=decoder)


def fps(run_dir: Path, metric: str) -> float:
    """A run's CSV metric: the last value of ``time/fps`` (the run's average so far), the mean
    of any other over the batches after the first."""
    from sbp_rl.curves import read_scalar

    values = [value for _, value in read_scalar(run_dir, metric)]
    return values[-1] if metric == "time/fps" else sum(values[1:]) / max(1, len(values) - 1)


def main() -> None:
    args = parse_args()
    work = Path(tempfile.mkdtemp(prefix="ppo_throughput_"))
    maps = work / "maps"
    write_maps(maps)
    runs = {
        "stage 1 (no map)": ["curriculum.stage=1"],
        "stage 2, offline maps": ["mapping.mode=offline"],
        "stage 2, online maps": ["mapping.mode=online"],
    }
    results = {}
    for name, extra in runs.items():
        run_dir = work / name.split(",")[-1].strip().replace(" ", "_")
        stage2 = extra[0].startswith("mapping.")
        command = [
            sys.executable,
            str(ROOT / "recipes" / "ppo" / "ppo.py"),
            f"hydra.run.dir={run_dir}",
            *COMMON,
            f"collector.total_frames={args.frames}",
            *extra,
            *(
                [
                    "curriculum.stage=2",
                    f"curriculum.init_from={work / 'map' / 'checkpoints'}",
                    f"mapping.map_dir={maps}",
                ]
                if stage2
                else []
            ),
        ]
        if not stage2:
            run_dir = work / "map"
            command[2] = f"hydra.run.dir={run_dir}"
        subprocess.run(command, check=True, capture_output=True, cwd=ROOT)
        results[name] = [fps(run_dir, f"time/{m}") for m in ("collect_fps", "fps", "training")]
    base_collect, base_all, _ = results["stage 1 (no map)"]
    print(
        f"TabletopReach-v1, 2 workers, {args.frames} frames per run (first batch left out of collection)"
    )
    print(
        "| run | collection frames/s | ratio | training s/batch | overall frames/s (with "
        "training) | ratio |"
    )
    print("|---|---|---|---|---|---|")
    for name, (collect, overall, training) in results.items():
        print(
            f"| {name} | {collect:.0f} | {collect / base_collect:.2f} | {training:.2f} | "
            f"{overall:.0f} | {overall / base_all:.2f} |"
        )


if __name__ == "__main__":
    main()
