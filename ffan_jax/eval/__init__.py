"""Evaluation: the fold metrics (`metrics`), closed-loop evaluation in the simulator
(`closed_loop`, several sets and methods in `suite`), its outputs (`report`), and the policy and
scaling benchmarks (`bench`, `scaling`)."""

from ffan_jax.eval.metrics import aligned_distance, particle_distance

__all__ = ["aligned_distance", "particle_distance"]
