"""A small deterministic CPU env with a map namespace, a camera image, proprioception and a task id."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase


class MockMapEnv(EnvBase):
    """Batched env ``[num_envs]`` whose observations mimic a mapped ManiSkill env.

    Each episode draws a map of ``num_vertices`` padded slots with a random number of real
    vertices (``("map", "mask")``), random latents and coordinates, and a random task id. The
    proprioception integrates the action; the reward is ``-|proprio|``; episodes end after
    ``max_steps`` steps. All randomness comes from a generator seeded by :meth:`set_seed`.
    """

    def __init__(
        self,
        num_envs: int = 2,
        num_vertices: int = 24,
        latent_dim: int = 4,
        image_size: int = 16,
        proprio_dim: int = 5,
        action_dim: int = 3,
        num_tasks: int = 3,
        max_steps: int = 6,
        camera: str = "base_camera",
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.num_vertices = num_vertices
        self.latent_dim = latent_dim
        self.image_size = image_size
        self.proprio_dim = proprio_dim
        self.num_tasks = num_tasks
        self.max_steps = max_steps
        self.camera = camera
        self.generator = torch.Generator().manual_seed(0)
        n, m, dev = num_envs, num_vertices, self.device
        self.observation_spec = Composite(
            map=Composite(
                coords=Unbounded((n, m, 3), device=dev),
                latent=Unbounded((n, m, latent_dim), device=dev),
                mask=Categorical(2, (n, m), dtype=torch.bool, device=dev),
                shape=(n,),
                device=dev,
            ),
            sensor_data=Composite(
                {
                    camera: Composite(
                        rgb=Bounded(
                            0,
                            255,
                            (n, image_size, image_size, 3),
                            dtype=torch.uint8,
                            device=dev,
                        ),
                        shape=(n,),
                        device=dev,
                    )
                },
                shape=(n,),
                device=dev,
            ),
            proprio=Unbounded((n, proprio_dim), device=dev),
            extra=Composite(
                task_id=Categorical(num_tasks, (n,), dtype=torch.int64, device=dev),
                shape=(n,),
                device=dev,
            ),
            shape=(n,),
            device=dev,
        )
        self.action_spec = Bounded(-1.0, 1.0, (n, action_dim), device=dev)
        self.reward_spec = Unbounded((n, 1), device=dev)
        self.done_spec = Categorical(2, (n, 1), dtype=torch.bool, device=dev)
        self._maps = TensorDict(
            {
                "coords": torch.zeros(n, m, 3),
                "latent": torch.zeros(n, m, latent_dim),
                "mask": torch.zeros(n, m, dtype=torch.bool),
            },
            [n],
        )
        self._proprio = torch.zeros(n, proprio_dim)
        self._task = torch.zeros(n, dtype=torch.int64)
        self._count = torch.zeros(n, dtype=torch.int64)

    def _set_seed(self, seed: int | None) -> None:
        self.generator.manual_seed(0 if seed is None else seed)

    def _rand(self, *shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=self.generator)

    def _new_episodes(self, rows: torch.Tensor) -> None:
        k, m = int(rows.sum()), self.num_vertices
        if not k:
            return
        counts = torch.randint(m // 4, m + 1, (k, 1), generator=self.generator)
        self._maps["coords"][rows] = self._rand(k, m, 3)
        self._maps["latent"][rows] = self._rand(k, m, self.latent_dim)
        self._maps["mask"][rows] = torch.arange(m).expand(k, m) < counts
        self._proprio[rows] = 0.1 * self._rand(k, self.proprio_dim)
        self._task[rows] = torch.randint(self.num_tasks, (k,), generator=self.generator)
        self._count[rows] = 0

    def _observation(self) -> TensorDict:
        n, s = self.batch_size[0], self.image_size
        rgb = torch.randint(0, 256, (n, s, s, 3), generator=self.generator, dtype=torch.uint8)
        return TensorDict(
            {
                "map": self._maps.clone(),
                "sensor_data": {self.camera: {"rgb": rgb}},
                "proprio": self._proprio.clone(),
                "extra": {"task_id": self._task.clone()},
            },
            self.batch_size,
        ).to(self.device)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        rows = torch.ones(self.batch_size, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            rows = tensordict.get("_reset").reshape(self.batch_size).cpu()
        self._new_episodes(rows)
        out = self._observation()
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        out.set("done", done)
        out.set("terminated", done.clone())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").cpu()
        width = min(action.shape[-1], self.proprio_dim)
        self._proprio[:, :width] += 0.1 * action[:, :width]
        self._count += 1
        out = self._observation()
        reward = -self._proprio.abs().sum(-1, keepdim=True)
        done = (self._count >= self.max_steps).unsqueeze(-1)
        out.set("reward", reward.to(self.device))
        out.set("done", done.to(self.device))
        out.set("terminated", done.to(self.device))
        return out
