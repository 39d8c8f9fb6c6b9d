"""RGB-D by ray casting (``mjx.ray``), object boxes and pairwise poses: pure JAX.

The camera is fixed in the world, so its rays are computed once on the host.
Depth is planar (distance along the optical axis, as OpenGL's depth buffer);
colour is the hit geom's colour (objects take their episode colour) with
Lambertian shading from normals estimated on the hit-point image.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

FAR = 3.0
"""Depth reported where a ray hits nothing, metres."""
BACKGROUND = (0.62, 0.72, 0.85)
LIGHT_DIR = (0.3, 0.2, 1.0)


class Camera(NamedTuple):
    """A pinhole camera. pos [3]; rot [3, 3] (columns: right, up, backward, MuJoCo's
    convention); dirs [H*W, 3] unit world-frame ray directions; focal in pixels."""

    pos: np.ndarray
    rot: np.ndarray
    dirs: np.ndarray
    focal: float
    size: int


def make_camera(m: mujoco.MjModel, name: str, size: int) -> Camera:
    """The rays of a world-fixed MuJoCo camera at size x size pixels."""
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cid < 0:
        raise ValueError(f"no camera named {name!r} in the model")
    pos, rot = d.cam_xpos[cid].copy(), d.cam_xmat[cid].reshape(3, 3).copy()
    focal = 0.5 * size / np.tan(0.5 * np.deg2rad(m.cam_fovy[cid]))
    c = np.arange(size) + 0.5 - 0.5 * size
    x, y = np.meshgrid(c / focal, -c / focal)  # rows go down the image
    local = np.stack([x, y, -np.ones_like(x)], -1).reshape(-1, 3)
    dirs = local @ rot.T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return Camera(pos, rot, dirs.astype(np.float32), float(focal), size)


def cast(
    mx: mjx.Model, d: mjx.Data, cam: Camera, groups: tuple[int, ...]
) -> tuple[jax.Array, jax.Array]:
    """Ray distances [H*W] (-1 = no hit) and hit geom ids [H*W]."""
    flags = tuple(int(g in groups) for g in range(6))
    pnt = jnp.asarray(cam.pos, jnp.float32)

    def one(v: jax.Array) -> tuple[jax.Array, jax.Array]:
        return mjx.ray(mx, d, pnt, v, geomgroup=flags)

    return jax.vmap(one)(jnp.asarray(cam.dirs))


def rgbd(
    mx: mjx.Model,
    d: mjx.Data,
    cam: Camera,
    groups: tuple[int, ...],
    geom_rgb: jax.Array,
    geom_slot: jax.Array,
    obj_rgb: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Render one view.

    geom_rgb [G, 3] static colours; geom_slot [G] object slot of a geom (-1: not
    an object); obj_rgb [K, 3] this episode's object colours.
    Returns rgb [H, W, 3] in [0, 1] and planar depth [H, W, 1] in metres.
    """
    dist, gid = cast(mx, d, cam, groups)
    hit = dist >= 0
    dirs = jnp.asarray(cam.dirs)
    fwd = -jnp.asarray(cam.rot[:, 2], jnp.float32)
    depth = jnp.where(hit, dist * (dirs @ fwd), FAR)
    pts = jnp.asarray(cam.pos) + jnp.where(hit, dist, FAR)[:, None] * dirs
    n = cam.size
    pts = pts.reshape(n, n, 3)
    du = jnp.diff(pts, axis=1, append=pts[:, -1:] * 2 - pts[:, -2:-1])
    dv = jnp.diff(pts, axis=0, append=pts[-1:] * 2 - pts[-2:-1])
    normal = jnp.cross(dv, du)
    normal = normal / (jnp.linalg.norm(normal, axis=-1, keepdims=True) + 1e-9)
    normal = jnp.where((normal @ -fwd)[..., None] < 0, -normal, normal)  # face the camera
    light = jnp.asarray(LIGHT_DIR) / np.linalg.norm(LIGHT_DIR)
    shade = 0.45 + 0.55 * jnp.clip(normal @ light, 0.0, 1.0)
    g = jnp.clip(gid, 0)
    slot = geom_slot[g]
    base = jnp.where((slot >= 0)[:, None], obj_rgb[jnp.clip(slot, 0)], geom_rgb[g])
    rgb = jnp.where(hit[:, None], base, jnp.asarray(BACKGROUND)).reshape(n, n, 3)
    rgb = jnp.where(hit.reshape(n, n, 1), rgb * shade[..., None], rgb)
    return jnp.clip(rgb, 0.0, 1.0), depth.reshape(n, n, 1)


def project(cam: Camera, pts: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Normalised image coordinates [..., 2] (u right, v down, in [0, 1] on screen)
    of world points [..., 3], and whether each lies in front of the camera."""
    c = (pts - jnp.asarray(cam.pos)) @ jnp.asarray(cam.rot)
    front = c[..., 2] < -1e-3
    zc = jnp.where(front, -c[..., 2], 1.0)
    u = 0.5 + cam.focal * c[..., 0] / zc / cam.size
    v = 0.5 - cam.focal * c[..., 1] / zc / cam.size
    return jnp.stack([u, v], -1), front


def boxes(cam: Camera, corners_world: jax.Array, present: jax.Array) -> tuple[jax.Array, jax.Array]:
    """2-D boxes [K, 4] (x_min, y_min, x_max, y_max), normalised, from 3-D box
    corners [K, 8, 3]; mask [K] = present, in front and on screen."""
    uv, front = project(cam, corners_world)
    lo, hi = uv.min(1), uv.max(1)
    box = jnp.clip(jnp.concatenate([lo, hi], -1), 0.0, 1.0)
    area = (box[:, 2] - box[:, 0]) * (box[:, 3] - box[:, 1])
    mask = present & front.all(1) & (area > 0)
    return jnp.where(mask[:, None], box, 0.0), mask.astype(jnp.float32)


def pairwise_poses(pos: jax.Array, yaw: jax.Array, mask: jax.Array) -> jax.Array:
    """P[i, j] = (dx, dy, dz, theta) of object j relative to i: [K, K, 4], zero where
    either object is absent. pos [K, 3]; yaw [K]; mask [K]."""
    dpos = pos[None, :, :] - pos[:, None, :]
    dth = yaw[None, :] - yaw[:, None]
    dth = jnp.arctan2(jnp.sin(dth), jnp.cos(dth))
    p = jnp.concatenate([dpos, dth[..., None]], -1)
    valid = (mask[:, None] * mask[None, :])[..., None]
    return p * valid
