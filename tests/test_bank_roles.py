"""Task-bank roles: training, DAgger and evaluation draw disjoint layouts, reproducibly."""

from __future__ import annotations

import dataclasses
import random

import numpy as np
import pytest

from svm_jax.config import get_preset
from svm_jax.env import bank as bank_lib

CFG = get_preset("tiny").env
N = {"seen": 32, "long_horizon": 16}  # long chains take ~50 ms an entry to sample


def _entries(b: bank_lib.Bank) -> list[tuple]:
    """Per entry: its scene (on-table mask, positions, yaws, colours) and task spec."""
    return [(b.on_table[i].tobytes(), b.pos[i].tobytes(), b.yaw[i].tobytes(), b.rgb[i].tobytes(),
             repr(b.specs[i])) for i in range(len(b))]  # fmt: skip


@pytest.fixture(scope="module", params=sorted(N))
def banks(request):
    split = request.param
    return split, {r: bank_lib.sample_bank(CFG, split, N[split], seed=0, role=r)
                   for r in bank_lib.ROLES}  # fmt: skip


def test_roles_draw_disjoint_layouts(banks):
    """No evaluation or DAgger entry is a training one, nor an evaluation one a DAgger one;
    not even their object positions or yaws coincide."""
    split, b = banks
    for r1, r2 in (("train", "eval"), ("train", "dagger"), ("dagger", "eval")):
        assert not set(_entries(b[r1])) & set(_entries(b[r2])), (split, r1, r2)
        for field in ("pos", "yaw"):
            a1 = getattr(b[r1], field).reshape(len(b[r1]), 1, -1)
            a2 = getattr(b[r2], field).reshape(1, len(b[r2]), -1)
            assert not np.any(np.all(np.isclose(a1, a2), -1)), (split, r1, r2, field)


def test_the_same_seed_and_role_reproduce_the_bank(banks):
    split, b = banks
    again = bank_lib.sample_bank(CFG, split, N[split], seed=0, role="eval")
    assert _entries(again) == _entries(b["eval"])
    assert again.instructions == b["eval"].instructions
    np.testing.assert_array_equal(again.tokens, b["eval"].tokens)
    other = bank_lib.sample_bank(CFG, split, N[split], seed=1, role="eval")
    assert not set(_entries(other)) & set(_entries(b["eval"]))  # another run, other layouts


def test_the_train_role_keeps_the_streams_banks_had_before_roles():
    """The train role's streams are ``default_rng(seed)`` and ``Random(seed)``: demonstrations
    recorded before roles existed are on the train bank of their seed."""
    rng, prng = bank_lib.streams(5, "train")
    np.testing.assert_array_equal(rng.random(4), np.random.default_rng(5).random(4))
    assert prng.random() == random.Random(5).random()
    for role in ("dagger", "eval"):
        rng, prng = bank_lib.streams(5, role)
        assert not np.allclose(rng.random(4), np.random.default_rng(5).random(4))
        assert prng.random() != random.Random(5).random()


def test_unknown_role_and_bad_seed_are_errors():
    from svm_jax.env import tabletop

    with pytest.raises(ValueError, match="unknown bank role 'test'"):
        bank_lib.sample_bank(CFG, "seen", 2, seed=0, role="test")
    with pytest.raises(ValueError, match="unknown bank role 'val'"):
        tabletop.make("seen", role="val")
    with pytest.raises(ValueError, match=r"must be in \[0, 2\*\*32\)"):
        bank_lib.streams(-1)


def test_env_role_is_kept_by_make_cache_and_condition():
    from svm_jax.env import tabletop

    small = dict(obs_mode="state", task_bank_size=8)
    ev = tabletop.make("seen", seed=0, role="eval", **small)
    assert ev.role == "eval" and tabletop.make("seen", seed=0, role="eval", **small) is ev
    tr = tabletop.make("seen", seed=0, **small)
    assert tr.role == "train" and tr is not ev
    assert not set(_entries(tr.bank)) & set(_entries(ev.bank))
    bank, _ = ev.condition(distractors="medium")  # a bank field: a new bank, same role
    want = bank_lib.sample_bank(dataclasses.replace(ev.cfg, distractors="medium"), "seen", 8,
                                seed=0, role="eval")  # fmt: skip
    assert _entries(bank) == _entries(want)


def test_evaluator_env_draws_from_the_eval_bank():
    """Building the Evaluator's env compiles nothing; it is on the run seed's eval bank."""
    from svm_jax import evaluate

    cfg = get_preset("tiny")
    cfg = dataclasses.replace(cfg, seed=2, env=dataclasses.replace(cfg.env, task_bank_size=8))
    ev = evaluate.Evaluator(cfg, text=None, policies=[], episodes=1)
    for split in ("seen", "unseen"):
        env = ev.env(split)
        assert env.role == "eval" and env.seed == 2 and ev.env(split) is env
        train = bank_lib.sample_bank(cfg.env, split, 8, seed=2, role="train")
        assert not set(_entries(env.bank)) & set(_entries(train))


def test_no_chain_pushes_an_object_resting_on_another():
    """A push of an object a previous primitive stacked or put inside another would tip
    it off (a can pushed off a cube falls onto its side): no planned chain has one."""
    b = bank_lib.sample_bank(CFG, "long_horizon", N["long_horizon"], seed=1, role="train")
    pushes = 0
    for i in range(len(b)):
        on_top: set[int] = set()  # objects resting on or in another, as planned
        for kind, obj, off in zip(b.plan.kind[i], b.plan.obj[i], b.plan.offset[i], strict=True):
            if kind == bank_lib.PUSH:
                assert obj not in on_top, (i, b.instructions[i])
                pushes += 1
            elif kind == bank_lib.PICKPLACE:
                on_top.discard(obj)
                if np.allclose(off[:2], 0):
                    on_top.add(obj)
    assert pushes > 0
