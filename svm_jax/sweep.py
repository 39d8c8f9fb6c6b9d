"""Sweeps in one compile: pretraining and closed-loop evaluation over (gates x seeds).

The purejaxrl pattern: ``make_pretrain(cfg, graphdef)`` returns a pure
``train(key, gates, demos) -> (params, metrics)`` (a ``lax.scan`` of eq. 6 BC
steps whose batches are drawn inside the program from ``fold_in(key, step)``
over device-resident demonstrations), so

    sweep = jax.jit(jax.vmap(train, in_axes=(0, 0, None)))

trains every shape-preserving ablation (``Gates``) for every seed in ONE
compiled program; ``make_cotrl`` fine-tunes all of them with CoT-RL (the compiled
``train_step`` with the gates as an input, vmapped) in one more, and
``make_evaluate`` rolls all of them out on a split in one more. A shape-changing
variant (the transformer decoder) is the same code built from another config:
its own compiles.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from svm_jax import agent, pretrain
from svm_jax.config import Config
from svm_jax.env import rollout
from svm_jax.models import build, normalize
from svm_jax.models.fusion import Gates
from svm_jax.models.policy import POLICY_OBS, PolicyObs


class DemoArrays(NamedTuple):
    """Demonstrations on device. obs fields [N, T, ...] (rgb uint8, depth float16 as stored);
    actions [N, T, 7]; valid [N, T]; text tokens [N, L, d], mask [N, L]; weight [N]
    (1 for the successful episodes, the ones trained on); norm: their normalisation
    statistics (``normalize.statistics``, as arrays), which every init starts from;
    objects [N, 2]: the pointers' targets (``demos.target_objects``, -1: none)."""

    obs: PolicyObs
    actions: jax.Array
    valid: jax.Array
    text_tokens: jax.Array
    text_mask: jax.Array
    weight: jax.Array
    norm: dict
    objects: jax.Array


def device_demos(data: dict[str, np.ndarray], table: Any) -> DemoArrays:
    """``svm_jax.data.demos.load`` arrays + their instruction table -> DemoArrays."""
    if not np.any(data["success"] > 0):
        raise ValueError("demonstrations: no successful episode to train on")
    obs = PolicyObs(*(jnp.asarray(data[k]) for k in POLICY_OBS))
    objects = data.get("target_objects", np.full((len(data["success"]), 2), -1))
    return DemoArrays(obs, jnp.asarray(data["actions"], jnp.float32),
                      jnp.asarray(data["valid"], jnp.float32), jnp.asarray(table.tokens),
                      jnp.asarray(table.mask), jnp.asarray(data["success"] > 0, jnp.float32),
                      normalize.as_arrays(normalize.statistics(data)),
                      jnp.asarray(objects, jnp.int32))  # fmt: skip


def sample_batch(demos: DemoArrays, key: jax.Array, batch: int, window: int) -> pretrain.BCBatch:
    """``batch`` windows of ``window`` steps (0 = whole episodes) from successful episodes,
    each starting inside its episode's valid steps (as ``demos.batch_at``, drawn in JAX)."""
    k_ep, k_start = jax.random.split(key)
    n, t_all = demos.valid.shape
    window = window or t_all
    e = jax.random.choice(k_ep, n, (batch,), p=demos.weight / demos.weight.sum())
    lengths = demos.valid.sum(1).astype(jnp.int32)[e]
    top = jnp.maximum(lengths - window, 0) + 1
    start = jnp.floor(jax.random.uniform(k_start, (batch,)) * top).astype(jnp.int32)
    t = jnp.minimum(start[:, None] + jnp.arange(window)[None], t_all - 1)
    take = lambda a: a[e[:, None], t]
    obs = {k: take(getattr(demos.obs, k)).astype(jnp.float32) for k in POLICY_OBS}
    obs["rgb"] = obs["rgb"] / 255.0
    return pretrain.BCBatch(PolicyObs(**obs), take(demos.actions), take(demos.valid),
                            demos.text_tokens[e], demos.text_mask[e], demos.objects[e])  # fmt: skip


def graphdef_of(cfg: Config) -> nnx.GraphDef:
    """The policy's graph definition for ``cfg``, without computing an initialisation."""
    return nnx.split(nnx.eval_shape(lambda: build(cfg, nnx.Rngs(0))))[0]


def init_params(cfg: Config, key: jax.Array) -> nnx.State:
    """Fresh policy parameters from ``key`` (traceable: usable under vmap)."""
    return nnx.split(build(cfg, nnx.Rngs(key)))[1]


def make_pretrain(cfg: Config, graphdef: nnx.GraphDef, steps: int | None = None):
    """``train(key, gates, demos) -> (params, metrics [steps])``: eq. 6 for ``steps``
    (default ``train.bc_steps``) AdamW steps from an init drawn from ``key``."""
    t = cfg.train
    steps = t.bc_steps if steps is None else steps
    tx = pretrain.make_optimizer(cfg)

    def train(key: jax.Array, gates: Gates, demos: DemoArrays):
        k_init, k_batch = jax.random.split(key)
        params = normalize.with_statistics(init_params(cfg, k_init), demos.norm)

        def update(carry, i):
            params, opt = carry
            batch = sample_batch(demos, jax.random.fold_in(k_batch, i), t.bc_batch, t.bc_window)
            params, opt, m = pretrain.bc_update(
                graphdef, tx, params, opt, batch, gates, t.bc_nll_weight, t.bc_pointer_weight
            )
            return (params, opt), m

        (params, _), metrics = jax.lax.scan(update, (params, tx.init(params)), jnp.arange(steps))
        return params, metrics

    return train


def make_sweep(cfg: Config, graphdef: nnx.GraphDef, steps: int | None = None):
    """jit(vmap(train)) over a flat model axis: keys [M], gates Gates of [M]; demos shared."""
    return jax.jit(jax.vmap(make_pretrain(cfg, graphdef, steps), in_axes=(0, 0, None)))


def make_cotrl(
    cfg: Config,
    env: Any,
    graphdef: nnx.GraphDef,
    sum_graphdef: nnx.GraphDef,
    phi_graphdef: nnx.GraphDef,
    steps: int | None = None,
):
    """jit(vmap(finetune)): ``finetune(params, gates, frozen, key) -> (params, metrics [steps])``,
    ``steps`` (default ``train.cotrl_steps``) CoT-RL ``train_step``s (fresh AdamW state,
    step i keyed ``fold_in(key, i)``) of one model with its ablation gates, over a flat
    model axis: params [M, ...], gates Gates of [M], keys [M]; the frozen text tables,
    summarizer and phi (``train_step.Frozen``) shared. ``env`` is the training split's
    env with image observations."""
    from svm_jax.cotrl import ppo, train_step

    steps = cfg.train.cotrl_steps if steps is None else steps
    tx = ppo.make_optimizer(cfg.cotrl)
    update, _ = train_step.make_gated_steps(cfg, env, graphdef, sum_graphdef, phi_graphdef, tx)

    def finetune(params: nnx.State, gates: Gates, frozen: Any, key: jax.Array):
        def body(ts, i):
            return update(ts, frozen, jax.random.fold_in(key, i), gates)

        ts, metrics = jax.lax.scan(body, train_step.init_train_state(params, tx), jnp.arange(steps))
        return ts.params, metrics

    return jax.jit(jax.vmap(finetune, in_axes=(0, 0, None, 0)))


def make_evaluate(env: Any, graphdef: nnx.GraphDef, steps: int):
    """jit(evaluate(params [M, ...], gates [M], table, keys [E], variant) -> final metrics).

    Every model rolls out (deterministic mean actions, recurrent decoder) on the same
    E episode keys of ``variant``'s bank (common random numbers across variants); that
    bank should be an "eval" one (``tabletop.make(split, role="eval")``'s or its
    ``condition``'s), disjoint from the "train" bank the demonstrations came from.
    Returns a dict of per-episode metrics [M, E] (success, spatial_error_cm, ...): a
    model's success rate is a proportion of episodes (``report.fmt_rate``).
    """

    def one(params, gates, table, keys, variant):
        act, carry0 = agent.policy_actor(graphdef, params, table, gates)
        final, _ = rollout.make_rollout(env, act, steps, record_obs=False)(keys, carry0, variant)
        return final.metrics

    return jax.jit(jax.vmap(one, in_axes=(0, 0, None, None, None)))


def stack(trees: list[Any]) -> Any:
    """Stack pytrees along a new leading axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def grid_inputs(variants: list[Gates], seeds: int, base_seed: int) -> tuple[jax.Array, Gates]:
    """The flat (variant x seed) axis, variant-major: keys [V*S], gates Gates of [V*S].

    Seed s has the key ``key(base_seed + s)`` in every variant: variants of one seed
    share their initialisation and batch draws (a paired comparison)."""
    keys = jnp.stack([jax.random.key(base_seed + s) for s in range(seeds)])
    keys = jnp.tile(keys, len(variants))
    gates = stack([g for g in variants for _ in range(seeds)])
    return keys, gates


class CompileCounter:
    """XLA backend compiles while active: ``with CompileCounter() as c: ...``, then
    ``c.count`` and ``c.seconds`` (their total duration)."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.count, self.seconds = 0, 0.0

    def _listen(self, event: str, duration: float, **kwargs: Any) -> None:
        if event == self.EVENT:
            self.count += 1
            self.seconds += duration

    def __enter__(self) -> CompileCounter:
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def __exit__(self, *exc: Any) -> None:
        jax.monitoring.unregister_event_duration_listener(self._listen)
