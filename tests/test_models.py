"""Model shapes, permutation equivariance, rotation, padding invariance, and the factory."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ffan_jax.data.loader import batch_graph
from ffan_jax.models import create_model
from ffan_jax.models.attention import attend
from ffan_jax.sim import ClothConfig, ClothSim

GRID = 6


@pytest.fixture(scope="module")
def mesh():
    sim = ClothSim(ClothConfig(grid=GRID))
    return sim.flat_positions.astype(np.float32), sim.edges


def _clouds(flat, b, seed=0):
    rng = np.random.default_rng(seed)
    obs = np.stack([flat + 0.01 * rng.standard_normal(flat.shape) for _ in range(b)])
    goal = obs + rng.uniform(-0.05, 0.05, (b, 1, 3)) + 0.005 * rng.standard_normal(obs.shape)
    return obs.astype(np.float32), goal.astype(np.float32)


@pytest.mark.parametrize("name,features", [("flownet", 3), ("picknet1", 6), ("picknet2", 7)])
def test_shapes(mesh, name, features):
    flat, edges = mesh
    b, n = 3, GRID * GRID
    g = batch_graph(np.zeros((b, n, 3)), edges)
    m = create_model(name, {"width": 16, "heads": 2})
    x = jnp.ones((b, n, features))
    if name == "flownet":
        out = m(g, x, x + 0.1)
        assert out.shape == (b, n, 3)
    else:
        assert m(g, x).shape == (b, n) and m.logits(g, x).shape == (b, n)
        assert jnp.all((m(g, x) >= 0) & (m(g, x) <= 1))


def test_factory_rejects_unknown():
    with pytest.raises(ValueError, match="unknown model"):
        create_model("flownet9", {})
    with pytest.raises(ValueError, match="unknown model config"):
        create_model("flownet", {"depth": 3})
    with pytest.raises(ValueError, match="divisible"):
        create_model("flownet", {"width": 10, "heads": 4})
    with pytest.raises(ValueError, match="unknown transformer"):
        create_model("flownet", {"transformer": "perceiver"})
    with pytest.raises(ValueError, match="FlowNet field"):
        create_model("picknet1", {"transformer": "dcp"})
    with pytest.raises(ValueError, match="edge_features must be true or false"):
        create_model("flownet", {"edge_features": "yes"})
    with pytest.raises(ValueError, match="global_context must be true or false"):
        create_model("picknet2", {"global_context": 1})
    with pytest.raises(ValueError, match="PickNet field"):
        create_model("flownet", {"global_context": True})


def test_picknet_global_context_sees_the_whole_cloth_and_ignores_padding(mesh):
    """With global_context a node's logit moves when a far node's features change (beyond the
    three GAT hops), without it it does not; padded nodes change nothing either way."""
    flat, edges = mesh
    n = GRID * GRID
    obs, goal = _clouds(flat, 1)
    x = np.concatenate([obs, goal - obs], -1)
    far = x.copy()
    far[0, n - 1, 3:] += 0.5  # the opposite corner's flow, 2 * (GRID - 1) hops from node 0
    g = batch_graph(obs, edges)
    for options, moves in (({}, False), ({"global_context": True}, True)):
        m = create_model("picknet1", {"width": 16, "heads": 2, **options})
        d = abs(float(m.logits(g, x)[0, 0]) - float(m.logits(g, far)[0, 0]))
        assert (d > 1e-4) == moves, (options, d)
    m = create_model("picknet1", {"width": 16, "heads": 2, "global_context": True})
    base = np.asarray(m.logits(g, x))
    # Padded: 4 extra nodes with large features and no edges, masked out.
    xp = np.concatenate([x, 5.0 * np.ones((1, 4, 6), np.float32)], 1)
    gp = batch_graph(np.zeros((1, n + 4, 3)), edges)
    mask = np.concatenate([np.ones((1, n)), np.zeros((1, 4))], 1).astype(np.float32)
    out = np.asarray(m.logits(gp, xp, jnp.asarray(mask)))
    np.testing.assert_allclose(out[:, :n], base, atol=2e-5)
    assert np.all(out[:, n:] <= -1e8)


def test_dcp_transformer_shapes_and_context():
    """DCP's T: (B, N, F) out, and, unlike the plain cross-attention, an observation node's
    output depends on the other observation nodes (its self-attention), not only on the goal."""
    from flax import nnx

    from ffan_jax.models.attention import CrossAttention, DCPTransformer

    rng = np.random.default_rng(0)
    o, g = (jnp.asarray(rng.standard_normal((2, 9, 8)), jnp.float32) for _ in range(2))
    dcp = DCPTransformer(8, 2, rngs=nnx.Rngs(0))
    cross = CrossAttention(8, 2, rngs=nnx.Rngs(0))
    assert dcp(o, g).shape == (2, 9, 8)
    o2 = o.at[:, 1:].set(jnp.asarray(rng.standard_normal((2, 8, 8)), jnp.float32))  # all but 0
    assert not np.allclose(dcp(o, g)[:, 0], dcp(o2, g)[:, 0], atol=1e-4)
    np.testing.assert_allclose(cross(o, g)[:, 0], cross(o2, g)[:, 0], atol=1e-6)


VARIANTS = [("cross", False), ("dcp", False), ("cross", True)]  # (transformer, edge_features)


@pytest.mark.parametrize("transformer,edge_features", VARIANTS)
def test_flownet_permutation_equivariance(mesh, transformer, edge_features):
    flat, edges = mesh
    n = GRID * GRID
    obs, goal = _clouds(flat, 2)
    m = create_model(
        "flownet",
        {"width": 16, "heads": 2, "transformer": transformer, "edge_features": edge_features},
    )
    base = np.asarray(m(batch_graph(obs, edges), obs, goal))
    perm = np.random.default_rng(1).permutation(n)
    inv = np.argsort(perm)
    # Relabel node k as inv[k]: positions move to new slots, edges are renamed.
    pedges = inv[edges]
    out = np.asarray(m(batch_graph(obs[:, perm], pedges), obs[:, perm], goal[:, perm]))
    np.testing.assert_allclose(out, base[:, perm], atol=2e-5)


PICK_VARIANTS = [{}, {"edge_features": True}, {"global_context": True}]


@pytest.mark.parametrize("options", PICK_VARIANTS)
def test_picknet_permutation_equivariance(mesh, options):
    flat, edges = mesh
    n = GRID * GRID
    obs, goal = _clouds(flat, 2)
    x = np.concatenate([obs, goal - obs], -1)
    m = create_model("picknet1", {"width": 16, "heads": 2, **options})
    base = np.asarray(m(batch_graph(obs, edges), x))
    perm = np.random.default_rng(2).permutation(n)
    out = np.asarray(m(batch_graph(obs, np.argsort(perm)[edges]), x[:, perm]))
    np.testing.assert_allclose(out, base[:, perm], atol=2e-5)


def test_rotation_runs_and_equivariance_is_measured(mesh):
    """Both clouds rotated about z: the model runs and stays finite. It is not equivariant by
    construction (positions are raw features); the error is measured, not required to vanish."""
    flat, edges = mesh
    obs, goal = _clouds(flat, 2)
    m = create_model("flownet", {"width": 16, "heads": 2})
    g = batch_graph(obs, edges)
    f0 = np.asarray(m(g, obs, goal))
    a = np.pi / 3
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], np.float32)
    f1 = np.asarray(m(g, obs @ rot.T, goal @ rot.T))
    assert np.all(np.isfinite(f1))
    target = (goal - obs) @ rot.T
    from ffan_jax.train.losses import flow_loss

    loss = flow_loss(
        jnp.asarray(f1), jnp.asarray(target), jnp.array([[0, -1], [1, 2]]), jnp.ones(2)
    )
    assert np.isfinite(float(loss))
    err = np.abs(f1 - f0 @ rot.T).mean()
    print(f"untrained FlowNet equivariance error under a 60 deg turn: {err * 1000:.3f} mm")


@pytest.mark.parametrize("transformer,edge_features", VARIANTS)
def test_padding_invariance(mesh, transformer, edge_features):
    flat, edges = mesh
    n = GRID * GRID
    obs, goal = _clouds(flat, 2)
    m = create_model(
        "flownet",
        {"width": 16, "heads": 2, "transformer": transformer, "edge_features": edge_features},
    )
    p = create_model("picknet2", {"width": 16, "heads": 2})
    base = np.asarray(m(batch_graph(obs, edges), obs, goal))
    x = np.concatenate([obs, goal - obs, np.ones((2, n, 1), np.float32)], -1)
    pbase = np.asarray(p(batch_graph(obs, edges), x))
    # Pad each cloud with 7 junk nodes (huge coordinates) and junk edges among them.
    pad = 7
    junk = np.full((2, pad, 3), 50.0, np.float32)
    obs_p, goal_p = np.concatenate([obs, junk], 1), np.concatenate([goal, -junk], 1)
    extra = np.array([[n + i, n + (i + 1) % pad] for i in range(pad)] + [[0, n], [n + 1, 3]])
    edges_p = np.concatenate([edges, extra])
    mask = np.concatenate([np.ones((2, n)), np.zeros((2, pad))], 1).astype(np.float32)
    gp = batch_graph(obs_p, edges_p)
    out = np.asarray(m(gp, obs_p, goal_p, node_mask=mask))
    np.testing.assert_allclose(out[:, :n], base, atol=2e-5)
    assert np.all(out[:, n:] == 0)
    xp = np.concatenate([x, np.full((2, pad, 7), 9.0, np.float32)], 1)
    pout = np.asarray(p(gp, xp, node_mask=mask))
    np.testing.assert_allclose(pout[:, :n], pbase, atol=2e-5)
    assert np.all(pout[:, n:] < 1e-6)


def test_edge_features_add_exactly_their_own_term(mesh):
    """A FlowNet with relative-position edge features, its edge weights zeroed and every other
    weight copied from a plain FlowNet, computes the plain one's flow; with its own edge
    weights it does not. A layer built for edge features refuses to run without them."""
    from flax import nnx

    flat, edges = mesh
    obs, goal = _clouds(flat, 2)
    g = batch_graph(obs, edges)
    plain = create_model("flownet", {"width": 16, "heads": 2})
    edged = create_model("flownet", {"width": 16, "heads": 2, "edge_features": True})
    own = np.asarray(edged(g, obs, goal))
    state = nnx.state(edged, nnx.Param)
    flat_p = dict(nnx.to_flat_state(nnx.state(plain, nnx.Param)))
    for path, var in nnx.to_flat_state(state):
        var[...] = flat_p[path][...] if path in flat_p else jnp.zeros_like(var[...])
    nnx.update(edged, state)
    np.testing.assert_allclose(
        np.asarray(edged(g, obs, goal)), np.asarray(plain(g, obs, goal)), atol=1e-6
    )
    assert np.abs(own - np.asarray(plain(g, obs, goal))).max() > 1e-4
    with pytest.raises(ValueError, match="edge features"):
        edged.encoder.layers[0](jnp.ones((GRID * GRID, 3)), g.senders, g.receivers)


def test_relative_edge_features_match_the_per_edge_definition(mesh):
    """GATLayer's per-node computation of the relative edge term equals the definition edge by
    edge: logit a_s.h_j + a_d.h_i + a_e.W_e(p_j - p_i), message W h_j + W_e (p_j - p_i)."""
    from flax import nnx

    from ffan_jax.models.gat import GATLayer, segment_softmax

    flat, edges = mesh
    n = GRID * GRID
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.standard_normal((n, 5)), jnp.float32)
    p = jnp.asarray(rng.standard_normal((n, 3)), jnp.float32)
    layer = GATLayer(5, 4, 2, rngs=nnx.Rngs(0), rel_features=3)
    snd, rcv = jnp.asarray(edges[:, 0]), jnp.asarray(edges[:, 1])
    out = np.asarray(layer(x, snd, rcv, rel=p))
    s = jnp.concatenate([snd, jnp.arange(n)])
    r = jnp.concatenate([rcv, jnp.arange(n)])
    h = jnp.einsum("vf,fhc->vhc", x, layer.proj[...])
    he = jnp.einsum("ed,dhc->ehc", p[s] - p[r], layer.edge_proj[...])  # (E + V, H, C)
    logit = (
        jnp.einsum("ehc,hc->eh", h[s], layer.att_src[...])
        + jnp.einsum("ehc,hc->eh", h[r], layer.att_dst[...])
        + jnp.einsum("ehc,hc->eh", he, layer.att_edge[...])
    )
    alpha = segment_softmax(jax.nn.leaky_relu(logit, 0.2), r, n)
    ref = jax.ops.segment_sum(alpha[:, :, None] * (h[s] + he), r, num_segments=n)
    ref = ref.reshape(n, -1) + layer.bias[...]
    np.testing.assert_allclose(out, np.asarray(ref), atol=1e-5)


@pytest.mark.parametrize("block", [7, 16])
def test_blocked_attention_equals_plain(block):
    rng = np.random.default_rng(0)
    q, k, v = (jnp.asarray(rng.standard_normal((2, 37, 2, 8)), jnp.float32) for _ in range(3))
    mask = jnp.asarray(rng.random((2, 37)) > 0.2, jnp.float32)
    ref = attend(q, k, v, 0, mask)
    np.testing.assert_allclose(attend(q, k, v, block, mask), ref, atol=1e-5)
    f = lambda q, k, v, b: jnp.sum(attend(q, k, v, b, mask) ** 2)  # noqa: E731
    g0 = jax.grad(f, argnums=(0, 1, 2))(q, k, v, 0)
    g1 = jax.grad(f, argnums=(0, 1, 2))(q, k, v, block)
    for a, b in zip(g0, g1, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-4)


def test_segment_softmax_matches_jraph():
    import jraph

    from ffan_jax.models.gat import segment_softmax

    rng = np.random.default_rng(0)
    logits = jnp.asarray(rng.standard_normal((40, 3)) * 5, jnp.float32)
    seg = jnp.asarray(rng.integers(0, 7, 40))
    np.testing.assert_allclose(
        segment_softmax(logits, seg, 7), jraph.segment_softmax(logits, seg, 7), atol=1e-6
    )
    w = jnp.asarray(rng.standard_normal((40, 3)), jnp.float32)
    g0 = jax.grad(lambda x: jnp.sum(w * jraph.segment_softmax(x, seg, 7)))(logits)
    g1 = jax.grad(lambda x: jnp.sum(w * segment_softmax(x, seg, 7)))(logits)
    np.testing.assert_allclose(g1, g0, atol=1e-5)


def _refined(seed=0, width=16, neighbours=4, scale=0.1):
    """A FlowNet with a local refinement whose parameters are all random (the trained one's
    last layer starts at zero, which would hide what it reads)."""
    from flax import nnx

    m = create_model(
        "flownet",
        {"width": width, "heads": 2, "edge_features": True, "refine_neighbours": neighbours},
        seed=seed,
    )
    gd, params = nnx.split(m)
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.key(seed + 7), len(leaves))
    leaves = [x + scale * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
    return nnx.merge(gd, jax.tree.unflatten(tree, leaves))


def test_local_refinement_matches_its_per_point_definition():
    """Each point's correction, computed point by point in numpy: its destination's k nearest
    real goal points (padded ones never count), their offsets in cm, one shared layer on the
    point's and each neighbour's features and the offset, max- and mean-pooled, then two dense
    layers; and a goal with fewer real points than k pools over those it has."""
    rng = np.random.default_rng(3)
    r = _refined(neighbours=4).refine
    f, n, m = 16, 12, 9
    c_o = jnp.asarray(rng.standard_normal((1, n, f)), jnp.float32)
    c_g = jnp.asarray(rng.standard_normal((1, m, f)), jnp.float32)
    dest = jnp.asarray(rng.uniform(-1, 1, (1, n, 3)), jnp.float32)  # decimetres
    goal = jnp.asarray(rng.uniform(-1, 1, (1, m, 3)), jnp.float32)

    def lin(layer, x):
        b = 0.0 if layer.bias is None else np.asarray(layer.bias[...])
        return x @ np.asarray(layer.kernel[...]) + b

    def reference(mask):
        real = np.flatnonzero(mask)
        out = []
        for i in range(n):
            d = np.linalg.norm(np.asarray(goal[0, real]) - np.asarray(dest[0, i]), axis=1)
            nb = real[np.argsort(d)[:4]]
            off = 10.0 * (np.asarray(goal[0, nb]) - np.asarray(dest[0, i]))
            h = np.maximum(
                lin(r.obs_in, np.asarray(c_o[0, i]))
                + lin(r.goal_in, np.asarray(c_g[0, nb]))
                + lin(r.offset_in, off),
                0.0,
            )
            pooled = np.concatenate([np.asarray(c_o[0, i]), h.max(0), h.mean(0)])
            out.append(lin(r.out, np.maximum(lin(r.hidden, pooled), 0.0)))
        return np.stack(out)

    for mask in (np.ones(m, bool), np.arange(m) < 6, np.arange(m) < 3):
        got = np.asarray(r(c_o, dest, goal, c_g, jnp.asarray(mask[None], jnp.float32)))[0]
        np.testing.assert_allclose(got, reference(mask), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="refine_neighbours must be an integer >= 1"):
        create_model("flownet", {"width": 16, "heads": 2, "refine_neighbours": -1})
    for bad in (-1, True, 1.5):
        with pytest.raises(ValueError, match="cross_blocks must be an integer >= 0"):
            create_model("flownet", {"width": 16, "heads": 2, "cross_blocks": bad})
    with pytest.raises(ValueError, match="'cross_blocks' is a FlowNet field"):
        create_model("picknet1", {"width": 16, "heads": 2, "cross_blocks": 1})


@pytest.mark.parametrize(
    "added", [{"refine_neighbours": 4}, {"cross_blocks": 2}], ids=["refine", "blocks"]
)
def test_init_partial_carries_the_trained_parameters_over(tmp_path, added):
    """A stage whose model adds a refinement or rounds of matching to its init's starts from
    the init's trained parameters, the added ones left fresh, so it computes the trained
    model's flow (their last layers are zero); without `init_partial` the configs must be
    equal, and a model that has no place for a trained parameter is refused by name."""
    import json

    from flax import nnx

    from ffan_jax.checkpoints import save_params
    from ffan_jax.train.runs import init_params

    base_cfg = {"width": 16, "heads": 2, "edge_features": True}
    trained = create_model("flownet", base_cfg, seed=1)
    run = tmp_path / "flownet"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"seed": 0, "flownet": {"model": base_cfg}}))
    save_params(str(run), 10, nnx.split(trained)[1])
    new_cfg = {**base_cfg, **added}
    cfg = {
        "flownet": {"model": base_cfg},
        "camera_flownet": {"model": new_cfg, "init": "flownet", "init_partial": True},
    }
    fresh = create_model("flownet", new_cfg, seed=2)
    gd, params = nnx.split(fresh)
    started = nnx.merge(gd, init_params("flownet", str(run), "camera_flownet", cfg, params))
    flat = np.asarray(ClothSim(ClothConfig(grid=GRID)).flat_positions, np.float32)
    from ffan_jax.models.graphs import batch_neighbour_graph

    o = jnp.asarray(flat[None])
    g = o + jnp.asarray([0.03, 0.01, 0.0])
    mask = jnp.ones((1, len(flat)), bool)
    gr = batch_neighbour_graph(o, mask, 6)
    args = (gr, o, g, mask.astype(jnp.float32), batch_neighbour_graph(g, mask, 6))
    np.testing.assert_allclose(started(*args), trained(*args), atol=1e-6)
    cfg["camera_flownet"]["init_partial"] = False
    with pytest.raises(ValueError, match="must equal"):
        init_params("flownet", str(run), "camera_flownet", cfg, params)
    narrow = {**new_cfg, "width": 8}
    cfg["camera_flownet"] = {"model": narrow, "init": "flownet", "init_partial": True}
    small = nnx.split(create_model("flownet", narrow))[1]
    with pytest.raises(ValueError, match="have no place of that shape"):
        init_params("flownet", str(run), "camera_flownet", cfg, small)
