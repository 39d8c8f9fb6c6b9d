"""CoT-RL raises the CLIPScore reward of a behaviour-cloned policy (slow: an MJX compile).

The benchmark is ``experiments/cotrl_clipscore.py --fixed`` over 3 seeds on a tiny run
(BUILD_NOTES); this test runs its measurement on one seed of a small run trained
here (demonstrations, text encoder and phi, summarizer, behaviour cloning). It does
not pass yet (a fall of 0.053 where it asks a rise of 0.05), so it is a strict xfail:
it reports XPASS, and fails, once CoT-RL raises the score.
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
STEPS = 20
MARGIN = 0.05
"""CLIPScore units (w = 2.5 scale). The fixed key makes the measurement deterministic:
an update that changes nothing gives exactly 0, so a rise above the margin needs one
that moves the policy toward higher-scoring candidates."""


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="issue 4: CoT-RL does not yet raise CLIPScore reliably; measured 0.463 -> 0.410 "
    "on this run (BUILD_NOTES, 'CoT-RL on one fixed batch')",
)
def test_cotrl_raises_the_clipscore_of_a_cloned_policy_on_a_fixed_batch(tmp_path, expert_demo_dir):
    import cotrl_clipscore

    run = tmp_path / "run"
    train.main(["--run", str(run), *SETUP, "--phases", "demos,text,summarizer,pretrain",
                "--demos", str(expert_demo_dir)])  # fmt: skip
    (row,) = cotrl_clipscore.measure(run, [0], STEPS, 1, RISE, fixed=True)
    print(row)
    assert len(row["curve"]) == STEPS + 1
    assert row["delta"] > MARGIN, row
