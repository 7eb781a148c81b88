"""What the wrist image can carry: a supervised probe of the gripper-to-goal offset from images.

Records random-walk episodes of ``TabletopReach-v1`` (the RL study's wrist camera and controller,
``pd_ee_target_delta_pos``), then fits readouts of each frame to the offset from the TCP to the
requested object's goal, given the task id and the TCP position as well, on most of the training
scenes. It prints the mean offset error and the share within the success radius (5 cm) on the
frames it fitted, on the training scenes it did not see, and on the validation scenes, for:

- no image (the task id and the TCP position alone: what a blind policy can do at best);
- an MLP over the frozen EfficientNet-Lite0 features, average-pooled and standardised (the PPO
  recipe's image input ``model.image.type=efficientnet_lite0`` is the stride-32 map at pool 2);
- an MLP over the raw pixels, average-pooled (no backbone);
- spatial-softmax keypoints (a trainable 1x1 projection, softmax over the grid, expected
  coordinates and peak logits) over the backbone's stride-8 map or over the raw pixels.

An image input a policy can use to reach objects in new arrangements must do well on the
training scenes it did not see, not only on those it fitted.

    python benchmarks/image_probe.py                         # about 20 minutes on 2 CPU cores
    python benchmarks/image_probe.py --data /tmp/frames.pt   # reuse (or keep) the recorded frames
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

RADIUS = 0.05
"""TabletopReach-v1's success radius (m)."""


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--train-scenes", type=int, default=100, help="training scenes recorded")
    p.add_argument("--fit-scenes", type=int, default=80, help="of those, the scenes fitted")
    p.add_argument("--episodes", type=int, default=3, help="episodes per training scene")
    p.add_argument("--camera-size", type=int, default=64, help="wrist camera side (px)")
    p.add_argument("--data", type=Path, default=None, help="frames file to reuse or write")
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args()


def record(split: str, scenes: int, episodes: int, size: int, seed: int) -> dict[str, torch.Tensor]:
    """``episodes`` random-walk episodes (20 steps, actions uniform in +-0.6) of each scene."""
    import gymnasium as gym

    import sbp_rl.envs.tasks  # noqa: F401  (registers the tasks)

    env = gym.make(
        "TabletopReach-v1",
        obs_mode="rgb",
        split=split,
        control_mode="pd_ee_target_delta_pos",
        sensor_configs={"width": size, "height": size},
        max_episode_steps=20,
    )
    g = torch.Generator().manual_seed(seed)
    out: dict[str, list] = {k: [] for k in ("rgb", "goal", "tcp", "task", "scene")}
    for r in range(episodes):
        for s in range(scenes):
            obs, _ = env.reset(seed=seed + s + 1000 * r, options={"scene_id": s})
            for _ in range(20):
                u = env.unwrapped
                out["rgb"].append(obs["sensor_data"]["hand_camera"]["rgb"][0].clone())
                out["goal"].append(u.goal_pos[0].clone())
                out["tcp"].append(u.agent.tcp_pose.p[0].clone())
                out["task"].append(int(u.task_id[0]))
                out["scene"].append(s)
                action = (torch.rand(4, generator=g) * 2 - 1) * 0.6
                obs, *_ = env.step(action[None])
    env.close()
    return {
        k: torch.stack(v) if k in ("rgb", "goal", "tcp") else torch.tensor(v)
        for k, v in out.items()
    }


def backbone_grid(rgb: torch.Tensor, stride: int, net) -> torch.Tensor:
    """``[N, h, w, C]`` frozen EfficientNet-Lite0 features of ``[N, H, W, 3]`` uint8 frames."""
    from sbp_rl.modules.encoders.efficientnet import EfficientNetPatchEncoder

    enc = EfficientNetPatchEncoder((stride,), None, net)
    with torch.no_grad():
        return torch.cat([enc(rgb[i : i + 256]) for i in range(0, len(rgb), 256)])


def pixel_grid(rgb: torch.Tensor) -> torch.Tensor:
    return rgb.float() / 255


class Pooled(nn.Module):
    """An MLP over a grid average-pooled to ``pool x pool`` and flattened, with the state; its
    inputs standardised per value with the fitted frames' statistics (:meth:`standardise`),
    dropout 0.2 on them while fitting."""

    def __init__(self, channels: int, pool: int, state_dim: int) -> None:
        super().__init__()
        self.pool = pool
        width = channels * pool * pool + state_dim
        self.register_buffer("mean", torch.zeros(width))
        self.register_buffer("std", torch.ones(width))
        self.mlp = nn.Sequential(
            nn.Dropout(0.2),
            nn.Linear(width, 256),
            nn.ReLU(),
            nn.Linear(256, 256),
            nn.ReLU(),
            nn.Linear(256, 3),
        )

    def inputs(self, grid: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        x = F.adaptive_avg_pool2d(grid.permute(0, 3, 1, 2), self.pool).flatten(1)
        return torch.cat([x, state], -1)

    def standardise(self, grid: torch.Tensor, state: torch.Tensor) -> None:
        x = torch.cat(
            [self.inputs(grid[i : i + 512], state[i : i + 512]) for i in range(0, len(grid), 512)]
        )
        self.mean.copy_(x.mean(0))
        self.std.copy_(x.std(0) + 1e-6)

    def forward(self, grid: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.mlp((self.inputs(grid, state) - self.mean) / self.std)


class Keypoints(nn.Module):
    """Spatial-softmax keypoints (expected coordinates and peak logits of ``k`` maps), then an
    MLP with the state."""

    def __init__(self, channels: int, state_dim: int, k: int = 16) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(channels)
        self.proj = nn.Linear(channels, k)
        self.log_temperature = nn.Parameter(torch.zeros(()))
        self.mlp = nn.Sequential(
            nn.Linear(3 * k + state_dim, 256),
            nn.ReLU(),
            nn.Linear(256, 256),
            nn.ReLU(),
            nn.Linear(256, 3),
        )

    def forward(self, grid: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        n, h, w, _ = grid.shape
        logits = self.proj(self.norm(grid)).flatten(1, 2) * self.log_temperature.exp()
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        where = torch.stack([xs, ys], -1).reshape(-1, 2)
        points = torch.einsum("npk,pc->nkc", logits.softmax(1), where).flatten(1)
        return self.mlp(torch.cat([points, logits.amax(1), state], -1))


def fit(model: nn.Module, grid, state, target, epochs: int, seed: int) -> nn.Module:
    torch.manual_seed(seed)
    if isinstance(model, Pooled):
        model.standardise(grid, state)
    model.train()
    opt = torch.optim.AdamW(model.parameters(), 1e-3, weight_decay=1e-2)
    for _ in range(epochs):
        perm = torch.randperm(len(target))
        for i in range(0, len(target), 128):
            j = perm[i : i + 128]
            loss = (model(grid[j], state[j]) - target[j]).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    return model.eval()


def score(model: nn.Module, grid, state, target) -> str:
    with torch.no_grad():
        err = (model(grid, state) - target).norm(dim=-1)
    return f"{100 * err.mean():5.1f} cm, {100 * (err < RADIUS).float().mean():3.0f} %"


def main() -> None:
    args = parse_args()
    from sbp_rl.modules.encoders.efficientnet import EfficientNetLite0

    start = time.perf_counter()
    if args.data is not None and args.data.is_file():
        data = torch.load(args.data, weights_only=True)
    else:
        data = {
            "train": record("train", args.train_scenes, args.episodes, args.camera_size, args.seed),
            "val": record("val", 20, 1, args.camera_size, args.seed),
        }
        if args.data is not None:
            torch.save(data, args.data)
    print(
        f"frames: {len(data['train']['rgb'])} train, {len(data['val']['rgb'])} val "
        f"({time.perf_counter() - start:.0f} s)"
    )
    train, val = data["train"], data["val"]
    fitted, unseen = train["scene"] < args.fit_scenes, train["scene"] >= args.fit_scenes

    def state(d):
        return torch.cat([F.one_hot(d["task"], 2).float(), d["tcp"]], -1)

    net = EfficientNetLite0()
    grids = {
        "pixels": (pixel_grid(train["rgb"]), pixel_grid(val["rgb"])),
        "backbone s8": (backbone_grid(train["rgb"], 8, net), backbone_grid(val["rgb"], 8, net)),
        "backbone s32": (backbone_grid(train["rgb"], 32, net), backbone_grid(val["rgb"], 32, net)),
    }
    empty = (torch.zeros(len(train["rgb"]), 1, 1, 0), torch.zeros(len(val["rgb"]), 1, 1, 0))
    readouts = [
        ("no image", empty, lambda c: Pooled(c, 1, 5), 150),
        (
            "MLP, backbone s32 pool 2 (PPO's input)",
            grids["backbone s32"],
            lambda c: Pooled(c, 2, 5),
            150,
        ),
        ("MLP, backbone s8 pool 4", grids["backbone s8"], lambda c: Pooled(c, 4, 5), 150),
        ("MLP, pixels pool 8", grids["pixels"], lambda c: Pooled(c, 8, 5), 150),
        ("keypoints, backbone s8", grids["backbone s8"], lambda c: Keypoints(c, 5), 60),
        ("keypoints, pixels", grids["pixels"], lambda c: Keypoints(c, 5), 60),
    ]
    s_train, s_val = state(train), state(val)
    mu, sd = s_train[fitted].mean(0), s_train[fitted].std(0) + 1e-6
    s_train, s_val = (s_train - mu) / sd, (s_val - mu) / sd
    y_train, y_val = train["goal"] - train["tcp"], val["goal"] - val["tcp"]
    print("| readout | fitted scenes | unseen training scenes | val scenes |")
    print("|---|---|---|---|")
    for name, (g_train, g_val), make, epochs in readouts:
        model = fit(
            make(g_train.shape[-1]),
            g_train[fitted],
            s_train[fitted],
            y_train[fitted],
            epochs,
            args.seed,
        )
        print(
            f"| {name} | {score(model, g_train[fitted], s_train[fitted], y_train[fitted])} | "
            f"{score(model, g_train[unseen], s_train[unseen], y_train[unseen])} | "
            f"{score(model, g_val, s_val, y_val)} |",
            flush=True,
        )
    print(
        f"mean offset error, share within {100 * RADIUS:.0f} cm; "
        f"{time.perf_counter() - start:.0f} s in all"
    )


if __name__ == "__main__":
    main()
