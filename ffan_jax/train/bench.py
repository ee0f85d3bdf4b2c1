"""Training-throughput benchmark: full 3DFlowNet train steps against the PyTorch + PyG peer.

Both sides train the same architecture on the same graph: a side x side cloth with structural and
both shear diagonals as edges (the peer's `grid_edges`), batch 8, width 64, 4 heads, with random
clouds and Adam. The JAX side runs the project's own jitted train step (`make_flownet_step`, with
goal augmentation off so that both do the same work). The peer runs in its own virtual
environment (`make bench-peer` creates `.venv-peer`) as a subprocess, in the same call, so the
printed ratio compares runs on the same machine at the same time. Each side runs in a fresh
process, and its peak resident memory is read from that process.
"""

from __future__ import annotations

import json
import os
import re
import statistics
import subprocess
import sys

PEER_SCRIPT_CANDIDATES = (
    "../shared/bench/peer_torch_flownet.py",
    "shared/bench/peer_torch_flownet.py",
)
PEER_PYTHON = ".venv-peer/bin/python"


def shear_grid_edges(side: int):
    """(E, 2) undirected edges: right, down and both diagonal neighbours on the grid."""
    import numpy as np

    i, j = np.divmod(np.arange(side * side), side)
    out = []
    for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
        ok = (i + di < side) & (j + dj >= 0) & (j + dj < side)
        out.append(np.stack([(i * side + j)[ok], ((i + di) * side + j + dj)[ok]], 1))
    return np.concatenate(out).astype(np.int32)


def _jax_worker(
    side: int,
    batch: int,
    width: int,
    heads: int,
    steps: int,
    query_block: int,
    devices: int = 1,
    edge_features: bool = False,
) -> dict:
    import resource
    import time

    if devices > 1:  # must precede the first jax import in this process
        os.environ["XLA_FLAGS"] = (
            os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}"
        )

    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax
    from flax import nnx

    from ffan_jax.data.loader import batch_graph
    from ffan_jax.models import create_model
    from ffan_jax.train.parallel import data_mesh
    from ffan_jax.train.steps import make_flownet_step

    n = side * side
    cfg = {"flownet": {"pick_weight": 1.0, "augment": {"rotate": False}}}
    model = create_model(
        "flownet",
        {
            "width": width,
            "heads": heads,
            "query_block": query_block,
            "edge_features": edge_features,
        },
    )
    graphdef, params = nnx.split(model)
    tx = optax.adam(1e-4)
    opt_state = tx.init(params)
    mesh = data_mesh(batch)
    step = make_flownet_step(graphdef, tx, cfg, side, mesh)
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((batch, n, 3)).astype(np.float32)
    local = batch // (mesh.size if mesh is not None else 1)
    g = batch_graph(obs[:local], shear_grid_edges(side))
    graph = g._replace(
        nodes=None, senders=jnp.asarray(g.senders), receivers=jnp.asarray(g.receivers)
    )
    b = {
        "obs": jnp.asarray(obs),
        "goal": jnp.asarray(obs + 0.05),
        "flow": jnp.full((batch, n, 3), 0.05, jnp.float32),
        "pick_vertex": jnp.zeros((batch, 2), jnp.int32),
        "mask": jnp.ones(batch),
    }
    key = jax.random.PRNGKey(0)
    for _ in range(3):
        params, opt_state, m = step(params, opt_state, graph, b, key)
    jax.block_until_ready(m)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        params, opt_state, m = step(params, opt_state, graph, b, key)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    dt = statistics.median(times)
    return {
        "ms_per_step": dt * 1000,
        "samples_per_second": batch / dt,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "devices": 1 if mesh is None else mesh.size,
    }


def _run_jax(side, batch, width, heads, steps, query_block, devices, edge_features=False) -> dict:
    code = (
        "import json, sys; from ffan_jax.train.bench import _jax_worker; "
        f"print('RESULT', json.dumps(_jax_worker({side}, {batch}, {width}, {heads}, "
        f"{steps}, {query_block}, {devices}, {bool(edge_features)})))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    line = [x for x in out.stdout.splitlines() if x.startswith("RESULT")][-1]
    return json.loads(line[len("RESULT ") :])


def _peer_script() -> str | None:
    for p in PEER_SCRIPT_CANDIDATES:
        if os.path.exists(p):
            return p
    return None


def _run_peer(side, batch, width, heads, steps) -> dict | None:
    script = _peer_script()
    if script is None or not os.path.exists(PEER_PYTHON):
        return None
    argv = [
        script,
        "--side",
        str(side),
        "--batch",
        str(batch),
        "--feat",
        str(width),
        "--heads",
        str(heads),
        "--steps",
        str(steps),
    ]
    code = (
        "import runpy, sys, resource; "
        f"sys.argv = {argv!r}; runpy.run_path({script!r}, run_name='__main__'); "
        "print('MAXRSS', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"
    )
    out = subprocess.run([PEER_PYTHON, "-c", code], capture_output=True, text=True, check=True)
    rate = float(re.search(r"([\d.]+) samples/s", out.stdout).group(1))
    ms = float(re.search(r"([\d.]+) ms/step", out.stdout).group(1))
    rss = int(re.search(r"MAXRSS (\d+)", out.stdout).group(1)) / 1024
    return {"ms_per_step": ms, "samples_per_second": rate, "peak_rss_mb": rss}


def bench_train(
    sides=(25, 40),
    batch: int = 8,
    width: int = 64,
    heads: int = 4,
    steps: int = 10,
    query_block: int = 125,
    repeats: int = 3,
    peer: bool = True,
    devices: int | None = None,
    edge_features: bool = False,
):
    """Yield one result per side: JAX and peer samples/s (medians over `repeats` processes).

    devices: host devices for the JAX side's data-parallel step (default: one per core); the
    one-device figure is measured too. edge_features: the JAX FlowNet with relative-position
    edge features (`flownet.model.edge_features`); the plain model is then timed too, in
    alternating processes, and `ratio_vs_plain` is the edge model's samples/s over the plain
    one's.
    """
    devices = devices or os.cpu_count() or 1
    for side in sides:
        jax_runs, plain_runs = [], []
        for _ in range(repeats):
            jax_runs.append(
                _run_jax(side, batch, width, heads, steps, query_block, devices, edge_features)
            )
            if edge_features:
                plain_runs.append(_run_jax(side, batch, width, heads, steps, query_block, devices))
        one = (
            [
                _run_jax(side, batch, width, heads, steps, query_block, 1, edge_features)
                for _ in range(repeats)
            ]
            if devices > 1
            else jax_runs
        )
        row = {
            "side": side,
            "nodes": side * side,
            "batch": batch,
            "width": width,
            "heads": heads,
            "query_block": query_block,
            "jax_samples_per_second": statistics.median(r["samples_per_second"] for r in jax_runs),
            "jax_ms_per_step": statistics.median(r["ms_per_step"] for r in jax_runs),
            "jax_peak_rss_mb": max(r["peak_rss_mb"] for r in jax_runs),
            "jax_devices": jax_runs[0]["devices"],
            "jax_one_device_samples_per_second": statistics.median(
                r["samples_per_second"] for r in one
            ),
            "edge_features": bool(edge_features),
        }
        if edge_features:
            row["jax_plain_samples_per_second"] = statistics.median(
                r["samples_per_second"] for r in plain_runs
            )
            row["ratio_vs_plain"] = (
                row["jax_samples_per_second"] / row["jax_plain_samples_per_second"]
            )
        peer_runs = (
            [_run_peer(side, batch, width, heads, 20) for _ in range(repeats)] if peer else [None]
        )
        if peer_runs[0] is not None:
            row["peer_samples_per_second"] = statistics.median(
                r["samples_per_second"] for r in peer_runs
            )
            row["peer_peak_rss_mb"] = max(r["peak_rss_mb"] for r in peer_runs)
            row["ratio_vs_peer"] = row["jax_samples_per_second"] / row["peer_samples_per_second"]
        else:
            row["peer"] = "unavailable: run `make bench-peer` to create .venv-peer"
        yield row
