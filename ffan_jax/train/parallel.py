"""Data-parallel training with JAX's own sharding: one code path for one CPU, several GPUs, a
TPU slice, or several hosts.

- `data_mesh()` is a 1-D `Mesh` over every device of the run, with axis "data". A single
  device gives a mesh of one, so the same program runs everywhere.
- `shard_batch()` places a batch with `NamedSharding(mesh, P("data"))`, which splits it along
  samples. `replicate()` places parameters and optimizer state with `NamedSharding(mesh, P())`.
- `data_parallel_grads()` computes each device's gradient on its share with `shard_map` and
  averages them with `pmean`. Each device's share sees the same per-device graph, since every
  cloud has the same mesh. A global batch therefore gives the same gradients on any number of
  devices, up to float reduction order (tested on 1 against 4 simulated CPU devices).

Rule for batch and learning rate: a stage's `batch_size` is the **global** batch, and each of
D devices takes batch_size / D, so the training trajectory does not depend on D. With
`ffan train --scale-batch`, each device instead keeps the configured batch_size. The global
batch then becomes batch_size x D and the learning rate lr x D (the linear scaling rule,
Goyal et al. 2017), with the warmup unchanged. The scaled values are what the run's config
records.

Multi-host: call `init_distributed()` first (`ffan train --distributed`, or --coordinator /
--num-processes / --process-id). Every process loads the same dataset and draws the same
batch order, then feeds only its own slice of each global batch
(`jax.make_array_from_process_local_data`). See docs/scaling.md for a SLURM launch.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

import jax
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ffan_jax.errors import InputError

__all__ = [
    "DIST_TIMEOUT_S",
    "data_mesh",
    "data_parallel_grads",
    "init_distributed",
    "make_sgd_step",
    "replicate",
    "scale_for_devices",
    "shard_batch",
]


def data_mesh(batch_size: int) -> Mesh:
    """A 1-D 'data' mesh over all devices of the run (all hosts).

    On a CPU, `--xla_force_host_platform_device_count=K` in XLA_FLAGS gives K devices, one per
    core: XLA keeps a single device's fused element-wise work on one thread.
    """
    devices = jax.devices()
    if batch_size % len(devices):
        raise InputError(
            f"batch_size {batch_size} does not split over {len(devices)} devices; use a "
            "multiple of the device count, or --scale-batch (see docs/scaling.md)"
        )
    return Mesh(np.array(devices), ("data",))


def replicate(tree, mesh: Mesh):
    """Every leaf on every device of the mesh."""
    return jax.device_put(tree, NamedSharding(mesh, P()))


def shard_batch(batch: dict, mesh: Mesh) -> dict:
    """Split each array of a global batch along its first axis over the mesh's 'data' axis.

    With several processes, each passes the whole global batch (all draw the same order) and
    only its own rows are transferred."""
    sharding = NamedSharding(mesh, P("data"))
    if jax.process_count() == 1:
        return jax.device_put(batch, sharding)
    n, pi = jax.process_count(), jax.process_index()

    def local(x):
        x = np.asarray(x)
        rows = x.shape[0] // n
        return jax.make_array_from_process_local_data(
            sharding, x[pi * rows : (pi + 1) * rows], x.shape
        )

    return jax.tree.map(local, batch)


def data_parallel_grads(loss_fn: Callable, mesh: Mesh | None) -> Callable:
    """grad(loss_fn)(params, graph, batch, keys) -> (grads, metrics), with the batch and keys
    split over the mesh's 'data' axis and gradients and metrics averaged (params replicated).
    mesh None: a plain gradient of the whole batch on one device (benchmarks, tests)."""
    grads_fn = jax.grad(loss_fn, has_aux=True)
    if mesh is None:
        return grads_fn

    def local(params, graph, batch, keys):
        grads, metrics = grads_fn(params, graph, batch, keys)
        return jax.lax.pmean(grads, "data"), jax.lax.pmean(metrics, "data")

    return jax.shard_map(
        local, mesh=mesh, in_specs=(P(), P(), P("data"), P("data")), out_specs=(P(), P())
    )


def make_sgd_step(grads_fn: Callable, tx) -> Callable:
    """The jitted step(params, opt_state, graph, batch, key) -> (params, opt_state, metrics) of
    grads_fn(params, graph, batch, keys), with one PRNG key per sample split from `key`, so a
    sample's randomness does not depend on how the batch is split."""

    @jax.jit
    def step(params, opt_state, graph, batch, key):
        keys = jax.random.split(key, batch["obs"].shape[0])
        grads, metrics = grads_fn(params, graph, batch, keys)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics

    return step


def scale_for_devices(cfg: dict, stages, devices: int) -> dict:
    """--scale-batch: batch_size x D and lr x D for each stage (the linear scaling rule)."""
    import copy

    cfg = copy.deepcopy(cfg)
    for s in stages:
        cfg[s]["batch_size"] = int(cfg[s]["batch_size"]) * devices
        cfg[s]["lr"] = float(cfg[s]["lr"]) * devices
    return cfg


DIST_TIMEOUT_S = 30  # default bound on each multi-host wait (join, heartbeat, shutdown)


def init_distributed(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    timeout_s: int = DIST_TIMEOUT_S,
) -> None:
    """`jax.distributed.initialize`, from explicit flags, or with none of them from the cluster
    environment that JAX detects (SLURM, Open MPI, Kubernetes, Cloud TPU).

    Every wait is bounded by `timeout_s`: joining the other processes, the heartbeat that
    notices a peer that died later (during a collective, say), and the barrier at exit. A
    process whose peers never come, or die, therefore ends non-zero within about `timeout_s`
    with JAX's "JAX distributed service detected fatal errors" (or "Deadline Exceeded" at
    the join), never hangs. JAX's own defaults are 300 s, 100 s and 300 s.
    """
    given = [coordinator, num_processes, process_id]
    if any(v is not None for v in given) and not all(v is not None for v in given):
        raise InputError("--coordinator, --num-processes and --process-id go together")
    if isinstance(timeout_s, bool) or not (isinstance(timeout_s, int) and timeout_s > 0):
        raise InputError(
            f"the distributed timeout must be a positive whole number of seconds, got {timeout_s!r}"
        )
    # CPU processes need a collectives backend for cross-process all-reduce (GPUs use NCCL,
    # TPUs their interconnect); it must be chosen before the backend starts.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    who = (
        "from the cluster environment"
        if coordinator is None
        else f"process {process_id} of {num_processes} at {coordinator}"
    )
    # Printed first: when a peer never joins, JAX aborts the process from C++, and this line
    # says what it was waiting for.
    print(
        f"jax.distributed: joining {who}; every wait is bounded to {timeout_s} s (--dist-timeout)",
        file=sys.stderr,
        flush=True,
    )
    timeouts = {
        "initialization_timeout": timeout_s,
        "heartbeat_timeout_seconds": timeout_s,
        "shutdown_timeout_seconds": timeout_s,
    }
    if coordinator is None:
        jax.distributed.initialize(**timeouts)
    else:
        jax.distributed.initialize(coordinator, num_processes, process_id, **timeouts)
