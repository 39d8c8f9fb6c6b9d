"""python -m svm_jax.bench pretrain: one compiled pretraining (BC) step, timed, and its parts.

    python -m svm_jax.bench pretrain [--preset tiny] [--reps 10] [--text-len 48]
        [--set section.field=V ...] [--parts]

Builds the policy at the preset's sizes (random init: the step's cost does not depend on
the weights) and a random batch of ``train.bc_batch`` windows of ``train.bc_window``
steps, with ``--text-len`` instruction tokens of the frozen encoder's width and
``pretrain.GROUND_FRAMES`` grounding instructions a window (as ``train.bc_grounding``
> 0 gives them). Prints one JSON line with

* ``compile_s``: lowering + XLA compile of ``pretrain.make_bc_step``'s program;
* ``step_s`` / ``step_s_min``: median / fastest wall time of one step (forward,
  backward and the AdamW update) over ``--reps`` calls after a warm-up;
* ``frames_per_step``: the frames the encoder sees a step (windows x steps, plus the
  grounding frames).

With ``--parts``, one more line per part of the encoder, each the median seconds of
the forward and backward of that part alone over the batch's frames: ``vit``,
``resnet``, ``fused_tokens`` (ViT + ResNet + geometry + fusion) and ``encode``
(everything before the decoder).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from svm_jax import config as config_lib
from svm_jax import pretrain
from svm_jax.models import build
from svm_jax.models.fusion import Gates
from svm_jax.models.testing import fast_rngs, random_obs, random_text


def _times(fn, reps: int) -> list[float]:
    jax.block_until_ready(fn())  # warm-up
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t0)
    return out


def make_batch(cfg: config_lib.Config, text_len: int) -> pretrain.BCBatch:
    """A random BCBatch of the config's shapes (pointer and grounding targets included)."""
    b, t, f = (
        cfg.train.bc_batch,
        cfg.train.bc_window or cfg.env.episode_steps,
        pretrain.GROUND_FRAMES,
    )
    obs = random_obs(0, cfg, (b, t))
    tok, mask = random_text(1, cfg, b, text_len)
    acts = jnp.asarray(0.3 * np.random.default_rng(2).normal(size=(b, t, 7)), jnp.float32)
    ground = None
    if cfg.train.bc_grounding > 0:
        gt, gm = random_text(3, cfg, b * f, text_len)
        ground = pretrain.Grounding(
            gt.reshape(b, f, text_len, -1),
            gm.reshape(b, f, text_len),
            jnp.zeros((b, f, 2), jnp.int32),
        )
    objects = jnp.zeros((b, 2), jnp.int32)
    return pretrain.BCBatch(obs, acts, jnp.ones((b, t)), tok, mask, objects, ground)


def main(argv: list[str]) -> None:
    p = argparse.ArgumentParser(prog="python -m svm_jax.bench pretrain")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--reps", type=int, default=10)
    p.add_argument("--text-len", type=int, default=48, help="instruction tokens of the batch")
    p.add_argument("--set", nargs="*", default=[], metavar="section.field=V")
    p.add_argument("--parts", action="store_true", help="also time the encoder's parts")
    args = p.parse_args(argv)
    try:
        cfg = config_lib.apply_overrides(config_lib.get_preset(args.preset), args.set)
        config_lib.check(cfg)
    except config_lib.ConfigError as e:
        p.error(str(e))
    graphdef, params = nnx.split(build(cfg, fast_rngs(0)))
    batch = make_batch(cfg, args.text_len)
    tx = pretrain.make_optimizer(cfg)
    step = pretrain.make_bc_step(cfg, graphdef, tx)
    opt = tx.init(params)
    t0 = time.perf_counter()
    compiled = step.lower(params, opt, batch).compile()
    compile_s = time.perf_counter() - t0
    state = {"p": params, "o": opt}

    def run():
        state["p"], state["o"], m = compiled(state["p"], state["o"], batch)
        return m

    times = _times(run, args.reps)
    b, t = batch.valid.shape
    frames = b * t + (0 if batch.ground is None else b * pretrain.GROUND_FRAMES)
    dev = jax.devices()[0]
    common = {"bench": "pretrain", "preset": args.preset, "overrides": args.set,
              "platform": dev.platform, "device_kind": dev.device_kind,
              "jax_version": jax.__version__}  # fmt: skip
    print(json.dumps(common | {
        "what": "bc_step", "frames_per_step": frames, "text_len": args.text_len,
        "fused_tokens": _fused_count(cfg), "compile_s": round(compile_s, 2),
        "step_s": round(statistics.median(times), 4), "step_s_min": round(min(times), 4),
    }), flush=True)  # fmt: skip
    if args.parts:
        _parts(graphdef, state["p"], batch, args.reps, common)


def _fused_count(cfg: config_lib.Config) -> int:
    n = (cfg.env.image_size // cfg.model.vit_patch) ** 2
    k = cfg.env.max_objects
    return 2 * n + k + (k * k if cfg.model.pair_tokens else 0)


def _parts(graphdef, params, batch: pretrain.BCBatch, reps: int, common: dict) -> None:
    b, t = batch.valid.shape
    flat = jax.tree.map(lambda a: a.reshape(b * t, *a.shape[2:]), batch.obs)
    tok, mask = (jnp.repeat(a, t, axis=0) for a in (batch.text_tokens, batch.text_mask))
    gates = Gates(*(jnp.ones((b * t,)) for _ in range(3)))
    parts = {
        "vit": lambda m: m.vit(flat.rgb),
        "resnet": lambda m: m.resnet(flat.depth),
        "fused_tokens": lambda m: m.fused_tokens(flat, tok, mask, gates)[0],
        "encode": lambda m: m.encode(flat, tok, mask, gates),
    }
    for name, fn in parts.items():
        grad = jax.jit(jax.grad(lambda q, fn=fn: jnp.sum(jnp.square(fn(nnx.merge(graphdef, q))))))
        times = _times(lambda grad=grad: grad(params), reps)
        print(json.dumps(common | {"what": f"part:{name}", "frames": b * t,
                                   "fwd_bwd_s": round(statistics.median(times), 4)}), flush=True)  # fmt: skip
