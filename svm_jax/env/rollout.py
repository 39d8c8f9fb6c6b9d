"""Batched closed-loop rollouts: ``vmap`` over environments, ``lax.scan`` over time."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State

from svm_jax.env.tabletop import TabletopEnv

ActFn = Callable[[State, Any, jax.Array], tuple[jax.Array, Any]]
"""(env state, actor carry, key) -> (action [7], actor carry), for ONE environment."""


class Trajectory(NamedTuple):
    """Per step, leading axes [B, T]: the observation the action was chosen from,
    the action (a ``Labelled`` of [B, T, ...] arrays when the actor labels), the reward,
    whether the episode was still running (valid), and with the observations the joint
    positions they were taken at (qpos [B, T, nq]: ``TabletopEnv.view`` renders them)."""

    obs: Any
    action: jax.Array
    reward: jax.Array
    valid: jax.Array
    qpos: Any = None


class Labelled(NamedTuple):
    """An actor's output when the action it executes is not the one it records (DAgger):
    executed [7], label [7] (what the trajectory is labelled with) and followed []
    (1.0 where the executed action is the label's)."""

    executed: jax.Array
    label: jax.Array
    followed: jax.Array


def freeze_metrics(state: State, nxt: State, alive: jax.Array) -> tuple[State, jax.Array]:
    """(``nxt`` with ``state``'s metrics once the episode was done, alive after the step):
    a finished episode keeps stepping but its success and error stop changing."""
    frozen = jax.tree.map(lambda a, b: jnp.where(alive > 0, a, b), nxt.metrics, state.metrics)
    nxt = nxt.replace(metrics=frozen)
    return nxt, alive * (1.0 - nxt.done)


def make_rollout(
    env: TabletopEnv,
    act: ActFn,
    steps: int,
    record_obs: bool = True,
    action_noise: float | Sequence[float] = 0.0,
):
    """A jittable ``run(keys [B], carry0, variant=None) -> (final State, Trajectory)``.

    ``action_noise`` > 0 executes the actor's action plus N(0, action_noise^2) on the
    six motion components (the gripper command stays as given) and records the
    actor's own action: noise injection for imitation (DART, Laskey et al. 2017), so a
    feedback expert's labels include its corrections from states just off its path.
    A sequence of 6 stds gives each motion component its own (0 leaves it clean).

    An actor that returns a ``Labelled`` action (``mixture``) has its ``executed``
    action executed and the whole ``Labelled`` recorded.

    ``carry0`` is the actor's initial carry for one environment (broadcast over B);
    ``variant`` a ``tabletop.Variant`` (task bank and observation noise; None = the
    env's own). Both are inputs: a compiled ``run`` serves any carry and variant of
    the same shapes. After an episode is done it keeps stepping, but ``valid`` is
    0 and metrics stop changing (success and completed subtasks never decrease).
    """

    sigma = np.broadcast_to(np.asarray(action_noise, np.float32), (6,))
    sigma = np.concatenate([sigma, np.zeros(1, np.float32)])  # the gripper: never noised

    def one(key: jax.Array, carry0: Any, variant: Any) -> tuple[State, Trajectory]:
        k_reset, k_act = jax.random.split(key)
        state = env.reset_in(variant, k_reset)

        def body(c, k):
            state, carry, alive = c
            action, carry = act(state, carry, k)
            executed = action.executed if isinstance(action, Labelled) else action
            if sigma.any():
                noise = sigma * jax.random.normal(jax.random.fold_in(k, 1), executed.shape)
                executed = jnp.clip(executed + noise, -1.0, 1.0)
            nxt = env.step(state, executed)
            qpos = state.pipeline_state.qpos if record_obs else None
            out = (state.obs if record_obs else None, action, nxt.reward, alive, qpos)
            nxt, alive_next = freeze_metrics(state, nxt, alive)
            return (nxt, carry, alive_next), out

        keys = jax.random.split(k_act, steps)
        (state, _, _), (obs, action, reward, valid, qpos) = jax.lax.scan(
            body, (state, carry0, jnp.ones(())), keys
        )
        return state, Trajectory(obs, action, reward, valid, qpos)

    def run(keys: jax.Array, carry0: Any, variant: Any = None) -> tuple[State, Trajectory]:
        variant = env.variant if variant is None else variant
        return jax.vmap(one, in_axes=(0, None, None))(keys, carry0, variant)

    return run


class MixCarry(NamedTuple):
    """``mixture``'s carry: beta [], the episode's coin [] (< 0 until its first step
    draws it, then in [0, 1)), the learner's and the expert's carries, random [] (1: the
    episode executes uniform random actions instead) and noise [] (the std of the DART
    noise on the expert's executed motions)."""

    beta: jax.Array
    coin: jax.Array
    learner: Any
    expert: Any
    random: jax.Array = jnp.float32(0.0)
    noise: jax.Array = jnp.float32(0.0)


def mixture_carry(
    beta: float | jax.Array, learner0: Any, expert0: Any, random: bool = False,
    noise: float = 0.0,
) -> MixCarry:  # fmt: skip
    """``mixture``'s initial carry for one environment: beta, random and noise are inputs
    of the compiled rollout, so the demonstrations (beta 1 with DART noise), every round
    of DAgger (beta_i = beta ** i) and every row of an evaluation (learner: beta 0,
    expert: beta 1, random) run the same program."""
    f = jnp.float32
    return MixCarry(f(beta), f(-1.0), learner0, expert0, f(float(random)), f(noise))


def mixture(learner: ActFn, expert: ActFn) -> ActFn:
    """DAgger's beta-mixture (Ross et al. 2011) as one actor: both act on every state;
    the episode executes the expert's action with probability beta, else the learner's;
    the expert's action is the label (``Labelled``).

    The coin is tossed once per episode (at its first step, from that step's key), not
    per step: an episode is then driven by one actor throughout, so the learner's
    episodes are its own closed-loop rollouts (their success is the learner's) and its
    recurrent state, previous-action input and chunk ensemble see the history it made.
    beta = 1 executes the expert in every episode, beta = 0 the learner in every one;
    ``random`` executes uniform actions in [-1, 1]^7 (the tables' lower reference).
    ``noise`` > 0 executes the expert's motions plus N(0, noise^2) on the six motion
    components, clipped to [-1, 1], and labels its clean action (DART, as
    ``make_rollout``'s ``action_noise``).
    The carry is a ``MixCarry`` (``mixture_carry``). Where beta >= 1 or random, the
    learner is not run (a ``lax.cond`` on the batch-wide carry fields; its action is
    zeros and its carry unchanged), so the expert's and the random rows cost no policy
    forward pass in the program they share with the learner's.
    """

    def act(state: State, carry: MixCarry, key: jax.Array) -> tuple[Labelled, MixCarry]:
        k_coin, k_learner, k_expert = jax.random.split(key, 3)
        coin = jnp.where(carry.coin < 0, jax.random.uniform(k_coin), carry.coin)
        skip = (carry.beta >= 1.0) | (carry.random > 0)
        a_learner, c_learner = jax.lax.cond(
            skip,
            lambda: (jnp.zeros((7,), jnp.float32), carry.learner),
            lambda: learner(state, carry.learner, k_learner),
        )
        a_expert, c_expert = expert(state, carry.expert, k_expert)
        a_random = jax.random.uniform(jax.random.fold_in(k_coin, 1), (7,), jnp.float32, -1, 1)
        motion = jnp.asarray([1, 1, 1, 1, 1, 1, 0], jnp.float32)  # the gripper: never noised
        noise = carry.noise * motion * jax.random.normal(jax.random.fold_in(k_expert, 1), (7,))
        a_noisy = jnp.where(carry.noise > 0, jnp.clip(a_expert + noise, -1.0, 1.0), a_expert)
        followed = ((coin < carry.beta) & (carry.random <= 0)).astype(jnp.float32)
        executed = jnp.where(followed > 0, a_noisy, a_learner)
        executed = jnp.where(carry.random > 0, a_random, executed)
        out = Labelled(executed, a_expert, followed)
        return out, carry._replace(coin=coin, learner=c_learner, expert=c_expert)

    return act
