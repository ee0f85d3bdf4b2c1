"""Training for 3DFlowNet and 3DPickNet: pure jitted steps, orbax checkpoints, exact resume.

Layout of a run directory (one per stage):
    RUN/config.json      the full experiment config (checked on resume)
    RUN/metrics.jsonl    one JSON object per log/validation event
    RUN/checkpoints/N/   orbax: params, optimizer state, step, data position, together

The train step is a module-level pure function of (params, opt_state, batch, key) built by
`make_*_step(graphdef, tx, cfg)`; per-step randomness is `fold_in(run_key, step)`, and the data
order of epoch e is `seed + e`. A run stopped anywhere and resumed therefore replays exactly the
batches and keys of an uninterrupted run and ends with the same parameters.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from flax import nnx
from jax.sharding import Mesh

from ffan_jax.cache import config_hash, differing_keys
from ffan_jax.data.loader import augment_goal, batch_graph, load_split
from ffan_jax.data.procedural import (
    ProceduralConfig,
    procedural_config,
    procedural_pick_samples,
    procedural_samples,
)
from ffan_jax.models import create_model
from ffan_jax.models.picknet import picknet1_features, picknet2_features
from ffan_jax.policy import FLOW_AVERAGES, _mapped, _turn
from ffan_jax.train.ffn import (
    camera_for,
    cloth_spacing,
    make_ffn_flownet_fns,
    make_ffn_picknet_fns,
)
from ffan_jax.train.goal_eval import goal_pair_metrics, load_goal_pairs
from ffan_jax.train.losses import flow_error_mm, flow_loss, pick_loss_permutation_min
from ffan_jax.train.parallel import (
    data_mesh,
    data_parallel_grads,
    make_sgd_step,
    replicate,
    shard_batch,
)

__all__ = [
    "load_trained",
    "make_flownet_step",
    "make_picknet_step",
    "reuse_stage",
    "save_params",
    "train_stage",
    "turn_scenes",
]

# FFAN's two stages, then the FabricFlowNet baseline's (`ffan_jax.train.ffn`).
# "align_flownet" (optional) is FFAN's second FlowNet: the one the policy's alignment (first
# pass) uses, fine-tuned from "flownet" (`init`) on near-aligned goals.
STAGES = ("flownet", "align_flownet", "picknet", "ffn_flownet", "ffn_picknet")
# The FlowNet stage each PickNet stage reads its flow from.
FLOW_STAGE = {"picknet": "flownet", "ffn_picknet": "ffn_flownet"}
# Stages that train a FlowNet (all but the PickNets), and FFAN's (3DFlowNet models).
FLOWNET_STAGES = ("flownet", "align_flownet", "ffn_flownet")
FFAN_FLOWNETS = ("flownet", "align_flownet")


# ---------------------------------------------------------------------------- steps
def _graph_arrays(batch):
    g = batch["graph"]
    return g._replace(
        nodes=None, senders=jnp.asarray(g.senders), receivers=jnp.asarray(g.receivers)
    )


def _augment(batch, keys, grid: int, aug: dict):
    """Rotate/translate the batch's goals (vmapped) and relabel them; returns goal, flow.

    keys: (B, 2) one PRNG key per sample, so a sample's augmentation does not depend on how the
    batch is split across devices.
    """
    if not aug.get("rotate", False):
        return batch["goal"], batch["flow"]
    goal, flow, _ = jax.vmap(
        lambda k, o, g, pv: augment_goal(
            k,
            o,
            g,
            pv,
            grid,
            aug["max_angle_deg"],
            aug["max_translation"],
            relabel=aug.get("relabel", True),
            aligned_fraction=aug.get("aligned_fraction", 0.0),
        )
    )(keys, batch["obs"], batch["goal"], batch["pick_vertex"])
    return goal, flow


def _procedural_mix(batch, keys, flat, grid: int, pcfg: ProceduralConfig):
    """Replace each sample whose batch["procedural"] is 1 by a fresh procedural fold (drawn
    from its own key), with no pick vertex (so no pick weighting) and an aligned goal: the
    rotation augmentation that follows treats both kinds alike."""
    pkeys = jax.vmap(lambda k: jax.random.fold_in(k, 7))(keys)
    p_obs, p_goal = procedural_samples(pkeys, jnp.asarray(flat), grid, pcfg)
    use = batch["procedural"] > 0  # (B,)
    sel = use[:, None, None]
    obs = jnp.where(sel, p_obs, batch["obs"])
    goal = jnp.where(sel, p_goal, batch["goal"])
    pick_vertex = jnp.where(use[:, None], -1, batch["pick_vertex"])
    return {**batch, "obs": obs, "goal": goal, "flow": goal - obs, "pick_vertex": pick_vertex}


def _procedural_pick_mix(batch, keys, flat, grid: int, pcfg: ProceduralConfig):
    """PickNet's `_procedural_mix`: each sample whose batch["procedural"] is 1 becomes a fresh
    single procedural fold with the grasp that makes it (`procedural_pick_samples`)."""
    pkeys = jax.vmap(lambda k: jax.random.fold_in(k, 7))(keys)
    p_obs, p_goal, p_pick, p_arms = procedural_pick_samples(pkeys, jnp.asarray(flat), grid, pcfg)
    use = batch["procedural"] > 0  # (B,)
    sel = use[:, None, None]
    obs = jnp.where(sel, p_obs, batch["obs"])
    goal = jnp.where(sel, p_goal, batch["goal"])
    pick_vertex = jnp.where(use[:, None], p_pick, batch["pick_vertex"])
    arms = jnp.where(use[:, None], p_arms, batch["arms"])
    out = {**batch, "obs": obs, "goal": goal, "pick_vertex": pick_vertex, "arms": arms}
    if "flow" in batch:
        out["flow"] = jnp.where(sel, p_goal - p_obs, batch["flow"])
    return out


def procedural_only(fcfg: dict) -> bool:
    """True when every sample of a FlowNet stage (FFAN's or FFN's) is procedural, during
    pretraining and after."""
    p = fcfg.get("procedural")
    return bool(p) and float(p.get("fraction", 0.0)) >= 1.0


def _placeholder_split(grid: int, batch_size: int):
    """A one-batch split of flat clouds for procedural-only training: every sample is
    replaced in the step, so only its shapes and the mesh matter."""
    from ffan_jax.data.loader import FoldDataset

    flat, edges = flat_mesh(grid)
    b, n = batch_size, len(flat)
    arrays = {
        "obs": np.broadcast_to(flat, (b, n, 3)).copy(),
        "goal": np.broadcast_to(flat, (b, n, 3)).copy(),
        "flow": np.zeros((b, n, 3), np.float32),
        "pick_vertex": np.full((b, 2), -1, np.int32),
        "pick": np.full((b, 2, 3), np.nan, np.float32),
        "place": np.full((b, 2, 3), np.nan, np.float32),
        "arms": np.zeros((b, 2), bool),
        "episode": np.zeros(b, np.int32),
        "step": np.zeros(b, np.int32),
    }
    return FoldDataset(arrays, edges, grid, [])


def _optional_split(data_dir: str, split: str):
    try:
        return load_split(data_dir, split)
    except FileNotFoundError:
        return None


def procedural_fraction(fcfg: dict, step: int) -> float:
    """The share of procedural samples at `step`: 1 during `pretrain_steps`, then `fraction`
    (flownet.procedural; 0 without it)."""
    p = fcfg.get("procedural")
    if not p:
        return 0.0
    return 1.0 if step < p.get("pretrain_steps", 0) else float(p.get("fraction", 0.0))


def make_flownet_step(
    graphdef, tx, cfg: dict, grid: int, mesh: Mesh | None = None, flat=None, stage="flownet"
) -> Callable:
    """The FlowNet train step. With a mesh, the batch is split over its 'data' axis (params
    replicated) and gradients are averaged with pmean; `graph` is then one device's share
    (batch_size / devices graphs), identical on every device since all clouds share one mesh.

    With flownet.procedural in the config, `flat` is the simulator's flat cloth (N, 3) and each
    batch carries "procedural" (B,): 1 where the sample is to be a procedural fold drawn in
    the step (`ffan_jax.data.procedural`), 0 for the dataset's sample. `stage` names the
    config section ("flownet" or "align_flownet")."""
    fcfg = cfg[stage]
    pcfg = (
        procedural_config(fcfg["procedural"].get("generator")) if fcfg.get("procedural") else None
    )
    if pcfg is not None and flat is None:
        raise ValueError("flownet.procedural needs the flat cloth (flat=)")
    # Pick weighting for samples without a pick vertex (procedural folds): `flow_loss`.
    top_flow = float(fcfg.get("top_flow_weight", 0.0))

    def loss_fn(params, graph, batch, keys):
        if pcfg is not None:
            batch = _procedural_mix(batch, keys, flat, grid, pcfg)
        goal, flow = _augment(batch, keys, grid, fcfg["augment"])
        model = nnx.merge(graphdef, params)
        preds = unrolled_flows(model, graph, batch["obs"], goal, fcfg.get("unroll", 1))
        losses = [
            flow_loss(p, flow, batch["pick_vertex"], batch["mask"], fcfg["pick_weight"], top_flow)
            for p in preds
        ]
        loss = sum(losses) / len(losses)
        pred = preds[-1]
        return loss, {"loss": loss, "flow_error_mm": flow_error_mm(pred, flow, batch["mask"])}

    return make_sgd_step(data_parallel_grads(loss_fn, mesh), tx)


def unrolled_flows(model, graph, obs, goal, unroll: int) -> list:
    """Alg. 1 unrolled for training: the summed flow after each of `unroll` passes, pass k
    seeing the observation moved by the flow so far (held constant for the gradient, so each
    pass learns to correct what it is given). The loss averages over the passes, so the first
    pass stays a full estimate and later ones learn to refine (the paper's K)."""
    if unroll < 1:
        raise ValueError(f"flownet.unroll must be >= 1, got {unroll}")
    total = jnp.zeros_like(obs)
    out = []
    for _ in range(unroll):
        total = jax.lax.stop_gradient(total) + model(
            graph, obs + jax.lax.stop_gradient(total), goal
        )
        out.append(total)
    return out


def make_flownet_eval(graphdef, cfg: dict, grid: int, stage: str = "flownet") -> Callable:
    fcfg = cfg[stage]

    @jax.jit
    def evaluate(params, graph, batch, key):
        keys = jax.random.split(key, batch["obs"].shape[0])
        goal, flow = _augment(batch, keys, grid, fcfg["augment"])
        pred = nnx.merge(graphdef, params)(graph, batch["obs"], goal)
        return {
            "loss": flow_loss(pred, flow, batch["pick_vertex"], batch["mask"], fcfg["pick_weight"]),
            "flow_error_mm": flow_error_mm(pred, flow, batch["mask"]),
        }

    return evaluate


def _scenes_moved(batch: dict, keys: jax.Array, one: Callable) -> dict:
    """`batch` with one(key, obs, goal, flow) -> (obs, goal, flow) applied per sample; the
    flow, when the batch has none, is goal - obs."""
    flow = batch.get("flow", batch["goal"] - batch["obs"])
    obs, goal, flow = jax.vmap(one)(keys, batch["obs"], batch["goal"], flow)
    out = dict(batch, obs=obs, goal=goal)
    if "flow" in batch:
        out["flow"] = flow
    return out


def turn_scenes(batch: dict, keys: jax.Array, max_angle_deg: float) -> dict:
    """`batch` with each sample's scene turned in-plane by a uniform angle in +-max_angle_deg
    about its observation's centroid (xy): obs and goal as points, flow as vectors
    (`ffan_jax.policy`'s turn, the one `PolicyConfig.turns` uses). keys (B, 2) one PRNG key per
    sample. Picks are vertex indices, so the labels need no change."""

    def one(key, obs, goal, flow):
        a = jnp.deg2rad(jax.random.uniform(key, (), minval=-max_angle_deg, maxval=max_angle_deg))
        centre = jnp.mean(obs[:, :2], axis=0)
        return _turn(obs, a, centre), _turn(goal, a, centre), _turn(flow, a, jnp.zeros(2))

    return _scenes_moved(batch, keys, one)


def map_scenes(batch: dict, keys: jax.Array, maps) -> dict:
    """`batch` with each sample's scene mapped in-plane by one of the orthogonal 2 x 2 matrices
    `maps` (M: x -> M (x - c) + c about the observation's xy centroid c, flow -> M flow),
    drawn uniformly per sample from its key (`jax.random.fold_in(key, 1)`, apart from the
    draws of `turn_scenes` and the procedural mix). keys (B, 2) one PRNG key per sample. The
    maps move positions only, so the labels (vertex indices) need no change."""
    mats = jnp.asarray(np.asarray(maps, np.float32))  # (K, 2, 2)

    def one(key, obs, goal, flow):
        m = mats[jax.random.randint(jax.random.fold_in(key, 1), (), 0, mats.shape[0])]
        centre = jnp.mean(obs[:, :2], axis=0)
        return _mapped(obs, m, centre), _mapped(goal, m, centre), _mapped(flow, m, jnp.zeros(2))

    return _scenes_moved(batch, keys, one)


def make_picknet_step(
    graphdef,
    tx,
    cfg: dict,
    flow_fn: Callable | None,
    mesh: Mesh | None = None,
    flat: np.ndarray | None = None,
    grid: int | None = None,
) -> Callable:
    """flow_fn(graph, obs, goal) -> flow (frozen FlowNet), or None to train on ground truth.

    With picknet.procedural in the config, `flat` is the simulator's flat grid x grid cloth
    and each training batch carries "procedural" (B,): 1 where the sample is to be a single
    procedural fold with its grasp, drawn in the step (`_procedural_pick_mix`). Validation
    stays on the dataset's samples."""
    pcfg = cfg["picknet"]
    turn = pcfg.get("scene_turn_deg", 0.0)
    if not (isinstance(turn, (int, float)) and 0.0 <= turn <= 180.0):
        raise ValueError(f"picknet.scene_turn_deg must be a number in [0, 180], got {turn!r}")
    scene_maps = pcfg.get("scene_maps", "none")
    if scene_maps not in FLOW_AVERAGES:
        raise ValueError(
            f"picknet.scene_maps must be one of {tuple(FLOW_AVERAGES)}, got {scene_maps!r}"
        )
    gen = procedural_config(pcfg["procedural"].get("generator")) if pcfg.get("procedural") else None
    if gen is not None and (flat is None or grid is None):
        raise ValueError("picknet.procedural needs the flat cloth and its grid (flat=, grid=)")

    def forward(params, graph, batch):
        nets = nnx.merge(graphdef, params)
        flow = (
            batch["flow"]
            if flow_fn is None
            else jax.lax.stop_gradient(flow_fn(graph, batch["obs"], batch["goal"]))
        )
        obs = batch["obs"]
        b = jnp.arange(obs.shape[0])
        l1 = nets["picknet1"].logits(graph, picknet1_features(obs, flow))
        p0 = obs[b, jnp.clip(batch["pick_vertex"][:, 0], 0)]
        p1 = obs[b, jnp.clip(batch["pick_vertex"][:, 1], 0)]
        sg = pcfg["gaussian_sigma"]
        l2a = nets["picknet2"].logits(graph, picknet2_features(obs, flow, p0, sg))
        l2b = nets["picknet2"].logits(graph, picknet2_features(obs, flow, p1, sg))
        return l1, l2a, l2b, flow

    def loss_fn(params, graph, batch, keys=None):
        if keys is not None and gen is not None:
            batch = _procedural_pick_mix(batch, keys, flat, grid, gen)
        if keys is not None and turn > 0.0:
            batch = turn_scenes(batch, keys, turn)
        if keys is not None and scene_maps != "none":
            batch = map_scenes(batch, keys, FLOW_AVERAGES[scene_maps])
        l1, l2a, l2b, _ = forward(params, graph, batch)
        loss = pick_loss_permutation_min(
            l1,
            l2a,
            l2b,
            batch["obs"],
            batch["pick_vertex"],
            batch["arms"],
            batch["mask"],
            pcfg["label_sigma"],
            pcfg["pick_weight"],
        )
        return loss, {"loss": loss}

    # `scene_turn_deg` > 0: each training sample's whole scene (observation, goal and true
    # flow) is turned in-plane about the observation's centroid by a uniform angle in +-that
    # many degrees, a symmetry of the task (the pick labels are vertex indices); validation is
    # unturned. 0 (the default): PickNet trains on the samples as stored. `scene_maps` ("none",
    # the default, "half-turn" or "mesh"): each training sample's scene is mapped by one of
    # `ffan_jax.policy.FLOW_AVERAGES[scene_maps]`'s maps, drawn per sample (`map_scenes`), the
    # maps over which the policy's `pick_average` runs PickNet; validation is unmapped.
    step = make_sgd_step(data_parallel_grads(loss_fn, mesh), tx)

    @jax.jit
    def evaluate(params, graph, batch, key):
        del key
        loss, _ = loss_fn(params, graph, batch)
        nets = nnx.merge(graphdef, params)
        l1, _, _, flow = forward(params, graph, batch)
        obs = batch["obs"]
        b = jnp.arange(obs.shape[0])
        pick1 = obs[b, jnp.argmax(l1, -1)]  # (B, 3)
        gt = obs[b[:, None], jnp.clip(batch["pick_vertex"], 0)]  # (B, 2, 3)
        d = jnp.linalg.norm(gt - pick1[:, None], axis=-1)  # (B, 2)
        d = jnp.where(batch["arms"], d, jnp.inf)
        hit1 = jnp.min(d, -1) < 0.02
        # Net 2, conditioned on the predicted pick 1, must find the other arm's pick.
        l2 = nets["picknet2"].logits(
            graph, picknet2_features(obs, flow, pick1, pcfg["gaussian_sigma"])
        )
        pick2 = obs[b, jnp.argmax(l2, -1)]
        other = jnp.where(d[:, 0] <= d[:, 1], 1, 0)
        d2 = jnp.linalg.norm(gt[b, other] - pick2, axis=-1)
        both = batch["arms"][:, 1] & hit1
        m = batch["mask"]
        acc1 = jnp.sum(hit1 * m) / jnp.maximum(jnp.sum(m), 1)
        acc2 = jnp.sum((d2 < 0.02) * both * m) / jnp.maximum(jnp.sum(both * m), 1)
        return {"loss": loss, "pick1_accuracy": acc1, "pick2_accuracy": acc2}

    return step, evaluate


# ---------------------------------------------------------------------------- checkpoints
def _manager(run_dir: str, keep: int = 3) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(
        os.path.abspath(os.path.join(run_dir, "checkpoints")),
        options=ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, enable_async_checkpointing=False
        ),
    )


def _save(mgr, step: int, params, opt_state, position: dict) -> None:
    mgr.save(
        step,
        args=ocp.args.Composite(
            state=ocp.args.StandardSave({"params": params, "opt_state": opt_state}),
            position=ocp.args.JsonSave(position),
        ),
    )
    mgr.wait_until_finished()


def _restore(mgr, step: int, params, opt_state):
    try:
        out = mgr.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore({"params": params, "opt_state": opt_state}),
                position=ocp.args.JsonRestore(),
            ),
        )
    except Exception as e:  # orbax raises many types for truncated or foreign files
        raise ValueError(
            f"checkpoint {mgr.directory}/{step} is unreadable or does not match "
            f"the model: {type(e).__name__}: {str(e)[:300]}"
        ) from e
    return out["state"]["params"], out["state"]["opt_state"], out["position"]


def _stage_config(cfg: dict, stage: str) -> dict:
    """The config sections a stage's training depends on: its own, the FlowNet stage a PickNet
    reads its flow from, and the stage it starts from (`init`)."""
    keep = {"seed", "data", stage}
    if stage in FLOW_STAGE:
        keep.add(FLOW_STAGE[stage])
    if cfg.get(stage, {}).get("init"):
        keep.add(cfg[stage]["init"])
    return {k: v for k, v in cfg.items() if k in keep}


def _check_run_config(run_dir: str, cfg: dict, stage: str, resume: bool) -> None:
    """Check RUN/config.json against this config (or write it), on the first process only.

    In a multi-process run every process used to do this. One could then read the file while
    another was rewriting it (a JSONDecodeError), or find the checkpoints the first process had
    just begun, and stop at start-up while its peer waited for it in the first collective until
    the exit barrier timed out: the intermittent failure of
    `tests/test_parallel.py::test_two_processes_match_one` (docs/scaling.md). Now the first
    process checks and writes the file atomically, and the others wait for it at a barrier.
    """
    if jax.process_index() == 0:
        _check_and_write_run_config(run_dir, cfg, stage, resume)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(f"ffan run config {stage}")


def _check_and_write_run_config(run_dir: str, cfg: dict, stage: str, resume: bool) -> None:
    path = os.path.join(run_dir, "config.json")
    want = _stage_config(cfg, stage)
    if os.path.exists(path):
        with open(path) as f:
            have = json.load(f)
        if have != want:
            diff = differing_keys(have, want)
            raise ValueError(
                f"{path} was written by a different config (hash {config_hash(have)}, this "
                f"config's is {config_hash(want)}; differs in {diff}); use another run "
                "directory"
            )
        if not resume and os.path.isdir(os.path.join(run_dir, "checkpoints")):
            raise ValueError(f"{run_dir} already holds a run; pass --resume to continue it")
    os.makedirs(run_dir, exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(want, f, indent=1, sort_keys=True)
    os.replace(tmp, path)  # a reader sees the old file or the new one, never a part


def load_trained(run_dir: str, stage: str, step: int | None = None):
    """Rebuild a stage's model(s) from RUN/config.json and restore the latest (or given) step.

    Returns (model, config): the FlowNet of a flow stage, or {"picknet1", "picknet2"} for a
    pick stage.
    """
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"no trained run at {run_dir} (missing config.json)")
    with open(path) as f:
        cfg = json.load(f)
    if stage not in cfg:
        raise ValueError(f"{run_dir} holds no {stage} stage (config has {sorted(cfg)})")
    model = _build(stage, cfg)
    graphdef, params = nnx.split(model)
    mgr = _manager(run_dir)
    step = mgr.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint under {run_dir}/checkpoints")
    if _params_only(mgr, step):
        params = _restore_params(mgr, step, params)  # a bundle: parameters only
    else:
        tx = _optimizer(cfg[stage])
        params, _, _ = _restore(mgr, step, params, tx.init(params))
    return nnx.merge(graphdef, params), cfg


def _same_stage_config(have: dict, want: dict) -> bool:
    """Stage configs equal, the dataset compared by its directory's name (folds-HASH in the
    cache is keyed by the data config, so the same name under another FFAN_HOME is the same
    data)."""

    def norm(c):
        c = json.loads(json.dumps(c))
        if isinstance(c.get("data"), dict) and c["data"].get("dir"):
            c["data"]["dir"] = os.path.basename(os.path.normpath(c["data"]["dir"]))
        return c

    return norm(have) == norm(want)


def _never_read_the_data(c: dict, stage: str) -> bool:
    """A FlowNet stage config whose training drew every sample procedurally (and so did the
    stage it started from): the simulator data was its validation split alone, so its
    parameters do not depend on it. The grid still matters (the generator folds that mesh)."""
    if stage not in FLOWNET_STAGES or not procedural_only(c.get(stage, {})):
        return False
    init = c[stage].get("init")
    return init is None or _never_read_the_data(c, init)


def reuse_stage(src: str, cfg: dict, run_dir: str, stage: str) -> int:
    """Put the finished stage at `src` (a bundle's or another run's stage directory) into
    `run_dir` as this config's `stage`, parameters only, so that `train_stage` (resuming) goes
    on to the next stages without training it again. Its config.json must equal this config's
    for the stage (`_stage_config`; the dataset by its cache name) and its checkpoint must be
    the stage's last step. A FlowNet stage trained on procedural folds alone may also come from
    a run on another dataset of the same grid (`_never_read_the_data`); `reused.json` then
    names the dataset its validation rows were measured on. Returns that step."""
    path = os.path.join(src, "config.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"no trained stage at {src} (missing config.json)")
    with open(path) as f:
        have = json.load(f)
    want = _stage_config(cfg, stage)
    diff = differing_keys(have, want)
    same = _same_stage_config(have, want)
    # Another dataset of the same grid, for a stage whose parameters cannot depend on it.
    other_data = (
        not same
        and diff == ["data"]
        and have["data"].get("grid") == want["data"].get("grid")
        and _never_read_the_data(have, stage)
        and _never_read_the_data(want, stage)
    )
    if not (same or other_data):
        raise ValueError(
            f"{src} was trained with another {stage} config (hash {config_hash(have)}, this "
            f"config's is {config_hash(want)}; differs in {diff}): it cannot stand for this "
            "run's stage"
        )
    step = _manager(src).latest_step()
    if step is None or step < cfg[stage]["steps"]:
        raise ValueError(
            f"{src} is not a finished {stage} stage (step {step} of {cfg[stage]['steps']})"
        )
    model, _ = load_trained(src, stage, step)
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(want, f, indent=1, sort_keys=True)
    for name in ("metrics.jsonl", "curves.png"):
        if os.path.exists(os.path.join(src, name)):
            shutil.copy2(os.path.join(src, name), os.path.join(run_dir, name))
    note = {"from": os.path.abspath(src), "step": step}
    if other_data:
        note["validated_on_data"] = have["data"]  # its metrics.jsonl rows are on that dataset
    with open(os.path.join(run_dir, "reused.json"), "w") as f:
        json.dump(note, f, indent=1)
    save_params(run_dir, step, nnx.split(model)[1])
    return step


def save_params(run_dir: str, step: int, params) -> None:
    """Write parameters alone (no optimizer state) as RUN/checkpoints/STEP: what `ffan bundle`
    ships, a third of a training checkpoint; `load_trained` reads either."""
    mgr = _manager(run_dir, keep=1)
    mgr.save(step, args=ocp.args.Composite(params=ocp.args.StandardSave(params)))
    mgr.wait_until_finished()
    mgr.close()


def _params_only(mgr, step: int) -> bool:
    """True for a checkpoint of parameters alone (`save_params`: a bundle's)."""
    return os.path.isdir(os.path.join(str(mgr.directory), str(step), "params"))


def _init_params(init: str, init_dir: str | None, stage: str, cfg: dict, params):
    """The trained parameters of stage `init` (at `init_dir`) to start `stage` from; the two
    model configs must be equal."""
    if init_dir is None:
        raise ValueError(f"{stage} starts from the trained {init} stage: pass init_dir")
    if cfg[stage].get("model") != cfg[init].get("model"):
        raise ValueError(
            f"{stage}.model {cfg[stage].get('model')} must equal {init}.model "
            f"{cfg[init].get('model')} to start from it"
        )
    model, _ = load_trained(init_dir, init)
    return nnx.split(model)[1]


def _restore_params(mgr, step: int, params):
    try:
        out = mgr.restore(step, args=ocp.args.Composite(params=ocp.args.StandardRestore(params)))
    except Exception as e:  # orbax raises many types for truncated or foreign files
        raise ValueError(
            f"checkpoint {mgr.directory}/{step} is unreadable or does not match "
            f"the model: {type(e).__name__}: {str(e)[:300]}"
        ) from e
    return out["params"]


def _build(stage: str, cfg: dict):
    seed = cfg["seed"]
    if stage in FFAN_FLOWNETS:
        return create_model("flownet", cfg[stage]["model"], seed=seed)
    if stage == "ffn_flownet":
        return create_model("ffn_flownet", cfg["ffn_flownet"]["model"], seed=seed)
    if stage in ("picknet", "ffn_picknet"):
        m = cfg[stage]["model"]
        prefix = "ffn_" if stage == "ffn_picknet" else ""
        return nnx.Dict(
            {
                "picknet1": create_model(f"{prefix}picknet1", m, seed=seed + 1),
                "picknet2": create_model(f"{prefix}picknet2", m, seed=seed + 2),
            }
        )
    raise ValueError(f"unknown stage {stage!r}; choose from {list(STAGES)}")


def _optimizer(scfg: dict):
    sched = optax.warmup_cosine_decay_schedule(
        0.0,
        scfg["lr"],
        scfg["warmup_steps"],
        max(scfg["steps"], scfg["warmup_steps"] + 1),
        end_value=scfg["lr"] * 0.05,
    )
    return optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(sched, weight_decay=1e-5))


# ---------------------------------------------------------------------------- loop
class _Logger:
    """RUN/metrics.jsonl (and TensorBoard when installed). `keep_through`: the step the run
    restarts from, a restored checkpoint's; the rows logged after it by the run that stopped
    (and a line cut short by a kill) are dropped, so that a resumed run's log reads as one
    uninterrupted run. None: a fresh start, which drops every row of an earlier attempt."""

    def __init__(self, run_dir: str, keep_through: int | None = None):
        self.path = os.path.join(run_dir, "metrics.jsonl")
        if jax.process_index() == 0 and os.path.exists(self.path):
            kept = []
            if keep_through is not None:
                with open(self.path) as f:
                    for line in f:
                        try:
                            row = json.loads(line)
                        except json.JSONDecodeError:
                            continue
                        if row.get("step", 0) <= keep_through:
                            kept.append(line if line.endswith("\n") else line + "\n")
            tmp = self.path + ".tmp"
            with open(tmp, "w") as f:
                f.writelines(kept)
            os.replace(tmp, self.path)
        self.tb = None
        if jax.process_index() != 0:  # one log per run, from the first process
            return
        try:  # TensorBoard when installed; the JSONL log is always written
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(os.path.join(run_dir, "tb"))
        except ImportError:
            pass

    def write(self, step: int, kind: str, metrics: dict) -> None:
        if jax.process_index() != 0:  # one log per run, from the first process
            return
        row = {
            "step": step,
            "kind": kind,
            "time": time.time(),
            **{k: float(v) for k, v in metrics.items()},
        }
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")
        if self.tb is not None:
            for k, v in metrics.items():
                self.tb.add_scalar(f"{kind}/{k}", float(v), step)


def train_stage(
    cfg: dict,
    run_dir: str,
    stage: str,
    *,
    resume: bool = False,
    flownet_dir: str | None = None,
    init_dir: str | None = None,
    stop_after: int | None = None,
    progress: bool = True,
) -> dict:
    """Train one stage to cfg[stage]["steps"] (or stop early after `stop_after` steps).

    A PickNet stage with flow_input "predicted" needs its trained FlowNet stage at
    `flownet_dir`; a stage with `init` (align_flownet) starts from that trained stage, at
    `init_dir`. A stage whose run directory holds a finished parameters-only checkpoint
    (`reuse_stage`) is not trained again.
    Returns the last validation metrics.
    """
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; choose from {list(STAGES)}")
    scfg = cfg[stage]
    if stage == "ffn_picknet" and scfg.get("procedural"):
        raise ValueError(
            "ffn_picknet.procedural is not supported: procedural pick samples train FFAN's "
            "PickNet (picknet.procedural) only"
        )
    _check_run_config(run_dir, cfg, stage, resume)
    if stage in FLOWNET_STAGES and procedural_only(scfg):
        # Every sample is drawn in the step: no dataset needed (the validation split is used
        # when it exists).
        grid = int(cfg["data"]["grid"])
        train = _placeholder_split(grid, scfg["batch_size"])
        val = _optional_split(cfg["data"]["dir"], "val")
    else:
        train = load_split(cfg["data"]["dir"], "train", cfg["data"].get("train_shards"))
        if cfg["data"].get("max_episode_step") is not None:  # the training split only
            train = train.up_to_step(int(cfg["data"]["max_episode_step"]))
        val = load_split(cfg["data"]["dir"], "val")
        grid = train.grid
    bs = scfg["batch_size"]
    model = _build(stage, cfg)
    graphdef, params = nnx.split(model)
    tx = _optimizer(scfg)
    opt_state = tx.init(params)
    mesh = data_mesh(bs)
    # Every cloud shares one mesh, so the graph of one device's share of the batch is fixed.
    local_bs = bs // mesh.size
    step_graph = _graph_arrays(
        {"graph": batch_graph(np.zeros((local_bs, train.num_vertices, 3), np.float32), train.edges)}
    )
    flat = None
    if stage in (*FLOWNET_STAGES, "picknet") and scfg.get("procedural"):
        flat = flat_cloth(grid)  # a NumPy constant of the step (not a sharded argument)
    if stage in FFAN_FLOWNETS:
        step_fn = make_flownet_step(graphdef, tx, cfg, grid, mesh, flat, stage)
        eval_fn = make_flownet_eval(graphdef, cfg, grid, stage)
    elif stage == "ffn_flownet":
        mix = None
        if flat is not None:  # the same procedural folds as FFAN's, rasterised in the step
            pcfg = procedural_config(scfg["procedural"].get("generator"))
            mix = lambda b, k: _procedural_mix(b, k, flat, grid, pcfg)  # noqa: E731
        step_fn, eval_fn = make_ffn_flownet_fns(
            graphdef, tx, cfg, grid, cloth_spacing(grid), mesh, mix=mix
        )
    else:
        flow_fn = None
        if scfg["flow_input"] == "predicted":
            if flownet_dir is None:
                raise ValueError(
                    f"{stage} on predicted flow needs the trained {FLOW_STAGE[stage]} (flownet_dir)"
                )
            flownet, _ = load_trained(flownet_dir, FLOW_STAGE[stage])
            fgd, fparams = nnx.split(flownet)
            if stage == "picknet":
                flow_fn = lambda g, o, gl: nnx.merge(fgd, fparams)(g, o, gl)  # noqa: E731
            else:
                h = camera_for(cfg).height
                flow_fn = lambda do, dg: nnx.merge(fgd, fparams)(do, dg, h)  # noqa: E731
        elif scfg["flow_input"] != "gt":
            raise ValueError(f"flow_input must be 'predicted' or 'gt', got {scfg['flow_input']}")
        if stage == "picknet":
            step_fn, eval_fn = make_picknet_step(graphdef, tx, cfg, flow_fn, mesh, flat, grid)
        else:
            step_fn, eval_fn = make_ffn_picknet_fns(
                graphdef, tx, cfg, grid, cloth_spacing(grid), flow_fn, mesh
            )

    mgr = _manager(run_dir)
    step, epoch, batch_pos = 0, 0, 0
    latest = mgr.latest_step() if resume else None
    if latest is not None and _params_only(mgr, latest):
        # A finished stage put here by `reuse_stage` (parameters only): nothing to train.
        if latest < scfg["steps"]:
            raise ValueError(
                f"{run_dir} holds parameters only (no optimizer state) at step {latest} of "
                f"{scfg['steps']}: it cannot be resumed; use another run directory"
            )
        mgr.close()
        return {"reused_step": latest}
    if latest is not None:
        params, opt_state, pos = _restore(mgr, latest, params, opt_state)
        step, epoch, batch_pos = pos["step"], pos["epoch"], pos["batch"]
    elif scfg.get("init"):
        params = _init_params(scfg["init"], init_dir, stage, cfg, params)
        opt_state = tx.init(params)
    params, opt_state, step_graph = replicate((params, opt_state, step_graph), mesh)
    run_key = jax.random.PRNGKey(cfg["seed"])
    log = _Logger(run_dir, keep_through=None if latest is None else step)
    total = scfg["steps"] if stop_after is None else min(scfg["steps"], step + stop_after)
    if step < total:  # a resume that finds the stage finished leaves its log as it was
        # What this run trained on: a run started on a partly generated dataset says so.
        log.write(
            step,
            "data",
            {
                "train_samples": len(train),
                "val_samples": 0 if val is None else len(val),
                "train_shards": len(train.shards),
            },
        )
    bar = None
    if progress and jax.process_index() == 0:
        from tqdm import tqdm

        bar = tqdm(total=scfg["steps"], initial=step, desc=f"train {stage}", unit="step")
    last_val: dict = {}
    t0, n0 = time.perf_counter(), step
    pairs = None
    if stage in FFAN_FLOWNETS:  # the goal sets' pairs, when they are of this cloth
        pairs = _goal_pairs(cfg["data"].get("goals_dir", "datasets/goals"), grid)
        fwd = jax.jit(lambda p, g, o, gl: nnx.merge(graphdef, p)(g, o, gl))

    def validate():
        rows = []
        for i, vb in enumerate(
            [] if val is None else val.batches(bs, shuffle=False, drop_last=False)
        ):
            vk = jax.random.fold_in(jax.random.PRNGKey(cfg["seed"] + 1), i)
            rows.append(
                (
                    float(vb["mask"].sum()),
                    {
                        k: float(v)
                        for k, v in eval_fn(params, _graph_arrays(vb), _jaxify(vb), vk).items()
                    },
                )
            )
        w = sum(r[0] for r in rows)
        out = {k: sum(r[0] * r[1][k] for r in rows) / w for k in rows[0][1]} if rows else {}
        if pairs is not None:
            out.update(
                goal_pair_metrics(lambda g, o, gl: fwd(params, g, o, gl), pairs, train.edges)
            )
        return out

    while step < total:
        for batch in train.batches(bs, shuffle=True, seed=cfg["seed"] + epoch, start=batch_pos):
            key = jax.random.fold_in(run_key, step)
            host = _host(batch)
            if flat is not None:  # which samples are procedural: a function of the step alone
                frac = procedural_fraction(scfg, step)
                u = np.random.default_rng([cfg["seed"], step]).random(bs)
                host["procedural"] = (u < frac).astype(np.float32)
            params, opt_state, metrics = step_fn(
                params, opt_state, step_graph, shard_batch(host, mesh), key
            )
            step += 1
            batch_pos += 1
            if step % scfg["log_every"] == 0 or step == total:
                m = {k: float(v) for k, v in metrics.items()}
                if not np.isfinite(m["loss"]):
                    raise FloatingPointError(f"{stage} loss became {m['loss']} at step {step}")
                rate = (step - n0) * bs / (time.perf_counter() - t0)
                log.write(step, "train", {**m, "samples_per_second": rate})
                if bar is not None:
                    bar.set_postfix(loss=f"{m['loss']:.4g}", samples_s=f"{rate:.1f}")
            if step % scfg["eval_every"] == 0 or step == scfg["steps"]:
                last_val = validate()
                log.write(step, "val", last_val)
            if step % scfg["ckpt_every"] == 0 or step == total:
                _save(
                    mgr, step, params, opt_state, {"step": step, "epoch": epoch, "batch": batch_pos}
                )
            if bar is not None:
                bar.update(1)
            if step >= total:
                break
        else:
            epoch += 1
            batch_pos = 0
    if bar is not None:
        bar.close()
    mgr.close()
    return last_val


def _goal_pairs(goals_dir: str, grid: int):
    """The committed goal sets' pairs for validation, or None when they are missing or of
    another cloth size (the tests' 10 x 10 config)."""
    if not os.path.exists(os.path.join(goals_dir, "hard.npz")):
        return None
    pairs = load_goal_pairs(goals_dir)
    return pairs if pairs.grid == grid else None


def flat_mesh(grid: int) -> tuple[np.ndarray, np.ndarray]:
    """The simulator's flat grid x grid cloth: positions (N, 3), the start of every procedural
    fold, and mesh edges (E, 2)."""
    from ffan_jax.sim.cloth import ClothConfig, ClothSim

    sim = ClothSim(ClothConfig(grid=grid))
    try:
        return np.asarray(sim.positions(), np.float32), np.asarray(sim.edges, np.int32)
    finally:
        sim.close()


def flat_cloth(grid: int) -> np.ndarray:
    return flat_mesh(grid)[0]


def flat_cloth_edges(grid: int) -> np.ndarray:
    return flat_mesh(grid)[1]


def _jaxify(batch: dict) -> dict:
    return {k: jnp.asarray(v) for k, v in batch.items() if k != "graph"}


def _host(batch: dict) -> dict:
    return {k: v for k, v in batch.items() if k != "graph"}
