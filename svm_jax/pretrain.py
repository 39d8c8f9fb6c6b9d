"""Supervised pretraining on demonstrations (paper eq. 6): MSE with teacher forcing.

The policy sees the demonstration's observations and, as its previous-action
input, the expert's previous action (teacher forcing); the decoder runs in its
parallel form (associative scan / full attention) over the window. The loss is

    L = mean_valid ||mu_theta(o_<=t, a_<t) - a_t||^2  +  w_nll * NLL(a_t; sg(mu), sigma_theta)

The second term (its mean detached, so it does not change eq. 6's fit) sets the
policy's log-std to the spread of its errors, which beam search samples from.
With ``bc_window`` = 0 (the paper preset) each sample is a whole episode, so the
recurrent state at control time has the history it was trained with; ``tiny``
trains on 32-step windows (a window's decoder state starts at zero), which is
4x cheaper per step on a CPU.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh

from svm_jax import sharding
from svm_jax.config import Config
from svm_jax.models.fusion import Gates
from svm_jax.models.normalize import decay_mask
from svm_jax.models.policy import POLICY_OBS, PolicyObs

GROUND_FRAMES = 4
"""Frames of each training window (evenly spaced from its first) whose pointers are also
scored on a grounding instruction of the same scene (``svm_jax.data.grounding``)."""


class Grounding(NamedTuple):
    """Encoded grounding instructions: tokens [N, M, L, d], mask [N, M, L] and the slots
    they name, objects [N, M, POINTERS] (-1: none), for M instructions of each of N
    episodes (per-batch: N = B windows and M = ``GROUND_FRAMES``)."""

    tokens: jax.Array
    mask: jax.Array
    objects: jax.Array


def grounding_table(
    text: Any, meta: dict, per_episode: int, seed: int, style: str, max_len: int,
    length: int | None = None,
):  # fmt: skip
    """The demonstrations' grounding instructions (``svm_jax.data.grounding``), encoded
    once by the frozen instruction encoder and cut to their longest (or ``length``:
    ``trim_text``): a ``Grounding`` over the episodes of ``meta``; None for
    ``per_episode`` 0."""
    from svm_jax.agent import instruction_table
    from svm_jax.data import grounding

    if per_episode <= 0:
        return None
    texts, objects = grounding.instructions(meta, per_episode, seed, style)
    tab = instruction_table(text, texts, max_len)
    n = len(meta["instructions"])
    return trim_text(Grounding(
        tab.tokens.reshape(n, per_episode, *tab.tokens.shape[1:]),
        tab.mask.reshape(n, per_episode, -1),
        jnp.asarray(objects),
    ), length)  # fmt: skip


def trim_text(table: Any, length: int | None = None) -> Any:
    """An instruction table (``agent.Instructions``, tokens [..., L, d], mask [..., L]) or
    a ``Grounding`` cut to its longest instruction's token count, or to ``length`` where
    that is at least as long (so DAgger's refit runs pretraining's compiled step). The
    padding past it is masked everywhere the policy reads text, so this changes no
    output, only the cost of every cross-attention to it (the tiny run's push
    instructions take 10-12 of the 48 slots, [CLS] and [SEP] included)."""
    valid = np.asarray(table.mask).reshape(-1, table.mask.shape[-1]) > 0.5
    n = int(np.flatnonzero(valid.any(0)).max(initial=0)) + 1
    if length is not None and n <= length <= table.mask.shape[-1]:
        n = length
    return table._replace(tokens=table.tokens[..., :n, :], mask=table.mask[..., :n])


class BCBatch(NamedTuple):
    """obs: PolicyObs [B, T, ...]; actions [B, T, 7]; valid [B, T]; text tokens [B, L, d],
    mask [B, L]; objects [B, POINTERS] int32: the slots of the task's objects A and B
    (-1: none to point at; None: no pointer supervision)."""

    obs: PolicyObs
    actions: jax.Array
    valid: jax.Array
    text_tokens: jax.Array
    text_mask: jax.Array
    objects: jax.Array | None = None
    ground: Grounding | None = None
    """Grounding instructions of the window's scene at ``GROUND_FRAMES`` of its frames:
    tokens [B, F, L, d], mask [B, F, L], objects [B, F, POINTERS] (None: none)."""


def stored_obs(fields: dict[str, np.ndarray]) -> PolicyObs:
    """The policy's observation from demonstration arrays as stored (``demos.load``):
    rgb uint8 -> [0, 1], depth float16 -> float32, every field a float32 device array."""
    f = {k: fields[k] for k in POLICY_OBS}
    f["rgb"] = f["rgb"].astype(np.float32) / 255.0
    return PolicyObs(*(jnp.asarray(f[k], jnp.float32) for k in POLICY_OBS))


def to_batch(
    host: dict[str, np.ndarray],
    text_tokens: jax.Array,
    text_mask: jax.Array,
    grounding: Grounding | None = None,
    key: tuple[int, int] = (0, 0),
) -> BCBatch:
    """A ``svm_jax.data.demos.batches`` dict -> BCBatch (rgb uint8 -> [0, 1], depth -> float32).

    ``text_tokens`` / ``text_mask`` are the tables over the demonstration's episodes,
    indexed by ``host["episode"]``; ``grounding`` (``grounding_table``) the episodes'
    grounding instructions, of which each window takes ``GROUND_FRAMES`` drawn by ``key``
    (seed, step): a pure function of the step, as the batch is.
    """
    obs = stored_obs(host)
    e = jnp.asarray(host["episode"])
    objects = host.get("target_objects")
    ground = None
    if grounding is not None:
        m = np.random.default_rng([*key, 7]).integers(
            0, grounding.objects.shape[1], (len(host["episode"]), GROUND_FRAMES)
        )
        sel = (e[:, None], jnp.asarray(m))
        ground = Grounding(grounding.tokens[sel], grounding.mask[sel], grounding.objects[sel])
    return BCBatch(
        obs, jnp.asarray(host["actions"], jnp.float32), jnp.asarray(host["valid"], jnp.float32),
        text_tokens[e], text_mask[e], None if objects is None else jnp.asarray(objects, jnp.int32),
        ground,
    )  # fmt: skip


def bc_loss(
    graphdef: nnx.GraphDef,
    params: nnx.State,
    batch: BCBatch,
    gates: Gates,
    nll_weight: float,
    pointer_weight: float = 0.0,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Eq. 6 (+ the log-std term, + the pointer term) over valid steps; metrics mse, nll,
    loss (and pointer_ce, pointer_acc with ``batch.objects``)."""
    policy = nnx.merge(graphdef, params)
    a = batch.actions
    prev = jnp.concatenate([jnp.zeros_like(a[:, :1]), a[:, :-1]], axis=1)
    x, logits = policy.encode_sequence(
        batch.obs, batch.text_tokens, batch.text_mask, gates, prev, pointers=True
    )
    y = policy.decoder(x)
    out = policy.heads_out(y)
    v = batch.valid
    n = jnp.maximum(v.sum(), 1.0)
    mse = jnp.sum(v[..., None] * (out.mean - a) ** 2) / (n * a.shape[-1])
    log_std = policy.heads_out(jax.lax.stop_gradient(y)).log_std  # the NLL trains the head only
    nll = jnp.sum(v[..., None] * bounded_nll(jax.lax.stop_gradient(out.mean), log_std, a))
    nll = nll / (n * a.shape[-1])
    loss = mse + nll_weight * nll
    metrics = {"mse": mse, "nll": nll}
    if batch.objects is not None:  # which objects the instruction names: cross-entropy
        ce, acc = pointer_loss(logits, batch.objects, v)
        loss = loss + pointer_weight * ce
        metrics |= {"pointer_ce": ce, "pointer_acc": acc}
    if batch.ground is not None:  # the same scenes' other instructions, at a few frames
        ce, acc = _grounding_loss(policy, batch, gates)
        loss = loss + pointer_weight * ce
        metrics |= {"ground_ce": ce, "ground_acc": acc}
    if out.chunk is not None:  # model.action_chunk: the next H - 1 actions, inside the window
        target, mask = chunk_targets(a, v, out.chunk.shape[-2])
        m = jnp.maximum(mask.sum(), 1.0)
        chunk_mse = jnp.sum(mask[..., None] * (out.chunk - target) ** 2) / (m * a.shape[-1])
        loss = loss + chunk_mse
        metrics["chunk_mse"] = chunk_mse
    return loss, {"loss": loss, **metrics}


def _grounding_loss(policy: Any, batch: BCBatch, gates: Gates) -> tuple[jax.Array, jax.Array]:
    """The pointers' cross-entropy and accuracy on the grounding instructions, each at its
    frame of the window (frames 0, T / F, 2 T / F, ...)."""
    g = batch.ground
    b, t = batch.valid.shape
    f = g.objects.shape[1]
    at = jnp.arange(f) * max(t // f, 1)
    flat = lambda a: a.reshape(b * f, *a.shape[2:])
    obs = PolicyObs(*(flat(a[:, at]) for a in batch.obs))
    gates_g = Gates(*(jnp.broadcast_to(x, (b * f,)) for x in gates))
    _, logits = policy.encode(obs, flat(g.tokens), flat(g.mask), gates_g, pointers=True)
    return pointer_loss(logits[:, None], flat(g.objects), flat(batch.valid[:, at])[:, None])


NLL_Z_MAX = 10.0
"""``bounded_nll`` clips the standardised residual here (10 standard deviations)."""


def bounded_nll(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    """Per-component Gaussian NLL [..., A] with the standardised residual clipped at
    +-``NLL_Z_MAX``: its gradient in log-std is bounded, where the exact one grows as z^2.

    An action component the demonstrations never vary (push never turns the hand) has a
    normalisation std of ``normalize.STD_FLOOR`` (0.001), so its log-std sits near the
    floor: 1e-5 in action units. A label off that constant (a DAgger state, where the
    expert turns or opens) then has z ~ 1e4 and the exact NLL ~ 1e8, whose gradient,
    after global-norm clipping, leaves nothing of the MSE's: DAgger's first refit
    steps measured NLL 7.8e7 and a gradient norm of 1.2e8 (1.6 and 8.2 with this bound).
    """
    z = jnp.clip((action - mean) * jnp.exp(-log_std), -NLL_Z_MAX, NLL_Z_MAX)
    return 0.5 * z**2 + log_std + 0.5 * math.log(2 * math.pi)


def pointer_loss(
    logits: jax.Array, objects: jax.Array, valid: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Mean cross-entropy and accuracy of the object pointers over valid steps and the
    pointers with a target. logits [B, T, P, K]; objects [B, P] (-1: no target); valid [B, T]."""
    k = logits.shape[-1]
    has = (objects >= 0)[:, None, :] & (valid > 0)[..., None]  # [B, T, P]
    target = jax.nn.one_hot(jnp.clip(objects, 0, k - 1), k)[:, None]  # [B, 1, P, K]
    ce = -jnp.sum(target * jax.nn.log_softmax(logits, axis=-1), axis=-1)
    hit = jnp.argmax(logits, axis=-1) == jnp.clip(objects, 0, k - 1)[:, None]
    m = jnp.maximum(has.sum(), 1)
    return jnp.sum(jnp.where(has, ce, 0.0)) / m, jnp.sum(has & hit) / m


def chunk_targets(actions: jax.Array, valid: jax.Array, h: int) -> tuple[jax.Array, jax.Array]:
    """The actions of steps t + 1 .. t + h of each window step t: targets [B, T, h, A]
    and their mask [B, T, h] (1 where step t + j is valid and inside the window)."""
    b, t = actions.shape[:2]
    pad_a = jnp.concatenate([actions, jnp.zeros((b, h, actions.shape[2]), actions.dtype)], 1)
    pad_v = jnp.concatenate([valid, jnp.zeros((b, h), valid.dtype)], axis=1)  # h may exceed t
    idx = jnp.arange(t)[:, None] + jnp.arange(1, h + 1)  # [T, h]
    return pad_a[:, idx], pad_v[:, idx]


class EmaState(NamedTuple):
    """``track_ema``'s state: the updates applied so far and the parameters' average."""

    count: jax.Array
    ema: Any


def track_ema(decay: float) -> optax.GradientTransformation:
    """A pass-through transformation whose state is an exponential moving average of the
    parameters after each update (Polyak averaging, as Diffusion Policy and openpi's
    training keep one): ``ema <- ema + (1 - d) * (params + updates - ema)`` with
    ``d = min(decay, (1 + n) / (10 + n))`` after ``n`` updates (TensorFlow's
    ``ExponentialMovingAverage`` warmup), so early averages do not hold the init. The
    last element of a chain: ``updates`` must be the final ones."""

    def init(params):
        # a copy: the step donates params and its state, which must not share buffers
        return EmaState(
            jnp.zeros([], jnp.int32), jax.tree.map(lambda x: jnp.array(x, copy=True), params)
        )

    def update(updates, state, params=None):
        if params is None:
            raise ValueError("track_ema needs params: tx.update(grads, state, params)")
        n = state.count + 1
        d = jnp.minimum(decay, (1.0 + n) / (10.0 + n))
        new = optax.apply_updates(params, updates)
        # e + (1 - d)(p - e): a weight that does not move (the statistics) stays exact
        ema = jax.tree.map(lambda e, p: (e + (1.0 - d) * (p - e)).astype(e.dtype), state.ema, new)
        return updates, EmaState(n, ema)

    return optax.GradientTransformation(init, update)


def make_optimizer(cfg: Config) -> optax.GradientTransformation:
    """AdamW at train.bc_lr with global-norm clipping (cotrl.max_grad_norm); weight
    decay skips the normalisation statistics (no gradient reaches them). With
    ``train.bc_ema`` > 0 the chain's last element keeps the parameters' moving average
    (``track_ema``), which is the policy the phase hands on (``policy_params``).

    The learning rate lives in the optimizer state (``inject_hyperparams``), not
    in the compiled program: runs that differ only in it share one executable
    (and a persistent compilation cache entry).
    """
    parts = [
        optax.clip_by_global_norm(cfg.cotrl.max_grad_norm),
        optax.inject_hyperparams(optax.adamw, static_args=("mask",))(
            learning_rate=cfg.train.bc_lr, weight_decay=cfg.cotrl.weight_decay, mask=decay_mask
        ),
    ]
    if cfg.train.bc_ema > 0:
        parts.append(track_ema(cfg.train.bc_ema))
    return optax.chain(*parts)


def policy_params(state: dict) -> Any:
    """The policy a pretraining or DAgger state ``{"params", "opt"}`` stands for: the
    parameters' moving average when its optimizer keeps one (``train.bc_ema``), else
    the parameters."""
    last = state["opt"][-1]
    return last.ema if isinstance(last, EmaState) else state["params"]


def learning_rate(cfg: Config, i: int, total: int) -> float:
    """The learning rate of step ``i`` (0-based) of ``total`` (``train.bc_schedule``):
    constant ``bc_lr``, or a linear warmup over ``bc_warmup`` steps to ``bc_lr`` and a
    cosine decay to ``bc_lr * bc_lr_end`` at the last step. A function of the step alone,
    so a resumed run sets the rate it would have had."""
    t = cfg.train
    if t.bc_schedule == "constant" or total <= 1:
        return t.bc_lr
    if t.bc_schedule != "cosine":
        raise ValueError(f"train.bc_schedule {t.bc_schedule!r}: expected constant or cosine")
    w = min(t.bc_warmup, total - 1)
    if i < w:
        return t.bc_lr * (i + 1) / (w + 1)
    frac = (i - w) / max(total - 1 - w, 1)
    end = t.bc_lr * t.bc_lr_end
    return end + 0.5 * (t.bc_lr - end) * (1.0 + math.cos(math.pi * min(frac, 1.0)))


def with_learning_rate(opt_state: Any, lr: float) -> Any:
    """``opt_state`` of ``make_optimizer`` with its injected learning rate set to ``lr``,
    placed as the old value was (the compiled step sees the same committed input)."""
    adam = opt_state[1]
    old = adam.hyperparams["learning_rate"]
    new = jax.device_put(jnp.asarray(lr, old.dtype), old.sharding)
    adam = adam._replace(hyperparams={**adam.hyperparams, "learning_rate": new})
    return (opt_state[0], adam, *opt_state[2:])


def bc_update(
    graphdef: nnx.GraphDef,
    tx: optax.GradientTransformation,
    params: nnx.State,
    opt_state: Any,
    batch: BCBatch,
    gates: Gates,
    nll_weight: float,
    pointer_weight: float = 0.0,
) -> tuple[nnx.State, Any, dict[str, jax.Array]]:
    """One AdamW step on ``bc_loss``: (params, opt_state, metrics incl. grad_norm)."""
    loss = lambda p: bc_loss(graphdef, p, batch, gates, nll_weight, pointer_weight)
    grads, m = jax.grad(loss, has_aux=True)(params)
    updates, opt_state = tx.update(grads, opt_state, params)
    m = m | {"grad_norm": optax.global_norm(grads)}
    return optax.apply_updates(params, updates), opt_state, m


def make_bc_step(
    cfg: Config, graphdef: nnx.GraphDef, tx: optax.GradientTransformation, mesh: Mesh | None = None
):
    """jit(step(params, opt_state, batch) -> (params, opt_state, metrics)); donates the state.

    With a ``mesh`` (``svm_jax.sharding.make_mesh``) the batch is split along "data"
    and the state laid out by ``param_shardings``; place the inputs that way
    (``place_params``, ``global_batch``) so every call hits the one executable.
    """
    gates = Gates.make()
    w, pw = cfg.train.bc_nll_weight, cfg.train.bc_pointer_weight

    def step(params: nnx.State, opt_state: Any, batch: BCBatch):
        batch = sharding.constrain_batch(batch, mesh)
        params, opt_state, m = bc_update(graphdef, tx, params, opt_state, batch, gates, w, pw)
        params, opt_state = sharding.constrain_params((params, opt_state), mesh)
        return params, opt_state, m

    return jax.jit(step, donate_argnums=(0, 1))
