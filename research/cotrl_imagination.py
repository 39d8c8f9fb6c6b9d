"""CoT-RL in the policy's imagination: is the CLIPScore reward climbable at all?

    python research/cotrl_imagination.py --run RUN_DIR diversity
    python research/cotrl_imagination.py --run RUN_DIR train [--horizon 8] [--no-mean]
                                            [--lr 1e-4] [--epochs 2] [--steps 20]

A diagnostic beside ``cotrl_clipscore.py``. With the task term off (the default) the
CoT-RL reward is a function of the candidates' actions only (quantize -> summarize ->
phi -> CLIPScore), so the optimisation problem can be studied without running the
candidates in MJX: ``beam.beam_search`` (the observation stays O_t) from B = 8 fixed
worlds (one reset, key 7), K = 8 candidates of S = 8 samples per depth, group-relative
advantages and the same PPO loss as ``train_step``. Unlike ``train_step`` it trains and
measures on the same 8 worlds (each step draws new sampling noise only), so a rise here
says the reward can be climbed, not that it generalises to new worlds.

``diversity``: for horizons 8 and 24, with and without the mean as a child, the mean
CLIPScore of the pretrained policy's candidates over 8 keys, its std within a world's
K candidates, and how many of the K symbol sequences are distinct.
``train``: that measurement before and after ``--steps`` updates (one JSON line).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import time
from pathlib import Path

from svm_jax.xla_flags import set_mjx_cpu_flags

set_mjx_cpu_flags()  # before jax is imported

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

from svm_jax.agent import instruction_table  # noqa: E402
from svm_jax.cotrl import beam, ppo, refine, reward, train_step  # noqa: E402
from svm_jax.cotrl import quantize as q  # noqa: E402
from svm_jax.env import tabletop  # noqa: E402
from svm_jax.models.fusion import Gates  # noqa: E402
from svm_jax.runs import load_config, load_policy, load_summarizer, load_text  # noqa: E402

B = K = S = 8


def setup(run: Path):
    cfg = load_config(run)
    text = load_text(run, cfg)
    env = tabletop.make("seen", cfg=cfg.env, seed=cfg.seed)
    g, p0 = load_policy(run, cfg, phases=("pretrain",))
    sg, sp = load_summarizer(run, cfg)
    table = instruction_table(text, env.bank.instructions, cfg.text.max_len)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(7), B))
    idx = states.info["ep"].index
    obs = beam.policy_obs(states.obs)
    objects = train_step.object_table(env.bank, text.tok)
    world = (obs, table.tokens[idx], table.mask[idx], table.goal[idx], objects[idx])
    return cfg, text, (g, p0), (sg, sp), world


def make(cfg, text, policy, summ, world, horizon, include_mean, lr, epochs):
    """(optimizer, jit(step(params, opt, key)), jit(score(params, key) -> rewards, symbols))."""
    c, (g, _), (sg, sp), (obs, tt, tm, goal, objects) = cfg.cotrl, policy, summ, world
    gates, t = Gates.make(), horizon

    def candidates(params, key):
        one = lambda kk, o, x, m: beam.beam_search(
            g, params, kk, o, x, m, gates, width=K, horizon=t, samples=S,
            include_mean=include_mean, min_log_std=c.min_log_std,
        )  # fmt: skip
        out = jax.vmap(one)(jax.random.split(key, B), obs, tt, tm)
        acts = out.actions.reshape(B * K, t, 7)
        # the imagined world does not move: every candidate ends where it started
        end = jax.tree.map(lambda a: jnp.broadcast_to(a[:, None], (B, K, *a.shape[1:])), obs)
        w = refine.candidate_world(cfg, objects, jnp.arange(B), obs, end)
        emb = refine.summary_embedding(sg, sp, text.phi_graphdef, text.phi_params, acts, cfg, w)
        r = reward.clip_score(emb.reshape(B, K, -1), goal[:, None], c.clip_w)
        executed = tabletop.executed(out.actions, cfg.env.upright)
        symbols, _, _ = q.quantize_runs(executed, None, c.quant_deadband)
        return out, r, symbols

    tx = ppo.make_optimizer(dataclasses.replace(c, lr=lr))

    def loss_fn(params, out, adv):
        def one(o, a, x, m):
            o = jax.tree.map(lambda v: jnp.broadcast_to(v, (K, t, *v.shape)), o)
            return beam.sequence_log_prob(g, params, o, a, x, m, gates, None, None, c.min_log_std)

        logp, value, ent = jax.vmap(one)(obs, out.actions, tt, tm)
        terms = ppo.PPOTerms(logp, out.log_probs, adv, value, adv, ent, jnp.ones_like(logp))
        return ppo.ppo_loss(terms, c, use_value=False)

    @jax.jit
    def step(params, opt, key):
        out, r, _ = candidates(params, key)
        adv = ppo.group_advantages(r, t)

        def epoch(cr, _):
            p, o = cr
            grads, m = jax.grad(loss_fn, has_aux=True)(p, out, adv)
            updates, o = tx.update(grads, o, p)
            return (optax.apply_updates(p, updates), o), m

        (params, opt), m = jax.lax.scan(epoch, (params, opt), None, epochs)
        return params, opt, jnp.mean(r), jax.tree.map(lambda v: v[-1], m)

    score = jax.jit(lambda params, key: candidates(params, key)[1:])
    return tx, step, score


def stats(score, params, keys) -> dict[str, float]:
    """Mean CLIPScore, its std within a world's K candidates, distinct symbol sequences of K."""
    rs, std, distinct = [], [], []
    for k in keys:
        r, sym = jax.device_get(score(params, k))
        rs.append(r.mean())
        std.append(r.std(-1).mean())
        distinct.append(np.mean([len({tuple(s) for s in sym[b]}) for b in range(B)]))
    return {"mean_clip": round(float(np.mean(rs)), 4), "group_std": round(float(np.mean(std)), 4),
            "distinct_of_8": round(float(np.mean(distinct)), 2)}  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, type=Path)
    ap.add_argument("mode", choices=("diversity", "train"))
    ap.add_argument("--horizon", type=int, default=8)
    ap.add_argument("--no-mean", action="store_true", help="no mean child in the expansion")
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args(argv)
    parts = setup(args.run)
    keys = [jax.random.fold_in(jax.random.key(999), i) for i in range(8)]
    if args.mode == "diversity":
        for t, mean in itertools.product((8, 24), (True, False)):
            _, _, score = make(*parts, t, mean, args.lr, args.epochs)
            print(
                json.dumps({"horizon": t, "include_mean": mean, **stats(score, parts[2][1], keys)})
            )
        return
    tx, step, score = make(*parts, args.horizon, not args.no_mean, args.lr, args.epochs)
    params = jax.tree.map(lambda a: a.copy(), parts[2][1])
    opt, before, t0, curve = tx.init(params), stats(score, params, keys), time.time(), []
    for i in range(args.steps):
        params, opt, r, m = step(params, opt, jax.random.fold_in(jax.random.key(0), i))
        curve.append(round(float(r), 3))
    print(json.dumps({"horizon": args.horizon, "include_mean": not args.no_mean, "lr": args.lr,
                      "epochs": args.epochs, "steps": args.steps, "before": before,
                      "after": stats(score, params, keys), "train_curve": curve,
                      "approx_kl": float(m["approx_kl"]), "seconds": round(time.time() - t0, 1)}))  # fmt: skip


if __name__ == "__main__":
    main()
