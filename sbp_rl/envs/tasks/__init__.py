"""sbp-rl's ManiSkill3 tasks; importing this package registers their env ids with ``gym.make``.

- ``SequentialPickPlace-v1`` (:class:`SequentialPickPlaceEnv`): tabletop, Panda with a wrist camera.
- ``OutOfViewPick-v1`` (:class:`OutOfViewPickEnv`): room scale, Fetch, target out of the first view.
"""

from sbp_rl.envs.tasks.out_of_view_pick import OutOfViewPickEnv
from sbp_rl.envs.tasks.sequential_pick_place import SequentialPickPlaceEnv

__all__ = ["OutOfViewPickEnv", "SequentialPickPlaceEnv"]
