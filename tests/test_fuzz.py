"""Bad-input fuzzing (hypothesis) of the public functions: RANSAC, the policy, iterative flow,
the metrics, shard loading, rendering and the simulator's primitive.

Inputs: NaN or inf points, mismatched or zero N, wrong dtypes and ranks, duplicate or collinear
points, huge coordinates, and picks off the cloth. Each call either raises a clear
ValueError/TypeError (ShardError for files) or returns finite results: a NaN is never passed
on silently.

The default suite runs FUZZ examples per property (the count is in each test's settings); the
slow suite (`make test-slow`) reruns every property with SLOW_FUZZ examples.
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

FUZZ = 25
SLOW_FUZZ = 300

ERRORS = (ValueError, TypeError)

_finite = st.floats(-0.25, 0.25, width=32)
_any = st.one_of(
    _finite,
    st.sampled_from([np.nan, np.inf, -np.inf, 1e30, -1e30, 0.0]),
)


@st.composite
def clouds(draw, sizes=(0, 1, 2, 3, 5, 16), dims=(3,), bad=True):
    """A float array (N, 3) (sometimes another rank, dtype or width), with a pattern: random,
    all duplicates, collinear, or huge coordinates; some entries NaN/inf when `bad`."""
    n = draw(st.sampled_from(sizes))
    d = draw(st.sampled_from(dims))
    pattern = draw(st.sampled_from(["random", "duplicate", "collinear", "huge"]))
    x = draw(hnp.arrays(np.float32, (n, d), elements=_any if bad else _finite))
    if pattern == "duplicate" and n:
        x[:] = x[:1]
    elif pattern == "collinear" and n:
        t = np.linspace(-0.1, 0.1, n, dtype=np.float32)[:, None]
        x = (t * np.ones((1, d), np.float32)).astype(np.float32)
    elif pattern == "huge":
        x = x * np.float32(1e6)
    kind = draw(st.sampled_from(["ok", "ok", "ok", "int", "rank1", "rank3"]))
    if kind == "int":
        with np.errstate(invalid="ignore"):
            return np.clip(np.nan_to_num(x, posinf=0, neginf=0), -1e6, 1e6).astype(np.int32)
    if kind == "rank1":
        return x.reshape(-1)
    if kind == "rank3":
        return x[None]
    return x


def _fuzz(*strategies, **kw_strategies):
    """Decorate a property: returns (test with FUZZ examples, slow twin with SLOW_FUZZ)."""
    common = dict(deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)

    def deco(prop):
        def make(n):
            return settings(max_examples=n, **common)(given(*strategies, **kw_strategies)(prop))

        return make(FUZZ), pytest.mark.slow(make(SLOW_FUZZ))

    return deco


# ---------------------------------------------------------------------------- RANSAC
def _ransac_prop(points, flow, use_mask):
    from ffan_jax.align import RansacConfig, ransac_align

    cfg = RansacConfig(hypotheses=64, chunk=64, refit_iters=1)
    mask = None
    if use_mask and np.ndim(points) >= 1:
        mask = np.ones(np.shape(points)[:1], bool)
    try:
        res = ransac_align(points, flow, jax.random.key(0), cfg, mask)
    except ERRORS:
        return
    assert np.all(np.isfinite(np.asarray(res.rotation)))
    assert np.all(np.isfinite(np.asarray(res.translation)))
    assert int(res.score) >= 0
    if not bool(res.valid):
        np.testing.assert_array_equal(np.asarray(res.rotation), np.eye(3))
    else:
        r = np.asarray(res.rotation, np.float64)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-3)


def _ransac(points, flow, use_mask):
    _ransac_prop(points, flow, use_mask)


test_ransac_fuzz, test_ransac_fuzz_slow = _fuzz(clouds(), clouds(), st.booleans())(_ransac)


def _ransac_same_shape(points, use_mask):
    # Same N both sides, finite flow: degenerate geometry must still give a finite answer.
    _ransac_prop(points, np.zeros_like(points), use_mask)


test_ransac_degenerate_fuzz, test_ransac_degenerate_fuzz_slow = _fuzz(
    clouds(sizes=(16,), bad=False), st.booleans()
)(_ransac_same_shape)


# ---------------------------------------------------------------------------- metrics
def _metrics(a, b, grid):
    from ffan_jax.eval.metrics import aligned_distance, particle_distance

    for fn in (particle_distance, lambda x, y: aligned_distance(x, y, grid)):
        try:
            out = float(fn(a, b))
        except ERRORS:
            continue
        assert np.isfinite(out) and out >= 0


test_metrics_fuzz, test_metrics_fuzz_slow = _fuzz(clouds(), clouds(), st.sampled_from([0, 1, 4]))(
    _metrics
)


# ---------------------------------------------------------------------------- policy
@pytest.fixture(scope="module")
def tiny_policy():
    """Random-weight FFAN and FFN policies on a 4 x 4 cloth (16 nodes)."""
    from flax import nnx

    from ffan_jax.align import RansacConfig
    from ffan_jax.baselines.ffn.policy import FFNPolicyConfig, make_ffn_policy
    from ffan_jax.baselines.ffn.raster import ImageCamera, grid_triangles
    from ffan_jax.data.loader import single_graph
    from ffan_jax.models import create_model
    from ffan_jax.policy import PolicyConfig, make_policy

    edges = set()
    for a, b, c in grid_triangles(4).tolist():
        edges |= {tuple(sorted(e)) for e in ((a, b), (b, c), (a, c))}
    graph = single_graph(np.array(sorted(edges), np.int32), 16)
    fl = create_model("flownet", {"width": 8, "heads": 2, "query_block": 0})
    pk = nnx.Dict(
        {
            "picknet1": create_model("picknet1", {"width": 8, "heads": 2}),
            "picknet2": create_model("picknet2", {"width": 8, "heads": 2}),
        }
    )
    (fgd, fp), (pgd, pp) = nnx.split(fl), nnx.split(pk)
    ffan = make_policy(
        {"flownet": fgd, "picknet": pgd},
        PolicyConfig(iterations=2, ransac=RansacConfig(hypotheses=64, chunk=64, in_plane=True)),
    )
    ffl = create_model("ffn_flownet", {"image_size": 32})
    fpk = nnx.Dict(
        {
            "picknet1": create_model("ffn_picknet1", {"image_size": 32, "width": 8}),
            "picknet2": create_model("ffn_picknet2", {"image_size": 32, "width": 8}),
        }
    )
    (gfd, gfp), (gpd, gpp) = nnx.split(ffl), nnx.split(fpk)
    ffn = make_ffn_policy({"flownet": gfd, "picknet": gpd}, FFNPolicyConfig(camera=ImageCamera(32)))
    return graph, [
        (jax.jit(ffan), {"flownet": fp, "picknet": pp}, ffan),
        (jax.jit(ffn), {"flownet": gfp, "picknet": gpp}, ffn),
    ]


def _check_action(act):
    for k in range(2):
        if bool(act.arms[k]):
            assert np.all(np.isfinite(np.asarray(act.pick[k])))
            assert np.all(np.isfinite(np.asarray(act.place[k])))
    assert np.all(np.isfinite(np.asarray(act.rotation)))


def _policy_prop(tiny_policy, obs, goal):
    from ffan_jax.geometry import check_clouds

    graph, policies = tiny_policy
    try:
        check_clouds(3, obs=obs, goal=goal)  # the policies' own eager check
    except ERRORS:
        for _, params, raw in policies:
            with pytest.raises(ERRORS):
                raw(params, obs, goal, graph, jax.random.key(0))
        return
    for jitted, params, _ in policies:
        try:
            act = jitted(params, obs, goal, graph, jax.random.key(0))
        except ERRORS:
            continue
        _check_action(act)


def _policy(tiny_policy, obs, goal):
    _policy_prop(tiny_policy, obs, goal)


test_policy_fuzz, test_policy_fuzz_slow = _fuzz(
    obs=clouds(sizes=(0, 2, 16, 9)),
    goal=clouds(sizes=(16, 9)),
)(_policy)


def _policy_valid(tiny_policy, obs, shift):
    """Finite clouds of the right size, degenerate or huge: a finite action (or a clear error)."""
    if obs.ndim == 2 and obs.shape[-1] == 3 and obs.dtype == np.float32:
        goal = obs + np.float32(shift)
        _policy_prop(tiny_policy, obs, goal)


test_policy_valid_fuzz, test_policy_valid_fuzz_slow = _fuzz(
    obs=clouds(sizes=(16,), bad=False), shift=st.floats(-0.2, 0.2)
)(_policy_valid)


def test_iterative_flow_rejects_k0():
    from ffan_jax.policy import iterative_flow

    with pytest.raises(ValueError, match="iterations"):
        iterative_flow(lambda o, g: g - o, jnp.zeros((3, 3)), jnp.zeros((3, 3)), 0)


# ---------------------------------------------------------------------------- rendering
def _render(points):
    from ffan_jax.baselines.ffn.raster import ImageCamera, render_depth

    try:
        img = render_depth(ImageCamera(32), jnp.asarray(points), 4, 0.1)
    except ERRORS:
        return
    img = np.asarray(img)
    # Non-finite vertices never leak into the image: their triangles are not drawn.
    assert np.all(np.isfinite(img)) and np.all(img >= 0)


test_render_fuzz, test_render_fuzz_slow = _fuzz(clouds(sizes=(16,)))(_render)


# ---------------------------------------------------------------------------- shards
def _shard_bytes(tmp_path_factory, blob, cut):
    from ffan_jax.data.shards import ShardError, read_shard, write_shard

    d = tmp_path_factory.mktemp("fz")
    good = str(d / "train-00000.npz")
    write_shard(good, {"obs": np.zeros((2, 4, 3), np.float32)}, {"split": "train"})
    raw = open(good, "rb").read()
    for name, data in (("random", blob), ("truncated", raw[: cut % max(len(raw), 1)])):
        p = str(d / f"{name}-00001.npz")
        with open(p, "wb") as f:
            f.write(data)
        with pytest.raises(ShardError, match=os.path.basename(p)):
            read_shard(p)


test_shard_fuzz, test_shard_fuzz_slow = _fuzz(st.binary(max_size=4096), st.integers(0, 10_000))(
    _shard_bytes
)


# ---------------------------------------------------------------------------- simulator
@pytest.fixture(scope="module")
def sim10():
    from ffan_jax.sim import ClothConfig, ClothSim

    sim = ClothSim(ClothConfig(grid=10))
    yield sim
    sim.close()


_pick_values = st.one_of(st.floats(-0.6, 0.6), st.sampled_from([np.nan, np.inf, -np.inf, 1e9, 0.0]))


def _primitive(sim10, pick, place, shape):
    """Mostly picks off the cloth or out of the workspace, NaN rows and bad shapes."""
    sim10.reset()
    if shape != (2, 3):
        pick = np.resize(pick, shape)
        place = np.resize(place, shape)
    try:
        sim10.pick_and_place(pick, place)
    except ERRORS:
        pass
    assert np.all(np.isfinite(sim10.positions()))


test_primitive_fuzz, test_primitive_fuzz_slow = _fuzz(
    pick=hnp.arrays(np.float64, (2, 3), elements=_pick_values),
    place=hnp.arrays(np.float64, (2, 3), elements=_pick_values),
    shape=st.sampled_from([(2, 3), (2, 3), (3, 3), (2,), (6,)]),
)(_primitive)
