"""In-plane registration of two clouds of one shape, without correspondences: a jit- and
vmap-safe refinement of a rigid alignment that is already close (a few degrees).

The policy uses it after RANSAC: the FlowNet's flow to the goal aligned so far gives the shape
the cloth would take, `obs + flow`, in the observation's frame, and `shape_align_in_plane`
registers that predicted shape to the aligned goal. It needs no index correspondence, only that
the predicted shape resembles the goal's, so it corrects the small residual rotations that a
FlowNet trained on aligned pairs cannot see in its own flow.

Nearest-neighbour ICP does not work here: both clouds are the same dense mesh lattice, so at
any pose within a cell every point finds a near neighbour and the fit snaps to the lattice
(measured: a 4 deg offset "refined" to 0.2 deg). The score used instead is the Gaussian kernel
correlation of the two clouds, sum_ij exp(-|x_i - y_j|^2 / (4 sigma^2)), with sigma about the
mesh spacing: inside the cloth it is flat, so only the outline and the layers decide. It is
maximised over a coarse then a fine grid of angles about the source's centroid moved onto the
target's, with a parabolic fit around each best angle.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ffan_jax.errors import InputError
from ffan_jax.geometry import rotation_z

__all__ = [
    "chamfer_distance",
    "cloud_spacing",
    "kernel_correlation",
    "kernel_field",
    "shape_align_in_plane",
    "top_layer",
]


def kernel_correlation(
    x: jax.Array,
    y: jax.Array,
    sigma: float,
    weights: jax.Array | None = None,
    y_mask: jax.Array | None = None,
) -> jax.Array:
    """sum_ij w_i exp(-|x_i - y_j|^2 / (4 sigma^2)) / (sum_i w_i M), x (N, 3), y (M, 3), and
    weights w (N,) on x's points (default all 1); `y_mask` (M,), optional: y's real points (M
    their count)."""
    d2 = jnp.sum(x * x, -1)[:, None] - 2.0 * x @ y.T + jnp.sum(y * y, -1)[None, :]
    g = jnp.exp(-jnp.maximum(d2, 0.0) / (4.0 * sigma * sigma))
    if y_mask is None:
        k = jnp.mean(g, axis=1)  # (N,)
    else:
        ym = jnp.asarray(y_mask, g.dtype)
        k = jnp.sum(g * ym[None, :], axis=1) / jnp.maximum(jnp.sum(ym), 1.0)
    if weights is None:
        return jnp.mean(k)
    return jnp.sum(weights * k) / jnp.maximum(jnp.sum(weights), 1e-12)


def chamfer_distance(
    x: jax.Array,
    y: jax.Array,
    x_mask: jax.Array | None = None,
    y_mask: jax.Array | None = None,
    tolerance: float | jax.Array = 0.0,
) -> jax.Array:
    """The symmetric Chamfer distance of x (N, 3) and y (M, 3): the mean, over both clouds, of
    each point's distance to the other cloud's nearest point (m), half from each side. Unlike
    `kernel_correlation` it grows with how far off the unmatched parts lie, so it tells a
    predicted shape that misses part of a goal from one that covers it. In float32 it is exact
    to about 0.01 mm (the expanded |x - y|^2). `x_mask` (N,) and `y_mask` (M,), optional: the
    real points of padded clouds (the others neither count nor are matched). `tolerance` (m):
    each nearest distance counts as max(d - tolerance, 0), so that two samplings of one surface
    at spacing h (a camera cloud and a goal cloud turned off its pixel lattice) score about 0
    with a tolerance of about h / 2, as two copies of one lattice do."""
    d2 = jnp.sum(x * x, -1)[:, None] - 2.0 * x @ y.T + jnp.sum(y * y, -1)[None, :]
    d = jnp.sqrt(jnp.maximum(d2, 0.0))
    if not (isinstance(tolerance, (int, float)) and tolerance == 0.0):
        d = jnp.maximum(d - tolerance, 0.0)
    if x_mask is None and y_mask is None:
        return 0.5 * (jnp.mean(jnp.min(d, axis=1)) + jnp.mean(jnp.min(d, axis=0)))
    xm = jnp.ones(x.shape[0], bool) if x_mask is None else jnp.asarray(x_mask, bool)
    ym = jnp.ones(y.shape[0], bool) if y_mask is None else jnp.asarray(y_mask, bool)
    d = jnp.where(xm[:, None] & ym[None, :], d, jnp.inf)
    to_y = jnp.sum(jnp.where(xm, jnp.min(d, axis=1), 0.0)) / jnp.maximum(jnp.sum(xm), 1)
    to_x = jnp.sum(jnp.where(ym, jnp.min(d, axis=0), 0.0)) / jnp.maximum(jnp.sum(ym), 1)
    return 0.5 * (to_y + to_x)


# The heights of `kernel_field`'s nodes: five across the clouds' heights, read by cubic
# interpolation (the kernel is wider than a few stacked layers of cloth, so that is close:
# with 128 nodes a side, within 0.5% of the exact sum on a bunched fold 4 cm tall,
# tests/test_policy.py).
_FIELD_Z_NODES = 5


def kernel_field(
    dst: jax.Array,
    sigma: float,
    nodes: int,
    radius: jax.Array,
    z_range: tuple[jax.Array, jax.Array],
    dst_mask: jax.Array | None = None,
):
    """`kernel_correlation` against a fixed cloud `dst` (M, 3), by its kernel field sampled on a
    grid: f(p) = sum_j exp(-|p - y_j|^2 / (4 sigma^2)) / M on `nodes` x `nodes` nodes in the
    plane, spanning the disc of `radius` (m) about the origin widened by three kernel widths,
    at five heights across `z_range` (lo, hi), read at any point by bilinear interpolation in
    the plane (`jax.scipy.ndimage.map_coordinates`) and cubic in height. The kernel is
    separable, so the field is one matrix product, M x nodes^2 x 5 terms, after which each
    point read costs a few lookups instead of M terms: scoring many turns of one source cloud
    becomes cheap (`shape_align_in_plane(grid=)`). Its error is that of the interpolation: at
    128 nodes, within 0.5% of the exact sum on a bunched 10 x 10 mesh (tests/test_policy.py)
    and about 0.1% on clouds as dense as the camera's. Returns corr(x (N, 3), weights (N,) |
    None) -> the correlation, as `kernel_correlation`'s; points outside the grid read 0."""
    if nodes < 8 or sigma <= 0.0:
        raise InputError(f"kernel_field needs nodes >= 8 and sigma > 0, got {nodes}, {sigma}")
    if jnp.ndim(dst) != 2 or jnp.shape(dst)[-1] != 3:
        raise InputError(f"dst must be (M, 3), got {jnp.shape(dst)}")
    dm = jnp.ones(dst.shape[0], dst.dtype) if dst_mask is None else jnp.asarray(dst_mask, dst.dtype)
    half = radius + 3.0 * jnp.sqrt(2.0) * sigma
    cell = 2.0 * half / (nodes - 1)
    xs = -half + cell * jnp.arange(nodes, dtype=dst.dtype)
    nz = _FIELD_Z_NODES
    lo, hi = z_range
    dz = jnp.maximum((hi - lo) / (nz - 1), 1e-6)
    zs = lo + dz * jnp.arange(nz, dtype=dst.dtype)
    inv = 1.0 / (4.0 * sigma * sigma)
    gx = jnp.exp(-((xs[:, None] - dst[None, :, 0]) ** 2) * inv) * dm[None, :]  # (A, M)
    gy = jnp.exp(-((xs[:, None] - dst[None, :, 1]) ** 2) * inv)
    gz = jnp.exp(-((zs[:, None] - dst[None, :, 2]) ** 2) * inv)  # (Z, M)
    zx = (gz[:, None, :] * gx[None, :, :]).reshape(nz * nodes, -1)
    field = (zx @ gy.T).reshape(nz, nodes, nodes) / jnp.maximum(jnp.sum(dm), 1.0)

    def corr(x: jax.Array, weights: jax.Array | None = None) -> jax.Array:
        coords = [(x[:, 0] + half) / cell, (x[:, 1] + half) / cell]
        by_height = jax.vmap(
            lambda f: jax.scipy.ndimage.map_coordinates(f, coords, order=1, mode="constant")
        )(field)  # (Z, N)
        # Cubic (4-node Lagrange) interpolation in height.
        u = jnp.clip((x[:, 2] - lo) / dz, 0.0, nz - 1.0)
        i0 = jnp.clip(jnp.floor(u).astype(jnp.int32) - 1, 0, nz - 4)
        t = u - i0
        basis = jnp.stack(
            [
                -(t - 1.0) * (t - 2.0) * (t - 3.0) / 6.0,
                t * (t - 2.0) * (t - 3.0) / 2.0,
                -t * (t - 1.0) * (t - 3.0) / 2.0,
                t * (t - 1.0) * (t - 2.0) / 6.0,
            ]
        )  # (4, N)
        rows = i0[None, :] + jnp.arange(4)[:, None]
        k = jnp.sum(basis * jnp.take_along_axis(by_height, rows, axis=0), axis=0)
        if weights is None:
            return jnp.mean(k)
        return jnp.sum(weights * k) / jnp.maximum(jnp.sum(weights), 1e-12)

    return corr


def _best_angle(s0, d0, angles, sigma, weights=None, d_mask=None, corr=None):
    """The angle of `angles` (a uniform grid) maximising the kernel correlation (or `corr`,
    a `kernel_field`'s), refined by a parabola through the best and its neighbours."""
    n = angles.shape[0]
    if corr is None:
        scores = jax.vmap(
            lambda a: kernel_correlation(s0 @ rotation_z(a).T, d0, sigma, weights, d_mask)
        )(angles)
    else:
        scores = jax.vmap(lambda a: corr(s0 @ rotation_z(a).T, weights))(angles)
    i = jnp.clip(jnp.argmax(scores), 1, n - 2)
    lo, mid, hi = scores[i - 1], scores[i], scores[i + 1]
    denom = lo - 2.0 * mid + hi
    shift = jnp.where(denom < 0, 0.5 * (lo - hi) / jnp.where(denom < 0, denom, -1.0), 0.0)
    return angles[i] + jnp.clip(shift, -1.0, 1.0) * (angles[1] - angles[0])


def _masked_mean(x: jax.Array, mask: jax.Array | None) -> jax.Array:
    if mask is None:
        return x.mean(0)
    m = jnp.asarray(mask, x.dtype)
    return jnp.sum(x * m[:, None], 0) / jnp.maximum(jnp.sum(m), 1.0)


def shape_align_in_plane(
    src: jax.Array,
    dst: jax.Array,
    max_deg: float = 8.0,
    steps: int = 17,
    sigma: float = 0.01,
    weights: jax.Array | None = None,
    src_mask: jax.Array | None = None,
    dst_mask: jax.Array | None = None,
    grid: int = 0,
) -> tuple[jax.Array, jax.Array]:
    """(R (3, 3), t (3,)) with dst ~ R src + t, R a rotation about z by at most `max_deg`:
    src's centroid goes onto dst's, and the angle maximises `kernel_correlation`, first over
    `steps` angles in [-max_deg, max_deg], then over 9 angles within one coarse step of the best
    (each refined by a parabola). src (N, 3) and dst (M, 3) need not correspond point by point.
    `weights` (N,) weigh src's points in the correlation only (the centroids stay unweighted).
    `src_mask` (N,) and `dst_mask` (M,), optional: the real points of padded clouds (the others
    count in neither the centroids nor the correlation). `grid` > 0: the correlation is read
    from dst's `kernel_field` on that many nodes a side, built once for all the angles (N x M
    terms per angle otherwise: 0, exact)."""
    if steps < 3 or max_deg <= 0.0 or sigma <= 0.0:
        raise InputError(
            f"need steps >= 3, max_deg > 0 and sigma > 0, got {steps}, {max_deg}, {sigma}"
        )
    if grid != 0 and grid < 8:
        raise InputError(f"grid must be 0 (exact) or at least 8 nodes, got {grid}")
    cs, cd = _masked_mean(src, src_mask), _masked_mean(dst, dst_mask)
    s0, d0 = src - cs, dst - cd
    if src_mask is not None:
        sm = jnp.asarray(src_mask, src.dtype)
        weights = sm if weights is None else weights * sm
    corr = None
    if grid:
        # The field spans every real point of both clouds (a turn about the origin keeps each
        # source point's distance from it) and both clouds' heights.
        s_real = jnp.ones(src.shape[0], bool) if src_mask is None else jnp.asarray(src_mask, bool)
        d_real = jnp.ones(dst.shape[0], bool) if dst_mask is None else jnp.asarray(dst_mask, bool)
        radius = jnp.maximum(
            jnp.max(jnp.where(s_real, jnp.linalg.norm(s0[:, :2], axis=-1), 0.0)),
            jnp.max(jnp.where(d_real, jnp.linalg.norm(d0[:, :2], axis=-1), 0.0)),
        )
        z = jnp.concatenate([s0[:, 2], d0[:, 2]])
        real = jnp.concatenate([s_real, d_real])
        z_range = (jnp.min(jnp.where(real, z, jnp.inf)), jnp.max(jnp.where(real, z, -jnp.inf)))
        corr = kernel_field(d0, sigma, grid, radius, z_range, dst_mask)
    coarse = jnp.deg2rad(jnp.linspace(-max_deg, max_deg, steps)).astype(src.dtype)
    a0 = _best_angle(s0, d0, coarse, sigma, weights, dst_mask, corr)
    fine = a0 + jnp.linspace(-1.0, 1.0, 9).astype(src.dtype) * (coarse[1] - coarse[0])
    angle = _best_angle(s0, d0, fine, sigma, weights, dst_mask, corr)
    rot = rotation_z(angle).astype(src.dtype)
    return rot, cd - rot @ cs


def cloud_spacing(points: jax.Array, mask: jax.Array) -> jax.Array:
    """The median, over a padded cloud's real points, of each one's distance to its nearest
    other real point (m): the cloud's sampling spacing."""
    d2 = jnp.sum((points[:, None] - points[None]) ** 2, -1)
    ok = mask[None, :] & mask[:, None] & ~jnp.eye(points.shape[0], dtype=bool)
    nearest = jnp.sqrt(jnp.min(jnp.where(ok, d2, jnp.inf), axis=1))
    return jnp.nanmedian(jnp.where(mask, nearest, jnp.nan))


def top_layer(points: jax.Array, mask: jax.Array, radius: float, height: float) -> jax.Array:
    """(N,) bool: the real points of a cloud (N, 3) that a camera straight above would see,
    those with no other real point within `radius` of them in the plane lying more than
    `height` above them. A predicted shape obs + flow holds the cloth's hidden layers too; a
    camera goal shows only its top one."""
    d2 = jnp.sum((points[:, None, :2] - points[None, :, :2]) ** 2, -1)
    above = (points[None, :, 2] - points[:, None, 2]) > height
    covered = jnp.any((d2 < radius * radius) & above & mask[None, :], axis=1)
    return mask & ~covered
