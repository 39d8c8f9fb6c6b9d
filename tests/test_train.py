"""python -m svm_jax.train: config overrides and their errors, resume after kill -9, NaN stop."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from svm_jax import config as config_lib
from svm_jax import train

SMALL = [
    "--model.vit_depth", "1", "--model.resnet_blocks", "1,1,1,1", "--model.decoder_layers", "1",
    "--train.phi_steps", "4", "--train.phi_specs", "64", "--train.phi_groups", "16",
    "--train.sum_steps", "4", "--train.sum_batch", "8", "--train.bc_window", "16",
    "--train.bc_batch", "2", "--train.bc_steps", "4", "--train.ckpt_every", "2",
    "--train.log_every", "1", "--env.task_bank_size", "16",
]  # fmt: skip
PHASES = ["--phases", "demos,text,summarizer,pretrain"]


def test_overrides_are_typed_and_bad_ones_name_the_field():
    cfg = config_lib.apply_overrides(
        config_lib.get_preset("tiny"),
        ["model.decoder=transformer", "model.resnet_blocks=1,1,1,1", "env.depth_noise=0.2",
         "train.bc_steps=7", "env.render_meshes=true"],
    )  # fmt: skip
    assert cfg.model.decoder == "transformer" and cfg.model.resnet_blocks == (1, 1, 1, 1)
    assert cfg.env.depth_noise == 0.2 and cfg.train.bc_steps == 7 and cfg.env.render_meshes
    assert config_lib.from_dict(json.loads(json.dumps(config_lib.to_dict(cfg)))) == cfg
    bad = {
        "model.decoderr=mamba": "model.decoderr",
        "model.decoder=rnn": "model.decoder",
        "train.bc_steps=many": "train.bc_steps",
        "env.render_meshes=maybe": "env.render_meshes",
        "model.vit_patch=5": "model.vit_patch",
        "cotrl.beam_samples=1": "cotrl.beam_samples",
        "model": "model",
    }
    for item, field in bad.items():
        with pytest.raises(config_lib.ConfigError, match=field.replace(".", r"\.")):
            config_lib.apply_overrides(config_lib.get_preset("tiny"), [item])


def test_cli_help_documents_fields_and_rejects_a_malformed_value(capsys):
    text = train.parser().format_help()
    assert "--model.decoder" in text and "mamba | transformer" in text
    assert "--train.ckpt_every" in text and "--cotrl.beam_width" in text
    with pytest.raises(SystemExit, match="model.decoder"):
        train.main(["--model.decoder", "lstm", "--run", "/nonexistent/never-created"])
    with pytest.raises(SystemExit, match="train.bc_steps"):
        train.main(["--train.bc_steps", "x", "--run", "/nonexistent/never-created"])
    assert not os.path.exists("/nonexistent/never-created")


def _train(args, env=None):
    e = dict(os.environ) | (env or {})
    return subprocess.run([sys.executable, "-m", "svm_jax.train", *args], env=e,
                          capture_output=True, text=True, timeout=1200)  # fmt: skip


def _rows(run, phase):
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [json.loads(x) for x in lines if json.loads(x)["phase"] == phase]


def test_resume_after_kill_9_matches_an_uninterrupted_run(tmp_path, expert_demo_dir):
    a, b = tmp_path / "a", tmp_path / "b"
    common = [*SMALL, *PHASES, "--demos", str(expert_demo_dir)]
    ra = _train(["--run", str(a), *common])
    assert ra.returncode == 0, ra.stderr[-3000:]
    rb = _train(["--run", str(b), *common], {"SVM_JAX_KILL_AT": "pretrain:2"})
    assert rb.returncode == -9, (rb.returncode, rb.stderr[-2000:])
    assert not (b / "phases" / "pretrain.json").exists()
    assert [r["step"] for r in _rows(b, "pretrain")] == [1, 2]
    rc = _train(["--resume", str(b)])
    assert rc.returncode == 0, rc.stderr[-3000:]
    assert "resumed at step 2" in rc.stdout
    assert "[demos] skipped" in rc.stdout and "[summarizer] skipped" in rc.stdout
    ma, mb = _rows(a, "pretrain"), _rows(b, "pretrain")
    assert [r["step"] for r in mb] == [1, 2, 3, 4]
    for x, y in zip(ma, mb, strict=True):  # CPU: bitwise the same computation
        assert x == y, (x, y)


def test_nan_loss_stops_naming_phase_and_step_and_keeps_the_checkpoint(tmp_path, expert_demo_dir):
    run = tmp_path / "nan"
    args = [*SMALL, *PHASES, "--demos", str(expert_demo_dir), "--train.ckpt_every", "1"]
    r = _train(["--run", str(run), *args, "--train.bc_lr", "1e30"])
    assert r.returncode != 0
    assert "training stopped: pretrain step" in r.stderr and "non-finite" in r.stderr
    assert "last good checkpoint is step" in r.stderr
    latest = list((run / "ckpt" / "pretrain" / "latest").iterdir())
    assert latest, "the last good checkpoint was removed"
    assert not (run / "phases" / "pretrain.json").exists()
