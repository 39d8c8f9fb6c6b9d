"""The scripted expert: a pure-JAX state machine over the bank's plan.

Each primitive of the plan is a pick-and-place (approach, descend, grasp, lift,
carry, lower, release, retreat) or a push (approach behind the object, descend,
push toward the reference, retreat). The expert steers the controller's target
pose, in the same 7-D action space as the policy, and reads only the simulator
state (object poses, the hand) that a perception stack would estimate.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import State

from svm_jax.env import bank as bank_lib
from svm_jax.env import tabletop

PAD_HALF = 0.02
"""Half height of the finger pads: the grip site may not go lower than this."""
MIN_GRIP_Z = PAD_HALF + 0.004
CLEAR_Z = 0.12
FINGER_REACH = 0.045
"""Distance from the grip centre to an open finger pad's centre."""
ROUND, SQUARE, LONG = 0, 1, 2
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

    def _grasp_delta(self, obj, pos, yaw, on_table, current_delta) -> jax.Array:
        """Hand yaw offset from home that closes the fingers across the object.

        Among the grasps the object's symmetry allows (1 for long objects, 2 for
        square, 6 for round ones) take the one whose open fingers land farthest
        from the neighbours, with a small preference for the current yaw.
        """
        sym = self.sym[obj]
        want = yaw[obj] + jnp.where(sym == LONG, jnp.pi / 2, 0.0) - self.home_axis_yaw
        base = jnp.where(
            sym == ROUND, 0.0, _wrap(want, jnp.where(sym == SQUARE, jnp.pi / 2, jnp.pi))
        )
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
        yaw = tabletop._yaw_of(d.xquat[env.obj_body])
        g = d.site_xpos[env.site]
        po, pr = pos[obj], pos[ref]
        hh, hw = env.geom.half_h, env.geom.half_w
        grip_z = jnp.maximum(po[2], MIN_GRIP_Z)
        carry_z = jnp.maximum(off[2], hh[obj]) + hh[obj] + CLEAR_Z  # fixed: not the held object's z
        tgt = pr[:2] + off[:2]
        # push: the target beside the reference, on the side the object comes from
        u = pr[:2] - po[:2]
        u = u / (jnp.linalg.norm(u) + 1e-9)
        push_tgt = pr[:2] - u * (hw[obj] + hw[ref] + 0.01)
        push_z = jnp.maximum(hh[obj], MIN_GRIP_Z)
        behind = po[:2] - u * (hw[obj] + 0.05)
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
        # pick-and-place phases: (waypoint, gripper, rotation, finished?)
        pp = [
            (xyz(po[:2], carry_z), 1.0, rot_obj, near(g, xyz(po[:2], carry_z), 0.02) | (t > 60)),
            (xyz(po[:2], grip_z), 1.0, rot_obj, near(g, xyz(po[:2], grip_z), 0.008) | (t > 30)),
            (xyz(po[:2], grip_z), -1.0, rot_obj, t >= 8),
            (xyz(hold, carry_z), -1.0, ep.target_rot, (g[2] > carry_z - 0.02) | (t > 30)),
            (xyz(comp, carry_z), -1.0, ep.target_rot, near(po[:2], tgt, 0.008) | (t > 70)),
            (xyz(comp, place_gz), -1.0, ep.target_rot, (po[2] - off[2] < 0.006) | (t > 30)),
            (ep.target_pos, 1.0, ep.target_rot, t >= 6),
            (xyz(hold, carry_z), 1.0, ep.target_rot, (g[2] > carry_z - 0.03) | (t > 25)),
        ]
        ahead = po[:2] + u * 0.025 - u * (hw[obj] + 0.012)
        # pushing goes astray when the hand leaves the line behind the object: stop,
        # lift and approach again (a new stroke) rather than drag the object sideways
        rel = g[:2] - po[:2]
        astray = (jnp.abs(rel[0] * u[1] - rel[1] * u[0]) > 0.015) | (rel @ u > -hw[obj] * 0.5)
        reached = near(po[:2], push_tgt, 0.015)
        rot_push = rot_home  # turning the 20 cm wide hand low near objects sweeps them
        high = push_z + CLEAR_Z
        pu = [
            (xyz(behind, high), -1.0, rot_push, near(g, xyz(behind, high), 0.015) | (t > 60)),
            (xyz(behind, push_z), -1.0, rot_push, near(g, xyz(behind, push_z), 0.01) | (t > 30)),
            (xyz(ahead, push_z), -1.0, rot_push, reached | ((t > 3) & astray) | (t > 90)),
            (xyz(hold, high), -1.0, rot_push, (g[2] > high - 0.03) | (t > 25)),
        ]
        pu = pu + [pu[-1]] * (len(pp) - len(pu))
        n_phases = jnp.where(kind == bank_lib.PUSH, 4, len(pp))
        ph = jnp.minimum(es.phase, len(pp) - 1)
        sel = lambda i: jax.tree.map(
            lambda a, b: jnp.where(kind == bank_lib.PUSH, b, a), pp[i], pu[i]
        )
        options = [sel(i) for i in range(len(pp))]
        wp, grip, rot, fin = jax.tree.map(lambda *xs: jnp.stack(xs)[ph], *options)
        idle = kind == 0
        wp = jnp.where(idle, xyz(hold, 0.2), wp)
        grip = jnp.where(idle, 1.0, grip)
        speed = jnp.where((kind == bank_lib.PUSH) & (ph == 2), 0.3, 1.0)
        dpos = jnp.clip((wp - ep.target_pos) / tabletop.MAX_DPOS, -speed, speed)
        drot = jnp.clip(tabletop.rot_error(rot, ep.target_rot) / tabletop.MAX_DROT, -1.0, 1.0)
        action = jnp.concatenate([dpos, drot, jnp.asarray(grip)[None]])
        nxt = fin & ~idle
        last = ph >= n_phases - 1
        restart = (kind == bank_lib.PUSH) & last & ~reached  # another stroke
        es = ExpertState(
            prim=jnp.where(nxt & last & ~restart, es.prim + 1, es.prim),
            phase=jnp.where(nxt, jnp.where(last, 0, es.phase + 1), es.phase),
            timer=jnp.where(nxt, 0, es.timer + 1),
        )
        return action.astype(jnp.float32), es
