"""Which objects the gripper holds, asked only where a grasp is possible.

ManiSkill's ``agent.is_grasping(obj)`` reads the contact forces between each finger and the
object; on the CPU backend that walks the scene's contacts, about 2.6 ms a call here, and the
tabletop tasks ask it for both targets every step: a quarter of a reach step. A grasp needs a
finger to touch the object, and the Panda's fingers reach about 7 cm from the TCP while the
targets measure under 4 cm from their centre to any point, so an object farther than
:data:`GRASP_REACH` from the TCP cannot be held: it is reported as not grasped without asking.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["GRASP_REACH", "grasped_objects"]

GRASP_REACH = 0.2
"""Distance (m) from the TCP beyond which an object cannot be held (about twice the geometric
bound of 0.11 m: finger reach plus object extent)."""


def grasped_objects(agent, objects: Sequence, reach: float = GRASP_REACH) -> torch.Tensor:
    """``[num_envs, len(objects)]`` bool: ``agent.is_grasping(obj)`` for each object, asked only
    when some sub-env's TCP is within ``reach`` of it (False where it is farther).

    Args:
        agent: a ManiSkill agent with ``tcp_pose`` and ``is_grasping`` (the Panda).
        objects (Sequence[Actor]): the objects, each batched over the sub-envs.
        reach (float): the distance beyond which no grasp is possible. Defaults to
            :data:`GRASP_REACH`.
    """
    tcp = agent.tcp_pose.p
    out = torch.zeros(tcp.shape[0], len(objects), dtype=torch.bool, device=tcp.device)
    for i, obj in enumerate(objects):
        near = torch.linalg.norm(obj.pose.p - tcp, dim=1) <= reach
        if bool(near.any()):
            out[:, i] = agent.is_grasping(obj) & near
    return out
