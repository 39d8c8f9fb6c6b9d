"""DAgger's pieces: the beta-mixture actor (``rollout.mixture``) and the aggregate.

The mixture is checked on the shared state-observation env with a stand-in learner
(a fixed tanh-linear map of the state vector) whose own actions the test recomputes;
the expert's labels against the expert acting on states re-simulated from the
executed actions. ``tests/test_train.py`` runs the phase with the VLA policy.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

STEPS, WORLDS = 6, 4


@pytest.fixture(scope="module")
def mixed(state_env):
    """(keys, expert act, learner weights, {beta: trajectory}) of ONE compiled mixture
    rollout run at beta 1, 0 and 0.5."""
    import jax
    import jax.numpy as jnp

    from svm_jax.data import demos
    from svm_jax.env import rollout

    w = np.random.default_rng(0).normal(0, 0.3, (7, state_env.state_obs_size)).astype(np.float32)
    learner = lambda state, carry, key: (jnp.tanh(jnp.asarray(w) @ state.obs), carry)
    ex_act, ex0 = demos.expert_actor(state_env)
    run = jax.jit(rollout.make_rollout(state_env, rollout.mixture(learner, ex_act), STEPS))
    keys = jax.random.split(jax.random.key(1), WORLDS)
    carry = lambda b, r=False, n=0.0: rollout.mixture_carry(b, jnp.zeros(()), ex0, r, n)
    out = {b: jax.tree.map(np.asarray, run(keys, carry(b))[1]) for b in (1.0, 0.0, 0.5)}
    out["random"] = jax.tree.map(np.asarray, run(keys, carry(1.0, True))[1])
    out["dart"] = jax.tree.map(np.asarray, run(keys, carry(1.0, n=0.3))[1])  # demonstrations
    assert run._cache_size() == 1  # every row, one program
    return keys, ex_act, w, out


def _replayed_labels(env_fns, ex_act, key, executed):
    """The expert's action [T, 7] and the observation [T, D] at each state an episode
    visits when ``executed`` [T, 7] is replayed from its reset (as ``make_rollout``
    resets and keys it), with the unbatched jitted step and expert."""
    import jax

    reset, step = env_fns
    k_reset, k_act = jax.random.split(key)
    state = reset(k_reset)
    expert = jax.jit(ex_act)
    labels, obs = [], []
    for t, k in enumerate(jax.random.split(k_act, len(executed))):
        a, _ = expert(state, jax.numpy.zeros(()), jax.random.split(k, 3)[2])
        labels.append(np.asarray(a))
        obs.append(np.asarray(state.obs))
        state = step(state, executed[t])
    return np.stack(labels), np.stack(obs)


def test_mixture_executes_the_expert_at_beta_1_and_the_learner_at_beta_0(mixed):
    _, _, w, out = mixed
    for beta, followed in ((1.0, 1.0), (0.0, 0.0)):
        traj = out[beta]
        np.testing.assert_array_equal(traj.action.followed, np.full((WORLDS, STEPS), followed))
    ex = out[1.0].action
    np.testing.assert_array_equal(ex.executed, ex.label)
    learner = out[0.0]
    own = np.tanh(np.einsum("ad,btd->bta", w, learner.obs))  # the learner on its own states
    np.testing.assert_allclose(learner.action.executed, own, atol=1e-5)
    assert np.abs(learner.action.executed - learner.action.label).max() > 0.1  # two actors
    half = out[0.5].action  # one coin per episode: one actor drives the whole episode
    own_half = np.tanh(np.einsum("ad,btd->bta", w, out[0.5].obs))
    assert np.all(half.followed == half.followed[:, :1])
    ran = half.followed[:, 0] > 0
    np.testing.assert_array_equal(half.executed[ran], half.label[ran])
    for b in np.flatnonzero(~ran):
        np.testing.assert_allclose(half.executed[b], own_half[b], atol=1e-5)


def test_the_random_row_executes_uniform_actions_labelled_by_the_expert(mixed):
    _, _, w, out = mixed
    rand = out["random"]
    assert np.all(rand.action.followed == 0) and np.abs(rand.action.executed).max() <= 1.0
    own = np.tanh(np.einsum("ad,btd->bta", w, rand.obs))
    assert np.abs(rand.action.executed - own).min(axis=-1).max() > 0  # not the learner's
    a = rand.action.executed.reshape(-1, 7)
    assert np.abs(a.mean(0)).max() < 0.3 and 0.2 < a.var(0).min()  # uniform: var 1/3
    assert np.abs(rand.action.executed - rand.action.label).max() > 0.1


def test_dart_noise_moves_the_experts_executed_motions_not_its_gripper_or_labels(mixed):
    dart = mixed[3]["dart"].action
    assert np.all(dart.followed == 1) and np.abs(dart.executed).max() <= 1.0
    diff = dart.executed - dart.label
    np.testing.assert_array_equal(diff[..., 6], 0.0)  # the gripper command: never noised
    assert 0.15 < diff[..., :6].std() < 0.35  # N(0, 0.3^2), a little clipped


@pytest.mark.parametrize("beta", [1.0, 0.0, "random", "dart"])
def test_labels_are_the_experts_action_at_the_recorded_states(mixed, env_fns, beta):
    keys, ex_act, _, out = mixed
    traj = out[beta]
    for b in range(2):
        labels, obs = _replayed_labels(env_fns, ex_act, keys[b], traj.action.executed[b])
        np.testing.assert_allclose(traj.obs[b], obs, atol=1e-4)
        np.testing.assert_allclose(traj.action.label[b], labels, atol=1e-4)


def _episodes(n: int, t: int, success: list[float], valid_steps: list[int], dagger: bool):
    data = {
        "rgb": np.zeros((n, t, 2, 2, 3), np.uint8), "actions": np.ones((n, t, 7), np.float32),
        "valid": (np.arange(t)[None] < np.array(valid_steps)[:, None]).astype(np.float32),
        "tokens": np.zeros((n, 4), np.int32), "success": np.array(success, np.float32),
    }  # fmt: skip
    if dagger:
        data |= {"executed": np.zeros((n, t, 7), np.float32), "followed": np.zeros((n, t))}
    return data


def test_the_aggregate_grows_by_the_rounds_valid_steps_failed_episodes_included(tmp_path):
    """demos.concat pads the shorter episodes; train._aggregate trains on the successful
    demonstrations and on every relabelled episode."""
    from svm_jax import config as config_lib
    from svm_jax import train
    from svm_jax.data import demos

    run = train.Run(tmp_path / "run", config_lib.get_preset("tiny"))
    sets = {"demos": _episodes(3, 10, [1, 0, 1], [10, 10, 7], False),
            "dagger/round_1": _episodes(2, 6, [0, 1], [6, 4], True)}  # fmt: skip
    for d, data in sets.items():
        (run.root / d).mkdir(parents=True)
        np.savez(run.root / d / "episodes.npz", **data)
        texts = [f"{d} {i}" for i in range(len(data["success"]))]
        (run.root / d / "meta.json").write_text(json.dumps({"instructions": texts}))
    before, _, among0, _ = train._aggregate(run, 0)
    after, meta, among, last = train._aggregate(run, 1)
    assert list(among0) == [0, 2] and list(among) == [0, 2, 3, 4]
    grown = after["valid"][among].sum() - before["valid"][among0].sum()
    assert grown == sets["dagger/round_1"]["valid"].sum() == 10
    assert after["rgb"].shape == (5, 10, 2, 2, 3) and "executed" not in after  # not in demos
    assert after["valid"][3:, 6:].sum() == 0 and meta["instructions"][3] == "dagger/round_1 0"
    assert last["executed"].shape == (2, 6, 7)
    rows = {int(e) for s in range(20) for e in demos.batch_at(after, s, 4, 4, 0, among)["episode"]}
    assert rows == {0, 2, 3, 4}  # the failed relabelled episode 3 too, never failed demo 1
