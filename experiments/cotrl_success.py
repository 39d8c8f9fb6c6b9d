"""Does CoT-RL raise task success? Success before and after N compiled CoT-RL steps:

    python experiments/cotrl_success.py --run RUN_DIR [--steps 10,20] [--seeds 0,1,2]
        [--episodes 64] [--set cotrl.field=V ...] [--out experiments/results/cotrl_success.md]

From a run's pretrained (and DAgger-refined, when it has that phase) policy, per seed:
``max(--steps)`` CoT-RL ``train_step``s (the train command's cotrl phase: the "train"
task bank, keys from the seed), and after each N of ``--steps`` the policy's success on
``--episodes`` layouts of the "eval" bank's seen split (none a training layout; the
same episodes for every N and seed, so the differences are paired). N = 0 is the
policy CoT-RL starts from: Table 2's "w/o CoT-RL" row.

Per (N, seed): success [Wilson 95 %] and the paired difference from N = 0 with its
95 % percentile-bootstrap interval over episodes; per N over the seeds: the mean
difference, its bootstrap interval (episodes resampled with all seeds' outcomes) and
the Student-t interval over seeds; and the training batches' mean CLIPScore over the
first and the last steps. Writes one markdown file with a generated provenance header.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from svm_jax.xla_flags import set_mjx_cpu_flags

set_mjx_cpu_flags()  # before jax is imported

import jax  # noqa: E402
import numpy as np  # noqa: E402

from svm_jax import agent  # noqa: E402
from svm_jax.cotrl import train_step  # noqa: E402
from svm_jax.data import demos  # noqa: E402
from svm_jax.env import tabletop  # noqa: E402
from svm_jax.report import ci95, fmt_rate, header, paired_bootstrap  # noqa: E402
from svm_jax.runs import cotrl_context, load_config, load_text  # noqa: E402


def success_on(env, table, variant, cfg, graphdef, episodes: int):
    """params -> per-episode success [episodes] of the policy (its Gaussian mean) on the
    eval bank's layouts: one compiled rollout for every checkpoint (params are inputs)."""

    def run(params) -> np.ndarray:
        res = demos.generate(env, episodes, min(cfg.train.eval_batch, episodes), cfg.seed,
                             cfg.env.episode_steps, record_obs=False, progress=False,
                             actor=agent.policy_actor(graphdef, params, table),
                             variant=variant)  # fmt: skip
        return res["success"].astype(np.float64)

    return run


def measure(run_dir: Path, steps: list[int], seeds: list[int], episodes: int, overrides):
    cfg = load_config(run_dir, overrides)
    text = load_text(run_dir, cfg)
    ctx = cotrl_context(run_dir, cfg, text)
    env = tabletop.make("seen", cfg=cfg.env, seed=cfg.seed, role="eval")
    bank, variant = env.condition()
    table = agent.instruction_table(text, bank.instructions, cfg.text.max_len)
    success = success_on(env, table, variant, cfg, ctx.graphdef, episodes)
    t0 = time.time()
    before = success(ctx.params)
    rows = {"before": before, "after": {}, "clip": {}, "seconds": {}}
    print(f"N = 0: {fmt_rate(before)} ({time.time() - t0:.0f} s)", flush=True)
    for seed in seeds:
        t0 = time.time()
        ts = train_step.init_train_state(jax.tree.map(lambda a: a.copy(), ctx.params), ctx.tx)
        base = jax.random.key(seed + 31)
        clip = []
        for i in range(max(steps)):
            ts, m = ctx.train_step(ts, ctx.frozen, jax.random.fold_in(base, i))
            clip.append(float(m["clip_score"]))
            if i + 1 in steps:
                rows["after"][(i + 1, seed)] = success(ts.params)
                print(f"seed {seed}, N = {i + 1}: {fmt_rate(rows['after'][(i + 1, seed)])} "
                      f"({time.time() - t0:.0f} s)", flush=True)  # fmt: skip
        rows["clip"][seed] = clip
        rows["seconds"][seed] = time.time() - t0
    return cfg, rows


def report_md(cfg, rows, steps, seeds, run_dir) -> str:
    before = rows["before"]
    md = [header("CoT-RL and task success: before and after N compiled steps", cfg.name)]
    c = cfg.cotrl
    md.append(
        f"- run: `{run_dir}`; {len(before)} episodes of the eval bank's seen split, the same "
        f"for every N and seed; CoT-RL: {c.num_envs} worlds x {c.beam_width} candidates a "
        f"step, lr {c.lr:g}; families {cfg.env.families or 'all'}\n"
    )
    md.append("| N steps | seed | success % [Wilson 95 %] | paired difference, points "
              "[bootstrap 95 %] |")  # fmt: skip
    md.append("|---|---|---|---|")
    md.append(f"| 0 (w/o CoT-RL) | - | {fmt_rate(before)} | - |")
    for n in steps:
        for s in seeds:
            a = rows["after"][(n, s)]
            m, lo, hi = paired_bootstrap(before, a)
            md.append(f"| {n} | {s} | {fmt_rate(a)} | {100 * m:+.1f} [{100 * lo:+.1f}, "
                      f"{100 * hi:+.1f}] |")  # fmt: skip
    md.append("")
    md.append("| N steps | seeds | mean difference, points [bootstrap 95 %, episodes] "
              "| Student-t 95 % over seeds |")  # fmt: skip
    md.append("|---|---|---|---|")
    for n in steps:
        after = np.stack([rows["after"][(n, s)] for s in seeds], 1)
        m, lo, hi = paired_bootstrap(np.repeat(before[:, None], len(seeds), 1), after)
        per_seed = after.mean(0) - before.mean()
        _, h = ci95(per_seed)
        md.append(f"| {n} | {len(seeds)} | {100 * m:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}] "
                  f"| {100 * m:+.1f} ± {100 * h:.1f} |")  # fmt: skip
    md.append("")
    md.append("| seed | training CLIPScore, first 5 steps | last 5 steps | seconds |")
    md.append("|---|---|---|---|")
    for s in seeds:
        cl = np.asarray(rows["clip"][s])
        md.append(f"| {s} | {cl[:5].mean():.3f} | {cl[-5:].mean():.3f} "
                  f"| {rows['seconds'][s]:.0f} |")  # fmt: skip
    return "\n".join(md) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--steps", default="10,20", help="CoT-RL step counts N to evaluate at")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--set", nargs="*", default=[], help="section.field=V overrides (cotrl)")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    steps = sorted({int(s) for s in args.steps.split(",")})
    if not steps or steps[0] < 1:
        raise SystemExit(f"--steps wants positive step counts, got {args.steps!r}")
    seeds = [int(s) for s in args.seeds.split(",")]
    run_dir = Path(args.run)
    cfg, rows = measure(run_dir, steps, seeds, args.episodes, args.set)
    md = report_md(cfg, rows, steps, seeds, run_dir)
    print(md)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(md)


if __name__ == "__main__":
    main()
