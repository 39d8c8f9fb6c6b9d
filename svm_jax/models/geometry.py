"""Geometric primitives as tokens (eq. 3): E_B = MLP_B(B), E_P = MLP_P(P).

Boxes B [K, 4] become K box tokens; relative poses P [K, K, 4] become K*K pair
tokens. Objects are slots, so each box token also gets a learned slot embedding
and pair (i, j) gets slot_i + slot_j (through separate row/column tables), which
lets the fusion attention link a relation to its two objects.

Masks: box token k is valid iff box_mask[k]; pair (i, j) is valid iff both objects
are and i != j (the diagonal is the trivial self-relation). Invalid tokens are
zeroed here and masked in every attention downstream.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from svm_jax.models.layers import MLP, zero_masked


def pair_mask(box_mask: jax.Array) -> jax.Array:
    """box_mask: [B, K] -> [B, K*K] float: 1 where both objects are present and i != j."""
    k = box_mask.shape[-1]
    m = box_mask[:, :, None] * box_mask[:, None, :] * (1.0 - jnp.eye(k, dtype=box_mask.dtype))
    return m.reshape(m.shape[0], k * k)


class GeometryEncoder(nnx.Module):
    """(boxes [B,K,4], poses [B,K,K,4], box_mask [B,K]) -> tokens [B, K + K*K, d], mask."""

    def __init__(self, max_objects: int, hidden: int, d: int, *, rngs: nnx.Rngs):
        self.mlp_b = MLP((4, hidden, d), rngs=rngs)
        self.mlp_p = MLP((4, hidden, d), rngs=rngs)
        init = nnx.initializers.normal(0.02)
        self.slot = nnx.Param(init(rngs.params(), (max_objects, d)))
        self.slot_row = nnx.Param(init(rngs.params(), (max_objects, d)))
        self.slot_col = nnx.Param(init(rngs.params(), (max_objects, d)))

    def __call__(
        self, boxes: jax.Array, poses: jax.Array, box_mask: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """Returns (E_B [B,K,d], mask_B [B,K], E_P [B,K*K,d], mask_P [B,K*K]); masks float 0/1."""
        b, k = box_mask.shape
        box_mask = box_mask.astype(boxes.dtype)
        e_b = self.mlp_b(boxes * 2.0 - 1.0) + self.slot[...]
        rel = self.slot_row[...][:, None] + self.slot_col[...][None, :]
        e_p = (self.mlp_p(poses) + rel).reshape(b, k * k, -1)
        m_p = pair_mask(box_mask)
        return zero_masked(e_b, box_mask), box_mask, zero_masked(e_p, m_p), m_p
