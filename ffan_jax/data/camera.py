"""Camera samples: what a model trained on camera input sees and learns, made from the
simulator's states without giving the model the mesh.

The observation and the goal are clouds from the top camera (`ffan_jax.sim.observe`), of their
own sizes and orders. The label of an observed point is its flow: where the cloth material
under it is in the goal state, minus the point. That material is found on the observation's
mesh (the nearest point of its triangles, `geometry.closest_on_triangles`) and carried, by its
barycentric weights, to the goal state's mesh (`geometry.carry_on_triangles`). The goal cloud is
only the model's input, so what the goal's top layer hides does not matter.

`surface_samples` is the same in JAX, for training inside the step on any mesh state (the
procedural folds' included) with no renderer: points drawn on the mesh's triangles, those under
another layer dropped (a z-buffer on cells of `cell` metres), `n` kept, each with its exact
flow, as a camera's cloud of that state would show them. `pixel_samples` is the camera's own
sampling: one point per pixel of the cloth (the top one of its column), so a cloud's size grows
with the cloth's visible area as a depth image's does, then at most `n` kept.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jraph
import numpy as np

from ffan_jax.errors import InputError
from ffan_jax.geometry import carry_on_triangles, closest_on_triangles, grid_triangles
from ffan_jax.sim.cloth import Camera, ClothConfig
from ffan_jax.sim.observe import CloudConfig, depth_to_cloud, farthest_masked

__all__ = ["KEEPS", "camera_sample", "pixel_samples", "surface_flow", "surface_samples"]

KEEPS = ("random", "fps")  # how `pixel_samples` keeps n of its pixels


def surface_flow(points: np.ndarray, obs_mesh: np.ndarray, goal_mesh: np.ndarray, grid: int):
    """(flow (M, 3) float32, distance (M,) of each point from the observation's mesh): the
    flow label of observed points (see the module docstring)."""
    tri = grid_triangles(grid)
    t, w, dist = closest_on_triangles(points, obs_mesh, tri)
    flow = carry_on_triangles(tri, t, w, goal_mesh) - np.asarray(points, np.float64)
    return flow.astype(np.float32), dist


def camera_sample(
    obs_depth: np.ndarray,
    goal_depth: np.ndarray,
    obs_mesh: np.ndarray,
    goal_mesh: np.ndarray,
    camera: Camera,
    grid: int,
    cfg: CloudConfig = CloudConfig(),
    *,
    surface_offset: float = 0.0,
    rng: np.random.Generator | None = None,
) -> dict:
    """One camera sample from the two states' depth images and meshes: {"obs" (M_o, 3),
    "goal" (M_g, 3), "flow" (M_o, 3), "surface_mm" (M_o,) each observed point's distance from
    the mesh}. `surface_offset` and `rng` as for `depth_to_cloud`."""
    obs = depth_to_cloud(obs_depth, camera, cfg, surface_offset=surface_offset, rng=rng)
    goal = depth_to_cloud(goal_depth, camera, cfg, surface_offset=surface_offset, rng=rng)
    flow, dist = surface_flow(obs, obs_mesh, goal_mesh, grid)
    return {"obs": obs, "goal": goal, "flow": flow, "surface_mm": 1000.0 * dist}


def surface_samples(
    key: jax.Array,
    mesh: jax.Array,
    goal_mesh: jax.Array,
    grid: int,
    n: int,
    *,
    cell: float = 0.008,
    layer: float = 0.003,
    draws: int = 4096,
):
    """The top surface of the mesh state `mesh` (grid^2, 3) as a camera would see it, in JAX:
    (points (n, 3), flow (n, 3) to the state `goal_mesh`, mask (n,) of real points).

    max(`draws`, 4 n) points are drawn uniformly over the triangles (enough that every cell of
    the cloth holds a few, so each column's top is found); a point more than `layer` below the
    highest point of its `cell` x `cell` column is hidden and dropped; n of the rest are kept at
    random (mask False where fewer remain).
    """
    tri = jnp.asarray(grid_triangles(grid))
    m = max(draws, 4 * n)
    k_tri, k_uv, k_pick = jax.random.split(key, 3)
    t = jax.random.randint(k_tri, (m,), 0, tri.shape[0])
    u = jax.random.uniform(k_uv, (m, 2))
    su = jnp.sqrt(u[:, 0])
    w = jnp.stack([1 - su, su * (1 - u[:, 1]), su * u[:, 1]], -1)  # uniform on a triangle
    corners = mesh[tri[t]]  # (m, 3, 3)
    pts = jnp.einsum("mk,mkd->md", w, corners)
    flow = jnp.einsum("mk,mkd->md", w, goal_mesh[tri[t]]) - pts
    side = 64  # columns per axis, over +-side * cell / 2 around the cloud's centre
    ij = jnp.clip(jnp.floor((pts[:, :2] - pts[:, :2].mean(0)) / cell + side / 2), 0, side - 1)
    col = (ij[:, 0] * side + ij[:, 1]).astype(jnp.int32)
    top = jraph.segment_max(pts[:, 2], col, num_segments=side * side)
    seen = pts[:, 2] >= top[col] - layer
    score = jnp.where(seen, jax.random.uniform(k_pick, (m,)), -1.0)
    _, keep = jax.lax.top_k(score, n)
    return pts[keep], flow[keep], seen[keep]


def pixel_samples(
    key: jax.Array,
    mesh: jax.Array,
    goal_mesh: jax.Array,
    grid: int,
    n: int,
    *,
    pixel: float = 0.0084,
    side: int | None = None,
    reach: int | None = None,
    keep: str = "random",
):
    """The mesh state `mesh` (grid^2, 3) as a top depth camera's cloud, in JAX: (points (n, 3),
    flow (n, 3) to the state `goal_mesh`, mask (n,) of real points).

    The mesh is ray-cast from above at the centres of square pixels of `pixel` m (the default
    is the 64 px top camera's footprint on the table, 8.4 mm), the grid shifted by a random
    sub-pixel offset: each pixel's point is where its vertical ray meets the highest triangle
    over it, as a depth image returns the top surface, so folded layers hide what is under them
    and the cloud's size follows the visible area. A point's flow is exact (its barycentric
    weights on that triangle, carried to the goal state). When more than `n` pixels see cloth,
    `n` of them are kept: at random (`keep="random"`), or by farthest-point sampling from the
    point nearest the centroid (`keep="fps"`, what the camera path does, `observe`).

    Each triangle is tested against the (2 `reach` + 1)^2 pixels around its centroid's
    (default: enough for the simulator's cloth, `ClothConfig.side`, stretched by 10%, on this
    grid); `side` pixels per axis cover the cloth around its centroid (default: 0.67 m, 80 of
    the 8.4 mm pixels).
    """
    if keep not in KEEPS:
        raise InputError(f"keep must be one of {KEEPS}, got {keep!r}")
    if side is None:
        side = int(np.ceil(80 * 0.0084 / pixel - 1e-6))
    if reach is None:
        # A corner of a right triangle of legs h lies within (2/3) sqrt(2) h of its centroid.
        h = ClothConfig().side / (grid - 1)
        reach = int(np.ceil(1.1 * (2 / 3) * np.sqrt(2) * h / pixel + 0.5))
    tri = jnp.asarray(grid_triangles(grid))  # (T, 3)
    k_off, k_pick = jax.random.split(key)
    origin = jax.random.uniform(k_off, (2,)) * pixel
    corners = mesh[tri]  # (T, 3, 3)
    base = jnp.floor((corners[:, :, :2].mean(1) - origin) / pixel)  # (T, 2) centroid's pixel
    r = jnp.arange(-reach, reach + 1)
    d = jnp.stack(jnp.meshgrid(r, r, indexing="ij"), -1).reshape(-1, 2)  # (D, 2)
    ij = base[:, None, :] + d[None]  # (T, D, 2)
    centre = origin + (ij + 0.5) * pixel
    # Barycentric weights of each pixel centre in its triangle's projection on the table.
    a, b, c = (corners[:, i, None, :2] for i in range(3))  # (T, 1, 2) each
    e1, e2, q = b - a, c - a, centre - a
    det = e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]  # (T, 1)
    ok_det = jnp.abs(det) > 1e-9  # a triangle seen edge-on covers no pixel
    det = jnp.where(ok_det, det, 1.0)
    w1 = (q[..., 0] * e2[..., 1] - q[..., 1] * e2[..., 0]) / det
    w2 = (e1[..., 0] * q[..., 1] - e1[..., 1] * q[..., 0]) / det
    w = jnp.stack([1.0 - w1 - w2, w1, w2], -1)  # (T, D, 3)
    inside = ok_det & jnp.all(w >= -1e-6, -1)
    w = w.reshape(-1, 3)
    t = jnp.repeat(jnp.arange(tri.shape[0]), d.shape[0])
    pts = jnp.einsum("mk,mkd->md", w, corners[t])
    flow = jnp.einsum("mk,mkd->md", w, goal_mesh[tri][t]) - pts
    centre_px = jnp.floor((mesh[:, :2].mean(0) - origin) / pixel) - side // 2
    rel = ij.reshape(-1, 2) - centre_px
    inside = inside.reshape(-1) & jnp.all((rel >= 0) & (rel < side), -1)
    cells = side * side
    pid = jnp.where(inside, rel[:, 0] * side + rel[:, 1], cells).astype(jnp.int32)
    z = jnp.where(inside, pts[:, 2], -jnp.inf)
    top = jraph.segment_max(z, pid, num_segments=cells + 1)
    m = pts.shape[0]
    cand = jnp.where(inside & (z >= top[pid]), jnp.arange(m), m)
    winner = jraph.segment_min(cand, pid, num_segments=cells + 1)[:cells]
    seen = winner < m
    score = jnp.where(seen, jax.random.uniform(k_pick, (cells,)), -1.0)
    if keep == "fps":
        # The seen pixels first (at most `cap`, enough for the cloth stretched by 10%), then n
        # of them by farthest-point sampling, as the camera path keeps its 1,000.
        cap = min(cells, int(np.ceil(1.25 * (ClothConfig().side / pixel) ** 2)) + n)
        _, cand = jax.lax.top_k(score, cap)
        c_real = seen[cand]
        c_pts = jnp.where(c_real[:, None], pts[jnp.where(c_real, winner[cand], 0)], 0.0)
        idx = farthest_masked(c_pts, c_real, n)
        kept = cand[idx]
        real = seen[kept] & (jnp.arange(n) < jnp.sum(c_real))
    else:
        _, kept = jax.lax.top_k(score, n)
        real = seen[kept]
    sel = jnp.where(real, winner[kept], 0)
    return (
        jnp.where(real[:, None], pts[sel], 0.0),
        jnp.where(real[:, None], flow[sel], 0.0),
        real,
    )
