"""Subprocess half of tests/test_sharding.py: run with a forced host device count.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/sharding_worker.py equiv OUT
    XLA_FLAGS=--xla_force_host_platform_device_count=N python tests/sharding_worker.py restore OUT

``equiv``: the behaviour-cloning step on 1 device and on mesh 4 x 1 (``equiv_fsdp``:
also 2 x 2) from the same params and global batches; writes OUT/equiv.json (max
differences, compile counts, mesh errors), OUT/ref.npz (the 4 x 1 run's state after
2 steps) and a checkpoint of that state laid out on 2 x 2 (sharded along "fsdp"),
saved from 4 devices. ``restore``: restores it onto a 1 x N mesh
(parameters sharded over N devices when N > 1) and writes OUT/restore_N.json.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

from svm_jax.xla_flags import set_mjx_cpu_flags

set_mjx_cpu_flags()  # appends to XLA_FLAGS, keeping the forced device count

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

from svm_jax import config as config_lib  # noqa: E402
from svm_jax import pretrain, sharding  # noqa: E402
from svm_jax.checkpoint import PhaseCheckpoints  # noqa: E402
from svm_jax.models import build  # noqa: E402
from svm_jax.models.policy import PolicyObs  # noqa: E402
from svm_jax.models.testing import fast_rngs, random_obs, random_text  # noqa: E402

SMALL = [
    "env.image_size=16", "model.vit_depth=1", "model.resnet_blocks=1,1,1,1",
    "model.decoder_layers=1", "model.d_model=32", "model.vit_width=32", "model.geo_hidden=32",
    "text.d_model=32", "train.bc_batch=8", "model.resnet_blocks=1", "model.resnet_output_stride=4",
    "env.image_size=8", "model.vit_patch=4", "model.fusion_heads=2", "model.vit_heads=2",
    "model.vit_mlp_ratio=1",
]  # fmt: skip
"""The smallest policy that still has every component (a BC-step compile is ~25 s of CPU)."""
T = 6


def small_cfg(**mesh) -> config_lib.Config:
    cfg = config_lib.apply_overrides(config_lib.get_preset("tiny"), SMALL)
    return dataclasses.replace(cfg, mesh=config_lib.MeshConfig(**mesh))


def batch(cfg: config_lib.Config, seed: int) -> pretrain.BCBatch:
    """A random global batch of train.bc_batch windows of T steps."""
    b = cfg.train.bc_batch
    obs = PolicyObs(*random_obs(seed, cfg, (b, T)))
    rng = np.random.default_rng(seed)
    actions = jnp.asarray(rng.uniform(-1, 1, (b, T, 7)), jnp.float32)
    valid = jnp.asarray(np.arange(T)[None] < rng.integers(2, T + 1, (b, 1)), jnp.float32)
    tokens, mask = random_text(seed, cfg, b)
    return pretrain.BCBatch(obs, actions, valid, tokens, mask)


def run_steps(cfg, g, params, tx, devices, n_steps, every=None):
    """(final params, opt state, the jitted step, states after each step in ``every``)."""
    mesh = sharding.make_mesh(cfg.mesh, devices)
    step = pretrain.make_bc_step(cfg, g, tx, mesh)
    p = sharding.place_params(params, mesh)
    o = sharding.place_params(tx.init(params), mesh)
    seen = {}
    for i in range(n_steps):
        t0 = time.time()
        p, o, m = step(p, o, sharding.global_batch(batch(cfg, i), mesh))
        seen[f"metrics{i}"] = sharding.to_host(m)
        jax.block_until_ready(p)
        print(f"{cfg.mesh.data}x{cfg.mesh.fsdp} step {i}: {time.time() - t0:.1f}s", file=sys.stderr)
        if every and i + 1 in every:
            seen[i + 1] = jax.device_get((p, o))
    return p, o, step, seen


def max_diff(a, b) -> float:
    d = jax.tree.map(lambda x, y: float(np.max(np.abs(np.asarray(x) - np.asarray(y)))), a, b)
    return max(jax.tree.leaves(d))


def equiv(out: Path, fsdp_step: bool = False) -> None:
    devs = jax.devices()
    assert len(devs) == 4, devs
    cfg1 = small_cfg()
    g, params = nnx.split(build(cfg1, fast_rngs(0)))
    params = jax.device_get(params)
    tx = pretrain.make_optimizer(cfg1)
    p1, o1, _, seen1 = run_steps(cfg1, g, params, tx, devs, 2)
    p4, _, s4, seen = run_steps(small_cfg(data=4), g, params, tx, devs, 4, every=(2,))
    mesh22 = sharding.make_mesh(config_lib.MeshConfig(data=2, fsdp=2))
    p22, o22 = sharding.place_params(jax.device_get(seen[2]), mesh22)  # saved from 4 devices
    res = {}
    if fsdp_step:
        q22, _, s22, _ = run_steps(small_cfg(data=2, fsdp=2), g, params, tx, devs, 2)
        res |= {"diff_2x2": max_diff(p1, q22), "cache_2x2": s22._cache_size()}
    leaves = jax.tree.leaves(p22)
    fsdp_split = sum("fsdp" in tuple(x.sharding.spec) for x in leaves)
    errors = {}
    for name, fn in {
        "mesh3": lambda: sharding.make_mesh(config_lib.MeshConfig(data=3)),
        "batch3": lambda: config_lib.apply_overrides(cfg1, ["mesh.data=3"]),
    }.items():
        try:
            fn()
            errors[name] = ""
        except config_lib.ConfigError as e:
            errors[name] = str(e)
    ck = PhaseCheckpoints(out / "ckpt")
    ck.save(2, {"params": p22, "opt": o22}, {"step": 2})
    flat = {
        f"{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves({"params": p22, "opt": o22}))
    }
    np.savez(out / "ref.npz", **flat)
    res |= {
        "devices": len(devs),
        "diff_data4": max_diff(p1, seen[2][0]),
        "diff_opt_data4": max_diff(o1, seen[2][1]),
        "rel_metrics_data4": max(
            abs(float(seen1[f"metrics{i}"][k]) / float(seen[f"metrics{i}"][k]) - 1.0)
            for i in range(2)
            for k in ("loss", "grad_norm")
        ),
        "param_scale": max(float(np.max(np.abs(np.asarray(x)))) for x in jax.tree.leaves(p1)),
        "moved": max_diff(params, p1),
        "cache_data4": s4._cache_size(),
        "fsdp_split_leaves": fsdp_split,
        "n_leaves": len(leaves),
        "p4_devices": len(jax.tree.leaves(p4)[0].sharding.device_set),
        "errors": errors,
    }
    (out / "equiv.json").write_text(json.dumps(res))


def restore(out: Path) -> None:
    n = len(jax.devices())
    cfg = small_cfg(fsdp=n)
    mesh = sharding.make_mesh(cfg.mesh)
    g, params = nnx.split(build(cfg, fast_rngs(1)))  # other values: restore must overwrite them
    tx = pretrain.make_optimizer(cfg)
    target = {"params": sharding.place_params(params, mesh)}
    target["opt"] = sharding.place_params(tx.init(params), mesh)
    tree, meta = PhaseCheckpoints(out / "ckpt").restore(target)
    ref = np.load(out / "ref.npz")
    leaves = jax.tree.leaves(tree)
    diff = max(float(np.max(np.abs(np.asarray(x) - ref[f"{i}"]))) for i, x in enumerate(leaves))
    same_layout = all(
        x.sharding == t.sharding for x, t in zip(leaves, jax.tree.leaves(target), strict=True)
    )
    res = {
        "devices": n,
        "diff": diff,
        "step": meta["step"],
        "same_layout": same_layout,
        "on_devices": len(set().union(*(x.sharding.device_set for x in leaves))),
    }
    (out / f"restore_{n}.json").write_text(json.dumps(res))


def cotrl(out: Path) -> None:
    """The CoT-RL step (MJX) with B = 4 worlds on 1 device and on 4 (slow: 2 MJX compiles)."""
    from svm_jax.cotrl import ppo, reward, summarizer, train_step
    from svm_jax.env import language, tabletop
    from svm_jax.text import build_encoder, instruction_tokenizer, train_tokenizer

    tiny = config_lib.get_preset("tiny")
    cfg = config_lib.apply_overrides(tiny, [
        "model.vit_depth=1", "model.resnet_blocks=1,1,1,1", "model.decoder_layers=1",
        "cotrl.num_envs=4", "cotrl.beam_width=2", "cotrl.beam_horizon=3", "cotrl.beam_samples=2",
        "cotrl.rollout_steps=2", "cotrl.summary_len=8", "cotrl.ppo_epochs=1",
    ])  # fmt: skip
    env = tabletop.make("seen", task_bank_size=4)
    tok = train_tokenizer(language.corpus(), cfg.text.vocab_size, out / "tok")
    pg, pp = nnx.split(build(cfg, fast_rngs(0)))
    sg, sp = nnx.split(summarizer.build(cfg, fast_rngs(1)))
    fg, fp = nnx.split(reward.build_phi(cfg, fast_rngs(2)))
    tg, tp = nnx.split(build_encoder(cfg.text, rngs=fast_rngs(3)))  # the default, MiniLM
    text_tok = instruction_tokenizer(cfg.text)
    tables = train_step.frozen_tables(tg, tp, fg, fp, tok, env.bank.instructions, 16, text_tok)
    frozen = jax.device_get(train_step.make_frozen(tables, env.bank, sp, fp, tok))
    tx = ppo.make_optimizer(cfg.cotrl)
    pp = jax.device_get(pp)
    res = {}
    for data in (1, 4):
        mesh = sharding.make_mesh(config_lib.MeshConfig(data=data))
        step = train_step.make_train_step(cfg, env, pg, sg, fg, tx, mesh=mesh)
        ts = sharding.place_params(train_step.init_train_state(pp, tx), mesh)
        fz = sharding.place_replicated(frozen, mesh)
        for i in range(2):
            t0 = time.time()
            ts, m = step(ts, fz, sharding.place_replicated(jax.random.key(i), mesh))
            jax.block_until_ready(ts)
            print(f"cotrl data={data} step {i}: {time.time() - t0:.1f}s", file=sys.stderr)
        res[data] = (jax.device_get(ts.params), sharding.to_host(m), step._cache_size())
    res_out = {
        "diff": max_diff(res[1][0], res[4][0]),
        "moved": max_diff(pp, res[1][0]),
        "clip_1": float(res[1][1]["clip_score"]),
        "clip_4": float(res[4][1]["clip_score"]),
        "cache_4": res[4][2],
    }
    (out / "cotrl.json").write_text(json.dumps(res_out))


if __name__ == "__main__":
    mode, out = sys.argv[1], Path(sys.argv[2])
    if mode == "restore":
        restore(out)
    elif mode == "cotrl":
        cotrl(out)
    else:
        equiv(out, fsdp_step=mode == "equiv_fsdp")
