"""Does CoT-RL raise the CLIPScore reward? From a run's behaviour-cloned policy, per seed:

    python research/cotrl_clipscore.py --run RUN_DIR [--seeds 0,1,2] [--steps 10]
                                          [--eval-keys 4] [--fixed] [--set section.field=V ...]

1. mean CLIPScore of the pretrained policy's beam candidates on ``--eval-keys``
   fixed keys (``score_step``: rollout, beam search in MJX, summarize, reward; no
   update);
2. ``--steps`` compiled CoT-RL ``train_step``s from it (keys from the seed);
3. the same measurement on the same keys.

With ``--fixed`` each seed trains on ONE fixed key (the same B worlds and the same
sampling noise at every step) and the measurement is the step's own pre-update
CLIPScore on that key, before the first and after the last update: a paired,
low-variance check of the update's direction (no score program is compiled).

Prints one JSON line per seed ({"seed", "before", "after", "delta", ...}) and a
summary line with the mean delta and its 95 % Student-t interval over seeds. Each seed's line
also has the per-key scores, ``delta_ci95`` (the paired interval of its delta over the
evaluation keys: the measurement's own noise, which the interval over seeds misses
when the seeds share the "before") and ``train_slope`` (the least-squares trend of the
training batches' CLIPScore per step, with its 95 % half-width). The run's
config gives every size; ``--set`` overrides cotrl fields (e.g. cotrl.lr=1e-3).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

from svm_jax.xla_flags import set_mjx_cpu_flags

set_mjx_cpu_flags()  # before jax is imported

import jax  # noqa: E402
import numpy as np  # noqa: E402

from svm_jax.cotrl import train_step  # noqa: E402
from svm_jax.report import ci95  # noqa: E402
from svm_jax.runs import cotrl_context, load_config, load_text  # noqa: E402

CURVE = ("clip_score", "entropy", "approx_kl", "clip_fraction", "grad_norm")
"""Training-step metrics recorded per step (the row's "train" curves)."""


def slope(y: list[float]) -> list[float]:
    """Least-squares slope of y over its steps and the slope's 95 % half-width (Student-t,
    n - 2 degrees of freedom): the trend of the training batches' CLIPScore (new worlds
    every step)."""
    y_ = np.asarray(y, np.float64)
    if len(y_) < 3:
        return [float("nan"), float("nan")]
    x = np.arange(len(y_), dtype=np.float64)
    b, a = np.polyfit(x, y_, 1)
    resid = y_ - (a + b * x)
    se = math.sqrt(resid @ resid / (len(y_) - 2) / ((x - x.mean()) @ (x - x.mean())))
    from scipy import stats

    t = float(stats.t.ppf(0.975, len(y_) - 2))
    return [round(float(b), 5), round(t * se, 5)]


def measure(
    run: Path, seeds: list[int], steps: int, eval_keys: int, overrides: list[str], fixed: bool
):
    """Yields one dict per seed (see the module docstring)."""
    cfg = load_config(run, overrides)
    text = load_text(run, cfg)
    ctx = cotrl_context(run, cfg, text, phases=("pretrain",))
    params0, frozen, tx, step, score = (
        ctx.params,
        ctx.frozen,
        ctx.tx,
        ctx.train_step,
        ctx.score_step,
    )
    keys = [jax.random.fold_in(jax.random.key(12345), i) for i in range(eval_keys)]

    def key_scores(params):
        return np.asarray([float(score(params, frozen, k)["clip_score"]) for k in keys])

    if fixed:
        for seed in seeds:
            t0, key = time.time(), jax.random.fold_in(jax.random.key(seed), 0)
            ts = train_step.init_train_state(jax.tree.map(lambda a: a.copy(), params0), tx)
            curve = []
            for _ in range(steps + 1):  # metric i: CLIPScore after i updates
                ts, m = step(ts, frozen, key)
                curve.append(float(m["clip_score"]))
            yield {"seed": seed, "steps": steps, "fixed": True, "before": curve[0],
                   "after": curve[-1], "delta": curve[-1] - curve[0],
                   "curve": [round(v, 4) for v in curve], "seconds": round(time.time() - t0, 1),
                   "device": jax.devices()[0].device_kind}  # fmt: skip
        return
    before_k = key_scores(params0)
    before = float(before_k.mean())
    for seed in seeds:
        t0 = time.time()
        ts = train_step.init_train_state(jax.tree.map(lambda a: a.copy(), params0), tx)
        train = {name: [] for name in CURVE}
        for i in range(steps):
            ts, m = step(ts, frozen, jax.random.fold_in(jax.random.key(seed), i))
            for name in CURVE:
                train[name].append(round(float(m[name]), 4))
        after_k = key_scores(ts.params)
        after = float(after_k.mean())
        yield {"seed": seed, "steps": steps, "eval_keys": eval_keys, "before": before,
               "after": after, "delta": after - before,
               "delta_ci95": ci95(after_k - before_k)[1],
               "before_keys": before_k.round(4).tolist(), "after_keys": after_k.round(4).tolist(),
               "train_slope": slope(train["clip_score"]), "train_clip_first": train["clip_score"][0],
               "train_clip_last": train["clip_score"][-1], "train": train, "seconds": round(time.time() - t0, 1),
               "device": jax.devices()[0].device_kind}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--eval-keys", type=int, default=4)
    ap.add_argument("--fixed", action="store_true", help="train and measure on one fixed key")
    ap.add_argument("--set", nargs="*", default=[])
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    deltas = []
    for row in measure(Path(args.run), seeds, args.steps, args.eval_keys, args.set, args.fixed):
        print(json.dumps(row), flush=True)
        deltas.append(row["delta"])
    d = np.asarray(deltas)
    print(json.dumps({"summary": "delta clip_score", "mean": float(d.mean()), "ci95": ci95(d)[1],
                      "seeds": len(d)}))  # fmt: skip


if __name__ == "__main__":
    main()
