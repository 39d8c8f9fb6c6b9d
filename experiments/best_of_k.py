"""Best-of-K at inference (``cotrl.refine``): task success with and without it.

    python experiments/best_of_k.py --run RUN_DIR [--episodes 64] [--reps 5]
        [--set cotrl.beam_width=4 ...] [--out STEM]

The run's final policy on its evaluation episodes (the seen split's "eval" bank, the
run's seed, episode length and evaluation batch), twice on the same episodes: alone
(the eval phase's rollout, ``phase_success.roll``) and acting by best-of-K with a
receding horizon (``refine.make_refined_rollout``: every ``cotrl.beam_horizon`` steps K
candidates from the current state in K MJX copies of it, the one whose summary has the
highest CLIPScore against the instruction executed). Reports success [Wilson 95 %],
spatial error, the paired difference with its percentile-bootstrap interval over
episodes, the chosen candidates' CLIPScore against the candidates' mean, and the
latency for one world (``svm_jax.bench.train_step.best_of_k_row``: one policy step, one
search; per control step a search every T steps plus the policy's encoder each step).
Writes STEM.md (default experiments/results/best_of_k_<preset>.md).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from svm_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

set_mjx_cpu_flags()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from svm_jax import agent, report, runs  # noqa: E402
from svm_jax.bench.train_step import best_of_k_row  # noqa: E402
from svm_jax.cotrl import refine, train_step  # noqa: E402
from svm_jax.env import tabletop  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def refined(env, cfg, g, params, sg, fg, frozen, episodes: int) -> dict:
    """Per-episode success, spatial error, bank index and CLIPScores [n, P, K] of the
    best-of-K rollout on the episodes ``demos.generate`` draws for the run's seed; the
    seconds of each batch (the first includes the compile)."""
    batch = min(cfg.train.eval_batch, episodes)
    run = refine.make_refined_rollout(cfg, env, g, sg, fg, cfg.env.episode_steps)
    out: dict[str, list] = {"success": [], "spatial_error_cm": [], "bank_index": [], "clip": []}
    seconds = []
    for i in range(-(-episodes // batch)):
        t0 = time.time()
        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), i), batch)
        final, scores = run(keys, params, frozen, env.variant)
        n = min(batch, episodes - i * batch)
        for k, v in (("success", final.metrics["success"]), ("bank_index", final.info["ep"].index),
                     ("spatial_error_cm", final.metrics["spatial_error_cm"]), ("clip", scores)):  # fmt: skip
            out[k].append(np.asarray(v)[:n])
        seconds.append(time.time() - t0)
        rate = np.concatenate(out["success"]).mean()
        print(f"  best-of-K {min((i + 1) * batch, episodes)}/{episodes} episodes, "
              f"{seconds[-1]:.0f} s, success {rate:.2f}", flush=True)  # fmt: skip
    return {k: np.concatenate(v) for k, v in out.items()} | {"seconds": seconds}


def main(argv: list[str] | None = None) -> None:
    import phase_success

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--episodes", type=int, default=0, help="0: the run's eval_episodes")
    ap.add_argument("--reps", type=int, default=5, help="calls timed for the latency")
    ap.add_argument("--set", nargs="*", default=[], metavar="section.field=V")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    run = Path(args.run)
    try:
        cfg = runs.load_config(run, args.set)
    except FileNotFoundError as e:
        raise SystemExit(f"best_of_k: {e}") from None
    episodes = args.episodes or cfg.train.eval_episodes
    text = runs.load_text(run, cfg)
    g, params = runs.load_policy(run, cfg)
    sg, sp = runs.load_summarizer(run, cfg)
    env = tabletop.make("seen", cfg=cfg.env, seed=cfg.seed, role="eval")
    table = agent.instruction_table(text, env.bank.instructions, cfg.text.max_len)
    frozen = train_step.make_frozen(table, env.bank, sp, text.phi_params, text.tok)

    t0 = time.time()
    alone = phase_success.roll(env, cfg, g, agent.policy_actor(g, params, table)[1], episodes)
    alone_s = time.time() - t0
    print(f"policy alone: {report.fmt_rate(alone['success'])} ({alone_s:.0f} s)", flush=True)
    best = refined(env, cfg, g, params, sg, text.phi_graphdef, frozen, episodes)
    if not np.array_equal(alone["bank_index"], best["bank_index"]):
        raise SystemExit("best_of_k: the two rollouts drew different episodes")
    lat = best_of_k_row(cfg, env, g, params, sg, text.phi_graphdef, frozen, table, args.reps)

    c, t = cfg.cotrl, cfg.cotrl.beam_horizon
    m, lo, hi = report.paired_bootstrap(alone["success"], best["success"])
    clip = best["clip"]  # [n, P, K]
    rows = [
        ["policy alone", episodes, report.fmt_rate(alone["success"]),
         report.fmt(alone["spatial_error_cm"]), "-", "-"],
        [f"best of K = {c.beam_width}", episodes, report.fmt_rate(best["success"]),
         report.fmt(best["spatial_error_cm"]), f"{100 * m:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]",
         f"{clip.max(-1).mean():.3f} (candidates' mean {clip.mean():.3f})"],
    ]  # fmt: skip
    per_step = lat["best_of_k_ms"] / t + lat["policy_step_ms"]
    rest = sum(best["seconds"][1:]) / max(len(best["seconds"]) - 1, 1)
    notes = [
        f"- run `{run}`: its final policy on {episodes} episodes of the seen split's eval "
        f"bank (seed {cfg.seed}, {cfg.env.episode_steps} steps), the same episodes both ways "
        f"(paired); best-of-K: K = {c.beam_width} candidates of {t} steps ({c.beam_samples} "
        f"samples a node, log-std floor {c.min_log_std}), a search every {t} steps; "
        f"families {cfg.env.families or 'all'}",
        f"- success [Wilson 95 %], spatial error mean ± 95 % Student-t, the difference in "
        f"points with its percentile-bootstrap 95 % interval over episodes; CLIPScore: the "
        f"chosen candidate's and all candidates' mean over the {clip.shape[1]} searches of "
        f"every episode",
        f"- latency for one world (medians of {args.reps} calls, compiled): a policy step "
        f"{lat['policy_step_ms']:.1f} ms, a best-of-K search {lat['best_of_k_ms']:.1f} ms, "
        f"so {per_step:.1f} ms a control step (a search every {t} steps and the policy's "
        f"encoder every step); batches of {min(cfg.train.eval_batch, episodes)} worlds: "
        f"{rest:.0f} s a batch after the first ({best['seconds'][0]:.0f} s, its compile "
        f"included), the policy alone {alone_s:.0f} s for all {episodes} episodes",
    ]  # fmt: skip
    cols = ["actor", "episodes", "success % [Wilson 95 %]", "spatial error cm",
            "minus alone, points", "CLIPScore, chosen"]  # fmt: skip
    stem = Path(args.out or RESULTS / f"best_of_k_{cfg.name}")
    print(report.markdown_report("Best-of-K at inference", cfg.name, notes, cols, rows,
                                 f"{stem}.md"))  # fmt: skip


if __name__ == "__main__":
    main()
