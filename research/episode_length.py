"""How long a run's policy takes to succeed: success within T control steps, for several T.

    python research/episode_length.py --run RUN_DIR [--phases pretrain,cotrl]
        [--episodes 64] [--steps 160] [--out STEM]

Rolls the policy of each phase out for ``--steps`` control steps on the run seed's
"eval" bank of the seen split (the run's final evaluation's episodes) and records the
step at which each episode succeeded. An episode stops at its success and the policy
acts the same up to step T whatever the horizon, so "success within T" is the success
rate the same policy would have in T-step episodes. Beside it, the run's
demonstrations (the noisy expert on the "train" bank): the share of them that
succeeded within T. Writes STEM.md (default research/results/episode_length_<preset>).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from svm_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

set_mjx_cpu_flags()

import numpy as np  # noqa: E402

from svm_jax import agent, report, runs  # noqa: E402
from svm_jax.data import demos  # noqa: E402
from svm_jax.env import tabletop  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def within(success: np.ndarray, length: np.ndarray, horizons: list[int]) -> list[str]:
    """Success-within-T cells with their Wilson intervals."""
    s = success > 0
    return [report.fmt_rate((s & (length <= t)).astype(float)) for t in horizons]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--phases", default="pretrain,cotrl", help="policy checkpoints to roll out")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=160, help="the longest horizon")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    root = Path(args.run)
    cfg = runs.load_config(root)
    horizons = sorted({*range(64, args.steps, 16), args.steps})
    text = runs.load_text(root, cfg)
    env = tabletop.make("seen", cfg=cfg.env, seed=cfg.seed, role="eval")
    table = agent.instruction_table(text, env.bank.instructions, cfg.text.max_len)
    rows = []
    for phase in args.phases.split(","):
        g, p = runs.load_policy(root, cfg, phases=(phase,))
        res = demos.generate(env, args.episodes, min(args.batch, args.episodes), cfg.seed,
                             args.steps, record_obs=False, progress=False,
                             actor=agent.policy_actor(g, p, table))  # fmt: skip
        length = res["valid"].sum(1)
        rows.append([f"policy after {phase}", str(args.episodes),
                     *within(res["success"], length, horizons)])  # fmt: skip
        lengths = np.sort(length[res["success"] > 0]).astype(int).tolist()
        print(rows[-1], "steps to success:", lengths, flush=True)
    data, _ = demos.load(root / "demos")
    t_demo = data["valid"].shape[1]
    cells = within(data["success"], data["valid"].sum(1), horizons)
    cells = [c if t <= t_demo else "-" for t, c in zip(horizons, cells, strict=True)]
    rows.append(["demonstrations (train bank)", str(len(data["success"])), *cells])
    stem = Path(args.out or RESULTS / f"episode_length_{cfg.name}")
    stem.parent.mkdir(parents=True, exist_ok=True)
    cols = ["actor", "episodes", *[f"success by step {t} %" for t in horizons]]
    md = [report.header("Success within T control steps", cfg.name),
          f"- run `{root}`: its policy rolled out for {args.steps} steps on the seen split's "
          f"eval bank (seed {cfg.seed}, the final evaluation's episodes), its demonstrations "
          f"recorded in {t_demo}-step episodes; success [Wilson 95 %]", "",
          *report.markdown_table(cols, rows)]  # fmt: skip
    Path(f"{stem}.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
