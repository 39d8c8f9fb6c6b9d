"""Helpers for tests and benchmarks: random observations and fast-to-initialise RNGs.

Random initialisation on XLA:CPU compiles one small program per parameter shape;
with the default threefry keys that costs ~20 s for the tiny policy on 2 cores,
with ``unsafe_rbg`` keys a few seconds. ``fast_rngs`` is for tests and benchmarks;
training may use any key.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from svm_jax.config import PROPRIO_DIM, Config


class FakeObs(NamedTuple):
    """Same field names as the env's Obs."""

    rgb: jax.Array  # [B, (T,) H, W, 3]
    depth: jax.Array  # [B, (T,) H, W, 1]
    boxes: jax.Array  # [B, (T,) K, 4]
    box_mask: jax.Array  # [B, (T,) K]
    poses: jax.Array  # [B, (T,) K, K, 4]
    proprio: jax.Array  # [B, (T,) P]


def fast_rngs(seed: int = 0) -> nnx.Rngs:
    """nnx.Rngs on an ``unsafe_rbg`` key (quick to compile on CPU)."""
    return nnx.Rngs(jax.random.key(seed, impl="unsafe_rbg"))


def random_obs(key: jax.Array, cfg: Config, lead: tuple[int, ...], n_present: int = -1) -> FakeObs:
    """Random observation with leading dims ``lead`` (e.g. (B,) or (B, T)).

    n_present: objects marked present (the first n slots); -1 = all K.
    """
    h, k = cfg.env.image_size, cfg.env.max_objects
    kr, kd, kb, kp, kq = jax.random.split(key, 5)
    lo = jax.random.uniform(kb, (*lead, k, 2), maxval=0.7)
    boxes = jnp.concatenate([lo, lo + 0.3 * jax.random.uniform(kb, (*lead, k, 2))], -1)
    n = k if n_present < 0 else n_present
    box_mask = jnp.broadcast_to((jnp.arange(k) < n).astype(jnp.float32), (*lead, k))
    return FakeObs(
        rgb=jax.random.uniform(kr, (*lead, h, h, 3)),
        depth=0.5 + 1.5 * jax.random.uniform(kd, (*lead, h, h, 1)),
        boxes=boxes,
        box_mask=box_mask,
        poses=0.3 * jax.random.normal(kp, (*lead, k, k, 4)),
        proprio=jax.random.normal(kq, (*lead, PROPRIO_DIM)),
    )


def random_text(
    key: jax.Array, cfg: Config, batch: int, length: int = 8
) -> tuple[jax.Array, jax.Array]:
    """Text tokens [B, L, d_text] and a mask [B, L] with the last quarter padded."""
    tokens = jax.random.normal(key, (batch, length, cfg.text.d_model))
    mask = jnp.broadcast_to(
        (jnp.arange(length) < length - length // 4).astype(jnp.float32), (batch, length)
    )
    return tokens, mask
