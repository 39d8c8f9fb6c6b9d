"""Table 3 of the paper and its curves: decoder runtime and memory against horizon.

    python experiments/efficiency.py [--preset tiny] [--horizons 10,30,100,300,1000,2000]
                                     [--batch 1,16] [--reps 3] [--warmup 3] [--max-gb 6]
                                     [--out experiments/results]

Runs ``python -m svm_jax.bench decoder`` in-process (its ``main``, whose JSON rows
are the measurements) for Mamba and the transformer at each horizon h and batch:

* closed-loop control, one jitted step per control step: Mamba's O(1) recurrent
  step (its state does not depend on h) and the transformer's KV-cache step
  (a cache of h entries), ms per step (median);
* one parallel forward over h steps, as in training: Mamba's associative scan
  and full causal attention, ms per sequence (median);
* memory: the compiled executable's arguments + outputs + temporaries - aliased
  (``compiled_peak_bytes``), and on GPU the process-wide device peak.

Writes ``efficiency_<preset>.md`` (header, Table 3 per batch), ``.csv`` (every
JSON row) and ``efficiency_<preset>_runtime.png`` / ``_memory.png`` under ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

from svm_jax.xla_flags import set_mjx_cpu_flags

set_mjx_cpu_flags()  # before jax is imported

from svm_jax import report  # noqa: E402
from svm_jax.bench import decoder as bench_decoder  # noqa: E402

MODES = {("mamba", "step"): "Mamba recurrent step",
         ("transformer", "step"): "Transformer KV-cache step",
         ("mamba", "sequence"): "Mamba parallel scan",
         ("transformer", "sequence"): "Transformer full attention"}  # fmt: skip
COLUMNS = ["decoder", "mode", "horizon", "batch", "ms_per_step", "ms_per_sequence",
           "compiled_peak_bytes", "argument_size_in_bytes", "temp_size_in_bytes",
           "device_peak_bytes", "memory_error", "skipped", "steps_timed", "d_model", "layers", "scan_chunk",
           "preset", "device", "platform"]  # fmt: skip


def measure(preset: str, horizons: list[int], batches: list[int], warmup: int = 3,
            reps: int = 3, max_gb: float = 6.0) -> list[dict]:  # fmt: skip
    """The rows of ``svm_jax.bench decoder`` for both decoders, both modes."""
    return bench_decoder.rows(preset, tuple(horizons), tuple(batches), ("mamba", "transformer"),
                              warmup, reps, max_gb)  # fmt: skip


def _cell(r: dict) -> str:
    if "skipped" in r:
        return f"skipped ({r['compiled_peak_bytes'] / 2**20:.0f} MiB est.)"
    ms = r.get("ms_per_step", r.get("ms_per_sequence"))
    return f"{ms:.3g} ms, {bench_decoder.peak_mib(r)} MiB"


def table3(rows: list[dict], batch: int) -> str:
    """Markdown: one row per decoder mode, one column per horizon, for one batch size."""
    horizons = sorted({r["horizon"] for r in rows})
    by = {(r["decoder"], r["mode"], r["horizon"]): r for r in rows if r["batch"] == batch}
    md = [f"### Table 3: decoder runtime and compiled peak memory, batch {batch}", "",
          "| decoder, mode | unit | " + " | ".join(f"h = {h}" for h in horizons) + " |",
          "|---|---|" + "---|" * len(horizons)]  # fmt: skip
    for (dec, mode), name in MODES.items():
        if not any(k[:2] == (dec, mode) for k in by):
            continue
        unit = "per control step" if mode == "step" else "per forward of h steps"
        cells = [_cell(by[(dec, mode, h)]) if (dec, mode, h) in by else "-" for h in horizons]
        md.append(f"| {name} | {unit} | " + " | ".join(cells) + " |")
    return "\n".join(md) + "\n"


def _series(rows: list[dict], dec: str, mode: str, batch: int, key: str):
    pts = sorted((r["horizon"], r[key]) for r in rows
                 if (r["decoder"], r["mode"], r["batch"]) == (dec, mode, batch) and key in r)  # fmt: skip
    return [p[0] for p in pts], [p[1] for p in pts]


def _log_axes(ax, horizons: list[int], ylabel: str) -> None:
    """Log-log axes with the measured horizons as x ticks."""
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(horizons, [str(h) for h in horizons])
    ax.minorticks_off()
    ax.set_xlabel("horizon h (steps)")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)


def plot_runtime(rows: list[dict], path: Path) -> Path:
    """Per batch: ms per control step (left) and ms per whole sequence (right) vs horizon."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    batches = sorted({r["batch"] for r in rows})
    horizons = sorted({r["horizon"] for r in rows})
    fig, axes = plt.subplots(len(batches), 2, figsize=(10, 3.4 * len(batches)), squeeze=False)
    for (ax_s, ax_q), b in zip(axes, batches, strict=True):
        for dec, color in (("mamba", "C0"), ("transformer", "C1")):
            h, ms = _series(rows, dec, "step", b, "ms_per_step")
            ax_s.plot(h, ms, "o-", color=color, label=MODES[(dec, "step")])
            ax_q.plot(h, [m * x for m, x in zip(ms, h, strict=True)], ":", color=color,
                      label=f"{MODES[(dec, 'step')]} x h (sequential)")  # fmt: skip
            h, ms = _series(rows, dec, "sequence", b, "ms_per_sequence")
            ax_q.plot(h, ms, "s-", color=color, label=MODES[(dec, "sequence")])
        ax_s.set_title(f"closed-loop control, batch {b}", fontsize=9)
        ax_q.set_title(f"whole sequence of h steps, batch {b}", fontsize=9)
        _log_axes(ax_s, horizons, "ms per control step")
        _log_axes(ax_q, horizons, "ms per sequence")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_memory(rows: list[dict], path: Path) -> Path:
    """Per batch: compiled peak memory (MiB) vs horizon for the four decoder modes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    batches = sorted({r["batch"] for r in rows})
    horizons = sorted({r["horizon"] for r in rows})
    fig, axes = plt.subplots(1, len(batches), figsize=(5 * len(batches), 3.6), squeeze=False)
    for ax, b in zip(axes[0], batches, strict=True):
        for (dec, mode), name in MODES.items():
            h, byt = _series(rows, dec, mode, b, "compiled_peak_bytes")
            style = "o-" if mode == "step" else "s--"
            ax.plot(h, [x / 2**20 for x in byt], style, label=name,
                    color="C0" if dec == "mamba" else "C1")  # fmt: skip
        ax.set_title(f"memory, batch {b}", fontsize=9)
        _log_axes(ax, horizons, "compiled peak MiB")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write(rows: list[dict], out: Path, preset: str, argv: list[str], seconds: float) -> dict:
    """The md, csv and two PNGs under ``out``; returns their paths by kind."""
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"efficiency_{preset}"
    paths = {"md": Path(f"{stem}.md"), "csv": Path(f"{stem}.csv"),
             "runtime": Path(f"{stem}_runtime.png"), "memory": Path(f"{stem}_memory.png")}  # fmt: skip
    md = [report.header(f"Decoder efficiency, preset {preset} (Table 3)", preset, argv),
          "Median wall time of the jitted decoder alone (no encoder, no heads); memory is the "
          "compiled executable's arguments + outputs + temporaries - aliased. For the KV-cache "
          "step the cache has h entries; the Mamba state does not depend on h.\n"]  # fmt: skip
    md += [table3(rows, b) for b in sorted({r["batch"] for r in rows})]
    md += [f"![runtime]({paths['runtime'].name})", "", f"![memory]({paths['memory'].name})", "",
           f"Wall time {seconds:.0f} s.", ""]  # fmt: skip
    paths["md"].write_text("\n".join(md))
    with open(paths["csv"], "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    plot_runtime(rows, paths["runtime"])
    plot_memory(rows, paths["memory"])
    return paths


def _ints(s: str) -> list[int]:
    try:
        vals = [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r}: expected comma-separated integers") from None
    if not vals or min(vals) < 1:
        raise argparse.ArgumentTypeError(f"{s!r}: expected positive integers")
    return vals


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(prog="python experiments/efficiency.py",
                                 description=__doc__.split("\n\n")[0])  # fmt: skip
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--horizons", type=_ints, default="10,30,100,300,1000,2000")
    ap.add_argument("--batch", type=_ints, default="1,16")
    ap.add_argument("--warmup", type=int, default=3, help="steps not timed per horizon")
    ap.add_argument("--reps", type=int, default=3, help="timed sequence forwards")
    ap.add_argument("--max-gb", type=float, default=6.0, help="skip bigger sequence forwards")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = ap.parse_args(argv)
    t0 = time.time()
    try:
        rows = measure(args.preset, args.horizons, args.batch, args.warmup, args.reps, args.max_gb)
    except ValueError as e:  # unknown preset
        raise SystemExit(f"efficiency: {e}") from None
    paths = write(rows, Path(args.out), args.preset, ["experiments/efficiency.py", *argv],
                  time.time() - t0)  # fmt: skip
    print(paths["md"].read_text())
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return paths


if __name__ == "__main__":
    main()
