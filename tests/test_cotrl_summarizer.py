"""Summarizer (eqs. 8-9): learns (symbols, description) pairs; greedy decode reproduces them."""

from __future__ import annotations

import time

import jax
import numpy as np
import pytest
from flax import nnx

from svm_jax.config import Config
from svm_jax.cotrl import quantize as q
from svm_jax.cotrl import summarizer as sm
from svm_jax.env import language
from svm_jax.env.spec import ObjectDesc, TaskSpec
from svm_jax.models.testing import fast_rngs
from svm_jax.text import encode, train_tokenizer

CFG = Config()
TEXT_LEN = 24


@pytest.fixture(scope="module")
def tok(tmp_path_factory):
    return train_tokenizer(language.corpus(), CFG.text.vocab_size, tmp_path_factory.mktemp("tok"))


def _synthetic_pairs(n: int, seed: int):
    """n random primitive sequences (a few runs each) and their describe_motion texts."""
    rng = np.random.default_rng(seed)
    moves = [p for p in q.PRIMITIVES if "-" in p]
    steps, texts = [], []
    for _ in range(n):
        seq = []
        for _ in range(rng.integers(1, 4)):
            seq += [str(rng.choice(moves))] * int(rng.choice([1, 4, 9]))
        if rng.uniform() < 0.5:
            seq += ["pick", "move-up", "move-up", "move-up"]
        steps.append(seq)
        texts.append(language.describe_motion(seq, obj="the red cube"))
    t = max(len(s) for s in steps)
    ids = np.zeros((n, t), np.int32)
    for i, s in enumerate(steps):
        ids[i, : len(s)] = [q.ID[x] for x in s]
    runs = jax.device_get(q.collapse(ids))
    return runs, texts


def test_summarizer_learns_pairs_and_decodes_a_training_description(tok):
    runs, texts = _synthetic_pairs(16, seed=0)
    ids, mask = encode(tok, texts, TEXT_LEN)
    data = sm.to_batch(runs, ids, mask, CFG.cotrl.sum_max_runs)
    model = sm.build(CFG, fast_rngs(0))
    t0 = time.time()
    model, hist = sm.train_summarizer(model, data, steps=60, batch_size=16, lr=5e-3)
    first, last = hist[0]["loss"], np.mean([h["loss"] for h in hist[-5:]])
    print(f"summarizer loss {first:.3f} -> {last:.4f} in 60 steps ({time.time() - t0:.1f}s)")
    assert last < 0.1 * first

    graphdef, params = nnx.split(model)
    out = jax.jit(sm.summarize, static_argnums=(0, 5))(
        graphdef, params, data.symbols, data.lengths, data.mask, TEXT_LEN
    )
    decoded = tok.batch_decode(np.asarray(out[:, 1:]), skip_special_tokens=True)
    want = tok.batch_decode(ids, skip_special_tokens=True)  # the tokenizer's spacing
    exact = sum(d == t for d, t in zip(decoded, want, strict=True))
    print(f"greedy decode: {exact}/16 training descriptions exact; e.g. {decoded[0]!r}")
    assert exact >= 12
    ids_out, m_out = sm.summary_mask(out)
    assert ids_out.shape == (16, TEXT_LEN) and int(m_out[0].sum()) == int(mask[0].sum())


def test_demo_texts_use_description_for_success_and_motion_otherwise():
    scene = (ObjectDesc("red", "cube"), ObjectDesc("blue", "plate"), ObjectDesc("green", "can"))
    spec = TaskSpec("stack", (0, 1))
    acts = np.zeros((2, 5, 7), np.float32)
    acts[:, :, 6] = 1.0
    acts[:, :3, 1] = 1.0  # three steps left
    acts[:, 3:, 6] = -1.0  # then close the gripper
    runs, texts = sm.demo_texts(acts, np.ones((2, 5)), np.array([1, 0]), [spec] * 2, [scene] * 2)
    assert texts[0] == language.description(spec, scene)
    assert texts[1] == "moved left, picked up the red cube then stopped"
    assert q.names(runs[0][1], runs[2][1]) == ["move-left", "pick", "stay"]


def test_length_buckets_follow_describe_motion_thresholds():
    b = sm.length_bucket(np.array([0, 1, 2, 3, 7, 8, 20]))
    np.testing.assert_array_equal(b, [0, 1, 1, 2, 2, 3, 3])


def test_demo_pairs_reads_the_demonstration_format(tmp_path):
    import json

    scene = (ObjectDesc("red", "cube"), ObjectDesc("blue", "cube"), ObjectDesc("white", "bowl"))
    spec = TaskSpec("inside", (0, 2))
    acts = np.zeros((2, 5, 7), np.float32)
    acts[..., 6] = 1.0
    acts[1, :, 2] = -1.0  # the failed episode only moves down
    np.savez(
        tmp_path / "episodes.npz", actions=acts, valid=np.ones((2, 5)), success=np.array([1.0, 0.0])
    )
    meta = {"specs": [spec.to_json()] * 2, "scenes": [[o.__dict__ for o in scene]] * 2}
    (tmp_path / "meta.json").write_text(json.dumps(meta))
    runs, texts = sm.demo_pairs(str(tmp_path))
    assert texts == [language.description(spec, scene), "moved down"]
    assert runs[0].shape == (2, 5)
