"""Geometry of the square cloth grid and its point clouds: the bottom layer of the package.

Everything here is a pure function of arrays; of the rest of `ffan_jax` it imports only
`errors`:

- the vertex grid: `grid_symmetries` (the 8 relabelings of the index square), `corner_ij`,
  `corner_ids` and `inner_corner_ids`;
- maps in the table plane: `rotation_2d`, `rotation_z`, `rotate_vectors`, `map_xy` and
  `rotate_xy` (about a centre, then a translation), and `apply_planar`;
- rigid fits: `planar_kabsch` (a rotation about z and an xy translation) and `fit_rigid`
  (weighted 3D Kabsch, or its in-plane form);
- the mesh's surface: `grid_triangles`, and `closest_on_triangles` with `carry_on_triangles`,
  which find the material under a point (its triangle and barycentric weights) and where that
  material is in another state of the mesh;
- `check_clouds`, the one input check of the metrics, RANSAC and the policies, with one
  coordinate limit, `MAX_COORD`.

Vertex k = i * grid + j of a grid x grid cloth; corners are listed in the order x-y-, x-y+,
x+y-, x+y+. The rotations take NumPy arrays to NumPy arrays (float64 stays float64) and JAX
arrays to JAX arrays (jit- and vmap-safe).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ffan_jax.errors import InputError, InputTypeError

__all__ = [
    "MAX_COORD",
    "apply_planar",
    "carry_on_triangles",
    "check_clouds",
    "closest_on_triangles",
    "corner_ids",
    "corner_ij",
    "fit_rigid",
    "grid_symmetries",
    "grid_triangles",
    "inner_corner_ids",
    "map_xy",
    "planar_kabsch",
    "rotate_vectors",
    "rotate_xy",
    "rotation_2d",
    "rotation_z",
]

# Larger coordinates (in metres) are input errors, and their squares overflow float32.
MAX_COORD = 1e4


# ------------------------------------------------------------------------------ the grid
@functools.lru_cache(maxsize=16)
def grid_symmetries(grid: int) -> np.ndarray:
    """(8, N) int32: perm[s, k] is the vertex that takes label k under grid symmetry s.

    Vertex k = i * grid + j. The 8 maps are the rotations and mirrors of the index square.
    """
    if grid < 2:
        raise InputError(f"grid must be >= 2, got {grid}")
    n = grid
    i, j = np.divmod(np.arange(n * n), n)
    r = n - 1
    maps = [
        (i, j),
        (r - i, j),
        (i, r - j),
        (r - i, r - j),
        (j, i),
        (r - j, i),
        (j, r - i),
        (r - j, r - i),
    ]
    return np.stack([a * n + b for a, b in maps]).astype(np.int32)


def corner_ij(grid: int) -> np.ndarray:
    """(4, 2) grid indices (i, j) of the corners x-y-, x-y+, x+y-, x+y+."""
    r = grid - 1
    return np.array([[0, 0], [0, r], [r, 0], [r, r]])


def corner_ids(grid: int) -> np.ndarray:
    """(4,) vertex ids of the corners x-y-, x-y+, x+y-, x+y+."""
    ij = corner_ij(grid)
    return ij[:, 0] * grid + ij[:, 1]


def inner_corner_ids(grid: int) -> np.ndarray:
    """(4,) vertex ids one step in from each corner along both axes (the vertex a gripper on a
    corner patch holds best), in the order of `corner_ids`."""
    ij = corner_ij(grid)
    ij = ij + np.where(ij == 0, 1, -1)
    return ij[:, 0] * grid + ij[:, 1]


def grid_triangles(grid: int) -> np.ndarray:
    """(2 (g-1)^2, 3) int32 triangles of a g x g vertex grid (vertex k = i * g + j)."""
    i, j = np.meshgrid(np.arange(grid - 1), np.arange(grid - 1), indexing="ij")
    a = (i * grid + j).ravel()
    b, c, d = a + 1, a + grid, a + grid + 1
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int32)


# ------------------------------------------------------------------------------ rotations
def _xp(x):
    return np if isinstance(x, np.ndarray | float | int | np.floating) else jnp


def rotation_2d(theta):
    """The 2 x 2 rotation by theta (radians), NumPy for a NumPy or Python angle, else JAX."""
    xp = _xp(theta)
    c, s = xp.cos(theta), xp.sin(theta)
    return xp.array([[c, -s], [s, c]])


def rotation_z(theta):
    """The 3 x 3 rotation by theta about z, as a JAX array (theta may be traced or batched:
    a (M,) theta gives (M, 3, 3))."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    rows = [jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)]
    return jnp.stack(rows, -2)


def rotate_vectors(v, theta):
    """v (..., 2) turned by theta about the origin, written out per component (NumPy in, NumPy
    out; else JAX)."""
    xp = _xp(v)
    c, s = xp.cos(theta), xp.sin(theta)
    return xp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def map_xy(x, m, centre, t=None):
    """x (..., N, 3) mapped in the table plane by the 2 x 2 matrix m about `centre` (..., 2),
    then moved by t (2,) when given; z is unchanged. NumPy in, NumPy out (a copy); else JAX."""
    xy = (x[..., :2] - centre) @ m.T + centre
    if t is not None:
        xy = xy + t
    if isinstance(x, np.ndarray):
        out = x.copy()
        out[..., :2] = xy
        return out
    return jnp.concatenate([xy, x[..., 2:]], axis=-1)


def rotate_xy(x, theta, centre, t=None):
    """x (..., N, 3) turned in the table plane by theta (radians) about `centre`, then moved by
    t (2,) when given (`map_xy` with `rotation_2d(theta)`)."""
    return map_xy(x, rotation_2d(theta), centre, t)


def apply_planar(theta, t, x):
    """x (N, 3) turned by theta about the origin, then moved by t (2,): the motion that
    `planar_kabsch` returns."""
    return jnp.concatenate([rotate_vectors(x[:, :2], theta) + t, x[:, 2:]], axis=-1)


# ------------------------------------------------------------------------------ rigid fits
def _planar_angle(h):
    """The least-squares rotation angle about z of a cross-covariance h (at least 2 x 2)."""
    return jnp.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])


def planar_kabsch(src: jax.Array, dst: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Least-squares rotation about z and xy translation taking src (N, 3) onto dst (N, 3).

    Returns (theta, t) with t of shape (2,): dst_xy ~ R(theta) src_xy + t.
    """
    ms, md = src[:, :2].mean(0), dst[:, :2].mean(0)
    s, d = src[:, :2] - ms, dst[:, :2] - md  # (N, 2)
    h = jnp.einsum("ni,nj->ij", s, d)  # (2, 2) cross-covariance
    theta = _planar_angle(h)
    c, sn = jnp.cos(theta), jnp.sin(theta)
    rot = jnp.array([[c, -sn], [sn, c]])
    return theta, md - rot @ ms


def fit_rigid(src, dst, weights=None, in_plane: bool = False):
    """Weighted least-squares rigid motion src (N, 3) -> dst (N, 3): (R (3, 3), t (3,)).

    Kabsch with the reflection fixed; the planar form fits a rotation about z and a 3D
    translation. Zero total weight gives the identity.
    """
    w = jnp.ones(src.shape[0], src.dtype) if weights is None else weights.astype(src.dtype)
    tot = jnp.sum(w)
    wn = w / jnp.maximum(tot, 1e-12)
    ms, md = jnp.sum(wn[:, None] * src, 0), jnp.sum(wn[:, None] * dst, 0)  # (3,)
    s, d = src - ms, dst - md
    h = jnp.sum((wn[:, None] * s)[:, :, None] * d[:, None, :], 0)  # (3, 3) cross-covariance
    if in_plane:
        theta = _planar_angle(h)
        c, sn = jnp.cos(theta), jnp.sin(theta)
        rot = jnp.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]], src.dtype)
    else:
        u, _, vt = jnp.linalg.svd(h)
        sign = jnp.sign(jnp.linalg.det(vt.T @ u.T))
        sign = jnp.where(sign == 0, 1.0, sign)
        rot = vt.T @ jnp.diag(jnp.array([1.0, 1.0, 1.0], src.dtype).at[2].set(sign)) @ u.T
    rot = jnp.where(tot > 0, rot, jnp.eye(3, dtype=src.dtype))
    t = jnp.where(tot > 0, md - rot @ ms, jnp.zeros(3, src.dtype))
    return rot, t


# ------------------------------------------------------------------------------ the surface
def closest_on_triangles(points: np.ndarray, verts: np.ndarray, triangles: np.ndarray):
    """The nearest point of a triangle mesh to each of `points` (M, 3): (triangle ids (M,),
    barycentric weights (M, 3) of that nearest point, distances (M,)). NumPy, float64; M x T
    work, chunked over the points."""
    p = np.asarray(points, np.float64)
    a, b, c = (np.asarray(verts, np.float64)[triangles[:, k]] for k in range(3))  # (T, 3)
    ab, ac = b - a, c - a
    tri_out = np.zeros(len(p), np.int64)
    w_out = np.zeros((len(p), 3))
    d_out = np.zeros(len(p))
    for lo in range(0, len(p), 256):
        q = p[lo : lo + 256, None, :]  # (m, 1, 3)
        w = _barycentric_closest(q - a, ab, ac)  # (m, T, 3)
        near = w[..., :1] * a + w[..., 1:2] * b + w[..., 2:] * c
        d = np.linalg.norm(near - q, axis=-1)  # (m, T)
        t = np.argmin(d, axis=1)
        rows = np.arange(len(t))
        tri_out[lo : lo + 256], w_out[lo : lo + 256] = t, w[rows, t]
        d_out[lo : lo + 256] = d[rows, t]
    return tri_out, w_out, d_out


def _barycentric_closest(ap, ab, ac):
    """Barycentric weights (..., 3) of the point of each triangle (a, a + ab, a + ac) nearest
    to a + ap: the projection onto its plane, or onto its nearest edge when outside."""
    d00, d01, d11 = (ab * ab).sum(-1), (ab * ac).sum(-1), (ac * ac).sum(-1)
    d20, d21 = (ap * ab).sum(-1), (ap * ac).sum(-1)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-18)
    v, w = (d11 * d20 - d01 * d21) / den, (d00 * d21 - d01 * d20) / den
    inside = (v >= 0) & (w >= 0) & (v + w <= 1)
    out = np.stack([1 - v - w, v, w], -1)
    # Outside: the nearest point of the three edges (clamped projections), the closest kept.
    best = None
    for e0, e1 in ((0, 1), (0, 2), (1, 2)):
        p0 = (0.0, ab, ac)[e0]
        p1 = (0.0, ab, ac)[e1]
        edge = p1 - p0
        t = np.clip(((ap - p0) * edge).sum(-1) / np.maximum((edge * edge).sum(-1), 1e-18), 0, 1)
        wts = np.zeros(out.shape)
        wts[..., e0] = 1 - t
        wts[..., e1] += t
        near = wts[..., 1:2] * ab + wts[..., 2:] * ac
        dist = ((near - ap) ** 2).sum(-1)
        if best is None:
            best, best_w = dist, wts
        else:
            take = dist < best
            best = np.where(take, dist, best)
            best_w = np.where(take[..., None], wts, best_w)
    return np.where(inside[..., None], out, best_w)


def carry_on_triangles(triangles, tri, weights, verts) -> np.ndarray:
    """Where the material at (triangle ids `tri`, barycentric `weights`) lies in the mesh state
    `verts` (N, 3): (M, 3)."""
    v = np.asarray(verts, np.float64)[triangles[tri]]  # (M, 3 corners, 3)
    return np.einsum("mk,mkd->md", weights, v)


# ------------------------------------------------------------------------------ input check
def check_clouds(min_points: int = 1, floating: bool = True, **clouds) -> None:
    """Raise on point clouds that the metrics, RANSAC or a policy cannot use.

    clouds: two or more (N, 3) arrays by name, e.g. `check_clouds(3, obs=obs, goal=goal)`.
    Shapes (all equal, (N, 3), N >= min_points) and, with `floating`, dtypes (TypeError) are
    checked always, at trace time under jit; NaN/inf and coordinates beyond +-MAX_COORD only
    when the arrays are concrete, since a traced value cannot be inspected.
    """
    names = list(clouds)
    shapes = [jnp.shape(x) for x in clouds.values()]
    both = " and ".join(names)
    if any(len(s) != 2 or s[-1] != 3 or s != shapes[0] for s in shapes):
        raise InputError(
            f"{both} must both be (N, 3), got {' and '.join(str(tuple(s)) for s in shapes)}"
        )
    n = shapes[0][0]
    if n < min_points:
        empty = " (the point clouds are empty)" if n == 0 else ""
        raise InputError(f"{both} need at least {min_points} points, got N={n}{empty}")
    for name, x in clouds.items():
        if floating and not jnp.issubdtype(jnp.result_type(x), jnp.floating):
            raise InputTypeError(f"{name} must be floating point, got {jnp.result_type(x)}")
    for name, x in clouds.items():
        if isinstance(x, jax.core.Tracer):
            continue
        # A NumPy check: an eager jnp reduction would cost extra dispatches per call.
        arr = np.asarray(x)
        if not np.isfinite(arr).all():
            raise InputError(f"{name} contains NaN or inf")
        if np.abs(arr).max() > MAX_COORD:
            raise InputError(
                f"{name} has coordinates beyond +-{MAX_COORD:g} m (their squares overflow "
                "float32): not a cloth on a table"
            )
