"""The README's tiny run, as a result file: phase timings and the final evaluation.

    python experiments/tiny_run.py --run runs/tiny [--out experiments/results/tiny_run.md]
        [--wall-s SECONDS] [--peak-gb GB] [--note TEXT]

Reads a finished run directory of ``python -m svm_jax.train`` (``phases/*.json``: each
phase's summary and seconds; ``eval.csv``: the eval phase's seen-split table on the
"eval" bank, success with Wilson 95 % intervals) and writes one markdown file with a
generated provenance header. ``--wall-s`` / ``--peak-gb``: the train command's wall
time and peak memory as measured around it (``/usr/bin/time -v``), when known.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

from svm_jax.report import header  # noqa: E402
from svm_jax.train import PHASES  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def report(run: Path, wall_s: float | None, peak_gb: float | None, note: str = "") -> str:
    """The markdown report of the finished run directory ``run``."""
    if not (run / "config.json").is_file():
        raise SystemExit(f"tiny_run: {run / 'config.json'} does not exist (not a run directory)")
    cfg = json.loads((run / "config.json").read_text())
    phases = {}
    for p in PHASES:
        f = run / "phases" / f"{p}.json"
        if f.exists():
            phases[p] = json.loads(f.read_text())
    if "eval" not in phases:
        raise SystemExit(
            f"tiny_run: {run}: no phases/eval.json (the run has not finished its eval phase)"
        )
    with open(run / "eval.csv") as f:
        rows = list(csv.DictReader(f))
    t = cfg["train"]
    md = [header("The tiny run: python -m svm_jax.train", cfg.get("name", "?")),
          f"- run: `{run}`; seed {cfg.get('seed')}; {t.get('demo_episodes')} demonstrations, "
          f"{t.get('bc_steps')} pretraining (BC) steps, {t.get('dagger_rounds')} DAgger rounds, "
          f"{t.get('cotrl_steps')} CoT-RL steps; evaluation: {t.get('eval_episodes')} episodes "
          'of the seen split drawn from the "eval" task bank (no training layout)']  # fmt: skip
    if wall_s is not None:
        md.append(f"- train command wall: {wall_s / 60:.1f} min"
                  + (f", peak memory {peak_gb:.1f} GB" if peak_gb else "")
                  + (f" ({note})" if note else ""))  # fmt: skip
    md += ["", "| phase | seconds | compile s (programs, cache hits) | trace + lower s | summary |",
           "|---|---|---|---|---|"]  # fmt: skip
    for p, s in phases.items():
        rest = {k: v for k, v in s.items()
                if k != "seconds" and not k.startswith(("compile:", "ahead:"))}  # fmt: skip
        short = ", ".join(f"{k} {round(v, 4) if isinstance(v, float) else v}"
                          for k, v in rest.items() if not isinstance(v, (dict, list)))  # fmt: skip
        comp = (f"{s['compile:compile_s']} ({s['compile:programs']}, {s['compile:cache_hits']})"
                if "compile:compile_s" in s else "-")  # fmt: skip
        md.append(f"| {p} | {s.get('seconds', '-')} | {comp} | {s.get('compile:lower_s', '-')} "
                  f"| {short or '-'} |")  # fmt: skip
    for p, s in phases.items():
        if "ahead:compile_s" in s:
            md += ["", f"The {p} phase's program compiled ahead, in a background thread while "
                   f"earlier phases ran: compile {s['ahead:compile_s']} s "
                   f"({s['ahead:programs']} programs), trace + lower {s['ahead:lower_s']} s, "
                   f"{s['ahead:wall_s']} s of wall in all; the phase waited "
                   f"{s['ahead:wait_s']} s for it"
                   + (f"; it failed ({s['ahead:error']})" if "ahead:error" in s else "")
                   + "."]  # fmt: skip
    cols = list(rows[0])
    md += ["", "Final evaluation (eval phase, seen split):", "",
           "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]  # fmt: skip
    md += ["| " + " | ".join(r[c] for c in cols) + " |" for r in rows]
    return "\n".join(md) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", default="runs/tiny")
    ap.add_argument("--out", default=str(RESULTS / "tiny_run.md"))
    ap.add_argument("--wall-s", type=float, default=None)
    ap.add_argument("--peak-gb", type=float, default=None)
    ap.add_argument("--note", default="", help="how the wall time was measured")
    args = ap.parse_args()
    text = report(Path(args.run), args.wall_s, args.peak_gb, args.note)
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
