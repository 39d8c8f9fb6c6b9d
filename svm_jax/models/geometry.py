"""Geometric primitives as tokens (eq. 3): E_B = MLP_B(B) + MLP_H(P_hand), E_P = MLP_P(P).

Boxes B [K, 4] become K box tokens, each with its object's pose relative to the hand
P_hand [K, 4] (the pairwise pose with the hand as the first body, ``hand_features``);
relative poses P [K, K, 4] become K*K pair tokens. Objects are slots, so each box
token also gets a learned slot embedding and pair (i, j) gets slot_i + slot_j
(through separate row/column tables), which lets the fusion attention link a relation
to its two objects.

Masks: box token k is valid iff box_mask[k]; pair (i, j) is valid iff both objects
are and i != j (the diagonal is the trivial self-relation). Invalid tokens are
zeroed here and masked in every attention downstream.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from svm_jax.models.layers import MLP, zero_masked

HAND_SCALE = 0.25
"""Metres: the hand-relative offsets' linear scale (the workspace is about +-0.3 m)."""
HAND_NEAR = 0.02
"""Metres: the scale of their near-field part, tanh(offset / HAND_NEAR), which resolves
the last centimetres the expert's grasp and push decisions are made at (a state MLP
went from 3-6 % to 22-50 % of new layouts with it; BUILD_NOTES, Policy)."""


HAND_FEATURES = 8
"""Width of ``hand_features``."""


def hand_features(hand_poses: jax.Array) -> jax.Array:
    """[..., K, 4] (dx, dy, dz, dyaw) -> [..., K, 8]: offset / HAND_SCALE,
    tanh(offset / HAND_NEAR), sin and cos of the yaw; a fixed encoding, as boxes'
    (the normaliser's per-feature statistics would squeeze the near field)."""
    off, yaw = hand_poses[..., :3], hand_poses[..., 3:]
    return jnp.concatenate(
        [off / HAND_SCALE, jnp.tanh(off / HAND_NEAR), jnp.sin(yaw), jnp.cos(yaw)], -1
    )


def pair_mask(box_mask: jax.Array) -> jax.Array:
    """box_mask: [B, K] -> [B, K*K] float: 1 where both objects are present and i != j."""
    k = box_mask.shape[-1]
    m = box_mask[:, :, None] * box_mask[:, None, :] * (1.0 - jnp.eye(k, dtype=box_mask.dtype))
    return m.reshape(m.shape[0], k * k)


def roi_align(fmap: jax.Array, boxes: jax.Array, samples: int = 2) -> jax.Array:
    """RoIAlign: the mean of ``samples`` x ``samples`` bilinear samples of a feature map
    inside each box (a detector's crop, pooled).

    fmap: [B, h, w, C] (row 0 at the image's top); boxes: [B, K, 4] normalised
    (x_min, y_min, x_max, y_max), x to the right, y down. Sample points sit at the
    centres of a samples x samples lattice over the box; pixel i's centre is at
    (i + 0.5) / w, and points beyond the outer centres take the edge value.
    Returns [B, K, C].
    """
    b, h, w, _ = fmap.shape
    t = (jnp.arange(samples, dtype=boxes.dtype) + 0.5) / samples
    lerp = lambda lo, hi: lo[..., None] + t * (hi - lo)[..., None]  # [B, K, S]
    px = jnp.clip(lerp(boxes[..., 0], boxes[..., 2]) * w - 0.5, 0.0, w - 1.0)
    py = jnp.clip(lerp(boxes[..., 1], boxes[..., 3]) * h - 0.5, 0.0, h - 1.0)
    x0, y0 = jnp.floor(px), jnp.floor(py)
    fx, fy = (px - x0)[..., None, :, None], (py - y0)[..., :, None, None]  # [B, K, S, S, 1]
    x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
    x1, y1 = jnp.minimum(x0 + 1, w - 1), jnp.minimum(y0 + 1, h - 1)
    bi = jnp.arange(b)[:, None, None, None]
    at = lambda y, x: fmap[bi, y[..., :, None], x[..., None, :]]  # [B, K, S(y), S(x), C]
    top = at(y0, x0) * (1 - fx) + at(y0, x1) * fx
    bottom = at(y1, x0) * (1 - fx) + at(y1, x1) * fx
    return jnp.mean(top * (1 - fy) + bottom * fy, axis=(2, 3))


def pooled_pairs(e_p: jax.Array, m_p: jax.Array, k: int) -> jax.Array:
    """Each object's relations: the masked mean over j of pair tokens (i, j).
    e_p: [B, K*K, d]; m_p: [B, K*K] -> [B, K, d] (zeros for an object with none)."""
    b, _, d = e_p.shape
    e, m = e_p.reshape(b, k, k, d), m_p.reshape(b, k, k, 1).astype(e_p.dtype)
    return jnp.sum(e * m, axis=2) / jnp.maximum(jnp.sum(m, axis=2), 1.0)


class GeometryEncoder(nnx.Module):
    """(boxes [B,K,4], poses [B,K,K,4], box_mask [B,K], hand_poses [B,K,4]) -> box and
    pair tokens, masks."""

    def __init__(self, max_objects: int, hidden: int, d: int, *, rngs: nnx.Rngs):
        self.mlp_b = MLP((4, hidden, d), rngs=rngs)
        self.mlp_h = MLP((HAND_FEATURES, hidden, d), rngs=rngs)
        self.mlp_p = MLP((4, hidden, d), rngs=rngs)
        init = nnx.initializers.normal(0.02)
        self.slot = nnx.Param(init(rngs.params(), (max_objects, d)))
        self.slot_row = nnx.Param(init(rngs.params(), (max_objects, d)))
        self.slot_col = nnx.Param(init(rngs.params(), (max_objects, d)))

    def __call__(
        self, boxes: jax.Array, poses: jax.Array, box_mask: jax.Array, hand_poses: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """Returns (E_B [B,K,d], mask_B [B,K], E_P [B,K*K,d], mask_P [B,K*K]); masks float 0/1."""
        b, k = box_mask.shape
        box_mask = box_mask.astype(boxes.dtype)
        e_b = self.mlp_b(boxes * 2.0 - 1.0) + self.mlp_h(hand_features(hand_poses)) + self.slot[...]
        rel = self.slot_row[...][:, None] + self.slot_col[...][None, :]
        e_p = (self.mlp_p(poses) + rel).reshape(b, k * k, -1)
        m_p = pair_mask(box_mask)
        return zero_masked(e_b, box_mask), box_mask, zero_masked(e_p, m_p), m_p
