"""The ``sbp-rl`` command: thin entry points that parse arguments and call library functions."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

import numpy as np
import torch

logger = logging.getLogger("sbp_rl")


def rgbd_picture(rgb: torch.Tensor, depth: torch.Tensor, far: float | None = None) -> np.ndarray:
    """Put an RGB image and its depth (ManiSkill int16 millimetres) side by side as one uint8 picture.

    Depth is shown as disparity (nearest / depth) in grey: near bright, far dark; pixels with no depth
    (or beyond ``far`` metres) are black.

    Examples:
        >>> rgb = torch.zeros(4, 4, 3, dtype=torch.uint8)
        >>> depth = torch.full((4, 4, 1), 1000, dtype=torch.int16)
        >>> rgbd_picture(rgb, depth).shape
        (4, 8, 3)
    """
    metres = depth[..., 0].float() / 1000.0
    valid = metres > 0
    if far is not None:
        valid &= metres <= far
    grey = torch.zeros_like(metres, dtype=torch.uint8)
    if valid.any():
        disparity = metres[valid].min() / metres.clamp_min(1e-6)
        grey = (disparity.clamp(0, 1) * 255 * valid).to(torch.uint8)
    depth_rgb = grey[..., None].expand(*grey.shape, 3)
    return torch.cat([rgb.cpu(), depth_rgb.cpu()], dim=1).numpy()


def save_png(picture: np.ndarray, path: str | os.PathLike) -> Path:
    """Write a uint8 HxWx3 picture as PNG atomically (a temporary file, then a rename)."""
    from PIL import Image

    from sbp_rl._io import atomic_write

    return atomic_write(path, lambda tmp: Image.fromarray(picture).save(tmp, format="PNG"), ".png")


def _render(args: argparse.Namespace) -> int:
    from sbp_rl.envs import ManiSkillEnv

    env = ManiSkillEnv(args.env_id, obs_mode="rgbd", sim_backend="cpu")
    try:
        env.set_seed(args.seed)
        td = env.reset()
        lines = []
        for cam in env.camera_names:
            picture = rgbd_picture(td["sensor_data", cam, "rgb"], td["sensor_data", cam, "depth"])
            out = Path(args.out)
            if len(env.camera_names) > 1:
                out = out.with_name(f"{out.stem}_{cam}{out.suffix}")
            save_png(picture, out)
            depth = td["sensor_data", cam, "depth"].float() / 1000.0
            lines.append(
                f"{args.env_id} camera {cam}: {tuple(td['sensor_data', cam, 'rgb'].shape)} RGB + depth "
                f"{depth[depth > 0].min():.2f}-{depth.max():.2f} m -> {out}"
            )
    finally:
        env.close()
    print("\n".join(lines))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sbp-rl", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    render = sub.add_parser("render", help="render one RGB-D frame of a ManiSkill task to a PNG")
    render.add_argument("--env-id", default="PickCube-v1", help="ManiSkill task id")
    render.add_argument(
        "--out", default="runs/render.png", help="output PNG (RGB left, depth right)"
    )
    render.add_argument("--seed", type=int, default=0, help="reset seed")
    render.set_defaults(func=_render)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ``sbp-rl`` command line."""
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
