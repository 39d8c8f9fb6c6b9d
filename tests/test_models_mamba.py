"""Mamba: the associative scan against a float64 NumPy recurrence; recurrent == parallel;
causality."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from svm_jax.models.mamba import (
    MambaBlock,
    MambaDecoder,
    selective_scan,
    selective_scan_chunked,
)
from svm_jax.models.testing import fast_rngs, normal

D_MODEL, T = 16, 12


pytestmark = pytest.mark.usefixtures("full_precision_matmuls")


def reference_scan(u, delta, A, B, C, D):
    """Sequential float64 recurrence (mamba-ssm selective_scan_ref, channels last)."""
    u, delta, A, B, C, D = (np.asarray(a, np.float64) for a in (u, delta, A, B, C, D))
    b, length, d = u.shape
    h = np.zeros((b, d, A.shape[1]))
    ys = []
    for t in range(length):
        h = (
            np.exp(delta[:, t, :, None] * A) * h
            + (delta[:, t] * u[:, t])[..., None] * B[:, t, None]
        )
        ys.append(np.einsum("bdn,bn->bd", h, C[:, t]) + D * u[:, t])
    return np.stack(ys, axis=1)


def _scan_inputs(length):
    b, d, n = 2, 8, 16
    u = normal(10, (b, length, d))
    delta = jnp.log1p(jnp.exp(normal(11, (b, length, d)) - 1.0))  # softplus: positive
    A = -jnp.exp(0.5 * normal(12, (d, n)))
    B = normal(13, (b, length, n))
    C = normal(14, (b, length, n))
    D = normal(15, (d,))
    return u, delta, A, B, C, D


def test_selective_scan_matches_float64_recurrence():
    args = _scan_inputs(64)
    y = np.asarray(jax.jit(selective_scan)(*args), np.float64)
    ref = reference_scan(*args)
    assert y.shape == (2, 64, 8)
    assert np.max(np.abs(y - ref)) / np.max(np.abs(ref)) < 1e-5


def test_chunked_scan_matches_float64_recurrence():
    args = _scan_inputs(45)  # not a multiple of the chunk: the padding must be inert
    y = np.asarray(jax.jit(selective_scan_chunked, static_argnums=6)(*args, 8), np.float64)
    ref = reference_scan(*args)
    assert y.shape == (2, 45, 8)
    assert np.max(np.abs(y - ref)) / np.max(np.abs(ref)) < 1e-5


def test_chunked_decoder_matches_unchunked():
    x = normal(5, (2, T, D_MODEL))
    whole = MambaDecoder(D_MODEL, 2, 16, 4, 2, 2, 1e-3, 0.1, rngs=fast_rngs(0))
    chunked = MambaDecoder(D_MODEL, 2, 16, 4, 2, 2, 1e-3, 0.1, 5, rngs=fast_rngs(0))
    np.testing.assert_allclose(jax.jit(chunked)(x), jax.jit(whole)(x), rtol=1e-4, atol=1e-5)


def _run_steps(module, x):
    """Recurrent mode over x [B, T, d], as one jitted lax.scan."""
    graphdef, state = nnx.split(module)

    @jax.jit
    def run(state, x):
        m = nnx.merge(graphdef, state)
        init = m.init_carry(x.shape[0]) if hasattr(m, "init_carry") else m.init_state(x.shape[0])

        def body(carry, x_t):
            return m.step(carry, x_t)

        _, ys = jax.lax.scan(body, init, jnp.swapaxes(x, 0, 1))
        return jnp.swapaxes(ys, 0, 1)

    return run(state, x)


def test_mamba_block_step_matches_parallel():
    block = MambaBlock(D_MODEL, 16, 4, 2, 2, 1e-3, 0.1, rngs=fast_rngs(0))
    x = normal(1, (2, T, D_MODEL))
    np.testing.assert_allclose(_run_steps(block, x), jax.jit(block)(x), rtol=1e-4, atol=1e-5)


def test_mamba_decoder_step_matches_parallel():
    dec = MambaDecoder(D_MODEL, 2, 16, 4, 2, 2, 1e-3, 0.1, rngs=fast_rngs(0))
    x = normal(2, (2, T, D_MODEL))
    np.testing.assert_allclose(_run_steps(dec, x), jax.jit(dec)(x), rtol=1e-4, atol=1e-5)


def test_mamba_decoder_is_causal():
    dec = MambaDecoder(D_MODEL, 2, 16, 4, 2, 2, 1e-3, 0.1, rngs=fast_rngs(0))
    x = normal(3, (2, T, D_MODEL))
    t = 5
    x2 = x.at[:, t + 1 :].add(normal(4, (2, T - t - 1, D_MODEL)))
    f = jax.jit(dec)
    y, y2 = f(x), f(x2)
    np.testing.assert_array_equal(y[:, : t + 1], y2[:, : t + 1])
    assert not np.allclose(y[:, t + 1 :], y2[:, t + 1 :])


def test_compiled_memory_names_a_failed_analysis():
    """CPU gives a compiled peak; a backend whose analysis fails says what failed, and the
    tables print "n/a (reason)" rather than 0 MiB."""
    from svm_jax.bench.decoder import compiled_memory, peak_mib

    real = compiled_memory(jax.jit(lambda x: x @ x).lower(jnp.ones((64, 64))).compile())
    assert real["compiled_peak_bytes"] > 0 and peak_mib(real) != "0.00"

    class Unsupported:
        def memory_analysis(self):
            raise NotImplementedError("no memory analysis on this backend")

    res = compiled_memory(Unsupported())
    assert "compiled_peak_bytes" not in res
    assert (
        peak_mib(res)
        == "n/a (memory_analysis failed: NotImplementedError: no memory analysis on this backend)"
    )
