"""Top-down depth images of the cloth mesh in JAX, for the FabricFlowNet baseline.

FFN sees the cloth through a depth camera straight above it. MuJoCo's renderer
(`ClothSim.render_depth`) is that camera, but it runs on OpenGL outside JAX. The FFN models are
trained on images made from point clouds inside the jitted train step, after augmentation, and
need dense ground-truth flow that agrees with the pixels. So this module rasterises the mesh
triangles with the simulator's pinhole model (`ffan_jax.sim.cloth.Camera.top_down`, whose
intrinsics `ImageCamera` reads) and a z-buffer, and interpolates any per-vertex attribute (the
flow) over the visible triangle. `project` and `deproject` are `Camera.project` and
`Camera.deproject` for that top-down pose, in JAX (jit-safe, float32), with the same operations.
`tests/test_ffn.py` checks the images against MuJoCo's depth camera.

Conventions follow `Camera`: pixel (row, col) has its centre at (u, v) = (col + 0.5, row + 0.5);
row 0 is the +y edge; depth is camera height minus z; background depth is 0.

Each triangle only tests the pixels of a small window at its projected corner (the window side
is static, from the mesh spacing and the image scale), so the cost grows with the number of
triangles, not triangles x pixels.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from ffan_jax.errors import InputError, InputTypeError
from ffan_jax.geometry import grid_triangles
from ffan_jax.sim.cloth import Camera, ClothConfig

__all__ = [
    "ImageCamera",
    "camera_for",
    "cloth_spacing",
    "deproject",
    "grid_triangles",
    "project",
    "rasterize",
    "render_depth",
]


_CLOTH = ClothConfig()


@dataclasses.dataclass(frozen=True)
class ImageCamera:
    """The simulator's top camera (`Camera.top_down`) at one image size, as a hashable value (a
    static jit argument). The defaults are the simulator's (`ClothConfig`); `for_cloth` takes
    another cloth config's."""

    size: int = 64
    height: float = _CLOTH.camera_height  # m above the table
    fovy_deg: float = _CLOTH.camera_fovy
    # MuJoCo draws the flex surface inflated by its contact radius (ClothConfig.radius), so its
    # depth camera sees the cloth this much nearer than the mid-surface; images here match it.
    radius: float = _CLOTH.radius

    def __post_init__(self):
        if self.size < 8:
            raise InputError(f"image size must be >= 8 px, got {self.size}")

    @classmethod
    def for_cloth(cls, cloth: ClothConfig, size: int) -> ImageCamera:
        return cls(size, cloth.camera_height, cloth.camera_fovy, cloth.radius)

    @property
    def camera(self) -> Camera:
        """The simulator's pinhole model of this camera."""
        return Camera.top_down(self.height, self.fovy_deg, self.size)

    @property
    def focal(self) -> float:
        return float(self.camera.K[0, 0])

    @property
    def pixel_size(self) -> float:
        """Metres per pixel on the table plane."""
        return self.camera.pixel_size_at_table


def camera_for(cfg: dict) -> ImageCamera:
    """The camera of an FFN run's config (its FlowNet's image size)."""
    return ImageCamera(size=int(cfg["ffn_flownet"]["model"]["image_size"]))


def cloth_spacing(grid: int) -> float:
    """The simulator's mesh spacing (m) of a grid x grid cloth."""
    return float(ClothConfig(grid=grid).spacing)


def project(cam: ImageCamera, points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """World points (..., 3) -> pixel coords (..., 2) as (u=col, v=row), and depth (...)."""
    depth = cam.height - points[..., 2]
    f, c = cam.focal, cam.size / 2.0
    u = f * points[..., 0] / depth + c
    v = -f * points[..., 1] / depth + c
    return jnp.stack([u, v], axis=-1), depth


def deproject(cam: ImageCamera, uv: jax.Array, depth: jax.Array) -> jax.Array:
    """Pixel coords (..., 2) and mid-surface depth (...) -> world points (..., 3). (An image's
    depth is nearer by `cam.radius`: add it back first.)"""
    f, c = cam.focal, cam.size / 2.0
    x = (uv[..., 0] - c) * depth / f
    y = -(uv[..., 1] - c) * depth / f
    return jnp.stack([x, y, cam.height - depth], axis=-1)


def _window(cam: ImageCamera, spacing: float) -> int:
    """Side of the pixel window that covers any one projected triangle of the mesh."""
    # A triangle's bounding box is at most one mesh spacing per axis on the table; 15% covers
    # perspective for layers a few centimetres up and small stretch.
    return int(math.ceil(1.15 * spacing / cam.pixel_size)) + 1


def rasterize(
    cam: ImageCamera,
    points: jax.Array,
    triangles: np.ndarray,
    attributes: jax.Array | None = None,
    *,
    spacing: float,
) -> tuple[jax.Array, jax.Array | None]:
    """Z-buffer the mesh into a (size, size) depth image (0 = background), and interpolate
    per-vertex attributes (N, C) barycentrically over the nearest triangle -> (size, size, C)
    (0 off the cloth). points (N, 3); triangles (T, 3) static; spacing the mesh spacing (m).
    """
    if jnp.ndim(points) != 2 or jnp.shape(points)[-1] != 3:
        raise InputError(f"points must be (N, 3), got {jnp.shape(points)}")
    if not jnp.issubdtype(jnp.result_type(points), jnp.floating):
        raise InputTypeError(f"points must be floating point, got {jnp.result_type(points)}")
    triangles = np.asarray(triangles)
    if triangles.size and (triangles.min() < 0 or triangles.max() >= jnp.shape(points)[0]):
        raise InputError(f"triangles index outside the {jnp.shape(points)[0]} points")
    s = cam.size
    w = _window(cam, spacing)
    uv, depth = project(cam, points)  # (N, 2), (N,)
    tri = jnp.asarray(triangles)
    # A triangle with a non-finite vertex, or one at or above the camera, is not drawn.
    drawable = jnp.all(jnp.isfinite(uv[tri]), axis=(1, 2)) & jnp.all(depth[tri] > 1e-6, axis=1)
    uv = jnp.where(jnp.isfinite(uv), uv, 0.0)
    depth = jnp.where(jnp.isfinite(depth), depth, 1.0)
    a, b, c = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]  # (T, 2)
    lo_f = jnp.floor(jnp.minimum(jnp.minimum(a, b), c) - 0.5) + 1  # first pixel centre inside
    # Corners far outside the image (huge coordinates) would overflow the int32 pixel ids.
    near = jnp.all(jnp.abs(lo_f) < 4 * s, axis=1)[:, None]
    lo = jnp.where(near, lo_f, 0.0).astype(jnp.int32)
    off = jnp.stack(jnp.meshgrid(jnp.arange(w), jnp.arange(w), indexing="ij"), -1).reshape(-1, 2)
    pix = lo[:, None, :] + off[None]  # (T, W*W, 2) integer (col, row)
    p = pix.astype(points.dtype) + 0.5  # pixel centres

    def edge(p0, p1, q):  # twice the signed area of (p0, p1, q)
        return (p1[..., 0] - p0[..., 0]) * (q[..., 1] - p0[..., 1]) - (p1[..., 1] - p0[..., 1]) * (
            q[..., 0] - p0[..., 0]
        )

    area = edge(a, b, c)[:, None]  # (T, 1)
    safe = jnp.where(jnp.abs(area) > 1e-12, area, 1.0)
    wa = edge(b[:, None], c[:, None], p) / safe  # barycentric weight of vertex a
    wb = edge(c[:, None], a[:, None], p) / safe
    wc = 1.0 - wa - wb
    inside = (
        drawable[:, None]
        & near
        & (jnp.abs(area) > 1e-12)
        & (wa >= -1e-6)
        & (wb >= -1e-6)
        & (wc >= -1e-6)
        & (pix[..., 0] >= 0)
        & (pix[..., 0] < s)
        & (pix[..., 1] >= 0)
        & (pix[..., 1] < s)
    )  # (T, W*W)
    dt = depth[tri]  # (T, 3)
    d = wa * dt[:, None, 0] + wb * dt[:, None, 1] + wc * dt[:, None, 2]  # (T, W*W)
    flat = jnp.where(inside, pix[..., 1] * s + pix[..., 0], s * s).reshape(-1)  # dummy bin s*s
    d = jnp.where(inside, d, jnp.inf).reshape(-1)
    zbuf = jax.ops.segment_min(d, flat, num_segments=s * s + 1)[: s * s]
    hit = jnp.isfinite(zbuf)
    image = jnp.where(hit, zbuf - cam.radius, 0.0).reshape(s, s)
    if attributes is None:
        return image, None
    # The winning candidates of each pixel (ties share equally).
    win = (d <= jnp.concatenate([zbuf, jnp.array([-jnp.inf])])[flat] + 1e-7).astype(d.dtype)
    at = attributes[tri]  # (T, 3, C)
    val = (
        wa[..., None] * at[:, None, 0]
        + wb[..., None] * at[:, None, 1]
        + wc[..., None] * at[:, None, 2]
    ).reshape(-1, attributes.shape[-1])
    num = jax.ops.segment_sum(val * win[:, None], flat, num_segments=s * s + 1)[: s * s]
    cnt = jax.ops.segment_sum(win, flat, num_segments=s * s + 1)[: s * s]
    attr = (num / jnp.maximum(cnt, 1.0)[:, None]).reshape(s, s, -1)
    return image, attr


def render_depth(cam: ImageCamera, points: jax.Array, grid: int, spacing: float) -> jax.Array:
    """(size, size) depth image of a g x g cloth (points (g*g, 3)); background 0."""
    image, _ = rasterize(cam, points, grid_triangles(grid), spacing=spacing)
    return image
