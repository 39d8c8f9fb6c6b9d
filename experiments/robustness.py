"""Tables 4 and 5 of the paper for one run: robustness and paraphrased instructions.

    python experiments/robustness.py --run RUN_DIR [--episodes 8] [--which latest|best]
                                     [--runs RUN_DIR ...] [--out experiments/results]

Table 4: success under distractors (medium, high) and depth noise (10 %, 20 %);
Table 5: canonical vs held-out paraphrased instructions (success and spatial
error). A success cell is the rate over episodes with its Wilson 95 % interval, an
error cell mean ± 95 % Student-t half-width (``svm_jax.report``), with the scripted
expert and a uniform random policy beside the run's policy. Every condition draws
from the run seed's "eval" task bank (``evaluate.Evaluator``).

It reuses ``svm_jax.evaluate``'s Evaluator and tables: all six conditions are
``tabletop.Variant`` inputs of the seen split's two compiled rollouts, so the
whole script compiles twice. Writes only under ``--out`` (nothing in RUN_DIR):
``robustness_<run>.md`` (header, both tables), ``robustness_<run>.csv`` (one row
per condition and policy: success rate with its Wilson bounds, error mean with its
Student-t half-width) and ``robustness_<run>.png`` (success per condition with
Wilson 95 % error bars).
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
import time
from pathlib import Path

from svm_jax.xla_flags import set_mjx_cpu_flags

set_mjx_cpu_flags()  # before jax is imported

import numpy as np  # noqa: E402

from svm_jax import config as config_lib  # noqa: E402
from svm_jax import evaluate, report  # noqa: E402
from svm_jax.report import ci95, rate_ci  # noqa: E402

POLICIES = ("policy", "expert", "random")
COLUMNS = ["table", "condition", "policy", "episodes", "success_pct", "success_pct_lo",
           "success_pct_hi", "spatial_error_cm", "spatial_error_cm_ci95"]  # fmt: skip


class RecordingEvaluator(evaluate.Evaluator):
    """An Evaluator that keeps each condition's per-episode arrays, for the CSV and plot."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.raw: dict[str, dict[str, dict]] = {}

    def condition(self, split, gif=0, **overrides):
        out = super().condition(split, gif, **overrides)
        name = ", ".join(f"{k}={v}" for k, v in overrides.items()) or split
        self.raw[name] = out
        return out


def load(run: Path, runs: list[str], which: str):
    """(cfg, text, policies) of a run directory; SystemExit with a clear message on errors."""
    from svm_jax.runs import TrainingError, load_config, load_policy, load_text

    try:
        cfg = load_config(run)
        text = load_text(run, cfg)
        policies = [load_policy(Path(r), cfg, which) for r in [run, *runs]]
    except FileNotFoundError as e:
        raise SystemExit(f"robustness: --run {e}") from None
    except (TrainingError, config_lib.ConfigError) as e:
        raise SystemExit(f"robustness: {e}") from None
    return cfg, text, policies


def numeric_rows(raw: dict[str, dict[str, dict]]) -> list[dict]:
    """One row per (condition, policy): success rate (%) and its Wilson 95 % bounds;
    spatial error mean and its Student-t 95 % half-width."""
    rows = []
    for cond, res in raw.items():
        table = "5" if cond.startswith("paraphrase") else "4"
        for p in POLICIES:
            s, lo, hi = (100.0 * v for v in rate_ci(res[p]["success"]))
            e, eh = ci95(res[p]["spatial_error_cm"])
            rows.append({"table": table, "condition": cond, "policy": p,
                         "episodes": len(res[p]["success"]), "success_pct": round(s, 2),
                         "success_pct_lo": round(lo, 2), "success_pct_hi": round(hi, 2),
                         "spatial_error_cm": round(e, 2), "spatial_error_cm_ci95": round(eh, 2)})  # fmt: skip
    return rows


def plot(rows: list[dict], path: Path, title: str) -> Path:
    """Grouped bars: success % per condition, one bar per policy, Wilson 95 % error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conds = list(dict.fromkeys(r["condition"] for r in rows))
    fig, ax = plt.subplots(figsize=(1.6 * len(conds) + 2, 3.6))
    width = 0.8 / len(POLICIES)
    for i, p in enumerate(POLICIES):
        sel = {r["condition"]: r for r in rows if r["policy"] == p}
        x = np.arange(len(conds)) + (i - (len(POLICIES) - 1) / 2) * width
        y = [sel[c]["success_pct"] for c in conds]
        err = np.nan_to_num([[sel[c]["success_pct"] - sel[c]["success_pct_lo"] for c in conds],
                             [sel[c]["success_pct_hi"] - sel[c]["success_pct"] for c in conds]])  # fmt: skip
        ax.bar(x, y, width, yerr=err, capsize=3, label=p)
    ax.set_xticks(np.arange(len(conds)), [c.replace(", ", "\n") for c in conds], fontsize=8)
    ax.set_ylabel("success % (95 % CI)")
    ax.set_ylim(0, 105)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python experiments/robustness.py",
                                 description=__doc__.split("\n\n")[0])  # fmt: skip
    ap.add_argument("--run", required=True, help="run directory (read only)")
    ap.add_argument("--runs", nargs="*", default=[], help="more run directories (seeds) to pool")
    ap.add_argument("--episodes", type=int, default=0, help="per condition (0: eval_episodes)")
    ap.add_argument("--which", default="latest", choices=["latest", "best"], help="checkpoint")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = ap.parse_args(argv)
    if args.episodes < 0:
        raise SystemExit(f"robustness: --episodes {args.episodes}: must be >= 0")
    run = Path(args.run)
    cfg, text, policies = load(run, args.runs, args.which)
    ev = RecordingEvaluator(cfg, text, policies, args.episodes or cfg.train.eval_episodes)
    out, name = Path(args.out), run.resolve().name
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    md = [report.header(f"Robustness of {name} (Tables 4 and 5)", cfg.name,
                            ["experiments/robustness.py", *(argv or sys.argv[1:])]),  # fmt: skip
          f"{ev.episodes} episodes per condition, {len(policies)} run(s); "
          "success cells are the rate with its Wilson 95 % interval over episodes, error "
          "cells mean ± 95 % Student-t half-width; episodes from the \"eval\" task bank.\n"]  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:  # write_table also writes per-table files
        md.append(evaluate.write_table(Path(tmp) / "table4", "Table 4: robustness (success %)",
                                       evaluate.table4(ev)))  # fmt: skip
        md.append(evaluate.write_table(Path(tmp) / "table5", "Table 5: canonical vs "
                                       "paraphrased (held-out templates)", evaluate.table5(ev)))  # fmt: skip
    rows = numeric_rows(ev.raw)
    stem = out / f"robustness_{name}"
    md.append(f"![success per condition]({stem.name}.png)\n")
    md.append(f"Wall time {time.time() - t0:.0f} s.\n")
    Path(f"{stem}.md").write_text("\n".join(md))
    with open(f"{stem}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    plot(rows, Path(f"{stem}.png"), f"{name}: success per condition ({ev.episodes} episodes)")
    print("\n".join(md))
    print(f"wrote {stem}.md, .csv, .png")


if __name__ == "__main__":
    main()
