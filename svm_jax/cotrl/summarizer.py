"""The trajectory Summarizer (paper eqs. 8-9): symbols -> a short past-tense text.

    S_k = Decoder(Enc(a~_1:T))

``Enc`` is a small pre-LN transformer encoder (2 layers; width 256 in the paper
preset) over the merged symbols of ``quantize.quantize_runs``; each run is the
sum of a symbol embedding, a run-length bucket embedding (1-2 / 3-7 / 8+ steps:
the thresholds of ``describe_motion``'s "a little" / "a lot") and a learned
position. Its states are projected to the width of a T5 decoder
(``svm_jax.text``; T5-small sizes in the paper preset, random init unless
``cfg.cotrl.sum_t5_dir`` names a local checkpoint) that cross-attends to them.
The T5 encoder stack is not built for a random init (symbols have their own).

World tokens (``cotrl.sum_world``, on by default). Symbols alone cannot say which
object moved or where it ended, and the reward compares the summary with an
instruction that names both: on the tiny run's demonstrations an actions-only
summarizer wrote "pushed the black cube toward the black cube" for "push the
yellow cube toward the red cube" (CLIPScore 0.63 of 2.5 on successes, 0.50 on
failures; the target descriptions score 2.47). So the encoder also reads one token
per object on the table: its colour, shape and size (``object_ids``, from the
episode's scene, as the instruction names it) plus ``world_features`` of the
trajectory's first and last observation (its image box, its pose relative to every
other object and to the hand, and how those changed). The decoder cross-attends to
runs and objects together.

Pointing (``cotrl.sum_pointer``, on by default): the decoder names an object by pointing
at its token, and the pointer is written out as the object's name (``object_names``,
``expand_pointers``), so it copies names instead of spelling them from the layouts it was
trained on (``research/summarizer_fit.py`` measures that on held-out demonstrations).

Training (eq. 9) is teacher-forced cross-entropy on (demonstration symbols,
description) pairs; ``demo_pairs`` builds them from a demonstration directory:
``language.description(spec, scene)`` for successful episodes; for the others, what
they did to the objects (``cotrl.sum_outcome``: "pushed A toward B" where the object
that moved closed on the one it ended nearest, ``moves``), else
``language.describe_motion`` of the quantized actions.
Decoding is greedy into a fixed buffer (jittable).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from svm_jax.config import Config, TextConfig
from svm_jax.cotrl import quantize as q
from svm_jax.env.spec import SEEN_COLORS, SEEN_SHAPES, SIZES, UNSEEN_COLORS, UNSEEN_SHAPES
from svm_jax.text.api import build_seq2seq
from svm_jax.text.layers import attention, key_mask
from svm_jax.text.t5 import greedy

LENGTH_BUCKETS = (0, 1, 3, 8)
"""Run length n -> bucket = #{b in LENGTH_BUCKETS[1:] : n >= b} (0 = padding)."""


class World(NamedTuple):
    """What the summarizer reads of the world beside the symbols: ids [N, K, 3] int32
    (``object_ids``: colour, shape, size; 0 where no object), feats [N, K, F]
    (``world_features`` of the trajectory's first and last observation) and, for a
    ``cotrl.sum_pointer`` summarizer, names [N, K, NAME_LEN] (``object_names``: the tokens
    a pointer to each object is written as)."""

    ids: jax.Array
    feats: jax.Array
    names: jax.Array | None = None


class SummaryBatch(NamedTuple):
    """Paired data: symbols, lengths, mask [N, S] (runs); targets, target_mask [N, L]
    (tokens); world: the trajectories' ``World`` (None without ``cotrl.sum_world``)."""

    symbols: jax.Array
    lengths: jax.Array
    mask: jax.Array
    targets: jax.Array
    target_mask: jax.Array
    world: World | None = None


COLORS = SEEN_COLORS + UNSEEN_COLORS
SHAPES = SEEN_SHAPES + UNSEEN_SHAPES
WORLD_SCALE = 10.0
"""Metres -> feature units in ``world_features`` (objects lie within ~0.4 m)."""
MOVED_M = 0.003
"""Least mean change (metres) of an object's pose relative to the others for
``world_features`` to name it the mover."""


APPROACH_M = 0.01
"""Least distance (metres) the mover must close on the object it ends nearest for
``demo_texts`` (with ``moved``) to say it pushed the one toward the other."""

NAME_LEN = 8
"""Token slots of one object's referring expression in ``World.names``."""


def points(cfg: Config) -> bool:
    """Whether cfg's summarizer names objects by pointing (``cotrl.sum_pointer``; only a
    summarizer that reads the world, ``cotrl.sum_world``, has object tokens to point at)."""
    return cfg.cotrl.sum_pointer and cfg.cotrl.sum_world


def world_dim(k: int) -> int:
    """F of ``world_features`` for K object slots."""
    return 16 + 8 * k


def object_ids(scenes: Sequence[Sequence[Any]], on_table: np.ndarray) -> np.ndarray:
    """Host side: int32 [N, K, 3] (colour, shape, size; 1-based indices into ``COLORS``,
    ``SHAPES``, ``SIZES``) of each catalogue slot's ``ObjectDesc``; 0 where the slot is
    not on the table (on_table [N, K])."""
    on = np.asarray(on_table, bool)
    out = np.zeros((*on.shape, 3), np.int32)
    for i, sc in enumerate(scenes):
        for k, o in enumerate(sc):
            if on[i, k]:
                out[i, k] = (COLORS.index(o.color) + 1, SHAPES.index(o.shape) + 1,
                             SIZES.index(o.size) + 1)  # fmt: skip
    return out


def object_names(scenes: Sequence[Sequence[Any]], on_table: np.ndarray, tok: Any) -> np.ndarray:
    """Host side: int32 [N, K, NAME_LEN], the tokens (no special tokens, 0-padded) of
    ``language.refer(k, scene)`` for each catalogue slot on the table ("the small red
    cube": the words the texts use); zeros for a slot off the table or one that cannot be
    told apart from another."""
    from svm_jax.env import language

    on = np.asarray(on_table, bool)
    out = np.zeros((*on.shape, NAME_LEN), np.int32)
    cache: dict[str, list[int]] = {}
    for i, sc in enumerate(scenes):
        for k in np.flatnonzero(on[i]):
            try:
                text = language.refer(int(k), tuple(sc))
            except language.LanguageError:
                continue
            if text not in cache:
                cache[text] = tok(text, add_special_tokens=False)["input_ids"]
            t = cache[text]
            if len(t) > NAME_LEN:
                raise ValueError(f"{text!r} is {len(t)} tokens, over NAME_LEN = {NAME_LEN}")
            out[i, k, : len(t)] = t
    return out


def pointer_targets(ids: np.ndarray, names: np.ndarray, vocab: int) -> np.ndarray:
    """Host side: target tokens [N, L] with each object's name (``object_names``
    [N, K, E]) replaced by one pointer token ``vocab + k`` (the longest name that matches
    at a position); the rest shift left and the row is re-padded with 0.
    ``expand_pointers`` undoes it."""
    ids, names = np.asarray(ids), np.asarray(names)
    n, length = ids.shape
    e = names.shape[-1]
    lens = (names != 0).sum(-1)  # [N, K]
    padded = np.pad(ids, ((0, 0), (0, e)))
    win = np.lib.stride_tricks.sliding_window_view(padded, e, axis=1)[:, :length]  # [N, L, E]
    same = win[:, :, None, :] == names[:, None, :, :]  # [N, L, K, E]
    inside = np.arange(e) < lens[:, None, :, None]
    match = np.all(same | ~inside, -1) & (lens[:, None, :] > 0)  # [N, L, K]
    best = np.where(match, lens[:, None, :], 0)
    slot, span = best.argmax(-1), best.max(-1)  # [N, L]
    out = np.zeros_like(ids)
    for i in range(n):
        row, p = [], 0
        while p < length:
            if span[i, p]:
                row.append(vocab + slot[i, p])
                p += span[i, p]
            else:
                row.append(ids[i, p])
                p += 1
        out[i, : len(row)] = row
    return out


def expand_pointers(tokens: jax.Array, names: jax.Array, vocab: int, length: int) -> jax.Array:
    """Jittable: tokens [N, L] whose ids >= vocab point at object ``id - vocab`` -> [N,
    length] with each pointer replaced by that object's name (names [N, K, E], 0-padded),
    cut at ``length``, padded with 0."""
    n, k, e = names.shape
    ptr = tokens >= vocab
    slot = jnp.clip(tokens - vocab, 0, k - 1)
    name = jnp.take_along_axis(names, slot[..., None], axis=1)  # [N, L, E]
    single = jnp.zeros_like(name).at[..., 0].set(tokens)
    piece = jnp.where(ptr[..., None], name, single)
    size = jnp.where(ptr, jnp.sum(name != 0, -1), 1)
    pos = jnp.cumsum(size, -1) - size
    j = jnp.arange(e)
    dest = jnp.where(j < size[..., None], pos[..., None] + j, length)
    rows = jnp.broadcast_to(jnp.arange(n)[:, None, None], dest.shape)
    out = jnp.zeros((n, length), tokens.dtype)
    return out.at[rows, dest].set(piece.astype(tokens.dtype), mode="drop")


def _roles(start: Any, end: Any) -> tuple[jax.Array, ...]:
    """The mover, the object it ends nearest (one-hot [..., K] each, all zero where none)
    and every object's distance to the mover at the end and at the start ([..., K],
    metres), from the observations ``world_features`` reads."""
    k = end.boxes.shape[-2]
    mask = end.box_mask
    # the mover: the object whose pose relative to the others changed most on average
    # (an object it pushed changed against the mover alone; a box also shifts when the
    # arm hides part of it)
    change = jnp.linalg.norm(end.poses[..., :3] - start.poses[..., :3], axis=-1)
    pair = mask[..., :, None] * mask[..., None, :] * (1.0 - jnp.eye(k, dtype=mask.dtype))
    moving = jnp.sum(change * pair, -1) / jnp.maximum(jnp.sum(pair, -1), 1.0)
    moved = jnp.max(moving, -1, keepdims=True) > MOVED_M
    mover = jax.nn.one_hot(jnp.argmax(moving, -1), k, dtype=mask.dtype) * moved

    # poses[m, j, :3]: object j relative to object m; the mover's row gives every distance
    def dist(o: Any) -> jax.Array:
        return jnp.linalg.norm(jnp.einsum("...m,...mjd->...jd", mover, o.poses[..., :3]), axis=-1)

    d_end = dist(end)
    far = jnp.where((mask > 0) & (mover == 0), d_end, jnp.inf)
    nearest = jax.nn.one_hot(jnp.argmin(far, -1), k, dtype=mask.dtype)
    nearest = nearest * jnp.isfinite(jnp.min(far, -1, keepdims=True))
    return mover, nearest, d_end, dist(start)


def moves(start: Any, end: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Host side: what a trajectory did to the objects, from its first and last
    observation (``world_features``' inputs, leading axes [N]): the mover's slot, the
    slot of the object it ended nearest (-1 where none) and how much closer to that
    object it ended than it started (metres; 0 where there is no mover)."""
    mover, nearest, d_end, d_start = jax.device_get(_roles(start, end))
    has = mover.max(-1) > 0
    near = nearest.max(-1) > 0
    m = np.where(has, mover.argmax(-1), -1)
    b = np.where(has & near, nearest.argmax(-1), -1)
    j = np.maximum(b, 0)[:, None]
    gain = np.take_along_axis(d_start, j, -1)[:, 0] - np.take_along_axis(d_end, j, -1)[:, 0]
    return m, b, np.where(b >= 0, gain, 0.0).astype(np.float32)


def world_features(start: Any, end: Any) -> jax.Array:
    """[..., K, F]: per object slot, from two observations with ``boxes`` [..., K, 4],
    ``box_mask`` [..., K], ``poses`` [..., K, K, 4] and ``hand_poses`` [..., K, 4]
    (``tabletop.Obs`` fields): its box at the end and the box's change, its pose
    relative to every other object at the end and that pose's change, its pose relative
    to the hand at the end (metres x ``WORLD_SCALE``), and the trajectory's roles read
    off that geometry: how far its box's centre moved, whether it is the "mover" (its
    pose relative to the others changed most on average, by at least ``MOVED_M``),
    whether it ends nearest the mover, and its distance to the mover at the end. Zero where the object is not seen at the end. ``start``'s
    leading axes broadcast against ``end``'s (one start, K candidate ends)."""
    k = end.boxes.shape[-2]
    mask = end.box_mask
    rows = lambda o: o.poses.reshape(*o.poses.shape[:-3], k, 4 * k)  # noqa: E731
    poses_e, poses_s = WORLD_SCALE * rows(end), WORLD_SCALE * rows(start)
    centre = lambda b: 0.5 * (b[..., :2] + b[..., 2:])  # noqa: E731
    shift = jnp.linalg.norm(centre(end.boxes) - centre(start.boxes), axis=-1) * mask
    mover, nearest, rel_end, _ = _roles(start, end)
    dist = WORLD_SCALE * rel_end
    roles = jnp.stack([10.0 * shift, mover, nearest, dist], -1)
    f = jnp.concatenate([end.boxes, end.boxes - start.boxes, poses_e, poses_e - poses_s,
                         WORLD_SCALE * end.hand_poses, roles], -1)  # fmt: skip
    return f * mask[..., None]


def text_config(cfg: Config) -> TextConfig:
    """The TextConfig of the summarizer's T5 (sizes from cfg.cotrl, vocab from cfg.text)."""
    c = cfg.cotrl
    return dataclasses.replace(
        cfg.text,
        d_model=c.sum_t5_d_model,
        num_layers=0,
        num_decoder_layers=c.sum_t5_layers,
        num_heads=c.sum_t5_heads,
        d_kv=c.sum_t5_d_kv,
        d_ff=c.sum_t5_d_ff,
        t5_dir=c.sum_t5_dir,
    )


def length_bucket(lengths: jax.Array) -> jax.Array:
    """int32 run lengths [...] -> buckets [...] in 0..3."""
    edges = jnp.asarray(LENGTH_BUCKETS[1:], jnp.int32)
    return jnp.sum(lengths[..., None] >= edges, axis=-1).astype(jnp.int32)


class _Block(nnx.Module):
    """x + attn(ln x), then x + mlp(ln x)."""

    def __init__(self, d: int, heads: int, mlp_ratio: int, rngs: nnx.Rngs):
        self.ln1, self.ln2 = nnx.LayerNorm(d, rngs=rngs), nnx.LayerNorm(d, rngs=rngs)
        self.qkv = nnx.Linear(d, 3 * d, rngs=rngs)
        self.out = nnx.Linear(d, d, rngs=rngs)
        self.fc1 = nnx.Linear(d, mlp_ratio * d, rngs=rngs)
        self.fc2 = nnx.Linear(mlp_ratio * d, d, rngs=rngs)
        self.heads = heads

    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        """x: [N, S, d]; mask bool [N, 1, 1, S] -> [N, S, d]."""
        n, s, d = x.shape
        qkv = self.qkv(self.ln1(x)).reshape(n, s, 3, self.heads, d // self.heads)
        h = attention(
            qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2], mask, scale=(d // self.heads) ** -0.5
        )
        x = x + self.out(h.reshape(n, s, d))
        return x + self.fc2(jax.nn.gelu(self.fc1(self.ln2(x))))


class SymbolEncoder(nnx.Module):
    """Enc of eq. 8: runs (symbol, length bucket, position) -> states [N, S, d_out]."""

    def __init__(
        self,
        d: int,
        layers: int,
        heads: int,
        mlp_ratio: int,
        max_runs: int,
        d_out: int,
        world_objects: int = 0,
        *,
        rngs: nnx.Rngs,
    ):
        """world_objects: K object tokens read beside the runs (0 = symbols only)."""
        init = nnx.initializers.normal(0.02)
        self.symbol = nnx.Embed(q.VOCAB_SIZE, d, embedding_init=init, rngs=rngs)
        self.length = nnx.Embed(len(LENGTH_BUCKETS), d, embedding_init=init, rngs=rngs)
        self.position = nnx.Embed(max_runs, d, embedding_init=init, rngs=rngs)
        self.blocks = nnx.List([_Block(d, heads, mlp_ratio, rngs) for _ in range(layers)])
        self.ln = nnx.LayerNorm(d, rngs=rngs)
        self.proj = nnx.Linear(d, d_out, rngs=rngs)
        self.max_runs = max_runs
        unit = nnx.initializers.normal(1.0)  # the scale of the normalized features
        self.world = (
            nnx.Dict(
                color=nnx.Embed(len(COLORS) + 1, d, embedding_init=unit, rngs=rngs),
                shape=nnx.Embed(len(SHAPES) + 1, d, embedding_init=unit, rngs=rngs),
                size=nnx.Embed(len(SIZES) + 1, d, embedding_init=unit, rngs=rngs),
                feats=nnx.Linear(world_dim(world_objects), d, rngs=rngs),
                feats_ln=nnx.LayerNorm(d, rngs=rngs),
                slot=nnx.Embed(world_objects, d, embedding_init=init, rngs=rngs),
            )
            if world_objects
            else None
        )

    def __call__(
        self, symbols: jax.Array, lengths: jax.Array, mask: jax.Array, world: World | None = None
    ) -> tuple[jax.Array, jax.Array]:
        """symbols, lengths, mask: [N, S] with S <= max_runs -> (states [N, S (+ K), d_out],
        their mask): the runs, then one token per object when the encoder reads the world."""
        s = symbols.shape[1]
        x = self.symbol(symbols) + self.length(length_bucket(lengths))
        x = x + self.position(jnp.arange(s))[None]
        if self.world is not None:
            if world is None:
                raise ValueError("this summarizer reads the world (cotrl.sum_world): pass World")
            w, ids = self.world, world.ids
            o = w["color"](ids[..., 0]) + w["shape"](ids[..., 1]) + w["size"](ids[..., 2])
            o = (
                o
                + w["feats_ln"](w["feats"](world.feats))
                + w["slot"](jnp.arange(ids.shape[1]))[None]
            )
            x = jnp.concatenate([x, o], axis=1)
            mask = jnp.concatenate([mask, (ids[..., 0] > 0).astype(mask.dtype)], axis=1)
        att = key_mask(mask)
        for block in self.blocks:
            x = block(x, att)
        return self.proj(self.ln(x)), mask


class Summarizer(nnx.Module):
    """Symbol encoder + T5 text decoder (``self.t5``; its decoder and lm_head are used).

    With ``cotrl.sum_pointer`` the decoder also points: each step's logits are the
    vocabulary's and one per object token (its state against a projection of the
    decoder's, masked where no object is); a pointer step's input is a projection of the
    object's state. ``summarize`` writes each pointer out as the object's name."""

    def __init__(self, cfg: Config, *, rngs: nnx.Rngs):
        c = cfg.cotrl
        self.t5 = build_seq2seq(text_config(cfg), rngs=rngs)
        d_out = self.t5.config.d_model
        self.encoder = SymbolEncoder(
            c.sum_d_model,
            c.sum_layers,
            c.sum_heads,
            c.sum_mlp_ratio,
            c.sum_max_runs,
            d_out,
            cfg.env.max_objects if c.sum_world else 0,
            rngs=rngs,
        )
        self.objects = cfg.env.max_objects
        self.pointer = (
            nnx.Dict(
                query=nnx.Linear(d_out, d_out, rngs=rngs),
                embed=nnx.Linear(d_out, d_out, rngs=rngs),
            )
            if points(cfg)
            else None
        )

    @property
    def vocab(self) -> int:
        """Vocabulary ids; a pointer summarizer's ids vocab + k point at object k."""
        return self.t5.config.vocab_size

    def encode(
        self, symbols: jax.Array, lengths: jax.Array, mask: jax.Array, world: World | None = None
    ) -> tuple[jax.Array, jax.Array]:
        """Runs [N, S] (truncated to max_runs) and the World -> (states [N, S', d_t5],
        mask [N, S']); the last K states are the objects' when the encoder reads the world."""
        m = self.encoder.max_runs
        symbols, lengths, mask = symbols[:, :m], lengths[:, :m], mask[:, :m]
        return self.encoder(symbols, lengths, mask, world)

    def logits(
        self,
        dec_ids: jax.Array,
        enc: jax.Array,
        enc_mask: jax.Array,
        dec_mask: jax.Array | None = None,
    ) -> jax.Array:
        """Decoder inputs [N, L] -> logits [N, L, vocab (+ K pointers)] (float32)."""
        t5 = self.t5
        if self.pointer is None:
            return t5.decode(dec_ids, enc, enc_mask, dec_mask)
        k, vocab = self.objects, self.vocab
        obj, obj_mask = enc[:, -k:], enc_mask[:, -k:]
        ptr = dec_ids >= vocab
        x = t5.shared(jnp.where(ptr, 0, dec_ids))
        slot = jnp.clip(dec_ids - vocab, 0, k - 1)
        xo = self.pointer["embed"](jnp.take_along_axis(obj, slot[..., None], axis=1))
        h = t5.decoder_states(jnp.where(ptr[..., None], xo.astype(x.dtype), x), enc, enc_mask,
                              dec_mask)  # fmt: skip
        point = jnp.einsum("ntd,nkd->ntk", self.pointer["query"](h), obj) * obj.shape[-1] ** -0.5
        point = jnp.where(obj_mask[:, None, :] > 0, point.astype(jnp.float32), -1e9)
        return jnp.concatenate([t5.lm_logits(h), point], -1)

    def __call__(
        self,
        symbols,
        lengths,
        mask,
        dec_ids: jax.Array,
        dec_mask: jax.Array | None = None,
        world: World | None = None,
    ) -> jax.Array:
        """Teacher-forced logits [N, L, vocab (+ K)] for decoder inputs dec_ids [N, L]."""
        enc, enc_mask = self.encode(symbols, lengths, mask, world)
        return self.logits(dec_ids, enc, enc_mask, dec_mask)


def build(cfg: Config, rngs: nnx.Rngs) -> Summarizer:
    return Summarizer(cfg, rngs=rngs)


def shift_right(targets: jax.Array, start_id: int) -> jax.Array:
    """Decoder inputs [N, L]: start token then targets[:, :-1]."""
    start = jnp.full_like(targets[:, :1], start_id)
    return jnp.concatenate([start, targets[:, :-1]], axis=1)


def loss_fn(model: Summarizer, batch: SummaryBatch) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Eq. 9: -sum_t log p(w_t | w_<t, symbols), averaged over real tokens (for the optimiser).

    Metrics: ``loss`` (per token), ``nll_per_text`` (eq. 9's sum, mean over texts),
    ``token_accuracy`` (teacher-forced argmax).
    """
    dec_in = shift_right(batch.targets, model.t5.config.decoder_start_token_id)
    logits = model(batch.symbols, batch.lengths, batch.mask, dec_in, world=batch.world)
    nll = optax.softmax_cross_entropy_with_integer_labels(logits, batch.targets)
    w = batch.target_mask.astype(jnp.float32)
    loss = jnp.sum(nll * w) / jnp.maximum(jnp.sum(w), 1.0)
    acc = jnp.sum((jnp.argmax(logits, -1) == batch.targets) * w) / jnp.maximum(jnp.sum(w), 1.0)
    metrics = {
        "loss": loss,
        "nll_per_text": jnp.mean(jnp.sum(nll * w, axis=1)),
        "token_accuracy": acc,
    }
    return loss, metrics


def make_optimizer(
    lr: float, weight_decay: float = 1e-4, max_grad_norm: float = 1.0
) -> optax.GradientTransformation:
    return optax.chain(
        optax.clip_by_global_norm(max_grad_norm), optax.adamw(lr, weight_decay=weight_decay)
    )


def make_train_step(graphdef: nnx.GraphDef, tx: optax.GradientTransformation):
    """A jitted step(params, opt_state, batch) -> (params, opt_state, metrics)."""

    def step(params: nnx.State, opt_state: Any, batch: SummaryBatch):
        def f(p):
            return loss_fn(nnx.merge(graphdef, p), batch)

        grads, metrics = jax.grad(f, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics

    return jax.jit(step, donate_argnums=(0, 1))


def train_summarizer(
    model: Summarizer,
    data: SummaryBatch,
    *,
    steps: int,
    batch_size: int,
    lr: float = 1e-3,
    seed: int = 0,
) -> tuple[Summarizer, list[dict[str, float]]]:
    """AdamW on eq. 9 over random minibatches of ``data`` (host loop, jitted step).

    Returns the trained model and the per-step metrics (host floats).
    """
    graphdef, params = nnx.split(model)
    tx = make_optimizer(lr)
    opt_state = tx.init(params)
    step = make_train_step(graphdef, tx)
    rng = np.random.default_rng(seed)
    n = data.symbols.shape[0]
    host = jax.tree.map(np.asarray, data)
    history = []
    for _ in range(steps):
        idx = rng.choice(n, size=batch_size, replace=n < batch_size)
        batch = jax.tree.map(lambda a, idx=idx: jnp.asarray(a[idx]), host)
        params, opt_state, metrics = step(params, opt_state, batch)
        history.append(metrics)
    history = [{k: float(v) for k, v in m.items()} for m in jax.device_get(history)]
    return nnx.merge(graphdef, params), history


def summarize(
    graphdef: nnx.GraphDef,
    params: nnx.State,
    symbols: jax.Array,
    lengths: jax.Array,
    mask: jax.Array,
    max_new_tokens: int,
    world: World | None = None,
) -> jax.Array:
    """Greedy S_k (eq. 8): runs [N, S] (and the World) -> int32 tokens
    [N, max_new_tokens + 1] (start token first; a pointer summarizer's pointers written
    out as ``World.names``, the text cut at max_new_tokens)."""
    model = nnx.merge(graphdef, params)
    enc, enc_mask = model.encode(symbols, lengths, mask, world)
    c = model.t5.config
    toks = greedy(
        lambda buf: model.logits(buf, enc, enc_mask),
        enc.shape[0],
        max_new_tokens,
        c.decoder_start_token_id,
        c.pad_token_id,
        c.eos_token_id,
    )
    if model.pointer is None:
        return toks
    if world is None or world.names is None:
        raise ValueError("a cotrl.sum_pointer summarizer writes objects' names: pass World.names")
    words = expand_pointers(toks[:, 1:], world.names, model.vocab, max_new_tokens)
    return jnp.concatenate([toks[:, :1], words], axis=1)


def summary_mask(tokens: jax.Array, eos_id: int = 1) -> jax.Array:
    """Tokens [N, T+1] from ``summarize`` -> (ids [N, T], mask [N, T]) through the first eos.

    The start token is dropped; a row without eos keeps all T tokens.
    """
    ids = tokens[:, 1:]
    after = jnp.cumsum(ids == eos_id, axis=1) - (ids == eos_id)
    return ids, (after == 0).astype(jnp.int32)


def to_batch(
    runs: tuple[np.ndarray, np.ndarray, np.ndarray],
    targets: np.ndarray,
    target_mask: np.ndarray,
    max_runs: int,
    world: World | None = None,
) -> SummaryBatch:
    """Host arrays -> a SummaryBatch with runs cut / padded to max_runs slots."""

    def fit(a):
        a = np.asarray(a)[:, :max_runs]
        return np.pad(a, ((0, 0), (0, max_runs - a.shape[1])))

    s, n, m = (fit(a).astype(np.int32) for a in runs)
    if world is not None:
        names = None if world.names is None else np.asarray(world.names, np.int32)
        world = World(np.asarray(world.ids, np.int32), np.asarray(world.feats, np.float32), names)
    return SummaryBatch(
        s, n, m, np.asarray(targets, np.int32), np.asarray(target_mask, np.int32), world
    )


def demo_texts(
    actions: np.ndarray,
    valid: np.ndarray,
    success: np.ndarray,
    specs: Sequence[Any],
    scenes: Sequence[Any],
    deadband: float = 0.1,
    runs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    moved: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], list[str]]:
    """Runs of each demonstration and its target text.

    actions [N, T, 7], valid [N, T], success [N]; specs / scenes: N ``TaskSpec`` /
    ``ChainSpec`` and scene tuples. Success -> ``description(spec, scene)``. Otherwise,
    without ``moved``: ``describe_motion`` of the per-step primitives, naming the task's
    first object. With ``moved`` (``moves`` of the trajectories: mover, the object it
    ended nearest, metres it closed on it; ``cotrl.sum_outcome``) the text says what the
    trajectory did to the objects: "pushed A toward B" where the mover A ended at least
    ``APPROACH_M`` closer to its nearest object B, else ``describe_motion`` naming the
    mover (or no object where none moved). ``runs``: these actions' runs from an earlier
    call (the same actions in other scenes), not quantized again.
    """
    from svm_jax.env import language
    from svm_jax.env.spec import ChainSpec, TaskSpec

    if runs is None:
        runs = jax.device_get(q.quantize_runs(jnp.asarray(actions), jnp.asarray(valid), deadband))
    texts = []
    for i, (spec, scene) in enumerate(zip(specs, scenes, strict=True)):
        if success[i] > 0:
            texts.append(language.description(spec, scene))
            continue
        symbols = q.expand(*(r[i] for r in runs))
        if moved is None:
            first = spec.tasks[0] if isinstance(spec, ChainSpec) else spec
            texts.append(
                language.describe_motion(symbols, obj=language.refer(first.objects[0], scene))
            )
            continue
        a, b, gain = (int(moved[0][i]), int(moved[1][i]), float(moved[2][i]))
        if a >= 0 and b >= 0 and gain >= APPROACH_M:
            try:
                texts.append(language.description(TaskSpec("push", (a, b)), scene))
                continue
            except language.LanguageError:  # objects the scene cannot tell apart
                pass
        obj = language.refer(a, scene) if a >= 0 else None
        texts.append(language.describe_motion(symbols, obj=obj))
    return runs, texts


class _Seen(NamedTuple):
    """The observation fields ``world_features`` reads."""

    boxes: np.ndarray
    box_mask: np.ndarray
    poses: np.ndarray
    hand_poses: np.ndarray


def seen(data: dict[str, np.ndarray], rows: np.ndarray, t: np.ndarray) -> _Seen:
    """Host side: the observation fields ``world_features`` and ``moves`` read, of
    episodes ``rows`` [M] (``svm_jax.data.demos`` arrays) at steps ``t`` [M]."""
    return _Seen(*(data[f][rows, t] for f in _Seen._fields))


def episode_world(
    data: dict[str, np.ndarray],
    rows: np.ndarray,
    start: np.ndarray,
    end: np.ndarray,
    scenes: Sequence[Sequence[Any]],
    on_table: np.ndarray,
    tok: Any = None,
) -> World:
    """Host side: the ``World`` of recorded windows: episodes ``rows`` [M] of arrays in the
    ``svm_jax.data.demos`` format (per-step ``boxes``, ``box_mask``, ``poses``,
    ``hand_poses``), observed at steps ``start`` and ``end`` [M] (a window's first
    observation and its last); ``scenes`` [M] and ``on_table`` [M, K] are those episodes';
    with ``tok``, the objects' ``object_names`` too."""
    ids = object_ids(scenes, on_table)
    at = lambda t: seen(data, rows, t)  # noqa: E731
    names = None if tok is None else object_names(scenes, on_table, tok)
    return World(ids, np.asarray(world_features(at(start), at(end)), np.float32), names)


def demo_pairs(path: str, deadband: float = 0.1) -> tuple[tuple[np.ndarray, ...], list[str]]:
    """``demo_texts`` of a demonstration directory (the ``svm_jax.data.demos`` format:
    ``episodes.npz`` with actions / valid / success, ``meta.json`` with specs and scenes)."""
    import json
    from pathlib import Path

    from svm_jax.env.spec import ObjectDesc, spec_from_json

    p = Path(path)
    meta = json.loads((p / "meta.json").read_text())
    with np.load(p / "episodes.npz") as z:
        actions, valid, success = z["actions"], z["valid"], z["success"]
    specs = [spec_from_json(s) for s in meta["specs"]]
    scenes = [tuple(ObjectDesc(**o) for o in sc) for sc in meta["scenes"]]
    return demo_texts(actions, valid, success, specs, scenes, deadband)
