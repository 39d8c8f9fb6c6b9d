"""CoT-RL raises the CLIPScore reward of a behaviour-cloned policy (slow: MJX compiles).

The benchmark is ``experiments/cotrl_clipscore.py`` over 3 seeds on a tiny run, 60
steps, the mean over 8 fixed evaluation keys of 8 worlds each (BUILD_NOTES, "CoT-RL's
CLIPScore rise"); this test runs the same measurement on one seed of a small run
trained here (demonstrations, text encoder and phi, summarizer, behaviour cloning).
On that run, with PPO's entropy bonus at 0.01 (the default then), it fell (0.459 -> 0.137
after 60 steps, 0.141 after 30; the policy's entropy rose 0.5 nats in 30 steps) where the
tiny run rises on every seed. With the bonus off (now the default) it still falls,
less: 0.459 -> 0.445 after 30 steps, 0.320 after 60 (the training batches' CLIPScore
rose, 0.347 -> 0.408 mean over the first / last 30 steps). So it stays a strict xfail:
it reports XPASS, and fails, once CoT-RL raises the score from this weaker policy.

``test_cotrl_raises_the_mean_clipscore_on_the_tiny_preset`` is the issue's test: a
tiny-preset run trained here with the preset's own sizes (32 expert demonstrations,
150 BC steps), then the benchmark's measurement on seed 0 with the current defaults
(no entropy bonus), over 16 evaluation keys. The same measurement on a copy of such a
run, this CPU: +0.105 ± 0.050 with six-DoF control, +0.101 ± 0.076 with upright control
(95 %, paired over the 16 keys; BUILD_NOTES, "CoT-RL's CLIPScore rise"). With 4 keys the paired
interval was ± 0.14, wide enough that a freshly trained run read +0.019 and failed.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from svm_jax import train

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

SETUP = [
    "--model.vit_depth", "1", "--model.resnet_blocks", "1,1,1,1", "--model.decoder_layers", "1",
    "--train.phi_steps", "60", "--train.phi_specs", "256", "--train.phi_groups", "32",
    "--train.sum_steps", "150", "--train.sum_batch", "16", "--train.bc_window", "16",
    "--train.bc_batch", "4", "--train.bc_steps", "40", "--train.ckpt_every", "40",
    "--train.log_every", "10", "--env.task_bank_size", "16",
]  # fmt: skip
RISE = ["cotrl.num_envs=8", "cotrl.beam_width=8", "cotrl.beam_samples=8",
        "cotrl.advantage=group", "cotrl.lr=1e-4"]  # fmt: skip
"""The benchmark's CoT-RL setting: 8 worlds x 8 candidates, group-relative advantages."""
STEPS = 60
EVAL_KEYS = 4
MARGIN = 0.03
"""CLIPScore units (w = 2.5 scale). Before and after are measured on the same evaluation
keys (the same 4 x 8 worlds and sampling noise), so an update that changes nothing gives
exactly 0, and one that climbs the wrong way (or follows noise) gives <= 0 in
expectation; the tiny benchmark's rise is 0.061 ± 0.001 over 3 seeds."""


def _assert_rise(run, keys=EVAL_KEYS):
    """The benchmark's measurement on seed 0: the mean CLIPScore rises by more than MARGIN."""
    import cotrl_clipscore

    (row,) = cotrl_clipscore.measure(run, [0], STEPS, keys, RISE, fixed=False)
    print(row)
    assert row["steps"] == STEPS and row["eval_keys"] == keys
    assert row["delta"] > MARGIN, row


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="issue 4: from this small run (4 demonstrations, 40 BC steps) 60 CoT-RL steps "
    "lower the mean CLIPScore: 0.459 -> 0.320 without the entropy bonus, 0.137 with it "
    "(BUILD_NOTES, 'CoT-RL's CLIPScore rise')",
)
def test_cotrl_raises_the_mean_clipscore_of_a_cloned_policy(tmp_path, expert_demo_dir):
    run = tmp_path / "run"
    train.main(["--run", str(run), *SETUP, "--phases", "demos,text,summarizer,pretrain",
                "--demos", str(expert_demo_dir)])  # fmt: skip
    _assert_rise(run)


@pytest.mark.slow
def test_cotrl_raises_the_mean_clipscore_on_the_tiny_preset(tmp_path):
    run = tmp_path / "run"
    train.main(["--run", str(run), "--phases", "demos,text,summarizer,pretrain"])
    _assert_rise(run, keys=16)
