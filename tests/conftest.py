"""Shared fixtures for the tests; sets MJX's XLA:CPU flag before anything imports jax.

MJX on XLA:CPU is ~400x slower with the fusion emitters (BUILD_NOTES.md), so the
flag goes in before the first ``import jax`` of the session. Compiling a jitted
MJX program takes 30-60 s on a 2-core CPU, so the env programs are built once per
session here and shared by the test modules.
"""

from __future__ import annotations

import importlib.util
import os

from svm_jax.xla_flags import set_mjx_cpu_flags

set_mjx_cpu_flags()  # jaxlib < 0.11 only: 0.11 rejects the flag
# the train command's persistent compilation cache stays out of the user's cache dir
os.environ.setdefault("SVM_JAX_COMPILE_CACHE", "off")

import pytest  # noqa: E402

SHARED = {"test_expert_demos.py": "expert_demos", "test_train.py": "expert_demos",
          "test_cotrl_clipscore.py": "expert_demos"}  # fmt: skip
"""Modules that share a costly session fixture (``expert_demos``: minutes of MJX
compiling and rendering): one pytest-xdist worker runs them, so it is built once."""


DEV_MODULES = ("torch", "transformers", "all_minilm_l6_v2", "nbformat", "nbclient")
"""What the ``dev`` extra installs for the parity tests (transformers' PyTorch models,
MiniLM's shipped weights) and the notebook tests. On a developer's machine without them
those tests skip; under CI (``CI=true``) a missing one fails the run before any test."""


def pytest_configure(config):
    missing = [m for m in DEV_MODULES if importlib.util.find_spec(m) is None]
    if os.environ.get("CI", "").lower() == "true" and missing:
        raise pytest.UsageError(
            f"CI=true, but {', '.join(missing)} (the dev extra) is not installed: the "
            "parity and notebook tests would be skipped. pip install -e '.[dev]'"
        )


def pytest_collection_modifyitems(config, items):
    """Each module is one pytest-xdist group (``--dist loadgroup``), the modules of
    ``SHARED`` one group together: a worker runs a module whole, and session fixtures
    are built once per worker that needs them."""
    for item in items:
        name = item.path.name
        item.add_marker(pytest.mark.xdist_group(SHARED.get(name, name)))


ENV_OVERRIDES = dict(obs_mode="state", task_bank_size=16, families="")
"""The shared env: state observations (no rendering in the compiled step), a small bank,
every task family (the tiny preset trains on push alone)."""


@pytest.fixture(scope="session")
def state_env():
    """The seen-split env with state observations (see ``ENV_OVERRIDES``)."""
    from svm_jax.env import tabletop

    return tabletop.make("seen", **ENV_OVERRIDES)


@pytest.fixture(scope="session")
def reset_in(state_env):
    """jit(state_env.reset_in): reset from any ``tabletop.Variant`` (one compile)."""
    import jax

    return jax.jit(state_env.reset_in)


@pytest.fixture(scope="session")
def env_fns(state_env, reset_in):
    """(reset, jit(step)) of ``state_env``; reset(key) is ``reset_in`` on the env's own
    variant, so the variant tests share its compile."""
    import jax

    return (lambda key: reset_in(state_env.variant, key)), jax.jit(state_env.step)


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


@pytest.fixture(scope="session")
def expert_demos():
    """(env, arrays) of 4 expert episodes: seen split, pick-and-place families, rendering
    on. One compiled rollout (minutes on 2 cores) serves the expert and training tests."""
    import dataclasses

    from svm_jax.config import get_preset
    from svm_jax.data import demos
    from svm_jax.env import tabletop

    families = (
        "place_offset,stack,inside"  # grasps: 10 x 5 ms physics (the tiny push's 5 x 10 fails them)
    )
    cfg = dataclasses.replace(get_preset("tiny").env, task_bank_size=16, families=families,
                              physics_dt=0.005, substeps=10)  # fmt: skip
    env = tabletop.TabletopEnv(cfg, "seen", seed=3)
    return env, demos.generate(env, 4, 4, seed=0, steps=cfg.episode_steps, progress=False)


@pytest.fixture(scope="session")
def expert_demo_dir(tmp_path_factory, expert_demos):
    """``expert_demos`` saved in the ``svm_jax.data.demos`` format."""
    from svm_jax.data import demos

    env, data = expert_demos
    out = tmp_path_factory.mktemp("demos")
    demos.save(out, data, env, {"split": "seen", "preset": "tiny", "seed": 0})
    return out
