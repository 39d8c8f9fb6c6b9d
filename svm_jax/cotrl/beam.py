"""Trajectory proposal by beam search (paper sec. 3.3): K candidate action sequences of horizon T.

From an observation O_t the policy is stepped recurrently (Mamba state / KV cache
carried per candidate). At each depth every one of the K candidates is expanded
into S children (``expand``, vmapped over K): the Gaussian mean (when
``include_mean``) and S - 1 samples from N(mean, std). The K children with the
highest cumulative log-probability under the policy survive (``jax.lax.top_k``
over K * S). At depth 0 all candidates are the same, so only candidate 0 is
expanded (S >= K is required).

Two worlds:
- ``beam_search``: the policy's own imagination; the observation stays O_t, the
  previous action input is the candidate's last action (no simulator).
- ``beam_search_env``: each candidate owns a copy of the MJX env state; the
  surviving children's actions are executed in K batched worlds (one vmapped
  ``env.step`` per depth), so outcomes (success, spatial error) are real physics
  and the next depth sees the new observation.

Actions are stored as sampled (the log-prob refers to them); the env clips to
[-1, 1]. ``sequence_log_prob`` re-scores given action sequences with (possibly
updated) parameters: PPO's pi_theta(a_t | s_t).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from svm_jax.models.fusion import Gates
from svm_jax.models.policy import (  # noqa: F401 (POLICY_OBS: re-exported)
    POLICY_OBS,
    PolicyObs,
    entropy,
    gaussian_log_prob,
    policy_obs,
)


class BeamOut(NamedTuple):
    """K candidates, best first.

    actions [K, T, 7]; log_probs, values, entropies [K, T] (per depth, under the
    searching policy); score [K] = sum of log_probs; obs: PolicyObs [K, T, ...]
    the observation each action was chosen from; world: the final world (env
    states [K, ...] or the fixed observation); carry: final decoder carries [K, ...].
    """

    actions: jax.Array
    log_probs: jax.Array
    values: jax.Array
    entropies: jax.Array
    score: jax.Array
    obs: PolicyObs
    world: Any
    carry: Any


def expand(key: jax.Array, mean: jax.Array, log_std: jax.Array, samples: int, include_mean: bool):
    """One candidate's children: actions [S, 7] and their log-probs [S].

    mean, log_std: [7]. Child 0 is the mean when include_mean, the rest N(mean, std) draws.
    """
    eps = jax.random.normal(key, (samples, mean.shape[-1]), mean.dtype)
    if include_mean:
        eps = eps.at[0].set(0.0)
    actions = mean + jnp.exp(log_std) * eps
    return actions, gaussian_log_prob(mean, log_std, actions)


def floor_log_std(log_std: jax.Array, min_log_std: float | None) -> jax.Array:
    """The exploration policy's log-std: max(log_std, min_log_std) (None = unchanged).

    A behaviour-cloned head can be very sharp (log-std ~ -3 after pretraining);
    searching and updating with a floor keeps candidates distinct and PPO's
    ratios near 1 after an AdamW step. The floor is part of the policy that
    samples and is re-scored, so the surrogate stays on-policy.
    """
    return log_std if min_log_std is None else jnp.maximum(log_std, min_log_std)


def _take(tree: Any, idx: jax.Array) -> Any:
    return jax.tree.map(lambda a: jnp.take(a, idx, axis=0), tree)


def _search(
    graphdef: nnx.GraphDef,
    params: nnx.State,
    key: jax.Array,
    world: Any,
    observe: Callable[[Any], PolicyObs],
    advance: Callable[[Any, jax.Array], Any],
    text_tokens: jax.Array,
    text_mask: jax.Array,
    gates: Gates,
    width: int,
    horizon: int,
    samples: int,
    carry: Any,
    prev_action: jax.Array,
    include_mean: bool,
    min_log_std: float | None,
) -> BeamOut:
    """The beam loop shared by both worlds; world leaves have a leading K axis."""
    if samples < width:
        raise ValueError(f"beam search needs samples ({samples}) >= width ({width})")
    k = width
    tt = jnp.broadcast_to(text_tokens, (k, *text_tokens.shape))
    tm = jnp.broadcast_to(text_mask, (k, *text_mask.shape))

    def depth(c, xs):
        world, carry, prev, score, hist = c
        key, d = xs
        policy = nnx.merge(graphdef, params)
        obs = observe(world)
        carry, out = policy.observe(carry, obs, tt, tm, gates, prev)
        log_std = floor_log_std(out.log_std, min_log_std)
        acts, logp = jax.vmap(expand, in_axes=(0, 0, 0, None, None))(
            jax.random.split(key, k), out.mean, log_std, samples, include_mean
        )  # [K, S, 7], [K, S]
        total = score[:, None] + logp
        total = jnp.where((d == 0) & (jnp.arange(k) > 0)[:, None], -jnp.inf, total)
        best, flat = jax.lax.top_k(total.reshape(-1), k)
        parent, child = flat // samples, flat % samples
        action = acts[parent, child]
        rec = (
            action,
            logp[parent, child],
            out.value[parent],
            entropy(log_std)[parent],
            _take(obs, parent),
        )
        hist = jax.tree.map(lambda h, r: h.at[:, d].set(r), _take(hist, parent), rec)
        world = advance(_take(world, parent), action)
        return (world, _take(carry, parent), action, best, hist), None

    obs0 = observe(world)
    hist0 = (
        jnp.zeros((k, horizon, prev_action.shape[-1]), jnp.float32),
        jnp.zeros((k, horizon), jnp.float32),
        jnp.zeros((k, horizon), jnp.float32),
        jnp.zeros((k, horizon), jnp.float32),
        jax.tree.map(lambda a: jnp.zeros((k, horizon, *a.shape[1:]), a.dtype), obs0),
    )
    c0 = (world, carry, prev_action, jnp.zeros((k,), jnp.float32), hist0)
    xs = (jax.random.split(key, horizon), jnp.arange(horizon))
    (world, carry, _, score, hist), _ = jax.lax.scan(depth, c0, xs)
    actions, log_probs, values, ents, obs = hist
    return BeamOut(actions, log_probs, values, ents, score, obs, world, carry)


def _start(graphdef, params, carry, prev_action, width):
    """(decoder carry copied to K streams, previous action [K, 7])."""
    policy = nnx.merge(graphdef, params)
    carry = policy.init_carry(1) if carry is None else carry
    carry = _take(carry, jnp.zeros((width,), jnp.int32))
    prev = jnp.zeros((7,), jnp.float32) if prev_action is None else prev_action
    return carry, jnp.broadcast_to(prev, (width, 7))


def _broadcast(tree: Any, k: int) -> Any:
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (k, *a.shape)), tree)


def beam_search(
    graphdef: nnx.GraphDef,
    params: nnx.State,
    key: jax.Array,
    obs: Any,
    text_tokens: jax.Array,
    text_mask: jax.Array,
    gates: Gates,
    *,
    width: int,
    horizon: int,
    samples: int,
    carry: Any = None,
    prev_action: jax.Array | None = None,
    include_mean: bool = True,
    min_log_std: float | None = None,
) -> BeamOut:
    """Beam search in the policy's imagination (the observation stays O_t).

    Args:
      graphdef, params: ``nnx.split`` of a ``Policy``.
      key: PRNG key of the samples.
      obs: one observation, Obs-like fields without a batch axis (rgb [H, W, 3], ...).
      text_tokens: [L, d_text]; text_mask: [L] (the frozen instruction encoding).
      gates: Gates of [] arrays.
      width, horizon, samples: K, T, S (static).
      carry: the decoder carry of ONE stream ([1, ...] leaves, ``init_carry(1)``);
        None = a fresh one. prev_action: [7] (None = zeros).
      min_log_std: exploration floor of the log-std (``floor_log_std``); None = none.

    Returns:
      BeamOut with K candidates (best first); world = the fixed observation [K, ...].
    """
    carry, prev = _start(graphdef, params, carry, prev_action, width)
    world = _broadcast(policy_obs(obs), width)
    return _search(
        graphdef, params, key, world, lambda w: w, lambda w, a: w, text_tokens, text_mask,
        gates, width, horizon, samples, carry, prev, include_mean, min_log_std,
    )  # fmt: skip


def beam_search_env(
    graphdef: nnx.GraphDef,
    params: nnx.State,
    key: jax.Array,
    env: Any,
    env_state: Any,
    text_tokens: jax.Array,
    text_mask: jax.Array,
    gates: Gates,
    *,
    width: int,
    horizon: int,
    samples: int,
    carry: Any = None,
    prev_action: jax.Array | None = None,
    include_mean: bool = True,
    min_log_std: float | None = None,
) -> BeamOut:
    """Beam search whose candidates run in K batched MJX worlds (real physics).

    env: a ``TabletopEnv`` with image observations (obs_mode "full"); env_state: ONE
    brax State (no batch axis), copied K times. Other arguments as ``beam_search``.
    BeamOut.world holds the K final env States (metrics: success, spatial_error_cm).
    """
    carry, prev = _start(graphdef, params, carry, prev_action, width)
    world = _broadcast(env_state, width)
    observe = lambda w: policy_obs(w.obs)
    advance = jax.vmap(env.step)
    return _search(
        graphdef, params, key, world, observe, advance, text_tokens, text_mask,
        gates, width, horizon, samples, carry, prev, include_mean, min_log_std,
    )  # fmt: skip


def sequence_log_prob(
    graphdef: nnx.GraphDef,
    params: nnx.State,
    obs: PolicyObs,
    actions: jax.Array,
    text_tokens: jax.Array,
    text_mask: jax.Array,
    gates: Gates,
    carry: Any = None,
    prev_action: jax.Array | None = None,
    min_log_std: float | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Re-score K action sequences with the recurrent policy (teacher forcing).

    obs: PolicyObs [K, T, ...] (BeamOut.obs); actions [K, T, 7]; text as in
    ``beam_search``; carry: ONE stream's carry ([1, ...]) or None; prev_action [7];
    min_log_std: the floor the search used.
    Returns log_probs, values, entropies [K, T] (differentiable in params).
    """
    k, t = actions.shape[:2]
    policy = nnx.merge(graphdef, params)
    carry = policy.init_carry(1) if carry is None else carry
    carry = _take(carry, jnp.zeros((k,), jnp.int32))
    prev = jnp.zeros((7,), jnp.float32) if prev_action is None else prev_action
    tt = jnp.broadcast_to(text_tokens, (k, *text_tokens.shape))
    tm = jnp.broadcast_to(text_mask, (k, *text_mask.shape))

    def body(c, xs):
        carry, prev = c
        o, a = xs
        policy = nnx.merge(graphdef, params)
        carry, out = policy.observe(carry, o, tt, tm, gates, prev)
        log_std = floor_log_std(out.log_std, min_log_std)
        rec = (gaussian_log_prob(out.mean, log_std, a), out.value, entropy(log_std))
        return (carry, a), rec

    time_major = lambda x: jnp.swapaxes(x, 0, 1)
    xs = (jax.tree.map(time_major, obs), time_major(actions))
    _, (logp, value, ent) = jax.lax.scan(body, (carry, jnp.broadcast_to(prev, (k, 7))), xs)
    return time_major(logp), time_major(value), time_major(ent)
