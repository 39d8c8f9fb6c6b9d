"""The CoT-RL reward (paper eq. 10): CLIPScore of a summary against the goal, plus a task term.

    R_k = clip_w * max(cos(phi(S_k), phi(T_goal)), 0)            CLIPScore (Hessel et al.)
        + task_reward_weight * task_term(success, spatial_error)  (0 by default)

phi is a frozen CLIP-style text encoder (``svm_jax.text``'s
``CLIPTextModelWithProjection``). No pretrained CLIP can be downloaded here, so
by default phi is trained in the framework (``train_phi``) on the task language
with a multi-positive InfoNCE loss: the canonical instruction, train-style
paraphrases and the past-tense description of one task spec in one scene are
positives of each other, every text of the other specs in the batch a negative.
Then it is frozen. ``cfg.text.clip_dir`` loads a local CLIP checkpoint instead
(``build_phi``).

Task term (documented, weighted separately, raw values in the metrics):
``task_term = 0.5 * success + 0.5 * 2 ** (-spatial_error / spatial_error_scale)``,
in [0, 1]: half for success, half for metric precision (the error part is 0.5
at zero error and halves every ``spatial_error_scale`` metres).
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from svm_jax.config import Config, CotrlConfig
from svm_jax.text.api import build_encoder, normalized_embedding


def cosine(a: jax.Array, b: jax.Array) -> jax.Array:
    """Cosine similarity over the last axis (broadcasting): [..., d], [..., d] -> [...]."""
    na = jnp.linalg.norm(a, axis=-1)
    nb = jnp.linalg.norm(b, axis=-1)
    return jnp.sum(a * b, axis=-1) / jnp.maximum(na * nb, 1e-8)


def clip_score(emb: jax.Array, goal_emb: jax.Array, w: float = 2.5) -> jax.Array:
    """CLIPScore: w * max(cos(emb, goal_emb), 0) over the last axis. [..., d] -> [...]."""
    return w * jnp.maximum(cosine(emb, goal_emb), 0.0)


def task_term(success: jax.Array, spatial_error: jax.Array, scale: float = 0.05) -> jax.Array:
    """0.5 * success + 0.5 * 2^(-error / scale): success [...] in {0, 1}, error [...] metres."""
    return 0.5 * success.astype(jnp.float32) + 0.5 * jnp.exp2(-spatial_error / scale)


def reward(
    summary_emb: jax.Array,
    goal_emb: jax.Array,
    success: jax.Array,
    spatial_error: jax.Array,
    cfg: CotrlConfig,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """R [...] = CLIPScore + task_reward_weight * task_term; metrics hold the raw terms."""
    score = clip_score(summary_emb, goal_emb, cfg.clip_w)
    task = task_term(success, spatial_error, cfg.spatial_error_scale)
    r = score + cfg.task_reward_weight * task
    return r, {"clip_score": score, "task_term": task, "reward": r}


def ensure_eos(ids: jax.Array, mask: jax.Array, eos_id: int = 1) -> tuple[jax.Array, jax.Array]:
    """Jittable: rows of ids [N, L] with no eos get one in the last slot (CLIP pools at eos)."""
    has = jnp.any((ids == eos_id) & (mask > 0), axis=1)
    last = jnp.arange(ids.shape[1]) == ids.shape[1] - 1
    fix = ~has[:, None] & last[None]
    return jnp.where(fix, eos_id, ids), jnp.where(fix, 1, mask)


# --------------------------------------------------------------------------- phi


def build_phi(cfg: Config, rngs: nnx.Rngs) -> nnx.Module:
    """The CLIP-style text encoder: ``cfg.text.clip_dir`` when set, else random (train it)."""
    return build_encoder(cfg.text, "clip", rngs=rngs)


def embed(graphdef: nnx.GraphDef, params: nnx.State, ids: jax.Array, mask: jax.Array) -> jax.Array:
    """phi: ids, mask [N, L] -> unit embeddings [N, d_proj]. Params are not differentiated."""
    return normalized_embedding(graphdef, jax.lax.stop_gradient(params), ids, mask)


class PhiBatch(NamedTuple):
    """Groups of positives: ids, mask [G, P, L] (P texts of one task spec)."""

    ids: jax.Array
    mask: jax.Array


def info_nce(emb: jax.Array, temperature: float) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Multi-positive InfoNCE (SupCon-style) over emb [G, P, d] (unit rows).

    Every text is an anchor; its positives are the other P-1 texts of its group,
    its candidates every other text of the batch. Loss = mean over anchors and
    positives of -log softmax. Metric ``top1``: an anchor's nearest other text
    is a positive.
    """
    g, p, d = emb.shape
    x = emb.reshape(g * p, d)
    logits = x @ x.T / temperature
    group = jnp.repeat(jnp.arange(g), p)
    eye = jnp.eye(g * p, dtype=bool)
    pos = (group[:, None] == group[None, :]) & ~eye
    logits = jnp.where(eye, -1e9, logits)
    logp = jax.nn.log_softmax(logits, axis=-1)
    loss = -jnp.sum(jnp.where(pos, logp, 0.0)) / jnp.sum(pos)
    top1 = jnp.mean(pos[jnp.arange(g * p), jnp.argmax(logits, axis=-1)])
    return loss, {"loss": loss, "top1": top1}


def train_phi(
    model: nnx.Module,
    data: PhiBatch,
    *,
    steps: int,
    groups_per_batch: int,
    lr: float = 1e-3,
    temperature: float = 0.07,
    seed: int = 0,
) -> tuple[nnx.Module, list[dict[str, float]]]:
    """Train phi on groups of positives with ``info_nce`` (AdamW, jitted step, host loop)."""
    graphdef, params = nnx.split(model)
    tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(lr, weight_decay=1e-4))
    opt_state = tx.init(params)

    def loss_fn(params, batch: PhiBatch):
        g, p, n_len = batch.ids.shape
        e = normalized_embedding(
            graphdef, params, batch.ids.reshape(g * p, n_len), batch.mask.reshape(g * p, n_len)
        )
        return info_nce(e.reshape(g, p, -1), temperature)

    @jax.jit
    def step(params, opt_state, batch):
        grads, metrics = jax.grad(loss_fn, has_aux=True)(params, batch)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics

    rng = np.random.default_rng(seed)
    host = jax.tree.map(np.asarray, data)
    n = host.ids.shape[0]
    history = []
    for _ in range(steps):
        idx = rng.choice(n, size=groups_per_batch, replace=False)
        batch = jax.tree.map(lambda a, idx=idx: jnp.asarray(a[idx]), host)
        params, opt_state, metrics = step(params, opt_state, batch)
        history.append(metrics)
    history = [{k: float(v) for k, v in m.items()} for m in jax.device_get(history)]
    return nnx.merge(graphdef, params), history


# --------------------------------------------------------------------------- task-language data


def random_scene(
    rng: random.Random, n_min: int = 3, n_max: int = 5, colors=None, shapes=None
) -> tuple:
    """A random scene (ObjectDesc tuple) of seen colours / shapes; at least one cube."""
    from svm_jax.env import spec as spec_lib

    colors = colors or spec_lib.SEEN_COLORS
    shapes = shapes or spec_lib.SEEN_SHAPES
    n = rng.randint(n_min, n_max)
    objs = [spec_lib.ObjectDesc(rng.choice(colors), "cube", rng.choice(spec_lib.SIZES))]
    for _ in range(n - 1):
        objs.append(
            spec_lib.ObjectDesc(rng.choice(colors), rng.choice(shapes), rng.choice(spec_lib.SIZES))
        )
    return tuple(objs)


def task_texts(
    n_specs: int,
    seed: int,
    paraphrases: int = 1,
    style: str = "train",
) -> list[dict[str, Any]]:
    """n_specs random (scene, spec) texts: canonical instruction, ``paraphrases``
    instructions of ``style`` and the description. Dicts with keys
    instruction, paraphrases (list), description, scene, spec."""
    from svm_jax.env import language

    rng = random.Random(seed)
    out = []
    while len(out) < n_specs:
        scene = random_scene(rng)
        try:
            spec = language.sample_spec(scene, rng)
        except language.LanguageError:
            continue
        out.append(
            {
                "instruction": language.instruction(spec, scene),
                "paraphrases": [
                    language.instruction(spec, scene, style, rng) for _ in range(paraphrases)
                ],
                "description": language.description(spec, scene),
                "scene": scene,
                "spec": spec,
            }
        )
    return out


def phi_batch(tok: Any, items: Sequence[dict[str, Any]], max_len: int) -> PhiBatch:
    """Groups [instruction, *paraphrases, description] tokenized: ids, mask [G, P, L]."""
    from svm_jax.text import encode

    groups = [[it["instruction"], *it["paraphrases"], it["description"]] for it in items]
    p = len(groups[0])
    ids, mask = encode(tok, [t for g in groups for t in g], max_len)
    return PhiBatch(ids.reshape(len(groups), p, max_len), mask.reshape(len(groups), p, max_len))
