"""3DFlowNet (paper section III-A): per-point flow from the observation to the goal.

Encoder H (two GAT layers, shared by both clouds) -> c'_o, c'_g (B, N, F); transformer T
-> c' (B, N, F); c'' = c'_o + c'; head M (two dense layers) -> flow (B, N, 3).

With `edge_features=True` every GAT layer also takes the relative position of each mesh edge's
ends (p_sender - p_receiver, in cm) in its attention and messages (`gat.GATLayer`).

A goal with its own graph (`goal_graph`, e.g. a camera cloud's neighbour graph of N_g points,
`ffan_jax.models.graphs`) is encoded apart from the observation's, so the two clouds may have
different sizes and orders; the cross-attention then ranges over the goal's real points
(`goal_mask`), so the flow does not depend on the goal's point order.

With `cross_blocks` > 0, c'' goes through that many more rounds of matching before M
(`attention.CrossBlock`: cross-attention to the goal and a feed-forward layer, residual, each
starting at zero so that a trained FlowNet given them starts as it was).

With `refine_neighbours` > 0 the flow then gets a local correction (`refine.LocalRefine`): from
the goal points nearest each point's predicted destination, as many as that.

T is chosen by `transformer`:
- "cross": one cross-attention from observation to goal nodes (the architecture of the
  PyTorch peer that `ffan bench train` measures against);
- "dcp": DCP's Transformer, self-attention on each cloud, then the cross-attention, with
  feed-forward layers (`attention.DCPTransformer`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jraph
from flax import nnx

from ffan_jax.errors import InputError
from ffan_jax.models.attention import CrossAttention, CrossBlock, DCPTransformer
from ffan_jax.models.gat import GATEncoder
from ffan_jax.models.refine import LocalRefine

# Cloth coordinates and flows are a few centimetres: the network works in decimetres, so its
# inputs and outputs are O(1).
POSITION_SCALE = 10.0
# Mesh edges are about a centimetre: relative positions in cm are O(1).
EDGE_SCALE = 100.0
TRANSFORMERS = {"cross": CrossAttention, "dcp": DCPTransformer}


class FlowNet3D(nnx.Module):
    def __init__(
        self,
        *,
        width: int = 64,
        heads: int = 4,
        in_features: int = 3,
        query_block: int = 0,
        transformer: str = "cross",
        edge_features: bool = False,
        refine_neighbours: int = 0,
        cross_blocks: int = 0,
        rngs: nnx.Rngs,
    ):
        if transformer not in TRANSFORMERS:
            raise InputError(
                f"unknown transformer {transformer!r}; choose from {list(TRANSFORMERS)}"
            )
        if not isinstance(edge_features, bool):
            raise InputError(f"edge_features must be true or false, got {edge_features!r}")
        self.in_features = in_features
        self.edge_features = edge_features
        self.encoder = GATEncoder(
            in_features, width, heads, layers=2, rngs=rngs, rel_features=3 * self.edge_features
        )
        self.transformer = TRANSFORMERS[transformer](
            width, heads, rngs=rngs, query_block=query_block
        )
        if not isinstance(cross_blocks, int) or isinstance(cross_blocks, bool) or cross_blocks < 0:
            raise InputError(f"cross_blocks must be an integer >= 0, got {cross_blocks!r}")
        self.blocks = nnx.List(
            [
                CrossBlock(width, heads, rngs=rngs, query_block=query_block)
                for _ in range(cross_blocks)
            ]
        )
        self.head1 = nnx.Linear(width, width, rngs=rngs)
        self.head2 = nnx.Linear(width, 3, rngs=rngs)
        self.refine = (
            LocalRefine(width, refine_neighbours, rngs=rngs) if refine_neighbours else None
        )

    def _head(self, c, c_g, obs, goal, goal_mask):
        """The flow (m) from the attended features c (B, N, F): the `cross_blocks` rounds of
        matching, the head M, then the local correction at its destinations when the model has
        one."""
        for block in self.blocks:
            c = block(c, c_g, goal_mask)
        out = self.head2(jax.nn.relu(self.head1(c)))  # (B, N, 3), decimetres
        if self.refine is not None:
            g = POSITION_SCALE * goal[..., :3]
            out = out + self.refine(c, POSITION_SCALE * obs[..., :3] + out, g, c_g, goal_mask)
        return out / POSITION_SCALE

    def _encode(self, graph: jraph.GraphsTuple, x: jax.Array, mask: jax.Array | None):
        """One cloud (B, N, F_in) on its B graphs (flattened, B * N nodes) -> (B, N, F)."""
        b, n, f = x.shape
        flat = POSITION_SCALE * x.reshape(b * n, f)
        m = None if mask is None else mask.reshape(b * n)
        rel = flat[:, :3] * (EDGE_SCALE / POSITION_SCALE) if self.edge_features else None
        return self.encoder(graph, flat, m, rel).reshape(b, n, -1)

    def __call__(
        self,
        graph: jraph.GraphsTuple,
        obs: jax.Array,
        goal: jax.Array,
        node_mask: jax.Array | None = None,
        goal_graph: jraph.GraphsTuple | None = None,
        goal_mask: jax.Array | None = None,
    ) -> jax.Array:
        """graph: B graphs of N nodes (one mesh, shared by both clouds); obs, goal: (B, N, F_in).

        node_mask (B, N), optional: 0 for padded nodes. Returns flow (B, N, 3).

        With `goal_graph` (B graphs of N_g nodes) the goal (B, N_g, F_in) is a cloud of its own:
        `graph` and `node_mask` are then the observation's (N_o nodes), `goal_mask` (B, N_g) the
        goal's real points, and the flow is (B, N_o, 3).
        """
        if goal_graph is not None:
            if not isinstance(self.transformer, CrossAttention):
                raise InputError("a goal with its own graph needs transformer='cross'")
            c_o = self._encode(graph, obs, node_mask)
            c_g = self._encode(goal_graph, goal, goal_mask)
            c = c_o + self.transformer(c_o, c_g, goal_mask)
            flow = self._head(c, c_g, obs, goal, goal_mask)
            return flow if node_mask is None else flow * node_mask[..., None]
        b, n, f = obs.shape
        # Both clouds go through the shared encoder in one pass: 2B graphs of N nodes.
        v = b * n
        senders = jnp.concatenate([graph.senders, graph.senders + v])
        receivers = jnp.concatenate([graph.receivers, graph.receivers + v])
        both = POSITION_SCALE * jnp.concatenate([obs.reshape(v, f), goal.reshape(v, f)])
        mask = None if node_mask is None else jnp.tile(node_mask.reshape(v), 2)
        two = graph._replace(senders=senders, receivers=receivers)
        # Relative-position edge features: each edge's p_sender - p_receiver, in cm.
        rel = both[:, :3] * (EDGE_SCALE / POSITION_SCALE) if self.edge_features else None
        feats = self.encoder(two, both, mask, rel)  # (2V, F)
        c_o = feats[:v].reshape(b, n, -1)  # (B, N, F)
        c_g = feats[v:].reshape(b, n, -1)
        c = c_o + self.transformer(c_o, c_g, node_mask)  # (B, N, F)
        flow = self._head(c, c_g, obs, goal, node_mask)  # (B, N, 3) in m
        if node_mask is not None:
            flow = flow * node_mask[..., None]
        return flow
