"""svm_jax.report: Wilson intervals for success rates, Student-t for means, against scipy;
the generated provenance header of result files; the table writers."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from scipy import stats

from svm_jax import report

CASES = [(0, 16), (1, 16), (5, 16), (8, 16), (15, 16), (16, 16), (0, 1), (1, 1), (3, 7),
         (14, 16), (244, 256), (50, 100)]  # fmt: skip


@pytest.mark.parametrize("k, n", CASES)
def test_wilson_matches_scipy_binomtest(k, n):
    ref = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    lo, hi = report.wilson(k, n, z=stats.norm.ppf(0.975))
    assert lo == pytest.approx(ref.low, abs=1e-12) and hi == pytest.approx(ref.high, abs=1e-12)
    lo, hi = report.wilson(k, n)  # z = 1.96
    assert lo == pytest.approx(ref.low, abs=1e-4) and hi == pytest.approx(ref.high, abs=1e-4)
    assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_wilson_is_not_empty_at_the_ends_and_nan_without_trials():
    lo, hi = report.wilson(0, 16)
    assert lo == 0.0 and hi == pytest.approx(0.194, abs=1e-3)  # 0/16: up to 19 % still fits
    lo, hi = report.wilson(16, 16)
    assert hi == 1.0 and lo == pytest.approx(0.806, abs=1e-3)
    assert all(math.isnan(v) for v in report.wilson(0, 0))
    with pytest.raises(ValueError, match="k=17"):
        report.wilson(17, 16)


def test_fmt_rate_from_outcomes_or_counts():
    outcomes = (np.arange(16) < 5).astype(np.float32)
    ref = stats.binomtest(5, 16).proportion_ci(method="wilson")
    want = f"31.2 [{100 * ref.low:.1f}, {100 * ref.high:.1f}]"
    assert report.fmt_rate(outcomes) == want == report.fmt_rate(5, 16)
    assert report.fmt_rate(np.zeros(16)) == "0.0 [0.0, 19.4]"
    assert report.fmt_rate(np.ones(4), scale=1.0, digits=2) == "1.00 [0.51, 1.00]"
    assert report.fmt_rate(np.zeros(0)) == "-"
    with pytest.raises(ValueError, match="0/1 outcomes"):
        report.fmt_rate(np.array([0.5, 1.0]))  # a mean of fractions is not a proportion


def test_ci95_is_the_student_t_interval():
    x = np.array([3.0, 1.0, 4.0, 1.0, 5.0])
    m, h = report.ci95(x)
    lo, hi = stats.t.interval(0.95, len(x) - 1, loc=x.mean(), scale=stats.sem(x))
    assert m == pytest.approx(x.mean()) and h == pytest.approx((hi - lo) / 2, rel=1e-12)
    assert report.fmt(x, scale=10.0) == f"{10 * m:.1f} ± {10 * h:.1f}"
    assert math.isnan(report.ci95(np.ones(1))[1]) and math.isnan(report.ci95(np.zeros(0))[0])


def test_eval_row_of_no_success_shows_a_nonzero_upper_bound():
    from svm_jax import evaluate

    n = 16
    res = {"success": np.zeros(n, np.float32), "spatial_error_cm": np.linspace(5, 20, n),
           "subtasks": np.zeros(n), "n_subtasks": np.ones(n)}  # fmt: skip
    row = evaluate._row("policy", res)
    assert row["success"] == 0.0 and row["episodes"] == n
    assert row["success_pct"] == "0.0 [0.0, 19.4]"
    assert row["spatial_error_cm"] == report.fmt(res["spatial_error_cm"])
    assert row["subtasks_pct"].endswith("± 0.0")  # a mean of fractions: mean ± t


def test_evaluate_tables_start_with_a_generated_header(tmp_path):
    from svm_jax.evaluate import write_table

    head = report.header("Evaluation of runs/x", "tiny", ["-m", "svm_jax.evaluate", "--run", "x y"])
    rows = [{"policy": "policy", "success %": "12.5 [3.5, 36.0]", "success": 0.125}]
    table = write_table(tmp_path / "table1", "Table 1", rows, header=head)
    text = (tmp_path / "table1.md").read_text()
    assert text == head + table and table.startswith("### Table 1")
    assert "- command: `python -m svm_jax.evaluate --run 'x y'`" in text
    assert re.search(r"- commit: ([0-9a-f]{40}(\+dirty)?|unknown)", text)
    assert re.search(r"- date: \d{4}-\d\d-\d\d \d\d:\d\d UTC", text)
    assert (tmp_path / "table1.csv").read_text().splitlines()[0] == "policy,success %"


def test_paired_bootstrap_matches_the_normal_interval_of_a_large_paired_sample():
    """The percentile bootstrap of a mean paired difference: zero-width when nothing
    changes, and at n = 4000 within 0.005 of the normal interval mean ± 1.96 sd / sqrt(n);
    repeats of a unit (seeds on one episode) are averaged within their row."""
    rng = np.random.default_rng(1)
    a = (rng.random(4000) < 0.3).astype(float)
    assert report.paired_bootstrap(a, a) == (0.0, 0.0, 0.0)
    b = np.where(rng.random(4000) < 0.2, 1.0 - a, a)  # 20 % of outcomes flipped
    m, lo, hi = report.paired_bootstrap(a, b, n_boot=4000)
    d = b - a
    half = 1.96 * d.std(ddof=1) / np.sqrt(len(d))
    assert m == pytest.approx(d.mean())
    assert lo == pytest.approx(d.mean() - half, abs=0.005)
    assert hi == pytest.approx(d.mean() + half, abs=0.005)
    two = report.paired_bootstrap(np.stack([a, a], 1), np.stack([b, a], 1), n_boot=100)
    assert two[0] == pytest.approx(d.mean() / 2)


def test_markdown_table_and_csv_write_the_same_rows(tmp_path):
    import csv

    rows = [{"cap": 8, "missed": 0}, {"cap": 4, "missed": 13}]
    lines = report.markdown_table(["cap", "missed"], rows)
    assert lines == ["| cap | missed |", "|---|---|", "| 8 | 0 |", "| 4 | 13 |"]
    assert report.markdown_table(["a", "b"], [("x", 1.5)])[2] == "| x | 1.5 |"
    report.write_csv(tmp_path / "t.csv", rows)
    back = list(csv.DictReader(open(tmp_path / "t.csv")))
    assert back == [{"cap": "8", "missed": "0"}, {"cap": "4", "missed": "13"}]


def test_markdown_report_is_header_notes_then_table_and_writes_only_when_asked(tmp_path):
    from svm_jax import report

    text = report.markdown_report("T", "tiny", ["- note"], ["a", "b"], [[1, 2]])
    lines = text.splitlines()
    assert lines[0] == "# T" and any(x.startswith("- commit: ") for x in lines)
    assert lines[-5:-2] == ["- note", "", "| a | b |"]
    assert lines[-2:] == ["|---|---|", "| 1 | 2 |"] and not list(tmp_path.iterdir())
    path = tmp_path / "sub" / "r.md"
    assert report.markdown_report("T", "tiny", [], ["a"], [[1]], path) == path.read_text()
