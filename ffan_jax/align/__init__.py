"""Rigid alignment: a vmappable, jit-compiled RANSAC on flow correspondences, and an in-plane
shape registration without correspondences that refines it (`shape`), and the RANSAC benchmark
against Open3D (`bench`). The rigid fits themselves are `ffan_jax.geometry`'s."""

from ffan_jax.align.ransac import (
    RansacConfig,
    RansacResult,
    ransac_align,
    sample_triples,
    score_hypotheses,
    transform_points,
)
from ffan_jax.align.shape import (
    chamfer_distance,
    kernel_correlation,
    kernel_field,
    shape_align_in_plane,
)

__all__ = [
    "RansacConfig",
    "RansacResult",
    "chamfer_distance",
    "kernel_correlation",
    "kernel_field",
    "ransac_align",
    "sample_triples",
    "score_hypotheses",
    "shape_align_in_plane",
    "transform_points",
]
