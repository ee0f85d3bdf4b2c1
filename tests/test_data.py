"""Dataset generation, storage, loading, augmentation and validation (on a small 10 x 10 cloth)."""

import glob
import json
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ffan_jax.data.actions import ActionConfig, sample_action
from ffan_jax.data.generate import DataConfig, generate
from ffan_jax.data.loader import augment_goal, batch_graph, load_split
from ffan_jax.data.shards import ShardError, read_shard, write_shard
from ffan_jax.data.symmetry import canonical_relabel
from ffan_jax.data.validate import validate_dataset
from ffan_jax.geometry import grid_symmetries

SMALL = DataConfig(
    seed=7,
    grid=10,
    episodes={"train": 6, "val": 2, "test": 0},
    episodes_per_shard=2,
    action=ActionConfig(min_actions=1, max_actions=2),
)


def _bytes(d):
    return {
        os.path.basename(p): open(p, "rb").read()
        for p in sorted(glob.glob(os.path.join(d, "*.npz")))
    }


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("ds"))
    generate(SMALL, d, workers=1)
    return d


def test_same_seed_same_bytes_and_splits_differ(small_dataset, tmp_path):
    again = str(tmp_path / "again")
    generate(SMALL, again, splits=("train", "val"), workers=2)
    a, b = _bytes(small_dataset), _bytes(again)
    assert sorted(a) == ["train-00000.npz", "train-00001.npz", "train-00002.npz", "val-00000.npz"]
    assert a == b
    # Splits draw from different seeds: no sample shared between train and val.
    train, val = load_split(small_dataset, "train"), load_split(small_dataset, "val")
    assert not any(np.array_equal(v, t) for v in val.arrays["goal"] for t in train.arrays["goal"])


def test_num_shards_split_adds_up(small_dataset, tmp_path):
    d = str(tmp_path / "split")
    for k in range(3):
        generate(SMALL, d, shard_index=k, num_shards=3, workers=1)
    assert _bytes(d) == _bytes(small_dataset)


def test_rerun_skips_finished_shards(small_dataset):
    before = {p: os.path.getmtime(p) for p in glob.glob(os.path.join(small_dataset, "*.npz"))}
    tot = generate(SMALL, small_dataset, workers=1)
    assert tot["shards_written"] == 0 and tot["shards_skipped"] == 4
    assert before == {p: os.path.getmtime(p) for p in before}


def test_killed_mid_shard_resumes_clean(small_dataset, tmp_path):
    d = str(tmp_path / "killed")
    code = (
        "from ffan_jax.data.actions import ActionConfig; "
        "from ffan_jax.data.generate import DataConfig, generate; "
        f"generate(DataConfig.from_json({SMALL.to_json()!r}), {d!r}, workers=1)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.time() + 120
    while not glob.glob(os.path.join(d, "train-00000.npz")) and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)  # well into the next shard
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    names = [os.path.basename(p) for p in glob.glob(os.path.join(d, "*.npz"))]
    assert names and len(names) < 4, names
    for p in glob.glob(os.path.join(d, "*.npz")):
        read_shard(p)  # every file under a shard's name is complete
    tot = generate(SMALL, d, workers=1)
    assert tot["shards_skipped"] == len(names)
    assert _bytes(d) == _bytes(small_dataset)
    assert not glob.glob(os.path.join(d, "*.tmp-*")), "stale temp files are cleared"
    assert validate_dataset(d)["ok"]


def test_loader_fixed_shapes(small_dataset):
    ds = load_split(small_dataset, "train")
    n = 100
    shapes = set()
    for batch in ds.batches(4, shuffle=True, seed=1, drop_last=False):
        g = batch["graph"]
        shapes.add((batch["obs"].shape, batch["flow"].shape, g.nodes.shape, g.senders.shape))
        assert batch["mask"].shape == (4,)
        assert g.n_node.tolist() == [n] * 4
    assert len(shapes) == 1, shapes
    ((obs_shape, _, node_shape, send_shape),) = shapes
    assert obs_shape == (4, n, 3) and node_shape == (4 * n, 3)
    assert send_shape == (4 * 2 * len(ds.edges),)
    last = list(ds.batches(4, shuffle=False, drop_last=False))[-1]
    assert last["mask"].sum() == len(ds) % 4 or len(ds) % 4 == 0
    # Graph edges never cross between clouds.
    g = batch_graph(np.zeros((3, n, 3)), ds.edges)
    assert np.all(g.senders // n == g.receivers // n)


def test_flow_labels_follow_augmentation(small_dataset):
    ds = load_split(small_dataset, "train")
    obs, goal, pv = ds.arrays["obs"][0], ds.arrays["goal"][0], ds.arrays["pick_vertex"][0]
    key = jax.random.PRNGKey(3)
    g, flow, place = augment_goal(key, obs, goal, pv, grid=10, relabel=False)
    g, flow, place = map(np.asarray, (g, flow, place))
    np.testing.assert_allclose(flow, g - obs, atol=1e-6)
    np.testing.assert_allclose(place[0], g[pv[0]], atol=1e-6)
    # A rigid motion about the vertical axis: pairwise distances and heights are unchanged.
    d0 = np.linalg.norm(goal[:, None] - goal[None], axis=-1)
    d1 = np.linalg.norm(g[:, None] - g[None], axis=-1)
    np.testing.assert_allclose(d0, d1, atol=1e-5)
    np.testing.assert_allclose(g[:, 2], goal[:, 2], atol=1e-6)
    assert np.abs(g - goal).max() > 1e-3


def test_relabel_rule_picks_the_unrotated_answer():
    n = 10
    i, j = np.divmod(np.arange(n * n), n)
    flat = np.stack([i * 0.03 - 0.135, j * 0.03 - 0.135, np.full(n * n, 0.002)], 1)
    for quarter in range(4):
        a = quarter * np.pi / 2
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        goal = flat.copy()
        goal[:, :2] = flat[:, :2] @ rot.T
        g, s, theta = canonical_relabel(flat, goal, n)
        # A rotated flat cloth is the flat cloth: the learned flow is zero, not a rotation.
        assert np.abs(np.asarray(g) - flat).max() < 1e-5
        assert abs(float(theta)) < 1e-4
    # A fold that is not symmetric keeps its identity labelling when unrotated.
    folded = flat.copy()
    folded[i < 3, 0] = -folded[i < 3, 0] - 0.09
    folded[i < 3, 2] += 0.004
    g, s, _ = canonical_relabel(folded, folded, n)
    assert int(s) == 0
    # Relabelling the goal by any grid symmetry gives the same canonical goal back.
    for perm in grid_symmetries(n):
        g2, _, _ = canonical_relabel(folded, folded[perm], n)
        np.testing.assert_allclose(np.asarray(g2), folded, atol=1e-5)


def test_sampled_actions_follow_the_distribution():
    rng = np.random.default_rng(0)
    n = 25
    i, j = np.divmod(np.arange(n * n), n)
    flat = np.stack([i * 0.29 / 24 - 0.145, j * 0.29 / 24 - 0.145, np.zeros(n * n)], 1)
    acfg = ActionConfig()
    near_corner, bimanual = 0, 0
    max_turn = np.sin(np.deg2rad(acfg.direction_noise_deg)) + 1e-9
    for _ in range(400):
        v, pick, place = sample_action(rng, flat, n, acfg)
        ii, jj = np.divmod(v[0], n)
        near_corner += min(ii, n - 1 - ii) <= 2 and min(jj, n - 1 - jj) <= 2
        bimanual += v[1] >= 0
        d = place[0, :2] - pick[0, :2]
        clipped = np.abs(place[0, :2]).max() >= 0.45 - 1e-9
        if clipped:
            continue
        assert acfg.min_distance - 1e-9 <= np.linalg.norm(d) <= acfg.max_distance + 1e-9
        u = d / np.linalg.norm(d)
        if v[1] >= 0:
            # Both arms move together, roughly perpendicular to the pick line, centre-side.
            np.testing.assert_allclose(place[1] - pick[1], place[0] - pick[0], atol=1e-9)
            line = pick[1, :2] - pick[0, :2]
            assert abs(np.dot(u, line / np.linalg.norm(line))) <= max_turn
            mid = 0.5 * (pick[0, :2] + pick[1, :2])
            normal = np.array([-line[1], line[0]])
            assert (
                np.sign(np.dot(u, normal)) == np.sign(np.dot(-mid, normal))
                or abs(np.dot(-mid, normal)) < 1e-3
            )
        else:
            to_centre = -pick[0, :2] / np.linalg.norm(pick[0, :2])
            assert np.dot(u, to_centre) >= np.cos(np.deg2rad(acfg.direction_noise_deg)) - 1e-9
    assert 0.85 < near_corner / 400 <= 1.0
    assert 0.6 < bimanual / 400 < 0.9


def test_corrupt_and_mismatched_files_give_clear_errors(small_dataset, tmp_path):
    d = tmp_path / "bad"
    d.mkdir()
    for p in glob.glob(os.path.join(small_dataset, "*")):
        (d / os.path.basename(p)).write_bytes(open(p, "rb").read())
    victim = d / "train-00001.npz"
    victim.write_bytes(victim.read_bytes()[:5000])
    with pytest.raises(ShardError, match="train-00001.npz"):
        read_shard(str(victim))
    report = validate_dataset(str(d))
    assert not report["ok"] and list(report["bad"]) == ["train-00001.npz"]
    with pytest.raises(ShardError, match="train-00001.npz"):
        load_split(str(d), "train")
    # A flow that disagrees with the positions is reported by shard name.
    arrays, meta = read_shard(str(d / "train-00000.npz"))
    arrays["flow"] = arrays["flow"] + 1e-3
    meta.pop("format_version")
    write_shard(str(d / "train-00000.npz"), arrays, meta)
    report = validate_dataset(str(d))
    assert "flow != goal - obs" in report["bad"]["train-00000.npz"]
    # Generating into a dataset made with another config refuses rather than mixing.
    with pytest.raises(ValueError, match="different config"):
        generate(DataConfig(seed=8, grid=10), str(d), workers=1)
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_split(str(tmp_path / "nothing"), "train")


def test_aligned_fraction_skips_rotation(small_dataset):
    ds = load_split(small_dataset, "train")
    obs, goal, pv = (jnp.asarray(ds.arrays[k][0]) for k in ("obs", "goal", "pick_vertex"))
    keys = jax.random.split(jax.random.key(0), 64)

    def angle(frac):
        g, _, _ = jax.vmap(
            lambda k: augment_goal(k, obs, goal, pv, grid=10, relabel=False, aligned_fraction=frac)
        )(keys)
        d = g[:, :, :2] - g[:, :, :2].mean(1, keepdims=True)  # rotation shows in centred xy
        d0 = goal[:, :2] - goal[:, :2].mean(0)
        return np.asarray(jnp.max(jnp.abs(d - d0[None]), axis=(1, 2)))

    assert np.all(angle(0.0) > 1e-4)
    assert np.all(angle(1.0) < 1e-5)
    frac = np.mean(angle(0.5) < 1e-5)
    assert 0.25 < frac < 0.75


def test_up_to_step_keeps_the_early_states_only(tiny_data):
    from ffan_jax.data.loader import load_split

    train = load_split(tiny_data, "train")
    flat = train.up_to_step(0)
    assert 0 < len(flat) < len(train) and (flat.arrays["step"] == 0).all()
    assert len(train.up_to_step(int(train.arrays["step"].max()))) == len(train)
    with pytest.raises(ValueError, match="episode step"):
        train.up_to_step(-1)


def test_an_action_whose_grasp_slipped_is_not_a_sample():
    """With a grasp force limit below any fold's pull every grasp lets go: the episode runs its
    actions but keeps no (obs, goal) pair, whose action label would be wrong."""
    from ffan_jax.data.generate import generate_episode
    from ffan_jax.sim.cloth import ClothConfig, ClothSim

    cfg = DataConfig(grid=12, sim={"grasp_max_force": 1e-4})  # the data config's simulator
    assert cfg.cloth_config() == ClothConfig(grid=12, grasp_max_force=1e-4)
    timings = {}
    sim = ClothSim(cfg.cloth_config())
    rng = np.random.default_rng(0)
    assert generate_episode(sim, rng, cfg, 0, timings) == []
    n = np.random.default_rng(0).integers(cfg.action.min_actions, cfg.action.max_actions + 1)
    assert timings["slipped"] == n and timings.get("diverged", 0) == 0
    sim.close()


def test_the_data_config_names_its_simulator_and_a_dataset_of_another_is_refused(
    small_dataset, tmp_path
):
    """DataConfig.sim holds ClothConfig overrides: they key their own cache directory (the
    default's key is unchanged), and simulator.json records every simulator setting of a
    dataset, so that one made by another simulator is refused, naming the setting."""
    from ffan_jax.cache import config_hash
    from ffan_jax.data.generate import check_simulator, generate_shard, simulator_record
    from ffan_jax.sim.cloth import ClothConfig, ClothSim

    drag = DataConfig(**{**SMALL.__dict__, "sim": {"vertical_drag": 20.0}})
    assert "sim" not in SMALL.to_json() and drag.to_json()["sim"] == {"vertical_drag": 20.0}
    assert config_hash(drag.to_json()) != config_hash(SMALL.to_json())
    assert DataConfig.from_json(drag.to_json()) == drag
    stable = DataConfig(sim={"table_solimp": [0.95, 0.99, 0.001]})  # JSON lists as tuples
    assert stable.cloth_config().table_solimp == (0.95, 0.99, 0.001)
    for bad, match in (({"grid": 12}, "grid"), ({"nofield": 1}, "nofield"), ([], "dict")):
        with pytest.raises(ValueError, match=match):
            DataConfig(sim=bad)
    with pytest.raises(ValueError, match="vertical_drag"):
        DataConfig(sim={"vertical_drag": -1.0})
    # The generator wrote the record; a simulator with other settings is refused by name.
    rec = json.load(open(os.path.join(small_dataset, "simulator.json")))
    assert rec == simulator_record(SMALL) and rec["grid"] == 10 and rec["vertical_drag"] == 50.0
    d = tmp_path / "other-sim"
    d.mkdir()
    for name in ("config.json", "train-00000.npz"):
        (d / name).write_bytes(open(os.path.join(small_dataset, name), "rb").read())
    (d / "simulator.json").write_text(json.dumps({**rec, "vertical_drag": 20.0}))
    for call in (
        lambda: generate(SMALL, str(d), workers=1),
        lambda: check_simulator(str(d), SMALL),
    ):
        with pytest.raises(ValueError, match=r"other settings .*'vertical_drag': \(20.0, 50.0\)"):
            call()
    # A setting added to ClothConfig since the record is not a difference at its default only.
    (d / "simulator.json").write_text(json.dumps({k: v for k, v in rec.items() if k != "mass"}))
    check_simulator(str(d), SMALL)
    heavy = DataConfig(**{**SMALL.__dict__, "sim": {"mass": 0.01}})
    with pytest.raises(ValueError, match=r"'mass': \(None, 0.01\)"):
        check_simulator(str(d), heavy)
    # A dataset from before the record gets one; a passed-in simulator must be the config's.
    os.remove(d / "simulator.json")
    check_simulator(str(d), SMALL)
    assert json.load(open(d / "simulator.json")) == rec
    sim = ClothSim(ClothConfig(grid=10, vertical_drag=20.0))
    with pytest.raises(ValueError, match="not the one the data config asks for"):
        generate_shard(SMALL, "train", 0, str(tmp_path), sim=sim)
    sim.close()
