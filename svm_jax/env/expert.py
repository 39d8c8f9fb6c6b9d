"""The scripted expert: a pure function of what the policy observes and the task.

``Expert.policy(view) -> action [7]`` reads an ``ExpertView``: the hand's position,
yaw and finger opening, every object's position, yaw and whether it is on the table,
the episode's task spec and plan (from the task bank), and the index of the current
subtask. It keeps no timers and no latched phase: its mode is derived from geometry
at every step, so an action at a state equals the action recomputed from that state's
observation alone (``view_of_state_vector`` rebuilds the view from the state-mode
observation vector; tests/test_expert_markov.py checks both ways).

Primitives (the bank's plan) are pick-and-place or push. The active one is the
current subtask's primitive; for order_by_size, whose plan holds one primitive per
moved cube, it is the cube held, else the first cube not yet at its place.

Pick-and-place, by geometry:
- holding (the object sits between the pads and the fingers are closed on it):
  carry at a clearance height to the hand position that puts the object over its
  target, lower in a funnel (the height goal falls as the object's xy error shrinks
  below 2 cm) and open once the object is down at its target;
- not holding, object at its target: open and rise (the env advances the subtask when
  the object rests);
- otherwise (approach, regrasp after a drop or a miss): turn to the grasp yaw and move
  over the grasp point at clearance height, descend in a funnel as the xy and yaw errors
  shrink, close the fingers at the grip height.

Push, by the hand's place in the object's push frame (u from the object toward its
reference): low behind the object and near its push line, stroke toward the target
(the stroke's aim slides back to the line-up point behind the object as the hand
drifts sideways: a continuous back-off); otherwise rise, move to 5 cm behind the
object's rear at clearance height (3-5 cm where the hand's reach, ``HAND_LO`` /
``HAND_HI``, allows less) and descend there; rise once the object is within
1.5 cm of its push target.

Every waypoint is reached with a proportional step saturated by the vector norm
(linear within MAX_DPOS, then at full speed), horizontal motion near the table is
gated by height, and mode boundaries are linear ramps, so actions are Lipschitz in
the state except at the grasp-yaw choice (an argmax that depends only on the state).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import State

from svm_jax.env import bank as bank_lib
from svm_jax.env import tabletop, tasks

PAD_HALF = 0.02
"""Half height of the finger pads: the grip site may not go lower than this."""
MIN_GRIP_Z = PAD_HALF + 0.004
THIN_GRIP_Z = PAD_HALF - 0.001
CLEAR_Z = 0.12
FINGER_REACH = 0.045
"""Distance from the grip centre to an open finger pad's centre."""
OPEN_WIDTH = 0.08
HAND_LO = np.array([0.31, -0.31], np.float32)
HAND_HI = np.array([0.72, 0.31], np.float32)
"""The xy box the hand reaches at clearance height (the push's descent point stays in it)."""
ROUND, SQUARE, LONG = 0, 1, 2
_SYM = {"cube": SQUARE, "brick": LONG, "spoon": LONG, "plate": SQUARE, "bowl": SQUARE}
SPOON_HEAD_WIDTH = 0.028
"""Width of the spoon's head box across the pads (it is grasped there)."""
GRASP_CLEAR = 0.015
"""Finger clearance (m) to a neighbour that a grasp needs: a grasp yaw with less is
avoided; beyond it the least turn wins (more clearance is not worth a turn)."""


MODES = ("approach", "holding", "placed", "push: approach", "push: low", "idle")
"""The expert's modes (``Expert.mode``), derived from geometry at every step."""


class ExpertView(NamedTuple):
    """What the expert reads, for one env (all observable; no controller state)."""

    hand: jax.Array  # [3] grip site position
    hand_yaw: jax.Array  # [] hand yaw relative to the home orientation
    base: jax.Array  # [3] the position an action moves (the hand, or the commanded target)
    base_yaw: jax.Array  # [] the yaw an action turns
    width: jax.Array  # [] finger opening (sum of both slides)
    pos: jax.Array  # [K, 3] object centres
    yaw: jax.Array  # [K] object yaws
    on_table: jax.Array  # [K] bool
    current: jax.Array  # [] current subtask index
    task: tasks.TaskArrays
    plan: bank_lib.Plan


def _wrap(x: jax.Array, period: jax.Array) -> jax.Array:
    """x mapped into [-period / 2, period / 2)."""
    return (x + period / 2) % period - period / 2


def _ramp(x: jax.Array, lo: float, hi: float) -> jax.Array:
    """0 at x <= lo, 1 at x >= hi, linear between."""
    return jnp.clip((x - lo) / (hi - lo), 0.0, 1.0)


def _rz(yaw: jax.Array) -> jax.Array:
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def primitive_tasks(task: tasks.TaskArrays, n_prims: int) -> jax.Array:
    """[P] which task each plan primitive serves (the bank plans one primitive per task,
    except order_by_size: one per moved cube); primitives past the plan get C."""
    c = task.family.shape[0]
    rows = task.family == tasks.FAMILY_ID["order_by_size"]
    per = jnp.where(rows, jnp.maximum((task.row >= 0).sum(-1) - 1, 1), 1)
    per = jnp.where(jnp.arange(c) < task.n, per, 0)
    end = jnp.cumsum(per)  # [C] one past each task's last primitive
    return jnp.sum(end[None, :] <= jnp.arange(n_prims)[:, None], axis=1)


class Expert:
    """``act(state, carry, key) -> (action [7], carry)`` for one env; the carry is unused
    (the expert has no memory) and kept so that it is a rollout actor."""

    def __init__(self, env: tabletop.TabletopEnv):
        self.env = env
        self.integrator = env.cfg.control == "integrator"
        self.sym = jnp.asarray([_SYM.get(o.shape, ROUND) for o in env.catalogue])
        m = env.mj_model
        slide = [j for j in range(m.njnt) if m.jnt_type[j] == 2][0]
        finger_body = int(m.jnt_bodyid[slide])
        finger_axis = np.asarray(m.jnt_axis[slide])
        d = mujoco.MjData(m)
        d.qpos[env.arm_q] = tabletop.scene.HOME_QPOS
        mujoco.mj_kinematics(m, d)
        ax = d.xmat[finger_body].reshape(3, 3) @ finger_axis
        self.home_axis_yaw = float(np.arctan2(ax[1], ax[0]))
        self.home_rot = jnp.asarray(env.home_rot, jnp.float32)
        self.handle = jnp.asarray([o.shape == "mug" for o in env.catalogue])
        # where each object is grasped, in its body frame [K, 3]: the centre, except the
        # spoon, held by its flat head box (its round handle slid out of the pads)
        at = np.zeros((len(env.catalogue), 3), np.float32)
        for k, o in enumerate(env.catalogue):
            if o.shape == "spoon":
                at[k] = m.geom_pos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"obj{k}_g1")]
        self.grasp_at = jnp.asarray(at)
        # the object's width across the closed pads [K]
        ext = [SPOON_HEAD_WIDTH if o.shape == "spoon" else o.grip or 2 * o.radius
               for o in env.catalogue]  # fmt: skip
        self.extent = jnp.asarray(ext, jnp.float32)
        hh = np.asarray(env.geom.half_h)
        # grip height above the object's centre when it rests on the table [K]: a thin
        # object (the 2 cm spoon) is pinched by the pads' lowest 4 mm at MIN_GRIP_Z and
        # slips out, so it is gripped with the pads brushing the table
        self.grip_dz = jnp.asarray(
            np.where(hh < 0.015, THIN_GRIP_Z - hh, np.maximum(hh, MIN_GRIP_Z) - hh), jnp.float32
        )

    # ----- what the expert reads ---------------------------------------------------------
    def view(self, state: State) -> ExpertView:
        """The view of an env state (the simulator's values of the observed quantities)."""
        env, d = self.env, state.pipeline_state
        ep: tabletop.Episode = state.info["ep"]
        r = d.site_xmat[env.site].reshape(3, 3)
        hand, hand_yaw = d.site_xpos[env.site], self._yaw_rel(r[:, 0])
        base, base_yaw = hand, hand_yaw
        if self.integrator:
            base, base_yaw = ep.target_pos, self._yaw_rel(ep.target_rot[:, 0])
        return ExpertView(
            hand=hand, hand_yaw=hand_yaw, base=base, base_yaw=base_yaw,
            width=d.qpos[env.finger_q].sum(), pos=d.xpos[env.obj_body],
            yaw=tabletop._yaw_of(d.xquat[env.obj_body]), on_table=ep.on_table,
            current=ep.current, task=ep.task, plan=ep.plan,
        )  # fmt: skip

    def view_of_state_vector(
        self, obs: jax.Array, task: tasks.TaskArrays, plan: bank_lib.Plan
    ) -> ExpertView:
        """The view rebuilt from a state-mode observation vector [D] alone, plus the
        episode's task spec and plan (``obs_mode="state"``; ``TabletopEnv._state_vector``)."""
        lay = self.env.state_layout
        objs = obs[lay.objects].reshape(-1, 6)
        current = jnp.argmax(obs[lay.chain]).astype(jnp.int32)
        hand, hand_yaw = obs[:3], self._yaw_rel(obs[3:6])
        base, base_yaw = hand, hand_yaw
        if self.integrator:  # the commanded pose is in the proprioception
            base = hand + obs[10:13] * tabletop.TARGET_LEASH
            base_yaw = _wrap(hand_yaw + obs[13] * tabletop.MAX_DROT, 2 * jnp.pi)
        return ExpertView(
            hand=hand, hand_yaw=hand_yaw, base=base, base_yaw=base_yaw, width=obs[9],
            pos=objs[:, :3],
            yaw=jnp.arctan2(objs[:, 3], objs[:, 4]), on_table=objs[:, 5] > 0.5,
            current=current, task=task, plan=plan,
        )  # fmt: skip

    def _yaw_rel(self, x_axis: jax.Array) -> jax.Array:
        """Hand yaw relative to home from the hand's first rotation column [3]."""
        return tabletop.yaw_from_home(x_axis[:, None], self.home_rot)

    # ----- geometry helpers ----------------------------------------------------------------
    def _rear(self, obj, yaw, u) -> jax.Array:
        """How far the object reaches behind its centre, against the unit push direction u [2]."""
        c = self.env.corners[obj] @ _rz(yaw).T  # [8, 3] world-frame box corners
        box = jnp.max(-(c[:, :2] @ u))
        return jnp.where(self.sym[obj] == ROUND, self.env.geom.half_w[obj], box)

    def _depth(self, obj, yaw, u) -> jax.Array:
        """How deep behind its centre the object is ON the push line (against u [2]): the
        exit distance of the ray from the centre along -u through its footprint box (a
        spoon at 45 deg to the push is 6.5 cm deep at its farthest corner, 1.4-1.9 cm on
        the line)."""
        c = self.env.corners[obj]  # [8, 3] body frame
        lo, hi = jnp.min(c[:, :2], 0), jnp.max(c[:, :2], 0)
        dl = -(_rz(yaw)[:2, :2].T @ u)  # -u in the body frame
        dl = jnp.where(jnp.abs(dl) < 1e-6, 1e-6, dl)
        box = jnp.min(jnp.where(dl > 0, hi, lo) / dl)
        return jnp.where(self.sym[obj] == ROUND, self.env.geom.half_w[obj], box)

    def _grasp_yaw(self, obj, v: ExpertView, tgt, ref, onto) -> jax.Array:
        """Hand yaw (relative to home) that closes the fingers across the object.

        Among the grasps the object's symmetry allows (1 for long objects, 2 for square,
        6 for round 12-sided prisms, closed on two faces) take the least turn from the
        hand's current yaw whose open fingers land ``GRASP_CLEAR`` or more from the
        neighbours, both where the object is picked up and where it is released at its
        target xy ``tgt`` (the hand does not turn while carrying: fingers opening across a
        row, a cube's neighbour 1 cm away, push it); below that, clearance outweighs the
        turn (a quarter turn is worth 3 mm). A mug is never closed across its handle.
        (Maximising clearance up to 5 cm instead made the turn's direction a function
        of every neighbour's place, which a state-vector policy did not learn.)
        ``onto``: the object goes on or into ``ref``, which then is no neighbour at the
        target. A deterministic function of the state.
        """
        sym, pos, yaw = self.sym[obj], v.pos, v.yaw
        want = yaw[obj] + jnp.where(sym == LONG, jnp.pi / 2, 0.0) - self.home_axis_yaw
        want = want + jnp.where(sym == ROUND, jnp.pi / 12, 0.0)
        period = jnp.where(sym == ROUND, jnp.pi / 6, jnp.where(sym == SQUARE, jnp.pi / 2, jnp.pi))
        base = _wrap(want, period)
        j = jnp.arange(6)
        step = jnp.where(sym == ROUND, jnp.pi / 6, jnp.pi / 2)
        n_ok = jnp.where(sym == ROUND, 6, jnp.where(sym == SQUARE, 2, 1))
        cand = _wrap(base + j * step, jnp.pi)
        axis_yaw = cand + self.home_axis_yaw
        axis = jnp.stack([jnp.cos(axis_yaw), jnp.sin(axis_yaw)], -1)  # [6, 2]
        fingers = pos[obj, :2] + axis[:, None, :] * jnp.array([[FINGER_REACH], [-FINGER_REACH]])
        at_tgt = tgt + axis[:, None, :] * jnp.array([[FINGER_REACH], [-FINGER_REACH]])
        k = jnp.arange(pos.shape[0])
        others = v.on_table & (k != obj)

        def clearance(f, near):  # fingers f [6, 2, 2]: the least gap to an object of near
            gap = jnp.linalg.norm(f[:, :, None, :] - pos[None, None, :, :2], axis=-1)
            gap = gap - self.env.geom.half_w[None, None, :]
            return jnp.min(jnp.where(near[None, None, :], gap, 1.0), axis=(1, 2))

        clear = jnp.minimum(
            clearance(fingers, others), clearance(at_tgt, others & ~(onto & (k == ref)))
        )
        turn = jnp.abs(_wrap(cand - v.hand_yaw, 2 * jnp.pi))
        score = jnp.minimum(clear, GRASP_CLEAR) - 0.002 * turn
        across_handle = jnp.abs(_wrap(axis_yaw - yaw[obj], jnp.pi)) < 0.8
        score = score - jnp.where(self.handle[obj] & across_handle, 1.0, 0.0)
        return cand[jnp.argmax(jnp.where(j < n_ok, score, -jnp.inf))]

    def _grasp_point(self, obj, v: ExpertView) -> jax.Array:
        """[3] where the grip site holds the object: its grasp point at the grip height."""
        at = (_rz(v.yaw[obj]) @ self.grasp_at[obj])[:2]
        return jnp.concatenate([v.pos[obj, :2] + at, (v.pos[obj, 2] + self.grip_dz[obj])[None]])

    def _holding(self, obj, v: ExpertView) -> jax.Array:
        """[] bool: the object sits between the pads and the fingers are closed on it."""
        # loose about where the object hangs: a spoon held by its head swings 30-60 deg
        # about it, its centre up to 6 cm below and 2-3 cm aside of where it rests in the
        # pads; the fingers' opening (closed on it, not past it) is what tells. Off the
        # table and hanging under the hand (a spoon swinging in the pads, its grasp point
        # tilted away from where its yaw alone puts it) it is held too; a spoon lying on
        # the table or on a bowl's rim has its centre 4-7 cm aside of a hand at its head
        # (hanging: only once it is off its support; a hand still 2 cm or more above an
        # object lying there has not got it, whatever its fingers' opening says)
        gp = self._grasp_point(obj, v)
        dz = v.hand[2] - gp[2]
        up = _ramp(v.pos[obj, 2] - self.env.geom.half_h[obj], 0.002, 0.008)
        between = (
            (jnp.linalg.norm(v.hand[:2] - gp[:2]) < 0.04) & (dz > -0.02) & (dz < 0.02 + 0.06 * up)
        )
        hang = v.hand[2] - v.pos[obj, 2]
        lifted = (
            (v.pos[obj, 2] > self.env.geom.half_h[obj] + 0.015)
            & (jnp.linalg.norm(v.hand[:2] - v.pos[obj, :2]) < 0.035)
            & (hang > 0.0)
            & (hang < 0.09)
        )
        # a spoon pinched by the tip of its head hangs with the fingers 11-15 mm apart, below
        # the closed-on-it band: off its support the band reaches 8 mm lower (otherwise the
        # hold flickers, the fingers open and close at every crossing for 100+ steps)
        lo = self.extent[obj] - 0.012 - 0.008 * up
        closed = (v.width < self.extent[obj] + 0.003) & (v.width > lo)
        return (between | lifted) & closed

    def _placed(self, obj, tgt_xy, tgt_z, v: ExpertView) -> jax.Array:
        po = v.pos[obj]
        return (jnp.linalg.norm(po[:2] - tgt_xy) < 0.012) & (jnp.abs(po[2] - tgt_z) < 0.01)

    def _primitive(self, v: ExpertView) -> jax.Array:
        """[] the active plan primitive: the current subtask's; within order_by_size the
        cube held, else the first one not at its place, else its last."""
        plan = v.plan
        n = plan.kind.shape[0]
        of_task = primitive_tasks(v.task, n) == v.current
        tgt_xy = v.pos[plan.ref, :2] + plan.offset[:, :2]
        obj = plan.obj
        held = jax.vmap(lambda o: self._holding(o, v))(obj)
        placed = jax.vmap(lambda o, t, z: self._placed(o, t, z, v))(obj, tgt_xy, plan.offset[:, 2])
        idx = jnp.arange(n)
        first = lambda m: jnp.min(jnp.where(m, idx, n))
        last = jnp.max(jnp.where(of_task, idx, -1))
        p = jnp.where(first(of_task & held) < n, first(of_task & held), first(of_task & ~placed))
        p = jnp.where(p < n, p, last)
        return jnp.clip(p, 0, n - 1)

    # ----- the policy ----------------------------------------------------------------------
    def policy(self, v: ExpertView) -> jax.Array:
        """The action [7] at the view ``v``."""
        plan = v.plan
        p = self._primitive(v)
        kind, obj, ref, off = plan.kind[p], plan.obj[p], plan.ref[p], plan.offset[p]
        wp_pp, yaw_pp, grip_pp, xy_pp, speed_pp = self._pick_place(v, obj, ref, off)
        wp_pu, yaw_pu, grip_pu, xy_pu, speed_pu = self._push(v, obj, ref)
        push = kind == bank_lib.PUSH
        sel = lambda a, b: jnp.where(push, b, a)
        wp, yaw_goal = sel(wp_pp, wp_pu), sel(yaw_pp, yaw_pu)
        grip, xy_gain, speed = sel(grip_pp, grip_pu), sel(xy_pp, xy_pu), sel(speed_pp, speed_pu)
        idle = (kind == 0) | (v.current >= v.task.n)
        wp = jnp.where(idle, jnp.concatenate([v.hand[:2], jnp.full(1, 0.2)]), wp)
        yaw_goal = jnp.where(idle, v.hand_yaw, yaw_goal)
        grip = jnp.where(idle, 1.0, grip)
        return self._action(v, wp, yaw_goal, grip, xy_gain, speed)

    def _action(self, v, wp, yaw_goal, grip, xy_gain, speed) -> jax.Array:
        """Proportional steps toward (wp [3], yaw_goal []), saturated by the vector norm."""
        dpos = (wp - v.base) / self.env.dpos_step
        dpos = dpos * jnp.array([1.0, 1.0, 0.0]) * xy_gain + dpos * jnp.array([0.0, 0.0, 1.0])
        norm = jnp.linalg.norm(dpos)
        dpos = dpos * jnp.minimum(1.0, speed / jnp.maximum(norm, 1e-9))
        dyaw = jnp.clip(_wrap(yaw_goal - v.base_yaw, 2 * jnp.pi) / tabletop.MAX_DROT, -1.0, 1.0)
        act = jnp.concatenate([dpos, jnp.zeros(2), dyaw[None], jnp.asarray(grip)[None]])
        return act.astype(jnp.float32)

    def _pick_place(self, v: ExpertView, obj, ref, off):
        """(waypoint [3], yaw goal, gripper, xy gain, speed) of a pick-and-place."""
        hh = self.env.geom.half_h
        g, po = v.hand, v.pos[obj]
        tgt = v.pos[ref, :2] + off[:2]
        onto = jnp.all(off[:2] == 0)  # a stack or inside: the object goes on or into ref
        carry_z = jnp.maximum(off[2], hh[obj]) + hh[obj] + CLEAR_Z
        gp = self._grasp_point(obj, v)
        holding = self._holding(obj, v)
        placed = self._placed(obj, tgt, off[2], v)
        xyz = lambda xy, z: jnp.concatenate([xy, jnp.asarray(z)[None]])
        # holding: carry over the target, lower in a funnel, open once down there
        err = jnp.linalg.norm(po[:2] - tgt)
        over = 1.0 - _ramp(err, 0.006, 0.02)
        comp = g[:2] + (tgt - po[:2])  # the hand xy that puts the object over its target
        place_gz = g[2] + (off[2] - po[2]) + 0.004
        hold_wp = xyz(comp, carry_z + over * (place_gz - carry_z))
        high = _ramp(g[2], carry_z - 0.05, carry_z - 0.02)
        hold_xy = jnp.maximum(high, over)
        # released once down at its target height; into a container within 1.2 cm of it
        # (a mug comes to rest on a bowl's curved floor 5-6 mm above the plan's height)
        tol = jnp.where(onto & (self.env.geom.inner[ref] > 0), 0.012, 0.008)
        down = 1.0 - _ramp(po[2] - off[2], tol - 0.004, tol)
        # or within 1.6 cm of it with the hand blocked (the commanded pose 4-8 mm or more
        # below it: a cube turned in the pads hangs 1.1 cm above the table, and the
        # fingers touch down first; it was held there until the chain's steps ran out)
        blocked = _ramp(g[2] - v.base[2], 0.004, 0.008)
        near = 1.0 - _ramp(po[2] - off[2], tol + 0.004, tol + 0.008)
        release = jnp.maximum(down, blocked * near) * (1.0 - _ramp(err, 0.008, 0.012))
        hold_grip = -1.0 + 2.0 * release
        hold_speed = jnp.where(self.sym[obj] == LONG, 0.5, 1.0)
        # placed, not holding: open and rise
        rise_z_gain = _ramp(v.width, self.extent[obj] + 0.006, self.extent[obj] + 0.016)
        rise_wp = xyz(g[:2], g[2] + rise_z_gain * (carry_z - g[2]))
        # approach: over the grasp point, descend in a funnel, close at the grip height
        want_yaw = self._grasp_yaw(obj, v, tgt, ref, onto)
        dxy = jnp.linalg.norm(g[:2] - gp[:2])
        yaw_err = jnp.abs(_wrap(want_yaw - v.hand_yaw, 2 * jnp.pi))
        # (the funnel is wide: at the edge of the arm's reach the hand sits ~1.4 cm off
        # a target it cannot reach, and a narrow one bounced it up and down)
        aligned = (1.0 - _ramp(dxy, 0.012, 0.03)) * (1.0 - _ramp(yaw_err, 0.05, 0.15))
        app_wp = xyz(gp[:2], carry_z + aligned * (gp[2] - carry_z))
        # low, the hand moves sideways only within 1-2.5 cm of the grasp point (further off
        # it rises first: a finger caught an object and dragged it toward the robot's base,
        # the grasp point moving ahead of the hand)
        app_xy = jnp.maximum(_ramp(g[2], gp[2] + 0.04, gp[2] + 0.07), 1.0 - _ramp(dxy, 0.01, 0.025))
        close = (1.0 - _ramp(g[2] - gp[2], 0.004, 0.012)) * (1.0 - _ramp(dxy, 0.012, 0.02))
        app_grip = 1.0 - 2.0 * close
        # turning the hand low near objects sweeps them: turn while high or aligned
        pick = lambda a, b, c: jnp.where(holding, a, jnp.where(placed, b, c))
        wp = pick(hold_wp, rise_wp, app_wp)
        yaw_goal = pick(v.hand_yaw, v.hand_yaw, want_yaw)
        grip = pick(hold_grip, 1.0, app_grip)
        xy_gain = pick(hold_xy, 0.0, app_xy)
        speed = pick(hold_speed, 1.0, 1.0)
        return wp, yaw_goal, grip, xy_gain, speed

    def _push(self, v: ExpertView, obj, ref):
        """(waypoint [3], yaw goal, gripper, xy gain, speed) of a push toward ``ref``."""
        hh, hw = self.env.geom.half_h, self.env.geom.half_w
        g, po, pr = v.hand, v.pos[obj], v.pos[ref]
        u = pr[:2] - po[:2]
        u = u / (jnp.linalg.norm(u) + 1e-9)
        rear = self._rear(obj, v.yaw[obj], u)
        depth = self._depth(obj, v.yaw[obj], u)
        push_tgt = pr[:2] - u * (hw[obj] + hw[ref] + 0.01)
        # low: a can pushed at mid-height tips (friction 1); a thin object is pushed with
        # the pads' bottom 2 mm above the table
        push_z = jnp.where(hh[obj] < 0.015, PAD_HALF + 0.002, MIN_GRIP_Z)
        high = push_z + CLEAR_Z
        xyz = lambda xy, z: jnp.concatenate([xy, jnp.asarray(z)[None]])
        rel = g[:2] - po[:2]
        along = rel @ u
        lat = jnp.abs(rel[0] * u[1] - rel[1] * u[0])
        low = g[2] < push_z + 0.02
        # the lane: behind the object (not past its surface on the line), within reach
        lane = (along < -depth * 0.5) & (along > -(rear + 0.08)) & (lat < hw[obj] + 0.04)
        reached = jnp.linalg.norm(po[:2] - push_tgt) < 0.015
        ahead = po[:2] + u * 0.025 - u * (depth + 0.012)
        lined_up = po[:2] - u * (rear + 0.025)  # the pads 1 cm or more clear of it
        side_tol = jnp.maximum(0.015, 0.5 * hw[obj])
        on_line = 1.0 - _ramp(lat, 0.4 * side_tol, side_tol)
        stroke_wp = xyz(lined_up + on_line * (ahead - lined_up), push_z)
        dist = jnp.linalg.norm(po[:2] - push_tgt)
        stroke_speed = 0.3 + 0.2 * _ramp(dist, 0.06, 0.1)
        # descend 5 cm behind the object's rear, less (down to 3 cm) where that point
        # leaves the hand's reach (near the robot's base the arm cannot get there high)
        room = jnp.where(
            u > 0,
            (po[:2] - HAND_LO) / jnp.maximum(u, 1e-6),
            (HAND_HI - po[:2]) / jnp.maximum(-u, 1e-6),
        )
        behind = po[:2] - u * (rear + jnp.clip(jnp.min(room) - rear, 0.03, 0.05))
        d_behind = jnp.linalg.norm(g[:2] - behind)
        yaw_err = jnp.abs(_wrap(0.0 - v.hand_yaw, 2 * jnp.pi))
        # (wide, as the approach's: at the edge of reach or against a neighbour the hand
        # stops 1.5-1.7 cm off that point, and a narrow funnel held it hovering there)
        descend = (1.0 - _ramp(d_behind, 0.02, 0.035)) * (1.0 - _ramp(yaw_err, 0.05, 0.15))
        app_wp = xyz(behind, high + descend * (push_z - high))
        app_xy = jnp.maximum(
            _ramp(g[2], push_z + 0.04, push_z + 0.07), 1.0 - _ramp(d_behind, 0.03, 0.05)
        )
        stroking = low & lane & ~reached
        wp = jnp.where(reached, xyz(g[:2], high), jnp.where(stroking, stroke_wp, app_wp))
        xy_gain = jnp.where(reached, 0.0, jnp.where(stroking, 1.0, app_xy))
        speed = jnp.where(stroking, stroke_speed, 1.0)
        # the fingers close while high and stroke closed; low with something between
        # them (a push right after placing that object starts with the fingers around
        # it: closing gripped it and carried it off) they open, and close again up high
        grip = jnp.where(~stroking & (g[2] < high - 0.03) & (v.width > 0.005), 1.0, -1.0)
        return wp, jnp.zeros(()), grip, xy_gain, speed

    def mode(self, v: ExpertView) -> jax.Array:
        """[] int: which of ``MODES`` the expert is in at the view ``v`` (a diagnostic,
        derived from geometry exactly as ``policy`` does; e.g. where a failed episode ended)."""
        plan = v.plan
        p = self._primitive(v)
        kind, obj, ref, off = plan.kind[p], plan.obj[p], plan.ref[p], plan.offset[p]
        tgt = v.pos[ref, :2] + off[:2]
        holding, placed = self._holding(obj, v), self._placed(obj, tgt, off[2], v)
        pp = jnp.where(holding, 1, jnp.where(placed, 2, 0))
        pu = jnp.where(v.hand[2] < MIN_GRIP_Z + 0.02, 4, 3)
        m = jnp.where(kind == bank_lib.PUSH, pu, pp)
        return jnp.where((kind == 0) | (v.current >= v.task.n), 5, m).astype(jnp.int32)

    # ----- as a rollout actor ------------------------------------------------------------
    def act(self, state: State, carry=None, key=None) -> tuple[jax.Array, jax.Array]:
        """(action [7], carry): the rollout actor interface; the expert keeps no memory."""
        del key
        return self.policy(self.view(state)), jnp.zeros(()) if carry is None else carry


def init(batch_shape: tuple[int, ...] = ()) -> jax.Array:
    """The (unused) rollout carry of the expert."""
    return jnp.zeros(batch_shape)
