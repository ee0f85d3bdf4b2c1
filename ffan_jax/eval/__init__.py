"""Evaluation: metrics now; closed-loop evaluation arrives with the policy."""

from ffan_jax.eval.metrics import aligned_distance, particle_distance

__all__ = ["aligned_distance", "particle_distance"]
