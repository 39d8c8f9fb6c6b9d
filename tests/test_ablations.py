"""The ablation sweep (svm_jax.sweep): one compile for all gate variants x seeds.

A tiny policy (ViT depth 1, ResNet blocks 1,1,1,1, one decoder layer) trains a
few BC steps on synthetic demonstrations, so the default tests need no MJX
compile and one compile of the BC program; what needs another compile (one
(variant, seed) trained alone; the closed-loop MJX evaluation) is under ``slow``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from svm_jax import sweep
from svm_jax.agent import Instructions
from svm_jax.config import PROPRIO_DIM, get_preset
from svm_jax.models.fusion import Gates

BASE = get_preset("tiny")
CFG = dataclasses.replace(
    BASE,
    model=dataclasses.replace(BASE.model, vit_depth=1, resnet_blocks=(1, 1, 1, 1),
                              decoder_layers=1),
    train=dataclasses.replace(BASE.train, bc_batch=2, bc_window=8, bc_steps=3),
)  # fmt: skip
VARIANTS = [Gates.make(), Gates.make(use_depth=0.0), Gates.make(use_geometry=0.0),
            Gates.make(rgb_only=1.0), Gates.make()]  # fmt: skip
SEEDS = 2


def synthetic_demos(n: int = 4, t: int = 12, length: int = 8) -> sweep.DemoArrays:
    """Random demonstrations in the on-disk dtypes; episode 3 failed (never drawn)."""
    rng = np.random.default_rng(0)
    h, k, d = CFG.env.image_size, CFG.env.max_objects, CFG.text.d_model
    lo = rng.uniform(0.0, 0.7, (n, t, k, 2))
    data = {
        "rgb": rng.integers(0, 256, (n, t, h, h, 3), dtype=np.uint8),
        "depth": (0.5 + rng.uniform(size=(n, t, h, h, 1))).astype(np.float16),
        "boxes": np.concatenate([lo, lo + 0.2], -1).astype(np.float32),
        "box_mask": np.broadcast_to(np.arange(k) < 3, (n, t, k)).astype(np.float32),
        "poses": (0.3 * rng.normal(size=(n, t, k, k, 4))).astype(np.float32),
        "hand_poses": (0.3 * rng.normal(size=(n, t, k, 4))).astype(np.float32),
        "proprio": rng.normal(size=(n, t, PROPRIO_DIM)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, t, 7)).astype(np.float32),
        "valid": (np.arange(t)[None] < np.array([t, t - 2, t - 4, t])[:, None]).astype(np.float32),
        "success": np.array([1.0, 1.0, 1.0, 0.0], np.float32),
    }
    table = Instructions(
        jnp.asarray(rng.normal(size=(n, length, d)), jnp.float32),
        jnp.asarray(np.broadcast_to(np.arange(length) < 6, (n, length)), jnp.float32),
        jnp.zeros((n, 4)),
    )
    return sweep.device_demos(data, table)


@pytest.fixture(scope="module")
def setup():
    graphdef = sweep.graphdef_of(CFG)
    return graphdef, synthetic_demos()


@pytest.fixture(scope="module")
def swept(setup):
    """The sweep over 5 variants x 2 seeds, called twice; compile events of each call."""
    graphdef, demos = setup
    run = sweep.make_sweep(CFG, graphdef)
    keys, gates = sweep.grid_inputs(VARIANTS, SEEDS, base_seed=0)
    with sweep.CompileCounter() as first:
        out = jax.block_until_ready(run(keys, gates, demos))
    keys2, _ = sweep.grid_inputs(VARIANTS, SEEDS, base_seed=7)
    with sweep.CompileCounter() as second:
        jax.block_until_ready(run(keys2, gates, demos))
    return run, out, first.count, second.count


@pytest.mark.slow  # one compile of the vmapped BC program: ~3 min on 2 cores
def test_one_compile_for_all_shape_preserving_variants_and_seeds(swept):
    run, (params, metrics), first, second = swept
    assert run._cache_size() == 1  # one executable for 5 variants x 2 seeds (and new keys)
    assert first == 1 and second == 0  # backend compiles: the sweep only, then none
    m = len(VARIANTS) * SEEDS
    assert metrics["loss"].shape == (m, CFG.train.bc_steps)
    assert all(leaf.shape[0] == m for leaf in jax.tree.leaves(params))
    assert np.all(np.isfinite(metrics["loss"]))


@pytest.mark.slow  # shares the sweep's compile
def test_variants_differ_and_seeds_differ(swept):
    _, (params, metrics), _, _ = swept
    loss = np.asarray(metrics["loss"]).reshape(len(VARIANTS), SEEDS, -1)
    # same seed (same init and batches), depth off vs full: another loss from step 0 on
    assert not np.allclose(loss[0, 0], loss[1, 0])
    assert not np.allclose(loss[0, 0], loss[3, 0])
    # variant 4 repeats variant 0's gates: bit-identical training
    np.testing.assert_array_equal(loss[0], loss[4])
    assert not np.allclose(loss[0, 0], loss[0, 1])  # seeds: other init and batches


@pytest.mark.slow  # a second compile of the BC program: minutes on 2 shared cores
def test_vmapped_run_equals_training_one_alone(setup, swept):
    graphdef, demos = setup
    _, (params, metrics), _, _ = swept
    keys, gates = sweep.grid_inputs(VARIANTS, SEEDS, base_seed=0)
    i = 1 * SEEDS + 1  # w/o depth, seed 1
    one = jax.jit(sweep.make_pretrain(CFG, graphdef))
    p1, m1 = one(keys[i], jax.tree.map(lambda g: g[i], gates), demos)
    np.testing.assert_allclose(m1["loss"], metrics["loss"][i], rtol=1e-4, atol=1e-5)
    for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(params), strict=True):
        np.testing.assert_allclose(a, b[i], rtol=1e-3, atol=1e-4)  # Adam: lr 1e-3 x 3 steps


def test_batches_come_from_successful_episodes_inside_their_valid_steps(setup):
    _, demos = setup
    draw = jax.jit(lambda k: sweep.sample_batch(demos, k, 64, 8))
    b = draw(jax.random.key(3))
    # windows of the failed episode 3 would carry its actions; none may appear
    acts = np.asarray(demos.actions)
    got = np.asarray(b.actions)
    for w in got:
        hit = [np.any(np.all(np.isclose(acts[e][:, None], w[None]), -1)) for e in range(4)]
        assert not hit[3]
    assert np.all(np.asarray(b.valid)[:, 0] == 1.0)  # windows start inside the episode
    assert float(np.asarray(b.obs.rgb).max()) <= 1.0


@pytest.mark.slow
def test_evaluation_of_stacked_models_is_one_program_and_matches_one_alone(setup):
    """MJX: two stacked policies roll out on the same episodes in one compiled program;
    model 1's metrics equal rolling it out alone with the evaluator's actor."""
    from svm_jax import agent
    from svm_jax.env import rollout, tabletop

    graphdef, _ = setup
    env = tabletop.make("unseen", cfg=dataclasses.replace(CFG.env, task_bank_size=8), seed=1)
    bank, variant = env.condition()
    rng = np.random.default_rng(1)
    n, length = len(bank.instructions), 8
    table = Instructions(
        jnp.asarray(rng.normal(size=(n, length, CFG.text.d_model)), jnp.float32),
        jnp.ones((n, length), jnp.float32),
        jnp.zeros((n, 4)),
    )
    params = sweep.stack([sweep.init_params(CFG, jax.random.key(s)) for s in range(2)])
    gates = sweep.stack([Gates.make(), Gates.make(use_depth=0.0)])
    keys = jax.random.split(jax.random.key(5), 2)
    ev = sweep.make_evaluate(env, graphdef, steps=6)
    with sweep.CompileCounter() as cc:
        m = ev(params, gates, table, keys, variant)
    assert cc.count == 1 and m["spatial_error_cm"].shape == (2, 2)
    p1 = jax.tree.map(lambda a: a[1], params)
    act, c0 = agent.policy_actor(graphdef, p1, table, Gates.make(use_depth=0.0))
    final, _ = jax.jit(rollout.make_rollout(env, act, 6, record_obs=False))(keys, c0, variant)
    np.testing.assert_allclose(m["spatial_error_cm"][1], final.metrics["spatial_error_cm"],
                               rtol=1e-4, atol=1e-3)  # fmt: skip
