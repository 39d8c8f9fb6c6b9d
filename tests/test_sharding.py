"""svm_jax.sharding: the step on a forced 4-device CPU mesh matches 1 device, compiles
once, and its checkpoint restores onto 1 and 2 devices; mesh errors name the field.

The device count is fixed when jax starts, so the multi-device halves run in
subprocesses (``tests/sharding_worker.py``) with
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` added to the inherited flags.
Each BC-step compile costs ~25 s of CPU; the file compiles two.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from svm_jax import config as config_lib

ROOT = Path(__file__).resolve().parents[1]


def _worker(mode: str, out: Path, devices: int) -> dict:
    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "").replace("--xla_force_host_platform_device_count", "--x_")
    env["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={devices}".strip()
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = f"{ROOT}{os.pathsep}{env.get('PYTHONPATH', '')}"
    cmd = [sys.executable, str(ROOT / "tests" / "sharding_worker.py"), mode, str(out)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr[-4000:]
    name = {"restore": f"restore_{devices}.json", "cotrl": "cotrl.json"}.get(mode, "equiv.json")
    return json.loads((out / name).read_text())


@pytest.fixture(scope="module")
def equiv(tmp_path_factory):
    out = tmp_path_factory.mktemp("sharding")
    return out, _worker("equiv", out, 4)


def test_data_parallel_step_on_4_devices_matches_1_device(equiv):
    _, r = equiv
    assert r["devices"] == 4 and r["p4_devices"] == 4
    assert r["moved"] > 1e-3  # two AdamW steps moved the parameters ...
    assert r["diff_data4"] < 5e-5  # ... the same way on 1 and on 4 devices (float reassociation)
    assert r["diff_opt_data4"] < 5e-5
    assert r["rel_metrics_data4"] < 1e-5  # loss and gradient norm of both steps


def test_sharded_step_compiles_once(equiv):
    _, r = equiv
    assert r["cache_data4"] == 1  # 4 calls, one executable


def test_checkpoint_saved_on_4_devices_restores_on_1_and_2(equiv):
    out, r = equiv
    assert r["fsdp_split_leaves"] > r["n_leaves"] // 2  # the saved state was sharded
    for n in (1, 2):
        got = _worker("restore", out, n)
        assert got["devices"] == n and got["on_devices"] == n and got["same_layout"]
        assert got["diff"] == 0.0 and got["step"] == 2


def test_mesh_errors_name_the_field(equiv):
    _, r = equiv
    assert r["errors"]["mesh3"].startswith("mesh.data:") and "4 devices" in r["errors"]["mesh3"]
    assert r["errors"]["batch3"].startswith("mesh.data:")
    with pytest.raises(config_lib.ConfigError, match=r"mesh\.fsdp"):
        config_lib.apply_overrides(config_lib.get_preset("tiny"), ["mesh.fsdp=0"])
    with pytest.raises(config_lib.ConfigError, match=r"mesh\.data.*train\.bc_batch"):
        config_lib.apply_overrides(
            config_lib.get_preset("tiny"), ["mesh.data=4", "cotrl.num_envs=4", "train.bc_batch=6"]
        )


def test_fsdp_shards_each_leaf_on_its_largest_divisible_axis():
    from jax.sharding import PartitionSpec as P

    from svm_jax.sharding import _leaf_spec

    assert _leaf_spec((8, 6), 4) == P("fsdp")
    assert _leaf_spec((6, 12), 4) == P(None, "fsdp")
    assert _leaf_spec((4, 4), 2) == P("fsdp")  # ties: the first axis
    assert _leaf_spec((3, 5), 4) == P() and _leaf_spec((), 4) == P()
    assert _leaf_spec((8, 6), 1) == P()


def test_mesh_flags_on_the_cli_and_on_resume(tmp_path):
    from svm_jax import train

    assert "--mesh.data" in train.parser().format_help()
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(config_lib.to_dict(config_lib.get_preset("tiny"))))
    args = train.parser().parse_args(["--resume", str(run), "--mesh.data", "2"])
    cfg, _ = train.resolve(args)
    assert cfg.mesh.data == 2  # placement may change on resume ...
    args = train.parser().parse_args(["--resume", str(run), "--cotrl.lr", "1"])
    with pytest.raises(config_lib.ConfigError, match="mesh"):
        train.resolve(args)  # ... results may not
    old = json.loads((run / "config.json").read_text())
    del old["mesh"]  # a config.json from before the mesh section
    assert config_lib.from_dict(old).mesh == config_lib.MeshConfig()


@pytest.mark.slow
def test_fsdp_step_on_2x2_matches_1_device(tmp_path):
    r = _worker("equiv_fsdp", tmp_path, 4)
    assert r["diff_2x2"] < 5e-5 and r["cache_2x2"] == 1


@pytest.mark.slow
def test_cotrl_step_on_4_devices_matches_1_device(tmp_path):
    """The MJX CoT-RL step, B = 4 worlds split over 4 devices (2 MJX compiles: minutes)."""
    r = _worker("cotrl", tmp_path, 4)
    assert r["moved"] > 0 and r["cache_4"] == 1
    assert abs(r["clip_1"] - r["clip_4"]) < 1e-4  # the same worlds and candidates
    assert r["diff"] < 1e-4
