"""Actors for closed-loop control: the trained policy, the scripted expert, a random one.

Each actor is an ``svm_jax.env.rollout.ActFn`` for ONE environment
(``act(env_state, carry, key) -> (action [7], carry)``) plus its initial carry,
so ``rollout.make_rollout`` vmaps it over worlds and scans it over time.

The policy reads the instruction through a table of frozen text-encoder outputs
(``Instructions``: tokens [N, L, d_text], mask [N, L]) indexed by the episode's
task-bank index, computed once per bank on the host: the frozen encoder runs
once per instruction, not once per control step.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from svm_jax.cotrl import beam
from svm_jax.data.demos import expert_actor  # noqa: F401 (the upper reference row)
from svm_jax.env import rollout
from svm_jax.models.fusion import Gates
from svm_jax.models.policy import ensemble_carry, ensemble_step  # noqa: F401 (the chunk executors)


class TextStack(NamedTuple):
    """The frozen text side of a run: the run's tokenizer (phi's, the summarizer's),
    instruction encoder T, reward encoder phi, and T's own tokenizer (None: ``tok``;
    all-MiniLM-L6-v2 brings its WordPiece one)."""

    tok: Any
    enc_graphdef: nnx.GraphDef
    enc_params: nnx.State
    phi_graphdef: nnx.GraphDef
    phi_params: nnx.State
    enc_tok: Any = None


class Instructions(NamedTuple):
    """Per task-bank entry: encoder tokens [N, L, d_text], mask [N, L], phi(T_goal) [N, d_proj]."""

    tokens: jax.Array
    mask: jax.Array
    goal: jax.Array


def instruction_table(text: TextStack, instructions: list[str], max_len: int) -> Instructions:
    """Encode a bank's instruction texts once (host side, jitted encoders)."""
    from svm_jax.cotrl.train_step import frozen_tables

    return Instructions(
        *frozen_tables(
            text.enc_graphdef, text.enc_params, text.phi_graphdef, text.phi_params,
            text.tok, instructions, max_len, text.enc_tok,
        )
    )  # fmt: skip


def policy_actor(
    graphdef: nnx.GraphDef,
    params: nnx.State,
    table: Instructions,
    gates: Gates | None = None,
) -> tuple[rollout.ActFn, Any]:
    """The policy in its recurrent mode (Mamba state / KV cache carried, O(1) per step).

    The actor takes the Gaussian mean (CoT-RL samples around it, ``cotrl.beam``). With
    ``model.action_chunk`` H > 1 the mean is the temporal ensemble of the last H chunks'
    predictions for the step (``Policy.act``).
    The carry is ((params, table, gates), decoder carry [1, ...], previous action [7],
    the ensemble's buffers (``Policy.init_ensemble(1)``; empty when H = 1)):
    parameters and the instruction table are inputs of the compiled rollout, not
    constants, and the act function is one per graphdef, so another
    checkpoint (a pooled seed) or another bank's table reuses the compiled program.
    """
    gates = Gates.make() if gates is None else gates
    policy = nnx.merge(graphdef, params)
    table = table._replace(goal=jnp.zeros((0,), jnp.float32))  # the policy reads T only
    # committed to one device whatever made them (a fresh init is uncommitted, a restored
    # checkpoint committed): jit keys its executables on it, so the demonstrations' stand-in,
    # DAgger's refit and a loaded checkpoint hit one compiled rollout
    inputs = jax.device_put((params, table, gates), jax.local_devices()[0])
    carry0 = (
        inputs,
        policy.init_carry(1),
        jnp.zeros((7,), jnp.float32),
        policy.init_ensemble(1),
    )
    return _policy_act(graphdef), carry0


_MIXED: dict[tuple, rollout.ActFn] = {}


def mixed_actor(env: Any, graphdef: nnx.GraphDef) -> rollout.ActFn:
    """The policy (``policy_actor``'s act), the scripted expert and random in ONE actor
    (``rollout.mixture``), one per (env config, split, graphdef): the demonstrations
    (beta 1, DART noise), DAgger's rounds (beta ** i) and an evaluation's policy (beta 0),
    expert (beta 1) and random rows all run the rollout compiled once for it
    (``demos.generate``); the carry is ``rollout.mixture_carry(beta, policy_actor(...)[1],
    expert.init(), random, noise)``. The expert reads the env's model, never its bank."""
    key = (env.cfg, env.split, graphdef)
    if key not in _MIXED:
        _MIXED[key] = rollout.mixture(_policy_act(graphdef), expert_actor(env)[0])
    return _MIXED[key]


def stand_in_learner(cfg: Any, n_instructions: int) -> tuple[nnx.GraphDef, Any]:
    """(graphdef, policy carry) of a freshly initialised policy over a zero instruction
    table [n, max_len, width]: the learner's carry of ``mixed_actor`` where it never
    drives (beta 1: the demonstrations, before any text encoder or checkpoint exists),
    of the shapes a trained policy's has, so those rollouts run the same program."""
    from svm_jax.models import build
    from svm_jax.runs import stand_in

    # zeros of the policy's shapes: an eager init runs ~100 small programs, and the
    # values never matter where the learner never drives
    g, params = stand_in(lambda: build(cfg, nnx.Rngs(cfg.seed)))
    t = cfg.text
    table = Instructions(
        jnp.zeros((n_instructions, t.max_len, t.instruction_width), jnp.float32),
        jnp.zeros((n_instructions, t.max_len), jnp.float32),
        jnp.zeros((0,), jnp.float32),
    )
    return g, policy_actor(g, params, table)[1]


@functools.cache
def _policy_act(graphdef: nnx.GraphDef) -> rollout.ActFn:
    def act(state, carry, key):
        del key  # deterministic
        (params, table, gates), dec, prev, ens = carry
        policy = nnx.merge(graphdef, params)
        i = state.info["ep"].index
        obs = jax.tree.map(lambda a: a[None], beam.policy_obs(state.obs))
        a, dec, ens, _ = policy.act(dec, ens, obs, table.tokens[i][None], table.mask[i][None],
                                    gates, prev[None])  # fmt: skip
        return a[0], ((params, table, gates), dec, a[0], ens)

    return act


def random_actor() -> tuple[rollout.ActFn, Any]:
    """Uniform actions in [-1, 1]^7: the lower reference row of the tables."""

    def act(state, carry, key):
        del state
        return jax.random.uniform(key, (7,), jnp.float32, -1.0, 1.0), carry

    return act, jnp.zeros(())


def reference_actor(env: Any) -> tuple[rollout.ActFn, Any, Any]:
    """The expert and the random policy in ONE actor: (act, expert carry0, random carry0).

    The carry holds which of the two acts (0 = expert, 1 = random), so a rollout
    compiled once serves both reference rows (on CPU a compile costs minutes).
    """
    ex_act, ex0 = expert_actor(env)
    rand_act, _ = random_actor()

    def act(state, carry, key):
        which, es = carry
        a_ex, es = ex_act(state, es, key)
        a_rand, _ = rand_act(state, None, key)
        return jnp.where(which == 0, a_ex, a_rand), (which, es)

    return act, (jnp.int32(0), ex0), (jnp.int32(1), ex0)
