"""Shared fixtures for the tests; sets MJX's XLA:CPU flag before anything imports jax.

MJX on XLA:CPU is ~400x slower with the fusion emitters (BUILD_NOTES.md), so the
flag goes in before the first ``import jax`` of the session. Compiling a jitted
MJX program takes 30-60 s on a 2-core CPU, so the env programs are built once per
session here and shared by the test modules.
"""

from __future__ import annotations

from svm_jax.xla_flags import set_mjx_cpu_flags

set_mjx_cpu_flags()  # jaxlib < 0.11 only: 0.11 rejects the flag

import pytest  # noqa: E402

ENV_OVERRIDES = dict(obs_mode="state", task_bank_size=16)
"""The shared env: state observations (no rendering in the compiled step), a small bank."""


@pytest.fixture(scope="session")
def state_env():
    """The seen-split env with state observations (see ``ENV_OVERRIDES``)."""
    from svm_jax.env import tabletop

    return tabletop.make("seen", **ENV_OVERRIDES)


@pytest.fixture(scope="session")
def env_fns(state_env):
    """(jit(reset), jit(step)) of ``state_env``: one compile each per session."""
    import jax

    return jax.jit(state_env.reset), jax.jit(state_env.step)


@pytest.fixture(scope="session")
def reset_state(env_fns):
    """``reset(key(0))`` of ``state_env``."""
    import jax

    return env_fns[0](jax.random.key(0))


@pytest.fixture
def full_precision_matmuls():
    """Exact-agreement checks need float32 matmuls (GPUs default to TF32)."""
    import jax

    with jax.default_matmul_precision("highest"):
        yield
