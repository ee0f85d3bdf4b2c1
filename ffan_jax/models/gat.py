"""Graph attention over a jraph GraphsTuple, in the sense of PyG's GATConv.

Per head: a linear projection, LeakyReLU(0.2) attention logits on each directed edge
(a_src . h_sender + a_dst . h_receiver), a softmax over each receiver's incoming edges
(jraph segment ops), and the attention-weighted sum of sender features. Heads are
concatenated, a bias added, and every node has a self-loop. Padded nodes (node_mask 0) send and
receive nothing, and their outputs are 0.

With `rel_features` D > 0 each directed edge also carries the relative feature
e_ij = rel_j - rel_i of per-node features rel (V, D), in this project the positions: it enters
the attention logit (+ a_e . W_e e_ij, as PyG's GATConv with `edge_dim`) and the message
(W h_j + W_e e_ij). Being a difference of node features, both terms are computed per node
(W_e rel) and cost no per-edge work. Without them a layer's output is an attention-weighted
mean of its neighbours' projected features, so two layers of absolute positions see only
smoothed positions; the relative term gives each node its local shape (the crease, which side
is folded over) in the first layer. Self-loops carry e = 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jraph
from flax import nnx

from ffan_jax.errors import InputError


def segment_softmax(logits: jax.Array, segments: jax.Array, num_segments: int) -> jax.Array:
    """Softmax over each segment (jraph.segment_max / segment_sum), with the shifting max held
    constant for differentiation: the softmax does not depend on it, so its gradient is exactly
    zero, and skipping segment_max's backward saves about 12% of a GAT layer's gradient."""
    mx = jax.lax.stop_gradient(jraph.segment_max(logits, segments, num_segments=num_segments))
    e = jnp.exp(logits - mx[segments])
    return e / jraph.segment_sum(e, segments, num_segments=num_segments)[segments]


class GATLayer(nnx.Module):
    """x (V, F_in) on a graph with senders/receivers (E,) -> (V, heads * features)."""

    def __init__(
        self,
        in_features: int,
        features: int,
        heads: int,
        *,
        rngs: nnx.Rngs,
        negative_slope: float = 0.2,
        rel_features: int = 0,
    ):
        self.heads, self.features = heads, features
        self.negative_slope = negative_slope
        self.rel_features = rel_features
        init = nnx.initializers.glorot_uniform()
        self.proj = nnx.Param(init(rngs.params(), (in_features, heads, features)))  # (F, H, C)
        self.att_src = nnx.Param(init(rngs.params(), (heads, features)))  # (H, C)
        self.att_dst = nnx.Param(init(rngs.params(), (heads, features)))  # (H, C)
        self.bias = nnx.Param(jnp.zeros((heads * features,)))
        if rel_features:
            self.edge_proj = nnx.Param(init(rngs.params(), (rel_features, heads, features)))
            self.att_edge = nnx.Param(init(rngs.params(), (heads, features)))

    def __call__(
        self,
        x: jax.Array,
        senders: jax.Array,
        receivers: jax.Array,
        node_mask: jax.Array | None = None,
        rel: jax.Array | None = None,
    ) -> jax.Array:
        """rel (V, D): the per-node features whose differences the edges carry, needed exactly
        when the layer has rel_features."""
        if (rel is None) != (self.rel_features == 0):
            raise InputError(
                f"this layer takes {self.rel_features} relative edge features; got "
                f"{None if rel is None else rel.shape}"
            )
        v = x.shape[0]
        loops = jnp.arange(v, dtype=senders.dtype)
        s = jnp.concatenate([senders, loops])  # (E + V,)
        r = jnp.concatenate([receivers, loops])
        h = jnp.einsum("vf,fhc->vhc", x, self.proj[...])  # (V, H, C)
        a_s = jnp.einsum("vhc,hc->vh", h, self.att_src[...])  # (V, H)
        a_d = jnp.einsum("vhc,hc->vh", h, self.att_dst[...])  # (V, H)
        if rel is not None:
            # W_e (rel_j - rel_i) = pe_j - pe_i: the sender's part joins its message and logit
            # term, and the receiver's part is taken off after the (normalised) sum.
            pe = jnp.einsum("vd,dhc->vhc", rel, self.edge_proj[...])  # (V, H, C)
            ae = jnp.einsum("vhc,hc->vh", pe, self.att_edge[...])  # (V, H)
            h, a_s, a_d = h + pe, a_s + ae, a_d - ae
        pre = a_s[s] + a_d[r]  # (E + V, H)
        logits = jax.nn.leaky_relu(pre, self.negative_slope)  # (E + V, H)
        if node_mask is not None:
            edge_ok = (node_mask[s] * node_mask[r])[:, None] > 0  # (E + V, 1)
            logits = jnp.where(edge_ok, logits, -1e9)
        alpha = segment_softmax(logits, r, num_segments=v)  # (E + V, H)
        if node_mask is not None:
            alpha = jnp.where(edge_ok, alpha, 0.0)
        msg = alpha[:, :, None] * h[s]  # (E + V, H, C)
        out = jraph.segment_sum(msg, r, num_segments=v)  # (V, H, C)
        if rel is not None:  # sum_j alpha_ij (.. - pe_i) = (..) - pe_i: alpha sums to 1
            out = out - jraph.segment_sum(alpha, r, num_segments=v)[:, :, None] * pe
        out = out.reshape(v, self.heads * self.features) + self.bias[...]
        if node_mask is not None:
            out = out * node_mask[:, None]
        return out


class GATEncoder(nnx.Module):
    """A stack of GAT layers with ReLU between (and after) them: (V, F_in) -> (V, width)."""

    def __init__(
        self,
        in_features: int,
        width: int,
        heads: int,
        layers: int,
        *,
        rngs: nnx.Rngs,
        rel_features: int = 0,
    ):
        if width % heads:
            raise InputError(f"width {width} must be divisible by heads {heads}")
        dims = [in_features] + [width] * layers
        self.layers = nnx.List(
            [
                GATLayer(dims[i], width // heads, heads, rngs=rngs, rel_features=rel_features)
                for i in range(layers)
            ]
        )

    def __call__(
        self,
        graph: jraph.GraphsTuple,
        x: jax.Array,
        node_mask: jax.Array | None = None,
        rel: jax.Array | None = None,
    ) -> jax.Array:
        """rel (V, D): every layer's relative edge features' node values (`GATLayer`)."""
        for layer in self.layers:
            x = jax.nn.relu(layer(x, graph.senders, graph.receivers, node_mask, rel))
        return x
