"""The scripted expert is a pure function of the observation and the task.

A rollout of the expert in the shared state-mode env (one compile) logs, per step, the
state-mode observation vector and the action the expert took from the simulator state.
Recomputed from the logged observation vectors alone, with the episode's task spec and
plan and no history, the actions are the logged ones; and the expert's actions do not
depend on anything it carries (it carries nothing), so relabelling a state a policy
visits gives the label a demonstration would have.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from svm_jax.env import expert as expert_lib

STEPS = 80


@pytest.fixture(scope="module")
def logged(state_env):
    """Per episode [E, T]: observation vectors, the expert's actions from the simulator
    state, its mode; and the episodes' task arrays and plans."""
    ex = expert_lib.Expert(state_env)

    def episode(key):
        state = state_env.reset(key)

        def body(s, _):
            a, _ = ex.act(s)
            return state_env.step(s, a), (s.obs, a, ex.mode(ex.view(s)))

        _, out = jax.lax.scan(body, state, None, STEPS)
        return out, state.info["ep"].task, state.info["ep"].plan

    keys = jax.random.split(jax.random.key(7), 6)
    return ex, jax.jit(jax.vmap(episode))(keys)


def test_actions_recomputed_from_logged_observations_equal_the_logged_actions(logged):
    ex, ((obs, actions, _), task, plan) = logged

    def recompute(o, t, p):
        return ex.policy(ex.view_of_state_vector(o, t, p))

    per_step = jax.vmap(recompute, in_axes=(0, None, None))  # one episode's steps
    again = jax.jit(jax.vmap(per_step))(obs, task, plan)
    err = np.abs(np.asarray(again) - np.asarray(actions))
    # float32 round trips (yaw through sin/cos, the hand's rotation columns) move the
    # geometry by ~1e-7; an action is Lipschitz in it except at the grasp-yaw argmax
    assert np.quantile(err, 0.999) < 1e-3, np.unravel_index(err.argmax(), err.shape)
    assert np.mean(err < 1e-4) > 0.99


def test_the_rollout_visits_every_pick_and_place_mode(logged):
    """The episodes exercise the modes the Markov check is about (not only an approach)."""
    _, ((_, _, mode), _, _) = logged
    seen = set(np.unique(np.asarray(mode)).tolist())
    assert {0, 1} <= seen, [expert_lib.MODES[m] for m in sorted(seen)]


def test_the_view_of_a_state_equals_the_view_rebuilt_from_its_observation(state_env, env_fns):
    """At a visited state (after 25 expert steps), every field of the expert's view read
    from the simulator equals the one rebuilt from the observation vector alone."""
    reset, step = env_fns
    ex = expert_lib.Expert(state_env)
    act = jax.jit(lambda s: ex.act(s)[0])
    s = reset(jax.random.key(3))
    for _ in range(25):
        s = step(s, act(s))
    ep = s.info["ep"]
    a = ex.view(s)
    b = ex.view_of_state_vector(s.obs, ep.task, ep.plan)
    for name in ("hand", "hand_yaw", "base", "base_yaw", "width", "pos", "on_table", "current"):
        np.testing.assert_allclose(
            np.asarray(getattr(a, name), np.float32),
            np.asarray(getattr(b, name), np.float32),
            atol=2e-5,
            err_msg=name,
        )
    dyaw = np.angle(np.exp(1j * (np.asarray(a.yaw) - np.asarray(b.yaw))))
    assert np.abs(dyaw).max() < 1e-5


def test_primitive_tasks_follow_the_specs():
    """Host reference: order_by_size plans one primitive per moved cube (all but the
    largest), every other task one."""
    from svm_jax.config import get_preset
    from svm_jax.env import bank as bank_lib
    from svm_jax.env import tasks

    chains = bank_lib.sample_bank(get_preset("tiny").env, "long_horizon", 12, seed=2)
    for i, spec in enumerate(chains.specs):
        per = [len(t.objects) - 1 if t.family == "order_by_size" else 1 for t in spec.tasks]
        task = tasks.TaskArrays(chains.family[i], chains.a[i], chains.b[i], chains.row[i],
                                chains.offset[i], chains.row_sign[i], chains.n_tasks[i])  # fmt: skip
        got = np.asarray(expert_lib.primitive_tasks(task, chains.plan.kind.shape[1]))
        want = np.concatenate([np.full(n, j) for j, n in enumerate(per)])
        np.testing.assert_array_equal(got[: len(want)], want)
        assert np.all(got[len(want) :] >= len(per))
        assert len(want) == int((chains.plan.kind[i] > 0).sum())


def test_action_saturates_by_norm_with_a_linear_zone(state_env, reset_state):
    """Toward a waypoint within MAX_DPOS the step is proportional to the error; beyond it
    the translation has norm ``speed`` and points at the waypoint (not clipped per axis)."""
    from svm_jax.env import tabletop

    ex = expert_lib.Expert(state_env)
    v = ex.view(reset_state)
    near = v.base + jnp.array([0.004, -0.006, 0.002])
    a = np.asarray(ex._action(v, near, v.base_yaw, 1.0, 1.0, 1.0))
    np.testing.assert_allclose(
        a[:3], np.array([0.004, -0.006, 0.002]) / tabletop.MAX_DPOS, atol=1e-5
    )
    far = v.base + jnp.array([0.3, 0.1, -0.05])
    a = np.asarray(ex._action(v, far, v.base_yaw, 1.0, 1.0, 0.5))
    assert np.linalg.norm(a[:3]) == pytest.approx(0.5, abs=1e-5)
    d = np.array([0.3, 0.1, -0.05])
    np.testing.assert_allclose(a[:3] / np.linalg.norm(a[:3]), d / np.linalg.norm(d), atol=1e-5)


def test_grasp_yaw_is_the_least_turn_among_grasps_clear_of_neighbours(state_env, reset_state):
    """A cube's two grasps, the hand's yaw 0.2 rad nearer one: alone, or with a neighbour
    3 cm from that grasp's finger (more room is not worth a turn), the nearer is taken;
    with the neighbour 1 cm away (within ``GRASP_CLEAR``) the other."""
    ex = expert_lib.Expert(state_env)
    v = ex.view(reset_state)
    k = v.pos.shape[0]
    cube = next(i for i, o in enumerate(state_env.catalogue) if o.shape == "cube")
    other = next(i for i in range(k) if i != cube)
    hw = float(state_env.geom.half_w[other])
    wrap = lambda x, p: (x + p / 2) % p - p / 2
    for yaw in (0.3, -0.5, 1.2):
        # the two grasps of a square object, relative to home (float64 host reference)
        near = wrap(yaw - ex.home_axis_yaw, np.pi / 2)
        far = wrap(near + np.pi / 2, np.pi)
        hand_yaw = near + np.sign(far - near) * (np.pi / 4 - 0.1)
        axis = near + ex.home_axis_yaw
        out = np.array([np.cos(axis), np.sin(axis)])  # from the cube toward near's finger
        for gap, want in ((None, near), (0.03, near), (0.01, far)):
            pos = np.zeros((k, 3), np.float32)
            pos[:, 0], pos[:, 2] = 0.5, 0.03
            pos[cube] = (0.5, 0.0, 0.02)
            on = np.zeros(k, bool)
            on[cube] = True
            if gap is not None:
                on[other] = True
                pos[other, :2] = pos[cube, :2] + out * (expert_lib.FINGER_REACH + hw + gap)
            yaws = np.zeros(k, np.float32)
            yaws[cube] = yaw
            view = v._replace(pos=jnp.asarray(pos), yaw=jnp.asarray(yaws),
                              on_table=jnp.asarray(on), hand_yaw=jnp.float32(hand_yaw))  # fmt: skip
            tgt = jnp.array([0.5, 0.25])
            got = float(ex._grasp_yaw(cube, view, tgt, other, jnp.bool_(False)))
            assert got == pytest.approx(want, abs=1e-5), (yaw, gap)
