"""sbp-rl's ManiSkill3 tasks; importing this package registers their env ids with ``gym.make``.

- ``SequentialPickPlace-v1`` (:class:`SequentialPickPlaceEnv`): tabletop, Panda with a wrist camera.
- ``TabletopReach-v1`` (:class:`TabletopReachEnv`): the same scenes, reach the requested object.
- ``OutOfViewPick-v1`` (:class:`OutOfViewPickEnv`): room scale, Fetch, target out of the first view.
- :func:`make_ms_hab_env`: the MS-HAB subtasks (separate ``mshab`` package and ReplicaCAD assets).
"""

from sbp_rl.envs.tasks.ms_hab import make_ms_hab_env, ms_hab_env_kwargs
from sbp_rl.envs.tasks.out_of_view_pick import OutOfViewPickEnv
from sbp_rl.envs.tasks.sequential_pick_place import SequentialPickPlaceEnv
from sbp_rl.envs.tasks.tabletop_reach import TabletopReachEnv

__all__ = [
    "OutOfViewPickEnv",
    "SequentialPickPlaceEnv",
    "TabletopReachEnv",
    "make_ms_hab_env",
    "ms_hab_env_kwargs",
]
