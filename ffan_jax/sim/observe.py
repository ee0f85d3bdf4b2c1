"""Observations from the top camera: a depth image to the cloth's point cloud, as a robot sees it.

`depth_to_cloud` assumes what a real set-up knows, a top camera (`Camera`) and the table plane
at z = 0, and nothing of the simulator's mesh:

1. pixels with depth 0 (no return) or NaN are not points; NaN depths are an error unless
   `CloudConfig.nan="drop"`, since a sensor that returns NaN should say so;
2. optional sensor effects: Gaussian depth noise and the loss of a share of the pixels;
3. every other pixel is deprojected (`Camera.deproject_image`) and moved down by the surface's
   inflation (`surface_offset`: MuJoCo draws the flex cloth inflated by its contact radius; 0
   for a real camera);
4. the cloth is what lies above the table by more than `min_height`;
5. at most `max_points` remain: farthest-point sampling (`downsample="fps"`) or one point per
   voxel of side `voxel`, the mean of its pixels (`"voxel"`, then FPS if still too many).

Only the top surface is seen, so a fold hides the layers under it. Too few cloth points (an
empty or nearly empty image) raise an error naming the count. `pad_cloud` pads a cloud to the
fixed size a jitted model takes, with a mask, and refuses a larger one.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ffan_jax.errors import InputError
from ffan_jax.sim.cloth import Camera, ClothSim

__all__ = [
    "CloudConfig",
    "border_pixels",
    "cloud_for_pixel",
    "depth_to_cloud",
    "farthest_masked",
    "farthest_points",
    "observe",
    "pad_cloud",
]

DOWNSAMPLES = ("fps", "voxel")


@dataclasses.dataclass(frozen=True)
class CloudConfig:
    """How a depth image becomes a cloud (see the module docstring)."""

    image_size: int = 64  # px of the rendered depth image (the camera's resolution)
    max_points: int = 1000
    downsample: str = "fps"  # or "voxel"
    voxel: float = 0.01  # m: the voxel side of downsample="voxel"
    min_height: float = 0.001  # m above the table: lower returns are the table
    min_points: int = 20  # fewer cloth points: no cloth in view, an error
    depth_noise: float = 0.0  # m: std of Gaussian noise added to each depth
    dropout: float = 0.0  # share of the cloth's pixels lost
    nan: str = "error"  # or "drop": NaN depths are dropped as no return

    def __post_init__(self):
        if self.downsample not in DOWNSAMPLES:
            raise InputError(f"downsample must be one of {DOWNSAMPLES}, got {self.downsample!r}")
        if self.nan not in ("error", "drop"):
            raise InputError(f"nan must be 'error' or 'drop', got {self.nan!r}")
        if self.max_points < 3 or self.min_points < 3 or self.image_size < 8:
            raise InputError("need max_points >= 3, min_points >= 3 and image_size >= 8")
        if not (0.0 <= self.dropout < 1.0) or self.depth_noise < 0 or self.voxel <= 0:
            raise InputError("need 0 <= dropout < 1, depth_noise >= 0 and voxel > 0")


def cloud_for_pixel(pixel: float, **fields) -> CloudConfig:
    """The `CloudConfig` of the top camera whose pixels cover `pixel` m of the table: 64 px at
    the default 8.4 mm (`Camera.pixel_size_at_table`), as many more as the pixel is finer (what
    a camera FlowNet's `CameraSamples.pixel` was trained for); other fields as given."""
    if not pixel > 0.0:
        raise InputError(f"pixel must be > 0 m, got {pixel}")
    return CloudConfig(image_size=int(round(64 * 0.0084 / pixel)), **fields)


def farthest_points(points: np.ndarray, count: int) -> np.ndarray:
    """Indices of `count` points of `points` (M, 3) by farthest-point sampling, from the point
    nearest the centroid (deterministic). Jitted: the cloud is padded to the next power of two,
    so a camera's clouds compile a few times, not once per size."""
    p = np.asarray(points, np.float32)
    if count >= len(p):
        return np.arange(len(p))
    size = 1 << int(np.ceil(np.log2(len(p))))
    padded = np.zeros((size, 3), np.float32)
    padded[: len(p)] = p
    return np.asarray(_fps(jnp.asarray(padded), len(p), count))


@functools.partial(jax.jit, static_argnums=(2,))
def _fps(points: jax.Array, m, count: int) -> jax.Array:
    return farthest_masked(points, jnp.arange(points.shape[0]) < m, count)


def farthest_masked(points: jax.Array, mask: jax.Array, count: int) -> jax.Array:
    """(count,) indices into `points` (M, 3) by farthest-point sampling of its real points
    (`mask` (M,)), from the real point nearest their centroid; pure JAX (jit-safe, `count`
    static). With fewer real points than `count`, the rest repeat real ones."""
    real = jnp.asarray(mask, bool)
    m = jnp.maximum(jnp.sum(real), 1)

    def dist2(c):
        return jnp.sum((points - c) ** 2, 1)

    centre = jnp.sum(jnp.where(real[:, None], points, 0.0), 0) / m
    first = jnp.argmin(jnp.where(real, dist2(centre), jnp.inf))
    d = jnp.where(real, dist2(points[first]), -1.0)
    chosen = jnp.zeros(count, jnp.int32).at[0].set(first)

    def body(i, carry):
        chosen, d = carry
        nxt = jnp.argmax(d)
        d = jnp.minimum(d, jnp.where(real, dist2(points[nxt]), -1.0))
        return chosen.at[i].set(nxt), d

    return jax.lax.fori_loop(1, count, body, (chosen, d))[0]


def _voxel_means(points: np.ndarray, side: float) -> np.ndarray:
    keys = np.floor(points / side).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    sums = np.zeros((inverse.max() + 1, 3))
    np.add.at(sums, inverse, points)
    return sums / np.bincount(inverse)[:, None]


def depth_to_cloud(
    depth: np.ndarray,
    camera: Camera,
    cfg: CloudConfig = CloudConfig(),
    *,
    surface_offset: float = 0.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """The cloth's point cloud (M, 3) float32, M <= cfg.max_points, from a top-down depth image
    (S, S) in metres (0 = no return). rng draws the sensor effects (needed when they are on)."""
    d = np.asarray(depth, np.float64)
    if d.ndim != 2 or d.shape[0] != d.shape[1] or d.shape[0] != camera.size:
        raise InputError(
            f"depth must be ({camera.size}, {camera.size}) for this camera, got {d.shape}"
        )
    bad = ~np.isfinite(d)
    if bad.any():
        if cfg.nan == "error":
            raise InputError(f"the depth image has {int(bad.sum())} NaN or inf depths")
        d = np.where(bad, 0.0, d)
    if cfg.depth_noise > 0 or cfg.dropout > 0:
        if rng is None:
            raise InputError("depth_noise and dropout need an rng")
        on = d > 0
        d = np.where(on, d + cfg.depth_noise * rng.standard_normal(d.shape), 0.0)
        d = np.where(rng.random(d.shape) < cfg.dropout, 0.0, d)
    pts, _ = _cloth_pixels(d, camera, cfg, surface_offset)
    if len(pts) < cfg.min_points:
        raise InputError(
            f"no cloth in view: {len(pts)} points above the table, fewer than min_points "
            f"{cfg.min_points}"
        )
    if cfg.downsample == "voxel":
        pts = _voxel_means(pts, cfg.voxel)
    pts = pts[np.sort(farthest_points(pts, cfg.max_points))]
    return pts.astype(np.float32)


def _cloth_pixels(d, camera: Camera, cfg: CloudConfig, surface_offset: float):
    """The deprojected points (M, 3) of the pixels of a finite depth image that see the cloth
    (more than `cfg.min_height` above the table), and their (row, col) indices (M, 2)."""
    pts, rc = camera.deproject_image(np.maximum(d, 0.0))
    pts[:, 2] -= surface_offset
    cloth = pts[:, 2] > cfg.min_height
    return pts[cloth], rc[cloth]


def border_pixels(
    depth: np.ndarray, camera: Camera, cfg: CloudConfig = CloudConfig(), *, surface_offset=0.0
) -> int:
    """How many of a top-down depth image's outermost pixels see the cloth (NaN depths count as
    no return). More than 0: the cloth may run out of the camera's view, and its cloud may lack
    what lies beyond; a higher camera sees it all."""
    d = np.asarray(depth, np.float64)
    if d.shape != (camera.size, camera.size):
        raise InputError(
            f"depth must be ({camera.size}, {camera.size}) for this camera, got {d.shape}"
        )
    _, rc = _cloth_pixels(np.where(np.isfinite(d), d, 0.0), camera, cfg, surface_offset)
    last = d.shape[0] - 1
    return int(np.sum((rc == 0).any(1) | (rc == last).any(1)))


def observe(sim: ClothSim, cfg: CloudConfig = CloudConfig(), rng=None) -> np.ndarray:
    """The simulator's cloth as its top camera sees it (`depth_to_cloud` of `render_depth`)."""
    depth = sim.render_depth(cfg.image_size)
    return depth_to_cloud(
        depth, sim.camera(cfg.image_size), cfg, surface_offset=sim.cfg.radius, rng=rng
    )


def pad_cloud(points: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(size, 3) float32 points, the cloud first and zeros after, and the (size,) bool mask of
    real points. A cloud larger than `size` is an error, never cut silently."""
    p = np.asarray(points, np.float32)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"points must be (M, 3), got {p.shape}")
    if len(p) > size:
        raise InputError(f"a cloud of {len(p)} points does not fit the padded size {size}")
    out = np.zeros((size, 3), np.float32)
    out[: len(p)] = p
    return out, np.arange(size) < len(p)
