"""Where the offline maps put the task's objects: the semantic heads' centroids against the truth.

For every map of the tabletop scenes (the files ``recipes/build_maps`` writes), the map token's
two semantic heads, queried with the object names (``red cube``, ``blue cylinder``) in the map's
text space, return the softmax-weighted centroid of where the map matches each name. This prints
their table-plane error against the scene's true object positions, read on the finest vertices
(the paper's readout) and on horizontal lattices between them (``LatticeReadout``) at several
heights, on the training and the OOD scenes:

    python benchmarks/map_centroids.py --maps outputs/rl_study/maps \\
        --decoder outputs/rl_study/build_maps_train/decoder.pt
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from sbp_rl.envs.tasks.scene_splits import TABLETOP_NUM_SCENES, tabletop_scene_set
from sbp_rl.mapping.decoder_file import load_decoder
from sbp_rl.mapping.map_file import load_map
from sbp_rl.mapping.map_set import MapSet
from sbp_rl.modules.encoders.text import TextEncoder
from sbp_rl.modules.latent_map.lattice_readout import LatticeReadout, table_slab_points
from sbp_rl.modules.points.attention_pool import AttentionPool
from sbp_rl.modules.points.pointnet import PointNetAggregator
from sbp_rl.modules.policy.map_bank import MapBankToken
from sbp_rl.modules.policy.map_token import MapTokenEncoder

NAMES = ["red cube", "blue cylinder"]


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--maps", type=Path, required=True, help="maps dir (<split>/scene_NNN.pt)")
    p.add_argument("--decoder", type=Path, required=True, help="decoder file of those maps")
    p.add_argument("--scale", type=float, default=100.0, help="softmax scale of the heads")
    p.add_argument("--spacing", type=float, default=0.02, help="lattice spacing (m)")
    p.add_argument(
        "--heights", type=float, nargs="+", default=[0.02, 0.04, 0.06, 0.08], help="lattice z (m)"
    )
    return p.parse_args()


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)
    decoder = load_decoder(args.decoder)
    queries = TextEncoder()(NAMES)
    rows = []
    for readout in ["vertices", *args.heights]:
        errors = {}
        for split in ("train", "ood"):
            files = MapSet(args.maps).paths(split, range(TABLETOP_NUM_SCENES[split]))
            maps = {i: load_map(path) for i, path in files.items()}
            grid = next(iter(maps.values())).config
            lattice = None
            if readout != "vertices":
                lattice = LatticeReadout(grid, table_slab_points(grid, args.spacing, [readout]))
            encoder = MapTokenEncoder(
                decoder,
                PointNetAggregator(decoder.out_dim, out_dim=8),
                AttentionPool(8, out_dim=4),
                centroids=2,
                centroid_scale=args.scale,
                learn_queries=False,
                lattice=lattice,
            )
            encoder.init_semantic_queries(queries=queries)
            bank = MapBankToken(encoder).load(maps, grid)
            found = bank.raw_centroids().view(-1, 2, 3)[..., :2]  # coord_scale 1, centre 0
            truth = torch.as_tensor(tabletop_scene_set(split).targets[:, :, :2]).float()
            err = (found - truth).norm(dim=-1)
            errors[split] = (100 * err.mean().item(), (err < 0.05).float().mean().item())
        rows.append((readout, errors))
    print(f"maps {args.maps}, softmax scale {args.scale}, lattice spacing {args.spacing} m")
    print("| read on | error ID (cm) | within 5 cm ID | error OOD (cm) | within 5 cm OOD |")
    print("|---|---|---|---|---|")
    for readout, e in rows:
        where = "finest vertices" if readout == "vertices" else f"lattice at z = {readout} m"
        (a, b), (c, d) = e["train"], e["ood"]
        print(f"| {where} | {a:.1f} | {b:.2f} | {c:.1f} | {d:.2f} |")


if __name__ == "__main__":
    main()
