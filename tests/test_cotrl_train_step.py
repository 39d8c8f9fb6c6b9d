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
from svm_jax.text import build_encoder, instruction_tokenizer, train_tokenizer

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
    tg, tp = nnx.split(build_encoder(CFG.text, rngs=fast_rngs(3)))  # the default, MiniLM
    text_tok = instruction_tokenizer(CFG.text)
    tables = train_step.frozen_tables(tg, tp, fg, fp, tok, env.bank.instructions, 16, text_tok)
    frozen = train_step.make_frozen(tables, env.bank, sp, fp, tok)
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


@pytest.mark.slow
def test_cotrl_sweep_is_one_program_and_a_slot_equals_its_train_steps_alone(parts):
    """``sweep.make_cotrl``: two models with different gates fine-tune in one compiled
    program (none more on new keys); slot 1 equals running its gated train_steps alone."""
    from svm_jax import sweep

    env, pg, pp, sg, fg, frozen = parts
    steps, p1 = 2, nnx.split(build(CFG, fast_rngs(7)))[1]
    params = sweep.stack([pp, p1])
    gates = sweep.stack([Gates.make(), Gates.make(use_depth=0.0)])
    run = sweep.make_cotrl(CFG, env, pg, sg, fg, steps)
    keys = jnp.stack([jax.random.key(3), jax.random.key(4)])
    with sweep.CompileCounter() as cc:
        out, metrics = jax.block_until_ready(run(params, gates, frozen, keys))
    assert cc.count == 1 and metrics["clip_score"].shape == (2, steps)
    new_keys = jax.block_until_ready(keys[::-1])  # outside the counter: slicing compiles too
    with sweep.CompileCounter() as cc2:
        jax.block_until_ready(run(params, gates, frozen, new_keys))
    assert cc2.count == 0

    tx = ppo.make_optimizer(CFG.cotrl)
    update, _ = train_step.make_gated_steps(CFG, env, pg, sg, fg, tx)
    ts = train_step.init_train_state(p1, tx)
    alone = jax.jit(update)
    for i in range(steps):
        ts, m = alone(ts, frozen, jax.random.fold_in(keys[1], i), Gates.make(use_depth=0.0))
        np.testing.assert_allclose(metrics["clip_score"][1, i], m["clip_score"], rtol=1e-4)
    got = jax.tree.map(lambda a: np.asarray(a[1]), out)
    diff = jax.tree.map(lambda a, b: float(np.abs(a - np.asarray(b)).max()), got, ts.params)
    assert max(jax.tree.leaves(diff)) < 1e-3, diff
    moved = jax.tree.map(lambda a, b: float(np.abs(a - np.asarray(b)).max()), got, p1)
    assert max(jax.tree.leaves(moved)) > 1e-6


@pytest.mark.slow
def test_candidate_step_gives_the_score_steps_worlds_per_candidate(parts):
    env, pg, pp, sg, fg, frozen = parts
    c = CFG.cotrl
    _, score = train_step.make_steps(CFG, env, pg, sg, fg, ppo.make_optimizer(c))
    cand = train_step.make_candidate_step(CFG, env, pg, sg, fg)
    key = jax.random.key(3)
    m, s = jax.device_get(cand(pp, frozen, key)), jax.device_get(score(pp, frozen, key))
    b, k = c.num_envs, c.beam_width
    assert m["actions"].shape == (b, k, c.beam_horizon, 7)
    for f in ("clip_score", "reward", "success", "spatial_error_cm"):
        assert m[f].shape == (b, k), f
    for f in ("clip_score", "reward", "success"):
        np.testing.assert_allclose(m[f].mean(), s[f], rtol=1e-5, err_msg=f)
    assert m["start_error_cm"].shape == (b,) and np.all(np.isfinite(m["start_error_cm"]))
    assert np.all((m["bank_index"] >= 0) & (m["bank_index"] < len(env.bank)))


@pytest.mark.slow
def test_the_refined_rollout_with_one_candidate_acts_as_the_policy(parts):
    """``refine.make_refined_rollout`` with K = 1 (the mean candidate: beam search keeps
    the most probable child) executes what the policy alone does on the same episodes:
    searches every T steps, the decoder state following the env's observations."""
    from svm_jax import agent
    from svm_jax.env import rollout

    env, pg, pp, sg, fg, frozen = parts
    one = replace(CFG, cotrl=replace(CFG.cotrl, beam_width=1))
    steps, keys = 6, jax.random.split(jax.random.key(5), 2)
    run = refine.make_refined_rollout(one, env, pg, sg, fg, steps)
    final, scores = jax.device_get(run(keys, pp, frozen, env.variant))
    assert scores.shape == (2, steps // CFG.cotrl.beam_horizon, 1)
    table = agent.Instructions(frozen.text_tokens, frozen.text_mask, frozen.goal_emb)
    act, carry0 = agent.policy_actor(pg, pp, table)
    plain, _ = jax.device_get(jax.jit(rollout.make_rollout(env, act, steps, False))(keys, carry0))
    np.testing.assert_array_equal(final.info["ep"].index, plain.info["ep"].index)
    np.testing.assert_allclose(final.pipeline_state.qpos, plain.pipeline_state.qpos, atol=1e-4)
    for m in ("success", "spatial_error_cm"):
        np.testing.assert_allclose(final.metrics[m], plain.metrics[m], atol=1e-3)
    with pytest.raises(ValueError, match="beam_horizon"):
        refine.make_refined_rollout(one, env, pg, sg, fg, steps + 1)
