"""RANSAC: NumPy-reference equivalence, exact recovery, degenerate input, vmap, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ffan_jax.align import RansacConfig, ransac_align, sample_triples, score_hypotheses
from ffan_jax.align.bench import make_scene
from ffan_jax.align.ransac import _fit_three
from ffan_jax.geometry import fit_rigid


def _rot_z(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def _rot_xyz(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _scene(rng, n=200, outlier_frac=0.5, rot=None, noise=0.0):
    p = np.concatenate([rng.uniform(-0.15, 0.15, (n, 2)), rng.uniform(0, 0.05, (n, 1))], 1)
    rot = _rot_z(rng.uniform(0, 360)) if rot is None else rot
    t = rng.uniform(-0.05, 0.05, 3)
    q = p @ rot.T + t + rng.normal(scale=noise, size=p.shape)
    bad = rng.choice(n, int(outlier_frac * n), replace=False)
    q[bad] += rng.uniform(0.05, 0.2, (len(bad), 3)) * rng.choice([-1, 1], (len(bad), 3))
    inl = np.ones(n, bool)
    inl[bad] = False
    return p.astype(np.float32), (q - p).astype(np.float32), rot, t, inl


def _numpy_counts(p, q, triples, eps, min_area, in_plane):
    """Reference: a plain loop, each hypothesis fitted in closed form and counted."""
    p, q = p.astype(np.float64), q.astype(np.float64)
    out = []
    for tri in triples:
        s, d = p[tri], q[tri]
        ms, md = s.mean(0), d.mean(0)
        if in_plane:
            sc, dc = s[:, :2] - ms[:2], d[:, :2] - md[:2]
            e = sc[1:] - sc[:1]
            if abs(e[0, 0] * e[1, 1] - e[0, 1] * e[1, 0]) <= 2 * min_area:
                out.append(-1)
                continue
            th = np.arctan2(np.sum(sc[:, 0] * dc[:, 1] - sc[:, 1] * dc[:, 0]), np.sum(sc * dc))
            r = _rot_z(np.degrees(th))
        else:
            frames = []
            for a, b, c in (s, d):
                n = np.cross(b - a, c - a)
                if np.linalg.norm(n) <= 2 * min_area:
                    break
                e1 = (b - a) / np.linalg.norm(b - a)
                e3 = n / np.linalg.norm(n)
                frames.append(np.stack([e1, np.cross(e3, e1), e3], 1))
            if len(frames) < 2:
                out.append(-1)
                continue
            r = frames[1] @ frames[0].T
        t = md - r @ ms
        out.append(int(np.sum(np.linalg.norm(p @ r.T + t - q, axis=1) < eps)))
    return np.array(out)


@pytest.mark.parametrize("in_plane", [False, True])
def test_scores_match_numpy_loop(in_plane):
    rng = np.random.default_rng(0)
    p, f, _, _, _ = _scene(rng, n=120, outlier_frac=0.4)
    q = p + f
    valid = jnp.ones(len(p), bool)
    triples = np.asarray(sample_triples(jax.random.key(1), valid, 300))
    assert np.all(triples[:, 0] != triples[:, 1]) and np.all(triples[:, 1] != triples[:, 2])
    assert np.all(triples[:, 0] != triples[:, 2])
    eps, min_area = 0.01, 1e-5
    rot, t, ok = _fit_three(jnp.asarray(p)[triples], jnp.asarray(q)[triples], in_plane, min_area)
    counts = np.asarray(score_hypotheses(rot, t, jnp.asarray(p), jnp.asarray(q), valid, eps, 64))
    counts = np.where(np.asarray(ok), counts, -1)
    ref = _numpy_counts(p, q, triples, eps, min_area, in_plane)
    # float32 vs float64: a point exactly at the threshold may flip; allow one per hypothesis.
    assert np.all(np.abs(counts - ref) <= 1), np.flatnonzero(np.abs(counts - ref) > 1)
    assert np.mean(counts == ref) > 0.97


def test_triangle_frame_fit_equals_kabsch_on_rigid_triples():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(50, 3, 3)).astype(np.float32) * 0.1
    rots = np.stack([_rot_xyz(rng) for _ in range(50)])
    ts = rng.normal(size=(50, 3)) * 0.05
    dst = (np.einsum("mij,mkj->mki", rots, src) + ts[:, None]).astype(np.float32)
    r, t, ok = _fit_three(jnp.asarray(src), jnp.asarray(dst), False, 1e-6)
    assert np.all(np.asarray(ok))
    np.testing.assert_allclose(np.asarray(r), rots, atol=2e-4)
    np.testing.assert_allclose(np.asarray(t), ts, atol=5e-5)
    for m in range(5):
        rk, tk = fit_rigid(jnp.asarray(src[m]), jnp.asarray(dst[m]))
        np.testing.assert_allclose(np.asarray(rk), rots[m], atol=2e-4)


@pytest.mark.parametrize("in_plane", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_recovery_with_half_outliers(in_plane, seed):
    rng = np.random.default_rng(seed)
    rot = _rot_z(rng.uniform(0, 360)) if in_plane else _rot_xyz(rng)
    p, f, rot, t, inl = _scene(rng, n=400, outlier_frac=0.5, rot=rot)
    res = ransac_align(p, f, jax.random.key(seed), RansacConfig(hypotheses=2000, in_plane=in_plane))
    assert bool(res.valid)
    np.testing.assert_allclose(np.asarray(res.rotation), rot, atol=1e-4)
    np.testing.assert_allclose(np.asarray(res.translation), t, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(res.inliers), inl)
    assert int(res.score) == inl.sum()


def test_benchmark_scene_accuracy():
    p, f, rot, t = make_scene(1600, seed=3)
    for in_plane in (False, True):
        res = ransac_align(p, f, jax.random.key(0), RansacConfig(in_plane=in_plane))
        cos = (np.trace(np.asarray(res.rotation, np.float64).T @ rot) - 1) / 2
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 0.3
        assert np.linalg.norm(np.asarray(res.translation) - t) < 0.002


@pytest.mark.parametrize("in_plane", [False, True])
def test_degenerate_inputs_give_no_nan(in_plane):
    cfg = RansacConfig(hypotheses=256, in_plane=in_plane)
    n = 50
    line = np.stack([np.linspace(-0.1, 0.1, n), np.zeros(n), np.zeros(n)], 1).astype(np.float32)
    same = np.zeros((n, 3), np.float32)
    for p in (line, same):
        res = ransac_align(p, np.zeros_like(p), jax.random.key(0), cfg)
        assert not bool(res.valid)
        assert int(res.score) == 0 and not np.asarray(res.inliers).any()
        np.testing.assert_array_equal(np.asarray(res.rotation), np.eye(3))
        assert np.all(np.isfinite(np.asarray(res.translation)))
    # Collinear triples are flagged degenerate by the closed-form fit.
    tri = jnp.asarray(line[None, [0, 10, 20]])
    assert not bool(_fit_three(tri, tri, in_plane, 1e-5)[2][0])
    # Fewer than 3 valid points under a mask: invalid, never NaN.
    rng = np.random.default_rng(0)
    p, f, *_ = _scene(rng, n=30, outlier_frac=0.0)
    mask = np.zeros(30, np.float32)
    mask[:2] = 1
    res = ransac_align(p, f, jax.random.key(0), cfg, mask=mask)
    assert not bool(res.valid) and np.all(np.isfinite(np.asarray(res.rotation)))


def test_mask_ignores_points():
    rng = np.random.default_rng(4)
    p, f, rot, t, inl = _scene(rng, n=300, outlier_frac=0.7)
    # With the outliers masked out, every remaining point is an inlier.
    res = ransac_align(p, f, jax.random.key(0), RansacConfig(hypotheses=64), mask=inl)
    assert int(res.score) == inl.sum()
    assert not np.asarray(res.inliers)[~inl].any()


def test_vmap_equals_loop_and_embeds_in_jit():
    rng = np.random.default_rng(5)
    scenes = [_scene(rng, n=150, outlier_frac=0.3, noise=0.001) for _ in range(4)]
    p = jnp.asarray(np.stack([s[0] for s in scenes]))
    f = jnp.asarray(np.stack([s[1] for s in scenes]))
    keys = jax.random.split(jax.random.key(0), 4)
    cfg = RansacConfig(hypotheses=500)
    from ffan_jax.align.ransac import _ransac

    batched = jax.jit(jax.vmap(lambda a, b, k: _ransac(a, b, k, None, cfg)))(p, f, keys)
    for i in range(4):
        one = ransac_align(p[i], f[i], keys[i], cfg)
        np.testing.assert_allclose(
            np.asarray(batched.rotation[i]), np.asarray(one.rotation), atol=1e-5
        )
        np.testing.assert_array_equal(np.asarray(batched.inliers[i]), np.asarray(one.inliers))

    # Inside a larger jitted program (tracers, so no eager checks).
    @jax.jit
    def aligned_error(p, f, key):
        r = ransac_align(p, f, key, cfg)
        return jnp.mean(jnp.linalg.norm(p @ r.rotation.T + r.translation - (p + f), axis=-1))

    assert np.isfinite(float(aligned_error(p[0], f[0], keys[0])))
    # Under jit a NaN point is masked out rather than passed on.
    bad = p[0].at[3].set(jnp.nan)
    r = jax.jit(lambda a, b, k: ransac_align(a, b, k, cfg))(bad, f[0], keys[0])
    assert bool(r.valid) and not bool(r.inliers[3]) and np.all(np.isfinite(np.asarray(r.rotation)))


def test_bad_input_is_rejected():
    p = np.zeros((10, 3), np.float32)
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="both be \\(N, 3\\)"):
        ransac_align(p, np.zeros((9, 3), np.float32), key)
    with pytest.raises(ValueError, match="both be \\(N, 3\\)"):
        ransac_align(p[:, :2], p[:, :2], key)
    with pytest.raises(ValueError, match="at least 3 points"):
        ransac_align(p[:2], p[:2], key)
    with pytest.raises(ValueError, match="at least 3 points"):
        ransac_align(p[:0], p[:0], key)
    nan = p.copy()
    nan[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        ransac_align(nan, p, key)
    with pytest.raises(ValueError, match="NaN or inf"):
        ransac_align(p, np.full_like(p, np.inf), key)
    with pytest.raises(TypeError, match="floating point"):
        ransac_align(p.astype(np.int32), p.astype(np.int32), key)
    with pytest.raises(ValueError, match="mask must be"):
        ransac_align(p, p, key, mask=np.ones(4))
    with pytest.raises(ValueError, match="bad RansacConfig"):
        RansacConfig(hypotheses=0)
    with pytest.raises(ValueError, match="bad RansacConfig"):
        RansacConfig(eps=-1.0)


def test_chamfer_distance():
    from ffan_jax.align.shape import chamfer_distance

    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.uniform(-0.1, 0.1, (50, 3)), jnp.float32)
    assert float(chamfer_distance(x, x[::-1])) < 2e-5  # any order: 0 up to float32 rounding
    one = jnp.zeros((1, 3))
    assert abs(float(chamfer_distance(one, jnp.array([[0.03, 0.04, 0.0]]))) - 0.05) < 1e-6
    # x inside y: the part of y that x misses counts, half of y's mean distance to x.
    a = jnp.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
    b = jnp.concatenate([a, jnp.array([[0.5, 0.0, 0.0]])])
    assert abs(float(chamfer_distance(a, b)) - 0.5 * 0.49 / 3) < 1e-6
