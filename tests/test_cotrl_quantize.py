"""Quantize (eq. 7): per-step primitives, gripper transitions, run-length collapse."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from svm_jax.cotrl import quantize as q
from svm_jax.env import language


def _a(dx=0.0, dy=0.0, dz=0.0, rr=0.0, rp=0.0, ry=0.0, g=1.0):
    return [dx, dy, dz, rr, rp, ry, g]


def test_vocabulary_matches_language_primitives():
    assert q.PRIMITIVES == language.MOTION_PRIMITIVES
    assert q.VOCAB[q.PAD] == "<pad>" and q.VOCAB_SIZE == 12


def test_step_symbols_directions_deadband_and_gripper():
    acts = np.array(
        [
            _a(dy=0.8),  # left (+y)
            _a(dy=-0.5, dx=0.2),  # right (-y dominates)
            _a(dx=0.6),  # forward (+x)
            _a(dx=-0.9, dz=0.3),  # back
            _a(dz=0.4),  # up
            _a(dz=-0.4, ry=0.3),  # down beats the smaller rotation
            _a(ry=0.7, dx=0.2),  # rotate-left (rotation dominates)
            _a(rr=-0.5),  # rotate-right
            _a(dx=0.05, ry=-0.08),  # inside the dead-band -> stay
            _a(dx=0.9, g=-1.0),  # gripper open -> closed: pick wins
            _a(dx=0.9, g=-1.0),  # still closed: forward
            _a(g=0.5),  # closed -> open: place
        ],
        np.float32,
    )
    got = [q.VOCAB[int(i)] for i in q.step_symbols(acts)]
    assert got == [
        "move-left",
        "move-right",
        "move-forward",
        "move-back",
        "move-up",
        "move-down",
        "rotate-left",
        "rotate-right",
        "stay",
        "pick",
        "move-forward",
        "place",
    ]


def test_init_gripper_closed_makes_first_open_a_place():
    acts = jnp.array([_a(g=1.0), _a(g=1.0)])
    assert list(q.step_symbols(acts, init_gripper=-1.0)) == [q.ID["place"], q.ID["stay"]]
    assert list(q.step_symbols(acts)) == [q.ID["stay"], q.ID["stay"]]


def test_quantize_merges_repeats_and_pads_invalid_steps():
    acts = np.array(
        [_a(dy=1)] * 3 + [_a(dz=-1)] * 2 + [_a(g=-1)] + [_a(dz=1, g=-1)] * 2 + [_a(dy=1, g=-1)] * 4,
        np.float32,
    )
    valid = np.ones(12, bool)
    valid[-2:] = False  # the last two steps are padding
    symbols, lengths, mask = q.quantize_runs(acts, valid)
    want = ["move-left", "move-down", "pick", "move-up", "move-left"]
    assert q.names(symbols, mask) == want
    np.testing.assert_array_equal(lengths[:5], [3, 2, 1, 2, 2])
    np.testing.assert_array_equal(mask, [1] * 5 + [0] * 7)
    np.testing.assert_array_equal(symbols[5:], 0)
    assert q.expand(symbols, lengths, mask) == q.names(q.step_symbols(acts, valid))
    s2, m2 = q.quantize(acts, valid)
    np.testing.assert_array_equal(s2, symbols)
    np.testing.assert_array_equal(m2, mask)


def test_invalid_step_in_the_middle_joins_neighbouring_runs():
    acts = jnp.array([_a(dy=1), _a(dx=1), _a(dy=1)])
    symbols, lengths, mask = q.quantize_runs(acts, jnp.array([1, 0, 1]))
    assert q.names(symbols, mask) == ["move-left"]
    assert int(lengths[0]) == 2


def test_quantize_is_jittable_and_vmappable_over_leading_axes():
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (2, 3, 10, 7)).astype(np.float32)
    valid = rng.uniform(size=(2, 3, 10)) > 0.2
    s, m = jax.jit(q.quantize)(acts, valid)
    assert s.shape == (2, 3, 10) and s.dtype == jnp.int32
    sv, mv = jax.vmap(jax.vmap(q.quantize))(acts, valid)
    np.testing.assert_array_equal(s, sv)
    np.testing.assert_array_equal(m, mv)
    # reference: merge repeats in Python
    per_step = np.asarray(jax.jit(q.step_symbols)(acts, valid))
    for i in range(2):
        for j in range(3):
            steps = q.names(per_step[i, j])
            merged = [x for k, x in enumerate(steps) if k == 0 or steps[k - 1] != x]
            assert q.names(s[i, j], m[i, j]) == merged


def test_upright_control_quantizes_what_the_hand_executes():
    """A candidate that rolls and pitches (the controller drops both when upright) reads
    as turning in six-DoF control and as staying upright; its yaw turns either way, and
    ``tabletop.executed`` clips like the env's step."""
    from svm_jax.env import tabletop

    acts = jnp.array([_a(rr=0.9, dx=0.3)] * 2 + [_a(rp=-1.5)] * 2 + [_a(ry=0.5)] * 2)
    six = q.names(*q.quantize(tabletop.executed(acts, upright=False)))
    up = q.names(*q.quantize(tabletop.executed(acts, upright=True)))
    assert six == ["rotate-left", "rotate-right", "rotate-left"]
    assert up == ["move-forward", "stay", "rotate-left"]
    np.testing.assert_array_equal(tabletop.executed(acts, False), jnp.clip(acts, -1, 1))
