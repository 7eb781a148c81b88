"""Scripted and motion-planning experts that produce demonstrations for the sbp-rl tasks."""

from sbp_rl.envs.experts._result import ExpertResult
from sbp_rl.envs.experts.out_of_view_pick import plan_base_path, solve_out_of_view_pick
from sbp_rl.envs.experts.sequential_pick_place import solve_sequential_pick_place
from sbp_rl.envs.experts.tabletop_reach import solve_tabletop_reach

__all__ = [
    "ExpertResult",
    "plan_base_path",
    "solve_out_of_view_pick",
    "solve_sequential_pick_place",
    "solve_tabletop_reach",
]
