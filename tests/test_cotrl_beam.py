"""Beam search on the tiny policy with random inputs (no MJX in the default tests)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from svm_jax.config import get_preset, replace
from svm_jax.cotrl import beam
from svm_jax.models import Gates, build, gaussian_log_prob
from svm_jax.models.testing import fast_rngs, random_obs, random_text

_TINY = get_preset("tiny")
CFG = replace(
    _TINY, model=replace(_TINY.model, vit_depth=1, resnet_blocks=(1, 1, 1, 1), decoder_layers=1)
)
K, T, S = 3, 4, 4


pytestmark = pytest.mark.usefixtures("full_precision_matmuls")


@functools.cache
def _setup():
    graphdef, params = nnx.split(build(CFG, fast_rngs(0)))
    obs = jax.tree.map(lambda a: a[0], random_obs(0, CFG, (1,), n_present=5))
    tokens, mask = random_text(1, CFG, 1)
    return graphdef, params, obs, tokens[0], mask[0]


def _greedy(graphdef, params, obs, tokens, mask):
    """The greedy mean rollout, stepped with the policy's own API (independent of beam.py)."""
    policy = nnx.merge(graphdef, params)
    o = jax.tree.map(lambda a: a[None], beam.policy_obs(obs))

    def body(c, _):
        carry, prev = c
        x = policy.encode(o, tokens[None], mask[None], Gates.make(), prev)
        carry, po = policy.step(carry, x)
        return (carry, po.mean), (po.mean[0], gaussian_log_prob(po.mean, po.log_std, po.mean)[0])

    _, (means, logps) = jax.lax.scan(body, (policy.init_carry(1), jnp.zeros((1, 7))), None, T)
    return means, logps


@functools.cache
def _search():
    """One compile: the search (key 0 and 1), its re-scoring and the greedy reference."""
    graphdef, params, obs, tokens, mask = _setup()

    @jax.jit
    def fn(keys):
        run = lambda key: beam.beam_search(
            graphdef, params, key, obs, tokens, mask, Gates.make(), width=K, horizon=T, samples=S
        )
        both = jax.vmap(run)(keys)  # two keys, one program
        out, other = (jax.tree.map(lambda a, i=i: a[i], both) for i in range(2))
        rescored = beam.sequence_log_prob(
            graphdef, params, out.obs, out.actions, tokens, mask, Gates.make()
        )
        return out, other, rescored, _greedy(graphdef, params, obs, tokens, mask)

    return fn(jax.random.split(jax.random.key(0)))


def test_beam_shapes_order_and_scores():
    out = _search()[0]
    assert out.actions.shape == (K, T, 7) and out.log_probs.shape == (K, T)
    assert out.obs.rgb.shape == (K, T, *_setup()[2].rgb.shape)
    s = np.asarray(out.score)
    assert np.all(np.diff(s) <= 0), s
    np.testing.assert_allclose(s, np.asarray(out.log_probs).sum(1), rtol=1e-5)
    assert len({np.asarray(a).tobytes() for a in out.actions}) == K  # distinct candidates


def test_top_beam_is_the_greedy_mean_rollout():
    """With a state-independent std (zero-init log-std kernel) the mean child always has
    the highest log-prob, so the best beam is the greedy rollout."""
    out, _, _, (means, logps) = _search()
    np.testing.assert_allclose(out.actions[0], means, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(out.log_probs[0], logps, rtol=1e-4, atol=1e-4)


def test_sequence_log_prob_rescoring_matches_the_search():
    out, _, (logp, value, ent), _ = _search()
    np.testing.assert_allclose(logp, out.log_probs, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(value, out.values, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ent, out.entropies, rtol=1e-5)


def test_log_std_floor_is_searched_and_rescored():
    """A floor above the head's log-std (-0.5 at init) sets every step's std; the
    re-scoring with the same floor reproduces the search's log-probs exactly."""
    graphdef, params, obs, tokens, mask = _setup()
    floor = 0.0

    @jax.jit
    def fn(key):
        out = beam.beam_search(
            graphdef, params, key, obs, tokens, mask, Gates.make(),
            width=K, horizon=T, samples=S, min_log_std=floor,
        )  # fmt: skip
        return out, beam.sequence_log_prob(
            graphdef, params, out.obs, out.actions, tokens, mask, Gates.make(), min_log_std=floor
        )

    out, (logp, _, ent) = fn(jax.random.key(0))
    np.testing.assert_allclose(out.entropies, 7 * 0.5 * np.log(2 * np.pi * np.e), rtol=1e-5)
    np.testing.assert_allclose(ent, out.entropies, rtol=1e-5)
    np.testing.assert_allclose(logp, out.log_probs, rtol=1e-4, atol=1e-4)
    free = _search()[0]  # same key, no floor: the floor widened the samples
    spread = lambda o: float(np.std(np.asarray(o.actions[1:] - o.actions[0])))
    assert spread(out) > 1.2 * spread(free)


def test_keys_change_samples_not_the_greedy_beam():
    out, other, _, _ = _search()
    np.testing.assert_allclose(other.actions[0], out.actions[0], rtol=1e-6)
    assert not np.allclose(other.actions[1:], out.actions[1:])


def test_samples_below_width_is_an_error():
    graphdef, params, obs, tokens, mask = _setup()
    with pytest.raises(ValueError, match="samples"):
        beam.beam_search(
            graphdef, params, jax.random.key(0), obs, tokens, mask, Gates.make(),
            width=4, horizon=2, samples=2,
        )  # fmt: skip


@pytest.mark.slow
def test_env_beam_candidates_are_real_physics():
    """K candidates in K batched MJX worlds: each final world equals replaying the
    candidate's actions with env.step (slow: compiles physics + rendering)."""
    from svm_jax.env import tabletop

    env = tabletop.make("seen", task_bank_size=8, image_size=CFG.env.image_size)
    graphdef, params, _, tokens, mask = _setup()

    @jax.jit
    def run(key):
        state = env.reset(key)
        out = beam.beam_search_env(
            graphdef, params, key, env, state, tokens, mask, Gates.make(),
            width=2, horizon=3, samples=2,
        )  # fmt: skip

        def replay(actions):
            final, _ = jax.lax.scan(lambda s, a: (env.step(s, a), None), state, actions)
            return final.obs.proprio

        return out, jax.vmap(replay)(out.actions), beam.policy_obs(state.obs)

    out, replayed, obs0 = run(jax.random.key(0))
    np.testing.assert_allclose(out.world.obs.proprio, replayed, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(out.obs.proprio[:, 0], np.broadcast_to(obs0.proprio, (2, 10)))
    assert out.world.metrics["success"].shape == (2,)
    assert np.all(np.asarray(out.world.info["ep"].steps) == 3)
