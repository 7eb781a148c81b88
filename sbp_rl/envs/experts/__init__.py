"""Scripted and motion-planning experts that produce demonstrations for the sbp-rl tasks."""

from sbp_rl.envs.experts._result import ExpertResult
from sbp_rl.envs.experts.sequential_pick_place import solve_sequential_pick_place

__all__ = ["ExpertResult", "solve_sequential_pick_place"]
