"""Losses and validation metrics for 3DFlowNet and 3DPickNet (pure JAX)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ffan_jax.errors import InputError

__all__ = [
    "flow_error_mm",
    "flow_loss",
    "pick_accuracies",
    "pick_labels",
    "pick_loss_at",
    "pick_loss_permutation_min",
    "weighted_bce",
]


def _pick_onehot(pick_vertex: jax.Array, n: int) -> jax.Array:
    """(B, 2) vertex ids (-1 off) -> (B, N) 1 at any active pick vertex."""
    oh = jax.nn.one_hot(jnp.where(pick_vertex >= 0, pick_vertex, n), n + 1)[..., :n]  # (B, 2, N)
    return jnp.max(oh, axis=1)


def flow_loss(pred, flow, pick_vertex, mask, pick_weight: float = 10.0, top_flow: float = 0.0):
    """Weighted L2 (paper III-A): sum_i w_i ||f_i - f^_i||^2 / sum_i w_i, w = pick_weight at the
    ground-truth pick vertices and 1 elsewhere; averaged over the valid samples of the batch.

    A sample with no pick vertex (a procedural fold) has no grasp to weight. With `top_flow` in
    (0, 1], its vertices whose ground-truth flow is at least `top_flow` times the sample's
    largest get pick_weight instead: the far edge of the folded flap, which a grasp moves and
    whose flow sets the place point. 0 leaves such samples unweighted.

    pred, flow (B, N, 3); pick_vertex (B, 2); mask (B,).
    """
    if not 0.0 <= top_flow <= 1.0:
        raise InputError(f"top_flow must be in [0, 1], got {top_flow}")
    picks = _pick_onehot(pick_vertex, pred.shape[1])  # (B, N)
    if top_flow > 0.0:
        mag = jnp.linalg.norm(flow, axis=-1)  # (B, N)
        top = (mag >= top_flow * jnp.max(mag, -1, keepdims=True)) & (mag > 0.0)
        no_pick = jnp.all(pick_vertex < 0, -1, keepdims=True)  # (B, 1)
        picks = jnp.where(no_pick, top.astype(picks.dtype), picks)
    w = 1.0 + (pick_weight - 1.0) * picks
    per = jnp.sum(w * jnp.sum((pred - flow) ** 2, -1), -1) / jnp.sum(w, -1)  # (B,)
    return jnp.sum(per * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def flow_error_mm(pred, flow, mask):
    """Unweighted mean end-point error in mm over the valid samples."""
    per = jnp.mean(jnp.linalg.norm(pred - flow, axis=-1), -1)  # (B,)
    return 1000.0 * jnp.sum(per * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def pick_labels(points, pick_point, sigma: float):
    """Gaussian node labels around a pick point: points (B, N, 3), pick_point (B, 3) -> (B, N)."""
    d2 = jnp.sum((points - pick_point[:, None]) ** 2, -1)
    return jnp.exp(-d2 / (2 * sigma**2))


def weighted_bce(logits, labels, pick_weight: float, node_mask=None):
    """Weighted BCE (paper eq. 1), per sample: mean_i w_i * BCE(p_i, y_i), w = 1 + (pw-1) y;
    with `node_mask` (B, N) float, the mean over its real nodes."""
    w = 1.0 + (pick_weight - 1.0) * labels
    bce = jnp.maximum(logits, 0) - logits * labels + jnp.log1p(jnp.exp(-jnp.abs(logits)))
    if node_mask is None:
        return jnp.mean(w * bce, -1)  # (B,)
    return jnp.sum(w * bce * node_mask, -1) / jnp.maximum(jnp.sum(node_mask, -1), 1.0)


def pick_loss_permutation_min(
    net1_logits,
    net2_logits_a,
    net2_logits_b,
    obs,
    pick_vertex,
    arms,
    mask,
    sigma: float,
    pick_weight: float,
):
    """FFN's permutation-invariant pick loss, the picks given as vertex ids (B, 2) of obs
    (`pick_loss_at`)."""
    b = jnp.arange(obs.shape[0])
    picks = obs[b[:, None], jnp.clip(pick_vertex, 0)]  # (B, 2, 3)
    return pick_loss_at(
        net1_logits, net2_logits_a, net2_logits_b, obs, picks, arms, mask, sigma, pick_weight
    )


def pick_loss_at(
    net1_logits,
    net2_logits_a,
    net2_logits_b,
    points,
    picks,
    arms,
    mask,
    sigma: float,
    pick_weight: float,
    node_mask=None,
):
    """FFN's permutation-invariant pick loss, labels Gaussian around the picks (B, 2, 3).

    Assignment A: net 1 targets arm 0's pick and net 2 (conditioned on arm 0's pick) arm 1's;
    B swaps the arms. The loss is min(A, B) per bimanual sample; single-arm samples train net 1
    on their one pick and leave net 2 out. net2_logits_a / _b are net 2's logits conditioned on
    arm 0's / arm 1's pick. All logits (B, N); points (B, N, 3); arms (B, 2); mask (B,) the real
    samples; node_mask (B, N) float, optional, the real points of padded clouds (the others get
    no label and no loss).
    """
    y0, y1 = pick_labels(points, picks[:, 0], sigma), pick_labels(points, picks[:, 1], sigma)
    if node_mask is not None:
        y0, y1 = y0 * node_mask, y1 * node_mask
    l1_0 = weighted_bce(net1_logits, y0, pick_weight, node_mask)
    l1_1 = weighted_bce(net1_logits, y1, pick_weight, node_mask)
    l2_a = weighted_bce(net2_logits_a, y1, pick_weight, node_mask)
    l2_b = weighted_bce(net2_logits_b, y0, pick_weight, node_mask)
    both = arms[:, 1]
    per = jnp.where(both, jnp.minimum(l1_0 + l2_a, l1_1 + l2_b), l1_0)  # (B,)
    return jnp.sum(per * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def pick_accuracies(truth, arms, mask, pick1, pick2, radius: float):
    """PickNet's validation accuracies: (share of samples whose first pick lies within `radius`
    of a true pick, share of bimanual samples so hit whose second pick lies within `radius` of
    the other arm's true pick). truth (B, 2, D) true picks; arms (B, 2); mask (B,) the real
    samples; pick1, pick2 (B, D), pick2 chosen given pick1."""
    d = jnp.linalg.norm(truth - pick1[:, None], axis=-1)  # (B, 2)
    d = jnp.where(arms, d, jnp.inf)
    hit1 = jnp.min(d, -1) < radius
    b = jnp.arange(truth.shape[0])
    other = jnp.where(d[:, 0] <= d[:, 1], 1, 0)
    d2 = jnp.linalg.norm(truth[b, other] - pick2, axis=-1)
    both = arms[:, 1] & hit1
    acc1 = jnp.sum(hit1 * mask) / jnp.maximum(jnp.sum(mask), 1)
    acc2 = jnp.sum((d2 < radius) * both * mask) / jnp.maximum(jnp.sum(both * mask), 1)
    return acc1, acc2
