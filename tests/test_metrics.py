"""Metrics against a NumPy reference, and their invariances."""

import jax
import numpy as np
import pytest

from ffan_jax.eval import aligned_distance, particle_distance
from ffan_jax.geometry import grid_symmetries


def _cloud(rng, n=9):
    i, j = np.divmod(np.arange(n * n), n)
    x = np.stack([i * 0.03, j * 0.03, np.zeros(n * n)], 1) - [0.12, 0.12, 0]
    x[:, 2] = 0.01 * np.sin(3 * x[:, 0]) + 0.002 * rng.standard_normal(n * n)
    return x + 0.004 * rng.standard_normal(x.shape)


def _rot(theta, t, x):
    c, s = np.cos(theta), np.sin(theta)
    y = x.copy()
    y[:, 0] = c * x[:, 0] - s * x[:, 1] + t[0]
    y[:, 1] = s * x[:, 0] + c * x[:, 1] + t[1]
    return y


def _numpy_aligned(a, g, grid):
    """Plain NumPy loop: 8 relabelings x planar Kabsch by SVD."""
    n = grid
    best = np.inf
    for s in range(8):
        perm = []
        for k in range(n * n):
            i, j = divmod(k, n)
            r = n - 1
            ii, jj = [
                (i, j),
                (r - i, j),
                (i, r - j),
                (r - i, r - j),
                (j, i),
                (r - j, i),
                (j, r - i),
                (r - j, r - i),
            ][s]
            perm.append(ii * n + jj)
        gp = g[perm]
        ca, cg = a[:, :2].mean(0), gp[:, :2].mean(0)
        u, _, vt = np.linalg.svd((gp[:, :2] - cg).T @ (a[:, :2] - ca))
        r = vt.T @ u.T
        if np.linalg.det(r) < 0:
            vt[-1] *= -1
            r = vt.T @ u.T
        moved = gp.copy()
        moved[:, :2] = (gp[:, :2] - cg) @ r.T + ca
        best = min(best, np.mean(np.linalg.norm(a - moved, axis=1)))
    return 1000 * best


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_metrics_match_numpy(seed):
    rng = np.random.default_rng(seed)
    a, g = _cloud(rng), _cloud(rng)
    ref_pd = 1000 * np.mean(np.linalg.norm(a - g, axis=1))
    np.testing.assert_allclose(float(particle_distance(a, g)), ref_pd, rtol=1e-5)
    np.testing.assert_allclose(float(aligned_distance(a, g)), _numpy_aligned(a, g, 9), rtol=1e-4)
    # Same numbers under jit and vmap.
    batched = jax.vmap(lambda x, y: particle_distance(x, y))(np.stack([a, a]), np.stack([g, g]))
    np.testing.assert_allclose(np.asarray(batched), ref_pd, rtol=1e-5)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_aligned_distance_invariances(seed):
    rng = np.random.default_rng(seed)
    a, g = _cloud(rng), _cloud(rng)
    base = float(aligned_distance(a, g))
    perm = grid_symmetries(9)[rng.integers(1, 8)]
    theta, t = rng.uniform(0, 2 * np.pi), rng.uniform(-0.1, 0.1, 2)
    moved = _rot(theta, t, g[perm])
    np.testing.assert_allclose(float(aligned_distance(a, moved)), base, rtol=1e-4, atol=1e-3)
    # FFN's metric is not invariant: the same goal moved scores far worse.
    assert float(particle_distance(a, moved)) > base + 5
    assert float(aligned_distance(a, a)) < 1e-3
    assert float(aligned_distance(_rot(theta, t, a), a)) < 1e-2


def test_symmetries_are_distinct_permutations():
    p = grid_symmetries(5)
    assert p.shape == (8, 25)
    assert len({tuple(row) for row in p}) == 8
    assert all(sorted(row) == list(range(25)) for row in p)


def test_metrics_reject_bad_input():
    a = np.zeros((9, 3))
    with pytest.raises(ValueError, match="N, 3"):
        particle_distance(a, np.zeros((8, 3)))
    with pytest.raises(ValueError, match="NaN"):
        particle_distance(a, np.full((9, 3), np.nan))
    with pytest.raises(ValueError, match="square grid"):
        aligned_distance(np.zeros((10, 3)), np.zeros((10, 3)))
    with pytest.raises(ValueError, match="empty"):
        particle_distance(np.zeros((0, 3)), np.zeros((0, 3)))
