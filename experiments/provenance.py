"""The header every experiment report starts with: command, preset, machine, device, commit.

Scripts under ``experiments/`` import it as ``provenance`` (their folder is first on
``sys.path`` when run as ``python experiments/NAME.py``).
"""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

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
