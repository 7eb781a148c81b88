"""XOR against linear spatial hashing on this library's scenes: collisions per level and the
held-out cosine of maps fitted with each.

Collisions: the observed lattice vertices of each scene's map (map files of a dense
``recipes/build_maps`` run hold them per level) hashed into ``table_size`` rows with either
function; a vertex collides when another observed vertex of the same level shares its row.
Fit quality: the ``held_out_cosine`` of each scene in the ``summary.json`` of ``build_maps`` runs
with ``grid.hashed=true`` and each ``grid.spatial_hash`` (same scenes, views and steps).

    python benchmarks/spatial_hash.py --maps <dense run>/maps --split train \\
        --tables 4096 16384 65536 [--runs xor=<hashed xor run> linear=<hashed linear run>]
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import torch

from sbp_rl.mapping.map_file import load_map
from sbp_rl.modules.latent_map.grid_config import HASH_PRIMES


def hashed_rows(
    ids: torch.Tensor, shape: tuple[int, int, int], table: int, kind: str
) -> torch.Tensor:
    """Rows of lattice vertex ids ``ids`` (x-major ``shape``) under ``kind`` hashing."""
    _, ny, nz = shape
    ijk = torch.stack((ids // (ny * nz), (ids // nz) % ny, ids % nz)).long()
    terms = [(ijk[a] * HASH_PRIMES[a]) & (table - 1) for a in range(3)]
    if kind == "linear":
        return (terms[0] + terms[1] + terms[2]) & (table - 1)
    return terms[0] ^ terms[1] ^ terms[2]


def collision_rate(rows: torch.Tensor) -> float:
    """Share of entries whose row another entry shares."""
    _, inverse, counts = torch.unique(rows, return_inverse=True, return_counts=True)
    return float((counts[inverse] > 1).float().mean()) if rows.numel() else 0.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--maps", type=Path, required=True, help="maps dir of a dense build_maps run"
    )
    parser.add_argument("--split", default="train")
    parser.add_argument("--tables", type=int, nargs="+", default=[4096, 16384, 65536])
    parser.add_argument("--runs", nargs="*", default=[], help="NAME=<build_maps run dir> (hashed)")
    args = parser.parse_args()
    files = sorted((args.maps / args.split).glob("scene_*.pt"))
    if not files:
        raise SystemExit(f"no map files in {args.maps / args.split}")
    maps = [load_map(f) for f in files]
    config = maps[0].config
    shapes = config.lattice_shapes
    observed = [[int(m.observed[lvl].numel()) for m in maps] for lvl in range(len(shapes))]
    print(f"{len(maps)} scenes of {args.maps / args.split}; levels {config.resolutions} m")
    print("| level | vertices | observed per scene | table | xor collisions | linear collisions |")
    print("|---|---|---|---|---|---|")
    for lvl, shape in enumerate(shapes):
        for table in args.tables:
            rates = {
                kind: statistics.mean(
                    collision_rate(hashed_rows(m.observed[lvl], shape, table, kind)) for m in maps
                )
                for kind in ("xor", "linear")
            }
            print(
                f"| {config.resolutions[lvl]} | {config.vertices_per_level[lvl]} | "
                f"{statistics.mean(observed[lvl]):.0f} | {table} | {rates['xor']:.3f} | "
                f"{rates['linear']:.3f} |"
            )
    if args.runs:
        print(
            "\n| run | table | hash | held-out cosine (mean over scenes) | scenes |\n|---|---|---|---|---|"
        )
    for entry in args.runs:
        name, _, run = entry.partition("=")
        summary = json.loads((Path(run) / "summary.json").read_text())
        grid = summary.get("grid", {})
        cos = [s["held_out_cosine"] for s in summary["scenes"]]
        print(
            f"| {name} | {grid.get('table_size')} | {grid.get('spatial_hash', 'xor')} | "
            f"{statistics.mean(cos):.4f} | {len(cos)} |"
        )


if __name__ == "__main__":
    main()
