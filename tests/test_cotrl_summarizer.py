"""Summarizer (eqs. 8-9): learns (symbols, description) pairs; greedy decode reproduces them."""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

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
SYMBOLS_ONLY = dataclasses.replace(CFG, cotrl=dataclasses.replace(CFG.cotrl, sum_world=False))
SPELLING = dataclasses.replace(CFG, cotrl=dataclasses.replace(CFG.cotrl, sum_pointer=False))
"""A world summarizer whose decoder spells names from the vocabulary (no pointers)."""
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
    model = sm.build(SYMBOLS_ONLY, fast_rngs(0))  # the paper's summarizer: symbols only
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


def _left_then_pick(n: int):
    """A scene of three objects, a stack task in it and n copies of one motion (three
    steps left, then the gripper closes) -> (scene, spec, actions [n, 5, 7])."""
    scene = (ObjectDesc("red", "cube"), ObjectDesc("blue", "plate"), ObjectDesc("green", "can"))
    acts = np.zeros((n, 5, 7), np.float32)
    acts[:, :, 6] = 1.0
    acts[:, :3, 1] = 1.0  # three steps left
    acts[:, 3:, 6] = -1.0  # then close the gripper
    return scene, TaskSpec("stack", (0, 1)), acts


def test_demo_texts_use_description_for_success_and_motion_otherwise():
    scene, spec, acts = _left_then_pick(2)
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


class _Obs(NamedTuple):
    boxes: np.ndarray
    box_mask: np.ndarray
    poses: np.ndarray
    hand_poses: np.ndarray


def _seen(pos: np.ndarray, on: np.ndarray) -> _Obs:
    """Observation fields of objects at pos [N, K, 3] (boxes from x, y; on [N, K])."""
    boxes = np.concatenate([pos[..., :2], pos[..., :2] + 0.05], -1) * on[..., None]
    d = pos[:, None, :, :] - pos[:, :, None, :]
    poses = (
        np.concatenate([d, np.zeros_like(d[..., :1])], -1)
        * (on[:, :, None] * on[:, None, :])[..., None]
    )
    hand = np.concatenate([pos, np.zeros_like(pos[..., :1])], -1) * on[..., None]
    return _Obs(boxes.astype(np.float32), on.astype(np.float32), poses.astype(np.float32),
                hand.astype(np.float32))  # fmt: skip


def test_world_features_and_object_ids_follow_the_scene():
    k = CFG.env.max_objects
    on = np.zeros((1, k))
    on[0, :2] = 1  # noqa: E702
    pos0 = np.zeros((1, k, 3))
    pos0[0, 1, 0] = 0.1  # noqa: E702
    pos1 = pos0.copy()
    pos1[0, 0, 1] = 0.05  # noqa: E702  object 0 moved 5 cm along y
    f = np.asarray(sm.world_features(_seen(pos0, on), _seen(pos1, on)))
    assert f.shape == (1, k, sm.world_dim(k))
    assert np.all(f[0, 2:] == 0)  # absent slots
    # object 1 relative to object 0 at the end: (0.1, -0.05, 0) m, and its change (0, -0.05, 0)
    np.testing.assert_allclose(f[0, 0, 12:16], [1.0, -0.5, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(f[0, 0, 8 + 4 * k + 4 : 8 + 4 * k + 8], [0, -0.5, 0, 0], atol=1e-6)
    np.testing.assert_allclose(f[0, 0, 4:6], [0.0, 0.05], atol=1e-6)  # its box moved
    scene = (ObjectDesc("red", "cube", "small"), ObjectDesc("pink", "ball", "large"),
             ObjectDesc("blue", "can"))  # fmt: skip
    ids = sm.object_ids([scene], np.array([[1, 1, 0]]))
    assert ids.tolist() == [[[1, 1, 1], [sm.COLORS.index("pink") + 1, sm.SHAPES.index("ball") + 1, 3],
                             [0, 0, 0]]]  # fmt: skip


def test_outcome_texts_say_which_object_closed_on_which():
    """``moves`` against distances computed here from the positions, and the targets
    ``demo_texts`` writes from them (``cotrl.sum_outcome``)."""
    k = CFG.env.max_objects
    on = np.zeros((4, k))
    on[:, :3] = 1  # noqa: E702
    pos0 = np.zeros((4, k, 3))
    pos0[:, 1, 0], pos0[:, 2, 1] = 0.2, 0.2
    pos1 = pos0.copy()
    pos1[0, 0, 0] = 0.12  # row 0: object 0 slides 12 cm toward object 1
    pos1[1, 2, 1] = 0.205  # row 1: object 2 moves 5 mm away from the others
    pos1[3, 0, 0] = 0.12  # row 3: as row 0, and the task was done
    mover, nearest, gain = sm.moves(_seen(pos0, on), _seen(pos1, on))
    assert mover.tolist() == [0, 2, -1, 0] and nearest.tolist() == [1, 0, -1, 1]
    d = lambda p, a, b: np.linalg.norm(p[:, a] - p[:, b], axis=-1)  # noqa: E731
    want = [d(pos0, 0, 1)[0] - d(pos1, 0, 1)[0], d(pos0, 2, 0)[1] - d(pos1, 2, 0)[1], 0.0]
    np.testing.assert_allclose(gain[:3], want, atol=1e-6)
    scene, spec, acts = _left_then_pick(4)
    _, texts = sm.demo_texts(acts, np.ones((4, 5)), np.array([0, 0, 0, 1]), [spec] * 4,
                             [scene] * 4, moved=(mover, nearest, gain))  # fmt: skip
    assert texts == [
        "pushed the red cube toward the blue plate",
        "moved left, picked up the green can then stopped",
        "moved left, picked up an object then stopped",
        language.description(spec, scene),
    ]


def _moved_object_pairs(n: int, seed: int, tok, names: bool = False):
    """n scenes of 3 distinct objects; one is lifted after the same motion; the text
    names it as ``language.refer`` does -> (SummaryBatch, texts)."""
    k = CFG.env.max_objects
    rng = np.random.default_rng(seed)
    colors, shapes = ("red", "blue", "green", "yellow"), ("cube", "can", "mug", "bowl")
    seq = ["move-left"] * 4 + ["pick", "move-up", "move-up"]
    sym = np.asarray([[q.ID[x] for x in seq]] * n, np.int32)
    runs = jax.device_get(q.collapse(sym))
    on = np.zeros((n, k))
    on[:, :3] = 1  # noqa: E702
    pos0 = np.zeros((n, k, 3))
    pos0[:, :3, :2] = rng.uniform(0.0, 0.3, (n, 3, 2))
    moved = rng.integers(0, 3, n)
    pos1 = pos0.copy()
    pos1[np.arange(n), moved, 2] += 0.1  # the one lifted
    scenes, texts = [], []
    combos = [(c, s) for c in colors for s in shapes]
    for i in range(n):
        pick = rng.choice(len(combos), 3, replace=False)
        scenes.append(tuple(ObjectDesc(*combos[j]) for j in pick))
        texts.append(language.describe_motion(seq, obj=language.refer(int(moved[i]), scenes[-1])))
    world = sm.World(sm.object_ids(scenes, on),
                     np.asarray(sm.world_features(_seen(pos0, on), _seen(pos1, on))),
                     sm.object_names(scenes, on, tok) if names else None)  # fmt: skip
    ids, mask = encode(tok, texts, TEXT_LEN)
    if names:
        ids = sm.pointer_targets(ids, world.names, CFG.text.vocab_size)
        mask = (ids != 0).astype(mask.dtype)
    return sm.to_batch(runs, ids, mask, CFG.cotrl.sum_max_runs, world), texts


def _fit_and_summarize(cfg: Config, train: sm.SummaryBatch, test: sm.SummaryBatch, tok):
    """150 steps on ``train``, then greedy summaries of ``test`` -> (graphdef, params,
    decoded texts, training history)."""
    model, hist = sm.train_summarizer(sm.build(cfg, fast_rngs(0)), train, steps=150,
                                      batch_size=16, lr=5e-3)  # fmt: skip
    g, p = nnx.split(model)
    out = jax.jit(sm.summarize, static_argnums=(0, 5))(
        g, p, test.symbols, test.lengths, test.mask, TEXT_LEN, test.world
    )
    return g, p, tok.batch_decode(np.asarray(out[:, 1:]), skip_special_tokens=True), hist


def test_world_tokens_name_the_object_that_moved(tok):
    """The same symbols, different objects moved: only the world tokens can tell the texts
    apart, so the summarizer must read them (a symbols-only one gets at most chance)."""
    n = 32
    data, _ = _moved_object_pairs(n, seed=0, tok=tok)
    g, p, decoded, hist = _fit_and_summarize(SPELLING, data, data, tok)
    want = tok.batch_decode(data.targets, skip_special_tokens=True)
    exact = sum(d == t for d, t in zip(decoded, want, strict=True))
    distinct = len(set(want))
    print(f"world summarizer: {exact}/{n} exact over {distinct} distinct texts, loss "
          f"{hist[0]['loss']:.2f} -> {hist[-1]['loss']:.3f}")  # fmt: skip
    assert distinct >= 8 and exact >= 0.75 * n
    with pytest.raises(ValueError, match="sum_world"):
        sm.summarize(g, p, data.symbols, data.lengths, data.mask, TEXT_LEN)


def test_a_symbols_only_checkpoint_is_refused_by_a_world_summarizer(tmp_path):
    from svm_jax.checkpoint import PhaseCheckpoints
    from svm_jax.runs import TrainingError, load_summarizer

    model = sm.build(SYMBOLS_ONLY, fast_rngs(0))
    PhaseCheckpoints(tmp_path / "ckpt" / "summarizer").save(1, {"params": nnx.state(model)}, {})
    load_summarizer(tmp_path, SYMBOLS_ONLY)  # its own config restores
    with pytest.raises(TrainingError, match="sum_world=True"):
        load_summarizer(tmp_path, CFG)


def test_pointer_targets_round_trip_through_expand_pointers(tok):
    k = CFG.env.max_objects
    scenes = [
        (ObjectDesc("red", "cube", "small"), ObjectDesc("red", "cube", "large"),
         ObjectDesc("blue", "mug")),
        (ObjectDesc("green", "can"), ObjectDesc("yellow", "bowl"), ObjectDesc("red", "cube")),
    ]  # fmt: skip
    on = np.zeros((2, k))
    on[:, :3] = 1
    texts = [
        language.description(TaskSpec("stack", (0, 1)), scenes[0]),
        language.describe_motion(["pick", "move-up", "place"], obj=language.refer(1, scenes[1]))
        + " near " + language.refer(2, scenes[1]),
    ]  # fmt: skip
    names = sm.object_names(scenes, on, tok)
    assert names[0, 3:].sum() == 0  # off the table: no name
    ids, _ = encode(tok, texts, TEXT_LEN)
    ptr = sm.pointer_targets(ids, names, CFG.text.vocab_size)
    assert (ptr >= CFG.text.vocab_size).sum(1).tolist() == [2, 2]
    assert ptr[0][ptr[0] >= CFG.text.vocab_size].tolist() == [
        CFG.text.vocab_size + s for s in (0, 1)
    ]
    back = jax.jit(sm.expand_pointers, static_argnums=(2, 3))(ptr, names, CFG.text.vocab_size,
                                                              TEXT_LEN)  # fmt: skip
    np.testing.assert_array_equal(np.asarray(back), ids)


def test_pointer_summarizer_names_the_moved_object_in_new_scenes(tok):
    """Trained on 48 scenes, it writes the moved object's name in 32 scenes it has not
    seen (the names are copied from the object tokens, not spelled from memory)."""
    train, _ = _moved_object_pairs(48, seed=0, tok=tok, names=True)
    test, want = _moved_object_pairs(32, seed=1, tok=tok, names=True)
    g, p, decoded, hist = _fit_and_summarize(CFG, train, test, tok)
    want = tok.batch_decode(encode(tok, want, TEXT_LEN)[0], skip_special_tokens=True)
    exact = sum(d == t for d, t in zip(decoded, want, strict=True))
    print(f"pointer summarizer: {exact}/32 new scenes exact, loss "
          f"{hist[0]['loss']:.2f} -> {hist[-1]['loss']:.3f}; e.g. {decoded[0]!r}")  # fmt: skip
    assert exact >= 0.75 * 32
    with pytest.raises(ValueError, match="World.names"):
        sm.summarize(g, p, test.symbols, test.lengths, test.mask, TEXT_LEN,
                     test.world._replace(names=None))  # fmt: skip
