"""The composed CoT-RL step: one compile, finite metrics, parameters move (slow: MJX)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from flax import nnx

from svm_jax.config import get_preset, replace
from svm_jax.cotrl import ppo, reward, summarizer, train_step
from svm_jax.env import language
from svm_jax.models import build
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


@pytest.mark.slow
def test_train_step_compiles_once_and_updates_the_policy(tmp_path):
    from svm_jax.env import tabletop

    env = tabletop.make("seen", task_bank_size=4)
    tok = train_tokenizer(language.corpus(), CFG.text.vocab_size, tmp_path / "tok")
    pg, pp = nnx.split(build(CFG, fast_rngs(0)))
    sg, sp = nnx.split(summarizer.build(CFG, fast_rngs(1)))
    fg, fp = nnx.split(reward.build_phi(CFG, fast_rngs(2)))
    tg, tp = nnx.split(build_encoder(CFG.text, "t5", rngs=fast_rngs(3)))
    tables = train_step.frozen_tables(tg, tp, fg, fp, tok, env.bank.instructions, 16)
    frozen = train_step.Frozen(*tables, sp, fp)
    tx = ppo.make_optimizer(CFG.cotrl)
    step = train_step.make_train_step(CFG, env, pg, sg, fg, tx)
    ts = train_step.init_train_state(pp, tx)
    before = jax.tree.map(np.asarray, pp)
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
