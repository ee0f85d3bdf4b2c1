"""Data: evaluation goal sets now; the fold-dataset generator and loader follow (issue 3)."""

from ffan_jax.data.goals import GOAL_SETS, GoalSet, build_goal_sets, load_goal_set

__all__ = ["GOAL_SETS", "GoalSet", "build_goal_sets", "load_goal_set"]
