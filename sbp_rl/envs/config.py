"""The ``env`` config group of the recipes: task keyword arguments and the ManiSkillEnv of a split.

The recipes describe their env with the same keys (``env.env_id``, ``num_envs``, ``obs_mode``,
``control_mode``, ``sim_backend``, ``reward_mode``, ``camera_size``, ``max_episode_steps``,
``kwargs``; the scene split is passed on its own, as evaluation switches it). The functions here
take that group as a ``DictConfig`` or a plain dict (what collector workers receive).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from omegaconf import DictConfig, OmegaConf

__all__ = ["DEPTH_OBS_MODES", "RGB_OBS_MODES", "make_env", "task_kwargs"]

DEPTH_OBS_MODES = ("rgbd", "sensor_data", "rgb+depth", "rgb+depth+segmentation")
"""ManiSkill observation modes that give every camera's RGB and depth frames each step."""
RGB_OBS_MODES = ("rgb", *DEPTH_OBS_MODES)
"""ManiSkill observation modes that give every camera's RGB frame each step."""


def task_kwargs(env: DictConfig | Mapping[str, Any], split: str | None) -> dict[str, Any]:
    """The task's ``gym.make`` keyword arguments of the ``env`` group, for scene split ``split``.

    ``env.kwargs`` first, then ``reward_mode`` (where the group has one), every sensor camera at
    ``camera_size`` x ``camera_size``, ``max_episode_steps`` unless null, and ``split`` unless
    ``None`` (a task without splits).

    Examples:
        >>> env = {"kwargs": {"robot_init_qpos_noise": 0.0}, "reward_mode": "sparse",
        ...        "camera_size": 32, "max_episode_steps": None}
        >>> task_kwargs(env, "ood")
        {'robot_init_qpos_noise': 0.0, 'reward_mode': 'sparse', 'sensor_configs': {'width': 32, 'height': 32}, 'split': 'ood'}
    """
    extra = env.get("kwargs")
    if isinstance(extra, DictConfig):
        extra = OmegaConf.to_container(extra, resolve=True)
    kwargs = dict(extra or {})
    if env.get("reward_mode") is not None:
        kwargs["reward_mode"] = env["reward_mode"]
    size = env["camera_size"]
    kwargs["sensor_configs"] = {"width": size, "height": size}
    if env.get("max_episode_steps") is not None:
        kwargs["max_episode_steps"] = env["max_episode_steps"]
    if split is not None:
        kwargs["split"] = split
    return kwargs


def make_env(env: DictConfig | Mapping[str, Any], split: str | None, device: Any = None):
    """The :class:`~sbp_rl.envs.ManiSkillEnv` of the ``env`` group on scene split ``split``.

    Args:
        env (DictConfig or Mapping): the ``env`` group (``env_id``, ``num_envs``, ``obs_mode``,
            ``control_mode``, ``sim_backend`` and the keys of :func:`task_kwargs`).
        split (str, optional): the scene split; ``None`` for a task without splits.
        device (torch.device or str, optional): the env's device. Defaults to ``None`` (the
            simulation's).

    Examples:
        >>> env = make_env(
        ...     {"env_id": "PickCube-v1", "num_envs": 1, "obs_mode": "state",
        ...      "control_mode": "pd_joint_delta_pos", "sim_backend": "cpu",
        ...      "reward_mode": "normalized_dense", "camera_size": 16,
        ...      "max_episode_steps": 5, "kwargs": {}},
        ...     None,
        ... )
        >>> env.rollout(3).shape
        torch.Size([3])
    """
    from sbp_rl.envs import ManiSkillEnv

    return ManiSkillEnv(
        env["env_id"],
        num_envs=env["num_envs"],
        obs_mode=env["obs_mode"],
        control_mode=env["control_mode"],
        sim_backend=env["sim_backend"],
        device=device,
        **task_kwargs(env, split),
    )
