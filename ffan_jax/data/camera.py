"""Camera samples: what a model trained on camera input sees and learns, made from the
simulator's states without giving the model the mesh.

The observation and the goal are clouds from the top camera (`ffan_jax.sim.observe`), of their
own sizes and orders. The label of an observed point is its flow: where the cloth material
under it is in the goal state, minus the point. That material is found on the observation's
mesh (the nearest point of its triangles, `geometry.closest_on_triangles`) and carried, by its
barycentric weights, to the goal state's mesh (`geometry.carry_on_triangles`). The goal cloud is
only the model's input, so what the goal's top layer hides does not matter.
"""

from __future__ import annotations

import numpy as np

from ffan_jax.geometry import carry_on_triangles, closest_on_triangles, grid_triangles
from ffan_jax.sim.cloth import Camera
from ffan_jax.sim.observe import CloudConfig, depth_to_cloud

__all__ = ["camera_sample", "surface_flow"]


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
