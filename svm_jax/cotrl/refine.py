"""Inference-time refinement: act with the best of K candidates by CLIPScore.

From the current world, ``beam.beam_search_env`` proposes K candidate action
sequences of horizon T (run in K MJX copies of the world); each is quantized,
summarized and embedded by the frozen phi, and the candidate whose summary is
closest to the instruction (CLIPScore) is chosen. The caller executes its T
actions (receding horizon: search again after them). ``summary_embedding`` is
the same path the CoT-RL reward takes in ``train_step``.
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
from svm_jax.models.fusion import Gates


def summary_embedding(
    sum_graphdef: nnx.GraphDef,
    sum_params: nnx.State,
    phi_graphdef: nnx.GraphDef,
    phi_params: nnx.State,
    actions: jax.Array,
    cfg: Config,
) -> jax.Array:
    """Candidates' actions [N, T, 7] -> phi(S) [N, d_proj] of their greedy summaries, of
    what the controller executes (``tabletop.executed``: no roll or pitch when upright)."""
    c = cfg.cotrl
    acts = tabletop.executed(actions, cfg.env.upright)
    symbols, lengths, mask = q.quantize_runs(acts, None, c.quant_deadband)
    toks = summarizer.summarize(sum_graphdef, sum_params, symbols, lengths, mask, c.summary_len)
    ids, smask = reward.ensure_eos(*summarizer.summary_mask(toks))
    return reward.embed(phi_graphdef, phi_params, ids, smask)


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
        emb = summary_embedding(sum_graphdef, frozen.sum_params, phi_graphdef, frozen.phi_params,
                                out.actions, cfg)  # fmt: skip
        scores = reward.clip_score(emb, frozen.goal_emb[i][None], c.clip_w)
        best = jnp.argmax(scores)
        return Choice(jnp.clip(out.actions[best], -1.0, 1.0), scores, best)

    return jax.jit(choose)
