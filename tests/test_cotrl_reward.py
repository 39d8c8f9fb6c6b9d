"""Reward (eq. 10): CLIPScore by hand, the task term, and a trained phi that ranks descriptions."""

from __future__ import annotations

import random

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from svm_jax.config import Config, CotrlConfig
from svm_jax.cotrl import reward as rw
from svm_jax.env import language
from svm_jax.models.testing import fast_rngs
from svm_jax.text import encode, train_tokenizer

CFG = Config()
LEN = 32


def test_clip_score_is_w_times_clipped_cosine():
    e = np.array([[3.0, 4.0], [1.0, 0.0], [0.0, 2.0]])
    g = np.array([[4.0, 3.0], [-1.0, 0.0], [0.0, 5.0]])
    # cos: 24/25, -1 (clipped to 0), 1
    np.testing.assert_allclose(rw.clip_score(e, g), [2.5 * 0.96, 0.0, 2.5], rtol=1e-6)
    np.testing.assert_allclose(rw.clip_score(e, g[:1], w=1.0), [0.96, 0.8, 0.6], rtol=1e-6)


def test_task_term_and_weighted_sum():
    succ, err = jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 0.05, 0.10])
    np.testing.assert_allclose(rw.task_term(succ, err, 0.05), [1.0, 0.25, 0.125], rtol=1e-6)
    cfg = CotrlConfig(task_reward_weight=2.0)
    e = jnp.array([[1.0, 0.0]] * 3)
    r, m = rw.reward(e, e, succ, err, cfg)
    np.testing.assert_allclose(r, 2.5 + 2.0 * np.array([1.0, 0.25, 0.125]), rtol=1e-6)
    np.testing.assert_allclose(m["clip_score"], 2.5)


def test_ensure_eos_adds_eos_only_where_missing():
    ids = jnp.array([[5, 6, 1, 0], [5, 6, 7, 8]])
    mask = jnp.array([[1, 1, 1, 0], [1, 1, 1, 1]])
    i2, m2 = rw.ensure_eos(ids, mask)
    np.testing.assert_array_equal(i2, [[5, 6, 1, 0], [5, 6, 7, 1]])
    np.testing.assert_array_equal(m2, mask)


def _hard_sets(n, seed, style):
    """(instruction of ``style``, [true description, 7 descriptions of other specs of the
    same scene]) for held-out scenes / specs."""
    rng, out = random.Random(seed), []
    while len(out) < n:
        scene = rw.random_scene(rng, 4, 5)
        try:
            spec = language.sample_spec(scene, rng)
        except language.LanguageError:
            continue
        true, neg = language.description(spec, scene), []
        for _ in range(40):
            d = language.description(language.sample_spec(scene, rng), scene)
            if d != true and d not in neg:
                neg.append(d)
        if len(neg) >= 7:
            out.append((language.instruction(spec, scene, style, rng), [true] + neg[:7]))
    return out


def _top1(tok, model, sets):
    g, p = nnx.split(model)
    emb = jax.jit(rw.embed, static_argnums=0)
    eq = emb(g, p, *map(jnp.asarray, encode(tok, [s for s, _ in sets], LEN)))
    cands = [c for _, cs in sets for c in cs]
    ed = emb(g, p, *map(jnp.asarray, encode(tok, cands, LEN))).reshape(len(sets), 8, -1)
    return float(jnp.mean(jnp.argmax(jnp.einsum("qd,qcd->qc", eq, ed), -1) == 0))


@pytest.fixture(scope="module")
def tok(tmp_path_factory):
    return train_tokenizer(language.corpus(), CFG.text.vocab_size, tmp_path_factory.mktemp("tok"))


def test_trained_phi_ranks_true_description_for_heldout_paraphrases(tok):
    train = rw.phi_batch(tok, rw.task_texts(1000, seed=0, paraphrases=2), LEN)
    model = rw.build_phi(CFG, fast_rngs(0))
    sets = _hard_sets(48, seed=7, style="train")  # other scenes and specs than training
    before = _top1(tok, model, sets)
    model, hist = rw.train_phi(model, train, steps=60, groups_per_batch=16, lr=2e-3)
    after = _top1(tok, model, sets)
    canon = _top1(tok, model, _hard_sets(48, seed=8, style="canonical"))
    unseen_words = _top1(tok, model, _hard_sets(48, seed=9, style="heldout"))
    print(
        f"phi InfoNCE {hist[0]['loss']:.2f} -> {hist[-1]['loss']:.2f}; top-1 of 8 same-scene "
        f"descriptions: paraphrase {before:.2f} (random init) -> {after:.2f}, canonical "
        f"{canon:.2f}, held-out-vocabulary paraphrase {unseen_words:.2f}"
    )
    assert after > 0.8 and canon > 0.8
    assert after > before + 0.3
