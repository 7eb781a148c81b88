"""Demonstrations: ManiSkill trajectory files (``.h5`` + ``.json``) as TensorDicts, and ACT action chunks."""

from sbp_rl.data.trajectories import action_chunks, open_h5, read_trajectories, trajectory_paths

__all__ = ["action_chunks", "open_h5", "read_trajectories", "trajectory_paths"]
