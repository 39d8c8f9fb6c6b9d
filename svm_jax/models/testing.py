"""Helpers for tests and benchmarks: random observations and fast-to-initialise RNGs.

Random initialisation on XLA:CPU compiles one small program per parameter shape;
with the default threefry keys that costs ~20 s for the tiny policy on 2 cores,
with ``unsafe_rbg`` keys a few seconds. ``fast_rngs`` is for tests and benchmarks;
training may use any key.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from svm_jax.config import PROPRIO_DIM, Config
from svm_jax.models.policy import PolicyObs


def fast_rngs(seed: int = 0) -> nnx.Rngs:
    """nnx.Rngs on an ``unsafe_rbg`` key (quick to compile on CPU)."""
    return nnx.Rngs(jax.random.key(seed, impl="unsafe_rbg"))


def random_obs(seed: int, cfg: Config, lead: tuple[int, ...], n_present: int = -1) -> PolicyObs:
    """Random observation with leading dims ``lead`` (e.g. (B,) or (B, T)), from NumPy.

    n_present: objects marked present (the first n slots); -1 = all K.
    """
    rng = np.random.default_rng(seed)
    h, k = cfg.env.image_size, cfg.env.max_objects
    lo = rng.uniform(0.0, 0.7, (*lead, k, 2))
    boxes = np.concatenate([lo, lo + rng.uniform(0.0, 0.3, (*lead, k, 2))], -1)
    n = k if n_present < 0 else n_present
    box_mask = np.broadcast_to((np.arange(k) < n).astype(np.float32), (*lead, k))
    f = lambda a: jnp.asarray(a, jnp.float32)
    return PolicyObs(
        rgb=f(rng.uniform(size=(*lead, h, h, 3))),
        depth=f(0.5 + 1.5 * rng.uniform(size=(*lead, h, h, 1))),
        boxes=f(boxes),
        box_mask=f(box_mask),
        poses=f(0.3 * rng.normal(size=(*lead, k, k, 4))),
        hand_poses=f(0.3 * rng.normal(size=(*lead, k, 4))),
        proprio=f(rng.normal(size=(*lead, PROPRIO_DIM))),
    )


def random_text(seed: int, cfg: Config, batch: int, length: int = 8) -> tuple[jax.Array, jax.Array]:
    """Text tokens [B, L, d_text] and a mask [B, L] with the last quarter padded."""
    rng = np.random.default_rng(seed)
    tokens = jnp.asarray(rng.normal(size=(batch, length, cfg.text.instruction_width)), jnp.float32)
    valid = (np.arange(length) < length - length // 4).astype(np.float32)
    return tokens, jnp.asarray(np.broadcast_to(valid, (batch, length)))


def normal(seed: int, shape: tuple[int, ...]) -> jax.Array:
    """Standard-normal float32 test data from a numpy seed."""
    return jnp.asarray(np.random.default_rng(seed).normal(size=shape), jnp.float32)
