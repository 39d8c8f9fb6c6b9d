"""The header every experiment report starts with (``svm_jax.report.header``): command,
preset, machine, device, commit.

Scripts under ``experiments/`` import it as ``provenance`` (their folder is first on
``sys.path`` when run as ``python experiments/NAME.py``).
"""

from pathlib import Path

from svm_jax.report import commit, device, header, machine

REPO = Path(__file__).resolve().parents[1]
"""The repository these scripts live in (their default output folder is under it)."""

__all__ = ["REPO", "commit", "device", "header", "machine"]
