"""Transformer decoder swap-in: causal self-attention over control time.

Matches the Mamba decoder's interface and width/depth: ``__call__(x [B, T, d])``
(parallel, causal mask), ``init_carry(batch)`` and ``step(carry, x_t [B, d])``
(KV cache). Pre-LN blocks, sinusoidal absolute positions added to the input, final LN.

The KV cache has a fixed length S = ``ModelConfig.max_horizon``. It is a ring
buffer: past S steps, step t attends to steps t-S+1 .. t (sliding window), and the
parallel mode uses the same band mask (0 <= t - s < S), so both modes agree at any
length. Positions are per batch row, so rows can be reset independently.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from svm_jax.models.layers import MLP, MultiHeadAttention


class KVCache(NamedTuple):
    """Per-layer keys/values [B, H, S, Dh]; slot_pos [B, S] (step stored, -1 = empty); pos [B]."""

    k: tuple[jax.Array, ...]
    v: tuple[jax.Array, ...]
    slot_pos: jax.Array
    pos: jax.Array


def sinusoidal(pos: jax.Array, d: int) -> jax.Array:
    """pos: int [...] -> [..., d] sin/cos position encodings (Vaswani et al.)."""
    half = d // 2
    freq = jnp.exp(-jnp.log(10000.0) * jnp.arange(half) / half)
    ang = pos[..., None].astype(jnp.float32) * freq
    return jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], axis=-1)


def band_causal_mask(t: int, window: int) -> jax.Array:
    """bool [t, t]: query i may see key j iff 0 <= i - j < window."""
    diff = jnp.arange(t)[:, None] - jnp.arange(t)[None, :]
    return (diff >= 0) & (diff < window)


class DecoderBlock(nnx.Module):
    """x + CausalAttn(LN x); x + MLP(LN x)."""

    def __init__(self, d: int, num_heads: int, mlp_ratio: int, *, rngs: nnx.Rngs):
        self.ln1 = nnx.LayerNorm(d, rngs=rngs)
        self.attn = MultiHeadAttention(d, d, d, num_heads, rngs=rngs)
        self.ln2 = nnx.LayerNorm(d, rngs=rngs)
        self.mlp = MLP((d, mlp_ratio * d, d), rngs=rngs)

    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        """x: [B, T, d]; mask: bool [1, T, T]."""
        h = self.ln1(x)
        x = x + self.attn(h, h, mask)
        return x + self.mlp(self.ln2(x))

    def step(
        self, k: jax.Array, v: jax.Array, slot: jax.Array, valid: jax.Array, x: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        """x: [B, 1, d]; k, v: [B, H, S, Dh]; slot: int [B] to write; valid: bool [B, S]."""
        h = self.ln1(x)
        k_new, v_new = self.attn.project_kv(h)
        rows = jnp.arange(x.shape[0])
        k = k.at[rows, :, slot].set(k_new[:, :, 0])
        v = v.at[rows, :, slot].set(v_new[:, :, 0])
        x = x + self.attn.attend(h, k, v, valid[:, None, :])
        return k, v, x + self.mlp(self.ln2(x))


class TransformerDecoder(nnx.Module):
    """Causal transformer over time: [B, T, d] -> [B, T, d]."""

    def __init__(
        self,
        d_model: int,
        num_layers: int,
        num_heads: int,
        mlp_ratio: int,
        max_len: int,
        *,
        rngs: nnx.Rngs,
    ):
        self.d_model, self.num_heads, self.max_len = d_model, num_heads, max_len
        self.blocks = nnx.List(
            [DecoderBlock(d_model, num_heads, mlp_ratio, rngs=rngs) for _ in range(num_layers)]
        )
        self.ln_f = nnx.LayerNorm(d_model, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """Parallel mode (full attention, band-causal). x: [B, T, d] -> [B, T, d]."""
        t = x.shape[1]
        x = x + sinusoidal(jnp.arange(t), self.d_model)
        mask = band_causal_mask(t, self.max_len)[None]
        for block in self.blocks:
            x = block(x, mask)
        return self.ln_f(x)

    def init_carry(self, batch: int) -> KVCache:
        """Empty cache: k, v [batch, H, S, Dh] per layer, slot_pos = -1, pos = 0."""
        shape = (batch, self.num_heads, self.max_len, self.d_model // self.num_heads)
        return KVCache(
            tuple(jnp.zeros(shape) for _ in self.blocks),
            tuple(jnp.zeros(shape) for _ in self.blocks),
            jnp.full((batch, self.max_len), -1, jnp.int32),
            jnp.zeros((batch,), jnp.int32),
        )

    def step(self, carry: KVCache, x: jax.Array) -> tuple[KVCache, jax.Array]:
        """KV-cached step. x: [B, d] -> (carry, y [B, d]). Writes one slot (in place when the
        carry is donated); attention reads all S slots, so a step costs O(S)."""
        slot = carry.pos % self.max_len
        slot_pos = carry.slot_pos.at[jnp.arange(x.shape[0]), slot].set(carry.pos)
        valid = slot_pos >= 0
        h = (x + sinusoidal(carry.pos, self.d_model))[:, None]
        ks, vs = [], []
        for block, k, v in zip(self.blocks, carry.k, carry.v, strict=True):
            k, v, h = block.step(k, v, slot, valid, h)
            ks.append(k)
            vs.append(v)
        return KVCache(tuple(ks), tuple(vs), slot_pos, carry.pos + 1), self.ln_f(h[:, 0])
