"""One pool of simulator worker processes, for evaluation, data generation and the stability
sweep.

MuJoCo is not fork-safe and the parent process has JAX loaded, so workers are spawned (a script
that starts a pool must guard its entry point with `if __name__ == "__main__":`). Each worker
keeps one `ClothSim` (`worker_sim`), built on first use and rebuilt only when asked for another
`ClothConfig`. With one worker the pool runs its tasks in the calling process, on the same
per-process simulator, so a task function is written once for both.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterable, Iterator

from ffan_jax.sim.cloth import ClothConfig, ClothSim

__all__ = ["SimPool", "worker_sim"]

_SIM: ClothSim | None = None


def worker_sim(cfg: ClothConfig) -> ClothSim:
    """This process's simulator for `cfg`: the one already built when its config is `cfg`, else
    a new one (the old one closed)."""
    global _SIM
    if _SIM is None or _SIM.cfg != cfg:
        if _SIM is not None:
            _SIM.close()
        _SIM = ClothSim(cfg)
    return _SIM


def _start(cfg: ClothConfig | None) -> None:
    if cfg is not None:
        worker_sim(cfg)


class SimPool:
    """`workers` spawned processes (the calling process itself for workers <= 1), each with its
    simulator built from `cfg` at start when given. Use as a context manager; leaving it
    terminates the workers."""

    def __init__(self, workers: int, cfg: ClothConfig | None = None):
        self.workers = max(1, int(workers))
        self._pool = None
        if self.workers > 1:
            self._pool = mp.get_context("spawn").Pool(self.workers, _start, (cfg,))
        else:
            _start(cfg)

    def map(self, fn: Callable, tasks: Iterable) -> list:
        """[fn(task) for task in tasks], in order."""
        if self._pool is None:
            return [fn(t) for t in tasks]
        return self._pool.map(fn, list(tasks))

    def imap_unordered(self, fn: Callable, tasks: Iterable) -> Iterator:
        """fn(task) for each task, as each finishes."""
        if self._pool is None:
            return map(fn, tasks)
        return self._pool.imap_unordered(fn, tasks)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None

    def __enter__(self) -> SimPool:
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False
