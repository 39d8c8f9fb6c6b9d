"""The compile clock reads JAX's events; the persistent cache serves a second compile."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from svm_jax import compile_stats


def test_clock_counts_a_compile_and_the_cache_serves_it_again(tmp_path):
    compile_stats.enable_cache(tmp_path / "cache", min_compile_s=0.0)
    try:
        f = lambda x: jnp.tanh(x @ x.T).sum() * 3.0 + 17.0  # noqa: E731
        x = jnp.ones((40, 40))
        with compile_stats.Clock() as c:
            jax.jit(f)(x).block_until_ready()
        first = c.result()
        assert first["programs"] >= 1 and first["compile_s"] > 0 and first["cache_hits"] == 0
        assert any((tmp_path / "cache").iterdir())
        jax.clear_caches()  # in-memory caches gone: the next compile must go to disk
        with compile_stats.Clock() as c:
            jax.jit(f)(x).block_until_ready()
        assert c.result()["cache_hits"] >= 1
    finally:
        compile_stats.disable_cache()


def test_cache_dir_reads_the_setting_the_environment_and_off(monkeypatch, tmp_path):
    monkeypatch.delenv("SVM_JAX_COMPILE_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compile_stats.cache_dir() == tmp_path / "svm_jax/jax"
    monkeypatch.setenv("SVM_JAX_COMPILE_CACHE", "off")
    assert compile_stats.cache_dir() is None
    assert compile_stats.cache_dir(str(tmp_path / "c")) == tmp_path / "c"
    assert compile_stats.cache_dir("off") is None


def test_ahead_compiles_in_a_niced_thread_apart_from_the_clock_and_reports_failures():
    import os
    import threading

    import numpy as np

    seen = {}

    def make():
        seen["nice"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        f = jax.jit(lambda x: jnp.sin(x) @ x.T + 5.0)
        return f, (jnp.ones((24, 24)),)

    ahead = compile_stats.Ahead()
    with compile_stats.Clock() as c:
        ahead.start("f", make)
        ahead.start("f", make)  # started once
        compiled, figs = ahead.take("f")
    assert c.result()["programs"] == 0  # the phase's clock does not count it
    assert figs["ahead:programs"] >= 1 and figs["ahead:compile_s"] > 0
    assert "ahead:error" not in figs and seen["nice"] == 19
    x = jnp.arange(24 * 24, dtype=jnp.float32).reshape(24, 24) / 500
    np.testing.assert_allclose(compiled(x), jnp.sin(x) @ x.T + 5.0, rtol=1e-6)
    with pytest.raises(TypeError):  # other shapes: the phase falls back to its jit
        compiled(jnp.ones((3, 3)))
    assert ahead.take("f") == (None, {}) and ahead.take("never") == (None, {})

    def broken():
        raise ValueError("no text stack")

    ahead.start("b", broken)
    compiled, figs = ahead.take("b")
    assert compiled is None and figs["ahead:error"] == "ValueError: no text stack"
