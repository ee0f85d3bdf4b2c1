"""3DFlowNet on camera clouds (issue 17): train steps whose samples are drawn in the step as a
camera would see them, with no mesh given to the network, and the `camera_flownet` stage.

Each sample is a procedural fold (`ffan_jax.data.procedural`) or a simulator sample, its
observation and goal states seen from above (`CameraSamples.sampler`: "pixels",
`ffan_jax.data.camera.pixel_samples`, the top camera's own sampling, one point per pixel of
the visible cloth; or "surface", `surface_samples`, `n_obs` and `n_goal` points at random on the
top surface), each cloud in its own random order and on its own k-nearest-neighbour graph
(`ffan_jax.models.graphs`), and the label each observed point's exact flow. The loss is the
mean end-point error over the observed points, each weighted by 1 + `flow_weight` x its flow
over the sample's largest (`flow_weights`; 0, plain mean, by default). Validation also gives
the error at each sample's point of largest flow (`top_flow_error_mm`), where a fold's pick is.

The `camera_flownet` stage (registered in `ffan_jax.checkpoints.STAGES` and here in
`ffan_jax.train.stages.STEPS`) trains FFAN's FlowNet so, usually from the mesh-trained
`flownet` (`init`), and validates it on the simulator data's validation pairs seen as camera
clouds, next to zero flow. Its config section adds `camera` (the `CameraSamples` fields but
`grid`) to a FlowNet stage's fields; `experiments/camera.py` is the experiment.

The `camera_picknet` stage trains both PickNets on the simulator data's samples seen as camera
clouds, usually from the mesh-trained `picknet` (`init`), on the frozen `camera_flownet`'s flow
between the two clouds (`flow_input: "predicted"`, or the exact flow, "gt"). A pick's label is
Gaussian around the grasped vertex's position over the observed points (FFN's loss, taking
the better of the two arm orders), and PickNet2 is conditioned on the observed point nearest
the first grasp, as the policy conditions it on its first pick, an observed point.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from ffan_jax.data.camera import KEEPS, pixel_samples, surface_samples
from ffan_jax.data.procedural import ProceduralConfig, procedural_config, procedural_samples
from ffan_jax.errors import InputError
from ffan_jax.geometry import rotation_z
from ffan_jax.models.graphs import batch_neighbour_graph
from ffan_jax.models.picknet import picknet1_features, picknet2_features
from ffan_jax.train.batches import augment_goals, procedural_mix
from ffan_jax.train.losses import pick_accuracies, pick_loss_at
from ffan_jax.train.parallel import data_parallel_grads, make_sgd_step
from ffan_jax.train.stages import StageContext, StageSteps, register_steps

__all__ = [
    "SAMPLERS",
    "CameraSamples",
    "camera_batch",
    "camera_clouds",
    "camera_flow_error",
    "camera_samples_config",
    "flow_weights",
    "make_camera_flownet_step",
    "point_errors",
    "thin_mask",
    "top_flow_error",
]

SAMPLERS = ("surface", "pixels")


@dataclasses.dataclass(frozen=True)
class CameraSamples:
    """How camera-like samples are drawn (a static argument under jit)."""

    grid: int = 25
    n_obs: int = 512
    n_goal: int = 512
    k: int = 8
    procedural: ProceduralConfig = ProceduralConfig()
    sampler: str = "surface"  # or "pixels" (`SAMPLERS`)
    pixel: float = 0.0084  # m: the "pixels" sampler's pixel on the table
    keep: str = "random"  # how the "pixels" sampler keeps n_obs / n_goal: or "fps" (`KEEPS`)
    # > 0: each cloud keeps a random count of its points, log-uniform in [min_points, all], so
    # the network learns sparser clouds too (the camera policy's search on `search_points`).
    min_points: int = 0
    # True: the goal is seen by a camera turned about the vertical by a random angle (the
    # "pixels" sampler's lattice turned about the goal's centroid, the points turned back), as
    # a goal that the policy's fit turned onto the observation is: its points off the
    # observation's pixel lattice. False: both clouds on lattices of the same orientation.
    goal_turn: bool = False

    def __post_init__(self):
        if self.sampler not in SAMPLERS:
            raise InputError(f"camera sampler must be one of {SAMPLERS}, got {self.sampler!r}")
        if min(self.n_obs, self.n_goal) < self.k + 1 or self.k < 1:
            raise InputError(
                f"need k >= 1 and n_obs, n_goal > k, got k={self.k}, n_obs={self.n_obs}, "
                f"n_goal={self.n_goal}"
            )
        if self.keep not in KEEPS:
            raise InputError(f"camera keep must be one of {KEEPS}, got {self.keep!r}")
        if not isinstance(self.goal_turn, bool):
            raise InputError(f"camera goal_turn must be true or false, got {self.goal_turn!r}")
        if not self.pixel > 0.0:
            raise InputError(f"camera pixel must be > 0 m, got {self.pixel}")
        if self.min_points and not self.k < self.min_points <= min(self.n_obs, self.n_goal):
            raise InputError(
                f"camera min_points must be 0 or in (k, min(n_obs, n_goal)] = ({self.k}, "
                f"{min(self.n_obs, self.n_goal)}], got {self.min_points}"
            )


def thin_mask(
    key: jax.Array, mask: jax.Array, min_points: int, max_points: int | None = None
) -> jax.Array:
    """A random subset of a cloud's real points (mask (N,)): a count log-uniform in
    [min_points, max_points] (default: all of them; at most all), each real point as likely."""
    real = jnp.sum(mask)
    top = real if max_points is None else jnp.minimum(real, max_points)
    k_count, k_rank = jax.random.split(key)
    lo = jnp.log(jnp.maximum(jnp.minimum(min_points, top), 1).astype(jnp.float32))
    hi = jnp.log(jnp.maximum(top, 1).astype(jnp.float32))
    count = jnp.round(jnp.exp(lo + (hi - lo) * jax.random.uniform(k_count)))
    score = jnp.where(mask, jax.random.uniform(k_rank, mask.shape), 2.0)
    rank = jnp.argsort(jnp.argsort(score))
    return mask & (rank < count)


def camera_clouds(keys: jax.Array, obs_mesh, goal_mesh, cfg: CameraSamples) -> dict:
    """Mesh states (B, N, 3) seen as camera clouds, one key per sample (B, 2): {"obs" (B,
    n_obs, 3), "obs_mask", "flow", "goal" (B, n_goal, 3), "goal_mask"}."""
    k_obs, k_goal = (jax.vmap(lambda k, i=i: jax.random.fold_in(k, i))(keys) for i in (1, 2))
    if cfg.sampler == "pixels":

        def sample(key, m, g, n):
            return pixel_samples(key, m, g, cfg.grid, n, pixel=cfg.pixel, keep=cfg.keep)
    else:

        def sample(key, m, g, n):
            return surface_samples(key, m, g, cfg.grid, n)

    def one(ko, kg, om, gm):
        o, f, m = sample(ko, om, gm, cfg.n_obs)
        if cfg.goal_turn:  # the goal's camera turned by a: the state turned by -a, seen, back
            rot = rotation_z(jax.random.uniform(jax.random.fold_in(kg, 5), (), maxval=2 * jnp.pi))
            c = jnp.zeros(3).at[:2].set(jnp.mean(gm[:, :2], 0))
            turned = (gm - c) @ rot + c  # row-wise R^T (x - c) + c
            g, _, gmask = sample(kg, turned, turned, cfg.n_goal)
            g = (g - c) @ rot.T + c
        else:
            g, _, gmask = sample(kg, gm, gm, cfg.n_goal)
        if cfg.min_points:
            m = thin_mask(jax.random.fold_in(ko, 3), m, cfg.min_points)
            gmask = thin_mask(jax.random.fold_in(kg, 3), gmask, cfg.min_points)
        return o, f, m, g, gmask

    o, f, m, g, gm = jax.vmap(one)(k_obs, k_goal, obs_mesh, goal_mesh)
    return {"obs": o, "flow": f, "obs_mask": m, "goal": g, "goal_mask": gm}


def camera_batch(keys: jax.Array, flat: jax.Array, cfg: CameraSamples) -> dict:
    """One camera sample per key (B, 2): {"obs" (B, n_obs, 3), "obs_mask", "flow", "goal"
    (B, n_goal, 3), "goal_mask"}."""
    k_fold = jax.vmap(lambda k: jax.random.fold_in(k, 0))(keys)
    obs_mesh, goal_mesh = procedural_samples(k_fold, flat, cfg.grid, cfg.procedural)
    return camera_clouds(keys, obs_mesh, goal_mesh, cfg)


def _predict(model, b: dict, k: int):
    go = batch_neighbour_graph(b["obs"], b["obs_mask"], k)
    gg = batch_neighbour_graph(b["goal"], b["goal_mask"], k)
    om, gm = b["obs_mask"].astype(jnp.float32), b["goal_mask"].astype(jnp.float32)
    return model(go, b["obs"], b["goal"], om, gg, gm)


def point_errors(model, b: dict, k: int) -> jax.Array:
    """End-point error (B, N), m, of each point of a camera batch (0 where padded)."""
    d = _predict(model, b, k) - b["flow"]
    # sqrt(|d|^2 + eps): a padded point's d is 0, where the norm's gradient is NaN.
    return jnp.sqrt(jnp.sum(d * d, -1) + 1e-12) * b["obs_mask"]


def camera_flow_error(model, b: dict, k: int, sample_mask=None) -> jax.Array:
    """Mean end-point error (mm) over the observed points of a camera batch (of the samples
    where `sample_mask` (B,) is 1, when given)."""
    return _point_mean(point_errors(model, b, k), b, sample_mask)


def flow_weights(b: dict, flow_weight: float) -> jax.Array:
    """Loss weights (B, N): 1 + flow_weight x |flow| / the sample's largest |flow|, so the
    point that moves most (a fold's pick, where the policy's place comes from) counts
    1 + flow_weight times a still one."""
    mag = jnp.linalg.norm(b["flow"], axis=-1) * b["obs_mask"]
    return 1.0 + flow_weight * mag / jnp.maximum(jnp.max(mag, -1, keepdims=True), 1e-6)


def top_flow_error(e: jax.Array, b: dict, sample_mask=None) -> jax.Array:
    """Mean (mm) over samples of e (B, N) at each sample's observed point of largest flow."""
    mag = jnp.where(b["obs_mask"], jnp.linalg.norm(b["flow"], axis=-1), -1.0)
    at = jnp.take_along_axis(e, jnp.argmax(mag, -1)[:, None], -1)[:, 0]
    sm = jnp.ones_like(at) if sample_mask is None else sample_mask
    return 1000.0 * jnp.sum(at * sm) / jnp.maximum(jnp.sum(sm), 1.0)


def _point_mean(x, b: dict, sample_mask=None, weight=None) -> jax.Array:
    """1000 x the mean of x (B, N) over the real observed points (of the real samples),
    weighted by `weight` (B, N) when given."""
    m = b["obs_mask"].astype(jnp.float32)
    if weight is not None:
        m = m * weight
    if sample_mask is not None:
        m = m * sample_mask[:, None]
    return 1000.0 * jnp.sum(x * m) / jnp.maximum(jnp.sum(m), 1.0)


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


# ---------------------------------------------------------------------------- the stage
_CAMERA_FIELDS = ("n_obs", "n_goal", "k", "sampler", "pixel", "keep", "min_points", "goal_turn")


def camera_samples_config(scfg: dict, grid: int) -> CameraSamples:
    """The `CameraSamples` of a camera stage's config section (its `camera` fields and
    `procedural.generator`); unknown fields are an error."""
    cam = dict(scfg.get("camera", {}))
    unknown = sorted(set(cam) - set(_CAMERA_FIELDS))
    if unknown:
        raise InputError(f"unknown camera field(s) {unknown}; known: {list(_CAMERA_FIELDS)}")
    gen = procedural_config((scfg.get("procedural") or {}).get("generator"))
    return CameraSamples(grid=grid, procedural=gen, **cam)


def _check_camera_stage(scfg: dict) -> None:
    if not scfg.get("procedural"):
        raise InputError(
            "a camera FlowNet stage draws its folds in the step: it needs a procedural section"
        )
    w = scfg.get("flow_weight", 0.0)
    if not (isinstance(w, (int, float)) and w >= 0.0):
        raise InputError(f"flow_weight must be a number >= 0, got {w!r}")
    camera_samples_config(scfg, 25)


def _camera_flownet_steps(ctx: StageContext):
    scfg = ctx.cfg[ctx.stage]
    cam = camera_samples_config(scfg, ctx.grid)
    flat, gd = ctx.flat, ctx.graphdef

    aug = scfg.get("augment", {"rotate": False})
    weight = float(scfg.get("flow_weight", 0.0))

    def loss_fn(params, graph, batch, keys):
        del graph  # each cloud gets its own neighbour graph
        batch = procedural_mix(batch, keys, flat, ctx.grid, cam.procedural)
        # `augment` (as a mesh FlowNet stage's): the goal state turned and moved rigidly first,
        # so both its cloud and the observed points' flows follow it.
        goal, _ = augment_goals(batch, keys, ctx.grid, aug)
        b = camera_clouds(keys, batch["obs"], goal, cam)
        e = point_errors(nnx.merge(gd, params), b, cam.k)
        err = _point_mean(e, b)
        # `flow_weight`: the points that move most weigh more (the mean error is still shown).
        loss = err / 1000.0
        if weight:
            loss = _point_mean(e, b, weight=flow_weights(b, weight)) / 1000.0
        return loss, {"loss": loss, "flow_error_mm": err}

    step = make_sgd_step(data_parallel_grads(loss_fn, ctx.mesh), ctx.tx)

    @jax.jit
    def evaluate(params, graph, batch, key):
        # The validation split's simulator pairs, seen as camera clouds (a fixed key per batch).
        del graph
        keys = jax.random.split(key, batch["obs"].shape[0])
        b = camera_clouds(keys, batch["obs"], batch["goal"], dataclasses.replace(cam, min_points=0))
        sm = batch["mask"].astype(jnp.float32)
        model = nnx.merge(gd, params)
        e = point_errors(model, b, cam.k)
        err = _point_mean(e, b, sm)
        zero = _point_mean(jnp.linalg.norm(b["flow"], axis=-1), b, sm)
        out = {"loss": err / 1000.0, "flow_error_mm": err, "zero_flow_mm": zero}
        # At each sample's point of largest flow (where a fold's pick is), next to zero flow's.
        out["top_flow_error_mm"] = top_flow_error(e, b, sm)
        out["top_zero_flow_mm"] = top_flow_error(jnp.linalg.norm(b["flow"], axis=-1), b, sm)
        if cam.min_points:  # also on clouds of exactly min_points points each (where they have)
            n = cam.min_points

            def thin(k, m):
                return thin_mask(jax.random.fold_in(k, 4), m, n, n)

            sparse = {
                **b,
                "obs_mask": jax.vmap(thin)(keys, b["obs_mask"]),
                "goal_mask": jax.vmap(thin)(keys, b["goal_mask"]),
            }
            out[f"flow_error_{n}_points_mm"] = camera_flow_error(model, sparse, cam.k, sm)
            out[f"zero_flow_{n}_points_mm"] = _point_mean(
                jnp.linalg.norm(b["flow"], axis=-1), sparse, sm
            )
        return out

    return step, evaluate


register_steps("camera_flownet", StageSteps(_camera_flownet_steps, check=_check_camera_stage))
# The camera policy's alignment FlowNet: camera_flownet fine-tuned on near-aligned goals.
register_steps("camera_align_flownet", StageSteps(_camera_flownet_steps, check=_check_camera_stage))
# The camera policy's second-pass FlowNet, when it has its own (e.g. with a local refinement).
register_steps("camera_final_flownet", StageSteps(_camera_flownet_steps, check=_check_camera_stage))


def _nearest_seen(cloud, mask, points):
    """The observed point (B, 3) of each cloud nearest each of points (B, 3)."""
    d = jnp.sum((cloud - points[:, None]) ** 2, -1)
    i = jnp.argmin(jnp.where(mask, d, jnp.inf), -1)
    return cloud[jnp.arange(cloud.shape[0]), i]


def _check_camera_picknet(scfg: dict) -> None:
    if scfg.get("flow_input", "predicted") not in ("predicted", "gt"):
        raise InputError(f"flow_input must be 'predicted' or 'gt', got {scfg['flow_input']!r}")
    for key in ("procedural", "scene_turn_deg", "scene_maps"):
        if key in scfg:
            raise InputError(f"camera_picknet.{key} is not supported (the mesh picknet's)")
    camera_samples_config(scfg, 25)


def _camera_picknet_steps(ctx: StageContext):
    scfg = ctx.cfg[ctx.stage]
    cam = camera_samples_config(scfg, ctx.grid)
    gd, sg = ctx.graphdef, scfg["gaussian_sigma"]
    flow_fn = None
    if ctx.flownet is not None:
        fgd, fparams = nnx.split(ctx.flownet)

        def flow_fn(b):
            return jax.lax.stop_gradient(_predict(nnx.merge(fgd, fparams), b, cam.k))

    def forward(params, batch, keys):
        """The batch's samples as clouds, their flow, and the pick loss with what it took."""
        b = camera_clouds(keys, batch["obs"], batch["goal"], cam)
        b0 = jnp.arange(batch["obs"].shape[0])
        picks = batch["obs"][b0[:, None], jnp.clip(batch["pick_vertex"], 0)]  # (B, 2, 3)
        nets = nnx.merge(gd, params)
        cloud, m = b["obs"], b["obs_mask"]
        mf = m.astype(jnp.float32)
        flow = jnp.where(m[..., None], b["flow"] if flow_fn is None else flow_fn(b), 0.0)
        go = batch_neighbour_graph(cloud, m, cam.k)
        l1 = nets["picknet1"].logits(go, picknet1_features(cloud, flow), mf)
        q0, q1 = (_nearest_seen(cloud, m, picks[:, i]) for i in (0, 1))
        l2a = nets["picknet2"].logits(go, picknet2_features(cloud, flow, q0, sg), mf)
        l2b = nets["picknet2"].logits(go, picknet2_features(cloud, flow, q1, sg), mf)
        loss = pick_loss_at(
            l1,
            l2a,
            l2b,
            cloud,
            picks,
            batch["arms"],
            batch["mask"].astype(jnp.float32),
            scfg["label_sigma"],
            scfg["pick_weight"],
            node_mask=mf,
        )
        return loss, (nets, go, cloud, mf, flow, l1, picks)

    def loss_fn(params, graph, batch, keys):
        del graph
        loss, _ = forward(params, batch, keys)
        return loss, {"loss": loss}

    step = make_sgd_step(data_parallel_grads(loss_fn, ctx.mesh), ctx.tx)

    @jax.jit
    def evaluate(params, graph, batch, key):
        del graph
        loss, (nets, go, cloud, mf, flow, l1, picks) = forward(
            params, batch, jax.random.split(key, batch["obs"].shape[0])
        )
        r = jnp.arange(cloud.shape[0])
        pick1 = cloud[r, jnp.argmax(l1, -1)]
        f2 = picknet2_features(cloud, flow, pick1, sg)
        pick2 = cloud[r, jnp.argmax(nets["picknet2"].logits(go, f2, mf), -1)]
        acc1, acc2 = pick_accuracies(picks, batch["arms"], batch["mask"], pick1, pick2, 0.02)
        return {"loss": loss, "pick1_accuracy": acc1, "pick2_accuracy": acc2}

    return step, evaluate


register_steps("camera_picknet", StageSteps(_camera_picknet_steps, check=_check_camera_picknet))
