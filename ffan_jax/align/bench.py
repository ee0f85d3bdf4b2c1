"""`ffan bench ransac`: RANSAC speed and accuracy against Open3D and the compute limit.

The scene (docs/alignment.md, "RANSAC"): a 0.3 m cloth grid with wrinkles, a random rotation about z
plus a translation, 2 mm flow noise and 40% outlier correspondences (half wrong matches, half
random displacements). Each row reports the median wall time of the jitted call over repeats,
the rotation error (deg) and the translation error (mm), and alongside, measured in the same
run:
- Open3D's `registration_ransac_based_on_correspondence` (ransac_n=3, confidence 1.0, the same
  eps and M), when Open3D can be imported here or from `.venv-o3d` (`make bench-o3d`);
- the compute limit of the inlier count: 17 vector ops per point-hypothesis pair on 2 AVX-512
  FMA ports at `ghz`, over the cores in use.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import jax
import numpy as np

from ffan_jax.align.ransac import RansacConfig, ransac_align

__all__ = ["bench_ransac", "bench_shape", "make_scene"]

OPS_PER_PAIR = 17
LANES = 16  # float32 per AVX-512 vector
FMA_PORTS = 2


def make_scene(n: int = 1600, seed: int = 0, noise: float = 0.002, outliers: float = 0.4):
    """Points (N, 3), flow (N, 3), true R (3, 3), t (3,) for the benchmark scene."""
    rng = np.random.default_rng(seed)
    side = int(round(n**0.5))
    x, y = np.meshgrid(np.linspace(-0.15, 0.15, side), np.linspace(-0.15, 0.15, side))
    z = 0.01 + 0.01 * np.sin(10 * x + rng.uniform(0, 6)) * np.cos(7 * y + rng.uniform(0, 6))
    p = np.stack([x.ravel(), y.ravel(), z.ravel()], -1)[:n]
    th = rng.uniform(0, 2 * np.pi)
    rot = np.array([[np.cos(th), -np.sin(th), 0.0], [np.sin(th), np.cos(th), 0.0], [0, 0, 1.0]])
    t = np.array([*rng.uniform(-0.05, 0.05, 2), 0.0])
    q = p @ rot.T + t + rng.normal(scale=noise, size=p.shape)
    bad = rng.choice(len(p), int(outliers * len(p)), replace=False)
    wrong, rand = bad[: len(bad) // 2], bad[len(bad) // 2 :]
    q[wrong] = q[rng.permutation(wrong)]  # wrong matches: another point's target
    q[rand] += rng.uniform(-0.1, 0.1, size=(len(rand), 3))  # random displacements
    return p.astype(np.float32), (q - p).astype(np.float32), rot, t


def _errors(r_est, t_est, rot, t):
    cos = (np.trace(np.asarray(r_est, np.float64).T @ rot) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1)))), float(
        1000 * np.linalg.norm(np.asarray(t_est, np.float64) - t)
    )


def _time(fn, repeats: int) -> list[float]:
    jax.block_until_ready(fn(0))  # compile
    out = []
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(i + 1))
        out.append(time.perf_counter() - t0)
    return out


_O3D_SCRIPT = r"""
import json, sys, time
import numpy as np
import open3d as o3d
d = np.load(sys.argv[1])
p, q, eps, m, reps = d["p"], d["q"], float(d["eps"]), int(d["m"]), int(d["reps"])
reg = o3d.pipelines.registration
src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.astype(np.float64)))
dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(q.astype(np.float64)))
corr = o3d.utility.Vector2iVector(np.stack([np.arange(len(p))] * 2, -1).astype(np.int32))
times, T = [], None
for _ in range(reps):
    t0 = time.perf_counter()
    res = reg.registration_ransac_based_on_correspondence(
        src, dst, corr, eps, reg.TransformationEstimationPointToPoint(False), 3, [],
        reg.RANSACConvergenceCriteria(m, 1.0))
    times.append(time.perf_counter() - t0)
    T = np.asarray(res.transformation)
print(json.dumps({"times": times, "T": T.tolist(), "version": o3d.__version__}))
"""


def _open3d_python() -> str | None:
    try:
        import open3d  # noqa: F401

        return sys.executable
    except ImportError:
        venv = os.path.join(os.getcwd(), ".venv-o3d", "bin", "python")
        return venv if os.path.exists(venv) else None


def _run_open3d(py: str, p, q, eps: float, m: int, repeats: int) -> dict | None:
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "scene.npz")
        np.savez(path, p=p, q=q, eps=eps, m=m, reps=repeats)
        env = {**os.environ, "OMP_NUM_THREADS": str(os.cpu_count() or 1)}
        r = subprocess.run(
            [py, "-c", _O3D_SCRIPT, path], capture_output=True, text=True, env=env, timeout=1800
        )
    if r.returncode != 0:
        return {"error": r.stderr.strip().splitlines()[-1] if r.stderr.strip() else "failed"}
    return json.loads(r.stdout.strip().splitlines()[-1])


def bench_ransac(
    n: int = 1600,
    hypotheses=(1000, 4096, 10000),
    eps: float = 0.01,
    repeats: int = 30,
    ghz: float = 2.6,
    open3d: bool = True,
    open3d_repeats: int = 3,
    seed: int = 0,
):
    """Yield one result row (dict) per (M, variant)."""
    p, f, rot, t = make_scene(n, seed)
    cores = os.cpu_count() or 1
    py = _open3d_python() if open3d else None
    for m in hypotheses:
        limit_ms = 1e3 * OPS_PER_PAIR * n * m / (FMA_PORTS * LANES * ghz * 1e9 * cores)
        o3d_row = None
        if py is not None:
            o3d_row = _run_open3d(py, p, p + f, eps, m, open3d_repeats)
        for in_plane in (False, True):
            cfg = RansacConfig(hypotheses=m, eps=eps, in_plane=in_plane)
            pj, fj = jax.numpy.asarray(p), jax.numpy.asarray(f)
            res = {}

            def call(i, cfg=cfg, pj=pj, fj=fj, res=res):
                res["r"] = ransac_align(pj, fj, jax.random.key(i), cfg)
                return res["r"]

            times = _time(call, repeats)
            r = res["r"]
            rot_err, t_err = _errors(r.rotation, r.translation, rot, t)
            ms = 1e3 * statistics.median(times)
            row = {
                "n": n,
                "hypotheses": m,
                "variant": "in-plane" if in_plane else "3d",
                "eps_m": eps,
                "ms_median": ms,
                "ms_all": [round(1e3 * x, 3) for x in times],
                "rotation_error_deg": rot_err,
                "translation_error_mm": t_err,
                "inliers": int(r.score),
                "compute_limit_ms": limit_ms,
                "ratio_to_compute_limit": ms / limit_ms,
                "cores": cores,
                "device": jax.devices()[0].platform,
            }
            if o3d_row is not None and "times" in o3d_row:
                o3d_ms = 1e3 * statistics.median(o3d_row["times"])
                T = np.asarray(o3d_row["T"])
                o_rot, o_t = _errors(T[:3, :3], T[:3, 3], rot, t)
                row.update(
                    open3d_ms_median=o3d_ms,
                    open3d_rotation_error_deg=o_rot,
                    open3d_translation_error_mm=o_t,
                    speedup_vs_open3d=o3d_ms / ms,
                    open3d_version=o3d_row["version"],
                )
            elif o3d_row is not None:
                row["open3d_error"] = o3d_row["error"]
            yield row


def bench_shape(n: int = 1000, grids=(64, 128), repeats: int = 20, seed: int = 0) -> list[dict]:
    """`ffan bench shape`: one `shape_align_in_plane` call (the shape rounds' registration) on
    the grid of `kernel_field` against the exact pairwise sum, timed in the same run. The scene
    is `make_scene`'s wrinkled 0.3 m cloth of `n` points with a second layer 6 mm up on a third
    of it, registered to itself turned by 4 deg about z, moved 1 cm and shuffled (no index
    correspondence). Each row: the median ms over `repeats` jitted calls, its ratio to the exact
    row's, the angle found (deg, the truth 4) and the correlation at the truth relative to the
    exact sum's."""
    from ffan_jax.align.shape import kernel_correlation, kernel_field, shape_align_in_plane
    from ffan_jax.errors import InputError
    from ffan_jax.geometry import rotation_z

    if n < 16 or repeats < 1 or any(g < 8 for g in grids):
        raise InputError(f"need n >= 16, repeats >= 1 and grids >= 8, got {n}, {repeats}, {grids}")
    rng = np.random.default_rng(seed)
    src = make_scene(n, seed)[0]
    src[src[:, 0] > 0.05, 2] += 0.006
    rot = np.asarray(rotation_z(np.deg2rad(4.0)), np.float32)
    dst = (src @ rot.T + np.array([0.01, -0.01, 0.0], np.float32))[rng.permutation(n)]
    src_c = src - src.mean(0)
    dst_c = dst - dst.mean(0)
    exact_corr = float(kernel_correlation(src_c @ rot.T, dst_c, 0.01))
    rows, ref = [], None
    for grid in (0, *grids):
        fn = jax.jit(lambda a, b, g=grid: shape_align_in_plane(a, b, grid=g))
        times = _time(lambda i, fn=fn: fn(src + 1e-9 * i, dst), repeats)
        r, _ = fn(src, dst)
        ms = 1e3 * statistics.median(times)
        ref = ms if ref is None else ref
        row = {
            "bench": "shape",
            "points": n,
            "grid": grid,
            "ms_median": ms,
            "ratio_to_exact": ms / ref,
            "angle_deg": float(np.degrees(np.arctan2(float(r[1, 0]), float(r[0, 0])))),
            "true_angle_deg": 4.0,
        }
        if grid:
            both = np.concatenate([src_c @ rot.T, dst_c])
            radius = float(np.linalg.norm(both[:, :2], axis=-1).max())
            z = (float(both[:, 2].min()), float(both[:, 2].max()))
            corr = kernel_field(dst_c, 0.01, grid, radius, z)
            row["correlation_rel_error"] = float(corr(src_c @ rot.T)) / exact_corr - 1.0
        rows.append(row)
    return rows
