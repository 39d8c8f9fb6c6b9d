"""Inference-time refinement: act with the best of K candidates by CLIPScore.

From the current world, ``beam.beam_search_env`` proposes K candidate action
sequences of horizon T (run in K MJX copies of the world); each is quantized,
summarized and embedded by the frozen phi, and the candidate whose summary is
closest to the instruction (CLIPScore) is chosen. The caller executes its T
actions (receding horizon: search again after them); ``make_refined_rollout`` is
that loop over whole episodes. ``summary_embedding`` is the same path the CoT-RL
reward takes in ``train_step``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from svm_jax.config import Config
from svm_jax.cotrl import beam, reward, summarizer
from svm_jax.cotrl import quantize as q
from svm_jax.env import tabletop
from svm_jax.env.rollout import freeze_metrics
from svm_jax.models.fusion import Gates


def summary_tokens(
    sum_graphdef: nnx.GraphDef,
    sum_params: nnx.State,
    actions: jax.Array,
    cfg: Config,
    world: summarizer.World | None = None,
    valid: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Candidates' actions [N, T, 7] (and their ``summarizer.World`` [N, ...], which a
    ``cotrl.sum_world`` summarizer reads; ``valid`` [N, T]: the steps that were taken,
    all when None) -> the greedy summaries of what the controller executes
    (``tabletop.executed``: no roll or pitch when upright): ids, mask [N, summary_len],
    eos-terminated, as phi reads them."""
    c = cfg.cotrl
    acts = tabletop.executed(actions, cfg.env.upright)
    symbols, lengths, mask = q.quantize_runs(acts, valid, c.quant_deadband)
    toks = summarizer.summarize(
        sum_graphdef, sum_params, symbols, lengths, mask, c.summary_len, world
    )
    return reward.ensure_eos(*summarizer.summary_mask(toks))


def summary_embedding(
    sum_graphdef: nnx.GraphDef,
    sum_params: nnx.State,
    phi_graphdef: nnx.GraphDef,
    phi_params: nnx.State,
    actions: jax.Array,
    cfg: Config,
    world: summarizer.World | None = None,
    valid: jax.Array | None = None,
) -> jax.Array:
    """phi(S) [N, d_proj] of ``summary_tokens``' summaries."""
    ids, smask = summary_tokens(sum_graphdef, sum_params, actions, cfg, world, valid)
    return reward.embed(phi_graphdef, phi_params, ids, smask)


def candidate_world(cfg: Config, objects: Any, index: jax.Array, start: Any, end: Any):
    """The ``summarizer.World`` of candidates that started from observation ``start``
    (leaves [*B, ...]) and ended at ``end`` ([*B, K, ...]) in episodes of bank ``index``
    [*B], flattened to [prod(B) K, ...]; ``objects``: the bank's ``train_step.object_table``
    (``Frozen.objects``; with names for a ``cotrl.sum_pointer`` summarizer). None when the
    summarizer reads symbols only."""
    if not cfg.cotrl.sum_world:
        return None
    if objects is None:
        raise ValueError("cotrl.sum_world: no object table (Frozen.objects is None; "
                         "build it with train_step.object_table(bank))")  # fmt: skip
    pointer = summarizer.points(cfg)
    if pointer and objects.shape[-1] == 3:
        raise ValueError("cotrl.sum_pointer: the object table has no names "
                         "(build it with train_step.object_table(bank, tok))")  # fmt: skip
    k = end.boxes.shape[len(index.shape)]
    table = jnp.broadcast_to(objects[index][..., None, :, :],
                             (*index.shape, k, *objects.shape[1:]))  # fmt: skip
    start = jax.tree.map(lambda a: jnp.expand_dims(a, len(index.shape)), start)
    feats = summarizer.world_features(start, end)
    flat = lambda a: a.reshape(-1, *a.shape[len(index.shape) + 1 :])  # noqa: E731
    names = flat(table[..., 3:]) if pointer else None
    return summarizer.World(flat(table[..., :3]), flat(feats), names)


class Choice(NamedTuple):
    """actions [T, 7] of the chosen candidate; clip_scores [K]; best: its index."""

    actions: jax.Array
    clip_scores: jax.Array
    best: jax.Array


def make_best_of_k(
    cfg: Config,
    env: Any,
    policy_graphdef: nnx.GraphDef,
    sum_graphdef: nnx.GraphDef,
    phi_graphdef: nnx.GraphDef,
):
    """jit(choose(params, frozen, env_state, carry, prev_action, key) -> Choice) for ONE world.

    ``frozen``: a ``train_step.Frozen`` (instruction tables indexed by the episode's
    bank index, summarizer and phi parameters); carry: the policy's decoder carry
    of one stream ([1, ...]); prev_action: [7].
    """
    c = cfg.cotrl
    gates = Gates.make()

    def choose(params, frozen, state, carry, prev_action, key) -> Choice:
        i = state.info["ep"].index
        out = beam.beam_search_env(
            policy_graphdef, params, key, env, state, frozen.text_tokens[i], frozen.text_mask[i],
            gates, width=c.beam_width, horizon=c.beam_horizon, samples=c.beam_samples,
            carry=carry, prev_action=prev_action, min_log_std=c.min_log_std,
        )  # fmt: skip
        world = candidate_world(cfg, frozen.objects, i, state.obs, out.world.obs)
        emb = summary_embedding(sum_graphdef, frozen.sum_params, phi_graphdef, frozen.phi_params,
                                out.actions, cfg, world)  # fmt: skip
        scores = reward.clip_score(emb, frozen.goal_emb[i][None], c.clip_w)
        best = jnp.argmax(scores)
        return Choice(jnp.clip(out.actions[best], -1.0, 1.0), scores, best)

    return jax.jit(choose)


def make_refined_rollout(
    cfg: Config,
    env: Any,
    policy_graphdef: nnx.GraphDef,
    sum_graphdef: nnx.GraphDef,
    phi_graphdef: nnx.GraphDef,
    steps: int,
):
    """jit(run(keys [B], params, frozen, variant) -> (final State, clip_scores [B, P, K])):
    whole episodes acted by best-of-K with a receding horizon. Every ``beam_horizon`` T
    control steps each world searches (``make_best_of_k``) from its current state and
    executes the chosen candidate's T actions in the env; between searches the policy's
    decoder state follows the observations the env returns (the policy's encoder and
    step, its own action unused), so the next search starts from the episode's history.
    P = steps / T searches. Episodes are those of ``rollout.make_rollout`` for the same
    keys (the reset key is the first half of each key), so a plain policy rollout of the
    same keys is the paired baseline; metrics stop changing once an episode is done.
    With one candidate (``beam_width`` 1: the policy's mean) it acts as the policy."""
    from svm_jax.cotrl.beam import policy_obs

    t = cfg.cotrl.beam_horizon
    if steps % t:
        raise ValueError(f"refined rollout: steps {steps} is not a multiple of beam_horizon {t}")
    choose = make_best_of_k(cfg, env, policy_graphdef, sum_graphdef, phi_graphdef)
    gates = Gates.make()

    def one(key, params, frozen, variant):
        k_reset, k_act = jax.random.split(key)
        state = env.reset_in(variant, k_reset)
        policy = nnx.merge(policy_graphdef, params)

        def search(c, k):
            state, dec, prev, alive = c
            choice = choose(params, frozen, state, dec, prev, k)

            def step(c, a):
                state, dec, prev, alive = c
                i = state.info["ep"].index
                obs = jax.tree.map(lambda x: x[None], policy_obs(state.obs))
                dec, _ = policy.observe(dec, obs, frozen.text_tokens[i][None],
                                        frozen.text_mask[i][None], gates, prev[None])  # fmt: skip
                nxt, alive = freeze_metrics(state, env.step(state, a), alive)
                return (nxt, dec, a, alive), None

            c, _ = jax.lax.scan(step, (state, dec, prev, alive), choice.actions)
            return c, choice.clip_scores

        c0 = (state, policy.init_carry(1), jnp.zeros((7,), jnp.float32), jnp.ones(()))
        (state, *_), scores = jax.lax.scan(search, c0, jax.random.split(k_act, steps // t))
        return state, scores

    return jax.jit(jax.vmap(one, in_axes=(0, None, None, None)))
