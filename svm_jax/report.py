"""Intervals and table cells for every report: Wilson for proportions, Student-t for means.

A success rate is a proportion of episodes, k successes out of n, and gets the Wilson
score interval (``wilson``, ``rate_ci``, ``fmt_rate``: "31.2 [18.0, 48.6]"): unlike
the normal approximation it stays inside [0, 1] and is not empty at 0/n or n/n
(0/16 is compatible with a rate of up to 19 %). Any other quantity (spatial error,
the fraction of a chain's subtasks done, a per-seed mean) is a mean over samples and
gets mean ± the 95 % Student-t half-width (``ci95``, ``fmt``: "12.3 ± 4.5").

Every result file starts with ``header``: command, preset, machine, device, commit
(with a dirty flag) and date, generated, never typed.
"""

from __future__ import annotations

import math
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def wilson(k: float, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval (lo, hi) of a proportion, k successes in n trials;
    (nan, nan) for n = 0. z = 1.96 is the 95 % interval."""
    if n <= 0:
        return float("nan"), float("nan")
    if not 0 <= k <= n:
        raise ValueError(f"wilson: k={k} successes out of n={n}")
    p, z2 = k / n, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return max(centre - half, 0.0), min(centre + half, 1.0)


def _counts(successes: np.ndarray | float, n: int | None) -> tuple[float, int]:
    """(k, n) from a per-episode 0/1 array [n], or from k and n."""
    if n is not None:
        return float(successes), int(n)
    s = np.asarray(successes, np.float64).reshape(-1)
    if not np.all((s == 0) | (s == 1)):
        raise ValueError("a success rate needs per-episode 0/1 outcomes; for a mean of "
                         "fractions use report.ci95 / report.fmt")  # fmt: skip
    return float(s.sum()), len(s)


def rate_ci(
    successes: np.ndarray | float, n: int | None = None, z: float = 1.96
) -> tuple[float, float, float]:
    """(rate, lo, hi) of per-episode outcomes successes [n] in {0, 1}, or of k = successes
    out of ``n``; lo, hi the Wilson interval. All nan for no episodes."""
    k, n = _counts(successes, n)
    lo, hi = wilson(k, n, z)
    return (k / n if n else float("nan")), lo, hi


def fmt_rate(
    successes: np.ndarray | float, n: int | None = None, scale: float = 100.0, digits: int = 1
) -> str:
    """A success rate with its Wilson 95 % interval, "31.2 [18.0, 48.6]" (per cent by
    default); "-" for no episodes. ``successes``: per-episode 0/1 [n], or k with ``n``."""
    p, lo, hi = rate_ci(successes, n)
    if math.isnan(p):
        return "-"
    return f"{p * scale:.{digits}f} [{lo * scale:.{digits}f}, {hi * scale:.{digits}f}]"


def ci95(x: np.ndarray) -> tuple[float, float]:
    """Mean of x [n] and the half-width of its 95 % Student-t interval (n - 1 degrees of
    freedom); the half-width is nan below 2 samples, the mean too for none."""
    from scipy import stats

    x = np.asarray(x, np.float64).reshape(-1)
    if len(x) < 2:
        return float(x.mean()) if len(x) else float("nan"), float("nan")
    t = float(stats.t.ppf(0.975, len(x) - 1))
    return float(x.mean()), t * float(x.std(ddof=1)) / math.sqrt(len(x))


def paired_bootstrap(
    before: np.ndarray, after: np.ndarray, n_boot: int = 10000, seed: int = 0
) -> tuple[float, float, float]:
    """Mean of after - before and its 95 % percentile-bootstrap interval, resampling
    rows (the paired units: episodes, keys) with replacement. before / after: [n] or
    [n, r] (r repeats of each unit, e.g. seeds on the same episodes, resampled together
    with their row). Returns (mean, lo, hi); nan for no rows."""
    d = np.asarray(after, np.float64) - np.asarray(before, np.float64)
    d = d.reshape(len(d), -1).mean(axis=1)
    if len(d) == 0:
        return float("nan"), float("nan"), float("nan")
    idx = np.random.default_rng(seed).integers(0, len(d), (n_boot, len(d)))
    lo, hi = np.percentile(d[idx].mean(axis=1), [2.5, 97.5])
    return float(d.mean()), float(lo), float(hi)


def fmt(x: np.ndarray, scale: float = 1.0, digits: int = 1) -> str:
    """Mean ± 95 % Student-t half-width of x * scale over its finite values (a diverged
    episode's spatial error is NaN: ``demos.sanitize``), "12.3 ± 4.5" (not for success
    rates: ``fmt_rate``)."""
    x = np.asarray(x, np.float64).reshape(-1)
    m, h = ci95(x[np.isfinite(x)] * scale)
    return f"{m:.{digits}f} ± {h:.{digits}f}"


# --------------------------------------------------------------------------- provenance

REPO = Path(__file__).resolve().parents[1]


def commit() -> str:
    """``git rev-parse HEAD`` of the repository (``+dirty`` with uncommitted changes).
    ``$SVM_JAX_COMMIT``, where set, names the commit of a tree shipped to a remote
    machine and wins: such a copy's ``.git`` may be missing or older than its files.
    Neither: "unknown"."""
    shipped = os.environ.get("SVM_JAX_COMMIT", "")
    if shipped:
        return f"{shipped} (SVM_JAX_COMMIT: a shipped copy)"
    try:
        run = lambda *a: subprocess.run(["git", *a], cwd=REPO, capture_output=True, text=True)
        head = run("rev-parse", "HEAD").stdout.strip()
        if not head:
            return "unknown"
        dirty = run("status", "--porcelain", "--untracked-files=no").stdout.strip()
        return head + ("+dirty" if dirty else "")
    except OSError:
        return "unknown"


def machine() -> str:
    """Host, CPU, core count and 1-minute load, e.g. ``vm, x86_64, 2 CPU cores, load 1.9``
    (timings on a shared machine are only comparable at similar load)."""
    load = f", load {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
    return f"{platform.node()}, {platform.machine()}, {os.cpu_count()} CPU cores{load}"


def device() -> str:
    """The first JAX device (kind and platform) and the number of devices."""
    import jax

    d = jax.devices()
    return f"{d[0].device_kind} ({d[0].platform}) x{len(d)}, jax {jax.__version__}"


def header(title: str, preset: str, argv: list[str] | None = None) -> str:
    """A markdown header: title, then command, preset, machine, device, commit, date."""
    argv = sys.argv if argv is None else argv
    cmd = "python " + " ".join(shlex.quote(a) for a in argv)
    lines = [f"# {title}", "",
             f"- command: `{cmd}`", f"- preset: {preset}", f"- machine: {machine()}",
             f"- device: {device()}", f"- commit: {commit()}",
             f"- date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}", ""]  # fmt: skip
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- tables


def progress(total: int, desc: str, initial: int = 0, unit: str = "it"):
    """A tqdm bar on stderr with its rate and ETA; on a terminal it redraws in place,
    elsewhere (logs, CI) it prints a line at most every 2 seconds."""
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=unit, mininterval=2.0,
                dynamic_ncols=True, disable=None if sys.stderr.isatty() else False,
                file=sys.stderr)  # fmt: skip


def markdown_table(cols: list[str], rows: list) -> list[str]:
    """A markdown table's lines: header, rule and one line per row; a row is a dict
    keyed by ``cols`` or a sequence in their order."""
    cells = lambda r: [r[c] for c in cols] if isinstance(r, dict) else list(r)
    return ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols),
            *("| " + " | ".join(str(x) for x in cells(r)) + " |" for r in rows)]  # fmt: skip


def markdown_report(
    title: str, preset: str, notes: list[str], cols: list[str], rows: list,
    path: str | Path | None = None,
) -> str:  # fmt: skip
    """A result file's text: ``header`` (generated provenance), the ``notes`` lines (what
    was measured, how), then the table; written to ``path`` when given."""
    text = "\n".join([header(title, preset), *notes, "", *markdown_table(cols, rows)]) + "\n"
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text)
    return text


def write_csv(path: str | Path, rows: list[dict]) -> None:
    """``rows`` (dicts with the same keys) as a CSV with a header line."""
    import csv

    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
