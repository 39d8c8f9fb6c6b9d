"""The MJX tabletop environment, with brax's ``Env`` API.

``reset(rng) -> State`` draws an episode from the task bank; ``step(state,
action) -> State`` applies a 7-D end-effector action:

    a = (dx, dy, dz, droll, dpitch, dyaw, gripper) in [-1, 1]^7 (clipped);
    the hand's target is the measured hand pose (``EnvConfig.control="hand"``; or the
    previous target, "integrator") moved by a[:3] * MAX_DPOS metres (``hand_step``
    under "hand") and rotated by a[3:6] * MAX_DROT radians (world-frame rotation
    vector) per control step;
    gripper -1 = closed, +1 = open (finger target 0.04 * (g + 1) / 2 m).
    With ``EnvConfig.upright`` (the default) roll and pitch are not executed: the
    hand stays pointing down and turns about the vertical only (``command``).

The target pose is turned into joint targets by damped least-squares IK on
the grip site's Jacobian (with a null-space pull to the home posture), clipped
to the joint limits; the position actuators track them for ``substeps``
physics steps (a ``lax.scan`` over ``mjx.step``).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from svm_jax.config import PROPRIO_DIM, EnvConfig
from svm_jax.env import bank as bank_lib
from svm_jax.env import render, scene, tasks

MAX_DPOS = 0.02
MAX_DROT = 0.1
TARGET_LEASH = 0.05
"""The target may lead the hand by at most this much (metres): no wind-up."""
HAND_LO = np.array([0.15, -0.45, 0.01])
HAND_HI = np.array([0.85, 0.45, 0.55])


class Obs(NamedTuple):
    """One observation (add a leading batch axis under vmap)."""

    rgb: jax.Array  # [H, W, 3] in [0, 1]
    depth: jax.Array  # [H, W, 1] metres
    boxes: jax.Array  # [K, 4] normalised (x_min, y_min, x_max, y_max)
    box_mask: jax.Array  # [K]
    poses: jax.Array  # [K, K, 4]
    hand_poses: jax.Array  # [K, 4] each object relative to the hand (``hand_relative``)
    proprio: jax.Array  # [PROPRIO_DIM]
    tokens: jax.Array  # [L] int32 instruction token ids
    token_mask: jax.Array  # [L]


class Variant(NamedTuple):
    """What may differ between calls of ONE compiled rollout of an env: the task bank's
    arrays (``BankArrays``) and the observation noise ([] arrays). Everything else
    of the env (its split's MuJoCo model, image size, step counts) is compiled in."""

    bank: Any
    depth_noise: jax.Array
    box_noise: jax.Array
    box_dropout: jax.Array

    def noise(self) -> jax.Array:
        """[3] (depth_noise, box_noise, box_dropout), as ``Episode.noise`` holds them."""
        return jnp.stack([self.depth_noise, self.box_noise, self.box_dropout]).astype(jnp.float32)


BANK_FIELDS = ("distractors", "paraphrase", "min_on_table", "chain_min", "chain_max", "families")
"""EnvConfig fields a ``Variant`` can change by sampling another bank."""
NOISE_FIELDS = ("depth_noise", "box_noise", "box_dropout")
"""EnvConfig fields a ``Variant`` carries as arrays."""


def bank_arrays(bank: bank_lib.Bank) -> tuple:
    """A bank's per-episode arrays, as ``reset`` indexes them (leading axis N)."""
    task = tasks.TaskArrays(bank.family, bank.a, bank.b, bank.row, bank.offset, bank.row_sign,
                            bank.n_tasks)  # fmt: skip
    return jax.tree.map(
        jnp.asarray,
        (bank.on_table, bank.pos, bank.yaw, bank.rgb, task, bank.plan, bank.tokens,
         bank.token_mask),
    )  # fmt: skip


class Episode(NamedTuple):
    """Per-episode state carried in ``State.info["ep"]``."""

    index: jax.Array
    task: tasks.TaskArrays
    plan: bank_lib.Plan
    on_table: jax.Array  # [K] bool
    rgb: jax.Array  # [K, 3]
    tokens: jax.Array
    token_mask: jax.Array
    target_pos: jax.Array  # [3]
    target_rot: jax.Array  # [3, 3]
    current: jax.Array  # [] subtask index
    errors: jax.Array  # [C] error at completion (nan before)
    steps: jax.Array  # [] control steps taken
    key: jax.Array
    noise: jax.Array  # [3] depth_noise, box_noise, box_dropout of the Variant


def _rotvec_to_mat(v: jax.Array) -> jax.Array:
    th = jnp.sqrt(jnp.sum(v**2) + 1e-12)
    k = v / th
    kx = jnp.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return jnp.eye(3) + jnp.sin(th) * kx + (1 - jnp.cos(th)) * kx @ kx


UPRIGHT = np.array([1, 1, 1, 0, 0, 1, 1], np.float32)
"""The action components upright control executes (roll and pitch dropped)."""


def executed(actions: jax.Array, upright: bool) -> jax.Array:
    """What the controller executes of actions [..., 7]: clipped to [-1, 1], and with
    roll and pitch zeroed when ``upright`` (``command``). CoT-RL quantizes this, so a
    candidate's summary describes the motion the hand makes, not a dropped command."""
    a = jnp.clip(actions, -1.0, 1.0)
    if upright:
        a = a * jnp.asarray(UPRIGHT, a.dtype)
    return a


def command(
    a: jax.Array,
    target_pos: jax.Array,
    target_rot: jax.Array,
    ee: jax.Array,
    upright: bool,
    step: float = MAX_DPOS,
) -> tuple[jax.Array, jax.Array]:
    """The controller's next target pose (position [3], rotation [3, 3]) for a clipped
    action a [7], the hand at ee [3]: moved by a[:3] * step, on a TARGET_LEASH leash inside the
    workspace, the rotation turned by the world-frame rotation vector a[3:6] * MAX_DROT,
    its roll and pitch dropped when ``upright`` (a turn about world z keeps a vertical
    grip axis vertical).

    Why upright is the default: the scripted expert never tilts the hand (its roll and
    pitch are 0 at every step), so a cloned policy's small roll and pitch errors had
    nothing to correct them; they integrated into a tilt that no demonstration visits.
    An MLP fitted to 32 expert episodes (state input) reproduced 0 of them in closed
    loop with six-DoF control, 11 of them upright (BUILD_NOTES.md, "The world").
    """
    tpos = jnp.clip(target_pos + a[:3] * step, ee - TARGET_LEASH, ee + TARGET_LEASH)
    tpos = jnp.clip(tpos, HAND_LO, HAND_HI)
    turn = executed(a, upright)[3:6] * MAX_DROT
    return tpos, _rotvec_to_mat(turn) @ target_rot


def rot_error(r_target: jax.Array, r: jax.Array) -> jax.Array:
    """Rotation vector [3] taking r to r_target (world frame)."""
    e = r_target @ r.T
    cos = jnp.clip((jnp.trace(e) - 1) / 2, -1.0, 1.0)
    th = jnp.arccos(cos)
    w = jnp.array([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]])
    return w * jnp.where(th < 1e-4, 0.5, th / (2 * jnp.sin(th) + 1e-12))


class StateLayout(NamedTuple):
    """Where each part of a state-mode observation vector sits (``TabletopEnv._state_vector``),
    for a catalogue of k objects: ``s[..., layout.objects]`` etc."""

    proprio: slice  # PROPRIO_DIM columns (``TabletopEnv.proprio``)
    objects: slice  # 6 per object: position, sin / cos yaw, on-table
    family: slice  # one-hot of the current subtask's family (5)
    a: slice  # one-hot of its object (k)
    b: slice  # one-hot of its reference (k)
    offset: slice  # its metric offset (3)
    row_sign: slice  # (1)
    chain: slice  # one-hot of the current subtask's index (tasks.MAX_CHAIN)
    size: int


def state_layout(k: int) -> StateLayout:
    """The ``StateLayout`` of a catalogue of k objects."""
    widths = (PROPRIO_DIM, 6 * k, 5, k, k, 3, 1, tasks.MAX_CHAIN)
    ends = np.cumsum(widths)
    return StateLayout(
        *(slice(int(e - w), int(e)) for e, w in zip(ends, widths, strict=True)), int(ends[-1])
    )


def yaw_from_home(rot: jax.Array, home_rot: jax.Array) -> jax.Array:
    """[] yaw of a hand rotation [3, 3] about world z relative to the home one: the angle
    from home's first column to rot's, both projected on the table plane."""
    h, x = home_rot[:, 0], rot[:, 0]
    return jnp.arctan2(h[0] * x[1] - h[1] * x[0], h[0] * x[0] + h[1] * x[1])


def _yaw_of(quat: jax.Array) -> jax.Array:
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class TabletopEnv(Env):
    """Franka Panda tabletop manipulation on MJX (see the module docstring)."""

    def __init__(
        self,
        cfg: EnvConfig,
        split: str = "seen",
        bank: bank_lib.Bank | None = None,
        seed: int = 0,
        tokenize: Any = None,
        role: str = "train",
    ):
        """Without ``bank``, the env samples ``cfg.task_bank_size`` entries from the
        (``seed``, ``role``) streams (``bank_lib.ROLES``: train | dagger | eval)."""
        self.cfg, self.split = cfg, split
        if role not in bank_lib.ROLES:
            raise ValueError(f"unknown bank role {role!r}; known: {list(bank_lib.ROLES)}")
        if cfg.obs_mode not in ("full", "state"):
            raise ValueError(f"EnvConfig.obs_mode={cfg.obs_mode!r}; known: full, state")
        if cfg.control not in ("hand", "integrator"):
            raise ValueError(f"EnvConfig.control={cfg.control!r}; known: hand, integrator")
        if not 0.0 < cfg.hand_step <= TARGET_LEASH:
            raise ValueError(
                f"EnvConfig.hand_step={cfg.hand_step!r}: must be in (0, {TARGET_LEASH}] m"
            )
        self.dpos_step = MAX_DPOS if cfg.control == "integrator" else cfg.hand_step
        """Metres the target moves per unit of an action's a[:3]."""
        self.mj_model = scene.build_model(cfg, split)
        self.mx = mjx.put_model(self.mj_model)
        self.catalogue = scene.catalogue(split)
        self.bank = bank or bank_lib.sample_bank(
            cfg, split, cfg.task_bank_size, seed, tokenize, role=role
        )
        self.seed, self.tokenize, self.role = seed, tokenize, role
        self.variant = self.make_variant(self.bank)
        """The env's own bank and noise (``reset`` uses it; ``reset_in`` takes another)."""
        self._index_model()
        self.camera = render.make_camera(self.mj_model, "scene", cfg.image_size)
        self._views: dict[int, render.Camera] = {}

    def view(self, qpos: jax.Array, obj_rgb: jax.Array, size: int = 192) -> jax.Array:
        """The world at joint positions qpos [nq] (a recorded step: ``Trajectory.qpos``)
        from the viewing camera ("view", ``scene.VIEW_POS``), size x size RGB in [0, 1], with
        the episode's object colours obj_rgb [K, 3]: for people watching episodes, never an
        observation. The ray caster of the observations, so it needs no OpenGL."""
        if size not in self._views:
            self._views[size] = render.make_camera(self.mj_model, "view", size)
        d = mjx.kinematics(self.mx, mjx.make_data(self.mx).replace(qpos=qpos))
        rgb, _ = render.rgbd(self.mx, d, self._views[size], self.render_groups, self.geom_rgb,
                             self.geom_slot, obj_rgb)  # fmt: skip
        return rgb

    # ----- static indices -------------------------------------------------------------
    def _index_model(self) -> None:
        m = self.mj_model
        name = lambda t, n: mujoco.mj_name2id(m, t, n)
        self.site = name(mujoco.mjtObj.mjOBJ_SITE, scene.GRIP_SITE)
        if self.site < 0:
            raise ValueError(f"the Panda model has no site named {scene.GRIP_SITE!r}")
        hinges = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
        slides = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE]
        if len(hinges) != 7 or len(slides) != 2:
            raise ValueError(
                f"expected 7 arm hinges and 2 finger slides, got {len(hinges)}, {len(slides)}"
            )
        self.arm_q = np.array([m.jnt_qposadr[j] for j in hinges])
        self.arm_v = np.array([m.jnt_dofadr[j] for j in hinges])
        self.finger_q = np.array([m.jnt_qposadr[j] for j in slides])
        self.q_lo, self.q_hi = m.jnt_range[hinges, 0], m.jnt_range[hinges, 1]
        k = len(self.catalogue)
        self.obj_body = np.array([name(mujoco.mjtObj.mjOBJ_BODY, f"obj{i}") for i in range(k)])
        jnts = [name(mujoco.mjtObj.mjOBJ_JOINT, f"obj{i}_free") for i in range(k)]
        self.obj_q = np.array([m.jnt_qposadr[j] + np.arange(7) for j in jnts])
        self.obj_v = np.array([m.jnt_dofadr[j] + np.arange(6) for j in jnts])
        self.park = np.array([np.r_[scene.park_position(i), 1, 0, 0, 0] for i in range(k)])
        hh, hw, inner = bank_lib.geometry_arrays(self.catalogue)
        self.geom = tasks.Geometry(jnp.asarray(hh), jnp.asarray(hw), jnp.asarray(inner))
        self.geom_slot = jnp.asarray(
            [int(np.flatnonzero(self.obj_body == b)[0]) if b in self.obj_body else -1
             for b in m.geom_bodyid], jnp.int32)  # fmt: skip
        self.geom_rgb = jnp.asarray(m.geom_rgba[:, :3], jnp.float32)
        self.corners = jnp.asarray(self._object_corners(), jnp.float32)
        d = mujoco.MjData(m)
        d.qpos[self.arm_q] = scene.HOME_QPOS
        mujoco.mj_forward(m, d)
        self.home_pos = d.site_xpos[self.site].copy()
        self.home_rot = d.site_xmat[self.site].reshape(3, 3).copy()
        self.render_groups = (0, 1) if self.cfg.render_meshes else (1, 3)

    def _object_corners(self) -> np.ndarray:
        """Local 3-D box corners [K, 8, 3] of each object (union of its geoms)."""
        m = self.mj_model
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        out = []
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3)
        for b in self.obj_body:
            pts = []
            for g in np.flatnonzero(m.geom_bodyid == b):
                c, h = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
                local = c + signs * h  # geom frame
                rg = d.geom_xmat[g].reshape(3, 3)
                rb = d.xmat[b].reshape(3, 3)
                world = d.geom_xpos[g] + local @ rg.T
                pts.append((world - d.xpos[b]) @ rb)
            pts = np.concatenate(pts)
            lo, hi = pts.min(0), pts.max(0)
            out.append(0.5 * (lo + hi) + signs * 0.5 * (hi - lo))
        return np.stack(out)

    # ----- brax API -------------------------------------------------------------------
    @property
    def observation_size(self) -> Any:
        if self.cfg.obs_mode == "state":
            return self.state_obs_size
        n, k = self.cfg.image_size, len(self.catalogue)
        return {"rgb": (n, n, 3), "depth": (n, n, 1), "boxes": (k, 4), "poses": (k, k, 4),
                "hand_poses": (k, 4), "proprio": (PROPRIO_DIM,)}  # fmt: skip

    @property
    def state_obs_size(self) -> int:
        return self.state_layout.size

    @property
    def state_layout(self) -> StateLayout:
        """Where each part of the state-mode observation vector sits."""
        return state_layout(len(self.catalogue))

    @property
    def action_size(self) -> int:
        return 7

    @property
    def backend(self) -> str:
        return "mjx"

    # ----- variants: conditions that share one compiled program -------------------------
    def make_variant(self, bank: bank_lib.Bank | None = None, **noise: float) -> Variant:
        """A ``Variant`` of ``bank`` (default: the env's) with noise fields overridden."""
        bad = sorted(set(noise) - set(NOISE_FIELDS))
        if bad:
            raise ValueError(f"unknown noise field(s) {bad}; known: {list(NOISE_FIELDS)}")
        vals = {f: float(noise.get(f, getattr(self.cfg, f))) for f in NOISE_FIELDS}
        if not 0.0 <= vals["box_dropout"] <= 1.0 or min(vals.values()) < 0.0:
            raise ValueError(f"noise must be >= 0 (box_dropout <= 1), got {vals}")
        arrays = bank_arrays(self.bank if bank is None else bank)
        return Variant(arrays, *(jnp.float32(vals[f]) for f in NOISE_FIELDS))

    def condition(self, **overrides: Any) -> tuple[bank_lib.Bank, Variant]:
        """(bank, Variant) of this env's split under EnvConfig ``overrides``.

        Bank fields (``BANK_FIELDS``: distractors, paraphrase, ...) sample a new bank of
        the same size with the env's seed and role; noise fields (``NOISE_FIELDS``) become arrays.
        Either way a rollout compiled for this env runs the condition without
        recompiling. Other fields change the compiled program: build another env.
        """
        import dataclasses

        bad = sorted(set(overrides) - set(BANK_FIELDS) - set(NOISE_FIELDS))
        if bad:
            raise ValueError(
                f"{bad} cannot vary within one compiled env; "
                f"a condition sets {list(BANK_FIELDS + NOISE_FIELDS)} (build another env)"
            )
        bank_over = {f: v for f, v in overrides.items() if f in BANK_FIELDS}
        bank = self.bank
        if any(getattr(self.cfg, f) != v for f, v in bank_over.items()):
            cfg = dataclasses.replace(self.cfg, **bank_over)
            bank = bank_lib.sample_bank(
                cfg, self.split, len(self.bank), self.seed, self.tokenize, role=self.role
            )
        noise = {f: v for f, v in overrides.items() if f in NOISE_FIELDS}
        return bank, self.make_variant(bank, **noise)

    def reset(self, rng: jax.Array) -> State:
        return self.reset_in(self.variant, rng)

    def reset_in(self, variant: Variant, rng: jax.Array) -> State:
        """``reset`` drawing from ``variant``'s bank, observing with its noise."""
        k_idx, k_obs = jax.random.split(rng)
        n = jax.tree.leaves(variant.bank)[0].shape[0]
        idx = jax.random.randint(k_idx, (), 0, n)
        on, pos, yaw, rgb, task, plan, tok, tmask = jax.tree.map(lambda x: x[idx], variant.bank)
        quat = jnp.stack([jnp.cos(yaw / 2), 0 * yaw, 0 * yaw, jnp.sin(yaw / 2)], -1)
        obj_q = jnp.where(on[:, None], jnp.concatenate([pos, quat], -1), self.park)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qpos = qpos.at[self.arm_q].set(scene.HOME_QPOS).at[self.finger_q].set(0.04)
        qpos = qpos.at[self.obj_q.reshape(-1)].set(obj_q.reshape(-1))
        ctrl = jnp.concatenate([jnp.asarray(scene.HOME_QPOS), jnp.full(2, 0.04)])
        d = mjx.make_data(self.mx).replace(qpos=qpos, ctrl=ctrl.astype(jnp.float32))
        d = mjx.forward(self.mx, d)
        ep = Episode(
            index=idx, task=task, plan=plan, on_table=on, rgb=rgb, tokens=tok, token_mask=tmask,
            target_pos=jnp.asarray(self.home_pos, jnp.float32),
            target_rot=jnp.asarray(self.home_rot, jnp.float32),
            current=jnp.zeros((), jnp.int32), errors=jnp.full(tasks.MAX_CHAIN, jnp.nan, jnp.float32),
            steps=jnp.zeros((), jnp.int32), key=k_obs, noise=variant.noise(),
        )  # fmt: skip
        obs, ep = self._observe(d, ep)
        zero = jnp.zeros(())
        metrics = self._metrics(d, ep)
        return State(d, obs, zero, zero, metrics, {"ep": ep})

    def step(self, state: State, action: jax.Array) -> State:
        ep: Episode = state.info["ep"]
        d = state.pipeline_state
        a = jnp.clip(action, -1.0, 1.0)
        ee = d.site_xpos[self.site]
        base_pos, base_rot = self.command_base(d, ep)
        tpos, trot = command(a, base_pos, base_rot, ee, self.cfg.upright, self.dpos_step)
        q_cmd = self._ik(d, tpos, trot)
        finger = 0.04 * (a[6] + 1.0) / 2.0
        ctrl = jnp.concatenate([q_cmd, jnp.stack([finger, finger])]).astype(d.ctrl.dtype)
        d = self._physics(d.replace(ctrl=ctrl), ep.on_table)
        prev_err = self._live_error(state.pipeline_state, ep)
        pos, vel = self._objects(d)
        current, err = tasks.advance(ep.task, ep.current, pos, vel, self.geom)
        completed = current > ep.current
        errors = jnp.where(completed & (jnp.arange(tasks.MAX_CHAIN) == ep.current), err, ep.errors)
        ep = ep._replace(
            target_pos=tpos, target_rot=trot, current=current, errors=errors, steps=ep.steps + 1
        )
        obs, ep = self._observe(d, ep)
        done_all = current >= ep.task.n
        limit = (
            self.cfg.long_horizon_steps if self.split == "long_horizon" else self.cfg.episode_steps
        )
        done = done_all | (ep.steps >= limit)
        shaped = jnp.where(completed, 0.0, prev_err - self._live_error(d, ep))
        reward = completed.astype(jnp.float32) + 5.0 * shaped
        return state.replace(
            pipeline_state=d, obs=obs, reward=reward, done=done.astype(jnp.float32),
            metrics=dict(state.metrics, **self._metrics(d, ep)), info=dict(state.info, ep=ep),
        )  # fmt: skip

    # ----- pieces ---------------------------------------------------------------------
    def command_base(self, d: mjx.Data, ep: Episode) -> tuple[jax.Array, jax.Array]:
        """The pose [3], [3, 3] an action's translation and turn are applied to.

        ``control="hand"``: the measured hand, its rotation reduced to the upright one of
        the same yaw under ``upright`` (so no tilt can accumulate); ``"integrator"``: the
        previous commanded pose (``Episode.target_pos`` / ``target_rot``)."""
        if self.cfg.control == "integrator":
            return ep.target_pos, ep.target_rot
        r = d.site_xmat[self.site].reshape(3, 3)
        if self.cfg.upright:
            home = jnp.asarray(self.home_rot, r.dtype)
            yaw = yaw_from_home(r, home)
            c, s_ = jnp.cos(yaw), jnp.sin(yaw)
            rz = jnp.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]], r.dtype)
            r = rz @ home
        return d.site_xpos[self.site], r

    def _ik(self, d: mjx.Data, tpos: jax.Array, trot: jax.Array) -> jax.Array:
        """Damped least squares: joint targets [7] that move the grip site to the target."""
        q = d.qpos[self.arm_q]
        for _ in range(self.cfg.ik_iters):
            jacp, jacr = mjx.jac(
                self.mx, d, d.site_xpos[self.site], self.mj_model.site_bodyid[self.site]
            )
            j = jnp.concatenate([jacp.T, jacr.T])[:, self.arm_v]  # [6, 7]
            r = d.site_xmat[self.site].reshape(3, 3)
            e = jnp.concatenate([tpos - d.site_xpos[self.site], rot_error(trot, r)])
            lam = self.cfg.ik_damping
            jjt = j @ j.T + lam**2 * jnp.eye(6)
            dq = j.T @ jnp.linalg.solve(jjt, e)
            pinv = j.T @ jnp.linalg.solve(jjt, jnp.eye(6))
            null = (jnp.eye(7) - pinv @ j) @ (0.3 * (jnp.asarray(scene.HOME_QPOS) - q))
            q = jnp.clip(q + dq + null, self.q_lo, self.q_hi)
            if self.cfg.ik_iters > 1:
                d = mjx.com_pos(
                    self.mx, mjx.kinematics(self.mx, d.replace(qpos=d.qpos.at[self.arm_q].set(q)))
                )
        return q

    def _physics(self, d: mjx.Data, on_table: jax.Array) -> mjx.Data:
        """``substeps`` physics steps; parked objects are held still out of view."""
        park = jnp.asarray(self.park, d.qpos.dtype)
        qi, vi = self.obj_q.reshape(-1), self.obj_v.reshape(-1)
        hold_q = jnp.repeat(~on_table, 7)
        hold_v = jnp.repeat(~on_table, 6)

        def substep(d: mjx.Data, _: None) -> tuple[mjx.Data, None]:
            d = mjx.step(self.mx, d)
            qpos = d.qpos.at[qi].set(jnp.where(hold_q, park.reshape(-1), d.qpos[qi]))
            qvel = d.qvel.at[vi].set(jnp.where(hold_v, 0.0, d.qvel[vi]))
            return d.replace(qpos=qpos, qvel=qvel), None

        d, _ = jax.lax.scan(substep, d, None, length=self.cfg.substeps)
        return d

    def _objects(self, d: mjx.Data) -> tuple[jax.Array, jax.Array]:
        """Object centres [K, 3] and linear speeds [K]."""
        pos = d.xpos[self.obj_body]
        vel = jnp.linalg.norm(d.qvel[self.obj_v[:, :3]], axis=-1)
        return pos, vel

    def _live_error(self, d: mjx.Data, ep: Episode) -> jax.Array:
        pos, _ = self._objects(d)
        cur = jnp.minimum(ep.current, ep.task.n - 1)
        return tasks.target_and_error(ep.task, cur, pos, self.geom)[1]

    def _metrics(self, d: mjx.Data, ep: Episode) -> dict[str, jax.Array]:
        live = self._live_error(d, ep)
        idx = jnp.arange(tasks.MAX_CHAIN)
        use_live = (idx == ep.current) & (ep.current < ep.task.n)
        errs = jnp.where(use_live, live, ep.errors)
        valid = idx < ep.task.n
        err = jnp.nansum(jnp.where(valid, errs, 0.0)) / jnp.maximum(
            jnp.sum(valid & ~jnp.isnan(errs)), 1
        )
        return {
            "success": (ep.current >= ep.task.n).astype(jnp.float32),
            "subtasks": ep.current.astype(jnp.float32),
            "n_subtasks": ep.task.n.astype(jnp.float32),
            "spatial_error_cm": 100.0 * err,
            "steps": ep.steps.astype(jnp.float32),
        }

    def hand_relative(
        self, d: mjx.Data, pos: jax.Array, yaw: jax.Array, mask: jax.Array
    ) -> jax.Array:
        """[K, 4]: each object's pose relative to the hand, the pairwise pose of
        ``render.pairwise_poses`` with the hand as the first body: (dx, dy, dz) from the
        grip site to the object's centre (world axes, metres) and the object's yaw minus
        the hand's, wrapped to (-pi, pi]; zero where the object is absent (``mask``)."""
        ee = d.site_xpos[self.site]
        r = d.site_xmat[self.site].reshape(3, 3)
        hand_yaw = yaw_from_home(r, jnp.asarray(self.home_rot, r.dtype))
        dth = yaw - hand_yaw
        dth = jnp.arctan2(jnp.sin(dth), jnp.cos(dth))
        return jnp.concatenate([pos - ee, dth[:, None]], -1) * mask[:, None]

    def proprio(self, d: mjx.Data, ep: Episode) -> jax.Array:
        """[PROPRIO_DIM]: hand position, two rotation columns, finger opening, and the
        controller's commanded pose relative to the hand (position / TARGET_LEASH, yaw /
        MAX_DROT). Under ``control="hand"`` the commanded pose is the one the last step
        set, so its offset is what the hand has not yet followed."""
        ee = d.site_xpos[self.site]
        r = d.site_xmat[self.site].reshape(3, 3)
        width = d.qpos[self.finger_q].sum()
        off = (ep.target_pos - ee) / TARGET_LEASH
        home = jnp.asarray(self.home_rot, r.dtype)
        dyaw = yaw_from_home(ep.target_rot, home) - yaw_from_home(r, home)
        dyaw = ((dyaw + jnp.pi) % (2 * jnp.pi) - jnp.pi) / MAX_DROT
        return jnp.concatenate([ee, r[:, 0], r[:, 1], width[None], off, dyaw[None]])

    def _observe(self, d: mjx.Data, ep: Episode) -> tuple[Any, Episode]:
        key, k_depth, k_box, k_drop = jax.random.split(ep.key, 4)
        ep = ep._replace(key=key)
        pos, _ = self._objects(d)
        if self.cfg.obs_mode == "state":
            return self._state_vector(d, ep, pos), ep
        rgb, depth = render.rgbd(
            self.mx, d, self.camera, self.render_groups, self.geom_rgb, self.geom_slot, ep.rgb
        )
        depth_noise, box_noise, box_dropout = ep.noise[0], ep.noise[1], ep.noise[2]
        depth = depth * (1.0 + depth_noise * jax.random.normal(k_depth, depth.shape))
        rot = d.xmat[self.obj_body]
        corners = pos[:, None, :] + jnp.einsum("kij,kcj->kci", rot, self.corners)
        box, mask = render.boxes(self.camera, corners, ep.on_table)
        box = box + box_noise * jax.random.normal(k_box, box.shape) * mask[:, None]
        keep = jax.random.uniform(k_drop, mask.shape) >= box_dropout
        mask = mask * keep
        box = jnp.clip(box, 0.0, 1.0) * mask[:, None]
        yaw = _yaw_of(d.xquat[self.obj_body])
        poses = render.pairwise_poses(pos, yaw, mask)
        hand = self.hand_relative(d, pos, yaw, mask)
        obs = Obs(rgb, depth, box, mask, poses, hand, self.proprio(d, ep), ep.tokens, ep.token_mask)
        return obs, ep

    def _state_vector(self, d: mjx.Data, ep: Episode, pos: jax.Array) -> jax.Array:
        """proprio, object poses (pos, sin/cos yaw, on-table), the current task's encoding,
        in the order of ``state_layout``."""
        k = len(self.catalogue)
        yaw = _yaw_of(d.xquat[self.obj_body])
        objs = jnp.concatenate(
            [pos, jnp.sin(yaw)[:, None], jnp.cos(yaw)[:, None], ep.on_table[:, None]], -1
        )
        cur = jnp.minimum(ep.current, ep.task.n - 1)
        t = ep.task
        fam = jax.nn.one_hot(t.family[cur], 5)
        enc = jnp.concatenate([
            fam, jax.nn.one_hot(t.a[cur], k), jax.nn.one_hot(t.b[cur], k), t.offset[cur],
            t.row_sign[cur][None], jax.nn.one_hot(ep.current, tasks.MAX_CHAIN),
        ])  # fmt: skip
        return jnp.concatenate([self.proprio(d, ep), objs.reshape(-1), enc]).astype(jnp.float32)


@functools.lru_cache(maxsize=16)
def _cached(cfg: EnvConfig, split: str, seed: int, role: str) -> TabletopEnv:
    return TabletopEnv(cfg, split, seed=seed, role=role)


def make(
    split: str = "seen",
    preset: str | None = "tiny",
    cfg: EnvConfig | None = None,
    seed: int = 0,
    role: str = "train",
    **overrides: Any,
) -> TabletopEnv:
    """Build the environment of a split (seen | unseen | long_horizon) on the task bank
    of (``seed``, ``role``): train | dagger | eval (``bank_lib.ROLES``), disjoint draws.

    ``cfg`` (or the preset's env config) with ``overrides`` applied, e.g.
    ``make("seen", distractors="high", depth_noise=0.1)``. Envs are cached by
    (config, split, seed, role).
    """  # fmt: skip
    import dataclasses

    from svm_jax.config import get_preset

    if split not in scene.CATALOGUES:
        raise ValueError(f"unknown split {split!r}; known: {sorted(scene.CATALOGUES)}")
    base = cfg or get_preset(preset or "tiny").env
    fields = {f.name for f in dataclasses.fields(EnvConfig)}
    bad = sorted(set(overrides) - fields)
    if bad:
        raise ValueError(f"unknown EnvConfig field(s) {bad}")
    if role not in bank_lib.ROLES:
        raise ValueError(f"unknown bank role {role!r}; known: {list(bank_lib.ROLES)}")
    return _cached(dataclasses.replace(base, **overrides), split, seed, role)
