"""Procedural folds: simulator-free (observation, goal, flow) samples with exact correspondence.

The FlyingChairs of this project. A sample starts from the simulator's flat cloth (N, 3) and
applies folds in pure JAX, so fresh samples are drawn inside the jitted train step:

- the observation is the flat cloth (with probability `obs_folds[0]`) or the cloth after 1-2
  folds (a folded start state, as later steps of the simulator's episodes are);
- the goal is the observation after 1-3 more folds;
- every fold reflects the vertices on one side of a line in the table plane across it and
  stacks them, upside down, on the layers below: z' = top_static + layer_gap + (top_moved - z).
  Its line is one of three kinds (`fold_types` weights):
  * "line": any direction, 10-50% of the vertices folded (corner-to-edge folds and the rest);
  * "corner": perpendicular to a cloth diagonal, 2-50% folded (one corner in, triangle);
  * "side": parallel to a cloth side, 10-50% folded (half, third and quarter side folds, and
    the two-arm side folds), each direction jittered by `jitter_deg`;
  compositions give double-corner, opposite-corners and all-corners-in goals and folds of
  folded cloth;
- a crease bulge (up to `crease_height`, decaying over `crease_width` from the line) on the
  folded layer, as the simulator's folds have (the committed goal set reaches 17 mm there);
- small smooth noise: a displacement field of `noise_modes` random Fourier modes over the flat
  cloth's coordinates, amplitude up to `noise` per mode, wavelength >= `noise_wavelength`,
  applied to every folded state, so the folds are not exactly piecewise rigid;
- optionally (a `rotate_fraction` of each batch) the goal rotated in-plane about its centroid
  by up to `max_angle_deg` and translated by up to `max_translation`, relabelled with the
  grid-symmetry rule of `ffan_jax.data.symmetry` so the flow label is well defined; and
  optionally the whole pair rotated and translated together (`pair_angle_deg`,
  `pair_translation`), so that the model also sees cloths that are not axis-aligned on the
  table.

The flow label is exactly goal - obs. Unrotated folds keep every mesh edge's length except
those that straddle a fold line (the crease: they shorten, never stretch); the noise changes
edge lengths by at most `noise_strain_bound(cfg)` relative strain. Vertical positions follow
the simulator: a settled cloth lies at `settled_z` (1.6 mm in the committed goal set, against
2.5 mm for the unsettled flat start) and each folded layer adds `layer_gap` (3.8 mm: the first
folded layer of the goal set lies at 5.4 mm).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ffan_jax.data.symmetry import canonical_relabel
from ffan_jax.errors import InputError, InputTypeError
from ffan_jax.geometry import rotate_xy

__all__ = [
    "FOLD_TYPES",
    "ProceduralConfig",
    "check_flat",
    "noise_strain_bound",
    "procedural_batch",
    "procedural_config",
    "procedural_pick_samples",
    "procedural_samples",
]

FOLD_TYPES = ("line", "corner", "side")


@dataclasses.dataclass(frozen=True)
class ProceduralConfig:
    """How procedural samples are drawn (frozen: a static argument under jit)."""

    obs_folds: tuple[float, ...] = (0.7, 0.25, 0.05)  # P(0, 1, 2 folds in the observation)
    goal_folds: tuple[float, ...] = (0.7, 0.2, 0.1)  # P(1, 2, 3 more folds in the goal)
    fold_types: tuple[float, ...] = (0.4, 0.3, 0.3)  # weights of "line", "corner", "side"
    # Fold line position as a fraction of the cloth's extent along the line's normal: 0.5 is a
    # half fold (of the vertices too, for side and corner folds); a corner fold at 0.1 folds
    # 2% of the vertices.
    fraction: tuple[float, float] = (0.1, 0.5)  # line and side folds
    corner_fraction: tuple[float, float] = (0.1, 0.5)  # corner folds
    jitter_deg: float = 8.0  # corner and side folds: line direction jitter
    settled_z: float = 0.0016  # m, a settled cloth's height
    layer_gap: float = 0.0038  # m, height added by each folded layer
    crease_height: float = 0.010  # m, crease bulge up to this (uniform per fold)
    crease_width: float = 0.015  # m, its decay length from the fold line
    noise: float = 0.0015  # m, amplitude per noise mode, up to this (uniform per sample)
    noise_modes: int = 4
    noise_wavelength: float = 0.12  # m, shortest noise wavelength
    rotate_fraction: float = 0.0  # fraction of goals rotated (relabelled)
    max_angle_deg: float = 180.0
    max_translation: float = 0.02  # m, goal translation (rotated goals)
    pair_angle_deg: float = 0.0  # rotate obs and goal together by up to this
    pair_translation: float = 0.0  # m, and translate them together by up to this
    # The grasp of a fold (`procedural_pick_samples`): pick 2 is sought among the flap's
    # vertices this close to the tip's depth (or a quarter of it, if more), and used when at
    # least `pick_separation` from pick 1 (the data generator's minimum arm separation).
    pick_band: float = 0.045  # m
    pick_separation: float = 0.08  # m

    def __post_init__(self):
        for name, n in (("obs_folds", 3), ("goal_folds", 3), ("fold_types", 3)):
            p = np.asarray(getattr(self, name), float)
            if p.shape != (n,) or not np.isfinite(p).all() or (p < 0).any() or p.sum() <= 0:
                raise InputError(
                    f"{name} must be {n} non-negative weights with a positive sum, "
                    f"got {getattr(self, name)}"
                )
        for name in ("fraction", "corner_fraction"):
            lo, hi = getattr(self, name)
            if not (0.0 < lo <= hi < 1.0):
                raise InputError(f"{name} must satisfy 0 < low <= high < 1, got {(lo, hi)}")
        if not (0.0 <= self.rotate_fraction <= 1.0):
            raise InputError(f"rotate_fraction must be in [0, 1], got {self.rotate_fraction}")
        for name in (
            "jitter_deg",
            "settled_z",
            "layer_gap",
            "crease_height",
            "noise",
            "max_angle_deg",
            "max_translation",
            "pair_angle_deg",
            "pair_translation",
            "pick_band",
            "pick_separation",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise InputError(f"{name} must be a finite number >= 0, got {v}")
        if not (self.crease_width > 0 and self.noise_wavelength > 0 and self.noise_modes >= 1):
            raise InputError("crease_width and noise_wavelength must be > 0, noise_modes >= 1")


def procedural_config(d: dict | None) -> ProceduralConfig:
    """A ProceduralConfig from an experiment config's dict (lists become tuples); unknown
    fields are an error."""
    d = dict(d or {})
    known = {f.name for f in dataclasses.fields(ProceduralConfig)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise InputError(f"unknown procedural field(s) {unknown}; known: {sorted(known)}")
    return ProceduralConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def noise_strain_bound(cfg: ProceduralConfig) -> float:
    """An upper bound on the relative edge-length change the smooth noise can cause: each
    mode's displacement gradient is at most amplitude * 2 pi / wavelength, in 3 axes."""
    return cfg.noise_modes * cfg.noise * 2.0 * math.pi / cfg.noise_wavelength * math.sqrt(3.0)


def check_flat(flat) -> None:
    """Raise ValueError on a flat cloth the generator cannot fold (eagerly; not under jit)."""
    shape = jnp.shape(flat)
    if len(shape) != 2 or shape[-1] != 3:
        raise InputError(f"flat cloth must be (N, 3), got {shape}")
    if shape[0] < 4:
        raise InputError(f"flat cloth needs at least 4 vertices, got {shape[0]}")
    if not isinstance(flat, jax.core.Tracer) and not np.isfinite(np.asarray(flat)).all():
        raise InputError("flat cloth contains NaN or inf")


# ------------------------------------------------------------------------------ one fold
def _categorical(u, weights) -> jax.Array:
    """The index drawn by the uniform u from (static) weights."""
    cum = np.cumsum(weights) / np.sum(weights)
    return jnp.sum(u >= jnp.asarray(cum[:-1], jnp.float32))


def _heightmap(xy, z, valid, cells: int, extent: float):
    """Top height per cell of a cells x cells grid over [-extent, extent]^2 (-inf if empty),
    and each point's cell index."""
    ij = jnp.clip(((xy + extent) / (2 * extent) * cells).astype(jnp.int32), 0, cells - 1)
    cell = ij[:, 0] * cells + ij[:, 1]
    top = jax.ops.segment_max(jnp.where(valid, z, -jnp.inf), cell, num_segments=cells * cells)
    return top, cell


def _cells(xy, cells: int, extent: float):
    ij = jnp.clip(((xy + extent) / (2 * extent) * cells).astype(jnp.int32), 0, cells - 1)
    return ij[:, 0] * cells + ij[:, 1]


def _fold(key, x, centre, cfg: ProceduralConfig):
    return _fold_with_flap(key, x, centre, cfg)[0]


def _fold_with_flap(key, x, centre, cfg: ProceduralConfig):
    """Fold state x (N, 3) once along a random line. Corner and side folds are relative to
    the table axes, which are the flat cloth's sides (folds do not rotate the cloth).

    The folded vertices land upside down on what lies under them: z' = h_static(landing) +
    layer_gap + (h_moved(origin) - z), with h the top height of the static / moved vertices
    in a coarse height map (`_HEIGHT_CELLS` cells over the table), and nothing under a
    landing point meaning the table.

    Returns the folded state, the flap (N,) bool (the vertices that moved), each vertex's
    depth past the fold line (N,) (> 0 on the flap) and the line's unit normal (2,)."""
    u = jax.random.uniform(key, (5,))  # one draw for all of a fold's choices
    kind = _categorical(u[0], cfg.fold_types)
    quarter = jnp.floor(4.0 * u[1]) * (jnp.pi / 2)
    jitter = jnp.deg2rad(cfg.jitter_deg) * (2.0 * u[2] - 1.0)
    phi = jnp.select(
        [kind == 0, kind == 1], [2 * jnp.pi * u[1], quarter + jnp.pi / 4 + jitter], quarter + jitter
    )
    lo = jnp.where(kind == 1, cfg.corner_fraction[0], cfg.fraction[0])
    hi = jnp.where(kind == 1, cfg.corner_fraction[1], cfg.fraction[1])
    frac = lo + (hi - lo) * u[3]
    nrm = jnp.stack([jnp.cos(phi), jnp.sin(phi)])  # unit normal; the folded side is along it
    p = (x[:, :2] - centre) @ nrm  # (N,)
    pmax, pmin = jnp.max(p), jnp.min(p)
    d = p - (pmax - frac * (pmax - pmin))
    moved = d > 0
    xy = jnp.where(moved[:, None], x[:, :2] - 2.0 * d[:, None] * nrm[None], x[:, :2])
    z = x[:, 2]
    cells, ext = _HEIGHT_CELLS, _HEIGHT_EXTENT
    h_static, _ = _heightmap(x[:, :2] - centre, z, ~moved, cells, ext)
    h_moved, cell_o = _heightmap(x[:, :2] - centre, z, moved, cells, ext)
    under = h_static[_cells(xy - centre, cells, ext)]
    under = jnp.where(jnp.isfinite(under), under, cfg.settled_z - cfg.layer_gap)
    crease = cfg.crease_height * u[4] * jnp.exp(-d / cfg.crease_width)
    z_new = jnp.where(moved, under + cfg.layer_gap + (h_moved[cell_o] - z) + crease, z)
    return jnp.concatenate([xy, z_new[:, None]], axis=-1), moved, d, nrm


# The height map of `_fold`: 2.5 cm cells over +-0.3 m.
_HEIGHT_CELLS = 24
_HEIGHT_EXTENT = 0.3


def _folds(key, x, centre, n, max_n: int, cfg):
    """Apply n (traced, <= max_n) folds to x."""
    for i in range(max_n):
        y = _fold(jax.random.fold_in(key, i), x, centre, cfg)
        x = jnp.where(i < n, y, x)
    return x


def _noise(key, flat, grid: int, cfg: ProceduralConfig):
    """(N, 3) smooth displacement: per axis, a sum of `noise_modes` plane waves over the flat
    cloth's coordinates. The flat cloth is a regular grid (vertex i * grid + j at o + i a +
    j b), so each wave sin(w . x + phase) = sin(alpha_i + beta_j) is an outer product of
    2 * grid sines and cosines (angle addition) instead of N sines."""
    kw, kp, ka, ks = jax.random.split(key, 4)
    m = cfg.noise_modes
    wavelength = cfg.noise_wavelength * (1.0 + 2.0 * jax.random.uniform(kw, (m, 1)))
    angle = jax.random.uniform(kp, (m, 1), maxval=2 * jnp.pi)
    phase = jax.random.uniform(ks, (m, 3), maxval=2 * jnp.pi)
    amp = cfg.noise * jax.random.uniform(ka, (m, 3))  # (M, 3) per mode and axis
    amp = amp * jnp.array([1.0, 1.0, 0.3])  # gentler vertically: the cloth lies on the table
    k = 2 * jnp.pi / wavelength  # (M, 1)
    wx, wy = k * jnp.cos(angle), k * jnp.sin(angle)  # (M, 1)
    o, a, b = flat[0, :2], flat[grid, :2] - flat[0, :2], flat[1, :2] - flat[0, :2]
    idx = jnp.arange(grid, dtype=jnp.float32)
    alpha = (wx * o[0] + wy * o[1])[:, :, None] + phase[:, None, :]  # (M, 1, 3)
    alpha = alpha + (idx[None, :, None] * (wx * a[0] + wy * a[1])[:, :, None])  # (M, G, 3)
    beta = jnp.broadcast_to((idx[None, :] * (wx * b[0] + wy * b[1]))[:, :, None], alpha.shape)
    wave = jnp.einsum("mic,mjc->ijc", amp[:, None] * jnp.sin(alpha), jnp.cos(beta))
    wave = wave + jnp.einsum("mic,mjc->ijc", amp[:, None] * jnp.cos(alpha), jnp.sin(beta))
    return wave.reshape(grid * grid, 3)


def _sample(key, flat, grid: int, cfg: ProceduralConfig, picks: bool = False):
    """One sample: obs, goal (N, 3), not yet rotated apart. With `picks`, the goal is one fold
    of the observation and the sample also has that fold's grasp (`_flap_picks`): pick_vertex
    (2,) int32 (-1 for no second arm) and arms (2,) bool."""
    ko, kn1, kn2, kno, kng, kp = jax.random.split(key, 6)
    flat_xy = flat[:, :2]
    settled = flat.at[:, 2].set(cfg.settled_z)
    centre = flat_xy.mean(0)
    u = jax.random.uniform(ko, (2,))
    n_obs = _categorical(u[0], cfg.obs_folds)
    n_goal = 1 + _categorical(u[1], cfg.goal_folds)
    obs_state = _folds(kno, settled, centre, n_obs, 2, cfg)
    scale_o = jax.random.uniform(kn1, ())
    obs_noisy = obs_state + scale_o * _noise(jax.random.fold_in(kn1, 1), flat, grid, cfg)
    obs = jnp.where(n_obs > 0, obs_noisy, flat)
    if picks:
        # _folds' first fold, alone.
        goal_state, flap, depth, nrm = _fold_with_flap(
            jax.random.fold_in(kng, 0), obs_state, centre, cfg
        )
        pick_vertex = _flap_picks(obs_state, flap, depth, nrm, cfg)
    else:
        goal_state = _folds(kng, obs_state, centre, n_goal, 3, cfg)
    scale_g = jax.random.uniform(kn2, ())
    goal = goal_state + scale_g * _noise(jax.random.fold_in(kn2, 1), flat, grid, cfg)
    # The whole pair placed elsewhere on the table.
    k1, k2 = jax.random.split(kp)
    pa = jnp.deg2rad(cfg.pair_angle_deg) * jax.random.uniform(k1, (), minval=-1.0, maxval=1.0)
    pt = cfg.pair_translation * jax.random.uniform(k2, (2,), minval=-1.0, maxval=1.0)
    obs = rotate_xy(obs, pa, centre, pt)
    goal = rotate_xy(goal, pa, centre, pt)
    if picks:
        return obs, goal, pick_vertex, pick_vertex >= 0
    return obs, goal


def _flap_picks(x, flap, depth, nrm, cfg: ProceduralConfig):
    """The grasp that makes a fold (2,) int32: pick 1 is the flap's tip, its vertex deepest
    past the line (the top layer where layers lie stacked, the end of the edge where the edge
    is parallel to the line); pick 2 is, among the flap's vertices at least half as deep as
    the tip and within max(`pick_band`, a quarter of its depth) of it, the one farthest from
    the tip along the line, kept (two arms) when it lies at least `pick_separation` from
    pick 1 and -1 (one arm) otherwise. So a corner fold takes its corner, a side fold the
    side's two corners, and a long oblique flap its outer edge's two ends."""
    tangent = jnp.stack([-nrm[1], nrm[0]])
    t = x[:, :2] @ tangent
    mid = jnp.sum(jnp.where(flap, t, 0.0)) / jnp.maximum(jnp.sum(flap), 1)
    # Ties (a side parallel to the line) go to the end of the edge: 1 mm per metre from the
    # flap's middle, far below a grid cell's depth.
    tip_score = jnp.where(flap, depth + x[:, 2] + 1e-3 * jnp.abs(t - mid), -jnp.inf)
    v1 = jnp.argmax(tip_score)
    dmax = depth[v1]
    band = flap & (depth >= jnp.maximum(dmax - jnp.maximum(cfg.pick_band, 0.25 * dmax), 0.5 * dmax))
    along = jnp.abs(t - t[v1])
    # Ties along the line (a band several rows deep) go to the deepest row.
    v2 = jnp.argmax(jnp.where(band, along + x[:, 2] + 0.1 * depth, -jnp.inf))
    two = jnp.linalg.norm(x[v2, :2] - x[v1, :2]) >= cfg.pick_separation
    return jnp.stack([v1, jnp.where(two, v2, -1)]).astype(jnp.int32)


def _check_inputs(flat, grid: int, cfg) -> None:
    """The flat cloth (`check_flat`), its vertex count against the grid, and the config's type:
    ValueError / TypeError, eagerly (shapes are static under jit too)."""
    check_flat(flat)
    if jnp.shape(flat)[0] != grid * grid:
        raise InputError(
            f"flat cloth has {jnp.shape(flat)[0]} vertices, not grid^2 = {grid * grid}"
        )
    if not isinstance(cfg, ProceduralConfig):
        raise InputTypeError(f"cfg must be a ProceduralConfig, got {type(cfg).__name__}")


def procedural_batch(key, flat, *, batch_size: int, grid: int, cfg: ProceduralConfig):
    """`batch_size` procedural samples from the flat cloth (N, 3) of a grid x grid mesh.

    Returns obs, goal, flow (B, N, 3), flow = goal - obs exactly. Pure and jittable: call it
    inside a train step with a fresh key each step (under an outer jit the NaN check of the
    flat cloth is skipped, as a traced value cannot be inspected). A fixed key gives a fixed
    batch.
    """
    _check_inputs(flat, grid, cfg)
    if not isinstance(batch_size, int) or batch_size < 1:
        raise InputError(f"batch_size must be an int >= 1, got {batch_size!r}")
    return _batch(key, jnp.asarray(flat, jnp.float32), batch_size, grid, cfg)


def procedural_samples(keys, flat, grid: int, cfg: ProceduralConfig):
    """One unrotated sample per key: keys (B, 2) -> obs, goal (B, N, 3). For a train step
    that draws one key per sample and rotates goals itself (`augment_goal`)."""
    flat = jnp.asarray(flat, jnp.float32)
    return jax.vmap(lambda k: _sample(k, flat, grid, cfg))(keys)


def procedural_pick_samples(keys, flat, grid: int, cfg: ProceduralConfig):
    """One single-fold sample per key with the grasp that makes it, for PickNet: keys (B, 2)
    -> obs, goal (B, N, 3), pick_vertex (B, 2) int32 (-1: no second arm), arms (B, 2) bool.
    The observation is drawn as for `procedural_samples` (flat, or after 1-2 folds) and the
    goal is exactly one more fold of it, so the sample is one pick-and-place action;
    `goal_folds` and the goal rotation do not apply. Bad inputs raise as `procedural_batch`'s
    do (the NaN check is skipped under an outer jit)."""
    _check_inputs(flat, grid, cfg)
    flat = jnp.asarray(flat, jnp.float32)
    return jax.vmap(lambda k: _sample(k, flat, grid, cfg, picks=True))(keys)


@functools.partial(jax.jit, static_argnums=(2, 3, 4))
def _batch(key, flat, batch_size: int, grid: int, cfg: ProceduralConfig):
    ks, kr = jax.random.split(key)
    obs, goal = procedural_samples(jax.random.split(ks, batch_size), flat, grid, cfg)
    # The first round(rotate_fraction * B) goals rotated about their centroids and relabelled
    # (the samples are i.i.d., so which ones does not matter); the relabelling costs as much
    # as the folds, so it runs on those alone.
    r = int(round(cfg.rotate_fraction * batch_size))
    if r:
        rot = jax.vmap(lambda k, o, g: _rotate_goal(k, o, g, grid, cfg))(
            jax.random.split(kr, r), obs[:r], goal[:r]
        )
        goal = goal.at[:r].set(rot)
    return obs, goal, goal - obs


def _rotate_goal(key, obs, goal, grid: int, cfg: ProceduralConfig):
    k1, k2 = jax.random.split(key)
    theta = jnp.deg2rad(cfg.max_angle_deg) * jax.random.uniform(k1, (), minval=-1.0, maxval=1.0)
    t = cfg.max_translation * jax.random.uniform(k2, (2,), minval=-1.0, maxval=1.0)
    rotated = rotate_xy(goal, theta, goal[:, :2].mean(0), t)
    return canonical_relabel(obs, rotated, grid)[0]
