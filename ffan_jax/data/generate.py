"""Fold-dataset generation, in the manner of FFN's (unreleased) generator.

Episodes start from the flat cloth and take 3-5 random actions. Every action is one sample:
(observation positions, goal positions = positions after the action, the action, ground-truth
flow = goal - observation per vertex, episode and step ids).

The action distribution is `ffan_jax.data.actions` (`ActionConfig`, `sample_action`; all
documented in docs/data.md).

Storage: shards of `episodes_per_shard` episodes (`ffan_jax/data/shards.py`), named
`{split}-{index:05d}.npz`. Shard k of a split draws from the seed sequence
(seed, split id, k), so any subset of shards, in any order, on any machine, gives the same bytes;
`--shard-index/--num-shards` takes shards k with k % num_shards == shard_index.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable

import numpy as np

from ffan_jax.data.actions import ActionConfig, sample_action
from ffan_jax.data.shards import ShardError, clear_stale_temp_files, read_shard, write_shard
from ffan_jax.errors import InputError
from ffan_jax.sim.cloth import ClothConfig, ClothSim, SimulationDiverged
from ffan_jax.sim.pool import SimPool, worker_sim

__all__ = [
    "DataConfig",
    "SPLITS",
    "check_simulator",
    "generate",
    "generate_shard",
    "shard_path",
    "simulator_record",
]

SPLITS = {"train": 0, "val": 1, "test": 2}
SAMPLE_KEYS = ("obs", "goal", "flow", "pick_vertex", "pick", "place", "arms", "episode", "step")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    seed: int = 0
    grid: int = 25
    episodes: dict = dataclasses.field(
        default_factory=lambda: {"train": 2500, "val": 125, "test": 125}
    )
    episodes_per_shard: int = 8
    depth_size: int = 0  # > 0 also stores top-down depth images of obs and goal (uint16, 0.01 mm)
    action: ActionConfig = ActionConfig()
    # ClothConfig overrides for the simulator that makes the data (not the grid, which is
    # `grid`), e.g. ffan_jax.sim.LEGACY_OVERRIDES. Part of the cache key when not empty (the
    # key covers every simulator setting: `ffan_jax.cache.dataset_key`).
    sim: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if isinstance(self.sim, dict):  # JSON lists as tuples, as ClothConfig has them
            sim = {k: tuple(v) if isinstance(v, list) else v for k, v in self.sim.items()}
            object.__setattr__(self, "sim", sim)
        self.cloth_config()  # an unknown or bad simulator setting is refused here

    def cloth_config(self) -> ClothConfig:
        """The simulator settings this dataset is made with."""
        if not isinstance(self.sim, dict):
            raise InputError(f"sim must be a dict of ClothConfig fields, got {self.sim!r}")
        names = {f.name for f in dataclasses.fields(ClothConfig)} - {"grid"}
        bad = sorted(set(self.sim) - names)
        if bad:
            raise InputError(
                f"unknown simulator settings {bad} in the data config's sim (grid is the data "
                f"config's own); ClothConfig fields: {sorted(names)}"
            )
        return ClothConfig(grid=self.grid, **self.sim)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        if not d["sim"]:
            del d["sim"]  # the default simulator: the keys made before `sim` stay valid
        else:
            d["sim"] = {k: list(v) if isinstance(v, tuple) else v for k, v in d["sim"].items()}
        return d

    @classmethod
    def from_json(cls, d: dict) -> DataConfig:
        d = dict(d)
        d["action"] = ActionConfig(**d["action"])
        return cls(**d)

    def num_shards(self, split: str) -> int:
        eps = self.episodes[split]
        return -(-eps // self.episodes_per_shard)


def shard_path(out_dir: str, split: str, index: int) -> str:
    return os.path.join(out_dir, f"{split}-{index:05d}.npz")


# ---------------------------------------------------------------------------- action sampling


# ---------------------------------------------------------------------------- episodes and shards
def _depth(sim: ClothSim, size: int) -> np.ndarray:
    return np.round(sim.render_depth(size) * 1e5).astype(np.uint16)


def generate_episode(
    sim: ClothSim,
    rng: np.random.Generator,
    cfg: DataConfig,
    episode_id: int,
    timings: dict | None = None,
) -> list[dict]:
    """Run one episode from flat; returns its samples (stops early if the sim diverges)."""
    acfg = cfg.action
    sim.reset()
    samples = []
    n_actions = int(rng.integers(acfg.min_actions, acfg.max_actions + 1))
    obs_depth = _depth(sim, cfg.depth_size) if cfg.depth_size else None
    for step in range(n_actions):
        obs = sim.positions()
        verts, pick, place = sample_action(rng, obs, cfg.grid, acfg)
        t0 = time.perf_counter()
        try:
            res = sim.pick_and_place(pick, place)
        except SimulationDiverged:
            if timings is not None:
                timings["diverged"] = timings.get("diverged", 0) + 1
            break
        if timings is not None:
            key = "first" if step == 0 else "later"
            timings[f"{key}_seconds"] = timings.get(f"{key}_seconds", 0.0) + (
                time.perf_counter() - t0
            )
            timings[f"{key}_count"] = timings.get(f"{key}_count", 0) + 1
        if res.slipped.any():
            # A grasp let go (ClothConfig.grasp_max_force): the cloth did not go where the
            # action's label says, so the pair is not a sample; the episode goes on from here.
            if timings is not None:
                timings["slipped"] = timings.get("slipped", 0) + 1
            obs_depth = _depth(sim, cfg.depth_size) if cfg.depth_size else None
            continue
        goal = sim.positions()
        obs32, goal32 = obs.astype(np.float32), goal.astype(np.float32)
        s = {
            "obs": obs32,
            "goal": goal32,
            "flow": goal32 - obs32,
            "pick_vertex": verts.astype(np.int32),
            "pick": pick.astype(np.float32),
            "place": place.astype(np.float32),
            "arms": verts >= 0,
            "episode": np.int64(episode_id),
            "step": np.int32(step),
        }
        if cfg.depth_size:
            goal_depth = _depth(sim, cfg.depth_size)
            s["obs_depth"], s["goal_depth"] = obs_depth, goal_depth
            obs_depth = goal_depth
        samples.append(s)
    return samples


def generate_shard(
    cfg: DataConfig, split: str, index: int, out_dir: str, sim: ClothSim | None = None
) -> dict:
    """Generate and write one shard. Returns its summary (samples, timings)."""
    if split not in SPLITS:
        raise InputError(f"unknown split {split!r}; choose from {list(SPLITS)}")
    n_shards = cfg.num_shards(split)
    if not 0 <= index < n_shards:
        raise InputError(f"shard index {index} out of range [0, {n_shards}) for {split}")
    if sim is not None and sim.cfg != cfg.cloth_config():
        raise InputError("the simulator passed in is not the one the data config asks for (sim)")
    sim = sim or ClothSim(cfg.cloth_config())
    first = index * cfg.episodes_per_shard
    last = min(first + cfg.episodes_per_shard, cfg.episodes[split])
    timings: dict = {}
    samples = []
    for e in range(first, last):
        rng = np.random.default_rng([cfg.seed, SPLITS[split], e])
        episode_id = SPLITS[split] * 10**9 + e
        samples.extend(generate_episode(sim, rng, cfg, episode_id, timings))
    if not samples:
        raise RuntimeError(f"shard {split}-{index} produced no samples (every episode diverged)")
    arrays = {k: np.stack([s[k] for s in samples]) for k in samples[0]}
    arrays["edges"] = sim.edges
    meta = {
        "split": split,
        "shard": index,
        "episodes": [first, last],
        "samples": len(samples),
        "diverged": timings.get("diverged", 0),
        "slipped": timings.get("slipped", 0),
        "config": cfg.to_json(),
    }
    write_shard(shard_path(out_dir, split, index), arrays, meta)
    return {"samples": len(samples), **timings}


def _worker(args):
    cfg_json, split, index, out_dir = args
    cfg = DataConfig.from_json(cfg_json)
    sim = worker_sim(cfg.cloth_config())  # this process's simulator (`ffan_jax.sim.pool`)
    return split, index, generate_shard(cfg, split, index, out_dir, sim=sim)


def _config_path(out_dir: str) -> str:
    return os.path.join(out_dir, "config.json")


def simulator_record(cfg: DataConfig) -> dict:
    """Every simulator setting the dataset is made with (`ffan_jax.sim.simulator_record` of the
    resolved ClothConfig: its fields, the MuJoCo version and SIM_REVISION): kept as
    simulator.json beside config.json, so that a dataset made by another simulator is refused
    even where the config, and so the cache key, are the same (a changed ClothConfig default,
    another MuJoCo, a change of the physics code)."""
    from ffan_jax.sim.cloth import simulator_record as record

    return record(cfg.cloth_config())


def check_simulator(out_dir: str, cfg: DataConfig) -> None:
    """Refuse a dataset whose simulator.json differs from this config's simulator, naming the
    settings that differ. A dataset made before the record began (2026-12-22) gets one, as
    if made by today's simulator: nothing in it can tell."""
    path = os.path.join(out_dir, "simulator.json")
    want = simulator_record(cfg)
    if not os.path.exists(path):
        tmp = f"{path}.tmp-{os.getpid()}"
        try:
            with open(tmp, "w") as f:
                json.dump(want, f, indent=1, sort_keys=True)
            os.replace(tmp, path)
        except OSError:  # a read-only dataset made before the record: nothing to compare
            pass
        return
    with open(path) as f:
        have = json.load(f)
    # A setting added to ClothConfig after the dataset was made is missing from its record;
    # at its default it is the simulator the dataset was made with (a new setting's default
    # keeps the old behaviour; a change of behaviour bumps SIM_REVISION instead).
    default = simulator_record(DataConfig(grid=cfg.grid))
    diff = {
        k: (have.get(k), want.get(k))
        for k in sorted(set(have) | set(want))
        if have.get(k) != want.get(k) and not (k not in have and want.get(k) == default.get(k))
    }
    if diff:
        raise InputError(
            f"{out_dir} was made by a simulator with other settings (made with, now): {diff} "
            f"({path}); delete the dataset to regenerate it, or set the data config's sim "
            "section to the settings it was made with"
        )


def _check_config(out_dir: str, cfg: DataConfig) -> None:
    path = _config_path(out_dir)
    if os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
        if old != cfg.to_json():
            from ffan_jax.cache import config_hash

            raise InputError(
                f"{out_dir} holds a dataset made with a different config (hash "
                f"{config_hash(old)}, this config's is {config_hash(cfg.to_json())}; {path}); "
                "use another --out or delete it"
            )
    else:
        os.makedirs(out_dir, exist_ok=True)
        tmp = f"{path}.tmp-{os.getpid()}"
        with open(tmp, "w") as f:
            json.dump(cfg.to_json(), f, indent=1, sort_keys=True)
        os.replace(tmp, path)
    check_simulator(out_dir, cfg)


def pending_shards(
    cfg: DataConfig, out_dir: str, splits, shard_index: int = 0, num_shards: int = 1
) -> tuple[list[tuple[str, int]], int]:
    """Shards this job must still write, and how many of its shards are already done.

    A finished shard is one that reads back cleanly; anything else under its name is redone.
    """
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise InputError(f"need 0 <= shard-index < num-shards, got {shard_index}/{num_shards}")
    clear_stale_temp_files(out_dir)
    todo, done = [], 0
    for split in splits:
        for k in range(cfg.num_shards(split)):
            if k % num_shards != shard_index:
                continue
            p = shard_path(out_dir, split, k)
            if os.path.exists(p):
                try:
                    read_shard(p, keys=("episode",))
                    done += 1
                    continue
                except ShardError:
                    os.remove(p)
            todo.append((split, k))
    return todo, done


def generate(
    cfg: DataConfig,
    out_dir: str,
    splits=("train", "val", "test"),
    shard_index: int = 0,
    num_shards: int = 1,
    workers: int | None = None,
    progress: Callable[[dict], None] | bool | None = None,
    plan: Callable[[int, int], None] | None = None,
) -> dict:
    """Generate (or resume) a dataset. Returns totals: shards written, samples, timings.

    workers > 1 starts processes with the "spawn" method (MuJoCo is not fork-safe), so a script
    that calls this must guard its entry point with `if __name__ == "__main__":`.

    plan(todo, done) is called once the shards still to write are known; progress(summary)
    after each shard. progress=True draws a progress bar of shards and samples/s instead, and
    the totals get the wall "seconds".
    """
    if progress is True:
        return _generate_with_bar(cfg, out_dir, splits, shard_index, num_shards, workers)
    unknown = set(splits) - set(SPLITS)
    if unknown:
        raise InputError(f"unknown splits {sorted(unknown)}; choose from {list(SPLITS)}")
    _check_config(out_dir, cfg)
    todo, done = pending_shards(cfg, out_dir, splits, shard_index, num_shards)
    if plan:
        plan(len(todo), done)
    totals = {"shards_written": 0, "shards_skipped": done, "samples": 0}
    workers = max(1, workers or os.cpu_count() or 1)
    jobs = [(cfg.to_json(), s, k, out_dir) for s, k in todo]
    with SimPool(min(workers, len(jobs))) as pool:
        for _split, _k, res in pool.imap_unordered(_worker, jobs):
            totals["shards_written"] += 1
            for key, v in res.items():
                totals[key] = totals.get(key, 0) + v
            if progress:
                progress(res)
    return totals


def _generate_with_bar(cfg, out_dir, splits, shard_index, num_shards, workers) -> dict:
    import sys

    from tqdm import tqdm

    t0 = time.perf_counter()
    with tqdm(desc="data generate", unit="shard", file=sys.stderr) as bar:
        count = {"samples": 0}

        def tick(res):
            count["samples"] += res["samples"]
            rate = count["samples"] / (time.perf_counter() - t0)
            bar.set_postfix(samples=count["samples"], samples_per_s=f"{rate:.2f}")
            bar.update(1)

        def plan(todo, done):
            bar.reset(total=todo)
            bar.set_description(f"data generate ({done} shards already done)")

        totals = generate(
            cfg, out_dir, tuple(splits), shard_index, num_shards, workers, progress=tick, plan=plan
        )
    totals["seconds"] = time.perf_counter() - t0
    return totals
