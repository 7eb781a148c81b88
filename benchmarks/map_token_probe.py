"""What the map token can carry: a supervised probe of the object positions from offline maps.

Trains the map-token encoder of the PPO recipe (frozen decoder, PointNet with sinusoidal
encoding, attention pool) plus a linear head to regress both targets' positions of each
tabletop scene from its offline map (the maps ``recipes/build_maps`` writes), on most of the
training scenes, and prints the mean position error (cm) on the training scenes it fitted, the
training scenes it did not see, and the OOD scenes, next to the error of always answering the
mean position (what a policy without the map can do at best). A token that a policy should act
on must carry the positions to within a few centimetres on OOD scenes.

    python benchmarks/map_token_probe.py --maps outputs/rl_study/maps \\
        --decoder outputs/rl_study/build_maps_train/decoder.pt
    python benchmarks/map_token_probe.py ... --token-dim 64 --pointnet 64 64 --frequencies 4
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from sbp_rl.envs.tasks.scene_splits import TABLETOP_NUM_SCENES, tabletop_scene_set
from sbp_rl.mapping.decoder_file import load_decoder
from sbp_rl.mapping.map_file import load_map
from sbp_rl.mapping.map_set import MapSet
from sbp_rl.modules.policy.map_bank import MapBankToken
from sbp_rl.modules.policy.map_token import make_map_token_encoder


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--maps", type=Path, required=True, help="maps dir (<split>/scene_NNN.pt)")
    p.add_argument("--decoder", type=Path, required=True, help="decoder file of those maps")
    p.add_argument("--train-scenes", type=int, default=80, help="training scenes fitted")
    p.add_argument("--token-dim", type=int, default=64, help="map token size D")
    p.add_argument("--pointnet", type=int, nargs="+", default=[64, 64], help="hidden... out")
    p.add_argument("--heads", type=int, default=4, help="attention-pool heads")
    p.add_argument("--steps", type=int, default=1500, help="Adam steps (full batch)")
    p.add_argument("--lr", type=float, default=3e-3, help="Adam learning rate")
    p.add_argument("--normalize", action="store_true", help="LayerNorm on the token")
    p.add_argument("--centroids", type=int, default=0, help="semantic centroid heads")
    p.add_argument("--centroid-scale", type=float, default=10.0, help="their softmax scale")
    p.add_argument(
        "--frozen", action="store_true", help="train the head only: what the untrained token holds"
    )
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args()


def targets(split: str, ids: list[int]) -> torch.Tensor:
    """``[N, 2, 2]`` table-plane positions of both targets of each scene."""
    scenes = tabletop_scene_set(split)
    return torch.as_tensor(scenes.targets[ids, :, :2], dtype=torch.float32)


def main() -> None:
    args = parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    decoder = load_decoder(args.decoder)
    token = {
        "dim": args.token_dim,
        "aggregator": "pointnet",
        "num_heads": args.heads,
        "pointnet": {"hidden_dims": args.pointnet[:-1], "out_dim": args.pointnet[-1]},
        "normalize": args.normalize,
        "centroids": args.centroids,
        "centroid_scale": args.centroid_scale,
    }
    bank = MapBankToken(make_map_token_encoder(decoder, token))
    splits = {"train": list(range(TABLETOP_NUM_SCENES["train"])), "ood": list(range(20))}
    for split, ids in splits.items():
        maps = {i: load_map(path) for i, path in MapSet(args.maps).paths(split, ids).items()}
        bank.load(maps, next(iter(maps.values())).config, name=split)
    fit_ids = splits["train"][: args.train_scenes]
    bank.use("train")
    latent, _, mask = bank.lookup(torch.tensor(fit_ids))
    bank.encoder.init_semantic_queries(latent[mask])
    held_ids = splits["train"][args.train_scenes :]
    head = torch.nn.Linear(args.token_dim, 4)
    params = list(head.parameters())
    if not args.frozen:
        params += [p for p in bank.parameters() if p.requires_grad]
    optim = torch.optim.Adam(params, lr=args.lr)
    y_fit = targets("train", fit_ids).flatten(1)
    mean = y_fit.mean(0)

    def predict(split: str, ids: list[int]) -> torch.Tensor:
        bank.use(split)
        return head(bank.encoder(*bank.lookup(torch.tensor(ids)))) + mean

    start = time.perf_counter()
    for _ in range(args.steps):
        loss = (predict("train", fit_ids) - y_fit).pow(2).mean()
        optim.zero_grad()
        loss.backward()
        optim.step()
    seconds = time.perf_counter() - start

    def error_cm(split: str, ids: list[int]) -> tuple[float, float]:
        y = targets(split, ids)
        with torch.no_grad():
            pred = predict(split, ids).view(-1, 2, 2)
        probe = (pred - y).norm(dim=-1).mean().item() * 100
        blind = (mean.view(2, 2) - y).norm(dim=-1).mean().item() * 100
        return probe, blind

    trained = "head only" if args.frozen else "encoder and head"
    print(f"token {token}; {trained}, {args.steps} steps in {seconds:.0f} s")
    print("| scenes | n | probe error (cm) | mean-position error (cm) |")
    print("|---|---|---|---|")
    for name, split, ids in (
        ("training, fitted", "train", fit_ids),
        ("training, held out", "train", held_ids),
        ("OOD", "ood", splits["ood"]),
    ):
        if ids:
            probe, blind = error_cm(split, ids)
            print(f"| {name} | {len(ids)} | {probe:.1f} | {blind:.1f} |")


if __name__ == "__main__":
    main()
