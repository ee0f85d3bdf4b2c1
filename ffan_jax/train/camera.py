"""3DFlowNet on camera clouds (issue 17, in progress): a train step whose samples are drawn in the
step as a camera would see them, with no mesh given to the network.

Each sample is a procedural fold (`ffan_jax.data.procedural`), its observation and goal states
seen from above (`ffan_jax.data.camera.surface_samples`: the top surface, `n_obs` and `n_goal`
points, each cloud in its own random order), each cloud on its own k-nearest-neighbour graph
(`ffan_jax.models.graphs`), and the label each observed point's exact flow. The loss is the
mean end-point error over the observed points.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from ffan_jax.data.camera import surface_samples
from ffan_jax.data.procedural import ProceduralConfig, procedural_samples
from ffan_jax.models.graphs import batch_neighbour_graph

__all__ = ["CameraSamples", "camera_batch", "camera_flow_error", "make_camera_flownet_step"]


@dataclasses.dataclass(frozen=True)
class CameraSamples:
    """How camera-like samples are drawn (a static argument under jit)."""

    grid: int = 25
    n_obs: int = 512
    n_goal: int = 512
    k: int = 8
    procedural: ProceduralConfig = ProceduralConfig()


def camera_batch(keys: jax.Array, flat: jax.Array, cfg: CameraSamples) -> dict:
    """One camera sample per key (B, 2): {"obs" (B, n_obs, 3), "obs_mask", "flow", "goal"
    (B, n_goal, 3), "goal_mask"}."""
    k_fold, k_obs, k_goal = (
        jax.vmap(lambda k, i=i: jax.random.fold_in(k, i))(keys) for i in range(3)
    )
    obs_mesh, goal_mesh = procedural_samples(k_fold, flat, cfg.grid, cfg.procedural)

    def one(ko, kg, om, gm):
        o, f, m = surface_samples(ko, om, gm, cfg.grid, cfg.n_obs)
        g, _, gmask = surface_samples(kg, gm, gm, cfg.grid, cfg.n_goal)
        return o, f, m, g, gmask

    o, f, m, g, gm = jax.vmap(one)(k_obs, k_goal, obs_mesh, goal_mesh)
    return {"obs": o, "flow": f, "obs_mask": m, "goal": g, "goal_mask": gm}


def _predict(model, b: dict, k: int):
    go = batch_neighbour_graph(b["obs"], b["obs_mask"], k)
    gg = batch_neighbour_graph(b["goal"], b["goal_mask"], k)
    om, gm = b["obs_mask"].astype(jnp.float32), b["goal_mask"].astype(jnp.float32)
    return model(go, b["obs"], b["goal"], om, gg, gm)


def camera_flow_error(model, b: dict, k: int) -> jax.Array:
    """Mean end-point error (mm) over the observed points of a camera batch."""
    err = jnp.linalg.norm(_predict(model, b, k) - b["flow"], axis=-1)
    m = b["obs_mask"].astype(jnp.float32)
    return 1000.0 * jnp.sum(err * m) / jnp.maximum(jnp.sum(m), 1.0)


def make_camera_flownet_step(graphdef, tx, flat, cfg: CameraSamples, batch_size: int):
    """step(params, opt_state, key) -> (params, opt_state, {"loss", "flow_error_mm"}), jitted:
    a fresh camera batch from `key`, one Adam (or any optax) update."""
    flat = jnp.asarray(flat, jnp.float32)

    @jax.jit
    def step(params, opt_state, key):
        batch = camera_batch(jax.random.split(key, batch_size), flat, cfg)

        def loss_fn(p):
            err = camera_flow_error(nnx.merge(graphdef, p), batch, cfg.k)
            return err / 1000.0, err

        (loss, err), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, {"loss": loss, "flow_error_mm": err}

    return step
