"""python -m svm_jax.bench env: throughput of the MJX tabletop, physics alone and with rendering.

    python -m svm_jax.bench env [--batch 1,16,64] [--steps 50] [--split seen]
                                [--modes state,full] [--image-size N] [--reps 3]

For each mode and batch size B it compiles one program, ``jit(scan(vmap(env.step)))``
over ``--steps`` control steps of B environments with random actions in [-1, 1]^7,
and prints one JSON line:

* ``mode=state`` (``what=physics``): ``obs_mode="state"``, no rendering: IK, ``substeps``
  MJX physics steps and the task predicates per control step.
* ``mode=full`` (``what=physics+render``): ``obs_mode="full"``, the above plus the ray-cast
  RGB-D image (``image_size`` squared rays), boxes and pairwise poses.

``env_steps_per_s`` = B * steps / (median wall time of ``--reps`` runs, after one warm-up
run); ``physics_steps_per_s`` = that * ``substeps``; ``compile_s`` = lowering + XLA compile
of the program. The initial states come from one jitted, vmapped ``reset``,
compiled once for ``RESET_CHUNK`` worlds and reported in the first line (``what=reset``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from typing import Any

from svm_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

set_mjx_cpu_flags()  # before jax is imported

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402

from svm_jax import config  # noqa: E402
from svm_jax.env import tabletop  # noqa: E402

WHAT = {"state": "physics", "full": "physics+render"}


def make_rollout(env: tabletop.TabletopEnv):
    """rollout(states [B], actions [T, B, 7]) -> (final states, summed reward [])."""
    step = jax.vmap(env.step)

    def rollout(states: Any, actions: jax.Array) -> tuple[Any, jax.Array]:
        def body(s: Any, a: jax.Array) -> tuple[Any, jax.Array]:
            s = step(s, a)
            return s, s.reward

        s, rewards = jax.lax.scan(body, states, actions)
        return s, rewards.sum()

    return rollout


RESET_CHUNK = 64
"""Worlds per call of the batched reset: one compiled program for every batch size (a
Python loop of unbatched resets took minutes at batch 8192 on a GPU)."""


def initial_states(env: tabletop.TabletopEnv, reset: Any, keys: jax.Array, obs_like: Any) -> Any:
    """Stacked reset states [B] with ``obs`` replaced by zeros shaped like ``obs_like``
    (step ignores its input's obs, so one reset program serves every obs mode).
    ``reset`` is ``jit(vmap(env.reset))``, called on chunks of ``RESET_CHUNK`` keys."""
    b = keys.shape[0]
    n = -(-b // RESET_CHUNK) * RESET_CHUNK
    padded = jnp.concatenate([keys, jnp.repeat(keys[:1], n - b, axis=0)])
    parts = [reset(padded[i : i + RESET_CHUNK]) for i in range(0, n, RESET_CHUNK)]
    states = jax.tree.map(lambda *x: jnp.concatenate(x)[:b], *parts)
    obs = jax.tree.map(lambda s: jnp.zeros((b, *s.shape), s.dtype), obs_like)
    return states.replace(obs=obs)


def _timed(fn: Any, *args: Any) -> tuple[Any, float]:
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def bench_mode(env, reset, batch: int, steps: int, reps: int, key: jax.Array) -> dict[str, Any]:
    """Compile and time one (mode, batch) rollout program; returns its JSON row."""
    k_reset, k_act = jax.random.split(key)
    obs_like = jax.eval_shape(env.reset, k_reset).obs
    states = initial_states(env, reset, jax.random.split(k_reset, batch), obs_like)
    actions = jax.random.uniform(k_act, (steps, batch, env.action_size), minval=-1.0, maxval=1.0)
    t0 = time.perf_counter()
    compiled = jax.jit(make_rollout(env)).lower(states, actions).compile()
    compile_s = time.perf_counter() - t0
    _, warm_s = _timed(compiled, states, actions)
    runs = [_timed(compiled, states, actions)[1] for _ in range(reps)]
    run_s = statistics.median(runs)
    env_sps = batch * steps / run_s
    return {
        "mode": env.cfg.obs_mode, "what": WHAT[env.cfg.obs_mode], "batch": batch,
        "steps": steps, "substeps": env.cfg.substeps, "image_size": env.cfg.image_size,
        "compile_s": round(compile_s, 2), "first_run_s": round(warm_s, 4),
        "run_s": round(run_s, 4), "run_s_min": round(min(runs), 4),
        "env_steps_per_s": env_sps, "physics_steps_per_s": env_sps * env.cfg.substeps,
    }  # fmt: skip


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(prog="python -m svm_jax.bench env")
    parser.add_argument("--batch", default="1,16,64", help="comma-separated batch sizes")
    parser.add_argument("--steps", type=int, default=50, help="control steps per rollout")
    parser.add_argument("--split", default="seen")
    parser.add_argument("--modes", default="state,full", help="state (physics), full (+render)")
    parser.add_argument("--image-size", type=int, default=0, help="0 = the preset's")
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--set", nargs="*", default=[], metavar="env.FIELD=V",
        help="EnvConfig overrides, e.g. --set env.collide=arm env.substeps=5",
    )  # fmt: skip
    args = parser.parse_args(argv)
    batches = [int(b) for b in args.batch.split(",")]
    modes = args.modes.split(",")
    unknown = sorted(set(modes) - set(WHAT))
    if unknown:
        parser.error(f"unknown mode(s) {unknown}; known: {sorted(WHAT)}")
    overrides: dict[str, Any] = {"task_bank_size": 64}
    try:
        overrides |= config.env_overrides(args.set)
    except config.ConfigError as e:
        parser.error(str(e))
    if args.image_size:
        overrides["image_size"] = args.image_size
    envs = {
        m: tabletop.make(args.split, preset=args.preset, obs_mode=m, **overrides) for m in modes
    }
    reset_env = tabletop.make(args.split, preset=args.preset, obs_mode="state", **overrides)
    dev = jax.devices()[0]
    common = {
        "bench": "env", "split": args.split, "preset": args.preset,
        "device_kind": dev.device_kind, "platform": dev.platform, "jax_version": jax.__version__,
        "mujoco_version": mujoco.__version__, "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "overrides": {k: v for k, v in overrides.items() if k != "task_bank_size"},
    }  # fmt: skip
    reset = jax.jit(jax.vmap(reset_env.reset))
    key = jax.random.key(args.seed)
    _, reset_compile_s = _timed(reset, jax.random.split(key, RESET_CHUNK))
    print(
        json.dumps(common | {"what": "reset", "compile_s": round(reset_compile_s, 2)}), flush=True
    )
    for m in modes:
        for b in batches:
            row = bench_mode(envs[m], reset, b, args.steps, args.reps, key)
            print(json.dumps(common | row), flush=True)
