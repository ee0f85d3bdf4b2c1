"""The FabricFlowNet (FFN) baseline's networks (Flax NNX, NHWC images).

FFN (Weng et al., CoRL 2021) works on top-down depth images:

- `FFNFlowNet`: FlowNetS-style encoder-decoder on (observation depth, goal depth) -> per-pixel
  2D flow in pixels, (B, S, S, 2) with channel 0 along image columns (u) and 1 along rows (v).
  Encoder filters [8, 16, 32, 64, 128], each level a stride-2 3x3 conv then a 3x3 conv;
  the decoder upsamples with 4x4 transposed convs and concatenates the encoder level of the
  same size (FlowNetS's refinement), ending at full resolution. S must divide by 32.
- `FFNPickNet`: a small conv net from the flow (net 1), or the flow plus a Gaussian at pick 1
  (net 2), to pick logits on a (S/4, S/4) grid of cells (FFN: 20 x 20 on 200 px).

Each depth image enters as two channels, the cloth mask and the height above the table in cm:
raw depth is ~0.64 m on the cloth and 0 elsewhere, so layer heights of a few mm would be a
0.5% signal. This is a rescaling of FFN's input, not extra information.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from ffan_jax.errors import InputError
from ffan_jax.models import register_model

__all__ = [
    "CELL",
    "FFNFlowNet",
    "FFNPickNet",
    "cell_centres",
    "depth_channels",
    "flow_channels",
    "gaussian_image",
]

FILTERS = (8, 16, 32, 64, 128)


def depth_channels(depth: jax.Array, camera_height: float) -> jax.Array:
    """Depth (..., S, S), background 0 -> (..., S, S, 2) [mask, height above table (cm)]."""
    mask = (depth > 0).astype(depth.dtype)
    height = 100.0 * jnp.where(depth > 0, camera_height - depth, 0.0)
    return jnp.stack([mask, height], axis=-1)


def flow_channels(flow_px: jax.Array, size: int) -> jax.Array:
    """Pixel flow (..., S, S, 2) -> the O(1) scale the networks see (tenths of the image)."""
    return flow_px * (10.0 / size)


def _lrelu(x):
    return jax.nn.leaky_relu(x, 0.1)


class FFNFlowNet(nnx.Module):
    def __init__(self, *, rngs: nnx.Rngs, filters: tuple[int, ...] = FILTERS, in_channels: int = 4):
        self.filters = tuple(filters)
        down, conv, c_in = [], [], in_channels
        for f in self.filters:
            down.append(nnx.Conv(c_in, f, (3, 3), strides=2, padding="SAME", rngs=rngs))
            conv.append(nnx.Conv(f, f, (3, 3), padding="SAME", rngs=rngs))
            c_in = f
        self.enc_down, self.enc_conv = nnx.List(down), nnx.List(conv)
        up, merge = [], []
        skips = [in_channels, *self.filters[:-1]]  # the level each upsampling lands on
        for f_skip in reversed(skips):
            w = max(f_skip, 8)
            up.append(nnx.ConvTranspose(c_in, w, (4, 4), strides=(2, 2), padding="SAME", rngs=rngs))
            merge.append(nnx.Conv(w + f_skip, w, (3, 3), padding="SAME", rngs=rngs))
            c_in = w
        self.dec_up, self.dec_merge = nnx.List(up), nnx.List(merge)
        self.out = nnx.Conv(c_in, 2, (3, 3), padding="SAME", rngs=rngs)

    def __call__(self, obs_depth: jax.Array, goal_depth: jax.Array, camera_height: float):
        """obs_depth, goal_depth (B, S, S) metres (background 0) -> flow (B, S, S, 2) pixels."""
        s = obs_depth.shape[1]
        if s % 32 or obs_depth.shape[1:] != (s, s) or goal_depth.shape != obs_depth.shape:
            raise InputError(
                f"FFN FlowNet needs square (B, S, S) depth pairs with S divisible by 32, got "
                f"{obs_depth.shape} and {goal_depth.shape}"
            )
        x = jnp.concatenate(
            [depth_channels(obs_depth, camera_height), depth_channels(goal_depth, camera_height)],
            axis=-1,
        )  # (B, S, S, 4)
        feats = [x]
        for c1, c2 in zip(self.enc_down, self.enc_conv, strict=True):
            x = _lrelu(c2(_lrelu(c1(x))))
            feats.append(x)  # S/2, S/4, ..., S/32
        for up, conv, skip in zip(self.dec_up, self.dec_merge, reversed(feats[:-1]), strict=True):
            x = _lrelu(up(x))
            x = _lrelu(conv(jnp.concatenate([x, skip], axis=-1)))
        return self.out(x) * (s / 10.0)  # networks work in tenths of the image


class FFNPickNet(nnx.Module):
    def __init__(self, *, in_channels: int, width: int = 32, rngs: nnx.Rngs):
        self.in_channels = in_channels
        self.convs = nnx.List(
            [
                nnx.Conv(in_channels, width, (3, 3), padding="SAME", rngs=rngs),
                nnx.Conv(width, width, (3, 3), strides=2, padding="SAME", rngs=rngs),
                nnx.Conv(width, 2 * width, (3, 3), padding="SAME", rngs=rngs),
                nnx.Conv(2 * width, 2 * width, (3, 3), strides=2, padding="SAME", rngs=rngs),
                nnx.Conv(2 * width, 2 * width, (3, 3), padding="SAME", rngs=rngs),
            ]
        )
        self.head = nnx.Conv(2 * width, 1, (1, 1), rngs=rngs)

    def logits(self, x: jax.Array) -> jax.Array:
        """x (B, S, S, C_in) -> pick logits (B, S/4 * S/4), cells in row-major order."""
        if x.shape[-1] != self.in_channels:
            raise InputError(f"expected {self.in_channels} input channels, got {x.shape[-1]}")
        for c in self.convs:
            x = jax.nn.relu(c(x))
        out = self.head(x)[..., 0]  # (B, S/4, S/4)
        return out.reshape(out.shape[0], -1)

    def __call__(self, x):
        return jax.nn.sigmoid(self.logits(x))


CELL = 4  # pixels per pick cell side (S/4 cells per side)


def cell_centres(size: int) -> jax.Array:
    """((S/4)^2, 3) pick-cell centres in pixels (u, v, 0), row-major like the logits."""
    c = CELL * jnp.arange(size // CELL) + CELL / 2
    v, u = jnp.meshgrid(c, c, indexing="ij")
    return jnp.stack([u.ravel(), v.ravel(), jnp.zeros(u.size)], -1)


def gaussian_image(size: int, uv, sigma_px: float):
    """(B, 2) pixel coords -> (B, S, S, 1) Gaussian at each, sigma in pixels."""
    c = jnp.arange(size) + 0.5
    d2 = (c[None, None, :] - uv[:, 0, None, None]) ** 2 + (
        c[None, :, None] - uv[:, 1, None, None]
    ) ** 2
    return jnp.exp(-d2 / (2 * sigma_px**2))[..., None]


def _checked(name: str, cfg: dict) -> int:
    unknown = set(cfg) - {"image_size", "width"}
    if unknown:
        raise InputError(f"unknown model config fields {sorted(unknown)} for {name!r}")
    size = int(cfg.get("image_size", 64))
    if size % 32:
        raise InputError(f"{name}: image_size must be a multiple of 32, got {size}")
    return size


def _flownet(cfg: dict, rngs: nnx.Rngs) -> FFNFlowNet:
    _checked("ffn_flownet", cfg)
    return FFNFlowNet(rngs=rngs)


def _picknet(name: str, in_channels: int):
    def build(cfg: dict, rngs: nnx.Rngs) -> FFNPickNet:
        _checked(name, cfg)
        return FFNPickNet(in_channels=in_channels, width=int(cfg.get("width", 32)), rngs=rngs)

    return build


register_model("ffn_flownet", _flownet)
register_model("ffn_picknet1", _picknet("ffn_picknet1", 2))
register_model("ffn_picknet2", _picknet("ffn_picknet2", 3))
