"""The composed CoT-RL step (one compile, finite metrics, parameters move) and best-of-K\nrefinement (slow: MJX compiles)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from svm_jax.config import get_preset, replace
from svm_jax.cotrl import beam, ppo, refine, reward, summarizer, train_step
from svm_jax.env import language
from svm_jax.models import build
from svm_jax.models.fusion import Gates
from svm_jax.models.testing import fast_rngs
from svm_jax.text import build_encoder, train_tokenizer

_TINY = get_preset("tiny")
CFG = replace(
    _TINY,
    model=replace(_TINY.model, vit_depth=1, resnet_blocks=(1, 1, 1, 1), decoder_layers=1),
    cotrl=replace(
        _TINY.cotrl, num_envs=2, beam_width=2, beam_horizon=3, beam_samples=2,
        rollout_steps=2, summary_len=8, ppo_epochs=1,
    ),
)  # fmt: skip


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    from svm_jax.env import tabletop

    env = tabletop.make("seen", task_bank_size=4)
    tok = train_tokenizer(language.corpus(), CFG.text.vocab_size, tmp_path_factory.mktemp("tok"))
    pg, pp = nnx.split(build(CFG, fast_rngs(0)))
    sg, sp = nnx.split(summarizer.build(CFG, fast_rngs(1)))
    fg, fp = nnx.split(reward.build_phi(CFG, fast_rngs(2)))
    tg, tp = nnx.split(build_encoder(CFG.text, "t5", rngs=fast_rngs(3)))
    tables = train_step.frozen_tables(tg, tp, fg, fp, tok, env.bank.instructions, 16)
    frozen = train_step.Frozen(*tables, sp, fp)
    return env, pg, pp, sg, fg, frozen


@pytest.mark.slow
def test_train_step_compiles_once_and_updates_the_policy(parts):
    env, pg, pp, sg, fg, frozen = parts
    tx = ppo.make_optimizer(CFG.cotrl)
    step = train_step.make_train_step(CFG, env, pg, sg, fg, tx)
    before = jax.tree.map(np.asarray, pp)
    ts = train_step.init_train_state(jax.tree.map(jnp.copy, pp), tx)
    for i in range(2):
        ts, metrics = step(ts, frozen, jax.random.key(i))
    metrics = jax.device_get(metrics)
    print({k: float(v) for k, v in metrics.items()})
    assert step._cache_size() == 1
    assert all(np.isfinite(float(v)) for v in metrics.values())
    assert 0.0 <= float(metrics["clip_score"]) <= CFG.cotrl.clip_w
    moved = jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - b).max()), ts.params, before)
    assert max(jax.tree.leaves(moved)) > 0
    assert int(ts.step) == 2


@pytest.mark.slow
def test_best_of_k_executes_the_candidate_with_the_highest_clipscore(parts):
    env, pg, pp, sg, fg, frozen = parts
    choose = refine.make_best_of_k(CFG, env, pg, sg, fg)
    state = jax.jit(env.reset)(jax.random.key(0))
    carry = nnx.merge(pg, pp).init_carry(1)
    out = jax.device_get(choose(pp, frozen, state, carry, jnp.zeros(7), jax.random.key(1)))
    k = CFG.cotrl.beam_width
    assert out.actions.shape == (CFG.cotrl.beam_horizon, 7) and out.clip_scores.shape == (k,)
    assert int(out.best) == int(np.argmax(out.clip_scores))
    # the same candidates, scored by the reward path of train_step, agree
    cand = beam.beam_search_env(pg, pp, jax.random.key(1), env, state, frozen.text_tokens[
        state.info["ep"].index], frozen.text_mask[state.info["ep"].index], Gates.make(),
        width=k, horizon=CFG.cotrl.beam_horizon, samples=CFG.cotrl.beam_samples, carry=carry,
        prev_action=jnp.zeros(7))  # fmt: skip
    np.testing.assert_allclose(out.actions, np.clip(cand.actions[int(out.best)], -1, 1), atol=1e-6)
