"""PPO (eq. 11): GAE and the clipped surrogate against values worked out by hand."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from svm_jax.config import CotrlConfig
from svm_jax.cotrl import ppo


def test_gae_by_hand_with_an_episode_boundary():
    # gamma 0.9, lambda 0.8; the episode ends after step 1 (no bootstrap across it)
    # deltas: 1 + .9*1 - .5 = 1.4;  0 - 1 = -1;  2 + .9*3 - 0 = 4.7
    # adv:    t2 = 4.7;  t1 = -1 (done);  t0 = 1.4 + .72 * (-1) = 0.68
    r = jnp.array([[1.0], [0.0], [2.0]])
    v = jnp.array([[0.5], [1.0], [0.0]])
    d = jnp.array([[0.0], [1.0], [0.0]])
    adv, ret = ppo.compute_gae(r, v, d, jnp.array([3.0]), 0.9, 0.8)
    np.testing.assert_allclose(adv[:, 0], [0.68, -1.0, 4.7], rtol=1e-6)
    np.testing.assert_allclose(ret[:, 0], [1.18, 0.0, 4.7], rtol=1e-6)


def test_gae_matches_float64_loop():
    rng = np.random.default_rng(0)
    t, b, g, lam = 7, 3, 0.97, 0.9
    r, v = rng.normal(size=(t, b)), rng.normal(size=(t, b))
    d, boot = (rng.uniform(size=(t, b)) < 0.2).astype(float), rng.normal(size=b)
    want, acc = np.zeros((t, b)), np.zeros(b)
    for i in reversed(range(t)):
        nv = boot if i == t - 1 else v[i + 1]
        acc = r[i] + g * nv * (1 - d[i]) - v[i] + g * lam * (1 - d[i]) * acc
        want[i] = acc
    adv, ret = ppo.compute_gae(*(jnp.asarray(x, jnp.float32) for x in (r, v, d, boot)), g, lam)
    np.testing.assert_allclose(adv, want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, want + v, rtol=1e-5, atol=1e-5)


def test_clipped_surrogate_by_hand():
    # ratios 1.5, 0.5, 1.1, 0.7; advantages 2, 2, -1, -1; eps 0.2
    # min(rA, clip(r)A): min(3, 2.4)=2.4; min(1, 1.6)=1; min(-1.1, -1.1)=-1.1; min(-.7, -.8)=-.8
    ratio = jnp.array([1.5, 0.5, 1.1, 0.7])
    adv = jnp.array([2.0, 2.0, -1.0, -1.0])
    old = jnp.zeros(4)
    loss, m = ppo.clipped_surrogate(jnp.log(ratio), old, adv, 0.2)
    np.testing.assert_allclose(loss, -(2.4 + 1.0 - 1.1 - 0.8) / 4, rtol=1e-6)
    np.testing.assert_allclose(m["clip_fraction"], 0.75)
    # gradient flows only where the unclipped term is the min: entries 1 and 2, -r A / 4
    grad = jax.grad(lambda lp: ppo.clipped_surrogate(lp, old, adv, 0.2)[0])(jnp.log(ratio))
    np.testing.assert_allclose(grad, [0.0, -0.25, 0.275, 0.0], rtol=1e-6, atol=1e-7)
    # a mask drops entries from the mean
    masked, _ = ppo.clipped_surrogate(jnp.log(ratio), old, adv, 0.2, jnp.array([1, 1, 0, 0]))
    np.testing.assert_allclose(masked, -(2.4 + 1.0) / 2, rtol=1e-6)


def test_ppo_loss_sums_weighted_terms():
    cfg = CotrlConfig(value_coef=0.5, entropy_coef=0.1, clip_eps=0.2)
    one = jnp.ones(2)
    terms = ppo.PPOTerms(
        log_prob=jnp.zeros(2),
        old_log_prob=jnp.zeros(2),
        advantages=jnp.array([1.0, 3.0]),  # ratio 1: surrogate = mean A = 2
        values=jnp.array([0.0, 2.0]),
        returns=jnp.array([2.0, 2.0]),  # 0.5 * mean((V - R)^2) = 0.5 * 2 = 1
        entropy=jnp.array([1.0, 3.0]),  # mean 2
        mask=one,
    )
    loss, m = ppo.ppo_loss(terms, cfg)
    np.testing.assert_allclose(loss, -2.0 + 0.5 * 1.0 - 0.1 * 2.0, rtol=1e-6)
    np.testing.assert_allclose(m["value_loss"], 1.0)
    a = ppo.normalize_advantages(jnp.array([1.0, 3.0]))
    np.testing.assert_allclose(a, [-1.0, 1.0], rtol=1e-5)


def test_optimizer_is_adamw_on_gradients_clipped_to_norm_one():
    cfg = CotrlConfig()
    assert (cfg.lr, cfg.max_grad_norm, cfg.clip_eps) == (3e-4, 1.0, 0.2)
    p = {"w": jnp.array([1.0, -2.0])}
    # two steps: norm 50 (clipped to [0.6, 0.8]) then norm 0.5 (kept); Adam's second
    # update depends on the ratio of the two, so an unclipped optimiser differs
    grads = [jnp.array([30.0, 40.0]), jnp.array([0.3, -0.4])]
    clipped = [jnp.array([0.6, 0.8]), grads[1]]
    ref = ppo.optax.adamw(cfg.lr, weight_decay=cfg.weight_decay)

    def run(tx, gs):
        st, out = tx.init(p), []
        for g in gs:
            u, st = tx.update({"w": g}, st, p)
            out.append(u["w"])
        return out

    got, want, raw = run(ppo.make_optimizer(cfg), grads), run(ref, clipped), run(ref, grads)
    np.testing.assert_allclose(got[1], want[1], rtol=1e-5)
    assert not np.allclose(raw[1], want[1], rtol=1e-3)


def test_group_advantages_by_hand():
    """R = (1, 2, 3, 6): mean 3, population std sqrt(3.5); every step shares its candidate's."""
    r = jnp.array([[1.0, 2.0, 3.0, 6.0], [5.0, 5.0, 5.0, 5.0]])
    adv = np.asarray(ppo.group_advantages(r, 3))
    assert adv.shape == (2, 4, 3)
    s = np.sqrt(3.5)
    np.testing.assert_allclose(adv[0, :, 0], [-2 / s, -1 / s, 0.0, 3 / s], rtol=1e-6)
    np.testing.assert_array_equal(adv[0, :, 0], adv[0, :, 2])
    np.testing.assert_array_equal(adv[1], 0.0)  # equal rewards: no preference
