"""The notebooks execute top to bottom (nbclient) and write nothing into the repository."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]


def _repo_status() -> str:
    """Tracked changes and untracked, non-ignored files of the working tree."""
    return subprocess.run(["git", "status", "--porcelain", "--untracked-files=all"], cwd=ROOT,
                          capture_output=True, text=True, check=True).stdout  # fmt: skip


def _execute(name: str) -> list[str]:
    """Run notebooks/<name> in a fresh kernel; returns every cell's text/markdown output."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    path = ROOT / "notebooks" / name
    nb = nbformat.read(path, as_version=4)
    assert all(c.get("outputs", []) == [] for c in nb.cells if c.cell_type == "code"), (
        f"{name} is committed with outputs: clear them"
    )
    before = _repo_status()
    client = nbclient.NotebookClient(nb, timeout=900, kernel_name="python3",
                                     resources={"metadata": {"path": str(path.parent)}})  # fmt: skip
    client.execute()
    assert _repo_status() == before, f"executing {name} wrote into the repository"
    texts = []
    for c in nb.cells:
        for o in c.get("outputs", []):
            texts.append(o.get("text", "") + str(o.get("data", {}).get("text/markdown", "")))
            assert o.get("output_type") != "error"
    return texts


def test_profile_notebook_executes(monkeypatch):
    monkeypatch.setenv("SVM_JAX_PROFILE_HORIZONS", "4,16")
    monkeypatch.setenv("SVM_JAX_PROFILE_BATCH", "1")
    out = "\n".join(_execute("profile_scan_vs_attention.ipynb"))
    assert "8 rows in" in out
    assert "| Mamba recurrent step | per control step |" in out
    assert "| 1000 | 19.0 | 1003.9 |" in out  # carry bytes: the state is flat, the cache linear


@pytest.mark.slow
def test_rollouts_notebook_executes_without_a_run(monkeypatch, tmp_path):
    monkeypatch.setenv("SVM_JAX_RUN", str(tmp_path / "no-run"))
    monkeypatch.setenv("SVM_JAX_ROLLOUT_STEPS", "3")
    out = "\n".join(_execute("rollouts.ipynb"))
    assert "(missing: untrained policy)" in out
    assert "| candidate | motion primitives | summary | CLIPScore |" in out
    assert "| random |" in out
