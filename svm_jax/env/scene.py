"""Scene assembly: a Franka Panda of MJX-friendly primitives, a table and objects.

The Panda comes from gymnasium-robotics' Franka MJCF (real kinematics, joint
limits, masses, position actuators). Its collision meshes are replaced by
capsules fitted to the mesh vertices (principal axis, enclosing radius), as
Menagerie's ``mjx_panda.xml`` does, and each link keeps the inertia MuJoCo
computed from the original meshes. A user may point ``EnvConfig.panda_xml`` to
another Panda MJCF (e.g. a local Menagerie checkout's ``mjx_panda.xml``); it is
used as it is and must already be MJX-compatible.

Objects are free bodies built from boxes, capsules, spheres and small convex
meshes (MJX has no cylinder-box collision). Every object of a split's
catalogue has a body in the model; an episode puts some on the table and parks
the rest under it, out of the camera's view.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import math
import os
from pathlib import Path

import mujoco
import numpy as np

from svm_jax.config import COLLIDE, EnvConfig

TABLE_Z = 0.0
"""Height of the table top; the robot base stands on it at the origin."""
WORKSPACE_LO = np.array([0.35, -0.25])
WORKSPACE_HI = np.array([0.70, 0.25])
"""Where objects are placed on the table (x, y), metres. Not nearer the robot's base than
0.35 m: there the damped IK holds a grasp poorly (32 traced expert chains: 14 of 98
grasps were of objects at x < 0.34 m, and 10 of the chains' 23 drops happened there)."""
RENDER_GROUPS = (0, 1, 2)
"""Geom groups the camera sees (3: robot collision capsules also shown; 4: hidden plane)."""
CAMERA_POS = (1.15, 0.0, 0.62)
CAMERA_TARGET = (0.45, 0.0, 0.0)
VIEW_POS = (1.05, -0.85, 0.8)
"""The viewing camera ("view": episode GIFs, never an observation), front-left and above,
so the arm and the objects are seen from the side the policy's camera does not show."""
VIEW_TARGET = (0.45, 0.0, 0.05)
GRIP_SITE = "grip"
"""Site between the finger pads' centres: the point the controller moves."""
HOME_QPOS = np.array([0.0, -0.1193, 0.0, -2.3272, 0.0, 0.6555, 0.0])
"""Arm joints at reset: grip site at (0.49, 0, 0.27), pointing down (solved by least squares)."""


@dataclasses.dataclass(frozen=True)
class ObjectType:
    """Geometry of one catalogue object.

    half_height: centre height above the surface it rests on. radius: xy
    footprint radius, circumscribed (for placement clearance at any yaw). grip: width between the fingers
    when grasped (0 = not graspable). inner: half width of a container's inside.
    """

    shape: str
    size: str
    half_height: float
    radius: float
    grip: float
    mass: float
    inner: float = 0.0


def _cube(size: str, h: float) -> ObjectType:
    return ObjectType("cube", size, h, h * math.sqrt(2), 2 * h, 0.05 + 8 * h**3 * 400)


SEEN_CATALOGUE = (
    _cube("small", 0.020),
    _cube("medium", 0.025),
    _cube("large", 0.030),
    ObjectType("can", "medium", 0.040, 0.026, 0.052, 0.12),
    ObjectType("mug", "medium", 0.035, 0.042, 0.060, 0.15),
    ObjectType("plate", "large", 0.006, 0.075, 0.0, 0.20),
    ObjectType("bowl", "large", 0.025, 0.0877, 0.0, 0.40, inner=0.052),
    ObjectType("spoon", "small", 0.010, 0.075, 0.020, 0.04),
)
UNSEEN_CATALOGUE = (
    _cube("small", 0.0225),
    _cube("large", 0.0275),
    ObjectType("brick", "medium", 0.020, 0.050, 0.040, 0.10),
    ObjectType("bottle", "large", 0.060, 0.024, 0.048, 0.12),
    ObjectType("ball", "small", 0.024, 0.024, 0.048, 0.06),
    ObjectType("plate", "medium", 0.006, 0.065, 0.0, 0.18),
    ObjectType("bowl", "medium", 0.025, 0.0806, 0.0, 0.40, inner=0.047),
    ObjectType("mug", "medium", 0.035, 0.042, 0.060, 0.15),
)
CATALOGUES = {"seen": SEEN_CATALOGUE, "unseen": UNSEEN_CATALOGUE, "long_horizon": SEEN_CATALOGUE}


def catalogue(split: str) -> tuple[ObjectType, ...]:
    if split not in CATALOGUES:
        raise ValueError(f"unknown split {split!r}; known: {sorted(CATALOGUES)}")
    return CATALOGUES[split]


def _gym_franka_dir() -> Path:
    """gymnasium-robotics' ``kitchen_franka`` folder (or ``$SVM_JAX_FRANKA_DIR``)."""
    if os.environ.get("SVM_JAX_FRANKA_DIR"):
        d = Path(os.environ["SVM_JAX_FRANKA_DIR"])
        if not (d / "franka_assets/chain.xml").exists():
            raise FileNotFoundError(f"SVM_JAX_FRANKA_DIR={d} holds no franka_assets/chain.xml")
        return d
    found = importlib.util.find_spec("gymnasium_robotics")  # no import: it pulls in gymnasium
    if found is None or not found.submodule_search_locations:
        raise FileNotFoundError("gymnasium-robotics is not installed; set EnvConfig.panda_xml")
    d = Path(found.submodule_search_locations[0]) / "envs/assets/kitchen_franka"
    if not (d / "franka_assets/chain.xml").exists():
        raise FileNotFoundError(f"gymnasium-robotics Franka MJCF not found under {d}")
    return d


def _gym_franka_xml() -> str:
    d = _gym_franka_dir() / "franka_assets"
    return f"""<mujoco model="panda">
  <include file="{d}/assets.xml"/>
  <compiler meshdir="{d}/meshes"/>
  <include file="{d}/actuator.xml"/>
  <worldbody><include file="{d}/chain.xml"/></worldbody>
</mujoco>"""


def _fit_capsule(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Capsule (end a, end b, radius) enclosing most of the points [N, 3]."""
    c = pts.mean(0)
    _, _, vt = np.linalg.svd(pts - c, full_matrices=False)
    axis = vt[0]
    t = (pts - c) @ axis
    radial = np.linalg.norm((pts - c) - np.outer(t, axis), axis=1)
    r = float(np.percentile(radial, 95))
    lo, hi = np.percentile(t, 1) + r, np.percentile(t, 99) - r
    if hi - lo < 0.002:  # a near-sphere: keep a short segment (fromto needs two points)
        lo, hi = 0.5 * (lo + hi) - 0.001, 0.5 * (lo + hi) + 0.001
    return c + lo * axis, c + hi * axis, r


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, dtype=np.float64))
    return m.reshape(3, 3)


HAND_BODY = "panda0_link7"
"""The link that carries the hand: its capsules collide under ``collide="hand"``."""


def _panda_from_gym(render_meshes: bool, collide: str = "hand") -> mujoco.MjSpec:
    """gymnasium-robotics' Franka with capsule collision geoms and mesh inertias.

    ``collide="hand"`` keeps contacts only for the hand's capsules and the finger pads,
    as MuJoCo Playground's Panda tasks do: MJX lists every geom pair that passes the
    contype / conaffinity filter and runs its collider each substep, so the arm links'
    capsules were 237 of the seen model's 342 candidate pairs. ``"arm"``: every link.
    """
    if collide not in COLLIDE:
        raise ValueError(f"EnvConfig.collide={collide!r}; known: {list(COLLIDE)}")
    spec = mujoco.MjSpec.from_string(_gym_franka_xml())
    ref = spec.copy().compile()
    for body in spec.bodies[1:]:
        body.gravcomp = 1.0  # the Franka's own controller compensates gravity
        bid = mujoco.mj_name2id(ref, mujoco.mjtObj.mjOBJ_BODY, body.name)
        body.explicitinertial = True
        body.mass = float(ref.body_mass[bid])
        body.ipos = ref.body_ipos[bid].copy()
        body.iquat = ref.body_iquat[bid].copy()
        body.inertia = ref.body_inertia[bid].copy()
    for body in spec.bodies:
        if body.name.endswith("finger"):
            _replace_finger_capsules(spec, body)
    for geom in list(spec.geoms):
        if geom.type != mujoco.mjtGeom.mjGEOM_MESH:
            geom.margin = 0.0
            geom.gap = 0.0
            continue
        if geom.classname.name == "panda_col":
            gid = _compiled_geom_id(ref, geom)
            mid = ref.geom_dataid[gid]
            v = ref.mesh_vert[ref.mesh_vertadr[mid] : ref.mesh_vertadr[mid] + ref.mesh_vertnum[mid]]
            pts = v @ _quat_to_mat(ref.geom_quat[gid]).T + ref.geom_pos[gid]
            a, b, r = _fit_capsule(pts)
            body = geom.parent
            spec.delete(geom)
            con = int(collide == "arm" or body.name == HAND_BODY)
            body.add_geom(
                type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                fromto=np.concatenate([a, b]),
                size=[r, 0, 0],
                contype=con,
                conaffinity=con,
                group=3,
                mass=0,
                rgba=[0.5, 0.6, 0.7, 1],
            )
        elif not render_meshes:
            spec.delete(geom)
    hand = next(b for b in spec.bodies if b.name == HAND_BODY)
    hand.add_site(name=GRIP_SITE, pos=[0, 0, 0.1654 + 0.062], size=[0.005, 0, 0])
    # link1's parent link0 is welded to the world, which defeats MuJoCo's parent filter.
    spec.add_exclude(bodyname1="panda0_link0", bodyname2="panda0_link1")
    if not render_meshes:
        for mesh in list(spec.meshes):
            spec.delete(mesh)
    return spec


def _replace_finger_capsules(spec: mujoco.MjSpec, body: mujoco.MjsBody) -> None:
    """One box pad per finger instead of 12 small capsules: the same contact face.

    The capsules span x in [-0.016, 0.016], |y| in [0, 0.026], z in [0.028, 0.095]
    of the finger frame; the pad keeps the inner (gripping) face at |y| = 0 and
    cuts MJX's collision pairs by ~10x. It is 4 cm tall (z 0.042-0.082), like the
    Panda's fingertip pads: a 6 cm pad held a 2 cm spoon by its lowest edge only.
    """
    sign = 0.0
    for geom in list(body.geoms):
        if geom.type == mujoco.mjtGeom.mjGEOM_CAPSULE:
            sign = np.sign(geom.fromto[1])
            spec.delete(geom)
        elif geom.type == mujoco.mjtGeom.mjGEOM_BOX:
            # the knuckle box (the class default is condim 6): condim 3 like every other
            # geom, so MJX makes one contact group (4 pyramidal rows a contact, not 10)
            geom.condim = 3
    body.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.012, 0.008, 0.02], pos=[0, sign * 0.009, 0.062],
        contype=1, conaffinity=0, condim=3, friction=[1.5, 0.01, 0.001], group=3,
        mass=0, rgba=[0.5, 0.6, 0.7, 1],
    )  # fmt: skip


def _compiled_geom_id(ref: mujoco.MjModel, geom: mujoco.MjsGeom) -> int:
    """Id in the compiled reference model of an (unnamed) spec geom."""
    body_id = mujoco.mj_name2id(ref, mujoco.mjtObj.mjOBJ_BODY, geom.parent.name)
    mesh_id = mujoco.mj_name2id(ref, mujoco.mjtObj.mjOBJ_MESH, geom.meshname)
    for g in range(ref.ngeom):
        if ref.geom_bodyid[g] == body_id and ref.geom_dataid[g] == mesh_id:
            return g
    raise ValueError(f"mesh geom {geom.meshname!r} of body {geom.parent.name!r} not found")


def _prism_mesh(spec: mujoco.MjSpec, name: str, radius: float, half_h: float, n: int) -> str:
    ang = np.arange(n) * 2 * np.pi / n
    ring = np.stack([radius * np.cos(ang), radius * np.sin(ang)], 1)
    verts = np.concatenate(
        [np.c_[ring, np.full(n, -half_h)], np.c_[ring, np.full(n, half_h)]]
    ).ravel()
    spec.add_mesh(name=name, uservert=verts.tolist())
    return name


def _add_object(spec: mujoco.MjSpec, slot: int, obj: ObjectType, park: np.ndarray) -> None:
    body = spec.worldbody.add_body(name=f"obj{slot}", pos=park)
    body.add_freejoint(name=f"obj{slot}_free")
    g = dict(contype=2, conaffinity=3, condim=3, friction=[1.0, 0.01, 0.001], group=1)
    h, box, cap = obj.half_height, mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CAPSULE
    mesh = mujoco.mjtGeom.mjGEOM_MESH
    parts: list[dict] = []
    if obj.shape in ("cube",):
        parts.append(dict(type=box, size=[h, h, h]))
    elif obj.shape == "brick":
        parts.append(dict(type=box, size=[0.045, obj.grip / 2, h]))
    elif obj.shape == "plate":
        s = obj.radius / math.sqrt(2)
        parts.append(dict(type=box, size=[s, s, h]))
    elif obj.shape in ("can", "bottle", "mug"):
        name = _prism_mesh(spec, f"obj{slot}_prism", obj.grip / 2, h, 12)
        parts.append(dict(type=mesh, meshname=name))
        if obj.shape == "mug":
            parts.append(
                dict(type=box, size=[0.006, 0.004, 0.018], pos=[obj.grip / 2 + 0.006, 0, 0])
            )
    elif obj.shape == "bowl":
        t, wall_h, r = 0.005, h, obj.inner + 0.005
        parts.append(dict(type=box, size=[r + t, r + t, t], pos=[0, 0, -h + t]))
        for dx, dy, sx, sy in ((r, 0, t, r + t), (-r, 0, t, r + t), (0, r, r, t), (0, -r, r, t)):
            parts.append(dict(type=box, size=[sx, sy, wall_h], pos=[dx, dy, 0]))
    elif obj.shape == "spoon":
        parts.append(dict(type=cap, size=[h, 0.045, 0], quat=[0.7071068, 0, 0.7071068, 0]))
        parts.append(dict(type=box, size=[0.018, 0.014, h * 0.6], pos=[0.06, 0, -h * 0.4]))
    elif obj.shape == "ball":
        parts.append(dict(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[h, 0, 0]))
    else:
        raise ValueError(f"no geometry for shape {obj.shape!r}")
    # mass split over the parts; the spoon's head is light so that its centre of
    # mass stays near the handle's middle (the body origin), where it is grasped
    share = [0.9, 0.1] if obj.shape == "spoon" else [1.0 / len(parts)] * len(parts)
    for i, p in enumerate(parts):
        m = obj.mass * share[i]
        body.add_geom(name=f"obj{slot}_g{i}", mass=m, rgba=[0.5, 0.5, 0.5, 1], **g, **p)


def park_position(slot: int) -> np.ndarray:
    """Where an unused object is held still: behind the camera, in the air, apart."""
    return np.array([3.0 + 0.4 * slot, 0.0, 0.5])


def build_spec(cfg: EnvConfig, split: str) -> mujoco.MjSpec:
    """The MuJoCo spec of the world for one split."""
    if cfg.panda_xml:
        if not os.path.exists(cfg.panda_xml):
            raise FileNotFoundError(f"EnvConfig.panda_xml: no such file {cfg.panda_xml!r}")
        robot = mujoco.MjSpec.from_file(cfg.panda_xml)
    else:
        robot = _panda_from_gym(cfg.render_meshes, cfg.collide)
    spec = robot
    spec.option.timestep = cfg.physics_dt
    spec.option.iterations = cfg.solver_iterations
    spec.option.ls_iterations = cfg.ls_iterations
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    spec.add_material(name="default")  # mjx.ray needs at least one material
    # MJX keeps every candidate contact: cap them (the deepest are kept) so the
    # solver stays small; distant pairs are culled by bounding spheres first.
    spec.add_numeric(name="max_contact_points", data=[cfg.max_contact_points])
    spec.add_numeric(name="max_geom_pairs", data=[cfg.max_geom_pairs])
    wb = spec.worldbody
    # Collision: an infinite plane (cheap, no broad phase). Rendering: a finite table box.
    wb.add_geom(
        name="table_plane", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 1], pos=[0, 0, TABLE_Z],
        contype=1, conaffinity=3, friction=[1.0, 0.01, 0.001], group=4, rgba=[0, 0, 0, 0],
    )  # fmt: skip
    wb.add_geom(
        name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.6, 0.6, 0.02],
        pos=[0.35, 0, TABLE_Z - 0.02], contype=0, conaffinity=0, rgba=[0.55, 0.42, 0.3, 1],
        group=1,
    )  # fmt: skip
    for name, pos, target, fovy in (("scene", CAMERA_POS, CAMERA_TARGET, cfg.camera_fovy),
                                    ("view", VIEW_POS, VIEW_TARGET, 50.0)):  # fmt: skip
        fwd = np.subtract(target, pos)
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        wb.add_camera(name=name, pos=pos, fovy=fovy, xyaxes=np.concatenate([right, up]))
    for slot, obj in enumerate(catalogue(split)):
        _add_object(spec, slot, obj, park_position(slot))
    return spec


@functools.lru_cache(maxsize=8)
def build_model(cfg: EnvConfig, split: str) -> mujoco.MjModel:
    """The compiled MuJoCo model (cached per config and split)."""
    n = len(catalogue(split))
    if n != cfg.max_objects:
        raise ValueError(
            f"EnvConfig.max_objects={cfg.max_objects} but the {split!r} catalogue has {n} objects"
        )
    return build_spec(cfg, split).compile()
