"""Success against pretraining steps: a run's pretraining replayed to several step counts.

    python research/learning_curve.py --run RUN_DIR [--steps 250,500,1000]
        [--episodes 64] [--work DIR] [--out STEM]

Copies the run's config, demonstrations and text stack into ``--work`` (default a
temporary directory), pretrains there to each step count in turn (``python -m
svm_jax.train --resume WORK --phases pretrain``, each resumed from the previous count:
a batch is a function of (seed, step) and the learning rate is constant, so the policy
at step s is the one an uninterrupted run of the same config has at s) and rolls each
policy out, alone, on the run's final evaluation episodes (the seen split's "eval"
bank, the run's seed and episode length). Writes STEM.md (default
research/results/learning_curve_<preset>.md).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import tempfile
from pathlib import Path

from svm_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

set_mjx_cpu_flags()


from svm_jax import agent, report, runs, train  # noqa: E402
from svm_jax.data import demos  # noqa: E402
from svm_jax.env import tabletop  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def prepare(run: Path, work: Path) -> None:
    """The run's inputs to pretraining (config, demonstrations, text stack) in ``work``."""
    for need in ("config.json", "demos", "text"):
        if not (run / need).exists():
            raise SystemExit(f"learning_curve: {run / need} is missing (run the demos and "
                             "text phases first)")  # fmt: skip
    work.mkdir(parents=True, exist_ok=True)
    shutil.copy(run / "config.json", work / "config.json")
    for d in ("demos", "text"):
        if not (work / d).exists():
            shutil.copytree(run / d, work / d)
    (work / "phases").mkdir(exist_ok=True)
    for p in ("demos", "text"):
        shutil.copy(run / "phases" / f"{p}.json", work / "phases" / f"{p}.json")


def pretrain_to(work: Path, steps: int, every: int) -> None:
    """Pretraining in ``work``, resumed up to ``steps``."""
    cfg = json.loads((work / "config.json").read_text())
    cfg["train"] |= {"bc_steps": steps, "ckpt_every": every}
    (work / "config.json").write_text(json.dumps(cfg, indent=1))
    (work / "phases" / "pretrain.json").unlink(missing_ok=True)
    train.main(["--resume", str(work), "--phases", "pretrain"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--steps", default="250,500,1000")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--work", default="", help="where to pretrain (default: a temporary dir)")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    run = Path(args.run)
    steps = sorted(int(x) for x in args.steps.split(","))
    work = Path(args.work or tempfile.mkdtemp(prefix="learning_curve_"))
    prepare(run, work)
    cfg = runs.load_config(run)
    text = runs.load_text(run, cfg)
    env = tabletop.make("seen", cfg=cfg.env, seed=cfg.seed, role="eval")
    table = agent.instruction_table(text, env.bank.instructions, cfg.text.max_len)
    every = math.gcd(*steps)
    rows = []
    for s in steps:
        pretrain_to(work, s, every)
        g, p = runs.load_policy(work, cfg, phases=("pretrain",))
        res = demos.generate(env, args.episodes, min(args.batch, args.episodes), cfg.seed,
                             cfg.env.episode_steps, record_obs=False, progress=False,
                             actor=agent.policy_actor(g, p, table))  # fmt: skip
        loss = json.loads((work / "phases" / "pretrain.json").read_text())
        rows.append([str(s), report.fmt_rate(res["success"]),
                     report.fmt(res["spatial_error_cm"]),
                     f"{loss.get('mse', float('nan')):.4f}"])  # fmt: skip
        print(rows[-1], flush=True)
    stem = Path(args.out or RESULTS / f"learning_curve_{cfg.name}")
    cols = ["pretraining steps", "success % [Wilson 95 %]", "spatial error cm",
            "BC MSE (last step)"]  # fmt: skip
    notes = [f"- run `{run}` (its demonstrations, text stack and config), pretrained again in "
             f"`{work}` to each step count, resumed from the previous; each policy rolled out "
             f"alone on {args.episodes} episodes of the seen split's eval bank (seed "
             f"{cfg.seed}, {cfg.env.episode_steps} steps), no CoT-RL; success [Wilson 95 %], "
             "spatial error mean ± 95 % Student-t"]  # fmt: skip
    title = "Success against pretraining steps"
    print(report.markdown_report(title, cfg.name, notes, cols, rows, f"{stem}.md"))


if __name__ == "__main__":
    main()
