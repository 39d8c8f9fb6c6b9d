"""MJX physics against MuJoCo's C engine, the IK controller, and reset.

The reference is ``mujoco.mj_step`` (float64 C) on the very model the env builds
(``scene.build_model(EnvConfig(), "seen")``); MJX runs it in float32 as a jitted
``lax.scan`` of ``mjx.step``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from svm_jax.config import EnvConfig, get_preset
from svm_jax.env import scene, tabletop

N_STEPS = 240
"""Physics steps compared (1.2 s at dt = 5 ms)."""
SCENE = {
    # slot: (x, y, height above resting, yaw)
    0: (0.45, 0.12, 0.0, 0.0),  # small cube, slides off at 0.4 m/s (friction stops it)
    1: (0.60, 0.10, 0.061, 0.5),  # medium cube dropped 1 mm onto the large cube (a stack)
    2: (0.60, 0.10, 0.0, 0.3),  # large cube
    3: (0.40, -0.15, 0.02, 0.5),  # can (convex mesh) dropped from 2 cm
    7: (0.50, 0.20, 0.0, 0.0),  # spoon (capsule + box) at rest
}
"""Objects on the table; the others are parked and held still, as the env does."""
SLIDE_SPEED = 0.4
# Measured (2-core CPU, mujoco 4.0.1 C float64 vs mujoco-mjx 3.17 float32 on XLA:CPU):
# arm and finger joints agree to 1.3e-6 rad, joint speeds to 1e-5 rad/s, object
# positions to 2.5e-4 m (the spoon's capsule; cubes 1e-7 m, the dropped can 2e-5 m),
# object quaternions to 1.3e-3 (spoon; cubes 4e-7).
JOINT_TOL = 1e-4
JOINT_VEL_TOL = 1e-3
OBJECT_POS_TOL = 1e-3
OBJECT_QUAT_TOL = 1e-2


def _object_adr(m: mujoco.MjModel, slot: int) -> tuple[int, int]:
    j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"obj{slot}_free")
    return int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j])


def _initial_state(m: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """qpos0 [nq], qvel0 [nv], and the qpos / qvel indices of the parked (held) objects."""
    cat = scene.catalogue("seen")
    qpos, qvel = m.qpos0.copy(), np.zeros(m.nv)
    qpos[:7], qpos[7:9] = scene.HOME_QPOS, 0.04
    held_q, held_v = [], []
    for k in range(len(cat)):
        qa, va = _object_adr(m, k)
        if k in SCENE:
            x, y, lift, yaw = SCENE[k]
            qpos[qa : qa + 7] = [
                x,
                y,
                cat[k].half_height + lift,
                np.cos(yaw / 2),
                0,
                0,
                np.sin(yaw / 2),
            ]
        else:
            qpos[qa : qa + 7] = np.r_[scene.park_position(k), 1, 0, 0, 0]
            held_q.append(qa + np.arange(7))
            held_v.append(va + np.arange(6))
    qvel[_object_adr(m, 0)[1]] = SLIDE_SPEED
    return qpos, qvel, np.concatenate(held_q), np.concatenate(held_v)


def _controls(m: mujoco.MjModel) -> np.ndarray:
    """[N_STEPS, nu]: arm joint targets on a 1 Hz sinusoid around HOME_QPOS (0.2-0.5 rad),
    fingers closing at 0.3 s and opening again at 0.8 s."""
    t = np.arange(N_STEPS) * m.opt.timestep
    amp = np.array([0.3, 0.2, 0.3, 0.3, 0.4, 0.3, 0.5])
    ctrl = np.zeros((N_STEPS, m.nu))
    ctrl[:, :7] = scene.HOME_QPOS + amp * np.sin(2 * np.pi * t[:, None] + np.arange(7))
    ctrl[:, 7:] = np.where((t > 0.3) & (t < 0.8), 0.0, 0.04)[:, None]
    return ctrl


def _run_c(m, qpos0, qvel0, held_q, held_v, ctrl):
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = qpos0, qvel0
    mujoco.mj_forward(m, d)
    qs, vs, ncon = [], [], []
    for c in ctrl:
        d.ctrl[:] = c
        mujoco.mj_step(m, d)
        d.qpos[held_q], d.qvel[held_v] = qpos0[held_q], 0.0
        qs.append(d.qpos.copy())
        vs.append(d.qvel.copy())
        ncon.append(d.ncon)
    return np.array(qs), np.array(vs), np.array(ncon)


def _run_mjx(m, qpos0, qvel0, held_q, held_v, ctrl):
    mx = mjx.put_model(m)
    hold = jnp.asarray(qpos0[held_q], jnp.float32)

    def body(d: mjx.Data, c: jax.Array):
        d = mjx.step(mx, d.replace(ctrl=c))
        d = d.replace(qpos=d.qpos.at[held_q].set(hold), qvel=d.qvel.at[held_v].set(0.0))
        return d, (d.qpos, d.qvel, jnp.sum(d._impl.contact.dist < 0))

    @jax.jit
    def run(qpos, qvel, ctrl):
        d = mjx.forward(mx, mjx.make_data(mx).replace(qpos=qpos, qvel=qvel))
        return jax.lax.scan(body, d, ctrl)[1]

    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return [np.asarray(x) for x in run(f32(qpos0), f32(qvel0), f32(ctrl))]


def test_mjx_trajectories_match_mujoco_c_engine():
    m = scene.build_model(EnvConfig(), "seen")
    qpos0, qvel0, held_q, held_v = _initial_state(m)
    ctrl = _controls(m)
    qc, vc, ncon_c = _run_c(m, qpos0, qvel0, held_q, held_v, ctrl)
    qm, vm, ncon_m = _run_mjx(m, qpos0, qvel0, held_q, held_v, ctrl)

    # The scene is chosen so that MJX's contact caps do not bind: at most ~22
    # penetrating contacts (< max_contact_points = 64), and the penetrating box-box
    # pair (the stack) is among the max_geom_pairs nearest.
    cap = EnvConfig().max_contact_points
    assert ncon_c.max() < cap and ncon_m.max() < cap
    assert ncon_c.max() > 10  # the objects do touch the table and each other

    # The trajectories are not trivial: the arm swings, the fingers move, objects move.
    assert np.abs(qc[:, :7] - scene.HOME_QPOS).max() > 0.2
    assert np.ptp(qc[:, 7]) > 0.03
    slide_q, _ = _object_adr(m, 0)
    assert qc[-1, slide_q] - qpos0[slide_q] > 0.005

    np.testing.assert_allclose(qm[:, :9], qc[:, :9], atol=JOINT_TOL, rtol=0)
    np.testing.assert_allclose(vm[:, :9], vc[:, :9], atol=JOINT_VEL_TOL, rtol=0)
    for k in SCENE:
        qa, _ = _object_adr(m, k)
        np.testing.assert_allclose(
            qm[:, qa : qa + 3], qc[:, qa : qa + 3], atol=OBJECT_POS_TOL, rtol=0, err_msg=f"obj{k}"
        )
        quat_c = qc[:, qa + 3 : qa + 7] * np.sign(
            np.sum(qc[:, qa + 3 : qa + 7] * qm[:, qa + 3 : qa + 7], -1, keepdims=True)
        )
        np.testing.assert_allclose(
            qm[:, qa + 3 : qa + 7], quat_c, atol=OBJECT_QUAT_TOL, rtol=0, err_msg=f"obj{k}"
        )
    # The stack stands: the medium cube rests on the large one at the end (both engines).
    q1, q2 = _object_adr(m, 1)[0], _object_adr(m, 2)[0]
    cat = scene.catalogue("seen")
    top = qc[-1, q2 + 2] + cat[2].half_height + cat[1].half_height
    assert abs(qc[-1, q1 + 2] - top) < 2e-3 and abs(qm[-1, q1 + 2] - top) < 2e-3


# ----- the controller (env.step: IK + position actuators) -------------------------------


def _rollout(step, state, action, n):
    for _ in range(n):
        state = step(state, action)
    return state


def _site(env, state) -> np.ndarray:
    return np.asarray(state.pipeline_state.site_xpos[env.site])


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_controller_moves_grip_site_along_commanded_axis(state_env, env_fns, reset_state, axis):
    """10 steps of a unit action along +-axis, then 10 still steps: the grip site moves
    0.5-1.05 x 10 * MAX_DPOS that way (the target leash drops what the hand cannot
    follow), drifts < 1 cm on the other axes, and ends within 5 mm of its target.
    Measured: 0.106 (+x) to 0.15 (y) m after the 10 steps, 0.14-0.15 m after settling,
    off-axis drift <= 0.8 mm after settling, 3 mm from the target."""
    _, step = env_fns
    p0 = _site(state_env, reset_state)
    commanded = 10 * tabletop.MAX_DPOS
    for sign in (1.0, -1.0):
        a = jnp.zeros(7).at[axis].set(sign).at[6].set(1.0)
        s = _rollout(step, reset_state, a, 10)
        s = _rollout(step, s, jnp.zeros(7).at[6].set(1.0), 10)
        moved = _site(state_env, s) - p0
        along = sign * moved[axis]
        assert 0.5 * commanded < along < 1.05 * commanded, (axis, sign, moved)
        off = np.delete(moved, axis)
        assert np.abs(off).max() < 0.01, (axis, sign, moved)
        target = np.asarray(s.info["ep"].target_pos)
        assert np.linalg.norm(_site(state_env, s) - target) < 5e-3


def test_controller_rotates_grip_frame_about_commanded_axis(state_env, env_fns, reset_state):
    """5 steps of +yaw (0.1 rad each) and 10 still steps turn the hand ~0.5 rad about
    world z and barely move it (measured: 0.499 rad, 0.7 mm)."""
    _, step = env_fns
    r0 = np.asarray(reset_state.pipeline_state.site_xmat[state_env.site]).reshape(3, 3)
    s = _rollout(step, reset_state, jnp.array([0, 0, 0, 0, 0, 1.0, 1.0]), 5)
    s = _rollout(step, s, jnp.zeros(7).at[6].set(1.0), 10)
    r1 = np.asarray(s.pipeline_state.site_xmat[state_env.site]).reshape(3, 3)
    rel = r1 @ r0.T
    angle = np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1))
    axis = np.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
    axis /= np.linalg.norm(axis)
    assert abs(angle - 5 * tabletop.MAX_DROT) < 0.05
    assert axis[2] > 0.99
    assert np.linalg.norm(_site(state_env, s) - _site(state_env, reset_state)) < 5e-3


def test_upright_command_drops_roll_and_pitch_and_six_dof_executes_them():
    """``tabletop.command`` against scipy's rotation vectors: upright keeps a downward grip
    axis exactly vertical and turns it about z by the yaw alone; six-DoF applies the whole
    world-frame rotation vector; the position leash and workspace clip as documented."""
    from scipy.spatial.transform import Rotation

    r0 = np.diag([1.0, -1.0, -1.0])  # grip z axis pointing down, as the home pose's
    a = jnp.array([1.0, -1.0, 0.5, 0.7, -0.4, 0.3, 1.0])
    ee = np.array([0.5, 0.0, 0.3])
    for upright in (True, False):
        tpos, trot = tabletop.command(a, jnp.asarray(ee), jnp.asarray(r0), jnp.asarray(ee), upright)
        turn = np.asarray(a[3:6]) * tabletop.MAX_DROT * ([0, 0, 1] if upright else [1, 1, 1])
        want = Rotation.from_rotvec(turn).as_matrix() @ r0
        np.testing.assert_allclose(np.asarray(trot), want, atol=1e-6)
        np.testing.assert_allclose(np.asarray(tpos), ee + np.asarray(a[:3]) * tabletop.MAX_DPOS)
    tilt = np.degrees(np.arccos(-np.asarray(trot)[2, 2]))  # the six-DoF one, last in the loop
    assert tilt == pytest.approx(np.degrees(0.1 * np.hypot(0.7, 0.4)), rel=1e-3)
    # a target 1 m ahead is pulled onto the 5 cm leash; one past the workspace onto its edge
    far = jnp.asarray(ee + 1.0)
    tpos, _ = tabletop.command(a, far, jnp.asarray(r0), jnp.asarray(ee), True)
    np.testing.assert_allclose(np.asarray(tpos), ee + tabletop.TARGET_LEASH, atol=1e-6)
    edge = tabletop.HAND_HI.copy()
    tpos, _ = tabletop.command(a, jnp.asarray(edge), jnp.asarray(r0), jnp.asarray(edge), True)
    assert np.all(np.asarray(tpos) <= tabletop.HAND_HI + 1e-6)
    assert float(tpos[0]) == pytest.approx(edge[0], abs=1e-6)  # +x pushed past the edge
    # a hand-relative step of 5 cm per unit (env.hand_step) moves the target that far
    tpos, _ = tabletop.command(a, jnp.asarray(ee), jnp.asarray(r0), jnp.asarray(ee), True, 0.05)
    np.testing.assert_allclose(np.asarray(tpos), ee + np.asarray(a[:3]) * 0.05, atol=1e-6)


def test_hand_step_is_the_step_of_hand_control_only_and_checked():
    """``env.hand_step`` sets the metres per unit action under ``control="hand"``; the
    integrator keeps ``MAX_DPOS``; a step past the leash is refused by name."""
    base = get_preset("tiny").env
    hand = tabletop.TabletopEnv(dataclasses.replace(base, control="hand", hand_step=0.05), "seen")
    integ = tabletop.TabletopEnv(dataclasses.replace(base, hand_step=0.05), "seen")
    assert hand.dpos_step == 0.05 and integ.dpos_step == tabletop.MAX_DPOS
    with pytest.raises(ValueError, match="hand_step"):
        tabletop.TabletopEnv(dataclasses.replace(base, control="hand", hand_step=0.2), "seen")


def test_default_controller_keeps_the_hand_upright_under_roll_and_pitch(
    state_env, env_fns, reset_state
):
    """``EnvConfig.upright`` is on by default: 5 steps of full roll and pitch (0.1 rad each
    in six-DoF control) leave the grip axis where it was."""
    assert state_env.cfg.upright
    _, step = env_fns
    z0 = np.asarray(reset_state.pipeline_state.site_xmat[state_env.site]).reshape(3, 3)[:, 2]
    s = _rollout(step, reset_state, jnp.array([0, 0, 0, 1.0, 1.0, 0, 1.0]), 5)
    s = _rollout(step, s, jnp.zeros(7).at[6].set(1.0), 5)
    z1 = np.asarray(s.pipeline_state.site_xmat[state_env.site]).reshape(3, 3)[:, 2]
    assert np.degrees(np.arccos(np.clip(z0 @ z1, -1, 1))) < 0.5
    np.testing.assert_array_equal(np.asarray(s.info["ep"].target_rot), np.asarray(
        reset_state.info["ep"].target_rot))  # fmt: skip


def test_gripper_command_opens_and_closes_fingers(state_env, env_fns, reset_state):
    """gripper +1 keeps the fingers open (width 0.08 m), -1 closes them (nothing held)."""
    _, step = env_fns
    width = lambda s: float(np.asarray(s.pipeline_state.qpos[state_env.finger_q]).sum())
    assert width(reset_state) == pytest.approx(0.08, abs=1e-3)
    opened = _rollout(step, reset_state, jnp.zeros(7).at[6].set(1.0), 3)
    assert width(opened) == pytest.approx(0.08, abs=2e-3)
    closed = _rollout(step, opened, jnp.zeros(7).at[6].set(-1.0), 8)
    assert width(closed) < 0.01
    again = _rollout(step, closed, jnp.zeros(7).at[6].set(1.0), 8)
    assert width(again) > 0.07


def test_joint_targets_stay_within_joint_limits(state_env, env_fns, reset_state):
    """Saturating yaw (4 rad in 40 steps drives the wrist, joint 7, to its limit; roll,
    which drove joint 2 there, is dropped by the default upright control) then random
    actions beyond [-1, 1]: every arm joint target lies within the model's joint range
    and the joints follow within 0.02 rad of it."""
    _, step = env_fns
    m = scene.build_model(state_env.cfg, "seen")
    hinge = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    lo, hi = m.jnt_range[hinge, 0], m.jnt_range[hinge, 1]
    rng = np.random.default_rng(0)
    actions = [jnp.array([0, 0, 0, 0, 0, 1.0, 1.0])] * 40
    actions += [jnp.asarray(rng.uniform(-1.5, 1.5, 7), jnp.float32) for _ in range(15)]
    s, cmds, qs = reset_state, [], []
    for a in actions:
        s = step(s, a)
        cmds.append(np.asarray(s.pipeline_state.ctrl[:7]))
        qs.append(np.asarray(s.pipeline_state.qpos[:7]))
    cmds, qs = np.array(cmds), np.array(qs)
    assert np.all(cmds >= lo - 1e-6) and np.all(cmds <= hi + 1e-6)
    assert np.all(qs >= lo - 0.02) and np.all(qs <= hi + 0.02)
    # the limit was reached (+yaw about world z turns the downward-pointing wrist negative)
    assert np.isclose(cmds[:, 6].min(), lo[6], atol=1e-5)


def test_reset_is_jittable_and_deterministic_per_key(state_env, env_fns):
    reset, _ = env_fns
    a, b = reset(jax.random.key(3)), reset(jax.random.key(3))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    indices = {int(reset(jax.random.key(k)).info["ep"].index) for k in range(8)}
    assert len(indices) > 1  # different keys draw different episodes
    # The drawn episode is laid out as the bank says: on-table objects at their bank
    # positions, the arm at home, the fingers open.
    ep = a.info["ep"]
    i = int(ep.index)
    bank = state_env.bank
    pos = np.asarray(a.pipeline_state.xpos[state_env.obj_body])
    on = bank.on_table[i]
    np.testing.assert_allclose(pos[on], bank.pos[i][on], atol=1e-5)
    np.testing.assert_allclose(np.asarray(a.pipeline_state.qpos[:7]), scene.HOME_QPOS, atol=1e-6)
    assert not np.any(np.abs(pos[~on, 0]) < 2.0)  # parked objects are far from the table


@pytest.mark.slow
def test_bench_env_smoke(capsys):
    """``python -m svm_jax.bench env`` runs and prints one JSON line per configuration
    (slow: it compiles a physics and a physics+render program, ~2-3 minutes on CPU)."""
    import json

    from svm_jax.bench import env as bench_env

    bench_env.main(["--batch", "2", "--steps", "2", "--reps", "1"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.strip()]
    modes = {r["mode"] for r in rows if "env_steps_per_s" in r}
    assert modes == {"state", "full"}
    for r in rows:
        if "env_steps_per_s" in r:
            assert r["env_steps_per_s"] > 0 and r["batch"] == 2
            assert r["physics_steps_per_s"] == pytest.approx(r["env_steps_per_s"] * r["substeps"])


def _pair_bodies(m: mujoco.MjModel) -> set[str]:
    from mujoco.mjx._src import collision_driver

    names = set()
    for g1, g2, _ in collision_driver.geom_pairs(m):
        for g in (g1, g2):
            names.add(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g]) or "world")
    return names


def test_only_the_hand_and_fingers_of_the_arm_collide_by_default():
    """``collide="hand"``: no candidate pair names a link below the hand, and the
    fingers' contacts share the objects' condim (one contact group); ``"arm"`` keeps them."""
    hand = scene.build_model(EnvConfig(), "seen")
    arm = scene.build_model(EnvConfig(collide="arm"), "seen")
    links = {f"panda0_link{i}" for i in range(7)}
    assert not _pair_bodies(hand) & links
    assert _pair_bodies(arm) >= links - {"panda0_link0"} | {scene.HAND_BODY}
    assert {scene.HAND_BODY, "panda0_leftfinger", "panda0_rightfinger"} <= _pair_bodies(hand)
    colliding = (hand.geom_contype | hand.geom_conaffinity) > 0
    assert set(hand.geom_condim[colliding]) == {3}
    with pytest.raises(ValueError, match="collide"):
        scene.build_model(EnvConfig(collide="links"), "seen")
