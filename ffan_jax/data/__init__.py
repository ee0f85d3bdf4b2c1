"""Data: the fold-dataset generator (`generate`, its actions in `actions`) and loader, shards,
validation and the cache paths of datasets and runs (`cache`); procedural folds drawn in JAX
(`procedural`); the evaluation goal sets (`goals`); the grid-symmetry relabelling of goals
(`symmetry`); the simulator stability sweep (`stability`); and their benchmarks."""

from ffan_jax.data.goals import GOAL_SETS, GoalSet, build_goal_sets, load_goal_set

__all__ = ["GOAL_SETS", "GoalSet", "build_goal_sets", "load_goal_set"]
