"""Shared building blocks: masked multi-head attention, MLPs, pre-LN transformer blocks.

Attention masks are boolean with True = may attend. A masked key gets exactly zero
weight (its logit is pushed to -1e30, so exp underflows to 0, and the weight is
zeroed again afterwards); a query whose keys are all masked gets a zero context,
never NaN. Callers that want a modality removed also zero its tokens, so nothing
of it reaches the output.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

NEG_INF = -1e30


def masked_softmax(logits: jax.Array, mask: jax.Array | None) -> jax.Array:
    """Softmax over the last axis with exact zeros where mask is False.

    logits: [..., Tk]; mask: bool, broadcastable to logits. Rows with no valid key
    return all-zero weights.
    """
    if mask is None:
        return jax.nn.softmax(logits, axis=-1)
    logits = jnp.where(mask, logits, NEG_INF)
    return jnp.where(mask, jax.nn.softmax(logits, axis=-1), 0.0)


def zero_masked(x: jax.Array, mask: jax.Array) -> jax.Array:
    """x: [B, N, D]; mask: [B, N] (bool or 0/1). Masked tokens become exactly 0."""
    return jnp.where(mask[..., None] > 0, x, 0.0)


class MultiHeadAttention(nnx.Module):
    """Multi-head dot-product attention with separate q/k/v/out projections."""

    def __init__(self, d_q: int, d_kv: int, d_model: int, num_heads: int, *, rngs: nnx.Rngs):
        if d_model % num_heads:
            raise ValueError(f"d_model={d_model} is not divisible by num_heads={num_heads}")
        self.num_heads = num_heads
        self.head_dim = d_model // num_heads
        self.q = nnx.Linear(d_q, d_model, rngs=rngs)
        self.k = nnx.Linear(d_kv, d_model, rngs=rngs)
        self.v = nnx.Linear(d_kv, d_model, rngs=rngs)
        self.out = nnx.Linear(d_model, d_q, rngs=rngs)

    def split_heads(self, x: jax.Array) -> jax.Array:
        """x: [B, T, H*Dh] -> [B, T, H, Dh]."""
        return x.reshape(*x.shape[:-1], self.num_heads, self.head_dim)

    def project_kv(self, x_kv: jax.Array) -> tuple[jax.Array, jax.Array]:
        """x_kv: [B, Tk, d_kv] -> keys, values [B, H, Tk, Dh] (what a KV cache stores).

        Heads-first keeps each head's keys contiguous; reading a cache of this layout
        is ~10x faster on XLA:CPU than [B, Tk, H, Dh] (no transpose per step)."""
        heads_first = lambda x: jnp.swapaxes(self.split_heads(x), 1, 2)
        return heads_first(self.k(x_kv)), heads_first(self.v(x_kv))

    def attend(
        self,
        x_q: jax.Array,
        k: jax.Array,
        v: jax.Array,
        mask: jax.Array | None,
        logit_bias: jax.Array | None = None,
    ) -> jax.Array:
        """x_q: [B, Tq, d_q]; k, v: [B, H, Tk, Dh]; mask: bool [B, Tq, Tk] (broadcastable);
        logit_bias: [B, Tk] added to every head's logits. Returns [B, Tq, d_q]."""
        q = self.split_heads(self.q(x_q))
        logits = jnp.einsum("bqhd,bhkd->bhqk", q, k) / jnp.sqrt(self.head_dim).astype(q.dtype)
        if logit_bias is not None:
            logits = logits + logit_bias[:, None, None, :]
        m = None if mask is None else mask[:, None]
        w = masked_softmax(logits, m)
        ctx = jnp.einsum("bhqk,bhkd->bqhd", w, v)
        return self.out(ctx.reshape(*ctx.shape[:2], -1))

    def __call__(
        self,
        x_q: jax.Array,
        x_kv: jax.Array,
        mask: jax.Array | None = None,
        logit_bias: jax.Array | None = None,
    ) -> jax.Array:
        """x_q: [B, Tq, d_q]; x_kv: [B, Tk, d_kv]; mask: bool [B, Tq, Tk]. -> [B, Tq, d_q]."""
        k, v = self.project_kv(x_kv)
        return self.attend(x_q, k, v, mask, logit_bias)


class MLP(nnx.Module):
    """Linear -> GELU -> ... -> Linear. dims = (in, hidden..., out)."""

    def __init__(self, dims: tuple[int, ...], *, rngs: nnx.Rngs):
        self.layers = nnx.List(
            [nnx.Linear(a, b, rngs=rngs) for a, b in zip(dims[:-1], dims[1:], strict=True)]
        )

    def __call__(self, x: jax.Array) -> jax.Array:
        """x: [..., dims[0]] -> [..., dims[-1]]."""
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = jax.nn.gelu(x)
        return x


class SelfAttentionBlock(nnx.Module):
    """Pre-LN transformer encoder block: x + Attn(LN x); x + MLP(LN x)."""

    def __init__(self, d: int, num_heads: int, mlp_ratio: int, *, rngs: nnx.Rngs):
        self.ln1 = nnx.LayerNorm(d, rngs=rngs)
        self.attn = MultiHeadAttention(d, d, d, num_heads, rngs=rngs)
        self.ln2 = nnx.LayerNorm(d, rngs=rngs)
        self.mlp = MLP((d, mlp_ratio * d, d), rngs=rngs)

    def __call__(self, x: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        """x: [B, N, d]; mask: bool [B, N, N] or None. -> [B, N, d]."""
        h = self.ln1(x)
        x = x + self.attn(h, h, mask)
        return x + self.mlp(self.ln2(x))
