"""Rigid alignment from flow correspondences: a vmappable, jit-compiled RANSAC."""

from ffan_jax.align.ransac import (
    RansacConfig,
    RansacResult,
    fit_rigid,
    ransac_align,
    sample_triples,
    score_hypotheses,
    transform_points,
)

__all__ = [
    "RansacConfig",
    "RansacResult",
    "fit_rigid",
    "ransac_align",
    "sample_triples",
    "score_hypotheses",
    "transform_points",
]
