"""The scripted expert on real MJX physics, and the demonstration format and loader.

One compiled rollout (4 worlds, rendering on) serves every test here: MJX
compiles take minutes on 2 cores.
"""

from __future__ import annotations

import numpy as np
import pytest

from svm_jax.config import PROPRIO_DIM, get_preset
from svm_jax.data import demos
from svm_jax.env import bank as bank_lib

FAMILIES = ("place_offset", "stack", "inside")
EPISODES = 4


@pytest.fixture(scope="module")
def run(expert_demos):
    """conftest's 4 episodes (place_offset, stack, inside; bank seed 3), shared with test_train."""
    return expert_demos


def test_expert_solves_seen_pick_and_place_tasks(run):
    env, data = run
    # 3 of 4 with a fixed seed; the measured rate over 200+ episodes is in BUILD_NOTES.md
    assert data["success"].sum() >= 3, data["success"]
    done = data["success"] > 0
    assert np.all(data["spatial_error_cm"][done] < 3.0)
    assert np.all(data["subtasks"][done] == data["n_subtasks"][done])


def test_demo_arrays_have_the_documented_shapes(run):
    env, data = run
    n, t, h, k = EPISODES, env.cfg.episode_steps, env.cfg.image_size, env.cfg.max_objects
    assert data["rgb"].shape == (n, t, h, h, 3) and data["rgb"].dtype == np.uint8
    assert data["depth"].shape == (n, t, h, h, 1) and data["depth"].dtype == np.float16
    assert data["boxes"].shape == (n, t, k, 4) and data["poses"].shape == (n, t, k, k, 4)
    assert data["proprio"].shape == (n, t, PROPRIO_DIM)
    assert data["actions"].shape == (n, t, 7) and np.all(np.abs(data["actions"]) <= 1.0)
    assert data["tokens"].shape == (n, env.cfg.instruction_len)
    # valid is 1 then 0: an episode stops counting once it is done
    v = data["valid"]
    assert np.all(np.diff(v, axis=1) <= 0) and np.all(v[:, 0] == 1)
    # on-table objects are seen by the camera at the start
    on = env.bank.on_table[data["bank_index"]]
    assert np.all(data["box_mask"][:, 0][on] == 1) and np.all(data["box_mask"][:, 0][~on] == 0)
    assert 0.3 < data["depth"][:, 0].astype(np.float32).mean() < 2.0


def test_demos_round_trip_through_disk_and_loader(run, tmp_path):
    env, data = run
    demos.save(tmp_path, data, env, {"split": "seen"})
    loaded, meta = demos.load(tmp_path)
    # every stored field comes back; the pointers' targets are derived from the specs
    assert set(loaded) == set(data) | {"target_objects"}
    for row, spec in zip(loaded["target_objects"], meta["specs"], strict=True):
        pointed = spec["family"] in demos.POINTED
        assert list(row) == (spec["objects"][:2] if pointed else [-1, -1]), spec
    np.testing.assert_array_equal(loaded["actions"], data["actions"])
    assert len(meta["instructions"]) == EPISODES and len(meta["specs"]) == EPISODES
    assert all(f in FAMILIES for f in meta["families"])
    batch = next(demos.batches(loaded, batch=3, window=8, seed=0))
    assert batch["actions"].shape == (3, 8, 7) and batch["rgb"].shape[:2] == (3, 8)
    assert batch["tokens"].shape == (3, env.cfg.instruction_len)
    assert np.all(batch["valid"] == 1)  # windows start inside the valid steps
    # the per-episode outcomes and the bank entries they came from survive the round trip
    for f in ("success", "spatial_error_cm", "bank_index", "subtasks"):
        np.testing.assert_array_equal(loaded[f], data[f], err_msg=f)
    assert meta["instructions"] == [env.bank.instructions[i] for i in data["bank_index"]]


def test_keep_obs_false_copies_no_observations_and_reuses_the_program(run):
    env, data = run
    before, done, compiles = len(demos._ROLLOUTS), [], []
    again = demos.generate(env, 4, 4, seed=0, steps=env.cfg.episode_steps, progress=False,
                           keep_obs=False, on_progress=done.append,
                           on_compile=lambda: compiles.append(1))  # fmt: skip
    assert len(demos._ROLLOUTS) == before  # the recording program, not a new one
    assert done == [4] and compiles == []  # one update a chunk; compiled by the fixture
    assert not set(demos.OBS_FIELDS) & set(again) and "rgb" not in again
    for f in ("success", "spatial_error_cm", "bank_index", "actions"):
        np.testing.assert_array_equal(again[f], data[f], err_msg=f)


def test_load_names_the_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="episodes.npz"):
        demos.load(tmp_path)


@pytest.fixture(scope="module")
def chains():
    return bank_lib.sample_bank(get_preset("tiny").env, "long_horizon", 24, seed=2)


def test_chains_put_at_most_one_object_on_a_base_or_in_a_bowl(chains):
    for i in range(len(chains)):
        holds: dict[int, int] = {}  # object -> what it rests on
        for kind, obj, ref, off in zip(*(x[i] for x in chains.plan), strict=True):
            holds.pop(int(obj), None)
            if kind == bank_lib.PICKPLACE and np.allclose(off[:2], 0):
                assert int(ref) not in holds.values(), chains.instructions[i]
                holds[int(obj)] = int(ref)


def _ray_exit(lo, hi, d):
    """Where the ray from the origin along d [2] leaves the box [lo, hi]: bisection on
    membership, independent of the expert's slab formula."""
    inside = lambda s: np.all((s * d >= lo - 1e-12) & (s * d <= hi + 1e-12))
    a, b = 0.0, 1.0
    for _ in range(60):
        m = 0.5 * (a + b)
        a, b = (m, b) if inside(m) else (a, m)
    return a


def test_push_depth_is_the_footprint_on_the_push_line(state_env):
    """The stroke aims at the object's surface where the push line leaves it: for a
    long or square object at a slant that is nearer than its farthest corner (the
    spoon at 134 deg to the push: 1.9 cm, not the corner's 6.5), and a round object's
    is its radius."""
    import jax.numpy as jnp

    from svm_jax.env import expert as expert_lib

    ex = expert_lib.Expert(state_env)
    rng = np.random.default_rng(0)
    for k, o in enumerate(state_env.catalogue):
        c = np.asarray(state_env.corners[k])[:, :2]
        for _ in range(6):
            yaw, ang = rng.uniform(-np.pi, np.pi, 2)
            rot = np.eye(3)
            rot[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
            u = np.array([np.cos(ang), np.sin(ang)])
            got = float(ex._depth(k, jnp.float32(yaw), jnp.asarray(u)))
            rear = float(ex._rear(k, jnp.float32(yaw), jnp.asarray(u)))
            if int(ex.sym[k]) == expert_lib.ROUND:
                assert got == pytest.approx(float(state_env.geom.half_w[k]))
                continue
            d_body = -(rot[:2, :2].T @ u)
            want = _ray_exit(c.min(0), c.max(0), d_body)
            assert got == pytest.approx(want, abs=1e-5), (o.shape, yaw, ang)
            assert got <= rear + 1e-6, o.shape


@pytest.mark.slow  # one more compiled state-mode rollout (~1-2 min on 2 cores)
def test_action_noise_moves_the_arm_and_records_the_actors_clean_action(state_env):
    """DART noise (``make_rollout(action_noise=)``): a still actor (zero motion, gripper
    open) records exactly its own action, while the executed noisy motions move the hand."""
    import jax
    import jax.numpy as jnp

    from svm_jax.env import rollout

    still = jnp.zeros((7,)).at[6].set(1.0)
    act = lambda state, carry, key: (still, carry)
    keys = jax.random.split(jax.random.key(0), 2)
    hand = lambda final: np.asarray(final.obs[:, :3])  # proprio leads the state vector
    runs = {
        noise: jax.jit(
            rollout.make_rollout(state_env, act, 6, record_obs=False, action_noise=noise)
        )(keys, ())
        for noise in (0.0, 0.5)
    }
    for _, traj in runs.values():
        np.testing.assert_array_equal(np.asarray(traj.action), np.broadcast_to(still, (2, 6, 7)))
    moved = np.linalg.norm(hand(runs[0.5][0]) - hand(runs[0.0][0]), axis=-1)
    assert np.all(moved > 0.005), moved  # 6 steps of N(0, (0.5 * 2 cm)^2) per axis


def test_grounding_instructions_name_on_table_objects_the_parser_recovers(run, tmp_path):
    """``data.grounding``: each demonstration's extra instructions are tasks of its own
    family on its own table, and the language parser (an independent path from text to
    spec) recovers from each text the very objects it is labelled with."""
    from svm_jax.data import grounding
    from svm_jax.env import language
    from svm_jax.env.spec import ObjectDesc

    env, data = run
    demos.save(tmp_path, data, env, {"split": "seen"})
    _, meta = demos.load(tmp_path)
    texts, objects = grounding.instructions(meta, 6, seed=0)
    assert len(texts) == EPISODES * 6 and objects.shape == (EPISODES, 6, 2)
    assert texts == grounding.instructions(meta, 6, seed=0)[0]  # deterministic in the seed
    for e in range(EPISODES):
        slots = [k for k, v in enumerate(meta["on_table"][e]) if v]
        sub = tuple(ObjectDesc(**meta["scenes"][e][k]) for k in slots)
        assert len({tuple(o) for o in objects[e]}) > 1  # not one pair repeated
        for m in range(6):
            spec = language.parse(texts[e * 6 + m], sub)
            assert spec.family == meta["families"][e]
            assert [slots[s] for s in spec.objects[:2]] == objects[e, m].tolist()


def test_a_diverged_episode_is_cut_at_its_first_non_finite_step_and_counts_as_failed():
    """``demos.sanitize``: from the first non-finite value of a valid step on, the episode's
    steps are invalid and its values 0; it is a failure with no spatial error (NaN, which
    ``report.fmt`` leaves out); the other episodes are untouched."""
    from svm_jax import report

    n, t = 3, 6
    rng = np.random.default_rng(0)
    chunk = {
        "actions": rng.normal(size=(n, t, 7)).astype(np.float32),
        "poses": rng.normal(size=(n, t, 2, 2, 4)).astype(np.float32),
        "rgb": rng.integers(0, 255, size=(n, t, 4, 4, 3)).astype(np.uint8),
        "valid": np.ones((n, t), np.float32),
        "success": np.ones(n, np.float32),
        "subtasks": np.ones(n, np.float32),
        "spatial_error_cm": np.array([1.0, 2.0, 3.0], np.float32),
    }
    chunk["valid"][2, 5] = 0  # a step past the end: its NaN is not a divergence
    chunk["poses"][2, 5, 0, 1, 2] = np.nan
    chunk["poses"][1, 3, 1, 0, 0] = np.inf
    chunk["actions"][1, 4] = np.nan
    out = demos.sanitize(chunk)
    np.testing.assert_array_equal(out["diverged"], [0, 1, 0])
    np.testing.assert_array_equal(out["valid"][1], [1, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(out["success"], [1, 0, 1])
    np.testing.assert_array_equal(out["subtasks"], [1, 0, 1])
    assert np.isnan(out["spatial_error_cm"][1]) and out["spatial_error_cm"][0] == 1.0
    assert np.isfinite(out["poses"][1]).all() and np.isfinite(out["actions"][1]).all()
    for k in ("actions", "rgb"):
        np.testing.assert_array_equal(out[k][0], chunk[k][0])
    np.testing.assert_array_equal(out["valid"][2], chunk["valid"][2])
    assert report.fmt(out["spatial_error_cm"]).startswith("2.0 ±")  # mean of the finite two
    clean = demos.sanitize({k: v[[0]] for k, v in chunk.items()})
    assert clean["diverged"].tolist() == [0.0]
