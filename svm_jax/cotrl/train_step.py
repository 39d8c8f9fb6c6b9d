"""One CoT-RL update as ONE compiled program (a sketch; see ``make_train_step``).

    rollout -> beam search -> quantize -> summarize -> reward -> PPO update

1. B worlds are reset and the policy drives them for ``rollout_steps`` (``Policy.act``,
   as in evaluation) to an observation O_t, carrying its decoder state.
2. From each O_t, ``beam.beam_search_env`` proposes K candidates of horizon T,
   executed in K batched MJX copies of that world.
3. ``quantize.quantize_runs`` turns each candidate into merged symbols.
4. The frozen Summarizer writes S_k greedily; the frozen phi embeds it.
5. R_k = CLIPScore(phi(S_k), phi(T_goal)) (+ the weighted task term from the
   candidate world's success and spatial error).
6. Each candidate is a T-step episode with the terminal reward R_k; GAE gives
   advantages from the policy's values; ``ppo_epochs`` AdamW steps on the
   clipped surrogate re-score the candidates with ``beam.sequence_log_prob``.

Frozen text lives in ``Frozen``: per task-bank entry the instruction encoding T
for the policy ([N, L, d_text], from the frozen instruction encoder) and
phi(T_goal) ([N, d_proj]), both computed once on the host (``frozen_tables``)
and indexed by the episode's bank index inside the step.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh

from svm_jax import sharding
from svm_jax.config import Config
from svm_jax.cotrl import beam, ppo, refine, reward
from svm_jax.models.fusion import Gates


class TrainState(NamedTuple):
    params: nnx.State
    opt_state: Any
    step: jax.Array


class Frozen(NamedTuple):
    """Frozen inputs: text tables [N_bank, ...], the summarizer / phi parameters and, for
    a ``cotrl.sum_world`` summarizer, each bank entry's objects [N_bank, K, 3]
    (``object_table``; with the objects' names, [N_bank, K, 3 + NAME_LEN])."""

    text_tokens: jax.Array
    text_mask: jax.Array
    goal_emb: jax.Array
    sum_params: nnx.State
    phi_params: nnx.State
    objects: jax.Array | None = None


def object_table(bank: Any, tok: Any = None) -> jax.Array:
    """int32 [N_bank, K, 3]: ``summarizer.object_ids`` of a task bank's scenes; with
    ``tok``, [N_bank, K, 3 + NAME_LEN]: their ``summarizer.object_names`` follow."""
    from svm_jax.cotrl.summarizer import object_ids, object_names

    ids = object_ids(bank.scenes, bank.on_table)
    if tok is not None:
        ids = np.concatenate([ids, object_names(bank.scenes, bank.on_table, tok)], -1)
    return jnp.asarray(ids)


def make_frozen(
    table: Any, bank: Any, sum_params: nnx.State, phi_params: nnx.State, tok: Any = None
) -> Frozen:
    """The Frozen inputs of a task bank: ``table`` its instruction tables (tokens, mask,
    goal: ``agent.Instructions`` or ``frozen_tables``' tuple), its ``object_table`` (with
    the objects' names when ``tok`` is given: a ``cotrl.sum_pointer`` summarizer needs
    them)."""
    tokens, mask, goal = table
    return Frozen(tokens, mask, goal, sum_params, phi_params, object_table(bank, tok))


def frozen_tables(
    text_graphdef: nnx.GraphDef,
    text_params: nnx.State,
    phi_graphdef: nnx.GraphDef,
    phi_params: nnx.State,
    tok: Any,
    instructions: list[str],
    max_len: int,
    text_tok: Any = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Host side: T tokens [N, L, d], mask [N, L] and phi goal embeddings [N, d_proj].

    ``tok`` tokenizes for phi, ``text_tok`` for T (None: ``tok``); the mask is T's.
    Each distinct text is encoded once, in chunks of ``ENCODE_CHUNK`` cut to the longest
    text's tokens (rounded up to 8, so tables of any size share a few programs); token
    states past a text's end are zeros (the mask hides them wherever they are read).
    """
    from svm_jax.text import encode

    uniq, inverse = np.unique(np.asarray(instructions, dtype=object), return_inverse=True)
    uniq = [str(u) for u in uniq]
    ids, mask = encode(tok, uniq, max_len)
    goal = _chunked(_phi_embed, phi_graphdef, phi_params, ids, mask)
    if text_tok is not None:
        ids, mask = encode(text_tok, uniq, max_len)
    tokens = _chunked(_text_states, text_graphdef, text_params, ids, mask)
    mask = np.asarray(mask, np.float32)
    tokens = jnp.pad(tokens, ((0, 0), (0, max_len - tokens.shape[1]), (0, 0)))
    tokens = tokens * mask[..., None]  # zeros past each text's end
    take = jnp.asarray(inverse.reshape(-1))
    return tokens[take], jnp.asarray(mask)[take], goal[take]


ENCODE_CHUNK = 256
"""Texts per call of a frozen encoder in ``frozen_tables``."""


@functools.partial(jax.jit, static_argnums=0)
def _phi_embed(graphdef, params, ids, mask):
    return reward.embed(graphdef, params, ids, mask)


@functools.partial(jax.jit, static_argnums=0)
def _text_states(graphdef, params, ids, mask):
    from svm_jax.text.api import encode_text

    return encode_text(graphdef, params, ids, mask)[0]


def _chunked(fn, graphdef, params, ids, mask) -> jax.Array:
    """fn over [N, L] token ids in chunks of ENCODE_CHUNK rows (or the power of 2 that holds
    N), cut to the longest row's length (a multiple of 8); rows padded with empty texts,
    cut off again."""
    ids, mask = np.asarray(ids), np.asarray(mask)
    n = ids.shape[0]
    used = int(np.flatnonzero(mask.any(0)).max(initial=0)) + 1
    length = min(ids.shape[1], -(-used // 8) * 8)
    step = min(ENCODE_CHUNK, 1 << max(n - 1, 0).bit_length())  # a power of 2 >= n, or the chunk
    rows = -(-n // step) * step
    pad = lambda a: np.pad(a[:, :length], ((0, rows - n), (0, 0)))  # noqa: E731
    ids, mask = pad(ids), pad(mask)
    if rows > n:  # empty padding texts keep one real token (attention needs one key)
        mask[n:, 0] = 1
    out = [fn(graphdef, params, jnp.asarray(ids[i : i + step]), jnp.asarray(mask[i : i + step]))
           for i in range(0, rows, step)]  # fmt: skip
    return jnp.concatenate(out)[:n]


def make_train_step(*args, **kwargs):
    """A jitted ``train_step(ts, frozen, key) -> (ts, metrics)``; the config is static.

    Arguments as ``make_steps``.
    """
    return make_steps(*args, **kwargs)[0]


def make_steps(*args, **kwargs):
    """(jit(train_step), jit(score_step)); arguments as ``make_gated_steps``.

    ``train_step(ts, frozen, key) -> (ts, metrics)``: the whole CoT-RL update.
    ``score_step(params, frozen, key) -> metrics``: its rollout, beam search and
    reward only (no update), for measuring a policy's mean CLIPScore on fixed keys.
    Both run the full model (``Gates.make()``); ``make_gated_steps`` takes the gates
    as an input (the ablation sweep vmaps it over variants).
    """
    train, score = make_gated_steps(*args, **kwargs)
    full = Gates.make()
    train_step = lambda ts, frozen, key: train(ts, frozen, key, full)
    score_step = lambda params, frozen, key: score(params, frozen, key, full)
    return jax.jit(train_step, donate_argnums=(0,)), jax.jit(score_step)


def make_candidate_step(
    cfg: Config,
    env: Any,
    policy_graphdef: nnx.GraphDef,
    sum_graphdef: nnx.GraphDef,
    phi_graphdef: nnx.GraphDef,
):
    """jit(candidate_step(params, frozen, key) -> dict of arrays): the train step's reset,
    prefix, beam search and reward (``make_steps``' worlds for the same key), per
    candidate, for measuring what the reward tracks. Keys: actions [B, K, T, 7];
    clip_score, reward, task_term, success, spatial_error_cm, subtasks [B, K] (the
    candidate's world after its T steps); start_error_cm, bank_index [B] (the world the
    beam search started from)."""
    *_, candidates = _gated_fns(cfg, env, policy_graphdef, sum_graphdef, phi_graphdef, None)
    full = Gates.make()

    def candidate_step(params, frozen: Frozen, key: jax.Array) -> dict[str, jax.Array]:
        out, _, r_metrics, start = candidates(params, frozen, key, full)
        m = out.world.metrics
        return {"actions": out.actions, **r_metrics,
                **{f: m[f] for f in ("success", "spatial_error_cm", "subtasks")},
                "start_error_cm": start.metrics["spatial_error_cm"],
                "bank_index": start.info["ep"].index}  # fmt: skip

    return jax.jit(candidate_step)


def make_gated_steps(
    cfg: Config,
    env: Any,
    policy_graphdef: nnx.GraphDef,
    sum_graphdef: nnx.GraphDef,
    phi_graphdef: nnx.GraphDef,
    tx: optax.GradientTransformation,
    mesh: Mesh | None = None,
):
    """The pure, unjitted (train_step(ts, frozen, key, gates), score_step(params, frozen,
    key, gates)) behind ``make_steps``: the policy runs with ablation ``gates`` (Gates
    of [] arrays) in the rollout, the beam search and PPO's re-scoring.

    With a ``mesh`` (``svm_jax.sharding.make_mesh``) the B worlds, their rollouts
    and candidates are split along "data" (B keys are split globally, then sharded,
    so each device / host resets and simulates only its slice of the same worlds
    one device would), the state is laid out by ``param_shardings`` and XLA reduces
    the gradients. Place ``ts`` with ``place_params`` and ``frozen`` / ``key`` with
    ``place_replicated``, so every call hits the one executable.
    """
    train_step, score_step, _ = _gated_fns(
        cfg, env, policy_graphdef, sum_graphdef, phi_graphdef, tx, mesh
    )
    return train_step, score_step


def _gated_fns(cfg, env, policy_graphdef, sum_graphdef, phi_graphdef, tx, mesh=None):
    """(train_step, score_step, candidates) of ``make_gated_steps``; ``candidates(params,
    frozen, key, gates) -> (beam out, rewards [B, K], reward metrics, start states [B])``."""
    c = cfg.cotrl
    b, k, t = c.num_envs, c.beam_width, c.beam_horizon

    def prefix(params, states, tt, tm, gates):
        """Policy-driven rollout of rollout_steps in B worlds -> (states, carry [B..], prev)."""
        policy = nnx.merge(policy_graphdef, params)

        def body(cr, _):
            states, carry, prev, ens = cr
            a, carry, ens, _ = policy.act(carry, ens, beam.policy_obs(states.obs), tt, tm,
                                          gates, prev)  # fmt: skip
            return (jax.vmap(env.step)(states, a), carry, a, ens), None

        c0 = (states, policy.init_carry(b), jnp.zeros((b, 7), jnp.float32))
        if c.rollout_steps == 0:  # no second copy of the physics step in the program
            return c0
        (states, carry, prev, _), _ = jax.lax.scan(body, (*c0, policy.init_ensemble(b)), None,
                                                   c.rollout_steps)  # fmt: skip
        return states, carry, prev

    def propose(params, key, states, tt, tm, carry, prev, gates):
        one = lambda kk, s, x, m, cr, p: beam.beam_search_env(
            policy_graphdef, params, kk, env, s, x, m, gates,
            width=k, horizon=t, samples=c.beam_samples,
            carry=jax.tree.map(lambda a: a[None], cr), prev_action=p, min_log_std=c.min_log_std,
        )  # fmt: skip
        return jax.vmap(one)(jax.random.split(key, b), states, tt, tm, carry, prev)

    def score(frozen, out, goal, states):
        """Rewards [B, K] and their raw terms (candidates of B worlds ``states``)."""
        actions = out.actions.reshape(b * k, t, -1)
        idx = states.info["ep"].index
        world = refine.candidate_world(cfg, frozen.objects, idx, states.obs, out.world.obs)
        emb = refine.summary_embedding(
            sum_graphdef, frozen.sum_params, phi_graphdef, frozen.phi_params, actions, cfg, world
        ).reshape(b, k, -1)
        m = out.world.metrics
        return reward.reward(emb, goal[:, None], m["success"], m["spatial_error_cm"] / 100.0, c)

    def advantages(out, r):
        """Advantages and returns [B, K, T] (``cotrl.advantage``; see CotrlConfig)."""
        if c.advantage == "group":
            return ppo.group_advantages(r, t), jnp.broadcast_to(r[..., None], (b, k, t))
        tm_ = lambda a: jnp.moveaxis(a.reshape(b * k, t), 1, 0)  # [T, B*K]
        rewards = jnp.zeros((t, b * k)).at[-1].set(r.reshape(-1))
        dones = jnp.zeros((t, b * k)).at[-1].set(1.0)
        adv, ret = ppo.compute_gae(
            rewards, tm_(out.values), dones, jnp.zeros((b * k,)), c.gamma, c.gae_lambda
        )
        back = lambda a: jnp.moveaxis(a, 0, 1).reshape(b, k, t)
        return back(adv), back(ret)

    def loss_fn(params, out, adv, ret, tt, tm, carry, prev, gates):
        one = lambda o, a, x, m, cr, p: beam.sequence_log_prob(
            policy_graphdef, params, o, a, x, m, gates, jax.tree.map(lambda v: v[None], cr), p,
            c.min_log_std,
        )  # fmt: skip
        logp, value, ent = jax.vmap(one)(out.obs, out.actions, tt, tm, carry, prev)
        if c.advantage == "gae":
            adv = ppo.normalize_advantages(adv)
        terms = ppo.PPOTerms(logp, out.log_probs, adv, value, ret, ent, jnp.ones_like(logp))
        return ppo.ppo_loss(terms, c, use_value=c.advantage == "gae")

    def candidates(params, frozen: Frozen, key: jax.Array, gates: Gates):
        """Reset B worlds, run the prefix, propose K candidates each and score them."""
        k_reset, k_beam = jax.random.split(key)
        keys = sharding.constrain_batch(jax.random.split(k_reset, b), mesh)
        states = sharding.constrain_batch(jax.vmap(env.reset)(keys), mesh)
        idx = states.info["ep"].index
        tt, tm, goal = frozen.text_tokens[idx], frozen.text_mask[idx], frozen.goal_emb[idx]
        states, carry, prev = prefix(params, states, tt, tm, gates)
        out = jax.lax.stop_gradient(propose(params, k_beam, states, tt, tm, carry, prev, gates))
        out = sharding.constrain_batch(out, mesh)
        r, r_metrics = score(frozen, out, goal, states)
        return out, r, r_metrics, (tt, tm, carry, prev, gates), states

    def score_step(params, frozen: Frozen, key: jax.Array, gates: Gates) -> dict[str, jax.Array]:
        """The step's reward metrics without the update (same keys -> same worlds)."""
        out, _, r_metrics, _, _ = candidates(params, frozen, key, gates)
        m = {name: jnp.mean(v) for name, v in r_metrics.items()}
        return m | {"success": jnp.mean(out.world.metrics["success"])}

    def train_step(ts: TrainState, frozen: Frozen, key: jax.Array, gates: Gates):
        out, r, r_metrics, inputs, _ = candidates(ts.params, frozen, key, gates)
        adv, ret = advantages(out, r)

        def epoch(cr, _):
            params, opt_state = cr
            grads, m = jax.grad(loss_fn, has_aux=True)(params, out, adv, ret, *inputs)
            updates, opt_state = tx.update(grads, opt_state, params)
            m = m | {"grad_norm": optax.global_norm(grads)}
            return (optax.apply_updates(params, updates), opt_state), m

        (params, opt_state), m = jax.lax.scan(epoch, (ts.params, ts.opt_state), None, c.ppo_epochs)
        params, opt_state = sharding.constrain_params((params, opt_state), mesh)
        metrics = jax.tree.map(lambda v: v[-1], m) | {
            name: jnp.mean(v) for name, v in r_metrics.items()
        }
        metrics["success"] = jnp.mean(out.world.metrics["success"])
        return TrainState(params, opt_state, ts.step + 1), metrics

    def candidates_of(params, frozen: Frozen, key: jax.Array, gates: Gates):
        out, r, r_metrics, _, states = candidates(params, frozen, key, gates)
        return out, r, r_metrics, states

    return train_step, score_step, candidates_of


def init_train_state(params: nnx.State, tx: optax.GradientTransformation) -> TrainState:
    return TrainState(params, tx.init(params), jnp.zeros((), jnp.int32))
