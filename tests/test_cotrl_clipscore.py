"""CoT-RL on a tiny-preset run trained here (slow: MJX compiles): its reward rises, and
task success does not fall.

``test_cotrl_raises_the_mean_clipscore_on_the_tiny_preset``: the benchmark's measurement
(``research/cotrl_clipscore.py``) on seed 0, 60 steps, the mean CLIPScore over 16
fixed evaluation keys of 8 worlds each, before and after; the lower bound of the paired
95 % interval over the keys must be above 0. Measured on copies of such a run on this
CPU: +0.105 ± 0.050 and +0.101 ± 0.076. With 4 keys the interval was ± 0.14, too wide
to say anything.

``test_cotrl_does_not_lower_task_success_on_the_tiny_preset``: the same run, 4 CoT-RL
steps of the train command (``experiments/cotrl_success.py``), success on 32 layouts of
the eval bank before and after; the paired bootstrap interval of the difference must
reach 0 (a fall beyond the interval fails). The reward rising does not by itself mean
more tasks done: ``experiments/results/reward_validity_tiny*.md`` measure how little it
tracks success.

A strict xfail that CoT-RL lowered the CLIPScore of a weaker start (4 demonstrations,
40 BC steps: 0.459 -> 0.320) was removed: a policy that never succeeds gives the reward
nothing to climb toward, and the score of such a policy says nothing about success
(BUILD_NOTES, CoT-RL).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from svm_jax import train

for _folder in ("experiments", "research"):  # cotrl_success.py, cotrl_clipscore.py
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / _folder))

RISE = ["cotrl.num_envs=8", "cotrl.beam_width=8", "cotrl.beam_samples=8",
        "cotrl.advantage=group", "cotrl.lr=1e-4"]  # fmt: skip
"""The benchmark's CoT-RL setting: 8 worlds x 8 candidates, group-relative advantages."""
STEPS = 60
EVAL_KEYS = 16
SUCCESS_STEPS = 4
SUCCESS_EPISODES = 32


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A tiny-preset run trained here with the preset's own sizes, up to pretraining."""
    run = tmp_path_factory.mktemp("tiny") / "run"
    train.main(["--run", str(run), "--phases", "demos,text,summarizer,pretrain"])
    return run


@pytest.mark.slow
def test_cotrl_raises_the_mean_clipscore_on_the_tiny_preset(tiny_run):
    import cotrl_clipscore

    (row,) = cotrl_clipscore.measure(tiny_run, [0], STEPS, EVAL_KEYS, RISE, fixed=False)
    print(row)
    assert row["steps"] == STEPS and row["eval_keys"] == EVAL_KEYS
    assert row["delta"] - row["delta_ci95"] > 0, row


@pytest.mark.slow
def test_cotrl_does_not_lower_task_success_on_the_tiny_preset(tiny_run):
    import cotrl_success

    from svm_jax.report import paired_bootstrap

    _, rows = cotrl_success.measure(tiny_run, [SUCCESS_STEPS], [0], SUCCESS_EPISODES, [])
    before, after = rows["before"], rows["after"][(SUCCESS_STEPS, 0)]
    assert before.shape == after.shape == (SUCCESS_EPISODES,)
    mean, lo, hi = paired_bootstrap(before, after)
    print(f"success {before.mean():.3f} -> {after.mean():.3f}: {mean:+.3f} [{lo:+.3f}, {hi:+.3f}]")
    assert hi >= 0, (mean, lo, hi)
