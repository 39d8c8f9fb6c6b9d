"""Transformer swap-in: KV-cached steps == full-sequence output; causality."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from svm_jax.models.testing import fast_rngs, normal
from svm_jax.models.transformer import TransformerDecoder

D_MODEL, T = 16, 12


pytestmark = pytest.mark.usefixtures("full_precision_matmuls")


def _run_steps(module, x):
    graphdef, state = nnx.split(module)

    @jax.jit
    def run(state, x):
        m = nnx.merge(graphdef, state)

        def body(carry, x_t):
            return m.step(carry, x_t)

        _, ys = jax.lax.scan(body, m.init_carry(x.shape[0]), jnp.swapaxes(x, 0, 1))
        return jnp.swapaxes(ys, 0, 1)

    return run(state, x)


@pytest.mark.parametrize("max_len", [16, 5], ids=["cache_longer_than_T", "sliding_window"])
def test_kv_cache_step_matches_full_sequence(max_len):
    dec = TransformerDecoder(D_MODEL, 2, 4, 4, max_len, rngs=fast_rngs(0))
    x = normal(1, (2, T, D_MODEL))
    np.testing.assert_allclose(_run_steps(dec, x), jax.jit(dec)(x), rtol=1e-4, atol=1e-5)


def test_transformer_is_causal():
    dec = TransformerDecoder(D_MODEL, 2, 4, 4, 32, rngs=fast_rngs(0))
    x = normal(2, (2, T, D_MODEL))
    t = 5
    # a random change (a constant shift would be removed by the pre-LN)
    x2 = x.at[:, t + 1 :].add(normal(4, (2, T - t - 1, D_MODEL)))
    f = jax.jit(dec)
    y, y2 = f(x), f(x2)
    np.testing.assert_array_equal(y[:, : t + 1], y2[:, : t + 1])
    assert not np.allclose(y[:, t + 1 :], y2[:, t + 1 :])
