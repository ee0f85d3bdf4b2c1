"""RANSAC alignment on flow correspondences (paper section III-C), as one pure JAX function.

Given points p (N, 3) and flow f (N, 3), each of M hypotheses samples three distinct valid
points, fits the rigid motion taking them to p + f in closed form, and counts the points with
||R p + t - (p + f)|| < eps. The best hypothesis is refit on its inliers (Kabsch by SVD, or its
planar form) and its inliers recounted, `refit_iters` times.

How it stays fast on a CPU (docs/alignment.md, "RANSAC"):
- Hypotheses are fitted in closed form (a triangle frame, or a 2D cross-covariance angle), not
  by a batched 3x3 SVD, which XLA sends to LAPACK one matrix at a time.
- The residual and the compare are one fused XLA loop per chunk of hypotheses (`lax.map` over
  chunks of 256), so no (M, N) array is written at once. XLA still writes each chunk's compare
  block before reducing it, so that block is int8, counted in groups of 16 and then in int32. An
  expanded form as a (M, 16) x (16, N) matmul was slower in development probes (3.4 against
  2.1-2.5 ms, docs/alignment.md): the matmul's output round-trips through memory first.

Degenerate samples (a source or target triangle of area under `min_area`, which covers
coincident and collinear points) score -1 and never win; if every sample is degenerate, or
fewer than 3 points are valid, the result has `valid = False`, the identity transform and no
inliers, never NaN. Under `jit`, non-finite points are treated as invalid; called eagerly,
`ransac_align` raises on them instead.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ffan_jax.errors import InputError
from ffan_jax.geometry import check_clouds, fit_rigid

__all__ = [
    "RansacConfig",
    "RansacResult",
    "ransac_align",
    "sample_triples",
    "score_hypotheses",
    "transform_points",
]


@dataclasses.dataclass(frozen=True)
class RansacConfig:
    hypotheses: int = 4096  # M
    eps: float = 0.01  # m, inlier threshold on ||T p - (p + f)||
    refit_iters: int = 2  # refits on the inliers of the best hypothesis
    chunk: int = 256  # hypotheses scored per block
    in_plane: bool = False  # rotation about the vertical axis only (plus a 3D translation)
    min_area: float = 1e-5  # m^2; smaller sample triangles are degenerate (a 0.29 m cloth: 0.04)

    def __post_init__(self):
        if self.hypotheses < 1 or self.chunk < 1 or self.refit_iters < 0:
            raise InputError(f"bad RansacConfig {self}: need hypotheses, chunk >= 1, refits >= 0")
        if not self.eps > 0 or not self.min_area >= 0:
            raise InputError(f"bad RansacConfig {self}: need eps > 0 and min_area >= 0")


class RansacResult(NamedTuple):
    rotation: jax.Array  # (3, 3): p + f ~ rotation @ p + translation
    translation: jax.Array  # (3,)
    inliers: jax.Array  # (N,) bool
    score: jax.Array  # () int32, the number of inliers
    valid: jax.Array  # () bool, False when no non-degenerate hypothesis exists


def transform_points(rotation: jax.Array, translation: jax.Array, x: jax.Array) -> jax.Array:
    """x (N, 3) -> R x + t, row-wise."""
    return x @ rotation.T + translation


# ---------------------------------------------------------------------------- sampling
def sample_triples(key: jax.Array, valid: jax.Array, m: int) -> jax.Array:
    """(m, 3) int32 indices of three distinct valid points per hypothesis.

    Ranks are drawn among the n valid points (i in [0, n), j in [0, n - 1), k in [0, n - 2),
    each shifted past the ones already taken), then mapped to point indices. With n < 3 the
    triples repeat points; callers treat that as invalid.
    """
    n_pts = valid.shape[0]
    n = jnp.sum(valid.astype(jnp.int32))
    u = jax.random.uniform(key, (m, 3))
    sizes = jnp.maximum(jnp.stack([n, n - 1, n - 2]), 1).astype(jnp.float32)  # (3,)
    r = jnp.minimum((u * sizes).astype(jnp.int32), sizes.astype(jnp.int32) - 1)  # (m, 3)
    i, j, k = r[:, 0], r[:, 1], r[:, 2]
    j = j + (j >= i)
    lo, hi = jnp.minimum(i, j), jnp.maximum(i, j)
    k = k + (k >= lo)
    k = k + (k >= hi)
    (index,) = jnp.nonzero(valid, size=n_pts, fill_value=0)  # valid ranks -> point indices
    return index[jnp.stack([i, j, k], -1)].astype(jnp.int32)


# ---------------------------------------------------------------------------- fits
def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _frame(a, b, c):
    """Orthonormal frame of triangles a, b, c (3-tuples of (M,) components): columns e1, e2, e3
    as 3-tuples, and twice the triangle areas (M,)."""
    u = tuple(b[i] - a[i] for i in range(3))
    v = tuple(c[i] - a[i] for i in range(3))
    n = _cross(u, v)
    area2 = jnp.sqrt(n[0] ** 2 + n[1] ** 2 + n[2] ** 2)
    inv_u = 1.0 / jnp.maximum(jnp.sqrt(u[0] ** 2 + u[1] ** 2 + u[2] ** 2), 1e-12)
    inv_n = 1.0 / jnp.maximum(area2, 1e-12)
    e1 = tuple(x * inv_u for x in u)
    e3 = tuple(x * inv_n for x in n)
    return (e1, _cross(e3, e1), e3), area2


def _fit_three(src, dst, in_plane: bool, min_area: float):
    """Closed-form fits of (M, 3, 3) point triples src -> dst: (R (M, 3, 3), t (M, 3), ok (M,)).

    Written on (M,) components throughout, so that XLA fuses the whole fit into a few loops;
    as (M, 3) array ops it was about 4x slower in a development probe (per-op dispatch).
    """
    s = [[src[:, k, i] for i in range(3)] for k in range(3)]  # s[k][i]: point k, coordinate i
    d = [[dst[:, k, i] for i in range(3)] for k in range(3)]
    ms = [(s[0][i] + s[1][i] + s[2][i]) / 3.0 for i in range(3)]
    md = [(d[0][i] + d[1][i] + d[2][i]) / 3.0 for i in range(3)]
    if in_plane:
        sc = [[s[k][i] - ms[i] for i in range(2)] for k in range(3)]  # centred xy
        dc = [[d[k][i] - md[i] for i in range(2)] for k in range(3)]
        cross = sum(sc[k][0] * dc[k][1] - sc[k][1] * dc[k][0] for k in range(3))
        dot = sum(sc[k][0] * dc[k][0] + sc[k][1] * dc[k][1] for k in range(3))
        inv = 1.0 / jnp.maximum(jnp.sqrt(cross**2 + dot**2), 1e-30)
        c, sn = dot * inv, cross * inv  # cos, sin of the 2D Kabsch angle
        z, o = jnp.zeros_like(c), jnp.ones_like(c)
        rows = ((c, -sn, z), (sn, c, z), (z, z, o))
        # The xy triangle must be well spread for the angle to be defined.
        e1 = [sc[1][i] - sc[0][i] for i in range(2)]
        e2 = [sc[2][i] - sc[0][i] for i in range(2)]
        ok = jnp.abs(e1[0] * e2[1] - e1[1] * e2[0]) > 2 * min_area
    else:
        fs, area_s = _frame(*s)
        fd, area_d = _frame(*d)
        # R = F_d F_s^T: R_ij = sum_k fd_k[i] fs_k[j].
        rows = tuple(
            tuple(sum(fd[k][i] * fs[k][j] for k in range(3)) for j in range(3)) for i in range(3)
        )
        ok = (area_s > 2 * min_area) & (area_d > 2 * min_area)
    t = [md[i] - sum(rows[i][j] * ms[j] for j in range(3)) for i in range(3)]
    rot = jnp.stack([jnp.stack(r, -1) for r in rows], -2)  # (M, 3, 3)
    return rot, jnp.stack(t, -1), ok


# ---------------------------------------------------------------------------- scoring
def score_hypotheses(
    rot, t, p, q, valid, eps: float, chunk: int = 256, in_plane: bool = False
) -> jax.Array:
    """Inlier counts (M,) int32 of hypotheses rot (M, 3, 3), t (M, 3) on p -> q (N, 3).

    Written as scalar-coefficient broadcasts so that XLA fuses the residual, the compare and
    the count of one (chunk, N) block into a single loop, with no (M, N) array in memory.
    in_plane=True assumes rotations about z (R[2] = e_z, R[:2, 2] = 0) and skips those terms.
    """
    m = rot.shape[0]
    chunk = min(chunk, m)
    pad = -m % chunk
    rot = jnp.pad(rot, ((0, pad), (0, 0), (0, 0)))
    t = jnp.pad(t, ((0, pad), (0, 0)))
    # Invalid points are moved out of reach, so the count needs no mask; N is padded to a
    # multiple of 16 with such points for the two-stage count below.
    q = jnp.where(valid[:, None], q, 1e6)
    n_pad = -p.shape[0] % 16
    p = jnp.pad(p, ((0, n_pad), (0, 0)))
    q = jnp.pad(q, ((0, n_pad), (0, 0)), constant_values=1e6)
    pt, qt = p.T, q.T  # (3, N): contiguous rows per coordinate
    dz = (pt[2] - qt[2])[None]  # (1, N), the in-plane z residual before translation
    eps2 = jnp.float32(eps) ** 2

    def block(args):
        r, tb = args  # (C, 3, 3), (C, 3)
        acc = 0.0
        for i in range(2 if in_plane else 3):  # residual component i of R p + t - q, (C, N)
            d = r[:, i, 0:1] * pt[0][None] + r[:, i, 1:2] * pt[1][None]
            if not in_plane:
                d = d + r[:, i, 2:3] * pt[2][None]
            d = d + (tb[:, i : i + 1] - qt[i][None])
            acc = acc + d * d
        if in_plane:
            acc = acc + (dz + tb[:, 2:3]) ** 2
        # XLA writes the compare block before reducing it; as int8, counted in groups of 16
        # (at most 16, so int8 holds it) and then in int32, that block is 4x smaller than an
        # int32 one: measured 1.5x faster than a plain int32 or float count.
        hit = (acc < eps2).astype(jnp.int8).reshape(acc.shape[0], -1, 16)  # (C, N / 16, 16)
        return jnp.sum(jnp.sum(hit, -1, dtype=jnp.int8).astype(jnp.int32), -1)  # (C,)

    counts = jax.lax.map(block, (rot.reshape(-1, chunk, 3, 3), t.reshape(-1, chunk, 3)))
    return counts.reshape(-1)[:m]


def _inliers(rot, t, p, q, valid, eps):
    r = sum(p[:, j, None] * rot[None, :, j] for j in range(3)) + t - q  # R p + t - q, (N, 3)
    return (jnp.sum(r * r, -1) < eps**2) & valid


# ---------------------------------------------------------------------------- RANSAC
def _ransac(points, flow, key, mask, cfg: RansacConfig) -> RansacResult:
    p = points.astype(jnp.float32)
    q = p + flow.astype(jnp.float32)
    valid = jnp.all(jnp.isfinite(p), -1) & jnp.all(jnp.isfinite(q), -1)
    if mask is not None:
        valid = valid & (mask > 0)
    n_valid = jnp.sum(valid.astype(jnp.int32))
    # Work in a frame centred on the valid points; zero out the rest so nothing is NaN.
    p = jnp.where(valid[:, None], p, 0.0)
    q = jnp.where(valid[:, None], q, 0.0)
    c = jnp.sum(p, 0) / jnp.maximum(n_valid, 1)
    pc, qc = jnp.where(valid[:, None], p - c, 0.0), jnp.where(valid[:, None], q - c, 0.0)

    idx = sample_triples(key, valid, cfg.hypotheses)  # (M, 3)
    rot, t, ok = _fit_three(pc[idx], qc[idx], cfg.in_plane, cfg.min_area)
    ok = ok & (n_valid >= 3)
    rot = jnp.where(ok[:, None, None], rot, jnp.eye(3))
    t = jnp.where(ok[:, None], t, 0.0)
    counts = score_hypotheses(rot, t, pc, qc, valid, cfg.eps, cfg.chunk, cfg.in_plane)
    counts = jnp.where(ok, counts, -1)
    best = jnp.argmax(counts)
    r_best, t_best = rot[best], t[best]
    inl = _inliers(r_best, t_best, pc, qc, valid, cfg.eps)

    def refit(carry):
        r0, t0, in0 = carry
        r1, t1 = fit_rigid(pc, qc, in0.astype(jnp.float32), cfg.in_plane)
        in1 = _inliers(r1, t1, pc, qc, valid, cfg.eps)
        # The least-squares refit is kept unless it collapses (under 3 inliers): a refit may
        # trade a few marginal inliers for a better fit, so "never lose inliers" is wrong.
        keep = jnp.sum(in1) >= 3
        return (
            jnp.where(keep, r1, r0),
            jnp.where(keep, t1, t0),
            jnp.where(keep, in1, in0),
        )

    carry = (r_best, t_best, inl)
    for _ in range(cfg.refit_iters):  # a few static steps: cheaper unrolled than a while loop
        carry = refit(carry)
    r_fin, t_fin, inl = carry
    found = counts[best] >= 0
    r_fin = jnp.where(found, r_fin, jnp.eye(3))
    t_fin = jnp.where(found, t_fin, 0.0)
    inl = inl & found
    # Back to the caller's frame: q = R (p - c) + t' + c.
    t_world = t_fin + c - r_fin @ c
    return RansacResult(r_fin, t_world, inl, jnp.sum(inl.astype(jnp.int32)), found)


_ransac_jit = jax.jit(_ransac, static_argnames=("cfg",))


def ransac_align(
    points,
    flow,
    key: jax.Array,
    cfg: RansacConfig = RansacConfig(),
    mask=None,
) -> RansacResult:
    """Estimate the rigid motion T with p + f ~ T p from correspondences (see module docstring).

    points, flow (N, 3); mask (N,) optional, 0 for points to ignore; key a PRNG key; cfg static.
    Jit-compiled; vmap it over scenes, or call it inside a larger jitted program.
    """
    p, f = jnp.asarray(points), jnp.asarray(flow)
    check_clouds(3, points=p, flow=f)
    if mask is not None and jnp.shape(mask) != p.shape[:1]:
        raise InputError(f"mask must be ({p.shape[0]},), got {jnp.shape(mask)}")
    return _ransac_jit(p, f, key, None if mask is None else jnp.asarray(mask), cfg)
