"""Pieces shared by the text encoders: activations, attention, dtypes, initializers."""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import nnx


def quick_gelu(x: jax.Array) -> jax.Array:
    """CLIP's sigmoid approximation of GELU: x * sigmoid(1.702 x)."""
    return x * jax.nn.sigmoid(1.702 * x)


ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "relu": jax.nn.relu,
    "gelu": functools.partial(jax.nn.gelu, approximate=False),
    "gelu_new": functools.partial(jax.nn.gelu, approximate=True),
    "gelu_pytorch_tanh": functools.partial(jax.nn.gelu, approximate=True),
    "gelu_fast": functools.partial(jax.nn.gelu, approximate=True),
    "quick_gelu": quick_gelu,
    "silu": jax.nn.silu,
    "swish": jax.nn.silu,
}
"""Hugging Face ``ACT2FN`` names this package understands."""


def activation(name: str) -> Callable[[jax.Array], jax.Array]:
    """The activation called ``name`` in Hugging Face configs; ValueError names unknown ones."""
    if name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; known: {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name]


def normal(std: float) -> nnx.Initializer:
    """N(0, std^2) initializer (Hugging Face's ``_init_weights`` style)."""
    return nnx.initializers.normal(stddev=std)


def attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    mask: jax.Array | None,
    bias: jax.Array | None = None,
    scale: float = 1.0,
) -> jax.Array:
    """Softmax attention with an additive bias and a boolean mask.

    Args:
      q: [N, Q, H, Dh] queries; k, v: [N, K, H, Dh].
      mask: bool, broadcastable to [N, H, Q, K]; False keys are excluded. None = all.
      bias: broadcastable to [N, H, Q, K], added to the scores (T5's position bias).
      scale: multiplies q.k (1.0 for T5, Dh**-0.5 for CLIP).

    Returns:
      [N, Q, H, Dh]. Scores and softmax are computed in float32.
    """
    scores = jnp.einsum("nqhd,nkhd->nhqk", q, k).astype(jnp.float32) * scale
    if bias is not None:
        scores = scores + bias.astype(jnp.float32)
    if mask is not None:
        scores = jnp.where(mask, scores, jnp.finfo(jnp.float32).min)
    weights = jax.nn.softmax(scores, axis=-1).astype(v.dtype)
    return jnp.einsum("nhqk,nkhd->nqhd", weights, v)


def causal_mask(length: int) -> jax.Array:
    """bool [1, 1, L, L]: query i sees keys j <= i."""
    return jnp.tril(jnp.ones((length, length), dtype=bool))[None, None]


def key_mask(mask: jax.Array | None) -> jax.Array | None:
    """[N, K] 0/1 padding mask -> bool [N, 1, 1, K] (None stays None)."""
    return None if mask is None else (mask > 0)[:, None, None, :]


def layer_norm(size: int, eps: float, dtype: str, rngs: nnx.Rngs) -> nnx.LayerNorm:
    """Hugging Face's LayerNorm (two-pass variance) at the compute dtype."""
    return nnx.LayerNorm(
        size, epsilon=eps, dtype=jnp.dtype(dtype), use_fast_variance=False, rngs=rngs
    )
