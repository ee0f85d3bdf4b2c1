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
flow, as a camera's cloud of that state would show them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jraph
import numpy as np

from ffan_jax.geometry import carry_on_triangles, closest_on_triangles, grid_triangles
from ffan_jax.sim.cloth import Camera
from ffan_jax.sim.observe import CloudConfig, depth_to_cloud

__all__ = ["camera_sample", "surface_flow", "surface_samples"]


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
