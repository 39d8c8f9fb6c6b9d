"""The experiment scripts: efficiency.py writes Table 3 and its plots; robustness.py's errors."""

from __future__ import annotations

import csv
import importlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).parents[1]


def _script(name: str):
    """Import ``experiments/<name>.py`` or ``research/<name>.py`` (its folder on sys.path,
    as when run as a script)."""
    folder = next(
        d for d in (REPO / "experiments", REPO / "research") if (d / f"{name}.py").exists()
    )
    if str(folder) not in sys.path:
        sys.path.insert(0, str(folder))
    return importlib.import_module(name)


def test_efficiency_writes_table3_csv_and_plots(tmp_path):
    eff = _script("efficiency")
    argv = ["--horizons", "2,4", "--batch", "1", "--reps", "1", "--warmup", "0"]
    paths = eff.main([*argv, "--out", str(tmp_path)])
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "efficiency_tiny.csv", "efficiency_tiny.md",
        "efficiency_tiny_memory.png", "efficiency_tiny_runtime.png"]  # fmt: skip
    rows = list(csv.DictReader(paths["csv"].open()))
    got = sorted((r["decoder"], r["mode"], int(r["horizon"])) for r in rows)
    want = sorted((d, m, h) for d in ("mamba", "transformer") for m in ("step", "sequence")
                  for h in (2, 4))  # fmt: skip
    assert got == want
    for r in rows:
        ms = r["ms_per_step"] if r["mode"] == "step" else r["ms_per_sequence"]
        assert float(ms) > 0 and int(r["compiled_peak_bytes"]) > 0
    md = paths["md"].read_text()
    for needle in ("- command: `python experiments/efficiency.py --horizons 2,4", "- commit: ",
                   "- preset: tiny", "- device: ", "| h = 2 | h = 4 |", "Mamba recurrent step",
                   "Transformer KV-cache step", "Mamba parallel scan",
                   "Transformer full attention"):  # fmt: skip
        assert needle in md
    for kind in ("runtime", "memory"):
        assert paths[kind].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the KV cache grows with the horizon, the Mamba state does not
    mem = {(r["decoder"], r["mode"], int(r["horizon"])): int(r["argument_size_in_bytes"])
           for r in rows}  # fmt: skip
    assert mem[("transformer", "step", 4)] > mem[("transformer", "step", 2)]
    assert mem[("mamba", "step", 4)] == mem[("mamba", "step", 2)]


def test_efficiency_rejects_bad_horizons(capsys):
    eff = _script("efficiency")
    with pytest.raises(SystemExit):
        eff.main(["--horizons", "10,x"])
    assert "expected comma-separated integers" in capsys.readouterr().err


def _robustness_error(argv: list[str]) -> str:
    rob = _script("robustness")
    with pytest.raises(SystemExit) as e:
        rob.main(argv)
    return str(e.value)


def test_robustness_missing_run_dir_is_a_clear_error(tmp_path):
    msg = _robustness_error(["--run", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert msg == f"robustness: --run {tmp_path / 'nope'}: no such run directory"
    msg = _robustness_error(["--run", str(tmp_path), "--out", str(tmp_path / "o")])
    assert "config.json does not exist (not a run directory)" in msg
    assert not (tmp_path / "o").exists()  # nothing written on errors


def test_robustness_untrained_run_names_the_missing_phase(tmp_path):
    from svm_jax import config as config_lib

    run = tmp_path / "run"
    run.mkdir()
    cfg = config_lib.get_preset("tiny")
    (run / "config.json").write_text(json.dumps(config_lib.to_dict(cfg)))
    msg = _robustness_error(["--run", str(run), "--out", str(tmp_path / "o")])
    assert msg.startswith("robustness: ") and "run the text phase first" in msg
    assert sorted(p.name for p in run.iterdir()) == ["config.json"]


def test_robustness_writes_tables_csv_and_plot_under_out(tmp_path, monkeypatch):
    """The report path on recorded conditions (rollouts faked: no MJX compile)."""
    import numpy as np

    from svm_jax import config as config_lib
    from svm_jax import evaluate

    rob = _script("robustness")
    run = tmp_path / "myrun"
    run.mkdir()
    cfg = config_lib.get_preset("tiny")
    monkeypatch.setattr(rob, "load", lambda run, runs, which: (cfg, None, [None]))

    def fake_condition(self, split, gif=0, **overrides):
        rate = {"policy": 0.25, "expert": 0.75, "random": 0.0}
        n = self.episodes
        return {p: {"success": (np.arange(n) < r * n).astype(np.float32),
                    "spatial_error_cm": np.full(n, 10.0 * (1 - r))} for p, r in rate.items()}  # fmt: skip

    monkeypatch.setattr(evaluate.Evaluator, "condition", fake_condition)
    out = tmp_path / "out"
    rob.main(["--run", str(run), "--episodes", "4", "--out", str(out)])
    assert sorted(p.name for p in out.iterdir()) == [
        "robustness_myrun.csv", "robustness_myrun.md", "robustness_myrun.png"]  # fmt: skip
    assert sorted(p.name for p in run.iterdir()) == []  # nothing written into the run
    md = (out / "robustness_myrun.md").read_text()
    for needle in ("### Table 4: robustness", "### Table 5: canonical vs paraphrased",
                   "| expert | 75.0 [", "- command: `python experiments/robustness.py --run"):  # fmt: skip
        assert needle in md
    rows = list(csv.DictReader((out / "robustness_myrun.csv").open()))
    conds = sorted({r["condition"] for r in rows})
    assert conds == sorted(["distractors=medium", "distractors=high", "depth_noise=0.1",
                            "depth_noise=0.2", "paraphrase=canonical", "paraphrase=heldout"])  # fmt: skip
    assert len(rows) == 18 and {r["table"] for r in rows} == {"4", "5"}
    pol = [r for r in rows if r["policy"] == "policy"]
    assert all(float(r["success_pct"]) == 25.0 and r["episodes"] == "4" for r in pol)
    lo, hi = (float(pol[0][f"success_pct_{e}"]) for e in ("lo", "hi"))
    assert 0.0 < lo < 25.0 < hi < 100.0  # the Wilson interval of 1/4, asymmetric
    assert "| random | 0.0 [0.0, " in md  # 0/4 still has an upper bound


def test_bc_state_fits_and_refuses_too_few_successful_episodes():
    bc = _script("bc_state")
    rng = np.random.default_rng(0)
    n, t, d = 6, 10, 5
    data = {"S": rng.normal(size=(n, t, d)).astype(np.float32),
            "V": np.ones((n, t), np.float32), "success": np.array([1, 0, 1, 1, 0, 1.0])}  # fmt: skip
    data["A"] = np.tanh(data["S"] @ rng.normal(size=(d, 7))).astype(np.float32)
    x, y = bc.demo_pairs(data, 4)
    assert x.shape == (4 * t, d) and y.shape == (4 * t, 7)
    np.testing.assert_array_equal(x[:t], data["S"][0])  # the first successful episodes
    np.testing.assert_array_equal(x[t : 2 * t], data["S"][2])
    params, mse, pairs = bc.fit(x, y, steps=300, seed=0)
    assert pairs == 4 * t and mse < 0.1 * float(np.var(y))
    # input noise: a smoother, looser fit of the same pairs, reproducible from the seed
    noisy, noisy_mse, _ = bc.fit(x, y, steps=300, seed=0, noise=0.5)
    again, _, _ = bc.fit(x, y, steps=300, seed=0, noise=0.5)
    a, b = bc.mlp_action(noisy, x), bc.mlp_action(again, x)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert noisy_mse > mse and float(np.mean((np.asarray(a) - y) ** 2)) > mse
    with pytest.raises(ValueError, match="only 4 successful expert episodes; --sizes asks for 5"):
        bc.demo_pairs(data, 5)
    # held out: the last successful episodes, never in a training set
    x, _ = bc.demo_pairs(data, 3, holdout=1)
    xh, yh = bc.holdout_pairs(data, 1)
    np.testing.assert_array_equal(xh, data["S"][5])
    np.testing.assert_array_equal(yh, data["A"][5])
    np.testing.assert_array_equal(x[2 * t :], data["S"][3])
    with pytest.raises(ValueError, match="only 3 successful expert episodes besides the 1 held"):
        bc.demo_pairs(data, 4, holdout=1)


def test_bc_state_variant_names_its_controller_and_file_stem():
    """Results of the hand controller never overwrite the default's: the stem names it."""
    bc = _script("bc_state")
    default = bc.variant_name(bc.parse(["--chunks", "1", "--dagger", "1"]))
    hand = bc.variant_name(bc.parse(["--chunks", "1", "--dagger", "1", "--control", "hand",
                                     "--hand-step", "0.05"]))  # fmt: skip
    assert default == "relative_chunks1_dagger1"
    assert hand == "relative_hand0p05_chunks1_dagger1"


def test_bc_state_action_chunks_and_their_execution():
    """``--chunks``: the targets are the next H actions (the last valid one repeated past
    the episode's end), and the MLP's chunk is executed by ``agent.ensemble_step``
    (tests/test_agent.py checks both of its modes)."""
    import jax.numpy as jnp

    from svm_jax import agent

    bc = _script("bc_state")
    a = np.arange(2 * 4 * 7, dtype=np.float32).reshape(2, 4, 7)
    v = np.array([[1, 1, 1, 1], [1, 1, 0, 0]], np.float32)
    c = bc.chunk_actions(a, v, 3).reshape(2, 4, 3, 7)
    np.testing.assert_array_equal(bc.chunk_actions(a, v, 1)[v > 0], a[v > 0])
    np.testing.assert_array_equal(c[0, 1], a[0, 1:4])
    np.testing.assert_array_equal(c[0, 3], a[0, [3, 3, 3]])
    np.testing.assert_array_equal(c[1, 0], a[1, [0, 1, 1]])  # episode 1 ends at step 1

    # a "network" whose chunk is its input (identity weights): chunk_actor executes it
    h = 3
    params = {"net": [(jnp.eye(h * 7), jnp.zeros(h * 7))], "mu": jnp.zeros(h * 7),
              "sd": jnp.ones(h * 7)}  # fmt: skip
    chunk = np.random.default_rng(0).uniform(-1, 1, (h, 7)).astype(np.float32)
    act, carry = bc.chunk_actor(
        params, jnp.asarray(chunk.reshape(-1)), agent.ensemble_carry(h), -1.0
    )
    np.testing.assert_allclose(act, chunk[0], rtol=1e-6)
    act, _ = bc.chunk_actor(params, jnp.zeros(h * 7), carry, -1.0)
    np.testing.assert_allclose(act, chunk[1], rtol=1e-6)  # open loop: the chunk, not the input


def test_cotrl_clipscore_slope_matches_scipy_linregress():
    from scipy import stats

    cs = _script("cotrl_clipscore")
    for n in (60, 6):  # the half-width is t(0.975, n - 2) standard errors (2.78 at n = 6)
        y = np.random.default_rng(0).normal(size=n) * 0.15 + 0.002 * np.arange(n)
        want = stats.linregress(np.arange(n), y)
        b, half = cs.slope(list(y))
        assert b == pytest.approx(want.slope, abs=1e-5)
        assert half == pytest.approx(stats.t.ppf(0.975, n - 2) * want.stderr, abs=1e-5)
    assert np.isnan(cs.slope([0.1, 0.2])).all()


def test_bc_state_relative_features_pick_the_task_objects():
    import jax.numpy as jnp

    from svm_jax.config import PROPRIO_DIM

    bc = _script("bc_state")
    k, p = 3, PROPRIO_DIM  # objects, proprio columns (the commanded pose included)
    proprio = np.arange(p, dtype=np.float32)  # the hand at (0, 1, 2)
    objs = np.arange(k * 6, dtype=np.float32).reshape(k, 6) + 100.0
    fam, a, b = np.eye(5)[3], np.eye(k)[2], np.eye(k)[0]
    rest = np.array([7.0, 8.0, 9.0])
    s = np.concatenate([proprio, objs.ravel(), fam, a, b, rest]).astype(np.float32)
    want = np.concatenate(
        [proprio, objs[2, :3] - proprio[:3], objs[2, 3:], objs[0, :3] - proprio[:3], objs[0, 3:],
         fam, rest]
    )  # fmt: skip
    np.testing.assert_array_equal(bc.relative_features(s, k), want)
    batch = np.stack([s, s])[None]  # [1, 2, D]: leading axes kept, numpy and jax agree
    np.testing.assert_array_equal(
        bc.relative_features(batch, k), np.broadcast_to(want, (1, 2, len(want)))
    )
    np.testing.assert_allclose(
        bc.relative_features(jnp.asarray(batch), k), bc.relative_features(batch, k)
    )
    # egocentric: the same without the hand's x and y (the proprio's first two columns)
    np.testing.assert_array_equal(bc.egocentric_features(s, k), want[2:])


def test_bc_state_dagger_chunk_labels_are_the_windowed_expert_labels():
    """A labelled closed-loop episode's pairs: every valid visited state, labelled with the
    expert's labels at the visited states t .. t + H - 1 of its own episode (the last
    valid one repeated past its end); invalid steps (after the episode ended) dropped."""
    bc = _script("bc_state")
    rng = np.random.default_rng(0)
    e, t, d, h = 3, 6, 4, 3
    ep = {"S": rng.normal(size=(e, t, d)), "A": rng.normal(size=(e, t, 7)),
          "V": np.array([[1, 1, 1, 1, 1, 1], [1, 1, 1, 0, 0, 0], [1, 0, 0, 0, 0, 0.0]])}  # fmt: skip
    x, y = bc.dagger_pairs(ep, h)
    want_x, want_y = [], []
    for i in range(e):
        n = int(ep["V"][i].sum())
        for s in range(n):
            want_x.append(ep["S"][i, s])
            want_y.append(np.concatenate([ep["A"][i, min(s + j, n - 1)] for j in range(h)]))
    np.testing.assert_array_equal(x, np.stack(want_x))
    np.testing.assert_array_equal(y, np.stack(want_y))
    x1, y1 = bc.dagger_pairs(ep, 1)  # one-step: the label itself
    np.testing.assert_array_equal(y1, ep["A"][ep["V"] > 0])
    assert len(x) == len(x1) == 6 + 3 + 1


def test_bc_state_failure_summary_gives_family_rates_and_mode_counts():
    from types import SimpleNamespace

    from svm_jax.env import expert as expert_lib
    from svm_jax.env.spec import ChainSpec

    bc = _script("bc_state")
    specs = [SimpleNamespace(family="push"), SimpleNamespace(family="inside"),
             ChainSpec(tasks=()), SimpleNamespace(family="stack")]  # fmt: skip
    modes = {m: i for i, m in enumerate(expert_lib.MODES)}
    ep = {"success": np.array([0, 0, 1, 0, 0, 0, 1.0]),
          "index": np.array([0, 0, 3, 1, 2, 0, 1]),
          "mode": np.array([modes["push: low"], modes["push: approach"], modes["idle"],
                            modes["holding"], modes["approach"], modes["push: low"], 0])}  # fmt: skip
    fam, mode = bc.failures(ep, specs)
    assert fam == "push 3/3, inside 1/2, long_horizon 1/1"  # most failures first, ties by name
    assert mode == "push: low 2, approach 1, holding 1, push: approach 1"
    assert bc.failures({k: v[[2, 6]] for k, v in ep.items()}, specs) == ("-", "-")


def test_bc_state_roll_packs_jobs_into_calls_of_one_shape():
    """``roll`` cuts every job into slots of ``width`` episodes, packs them ``groups`` to a
    call (every call [groups, width]) and gives each job its own episodes back, in order."""
    import jax.numpy as jnp

    bc = _script("bc_state")
    shapes = []

    def run(keys, variants, params, beta):  # a fake rollout: fields from keys and variant
        shapes.append(keys.shape)
        g, w, _ = keys.shape  # [groups, width, 2] PRNG keys
        val = keys[..., 0].astype(jnp.float32) + 1000.0 * variants[:, None]
        out = {f: val for f in bc.FIELDS}
        return out | {"S": jnp.broadcast_to(val[..., None, None], (g, w, 2, 3))}

    keys = lambda lo, n: jnp.stack([jnp.arange(lo, lo + n), jnp.zeros(n, jnp.int32)], 1)
    jobs = [(keys(0, 5), jnp.float32(1)), (keys(100, 2), jnp.float32(2)),
            (keys(200, 3), jnp.float32(3))]  # fmt: skip
    outs = bc.roll(run, jobs, None, 0.0, width=3, groups=2)
    assert shapes == [(2, 3, 2), (2, 3, 2)]  # 4 slots (5 = 3 + 2, 2, 3) in 2 calls
    for (k, v), out in zip(jobs, outs, strict=True):
        want = np.asarray(k[:, 0], np.float32) + 1000.0 * float(v)
        np.testing.assert_array_equal(out["success"], want)
        assert out["S"].shape == (len(k), 2, 3)


def test_tiny_run_reports_phases_and_the_eval_table(tmp_path):
    from svm_jax import config as config_lib

    tiny_run = _script("tiny_run")
    run = tmp_path / "run"
    with pytest.raises(SystemExit, match="config.json does not exist"):
        tiny_run.report(run, None, None)
    (run / "phases").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps(config_lib.to_dict(config_lib.get_preset("tiny"))))
    demos = {"episodes": 32, "seconds": 490.1, "compile:compile_s": 61.5,
             "compile:lower_s": 20.2, "compile:programs": 3, "compile:cache_hits": 1}  # fmt: skip
    (run / "phases" / "demos.json").write_text(json.dumps(demos))
    with pytest.raises(SystemExit, match="has not finished its eval phase"):
        tiny_run.report(run, None, None)
    cotrl = {"steps": 4, "loss": 0.5, "seconds": 20.0, "ahead:compile_s": 150.5,
             "ahead:lower_s": 60.2, "ahead:programs": 40, "ahead:cache_hits": 0,
             "ahead:wait_s": 0.0, "ahead:wall_s": 230.0}  # fmt: skip
    (run / "phases" / "cotrl.json").write_text(json.dumps(cotrl))
    (run / "phases" / "eval.json").write_text(json.dumps({"policy": 0.25, "seconds": 7.0}))
    with open(run / "eval.csv", "w", newline="") as f:
        csv.writer(f).writerows([["policy", "success %"], ["policy", "25.0 [10.2, 49.5]"]])
    md = tiny_run.report(run, 1500.0, 4.5)
    assert "| demos | 490.1 | 61.5 (3, 1) | 20.2 | episodes 32 |" in md
    assert "| eval | 7.0 | - | - | policy 0.25 |" in md
    assert "| policy | 25.0 [10.2, 49.5] |" in md
    assert "train command wall: 25.0 min, peak memory 4.5 GB" in md
    assert md.index("| demos |") < md.index("| eval |")
    assert "| cotrl | 20.0 | - | - | steps 4, loss 0.5 |" in md  # its ahead figures apart:
    assert "compile 150.5 s (40 programs), trace + lower 60.2 s, 230.0 s of wall" in md


def test_bc_state_nearfield_features_add_the_task_objects_near_field():
    """``nearfield``: the relative features, then tanh(v / 2 cm) of the task object's
    offset from the hand and of its offset from its target (reference xy + task offset,
    the offset's absolute height), on a state with a real encoding layout."""
    from svm_jax.config import PROPRIO_DIM

    bc = _script("bc_state")
    k, p = 3, PROPRIO_DIM
    proprio = np.zeros(p, np.float32)
    proprio[:3] = [0.5, 0.0, 0.2]  # the hand
    objs = np.zeros((k, 6), np.float32)
    objs[2, :3] = [0.52, 0.01, 0.03]  # the task object (a)
    objs[0, :3] = [0.40, 0.10, 0.02]  # its reference (b)
    fam, a, b = np.eye(5)[0], np.eye(k)[2], np.eye(k)[0]
    offset, row_sign, chain = np.array([-0.1, 0.0, 0.02]), np.ones(1), np.eye(10)[0]
    s = np.concatenate([proprio, objs.ravel(), fam, a, b, offset, row_sign, chain])
    s = s.astype(np.float32)
    near = np.tanh(np.array([0.02, 0.01, -0.17, 0.40 - 0.1 - 0.52, 0.10 - 0.01, 0.01]) / 0.02)
    got = bc.nearfield_features(s, k)
    np.testing.assert_array_equal(got[:-6], bc.relative_features(s, k))
    np.testing.assert_allclose(got[-6:], near, atol=1e-4)


def test_provenance_names_the_shipped_commit_over_a_stale_git(monkeypatch):
    """A tree shipped to another machine may carry an older ``.git``: the commit the
    sender names in ``$SVM_JAX_COMMIT`` wins; without it the header is git's HEAD."""
    import re

    from svm_jax import report as provenance

    monkeypatch.delenv("SVM_JAX_COMMIT", raising=False)
    assert re.fullmatch(r"[0-9a-f]{40}(\+dirty)?|unknown", provenance.commit())
    monkeypatch.setenv("SVM_JAX_COMMIT", "ab" * 20)
    assert provenance.commit().startswith("ab" * 20 + " (SVM_JAX_COMMIT")


def test_physics_cost_counts_fewer_pairs_when_only_the_hand_collides():
    import dataclasses

    from svm_jax.config import EnvConfig

    physics_cost = _script("physics_cost")
    hand = physics_cost.pair_counts(EnvConfig(), "seen")
    arm = physics_cost.pair_counts(dataclasses.replace(EnvConfig(), collide="arm"), "seen")
    assert hand["candidate pairs"] < arm["candidate pairs"]
    assert hand["pairs collided"] <= hand["candidate pairs"]
    assert hand["contact slots"] == EnvConfig().max_contact_points


def test_cotrl_success_reports_paired_differences_from_the_same_episodes():
    """cotrl_success's table: each (N, seed) row's difference is after - before on the same
    episodes, the pooled row averages the seeds, and N = 0 is the starting policy."""
    from svm_jax import config as config_lib

    cs = _script("cotrl_success")
    before = np.array([1, 0, 0, 1, 0, 0, 0, 0], float)
    rows = {"before": before, "clip": {0: [0.3] * 6, 1: [0.2] * 6}, "seconds": {0: 1.0, 1: 2.0},
            "after": {(5, 0): np.array([1, 1, 0, 1, 0, 0, 0, 0], float),
                      (5, 1): np.array([1, 1, 1, 1, 0, 0, 0, 0], float)}}  # fmt: skip
    md = cs.report_md(config_lib.get_preset("tiny"), rows, [5], [0, 1], Path("run"))
    assert "| 0 (w/o CoT-RL) | - | 25.0 [" in md
    assert "| 5 | 0 | 37.5 [" in md and "| +12.5 [" in md  # one episode of 8 gained
    assert "| 5 | 1 | 50.0 [" in md and "| +25.0 [" in md
    assert "| 5 | 2 | +18.8 [" in md  # the mean over both seeds
    with pytest.raises(SystemExit, match="positive step counts"):
        cs.main(["--run", "run", "--steps", "0"])


def test_phase_success_names_what_the_run_lacks(tmp_path, monkeypatch):
    from svm_jax import config as config_lib

    mod = _script("phase_success")
    monkeypatch.setattr(sys, "argv", ["phase_success.py", "--run", str(tmp_path / "nope")])
    with pytest.raises(SystemExit, match="nope: no such run directory"):
        mod.main()
    (tmp_path / "config.json").write_text(json.dumps(config_lib.to_dict(config_lib.TINY)))
    monkeypatch.setattr(sys, "argv", ["phase_success.py", "--run", str(tmp_path)])
    with pytest.raises(SystemExit, match="holds no policy checkpoint.*run the pretrain phase"):
        mod.main()


def test_reward_validity_statistics_match_their_definitions():
    rv = _script("reward_validity")
    rng = np.random.default_rng(0)
    score = np.round(rng.normal(size=40), 1)  # ties
    ok = (rng.random(40) < 0.4).astype(float)
    pos, neg = score[ok > 0], score[ok < 1]
    pairs = (pos[:, None] > neg[None]).mean() + 0.5 * (pos[:, None] == neg[None]).mean()
    assert rv.auc(score, ok) == pytest.approx(pairs)  # P(a success outscores a failure)
    assert np.isnan(rv.auc(score, np.ones(40)))
    progress = score + rng.normal(size=40)
    from scipy import stats

    assert rv.spearman(score, progress) == pytest.approx(stats.spearmanr(score, progress)[0])
    assert np.isnan(rv.spearman(np.zeros(40), progress))
    # groups (a world's candidates) in perfect rank agreement agree in every resample
    groups = [np.asarray([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]) + i for i in range(10)]
    p, lo, hi = rv.bootstrap(lambda a: rv.spearman(a[:, 0], a[:, 1]), groups)
    assert p == pytest.approx(1.0) and lo == pytest.approx(1.0) and hi == pytest.approx(1.0)
    p, lo, hi = rv.bootstrap(lambda a: rv.auc(a[:, 0], a[:, 2]), groups)
    assert lo <= p <= hi


def test_input_ablation_blanks_only_the_pixels_statistics_of_a_copy():
    from flax import nnx

    from svm_jax.config import get_preset
    from svm_jax.models import build
    from svm_jax.runs import stand_in

    ia = _script("input_ablation")
    g, params = stand_in(lambda: build(get_preset("tiny"), nnx.Rngs(0)))  # zeros
    blank = ia.blank_pixels(g, params)
    flat, flat_blank = dict(nnx.to_flat_state(params)), dict(nnx.to_flat_state(blank))
    for path, v in flat.items():
        pixels = path[:2] in (("norm", "rgb"), ("norm", "depth")) and path[-1] == "std"
        want = ia.BLANK_STD if pixels else 0.0
        np.testing.assert_array_equal(np.asarray(flat_blank[path][...]), want, err_msg=str(path))
        np.testing.assert_array_equal(np.asarray(v[...]), 0.0)  # the given params unchanged


def test_load_config_names_what_is_missing_and_applies_overrides(tmp_path):
    """runs.load_config, the one reader of a run's config.json: a missing directory or
    file is named, overrides apply, a bad field is a ConfigError naming it."""
    from svm_jax import config as config_lib
    from svm_jax.runs import load_config

    with pytest.raises(FileNotFoundError, match="nope: no such run directory"):
        load_config(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="config.json does not exist"):
        load_config(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps(config_lib.to_dict(config_lib.TINY)))
    cfg = load_config(tmp_path, ["cotrl.rollout_steps=48"])
    assert cfg.cotrl.rollout_steps == 48 and cfg.name == "tiny"
    with pytest.raises(config_lib.ConfigError, match="cotrl.nope"):
        load_config(tmp_path, ["cotrl.nope=1"])


def test_curves_plot_long_series_and_tabulate_short_ones(tmp_path):
    """plot_curves: a metric with 5 or more logged steps is a curve in curves.png, one
    with fewer (a 4-step CoT-RL phase) a table in curves.md."""
    from svm_jax import evaluate

    rows = [{"phase": "pretrain", "step": s, "loss": 1.0 / s} for s in range(1, 7)]
    rows += [{"phase": "cotrl", "step": s, "clip_score": 0.1 * s} for s in range(1, 5)]
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    assert evaluate.plot_curves(tmp_path) == tmp_path / "curves.png"
    md = (tmp_path / "curves.md").read_text()
    assert "## cotrl: clip_score" in md and "| 4 | 0.4 |" in md and "pretrain" not in md
    rows = [r for r in rows if r["phase"] == "cotrl"]
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    (tmp_path / "curves.png").unlink()
    assert evaluate.plot_curves(tmp_path) is None and not (tmp_path / "curves.png").exists()
