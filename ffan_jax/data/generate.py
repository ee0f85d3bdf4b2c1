"""Fold-dataset generation, in the manner of FFN's (unreleased) generator.

Episodes start from the flat cloth and take 3-5 random actions. Every action is one sample:
(observation positions, goal positions = positions after the action, the action, ground-truth
flow = goal - observation per vertex, episode and step ids).

The action distribution (`ActionConfig`, all documented in docs/data.md):
- pick 1 is near a cloth corner with probability `corner_prob` (a corner vertex, moved up to
  `corner_jitter` grid cells along each grid axis), otherwise any vertex;
- with probability `bimanual_prob` a second arm picks another vertex drawn the same way (another
  corner when near corners); if the two picks are closer than `min_pick_separation` the action
  is single-arm, as FFN drops arm 2;
- the place direction is perpendicular to the pick1-pick2 line, on the side of the cloth centre
  (single-arm: from the pick towards the cloth centre), turned by up to `direction_noise_deg`;
- the distance is uniform in [`min_distance`, `max_distance`], and both arms move by the same
  displacement.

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

from ffan_jax.data.shards import ShardError, clear_stale_temp_files, read_shard, write_shard
from ffan_jax.errors import InputError
from ffan_jax.geometry import corner_ij, rotate_vectors
from ffan_jax.sim.cloth import ClothConfig, ClothSim, SimulationDiverged
from ffan_jax.sim.pool import SimPool, worker_sim

__all__ = [
    "ActionConfig",
    "DataConfig",
    "SPLITS",
    "check_simulator",
    "generate",
    "generate_shard",
    "sample_action",
    "shard_path",
    "simulator_record",
]

SPLITS = {"train": 0, "val": 1, "test": 2}
SAMPLE_KEYS = ("obs", "goal", "flow", "pick_vertex", "pick", "place", "arms", "episode", "step")


@dataclasses.dataclass(frozen=True)
class ActionConfig:
    corner_prob: float = 0.9
    corner_jitter: int = 2  # grid cells
    bimanual_prob: float = 0.8
    min_pick_separation: float = 0.08  # m (FFN: 30 px at 2.7 mm/px)
    direction_noise_deg: float = 20.0
    min_distance: float = 0.07  # m (FFN: 7-40 cm)
    max_distance: float = 0.30  # m; our 29 cm cloth, so longer carries only drag it
    min_actions: int = 3
    max_actions: int = 5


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
def _draw_pick(rng, grid: int, acfg: ActionConfig, exclude_corner: int | None):
    """A pick vertex index and the corner it came from (-1 for a uniform pick)."""
    if rng.random() < acfg.corner_prob:
        choices = [c for c in range(4) if c != exclude_corner]
        c = int(rng.choice(choices))
        ij = corner_ij(grid)[c] + rng.integers(-acfg.corner_jitter, acfg.corner_jitter + 1, 2)
        ij = np.clip(ij, 0, grid - 1)
        return int(ij[0] * grid + ij[1]), c
    return int(rng.integers(grid * grid)), -1


def sample_action(
    rng: np.random.Generator,
    positions: np.ndarray,
    grid: int,
    acfg: ActionConfig,
    workspace: float = 0.45,
):
    """Draw one action on the cloth at `positions` (N, 3).

    Returns (pick_vertex (2,) int with -1 for an inactive arm, pick points (2, 3),
    place points (2, 3)), with NaN rows for an inactive arm.
    """
    v1, c1 = _draw_pick(rng, grid, acfg, None)
    v2 = -1
    if rng.random() < acfg.bimanual_prob:
        v2, _ = _draw_pick(rng, grid, acfg, c1 if c1 >= 0 else None)
        sep = np.linalg.norm(positions[v1, :2] - positions[v2, :2])
        if v2 == v1 or sep < acfg.min_pick_separation:
            v2 = -1
    centre = positions[:, :2].mean(0)
    p1 = positions[v1, :2]
    if v2 >= 0:
        p2 = positions[v2, :2]
        line = p2 - p1
        normal = np.array([-line[1], line[0]]) / (np.linalg.norm(line) + 1e-12)
        mid = 0.5 * (p1 + p2)
        if np.dot(centre - mid, normal) < 0:
            normal = -normal
        direction = normal
    else:
        to_c = centre - p1
        norm = np.linalg.norm(to_c)
        direction = (
            to_c / norm
            if norm > 1e-6
            else rotate_vectors(np.array([1.0, 0.0]), np.deg2rad(rng.uniform(0, 360)))
        )
    direction = rotate_vectors(
        direction, np.deg2rad(rng.uniform(-acfg.direction_noise_deg, acfg.direction_noise_deg))
    )
    dist = rng.uniform(acfg.min_distance, acfg.max_distance)
    verts = np.array([v1, v2])
    pick = np.full((2, 3), np.nan)
    place = np.full((2, 3), np.nan)
    for k, v in enumerate(verts):
        if v < 0:
            continue
        pick[k] = positions[v]
        xy = np.clip(positions[v, :2] + dist * direction, -workspace, workspace)
        place[k] = (xy[0], xy[1], 0.0)
    return verts, pick, place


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
    progress: Callable[[dict], None] | None = None,
    plan: Callable[[int, int], None] | None = None,
) -> dict:
    """Generate (or resume) a dataset. Returns totals: shards written, samples, timings.

    workers > 1 starts processes with the "spawn" method (MuJoCo is not fork-safe), so a script
    that calls this must guard its entry point with `if __name__ == "__main__":`.

    plan(todo, done) is called once the shards still to write are known; progress(summary)
    after each shard.
    """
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
