"""python -m svm_jax.bench train_step: the one compiled CoT-RL step, timed.

    python -m svm_jax.bench train_step [--preset tiny] [--reps 3] [--set section.field=V ...]
        [--mesh.data N] [--mesh.fsdp M]

Builds the policy, summarizer and phi at the preset's sizes (random init: the
step's cost does not depend on the weights), trains the BPE tokenizer, encodes
the task bank's instructions once, then compiles ``cotrl.train_step`` and runs
it ``--reps`` times after one warm-up call. Prints one JSON line:

* ``compile_s``: lowering + XLA compile of the whole step;
* ``step_s``: median wall time of one step (rollout -> beam search in K MJX
  worlds -> quantize -> summarize -> CLIPScore -> PPO epochs);
* ``peak_gb_per_device``: the largest device's peak allocated memory (GPU; None
  on CPU, which does not report it);
* ``env_steps_per_step`` = B * (rollout_steps + K * T) control steps, and
  ``env_steps_per_s`` = that / step_s, and ``env_steps_per_s_per_device`` = that
  / (mesh.data * mesh.fsdp).

``--mesh.data N`` splits the ``cotrl.num_envs`` worlds over N devices (N must
divide it; ``svm_jax.sharding``). On a CPU,
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` makes N host devices; they
share the machine's cores, so such a figure measures the sharded program's
overhead, not a speed-up.

A second line (``what=best_of_k``) times inference-time refinement for one
world: ``policy_step_ms`` (one recurrent policy step, the plain controller) and
``best_of_k_ms`` (beam search over K candidates of T steps in K MJX copies,
summarize, CLIPScore, argmax; ``cotrl.refine``), medians of ``--reps`` calls.
Replanning every T steps adds best_of_k_ms / T per control step.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time

import jax
from flax import nnx

from svm_jax import config as config_lib
from svm_jax import sharding
from svm_jax.agent import TextStack, instruction_table, policy_actor
from svm_jax.cotrl import ppo, refine, reward, summarizer, train_step
from svm_jax.env import language, tabletop
from svm_jax.models import build
from svm_jax.text import build_encoder, instruction_tokenizer, train_tokenizer


def _median_ms(fn, reps: int) -> float:
    jax.block_until_ready(fn())  # compile / warm up
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def peak_gb(mesh) -> float | None:
    """The largest peak of allocated memory over the mesh's devices (GB), where the
    backend reports it (GPUs do; XLA:CPU gives None)."""
    peaks = [(d.memory_stats() or {}).get("peak_bytes_in_use") for d in mesh.devices.flat]
    peaks = [p for p in peaks if p is not None]
    return round(max(peaks) / 1e9, 3) if peaks else None


def best_of_k_row(cfg, env, pg, pp, sg, fg, frozen, table, reps: int) -> dict:
    """Latency of one policy step vs one best-of-K choice, for one world."""
    state = jax.jit(env.reset)(jax.random.key(0))
    act, carry0 = policy_actor(pg, pp, table)
    step = jax.jit(act)
    choose = refine.make_best_of_k(cfg, env, pg, sg, fg)
    _, dec, prev, _ = carry0
    c = cfg.cotrl
    return {
        "bench": "train_step", "what": "best_of_k", "beam_width": c.beam_width,
        "beam_horizon": c.beam_horizon, "beam_samples": c.beam_samples,
        "policy_step_ms": round(_median_ms(lambda: step(state, carry0, jax.random.key(1)), reps), 3),
        "best_of_k_ms": round(_median_ms(lambda: choose(pp, frozen, state, dec, prev, jax.random.key(1)), reps), 3),
    }  # fmt: skip


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(prog="python -m svm_jax.bench train_step")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--set", nargs="*", default=[], metavar="section.field=V")
    ap.add_argument("--no-best-of-k", action="store_true", help="skip the refinement latency")
    ap.add_argument("--mesh.data", dest="data", type=int, default=1, help="devices for the batch")
    ap.add_argument("--mesh.fsdp", dest="fsdp", type=int, default=1, help="devices per parameter")
    args = ap.parse_args(argv)
    mesh_set = [f"mesh.data={args.data}", f"mesh.fsdp={args.fsdp}"]
    cfg = config_lib.apply_overrides(config_lib.get_preset(args.preset), args.set + mesh_set)
    mesh = sharding.make_mesh(cfg.mesh)
    c = cfg.cotrl
    env = tabletop.make("seen", cfg=cfg.env)
    with tempfile.TemporaryDirectory() as d:
        tok = train_tokenizer(language.corpus(), cfg.text.vocab_size, d)
    pg, pp = nnx.split(build(cfg, nnx.Rngs(0)))
    sg, sp = nnx.split(summarizer.build(cfg, nnx.Rngs(1)))
    fg, fp = nnx.split(reward.build_phi(cfg, nnx.Rngs(2)))
    tg, tp = nnx.split(build_encoder(cfg.text, rngs=nnx.Rngs(3)))
    table = instruction_table(
        TextStack(tok, tg, tp, fg, fp, instruction_tokenizer(cfg.text)),
        env.bank.instructions,
        cfg.text.max_len,
    )
    frozen = train_step.make_frozen(table, env.bank, sp, fp, tok)
    tx = ppo.make_optimizer(c)
    step = train_step.make_train_step(cfg, env, pg, sg, fg, tx, mesh=mesh)
    ts = sharding.place_params(train_step.init_train_state(pp, tx), mesh)
    frozen = sharding.place_replicated(frozen, mesh)
    key = lambda i: sharding.place_replicated(jax.random.key(i), mesh)
    t0 = time.perf_counter()
    compiled = step.lower(ts, frozen, key(0)).compile()
    compile_s = time.perf_counter() - t0
    ts, m = compiled(ts, frozen, key(0))
    jax.block_until_ready(m)
    times = []
    for i in range(args.reps):
        t0 = time.perf_counter()
        ts, m = compiled(ts, frozen, key(i + 1))
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    step_s = statistics.median(times)
    n_env = c.num_envs * (c.rollout_steps + c.beam_width * c.beam_horizon)
    dev = jax.devices()[0]
    print(json.dumps({
        "bench": "train_step", "preset": args.preset, "overrides": args.set,
        "num_envs": c.num_envs, "beam_width": c.beam_width, "beam_horizon": c.beam_horizon,
        "rollout_steps": c.rollout_steps, "ppo_epochs": c.ppo_epochs, "image_size": cfg.env.image_size,
        "compile_s": round(compile_s, 2), "step_s": round(step_s, 4), "reps": args.reps,
        "env_steps_per_step": n_env, "env_steps_per_s": round(n_env / step_s, 2),
        "mesh_data": args.data, "mesh_fsdp": args.fsdp, "devices": args.data * args.fsdp,
        "env_steps_per_s_per_device": round(sharding.per_device(n_env / step_s, mesh), 2),
        "clip_score": float(m["clip_score"]), "peak_gb_per_device": peak_gb(mesh),
        "device": dev.device_kind, "platform": dev.platform,
    }), flush=True)  # fmt: skip
    if not args.no_best_of_k:
        params = jax.device_put(ts.params, jax.devices()[0])  # one world: one device
        frozen = jax.device_put(frozen, jax.devices()[0])
        row = best_of_k_row(cfg, env, pg, params, sg, fg, frozen, table, args.reps)
        print(json.dumps(row | {"device": dev.device_kind, "platform": dev.platform}), flush=True)
