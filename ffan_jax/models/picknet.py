"""3DPickNet1/2 (paper section III-D): a per-node pick probability.

Three GAT layers, a two-layer MLP and a sigmoid. PickNet1's node features are [x, y, z, f]
(6-D); PickNet2 adds a Gaussian channel centred on the first pick (7-D).

Two options, both off by default (the paper's PickNet):
- `edge_features`: every GAT layer also takes its mesh edges' relative positions, as in
  FlowNet3D (`gat.GATLayer`);
- `global_context`: the head also sees the cloud's feature maximum over its nodes, so each
  node's logit can depend on the whole cloth (which corner moved most), not only on its
  three-hop neighbourhood.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jraph
from flax import nnx

from ffan_jax.errors import InputError
from ffan_jax.models.gat import GATEncoder

# Mesh edges are about a centimetre: relative positions in cm are O(1) (as FlowNet3D's).
EDGE_SCALE = 100.0


class PickNet3D(nnx.Module):
    def __init__(
        self,
        *,
        in_features: int,
        width: int = 64,
        heads: int = 4,
        edge_features: bool = False,
        global_context: bool = False,
        rngs: nnx.Rngs,
    ):
        for name, value in (("edge_features", edge_features), ("global_context", global_context)):
            if not isinstance(value, bool):
                raise InputError(f"{name} must be true or false, got {value!r}")
        self.in_features = in_features
        self.edge_features = edge_features
        self.global_context = global_context
        self.encoder = GATEncoder(
            in_features, width, heads, layers=3, rngs=rngs, rel_features=3 * edge_features
        )
        self.head1 = nnx.Linear(width * (1 + global_context), width, rngs=rngs)
        self.head2 = nnx.Linear(width, 1, rngs=rngs)

    def logits(
        self, graph: jraph.GraphsTuple, features: jax.Array, node_mask: jax.Array | None = None
    ) -> jax.Array:
        """features (B, N, F_in) -> pick logits (B, N); padded nodes get -1e9."""
        b, n, f = features.shape
        mask = None if node_mask is None else node_mask.reshape(b * n)
        x = features.reshape(b * n, f)
        # Features 0:3 are the positions (in dm): the edges carry their differences in cm.
        rel = x[:, :3] * (EDGE_SCALE / POSITION_SCALE) if self.edge_features else None
        h = self.encoder(graph, x, mask, rel).reshape(b, n, -1)  # (B, N, F)
        if self.global_context:
            # Encoder outputs are ReLUs (>= 0), so a padded node set to 0 never wins the max.
            hm = h if node_mask is None else h * node_mask[..., None]
            g = jnp.max(hm, axis=1, keepdims=True)  # (B, 1, F)
            h = jnp.concatenate([h, jnp.broadcast_to(g, h.shape)], axis=-1)
        out = self.head2(jax.nn.relu(self.head1(h)))[..., 0]  # (B, N)
        if node_mask is not None:
            out = jnp.where(node_mask > 0, out, -1e9)
        return out

    def __call__(self, graph, features, node_mask=None) -> jax.Array:
        """Per-node pick probability (B, N)."""
        return jax.nn.sigmoid(self.logits(graph, features, node_mask))


def gaussian_channel(points: jax.Array, centre: jax.Array, sigma: float) -> jax.Array:
    """points (B, N, 3), centre (B, 3) -> (B, N, 1) exp(-|x - c|^2 / 2 sigma^2)."""
    d2 = jnp.sum((points - centre[:, None]) ** 2, axis=-1, keepdims=True)
    return jnp.exp(-d2 / (2 * sigma**2))


# Positions and flows in decimetres, as in FlowNet3D, so node features are O(1).
POSITION_SCALE = 10.0


def picknet1_features(obs: jax.Array, flow: jax.Array) -> jax.Array:
    return POSITION_SCALE * jnp.concatenate([obs, flow], axis=-1)  # (B, N, 6)


def picknet2_features(obs: jax.Array, flow: jax.Array, pick1: jax.Array, sigma: float) -> jax.Array:
    g = gaussian_channel(obs, pick1, sigma)  # (B, N, 1)
    return jnp.concatenate([POSITION_SCALE * obs, POSITION_SCALE * flow, g], axis=-1)  # (B, N, 7)
