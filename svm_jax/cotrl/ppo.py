"""PPO for CoT-RL (paper eq. 11): GAE, clipped surrogate, value loss, entropy bonus.

    L_RL = E[min(r_t A_t, clip(r_t, 1 - eps, 1 + eps) A_t)],  r_t = pi(a_t|s_t) / pi_old(a_t|s_t)

maximised, so ``clipped_surrogate`` returns its negative. The total loss is
``-L_RL + value_coef * L_V - entropy_coef * H``; the optimiser is AdamW
(3e-4) after global-norm clipping at 1.0 (paper sec. 3.4; ``CotrlConfig``).
Leaf functions are pure, take time-major or any-shaped arrays as documented,
and return ``(loss, metrics)``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from svm_jax.config import CotrlConfig
from svm_jax.models.normalize import decay_mask


def compute_gae(
    rewards: jax.Array,
    values: jax.Array,
    dones: jax.Array,
    bootstrap_value: jax.Array,
    gamma: float,
    lam: float,
) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimation, time-major.

    Args:
      rewards, values, dones: [T, B]; dones[t] = 1 when the episode ended after step t
        (the next value is then not bootstrapped).
      bootstrap_value: [B], V(s_T) after the last step.
      gamma, lam: discount and GAE lambda.

    Returns:
      advantages [T, B] and returns = advantages + values [T, B].
    """
    not_done = 1.0 - dones.astype(jnp.float32)
    next_values = jnp.concatenate([values[1:], bootstrap_value[None]], axis=0)
    deltas = rewards + gamma * next_values * not_done - values

    def body(acc, x):
        delta, nd = x
        acc = delta + gamma * lam * nd * acc
        return acc, acc

    _, adv = jax.lax.scan(body, jnp.zeros_like(bootstrap_value), (deltas, not_done), reverse=True)
    return adv, adv + values


def _mean(x: jax.Array, mask: jax.Array | None) -> jax.Array:
    if mask is None:
        return jnp.mean(x)
    w = mask.astype(jnp.float32)
    return jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)


def clipped_surrogate(
    log_prob: jax.Array,
    old_log_prob: jax.Array,
    advantages: jax.Array,
    clip_eps: float,
    mask: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """-E[min(r A, clip(r, 1-eps, 1+eps) A)] over any shape [...] (masked mean).

    Metrics: policy_loss, clip_fraction (|r - 1| > eps), approx_kl (E[(r-1) - log r]).
    """
    log_ratio = log_prob - old_log_prob
    ratio = jnp.exp(log_ratio)
    surrogate = jnp.minimum(
        ratio * advantages, jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps) * advantages
    )
    loss = -_mean(surrogate, mask)
    metrics = {
        "policy_loss": loss,
        "clip_fraction": _mean((jnp.abs(ratio - 1) > clip_eps).astype(jnp.float32), mask),
        "approx_kl": _mean((ratio - 1) - log_ratio, mask),
    }
    return loss, metrics


def value_loss(
    values: jax.Array, returns: jax.Array, mask: jax.Array | None = None
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """0.5 * E[(V - R)^2] over any shape [...] (masked mean)."""
    loss = 0.5 * _mean(jnp.square(values - returns), mask)
    return loss, {"value_loss": loss}


def normalize_advantages(adv: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """(A - mean) / (std + 1e-8) over all entries (masked)."""
    mean = _mean(adv, mask)
    std = jnp.sqrt(_mean(jnp.square(adv - mean), mask))
    return (adv - mean) / (std + 1e-8)


def group_advantages(rewards: jax.Array, steps: int) -> jax.Array:
    """Group-relative advantages: rewards [B, K] of K candidates per world ->
    (R - mean_K R) / (std_K R + 1e-8) broadcast over each candidate's steps [B, K, T].

    The K candidates of one world share its start, so their mean is the baseline
    a critic would estimate (no value head needed)."""
    mean = jnp.mean(rewards, axis=-1, keepdims=True)
    std = jnp.std(rewards, axis=-1, keepdims=True)
    adv = (rewards - mean) / (std + 1e-8)
    return jnp.broadcast_to(adv[..., None], (*rewards.shape, steps))


class PPOTerms(NamedTuple):
    """What the loss needs, any common shape [...]: new and old log-probs, advantages,
    new values, returns, entropies, and a validity mask."""

    log_prob: jax.Array
    old_log_prob: jax.Array
    advantages: jax.Array
    values: jax.Array
    returns: jax.Array
    entropy: jax.Array
    mask: jax.Array


def ppo_loss(
    terms: PPOTerms, cfg: CotrlConfig, use_value: bool = True
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """-L_RL (eq. 11) + value_coef * L_V - entropy_coef * H; metrics of every term.

    ``use_value`` False drops L_V from the loss (group advantages have no critic);
    it is still reported."""
    pl, pm = clipped_surrogate(
        terms.log_prob, terms.old_log_prob, terms.advantages, cfg.clip_eps, terms.mask
    )
    vl, vm = value_loss(terms.values, terms.returns, terms.mask)
    ent = _mean(terms.entropy, terms.mask)
    loss = pl + (cfg.value_coef if use_value else 0.0) * vl - cfg.entropy_coef * ent
    return loss, {**pm, **vm, "entropy": ent, "loss": loss}


def make_optimizer(cfg: CotrlConfig) -> optax.GradientTransformation:
    """Global-norm clipping (1.0), then AdamW (3e-4): the paper's optimiser. Weight decay
    skips the policy's normalisation statistics (``normalize.decay_mask``)."""
    return optax.chain(
        optax.clip_by_global_norm(cfg.max_grad_norm),
        optax.adamw(cfg.lr, weight_decay=cfg.weight_decay, mask=decay_mask),
    )
