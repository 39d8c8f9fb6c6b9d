"""The scripted expert: a pure-JAX state machine over the bank's plan.

Each primitive of the plan is a pick-and-place (approach, descend, grasp, lift,
carry, lower, release, retreat) or a push (approach behind the object, descend,
line up behind it at the table, push toward the reference, retreat; an object
that drifts off the line is lined up again at the table). The expert steers the
controller's target pose, in the same 7-D action space as the policy, and reads
only the simulator state (object poses, the hand) that a perception stack would
estimate.

It checks its work with the env's own task predicate (``Episode.current``): a
primitive whose task already holds is skipped, the last primitive of a task that
does not hold after the retreat is done again from the objects' current poses,
and an object dropped on the lift or the carry is grasped again at once. Retries
are bounded only by the episode's step budget.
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
ROUND, SQUARE, LONG = 0, 1, 2
LINE_UP, STROKE = 2, 3
N_PHASES = 8
"""Phases of a pick-and-place primitive (a push has 5, padded to 8 with its last)."""
"""The push phases that move the hand at table height behind the object."""
_SYM = {"cube": SQUARE, "brick": LONG, "spoon": LONG, "plate": SQUARE, "bowl": SQUARE}


class ExpertState(NamedTuple):
    prim: jax.Array  # [] primitive index
    phase: jax.Array  # [] phase within the primitive
    timer: jax.Array  # [] control steps in this phase


def init(batch_shape: tuple[int, ...] = ()) -> ExpertState:
    z = jnp.zeros(batch_shape, jnp.int32)
    return ExpertState(z, z, z)


def _wrap(x: jax.Array, period: jax.Array) -> jax.Array:
    """x mapped into [-period / 2, period / 2)."""
    return (x + period / 2) % period - period / 2


def task_of_primitive(task: tasks.TaskArrays, p: jax.Array) -> tuple[jax.Array, ...]:
    """Which task primitive p serves: (task index, its first primitive, is p its last).

    The bank plans one primitive per task, except order_by_size: one per moved cube.
    """
    c = task.family.shape[0]
    rows = task.family == tasks.FAMILY_ID["order_by_size"]
    per = jnp.where(rows, jnp.maximum((task.row >= 0).sum(-1) - 1, 1), 1)
    per = jnp.where(jnp.arange(c) < task.n, per, 0)
    end = jnp.cumsum(per)  # [C] one past each task's last primitive
    t = jnp.minimum(jnp.sum(end <= p), c - 1)
    return t, end[t] - per[t], p == end[t] - 1


class Expert:
    """``act(env_state, expert_state) -> (action [7], expert_state)`` for one env."""

    def __init__(self, env: tabletop.TabletopEnv):
        self.env = env
        self.sym = jnp.asarray([_SYM.get(o.shape, ROUND) for o in env.catalogue])
        m = env.mj_model
        slide = [j for j in range(m.njnt) if m.jnt_type[j] == 2][0]
        self.finger_body = int(m.jnt_bodyid[slide])
        self.finger_axis = np.asarray(m.jnt_axis[slide])
        r0 = env.home_rot
        d = mujoco.MjData(m)
        d.qpos[env.arm_q] = tabletop.scene.HOME_QPOS
        mujoco.mj_kinematics(m, d)
        ax = d.xmat[self.finger_body].reshape(3, 3) @ self.finger_axis
        self.home_axis_yaw = float(np.arctan2(ax[1], ax[0]))
        self.home_rot = jnp.asarray(r0, jnp.float32)
        self.handle = jnp.asarray([o.shape == "mug" for o in env.catalogue])
        # where each object is grasped, in its body frame [K, 3]: the centre, except the
        # spoon, held by its flat head box (the round handle held by the pads' point
        # contacts slid down and pitched out of the grasp)
        at = np.zeros((len(env.catalogue), 3), np.float32)
        for k, o in enumerate(env.catalogue):
            if o.shape == "spoon":
                at[k] = m.geom_pos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"obj{k}_g1")]
        self.grasp_at = jnp.asarray(at)

    def _rear(self, obj, rot, u) -> jax.Array:
        """How far the object reaches behind its centre, against the unit push direction u [2]."""
        c = self.env.corners[obj] @ rot.T  # [8, 3] world-frame box corners
        box = jnp.max(-(c[:, :2] @ u))
        return jnp.where(self.sym[obj] == ROUND, self.env.geom.half_w[obj], box)

    def _depth(self, obj, rot, u) -> jax.Array:
        """How deep behind its centre the object is ON the push line (against u [2]).

        The exit distance of the ray from the centre along -u through the object's
        footprint box (``_rear`` is the farthest corner, off the line for a long
        object at a slant: a spoon at 45 deg to the push is 6.5 cm deep there but
        1.4-1.9 cm on the line, and a stroke aimed by it stopped short of the handle).
        """
        c = self.env.corners[obj]  # [8, 3] body frame
        lo, hi = jnp.min(c[:, :2], 0), jnp.max(c[:, :2], 0)
        dl = -(rot[:2, :2].T @ u)  # -u in the body frame (upright object)
        dl = jnp.where(jnp.abs(dl) < 1e-6, 1e-6, dl)  # parallel to a face: exits far away
        box = jnp.min(jnp.where(dl > 0, hi, lo) / dl)
        return jnp.where(self.sym[obj] == ROUND, self.env.geom.half_w[obj], box)

    def _grasp_delta(self, obj, pos, yaw, on_table, current_delta) -> jax.Array:
        """Hand yaw offset from home that closes the fingers across the object.

        Among the grasps the object's symmetry allows (1 for long objects, 2 for
        square, 6 for round ones) take the one whose open fingers land farthest
        from the neighbours, with a small preference for the current yaw. Round
        objects are 12-sided prisms: the pads close on two faces (15 deg off the
        vertices), never on two edges, where the can slid out along the pads; a
        mug is never closed across its handle.
        """
        sym = self.sym[obj]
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
        gap = jnp.linalg.norm(fingers[:, :, None, :] - pos[None, None, :, :2], axis=-1)
        gap = gap - self.env.geom.half_w[None, None, :]
        others = on_table & (jnp.arange(pos.shape[0]) != obj)
        clear = jnp.min(jnp.where(others[None, None, :], gap, 1.0), axis=(1, 2))
        score = jnp.minimum(clear, 0.05) - 0.02 * jnp.abs(_wrap(cand - current_delta, 2 * jnp.pi))
        across_handle = jnp.abs(_wrap(axis_yaw - yaw[obj], jnp.pi)) < 0.8
        score = score - jnp.where(self.handle[obj] & across_handle, 1.0, 0.0)
        return cand[jnp.argmax(jnp.where(j < n_ok, score, -jnp.inf))]

    def _rot(self, delta: jax.Array) -> jax.Array:
        c, s = jnp.cos(delta), jnp.sin(delta)
        rz = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return rz @ self.home_rot

    def act(self, state: State, es: ExpertState) -> tuple[jax.Array, ExpertState]:
        env, d = self.env, state.pipeline_state
        ep: tabletop.Episode = state.info["ep"]
        plan = ep.plan
        p = jnp.minimum(es.prim, plan.kind.shape[0] - 1)
        kind, obj, ref, off = plan.kind[p], plan.obj[p], plan.ref[p], plan.offset[p]
        pos, _ = env._objects(d)
        rot_o = d.xmat[jnp.asarray(env.obj_body)[obj]]  # [3, 3]
        yaw = tabletop._yaw_of(d.xquat[env.obj_body])
        g = d.site_xpos[env.site]
        po, pr = pos[obj], pos[ref]
        hh, hw = env.geom.half_h, env.geom.half_w
        pg = po[:2] + (rot_o @ self.grasp_at[obj])[:2]  # grasp point
        # a thin object (the 2 cm spoon) is pinched by the pads' lowest 4 mm at
        # MIN_GRIP_Z and slips down out of them: grip it with the pads brushing the table
        grip_z = jnp.where(hh[obj] < 0.015, THIN_GRIP_Z, jnp.maximum(po[2], MIN_GRIP_Z))
        carry_z = jnp.maximum(off[2], hh[obj]) + hh[obj] + CLEAR_Z  # fixed: not the held object's z
        tgt = pr[:2] + off[:2]
        # push: the target beside the reference, on the side the object comes from
        u = pr[:2] - po[:2]
        u = u / (jnp.linalg.norm(u) + 1e-9)
        rear = self._rear(obj, rot_o, u)  # a spoon across the push line is 1 cm deep, not 7.5
        depth = self._depth(obj, rot_o, u)  # the stroke's aim: the object's surface on the line
        push_tgt = pr[:2] - u * (hw[obj] + hw[ref] + 0.01)
        # low: a can pushed at mid-height tips (friction 1). A thin object (the spoon's
        # 1.2 cm head, a plate) is pushed with the pads' bottom 2 mm above the table: at
        # MIN_GRIP_Z their lower edge met its top edge and pinned it to the table
        push_z = jnp.where(hh[obj] < 0.015, PAD_HALF + 0.002, MIN_GRIP_Z)
        behind = po[:2] - u * (rear + 0.05)
        comp = g[:2] + (tgt - po[:2])  # hand xy that puts the held object over the target
        place_gz = g[2] + (off[2] - po[2]) + 0.004
        r_rel = ep.target_rot @ self.home_rot.T
        current_delta = jnp.arctan2(r_rel[1, 0], r_rel[0, 0])
        rot_obj = self._rot(self._grasp_delta(obj, pos, yaw, ep.on_table, current_delta))
        rot_home = self.home_rot
        t = es.timer
        near = lambda a, b, tol: jnp.linalg.norm(a - b) < tol

        xyz = lambda xy, z: jnp.concatenate([xy, jnp.asarray(z)[None]])
        hold = ep.target_pos[:2]
        at_grip = near(g[:2], pg, 0.008) & (g[2] < grip_z + 0.008)
        # pick-and-place phases: (waypoint, gripper, rotation, finished?)
        pp = [
            (xyz(pg, carry_z), 1.0, rot_obj, near(g, xyz(pg, carry_z), 0.02) | (t > 60)),
            (xyz(pg, grip_z), 1.0, rot_obj, at_grip | (t > 30)),
            (xyz(pg, grip_z), -1.0, rot_obj, t >= 8),
            (xyz(hold, carry_z), -1.0, ep.target_rot, (g[2] > carry_z - 0.02) | (t > 30)),
            (xyz(comp, carry_z), -1.0, ep.target_rot, near(po[:2], tgt, 0.008) | (t > 70)),
            (xyz(comp, place_gz), -1.0, ep.target_rot, (po[2] - off[2] < 0.006) | (t > 30)),
            (ep.target_pos, 1.0, ep.target_rot, t >= 6),
            (xyz(hold, carry_z), 1.0, ep.target_rot, (g[2] > carry_z - 0.03) | (t > 25)),
        ]
        ahead = po[:2] + u * 0.025 - u * (depth + 0.012)
        # pushing goes astray when the hand leaves the line behind the object: stop rather
        # than drag the object sideways. Drifted sideways with the hand still behind it:
        # back off and line up again at the table (LINE_UP), then a new stroke;
        # past it: lift and approach again from above
        rel = g[:2] - po[:2]
        # (sideways: half the object's footprint radius, at least 1.5 cm: a large cube
        # drifting 1.5 cm off the line is still pushed on its face)
        side_tol = jnp.maximum(0.015, 0.5 * hw[obj])
        drifted = jnp.abs(rel[0] * u[1] - rel[1] * u[0]) > side_tol
        passed = rel @ u > -depth * 0.5
        reached = near(po[:2], push_tgt, 0.015)
        lined_up = po[:2] - u * (rear + 0.025)  # the pads 1 cm or more clear of it
        rot_push = rot_home  # turning the 20 cm wide hand low near objects sweeps them
        high = push_z + CLEAR_Z
        pu = [
            (xyz(behind, high), -1.0, rot_push, near(g, xyz(behind, high), 0.015) | (t > 60)),
            (xyz(behind, push_z), -1.0, rot_push, near(g, xyz(behind, push_z), 0.01) | (t > 30)),
            (  # LINE_UP
                xyz(lined_up, push_z),
                -1.0,
                rot_push,
                near(g, xyz(lined_up, push_z), 0.008) | (t > 20),
            ),
            (  # STROKE
                xyz(ahead, push_z),
                -1.0,
                rot_push,
                reached | ((t > 3) & (drifted | passed)) | (t > 90),
            ),
            (xyz(hold, high), -1.0, rot_push, (g[2] > high - 0.03) | (t > 25)),
        ]
        n_phases = jnp.where(kind == bank_lib.PUSH, len(pu), len(pp))
        assert len(pp) == N_PHASES, len(pp)
        pu = pu + [pu[-1]] * (N_PHASES - len(pu))
        ph = jnp.minimum(es.phase, len(pp) - 1)
        sel = lambda i: jax.tree.map(
            lambda a, b: jnp.where(kind == bank_lib.PUSH, b, a), pp[i], pu[i]
        )
        options = [sel(i) for i in range(len(pp))]
        wp, grip, rot, fin = jax.tree.map(lambda *xs: jnp.stack(xs)[ph], *options)
        idle = kind == 0
        wp = jnp.where(idle, xyz(hold, 0.2), wp)
        grip = jnp.where(idle, 1.0, grip)
        # the stroke: 0.5 of full speed while the object is far from its target, 0.3 over
        # the last 8 cm (long pushes ran out of the episode's steps at 0.3)
        stroke = jnp.where(near(po[:2], push_tgt, 0.08), 0.3, 0.5)
        speed = jnp.where((kind == bank_lib.PUSH) & (ph >= LINE_UP) & (ph <= STROKE), stroke, 1.0)
        held = (kind == bank_lib.PICKPLACE) & (ph >= 3) & (ph <= 5)
        speed = jnp.where(held & (self.sym[obj] == LONG), 0.5, speed)
        dpos = jnp.clip((wp - ep.target_pos) / tabletop.MAX_DPOS, -speed, speed)
        drot = jnp.clip(tabletop.rot_error(rot, ep.target_rot) / tabletop.MAX_DROT, -1.0, 1.0)
        action = jnp.concatenate([dpos, drot, jnp.asarray(grip)[None]])
        # verification: the env's own predicate of the task this primitive serves. A
        # primitive whose task already holds is skipped before it starts; the last
        # primitive of a task that does not hold after its retreat is done again from the
        # task's first primitive, from the objects' current poses (order_by_size's earlier
        # primitives are skipped then when their cube already sits at its target)
        task_i, first, last_of_task = task_of_primitive(ep.task, p)
        task_done = ep.current > task_i
        placed = near(po[:2], tgt, 0.012) & (jnp.abs(po[2] - off[2]) < 0.01)
        skip = (
            (ph == 0)
            & ~idle
            & (task_done | (~last_of_task & placed & (kind == bank_lib.PICKPLACE)))
        )
        # an object left behind on the lift or dropped on the carry: grasp it again now
        lifted = ((ph == 3) & (g[2] > grip_z + 0.05)) | (ph == 4)
        dropped = (kind == bank_lib.PICKPLACE) & lifted & (po[2] < g[2] - 0.09)
        nxt = fin & ~idle
        last = ph >= n_phases - 1
        redo = nxt & last & last_of_task & ~task_done
        advance = (nxt & last & ~redo) | skip
        restart = redo | dropped
        line_up_again = (
            (kind == bank_lib.PUSH) & (ph == STROKE) & nxt & drifted & ~passed & ~reached
        )
        phase = jnp.where(nxt, jnp.where(line_up_again, LINE_UP, es.phase + 1), es.phase)
        es = ExpertState(
            prim=jnp.where(advance, p + 1, jnp.where(redo, first, es.prim)),
            phase=jnp.where(advance | restart, 0, phase),
            timer=jnp.where(advance | restart | nxt, 0, es.timer + 1),
        )
        return action.astype(jnp.float32), es
