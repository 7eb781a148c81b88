"""The map is memory: an object moved mid-episode is followed by the online map, not the offline one.

    .venv/bin/python scripts/memory_demo.py [--seed 0] [--views 16] [--json runs/memory_demo.json]

1. Scan PickCube-v1 from many poses with the oracle-semantic encoder, fit a map and its decoder:
   the offline map.
2. Start an episode of the same scene with a LatentMapTransform whose prior is that map (online,
   T = 5, K = 20, decoder frozen), watching through the task's fixed camera.
3. Move the cube elsewhere on the table and keep stepping.
4. Ask the maps where "cube" is, before and after the move. The offline map keeps the stale place.
   The online map of Algorithm 1 learns the new place but never forgets the old one (nothing
   tells it the old place is empty now); with ``clear_free_space=True`` the vertices the camera
   sees through leave the map, and its answer follows the cube.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from torchrl.envs import TransformedEnv

from sbp_rl._io import atomic_write
from sbp_rl.envs import ManiSkillEnv
from sbp_rl.mapping import build_dataset, fit_maps, localize, sample_views, scan_scene
from sbp_rl.modules.encoders.patch import OracleSemanticEncoder
from sbp_rl.modules.latent_map.decoder import LatentDecoder
from sbp_rl.modules.latent_map.hash_grid import HashGridMap
from sbp_rl.transforms import LatentMapTransform

BOUNDS = ((-0.4, -0.4, -0.02), (0.4, 0.4, 0.3))
RESOLUTIONS = (0.08, 0.04)
CAMERA = "base_camera"


def cube_position(env: ManiSkillEnv) -> torch.Tensor:
    return env.unwrapped.cube.pose.p[0].detach().cpu().float()


def run(
    seed: int = 0, views: int = 16, fit_steps: int = 400, steps_after_move: int = 20, top_k: int = 8
) -> dict:
    torch.manual_seed(seed)
    env = ManiSkillEnv("PickCube-v1", obs_mode="state", sim_backend="cpu")
    try:
        env.set_seed(seed)
        env.reset()
        encoder = OracleSemanticEncoder.from_segmentation_id_map(
            env.unwrapped.segmentation_id_map, {"table-workspace": "table"}, patch_size=8
        )
        # 1. Offline map: a scan of the scene, fitted jointly with the decoder.
        poses = sample_views(
            views,
            (0.0, 0.0, 0.05),
            radius=(0.5, 0.7),
            generator=torch.Generator().manual_seed(seed),
        )
        scan = scan_scene(env, poses, camera=CAMERA)
        data = build_dataset(scan, encoder, bounds_min=BOUNDS[0], bounds_max=BOUNDS[1])
        offline = HashGridMap(*BOUNDS, resolutions=RESOLUTIONS, features_per_level=8)
        decoder = LatentDecoder(offline.get_out_dim(), encoder.embed_dim, hidden_dim=64)
        fit_maps(
            offline,
            decoder,
            data,
            steps=fit_steps,
            batch_size=2048,
            generator=torch.Generator().manual_seed(seed),
        )
        query = encoder.text_encoder.encode(["cube"])[0]

        # 2-4. The same episode, mapped online from the offline prior; the cube moves mid-way.
        def episode(clear_free_space: bool) -> dict:
            transform = LatentMapTransform(
                offline.config,
                decoder,
                encoder,
                cameras=[CAMERA],
                priors=offline.export_sparse(0),
                clear_free_space=clear_free_space,
            )
            mapped = TransformedEnv(env, transform)
            mapped.set_seed(seed)
            td = mapped.reset()
            start = cube_position(env)
            before = localize(transform.grid, decoder, query, top_k=top_k)[0]
            target = start.clone()  # across the table, still in the camera's view
            target[:2] = torch.where(start[:2] > 0, start[:2] - 0.2, start[:2] + 0.2)
            env.unwrapped.cube.set_pose(sapien.Pose(p=target.tolist()))
            for _ in range(steps_after_move):
                td["action"] = torch.zeros(env.action_spec.shape)
                td = mapped.step(td)["next"]
            moved = cube_position(env)
            after = localize(transform.grid, decoder, query, top_k=top_k)[0]
            return {
                "start": start,
                "moved": moved,
                "updates": transform.num_updates,
                "before_error_m": float((before - start).norm()),
                "after_error_m": float((after - moved).norm()),
            }

        import sapien

        plain, clearing = episode(False), episode(True)
        start, moved = plain["start"], plain["moved"]
        offline_xyz = localize(offline, decoder, query, top_k=top_k)[0]
        return {
            "cube_before_m": start.tolist(),
            "cube_after_m": moved.tolist(),
            "moved_by_m": float((moved - start).norm()),
            "map_updates_after_move": plain["updates"],
            "offline": {
                "before_error_m": float((offline_xyz - start).norm()),
                "after_error_m": float((offline_xyz - moved).norm()),
            },
            "online": {k: plain[k] for k in ("before_error_m", "after_error_m")},
            "online_clear_free_space": {
                k: clearing[k] for k in ("before_error_m", "after_error_m")
            },
        }
    finally:
        env.close()


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--views", type=int, default=16, help="scan views for the offline map")
    parser.add_argument("--fit-steps", type=int, default=400)
    parser.add_argument(
        "--steps-after-move", type=int, default=20, help="env steps after the move (T = 5)"
    )
    parser.add_argument(
        "--top-k", type=int, default=8, help="vertices in the localisation centroid"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    result = run(args.seed, args.views, args.fit_steps, args.steps_after_move, args.top_k)
    print(
        f"cube moved by {result['moved_by_m']:.3f} m; "
        f"{result['map_updates_after_move']} online map updates after the move (T = 5, K = 20)"
    )
    print("| map | error before the move (m) | error after the move (m) |\n|---|---|---|")
    for name, label in [
        ("offline", "offline (the prior, frozen)"),
        ("online", "online (Algorithm 1)"),
        ("online_clear_free_space", "online + free-space clearing"),
    ]:
        r = result[name]
        print(f"| {label} | {r['before_error_m']:.3f} | {r['after_error_m']:.3f} |")
    if args.json:
        atomic_write(args.json, lambda tmp: Path(tmp).write_text(json.dumps(result, indent=2)))
    return result


if __name__ == "__main__":
    main()
