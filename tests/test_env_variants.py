"""Conditions as inputs: one compiled reset serves other banks and noise levels."""

from __future__ import annotations

import jax
import numpy as np
import pytest


@pytest.fixture(scope="module")
def conditions(state_env):
    """The env's own variant, a high-distractor one and a noisy one."""
    own_bank, own = state_env.condition()
    busy_bank, busy = state_env.condition(distractors="high")
    _, noisy = state_env.condition(depth_noise=0.2, box_dropout=0.5)
    return (own_bank, own), (busy_bank, busy), noisy


def test_condition_samples_a_bank_of_the_same_shape(state_env, conditions):
    (own_bank, _), (busy_bank, busy), noisy = conditions
    assert own_bank is state_env.bank
    assert len(busy_bank) == len(own_bank)
    on = lambda b: np.asarray(b.on_table).sum(1).mean()
    assert on(busy_bank) > on(own_bank) + 1.0, (on(busy_bank), on(own_bank))
    shapes = lambda v: [a.shape for a in jax.tree.leaves(v)]
    assert shapes(busy) == shapes(state_env.variant) == shapes(noisy)
    np.testing.assert_allclose(np.asarray(noisy.noise()), [0.2, 0.0, 0.5])


def test_one_compiled_reset_runs_every_condition(reset_in, conditions):
    (own_bank, own), (busy_bank, busy), noisy = conditions
    reset = reset_in  # the session's, also behind env_fns: compiled once for all of them
    key = jax.random.key(3)
    for bank, variant in ((own_bank, own), (busy_bank, busy), (own_bank, noisy)):
        ep = reset(variant, key).info["ep"]
        i = int(ep.index)
        np.testing.assert_array_equal(np.asarray(ep.on_table), bank.on_table[i])
        np.testing.assert_array_equal(np.asarray(ep.tokens), bank.tokens[i])
        np.testing.assert_allclose(np.asarray(ep.noise), np.asarray(variant.noise()))
    assert reset._cache_size() == 1


def test_fields_that_change_the_program_are_refused(state_env):
    with pytest.raises(ValueError, match="image_size"):
        state_env.condition(image_size=16)
    with pytest.raises(ValueError, match="noise must be"):
        state_env.condition(depth_noise=-0.1)
    with pytest.raises(ValueError, match="distractors"):
        state_env.condition(distractors="lots")


def test_a_families_condition_samples_only_those_families(state_env):
    from svm_jax.env.tasks import FAMILY_ID

    bank, _ = state_env.condition(families="stack,push")
    first = np.asarray(bank.family)[:, 0]
    assert set(first.tolist()) == {FAMILY_ID["stack"], FAMILY_ID["push"]}
    with pytest.raises(ValueError, match=r"task families \['fly'\] unknown"):
        state_env.condition(families="fly")
