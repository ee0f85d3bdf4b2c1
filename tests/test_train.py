"""Training: losses, a NaN-free step, overfitting, checkpoint round trip and exact resume."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ffan_jax.checkpoints import load_trained
from ffan_jax.config import apply_overrides, load_config
from ffan_jax.data.loader import load_split
from ffan_jax.models import create_model
from ffan_jax.sim.folds import flat_cloth
from ffan_jax.train.batches import graph_arrays, map_scenes, procedural_pick_mix, turn_scenes
from ffan_jax.train.losses import flow_loss, pick_loss_permutation_min
from ffan_jax.train.steps import make_picknet_step
from ffan_jax.train.trainer import train_stage


@pytest.fixture(scope="module")
def cfg(tiny_data):
    c = load_config("test")
    c["data"]["dir"] = tiny_data
    return c


def _params(run_dir, stage):
    model, _ = load_trained(run_dir, stage)
    return jax.tree.leaves(nnx.state(model, nnx.Param))


def test_every_experiment_config_composes():
    import ffan_jax.baselines.ffn  # noqa: F401  (experiments/ffn.py's stages)
    from ffan_jax.checkpoints import flow_stages

    FLOW_STAGE = flow_stages()

    for name in os.listdir("experiments"):
        if name.endswith(".py") and name != "paper.py":  # paper.py lists evaluations
            c = load_config(os.path.join("experiments", name))
            assert {"seed", "data"} <= set(c), name
            # A training config has a FlowNet stage, and each PickNet stage its FlowNet's
            # (experiments/procedural.py is FlowNet pretraining alone).
            assert set(FLOW_STAGE.values()) & set(c), name
            assert all(f in c for p, f in FLOW_STAGE.items() if p in c), name
            if "flownet" in c:  # its model fields are all known (e.g. dcp.py's transformer)
                create_model("flownet", c["flownet"]["model"])
    paper = load_config("paper")
    assert {"ckpt", "ffn_ckpt", "experiments"} <= set(paper)
    c = apply_overrides(load_config("test"), ["flownet.lr=0.5", "picknet.flow_input=gt"])
    assert c["flownet"]["lr"] == 0.5 and c["picknet"]["flow_input"] == "gt"
    with pytest.raises(ValueError, match="unknown config field"):
        apply_overrides(c, ["flownet.lrr=1"])


def test_flow_loss_weights_the_most_moved_vertices_of_a_sample_without_picks():
    flow = jnp.zeros((2, 4, 3)).at[:, 0, 0].set(0.10).at[:, 1, 0].set(0.095).at[:, 2, 0].set(0.05)
    err = jnp.zeros((2, 4, 3)).at[:, 0, 1].set(0.01)  # the pred misses vertex 0 alone
    pred = flow + err
    no_picks = jnp.full((2, 2), -1)
    mask = jnp.ones(2)
    plain = float(flow_loss(pred, flow, no_picks, mask, 10.0))
    np.testing.assert_allclose(plain, 1e-4 / 4, rtol=1e-5)  # unweighted: the mean of 4
    # Vertices 0 and 1 (flow >= 0.9 of the largest) weigh 10: 10 * 1e-4 / (10 + 10 + 1 + 1).
    top = float(flow_loss(pred, flow, no_picks, mask, 10.0, top_flow=0.9))
    np.testing.assert_allclose(top, 10 * 1e-4 / 22, rtol=1e-5)
    # A sample with a pick vertex keeps its pick weighting (vertex 3 picked, 10 / 13 off it).
    picked = jnp.array([[3, -1], [3, -1]])
    np.testing.assert_allclose(
        float(flow_loss(pred, flow, picked, mask, 10.0, top_flow=0.9)), 1e-4 / 13, rtol=1e-5
    )
    with pytest.raises(ValueError, match="top_flow"):
        flow_loss(pred, flow, no_picks, mask, 10.0, top_flow=1.5)


def test_permutation_min_pick_loss():
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.uniform(-0.1, 0.1, (2, 20, 3)), jnp.float32)
    l1, la, lb = (jnp.asarray(rng.standard_normal((2, 20)), jnp.float32) for _ in range(3))
    pv = jnp.array([[3, 11], [5, -1]])
    arms = pv >= 0
    mask = jnp.ones(2)
    loss = pick_loss_permutation_min(l1, la, lb, obs, pv, arms, mask, 0.02, 10.0)
    # Swapping the arms (and net 2's conditioning with them) leaves the loss unchanged.
    swapped = jnp.array([[11, 3], [5, -1]])
    loss2 = pick_loss_permutation_min(l1, lb, la, obs, swapped, swapped >= 0, mask, 0.02, 10.0)
    np.testing.assert_allclose(float(loss), float(loss2), rtol=1e-6)
    # A single-arm sample ignores net 2 entirely.
    only = pick_loss_permutation_min(
        l1, la * 0 + 5, lb * 0 - 5, obs, pv, arms, jnp.array([0.0, 1.0]), 0.02, 10.0
    )
    only2 = pick_loss_permutation_min(l1, la, lb, obs, pv, arms, jnp.array([0.0, 1.0]), 0.02, 10.0)
    np.testing.assert_allclose(float(only), float(only2), rtol=1e-6)


def test_turn_scenes_turns_each_sample_rigidly_about_its_own_centroid():
    rng = np.random.default_rng(1)
    obs = jnp.asarray(rng.uniform(-0.1, 0.1, (3, 30, 3)), jnp.float32)
    goal = obs + jnp.asarray(rng.uniform(-0.05, 0.05, (3, 30, 3)), jnp.float32)
    batch = {"obs": obs, "goal": goal, "flow": goal - obs, "pick_vertex": jnp.zeros((3, 2), int)}
    keys = jax.random.split(jax.random.key(0), 3)
    out = turn_scenes(batch, keys, 180.0)
    np.testing.assert_allclose(out["flow"], out["goal"] - out["obs"], atol=1e-6)
    assert out["pick_vertex"] is batch["pick_vertex"]
    np.testing.assert_allclose(out["obs"][..., 2], obs[..., 2])  # in-plane only
    for b in range(3):  # rigid: pairwise distances across obs and goal kept
        x, y = np.concatenate([obs[b], goal[b]]), np.concatenate([out["obs"][b], out["goal"][b]])
        dx = np.linalg.norm(x[:, None] - x[None], axis=-1)
        np.testing.assert_allclose(np.linalg.norm(y[:, None] - y[None], axis=-1), dx, atol=1e-5)
        np.testing.assert_allclose(out["obs"][b, :, :2].mean(0), obs[b, :, :2].mean(0), atol=1e-6)
    # Each sample gets its own angle, and the same key the same turn; 0 degrees is the identity.
    ang = [
        np.arctan2(
            *np.linalg.lstsq(
                obs[b, :, :2] - obs[b, :, :2].mean(0),
                out["obs"][b, :, :2] - obs[b, :, :2].mean(0),
                rcond=None,
            )[0][0, ::-1]
        )
        for b in range(3)
    ]
    assert len({round(a, 3) for a in ang}) == 3
    np.testing.assert_array_equal(turn_scenes(batch, keys, 180.0)["goal"], out["goal"])
    np.testing.assert_allclose(turn_scenes(batch, keys, 0.0)["obs"], obs, atol=1e-7)
    # A config asking for a negative, NaN or over-half-turn angle is refused before training.
    for bad in (-1.0, float("nan"), 200.0, "90"):
        with pytest.raises(ValueError, match="scene_turn_deg"):
            make_picknet_step(None, None, {"picknet": {"scene_turn_deg": bad}}, None)


def test_map_scenes_maps_each_sample_by_one_of_the_maps_about_its_centroid():
    from ffan_jax.policy import FLOW_AVERAGES

    rng = np.random.default_rng(2)
    n = 16
    obs = jnp.asarray(rng.uniform(-0.1, 0.1, (n, 30, 3)), jnp.float32)
    goal = obs + jnp.asarray(rng.uniform(-0.05, 0.05, (n, 30, 3)), jnp.float32)
    batch = {"obs": obs, "goal": goal, "flow": goal - obs, "pick_vertex": jnp.zeros((n, 2), int)}
    keys = jax.random.split(jax.random.key(3), n)
    maps = [np.asarray(m, np.float32) for m in FLOW_AVERAGES["mesh"]]
    out = map_scenes(batch, keys, maps)
    assert out["pick_vertex"] is batch["pick_vertex"]
    np.testing.assert_allclose(out["flow"], out["goal"] - out["obs"], atol=1e-6)
    np.testing.assert_array_equal(out["obs"][..., 2], obs[..., 2])  # in-plane only
    used = []
    for b in range(n):  # each sample is obs mapped by exactly one of the maps, about its centroid
        c = np.asarray(obs[b, :, :2]).mean(0)
        err = [np.abs((obs[b, :, :2] - c) @ m.T + c - out["obs"][b, :, :2]).max() for m in maps]
        k = int(np.argmin(err))
        assert err[k] < 1e-6, err
        np.testing.assert_allclose(
            out["goal"][b, :, :2], (goal[b, :, :2] - c) @ maps[k].T + c, atol=1e-6
        )
        used.append(k)
    assert len(set(used)) > 1  # drawn per sample
    np.testing.assert_array_equal(map_scenes(batch, keys, maps)["obs"], out["obs"])
    ident = map_scenes(batch, keys, [np.eye(2, dtype=np.float32)])
    np.testing.assert_allclose(ident["goal"], goal, atol=1e-7)
    with pytest.raises(ValueError, match="scene_maps"):
        make_picknet_step(None, None, {"picknet": {"scene_maps": "quarter"}}, None)


def test_picknet_procedural_samples_replace_the_marked_ones_and_train(cfg, tmp_path):
    from ffan_jax.data.procedural import ProceduralConfig, procedural_pick_samples

    grid, b = 10, 4
    flat = flat_cloth(grid)
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.uniform(-0.1, 0.1, (b, grid * grid, 3)), jnp.float32)
    batch = {
        "obs": obs,
        "goal": obs + 0.01,
        "flow": jnp.full_like(obs, 0.01),
        "pick_vertex": jnp.array([[1, 2]] * b, jnp.int32),
        "arms": jnp.ones((b, 2), bool),
        "procedural": jnp.array([1.0, 0.0, 1.0, 0.0]),
    }
    keys = jax.random.split(jax.random.PRNGKey(3), b)
    gen = ProceduralConfig()
    out = procedural_pick_mix(batch, keys, flat, grid, gen)
    p_obs, p_goal, p_pick, p_arms = procedural_pick_samples(
        jax.vmap(lambda k: jax.random.fold_in(k, 7))(keys), flat, grid, gen
    )
    for i in (0, 2):  # replaced: a procedural fold with its grasp
        np.testing.assert_array_equal(out["obs"][i], p_obs[i])
        np.testing.assert_array_equal(out["pick_vertex"][i], p_pick[i])
        np.testing.assert_array_equal(out["arms"][i], p_arms[i])
        np.testing.assert_allclose(out["flow"][i], p_goal[i] - p_obs[i])
    for i in (1, 3):  # kept as they were
        for k in ("obs", "goal", "flow", "pick_vertex", "arms"):
            np.testing.assert_array_equal(out[k][i], batch[k][i])
    with pytest.raises(ValueError, match="flat cloth"):
        make_picknet_step(None, None, {"picknet": {"procedural": {"fraction": 0.5}}}, None)
    # A PickNet stage with half its samples procedural trains (on ground-truth flow) and logs.
    c = apply_overrides(cfg, ["picknet.flow_input=gt"])
    c["picknet"]["procedural"] = {"fraction": 0.5, "pretrain_steps": 5}
    pv = train_stage(c, str(tmp_path / "pp"), "picknet", progress=False)
    assert np.isfinite(pv["loss"]) and 0 <= pv["pick1_accuracy"] <= 1
    # FFN's PickNet has no procedural samples: asking for them is an error, not ignored.
    c["ffn_picknet"]["procedural"] = {"fraction": 0.5}
    with pytest.raises(ValueError, match="ffn_picknet.procedural is not supported"):
        train_stage(c, str(tmp_path / "fp"), "ffn_picknet", progress=False)
    assert not (tmp_path / "fp").exists()  # refused before the run directory is written


def test_train_resume_and_round_trip(cfg, tmp_path):
    full, part = str(tmp_path / "full"), str(tmp_path / "part")
    val = train_stage(cfg, full, "flownet", progress=False)
    assert np.isfinite(val["flow_error_mm"]) and np.isfinite(val["loss"])
    # Stop after 13 steps (mid-epoch, between checkpoints), then resume to the end.
    c = apply_overrides(cfg, ["flownet.ckpt_every=13"])
    c2 = json.loads(json.dumps(c))
    train_stage(c2, part, "flownet", progress=False, stop_after=13)
    with pytest.raises(ValueError, match="--resume"):
        train_stage(c2, part, "flownet", progress=False)
    train_stage(c2, part, "flownet", progress=False, resume=True)
    log = os.path.join(part, "metrics.jsonl")
    rows = open(log).read()
    assert train_stage(c2, part, "flownet", progress=False, resume=True) == {}
    assert open(log).read() == rows  # resuming a finished stage writes nothing
    for a, b in zip(_params(full, "flownet"), _params(part, "flownet"), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Round trip: a restored model gives the same outputs as the one in memory.
    model, _ = load_trained(full, "flownet")
    ds = load_split(cfg["data"]["dir"], "val")
    batch = next(ds.batches(2, shuffle=False))
    out1 = model(graph_arrays(batch), jnp.asarray(batch["obs"]), jnp.asarray(batch["goal"]))
    again, _ = load_trained(full, "flownet")
    out2 = again(graph_arrays(batch), jnp.asarray(batch["obs"]), jnp.asarray(batch["goal"]))
    np.testing.assert_array_equal(np.asarray(out1), np.asarray(out2))
    assert np.all(np.isfinite(np.asarray(out1)))
    # A config that does not match the run is refused with a clear error.
    with pytest.raises(ValueError, match="different config"):
        train_stage(
            apply_overrides(cfg, ["flownet.lr=0.1"]), full, "flownet", progress=False, resume=True
        )
    # A truncated checkpoint gives a clear error naming it, never a silent fallback.
    import glob
    import shutil

    broken = str(tmp_path / "broken")
    shutil.copytree(full, broken)
    files = [
        p
        for p in glob.glob(
            os.path.join(broken, "checkpoints", "*", "state", "**", "*"), recursive=True
        )
        if os.path.isfile(p) and os.path.getsize(p) > 64
    ]
    for p in files:
        with open(p, "r+b") as f:
            f.truncate(16)
    with pytest.raises(ValueError, match="checkpoint .*broken.* unreadable"):
        load_trained(broken, "flownet")
    with pytest.raises(FileNotFoundError, match="missing config.json"):
        load_trained(str(tmp_path / "nowhere"), "flownet")
    # PickNet on the trained FlowNet's predicted flow: runs, no NaN, metrics in range.
    pv = train_stage(cfg, str(tmp_path / "pick"), "picknet", flownet_dir=full, progress=False)
    assert np.isfinite(pv["loss"]) and 0 <= pv["pick1_accuracy"] <= 1
    lines = open(tmp_path / "pick" / "metrics.jsonl").read().splitlines()
    assert any(json.loads(row)["kind"] == "val" for row in lines)
    from ffan_jax.cli import main

    assert main(["plot-train", str(tmp_path / "pick")]) == 0
    assert (tmp_path / "pick" / "curves.png").read_bytes()[:4] == b"\x89PNG"
    assert main(["plot-train", str(tmp_path / "nothing")]) == 2
    ab = str(tmp_path / "ab.png")  # the A/B picture: both stages' validation loss on one plot
    assert main(["plot-train", full, str(tmp_path / "pick"), "--compare", "loss", "--out", ab]) == 0
    assert open(ab, "rb").read()[:4] == b"\x89PNG"
    assert main(["plot-train", full, str(tmp_path / "pick")]) == 2  # several need --compare
    assert main(["plot-train", full, "--compare", "flow_error_mm"]) == 2  # and --out


@pytest.mark.slow
def test_overfit_one_batch(cfg, tmp_path):
    """FlowNet fits 4 fixed samples to under 12 mm mean flow error (about 110 mm untrained), and
    PickNet (on ground-truth
    flow) finds every first pick, within a few hundred CPU steps."""
    d = cfg["data"]["dir"]
    c = apply_overrides(
        cfg,
        [
            "flownet.steps=2000",
            "flownet.lr=0.003",
            "flownet.warmup_steps=20",
            "flownet.model.width=32",
            "flownet.pick_weight=1",
            "flownet.augment.rotate=false",
            "flownet.eval_every=2000",
            "flownet.log_every=2000",
            "flownet.ckpt_every=2000",
            "picknet.steps=800",
            "picknet.flow_input=gt",
            "picknet.model.width=32",
            "picknet.lr=0.003",
            "picknet.eval_every=800",
            "picknet.ckpt_every=800",
            "picknet.log_every=800",
        ],
    )
    # Overfit on 4 samples: the validation split is the training split.
    small = str(tmp_path / "four")
    os.makedirs(small)
    from ffan_jax.data.shards import read_shard, write_shard

    arrays, meta = read_shard(os.path.join(d, "train-00000.npz"))
    meta.pop("format_version")
    keep = {k: (v[:4] if k != "edges" else v) for k, v in arrays.items()}
    for split in ("train", "val"):
        write_shard(os.path.join(small, f"{split}-00000.npz"), keep, meta)
    with open(os.path.join(small, "config.json"), "w") as f:
        json.dump({"grid": 10}, f)
    c["data"]["dir"] = small
    val = train_stage(c, str(tmp_path / "of"), "flownet", progress=False)
    assert val["flow_error_mm"] < 12.0, val  # from about 110 mm untrained
    pv = train_stage(c, str(tmp_path / "ofp"), "picknet", progress=False)
    assert pv["pick1_accuracy"] == 1.0, pv


def test_data_parallel_matches_one_device(cfg, tmp_path):
    """The FlowNet step sharded over 2 host devices follows the 1-device run within float
    tolerance (same global batch, same per-sample augmentation keys)."""
    import subprocess
    import sys

    c = apply_overrides(
        cfg,
        ["flownet.steps=8", "flownet.eval_every=8", "flownet.ckpt_every=8", "flownet.log_every=1"],
    )
    one = str(tmp_path / "one")
    train_stage(c, one, "flownet", progress=False)
    two = str(tmp_path / "two")
    code = (
        "import json, sys; from ffan_jax.train.trainer import train_stage; import jax; "
        "assert len(jax.devices()) == 2; "
        f"train_stage(json.loads({json.dumps(json.dumps(c))}), {two!r}, 'flownet', "
        "progress=False)"
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    subprocess.run([sys.executable, "-c", code], check=True, env=env)
    losses = [
        [
            json.loads(r)["loss"]
            for r in open(os.path.join(d, "metrics.jsonl"))
            if json.loads(r)["kind"] == "train"
        ]
        for d in (one, two)
    ]
    np.testing.assert_allclose(losses[0], losses[1], rtol=1e-4)
    for a, b in zip(_params(one, "flownet"), _params(two, "flownet"), strict=True):
        # Adam's m / sqrt(v) turns reduction-order noise in near-zero gradients into a sizeable
        # fraction of a step, so parameters agree to within 5% of the total update budget.
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=0.05 * 3e-3 * 8)


def test_train_bench_worker_times_both_flownets():
    """`ffan bench train --edge-features`'s worker: the plain and the edge-feature FlowNet each
    run full train steps and report a positive rate (the bench's timing, at toy size)."""
    from ffan_jax.train.bench import _jax_worker

    for edge in (False, True):
        r = _jax_worker(6, 2, 16, 2, 2, 0, 1, edge)
        assert r["samples_per_second"] > 0 and r["ms_per_step"] > 0 and r["devices"] >= 1
