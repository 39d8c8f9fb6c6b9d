"""The ray-cast RGB-D camera, object boxes and pairwise poses.

References: MuJoCo's C ``mj_ray`` for every pixel's ray (distance and geom id), the
camera frame and field of view of the compiled model for the rays themselves, and
NumPy on the C engine's body poses for boxes and poses.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from svm_jax.env import render, scene, tabletop

SIZE = 24
DEPTH_NOISE = 0.1
LAYOUT = {
    # slot: (x, y, yaw); slots 1 (medium cube) and 5 (plate) stay parked
    0: (0.35, 0.17, 0.3),  # small cube
    2: (0.65, 0.02, -0.5),  # large cube
    3: (0.55, 0.20, 0.0),  # can (convex mesh)
    4: (0.45, -0.05, 0.7),  # mug (mesh + box handle)
    6: (0.62, -0.17, 0.2),  # bowl (five boxes)
    7: (0.33, -0.15, 2.8),  # spoon (capsule + box)
}
# Measured (2-core CPU, mjx 3.17 float32 vs C mj_ray float64): distances agree to
# 5e-6 m on all 473 hit rays of 576; hit/miss and geom ids agree on every ray.
DIST_TOL = 1e-4


@pytest.fixture(scope="module")
def env():
    return tabletop.make(
        "seen", obs_mode="full", image_size=SIZE, depth_noise=DEPTH_NOISE, task_bank_size=16
    )


@pytest.fixture(scope="module")
def world(env):
    """C data of the hand-laid scene (arm at home, fingers open) after mj_forward."""
    m = env.mj_model
    cat = scene.catalogue("seen")
    d = mujoco.MjData(m)
    d.qpos[:7], d.qpos[7:9] = scene.HOME_QPOS, 0.04
    for k in range(len(cat)):
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"obj{k}_free")
        a = m.jnt_qposadr[j]
        if k in LAYOUT:
            x, y, yaw = LAYOUT[k]
            d.qpos[a : a + 7] = [x, y, cat[k].half_height, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        else:
            d.qpos[a : a + 7] = np.r_[scene.park_position(k), 1, 0, 0, 0]
    mujoco.mj_forward(m, d)
    return m, d


def _pixel_rays(
    m: mujoco.MjModel, d: mujoco.MjData, name: str = "scene"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera position, unit ray directions [H*W, 3] (row-major, rows going down) and the
    optical axis, from the camera's frame and fovy in the C data (pinhole, square pixels)."""
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
    rot = d.cam_xmat[cid].reshape(3, 3)  # columns: right, up, backward
    half = np.tan(np.deg2rad(m.cam_fovy[cid]) / 2)
    rays = []
    for r in range(SIZE):
        for c in range(SIZE):
            x = (2 * (c + 0.5) / SIZE - 1) * half
            y = (1 - 2 * (r + 0.5) / SIZE) * half
            v = rot @ np.array([x, y, -1.0])
            rays.append(v / np.linalg.norm(v))
    return d.cam_xpos[cid].copy(), np.array(rays), -rot[:, 2]


@pytest.fixture(scope="module")
def c_rays(env, world):
    """C mj_ray along every pixel's ray: distance [H*W] (-1 = miss), geom id [H*W]."""
    m, d = world
    pos, dirs, fwd = _pixel_rays(m, d)
    flags = np.array([g in env.render_groups for g in range(6)], np.uint8)
    dist, gid, out = np.zeros(len(dirs)), np.zeros(len(dirs), int), np.zeros(1, np.int32)
    for i, v in enumerate(dirs):
        dist[i] = mujoco.mj_ray(m, d, pos, v, flags, 1, -1, out)
        gid[i] = out[0]
    return dist, gid, dirs, fwd


@pytest.fixture(scope="module")
def mjx_render(env, world):
    """(distances, geom ids, rgb, planar depth) from render.cast / render.rgbd (one jit)."""
    m, d = world
    cam = render.make_camera(m, "scene", SIZE)
    rgb_obj = jnp.asarray(np.random.default_rng(0).uniform(size=(len(env.catalogue), 3)))

    @jax.jit
    def f(mx, dx):
        dist, gid = render.cast(mx, dx, cam, env.render_groups)
        rgb, depth = render.rgbd(
            mx, dx, cam, env.render_groups, env.geom_rgb, env.geom_slot, rgb_obj
        )
        return dist, gid, rgb, depth

    return [np.asarray(x) for x in f(env.mx, mjx.put_data(m, d))]


@pytest.fixture(scope="module")
def obs(env, world, reset_state):
    """The env's observation of the hand-laid scene (its depth carries 10 % noise)."""
    m, d = world
    on = np.array([k in LAYOUT for k in range(len(env.catalogue))])
    ep = reset_state.info["ep"]._replace(
        on_table=jnp.asarray(on), key=jax.random.key(7), noise=env.variant.noise()
    )
    out, _ = jax.jit(env._observe)(mjx.put_data(m, d), ep)
    return jax.tree.map(np.asarray, out), on


def _slot_of_geom(m: mujoco.MjModel, gid: np.ndarray) -> np.ndarray:
    """Object slot [H*W] of each hit geom (-1: not an object or a miss), by body name."""
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(m.nbody)]
    body_slot = np.array([int(n[3:]) if n.startswith("obj") else -1 for n in names])
    return np.where(gid >= 0, body_slot[m.geom_bodyid[np.maximum(gid, 0)]], -1)


def test_camera_rays_match_camera_frame_and_fovy(env, world):
    m, d = world
    pos, dirs, _ = _pixel_rays(m, d)
    cam = render.make_camera(m, "scene", SIZE)
    np.testing.assert_allclose(cam.pos, pos, atol=1e-9)
    np.testing.assert_allclose(cam.dirs, dirs, atol=1e-6)
    # The camera looks at the table: its optical axis points down toward CAMERA_TARGET.
    axis = np.subtract(scene.CAMERA_TARGET, scene.CAMERA_POS)
    np.testing.assert_allclose(-cam.rot[:, 2], axis / np.linalg.norm(axis), atol=1e-6)


def test_ray_distances_and_geom_ids_match_mj_ray(world, c_rays, mjx_render):
    m, _ = world
    dist_c, gid_c, _, _ = c_rays
    dist, gid, _, _ = mjx_render
    hit = dist_c >= 0
    np.testing.assert_array_equal(dist >= 0, hit)
    np.testing.assert_array_equal(gid, gid_c)
    np.testing.assert_allclose(dist[hit], dist_c[hit], atol=DIST_TOL, rtol=0)
    # The image is not trivial: table, arm, and boxes, meshes and capsules of objects.
    assert 0.5 < hit.mean() < 0.95
    types = {int(m.geom_type[g]) for g in gid_c[hit]}
    assert {mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_MESH} <= types
    assert mujoco.mjtGeom.mjGEOM_CAPSULE in types
    assert len(set(_slot_of_geom(m, gid_c).tolist()) - {-1}) >= 5


def test_planar_depth_is_distance_times_cosine(c_rays, mjx_render):
    dist_c, _, dirs, fwd = c_rays
    _, _, rgb, depth = mjx_render
    hit = dist_c >= 0
    want = np.where(hit, dist_c * (dirs @ fwd), render.FAR).reshape(SIZE, SIZE, 1)
    np.testing.assert_allclose(depth, want, atol=DIST_TOL, rtol=0)
    assert rgb.shape == (SIZE, SIZE, 3) and rgb.min() >= 0 and rgb.max() <= 1
    np.testing.assert_allclose(rgb.reshape(-1, 3)[~hit], np.broadcast_to(render.BACKGROUND, (
        (~hit).sum(), 3)), atol=1e-6)  # fmt: skip


def test_object_boxes_contain_their_pixels(world, c_rays, obs):
    """Every pixel whose centre ray hits an object's geom lies in that object's box; the
    box is not much larger than the object's pixel centres (measured slack <= 0.055,
    1.3 pixels at 24 x 24: half a pixel of sampling plus the 3-D box around the shape)."""
    m, _ = world
    o, on = obs
    slot = _slot_of_geom(m, c_rays[1]).reshape(SIZE, SIZE)
    centre = (np.arange(SIZE) + 0.5) / SIZE
    for k in np.flatnonzero(on):
        rows, cols = np.nonzero(slot == k)
        assert len(rows) > 0, f"object {k} is not seen"
        u, v = centre[cols], centre[rows]
        x0, y0, x1, y1 = o.boxes[k]
        eps = 1e-5
        assert np.all((x0 - eps <= u) & (u <= x1 + eps)), (k, o.boxes[k], u)
        assert np.all((y0 - eps <= v) & (v <= y1 + eps)), (k, o.boxes[k], v)
        slack = max(u.min() - x0, x1 - u.max(), v.min() - y0, y1 - v.max())
        assert slack < 0.1, (k, o.boxes[k], slack)


def test_box_mask_is_zero_for_parked_objects(obs):
    o, on = obs
    np.testing.assert_array_equal(o.box_mask, on.astype(np.float32))
    assert np.all(o.boxes[~on] == 0)
    assert np.all(o.boxes[on, 2] > o.boxes[on, 0]) and np.all(o.boxes[on, 3] > o.boxes[on, 1])


def test_pairwise_poses_are_antisymmetric_and_zero_for_masked_pairs(world, obs, env):
    m, d = world
    o, on = obs
    p = o.poses
    np.testing.assert_allclose(p[..., :3], -np.swapaxes(p[..., :3], 0, 1), atol=1e-6)
    wrap = lambda t: np.arctan2(np.sin(t), np.cos(t))
    np.testing.assert_allclose(np.sin(p[..., 3] + np.swapaxes(p[..., 3], 0, 1)), 0, atol=1e-5)
    pair = on[:, None] & on[None, :]
    assert np.all(p[~pair] == 0)
    # Against the C engine's body positions and the yaws the scene was laid out with.
    pos = d.xpos[env.obj_body]
    yaw = np.array([LAYOUT.get(k, (0, 0, 0.0))[2] for k in range(len(on))])
    for i in np.flatnonzero(on):
        for j in np.flatnonzero(on):
            np.testing.assert_allclose(p[i, j, :3], pos[j] - pos[i], atol=1e-5)
            assert abs(wrap(p[i, j, 3] - wrap(yaw[j] - yaw[i]))) < 1e-4, (i, j)


def test_hand_poses_are_objects_relative_to_the_grip_site(world, obs, env):
    """Against the C engine's grip site and body positions; the arm is at home, where the
    hand's yaw is the reference 0, so the relative yaw is the object's laid-out yaw."""
    m, d = world
    o, on = obs
    assert o.hand_poses.shape == (len(on), 4) and np.all(o.hand_poses[~on] == 0)
    pos, ee = d.xpos[env.obj_body], d.site_xpos[env.site]
    wrap = lambda t: np.arctan2(np.sin(t), np.cos(t))
    for k in np.flatnonzero(on):
        np.testing.assert_allclose(o.hand_poses[k, :3], pos[k] - ee, atol=1e-5)
        assert abs(wrap(o.hand_poses[k, 3] - LAYOUT[k][2])) < 1e-3, k


def test_depth_noise_has_stated_std(c_rays, obs):
    """depth = clean * (1 + 0.1 * N(0, 1)): on 576 pixels the relative deviation has
    std 0.1 +- 0.015 (about 5 standard errors) and mean 0 +- 0.02."""
    dist_c, _, dirs, fwd = c_rays
    o, _ = obs
    clean = np.where(dist_c >= 0, dist_c * (dirs @ fwd), render.FAR)
    rel = o.depth.reshape(-1) / clean - 1.0
    assert rel.std() == pytest.approx(DEPTH_NOISE, abs=0.015)
    assert abs(rel.mean()) < 0.02
    assert np.mean(np.abs(rel) > 2 * DEPTH_NOISE) == pytest.approx(0.0455, abs=0.03)


def test_view_renders_recorded_qpos_as_the_c_engine_sees_it(env, world):
    """TabletopEnv.view (episode GIFs): the world rebuilt from joint positions alone, seen
    from the viewing camera. Against C ``mj_ray`` along that camera's rays in the C data of
    the same qpos: every missed pixel is the background, every object pixel its episode
    colour under the renderer's shading (0.45-1)."""
    m, d = world
    rgb_obj = np.random.default_rng(1).uniform(0.2, 1.0, size=(len(env.catalogue), 3))
    view = jax.jit(lambda q: env.view(q, jnp.asarray(rgb_obj, jnp.float32), SIZE))
    img = np.asarray(view(jnp.asarray(d.qpos, jnp.float32))).reshape(-1, 3)
    pos, dirs, _ = _pixel_rays(m, d, "view")
    flags = np.array([g in env.render_groups for g in range(6)], np.uint8)
    dist, gid, out = np.zeros(len(dirs)), np.zeros(len(dirs), int), np.zeros(1, np.int32)
    for i, v in enumerate(dirs):
        dist[i] = mujoco.mj_ray(m, d, pos, v, flags, 1, -1, out)
        gid[i] = out[0]
    miss, slot = dist < 0, _slot_of_geom(m, gid)
    assert miss.any() and (slot >= 0).sum() > 10  # table, arm and objects are in view
    np.testing.assert_allclose(img[miss], np.broadcast_to(render.BACKGROUND, img[miss].shape),
                               atol=1e-6)  # fmt: skip
    ratio = img[slot >= 0] / rgb_obj[slot[slot >= 0]]
    assert ratio.min() >= 0.45 - 1e-4 and ratio.max() <= 1.0 + 1e-4


def test_episodes_gif_puts_policy_beside_expert_with_captions(env, world, tmp_path):
    """evaluate.write_episodes_gif: one row per episode (instruction above, the policy's
    and the expert's panels side by side, each labelled), one frame per ``every`` steps,
    a done episode held at its last valid step."""
    from PIL import Image

    from svm_jax import evaluate

    m, d = world
    q = np.tile(d.qpos.astype(np.float32), (1, 8, 1))
    q[:, 4:, 0] += 0.6  # the arm turns about its first joint: the second frame differs
    res = lambda ok, n: {"qpos": q, "valid": (np.arange(8) < n)[None].astype(np.float32),
                         "success": np.array([ok]), "spatial_error_cm": np.array([2.5]),
                         "colours": env.bank.rgb[[3]], "instruction": np.array(["push it"])}  # fmt: skip
    path = evaluate.write_episodes_gif(tmp_path / "e.gif", env, res(0.0, 8), res(1.0, 8),
                                       size=SIZE, every=4)  # fmt: skip
    with Image.open(path) as gif:
        assert gif.size == (2 * SIZE, 40 + SIZE + 14) and gif.n_frames == 2
    # both episodes done after 3 steps: every frame holds step 2, before the arm turned
    path = evaluate.write_episodes_gif(tmp_path / "d.gif", env, res(0.0, 3), res(1.0, 3),
                                       size=SIZE, every=4)  # fmt: skip
    with Image.open(path) as gif:
        assert gif.n_frames == 1
    lines = evaluate.caption("put the red cube ten centimetres to the left of the plate", 60, 2)
    assert len(lines) == 2 and lines[-1].endswith("...")
