"""Task predicates on hand-built states, and the host-side task bank.

The predicates are checked on object positions laid out by hand with targets worked
out on paper from the rules in ``svm_jax.env.tasks``'s docstring; the bank is checked
against the language parser, the spec validator and the objects' true footprints
(from the compiled model's geoms) at their sampled yaw.
"""

from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from svm_jax.config import EnvConfig
from svm_jax.env import bank as bank_lib
from svm_jax.env import language, scene, spec, tasks

C = tasks.MAX_CHAIN
# Hand-made geometry of 5 slots: 0 small cube, 1 large cube, 2 bowl, 3 medium cube, 4 spare.
HALF_H = np.array([0.02, 0.03, 0.025, 0.025, 0.02], np.float32)
HALF_W = np.array([0.02, 0.03, 0.06, 0.025, 0.02], np.float32)
INNER = np.array([0.0, 0.0, 0.052, 0.0, 0.0], np.float32)
GEOM = tasks.Geometry(jnp.asarray(HALF_H), jnp.asarray(HALF_W), jnp.asarray(INNER))
HOME = np.array([[0.30, -0.25, 0.02], [0.50, 0.0, 0.03], [0.60, 0.15, 0.025],
                 [0.35, 0.25, 0.025], [0.70, -0.2, 0.02]], np.float32)  # fmt: skip
"""Every object resting on the table, apart."""


def _task(family: str, a=0, b=1, offset=(0, 0, 0), row=(-1, -1, -1), sign=1.0, n=1):
    """TaskArrays with task 0 as given (and n copies of it)."""
    f = np.full(C, -1, np.int32)
    f[:n] = tasks.FAMILY_ID[family]
    rows = np.full((C, 3), -1, np.int32)
    rows[:n] = row
    offs = np.zeros((C, 3), np.float32)
    offs[:n] = offset
    return tasks.TaskArrays(
        family=jnp.asarray(f), a=jnp.full(C, a, jnp.int32), b=jnp.full(C, b, jnp.int32),
        row=jnp.asarray(rows), offset=jnp.asarray(offs), row_sign=jnp.full(C, sign, jnp.float32),
        n=jnp.asarray(n, jnp.int32),
    )  # fmt: skip


def _with(**moves) -> np.ndarray:
    """HOME with some objects moved: _with(o0=(x, y, z))."""
    pos = HOME.copy()
    for k, p in moves.items():
        pos[int(k[1:])] = p
    return pos


def _ok(task, pos, speed=None) -> bool:
    vel = np.zeros(len(HOME), np.float32) if speed is None else speed
    return bool(tasks.success(task, jnp.asarray(0), jnp.asarray(pos), jnp.asarray(vel), GEOM))


def _err(task, pos) -> float:
    return float(tasks.target_and_error(task, jnp.asarray(0), jnp.asarray(pos), GEOM)[1])


def _moving(k: int, speed: float) -> np.ndarray:
    v = np.zeros(len(HOME), np.float32)
    v[k] = speed
    return v


# place_offset: small cube 0, 5 cm to the left (+y) of the large cube 1 at (0.5, 0, 0.03):
# target = B + (0, w_B + 0.05, 0) on the table = (0.50, 0.08, h_A = 0.02).
PLACE = _task("place_offset", offset=(0.0, 0.03 + 0.05, 0.0))
PLACE_TARGET = np.array([0.50, 0.08, 0.02])


def test_place_offset_passes_1cm_off_and_fails_6cm_off():
    assert _ok(PLACE, _with(o0=PLACE_TARGET))
    assert _ok(PLACE, _with(o0=PLACE_TARGET + [0.01, 0, 0]))
    assert _ok(PLACE, _with(o0=PLACE_TARGET + [0, -0.01, 0]))
    assert not _ok(PLACE, _with(o0=PLACE_TARGET + [0.06, 0, 0]))
    assert not _ok(PLACE, _with(o0=PLACE_TARGET + [0, 0.06, 0]))
    assert not _ok(PLACE, _with(o0=PLACE_TARGET + [0, 0, 0.05]))  # held above the spot
    # The offset follows B: B moved by 10 cm moves the target with it.
    assert not _ok(PLACE, _with(o0=PLACE_TARGET, o1=(0.6, 0.0, 0.03)))
    assert _ok(PLACE, _with(o0=PLACE_TARGET + [0.1, 0, 0], o1=(0.6, 0.0, 0.03)))


@pytest.mark.parametrize("family", ["place_offset", "stack", "inside", "push"])
def test_object_still_moving_fails(family):
    task, pos = {
        "place_offset": (PLACE, _with(o0=PLACE_TARGET)),
        "stack": (_task("stack"), _with(o0=(0.5, 0.0, 0.08))),
        "inside": (_task("inside", b=2), _with(o0=(0.6, 0.15, 0.03))),
        "push": (_task("push"), _with(o0=(0.57, 0.0, 0.02))),
    }[family]
    assert _ok(task, pos)
    assert _ok(task, pos, _moving(0, 0.9 * tasks.REST_SPEED))
    assert not _ok(task, pos, _moving(0, 1.1 * tasks.REST_SPEED))


def test_stack_needs_the_right_height_and_xy():
    """Small cube 0 on the large cube 1 (top at 0.06): its centre belongs at z = 0.08."""
    task = _task("stack")
    assert _ok(task, _with(o0=(0.5, 0.0, 0.08)))
    assert _ok(task, _with(o0=(0.51, 0.01, 0.085)))
    assert not _ok(task, _with(o0=(0.5, 0.0, 0.02)))  # on the table inside B's footprint
    assert not _ok(task, _with(o0=(0.5, 0.0, 0.11)))  # floating 3 cm above
    assert not _ok(task, _with(o0=(0.53, 0.0, 0.08)))  # 3 cm off (> STACK_TOL)
    assert not _ok(task, _with(o0=(0.57, 0.0, 0.02)))  # beside B


def test_inside_needs_being_within_the_bowl():
    """Small cube 0 in the bowl 2 at (0.6, 0.15, 0.025): within inner - 1 cm = 4.2 cm of
    its centre (xy) and below its rim (z < 0.05)."""
    task = _task("inside", b=2)
    assert _ok(task, _with(o0=(0.6, 0.15, 0.03)))
    assert _ok(task, _with(o0=(0.63, 0.15, 0.03)))
    assert _ok(task, _with(o0=(0.6, 0.15 - 0.04, 0.03)))
    assert not _ok(task, _with(o0=(0.65, 0.15, 0.03)))  # 5 cm from the centre: on the wall
    assert not _ok(task, _with(o0=(0.6, 0.15, 0.06)))  # above the rim
    assert not _ok(task, _with(o0=(0.75, 0.15, 0.02)))  # beside the bowl


def test_push_needs_the_footprints_close():
    """Small cube 0 toward the large cube 1: gap between half widths < PUSH_TOL, on the table."""
    task = _task("push")
    gap = lambda g: _with(o0=(0.5 + 0.02 + 0.03 + g, 0.0, 0.02))
    assert _ok(task, gap(0.0))
    assert _ok(task, gap(0.035))
    assert not _ok(task, gap(0.045))
    assert not _ok(task, gap(0.10))
    assert not _ok(task, _with(o0=(0.57, 0.0, 0.06)))  # lifted, not pushed


# order_by_size: anchor = largest cube 1 at (0.5, 0, 0.03); ascending = the row grows
# to +y: medium cube 3 at y = 0.03 + 0.025 + 0.02 = 0.075, small cube 0 at
# y = 0.075 + 0.025 + 0.02 + 0.02 = 0.14.
ROW = _task("order_by_size", a=1, b=1, row=(1, 3, 0))
ROW_ASC = _with(o3=(0.5, 0.075, 0.025), o0=(0.5, 0.14, 0.02))


def test_order_by_size_needs_the_right_order_and_spacing():
    assert _ok(ROW, ROW_ASC)
    assert _ok(ROW, _with(o3=(0.51, 0.09, 0.025), o0=(0.49, 0.15, 0.02)))
    swapped = _with(o3=(0.5, 0.14, 0.025), o0=(0.5, 0.075, 0.02))
    assert not _ok(ROW, swapped)
    assert not _ok(ROW, _with(o3=(0.5, 0.075 + 0.04, 0.025), o0=(0.5, 0.14, 0.02)))
    assert not _ok(ROW, _with(o3=(0.5, 0.075, 0.025), o0=(0.5, 0.14 + 0.04, 0.02)))
    assert not _ok(ROW, _with(o3=(0.5, -0.075, 0.025), o0=(0.5, -0.14, 0.02)))  # descending
    desc = _task("order_by_size", a=1, b=1, row=(1, 3, 0), sign=-1.0)
    assert _ok(desc, _with(o3=(0.5, -0.075, 0.025), o0=(0.5, -0.14, 0.02)))
    assert not _ok(desc, ROW_ASC)
    assert not _ok(ROW, ROW_ASC, _moving(3, 2 * tasks.REST_SPEED))
    # Two cubes: the third row slot is empty.
    pair = _task("order_by_size", a=1, b=1, row=(1, 3, -1))
    assert _ok(pair, _with(o3=(0.5, 0.075, 0.025)))


def test_spatial_error_is_euclidean_distance_to_target():
    d = np.array([0.01, -0.02, 0.005])
    assert _err(PLACE, _with(o0=PLACE_TARGET + d)) == pytest.approx(np.linalg.norm(d), abs=1e-6)
    # stack target (0.5, 0, 0.08); inside target: bowl bottom + 1 cm + h_A = 0.03.
    assert _err(_task("stack"), _with(o0=(0.52, 0.01, 0.07))) == pytest.approx(
        np.sqrt(0.02**2 + 0.01**2 + 0.01**2), abs=1e-6
    )
    assert _err(_task("inside", b=2), _with(o0=(0.61, 0.15, 0.05))) == pytest.approx(
        np.sqrt(0.01**2 + 0.02**2), abs=1e-6
    )
    # push target: B's centre + (w_A + w_B + 1 cm) toward A = (0.56, 0, 0.02).
    assert _err(_task("push"), _with(o0=(0.60, 0.0, 0.02))) == pytest.approx(0.04, abs=1e-6)
    # order_by_size: mean error of the moved cubes (3 and 0) to their row places.
    e3, e0 = np.array([0.0, 0.01, 0.0]), np.array([0.02, 0.0, 0.01])
    pos = _with(o3=np.array([0.5, 0.075, 0.025]) + e3, o0=np.array([0.5, 0.14, 0.02]) + e0)
    want = 0.5 * (np.linalg.norm(e3) + np.linalg.norm(e0))
    assert _err(ROW, pos) == pytest.approx(want, abs=1e-6)


def test_tasks_past_n_and_empty_slots_never_succeed():
    pos = _with(o0=PLACE_TARGET)
    vel = jnp.zeros(len(HOME))
    ok = np.asarray(tasks.batch_success(PLACE, jnp.asarray(pos), vel, GEOM))
    assert ok[0] and not ok[1:].any()


def test_advance_moves_the_chain_index_and_records_the_error():
    chain = _task("place_offset", offset=(0.0, 0.08, 0.0), n=2)
    pos = jnp.asarray(_with(o0=PLACE_TARGET + [0.01, 0.0, 0.0]))
    vel = jnp.zeros(len(HOME))
    nxt, err = tasks.advance(chain, jnp.asarray(0), pos, vel, GEOM)
    assert int(nxt) == 1 and float(err) == pytest.approx(0.01, abs=1e-6)
    far = jnp.asarray(_with(o0=PLACE_TARGET + [0.1, 0.0, 0.0]))
    nxt, err = tasks.advance(chain, jnp.asarray(0), far, vel, GEOM)
    assert int(nxt) == 0 and np.isnan(float(err))
    nxt, err = tasks.advance(chain, jnp.asarray(2), pos, vel, GEOM)  # past the chain
    assert int(nxt) == 2 and np.isnan(float(err))


# ----- the task bank ------------------------------------------------------------------

SPLITS = ("seen", "unseen", "long_horizon")


@pytest.fixture(scope="module", params=SPLITS)
def bank(request):
    split = request.param
    return split, bank_lib.sample_bank(EnvConfig(), split, 24, seed=1)


def _on_slots(b, i) -> list[int]:
    return np.flatnonzero(b.on_table[i]).tolist()


def _to_catalogue(s, on):
    if isinstance(s, spec.ChainSpec):
        return spec.ChainSpec(tuple(_to_catalogue(t, on) for t in s.tasks))
    return spec.TaskSpec(s.family, tuple(on[k] for k in s.objects), s.relation, s.distance_cm,
                         s.order)  # fmt: skip


def test_bank_specs_validate_and_instructions_parse_back(bank):
    split, b = bank
    assert len(b) == 24
    for i in range(len(b)):
        on = _on_slots(b, i)
        sub = tuple(b.scenes[i][k] for k in on)
        spec.validate(b.specs[i], b.scenes[i])  # catalogue slots, whole-catalogue scene
        parsed = language.parse(b.instructions[i], sub)  # the text names on-table objects
        assert _to_catalogue(parsed, on) == b.specs[i], b.instructions[i]
        tasks_i = b.specs[i].tasks if isinstance(b.specs[i], spec.ChainSpec) else (b.specs[i],)
        for t in tasks_i:
            assert all(b.on_table[i][k] for k in t.objects)  # task objects stand on the table
        assert b.n_tasks[i] == len(tasks_i)


def test_bank_task_arrays_match_specs(bank):
    split, b = bank
    for i in range(len(b)):
        ts = b.specs[i].tasks if isinstance(b.specs[i], spec.ChainSpec) else (b.specs[i],)
        for j, t in enumerate(ts):
            assert b.family[i, j] == spec.FAMILIES.index(t.family)
            if t.family == "order_by_size":
                assert sorted(b.row[i, j][b.row[i, j] >= 0].tolist()) == sorted(t.objects)
            else:
                assert (b.a[i, j], b.b[i, j]) == t.objects
        assert np.all(b.family[i, len(ts) :] == -1)


def test_long_horizon_chains_have_5_to_10_tasks(bank):
    split, b = bank
    if split != "long_horizon":
        assert np.all(b.n_tasks == 1)
        return
    assert all(isinstance(s, spec.ChainSpec) for s in b.specs)
    assert np.all((b.n_tasks >= 5) & (b.n_tasks <= 10))


def test_unseen_split_uses_the_unseen_catalogue(bank):
    split, b = bank
    cat = scene.catalogue(split)
    for descs in b.scenes:
        assert [(d.shape, d.size) for d in descs] == [(o.shape, o.size) for o in cat]
    shapes = {b.scenes[i][k].shape for i in range(len(b)) for k in _on_slots(b, i)}
    novel = set(spec.UNSEEN_SHAPES)
    if split == "unseen":
        assert cat == scene.UNSEEN_CATALOGUE and shapes & novel
    else:
        assert cat == scene.SEEN_CATALOGUE and not shapes & novel


def _footprints(m: mujoco.MjModel) -> list[np.ndarray]:
    """Per object slot: xy points [N, 2] (body frame) whose convex hull covers its geoms:
    box corners, mesh vertices, circles (scaled to enclose) around capsules and spheres."""
    ang = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    circle = np.stack([np.cos(ang), np.sin(ang)], 1) / np.cos(np.pi / 32)
    out = []
    for k in range(m.nbody):
        body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"obj{k}")
        if body < 0:
            break
        pts = []
        for g in np.flatnonzero(m.geom_bodyid == body):
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, m.geom_quat[g])
            rot, size, t = rot.reshape(3, 3), m.geom_size[g], m.geom_type[g]
            if t == mujoco.mjtGeom.mjGEOM_BOX:
                local = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3) * size
            elif t == mujoco.mjtGeom.mjGEOM_MESH:
                i = m.geom_dataid[g]
                local = m.mesh_vert[m.mesh_vertadr[i] : m.mesh_vertadr[i] + m.mesh_vertnum[i]]
            else:  # capsule (segment along local z) or sphere: enclosing circles in 3 planes
                r, half = size[0], size[1] if t == mujoco.mjtGeom.mjGEOM_CAPSULE else 0.0
                rings = [np.insert(circle * r, axis, 0.0, axis=1) for axis in range(3)]
                ball = np.concatenate(rings)
                local = np.concatenate([ball + [0, 0, half], ball - [0, 0, half]])
            pts.append((local @ rot.T + m.geom_pos[g])[:, :2])
        out.append(np.concatenate(pts))
    return out


def _hull(p: np.ndarray) -> np.ndarray:
    """Convex hull vertices of 2-D points, counter-clockwise (monotone chain)."""
    p = np.unique(p.round(9), axis=0)
    cross = lambda o, a, b: (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    lower, upper = [], []
    for q in p:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], q) <= 0:
            lower.pop()
        lower.append(q)
    for q in p[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], q) <= 0:
            upper.pop()
        upper.append(q)
    return np.array(lower[:-1] + upper[:-1])


def _overlap(p: np.ndarray, q: np.ndarray) -> bool:
    """Whether two convex polygons intersect (separating-axis theorem)."""
    for h in (p, q):
        e = np.roll(h, -1, 0) - h
        for n in np.c_[-e[:, 1], e[:, 0]]:
            if (p @ n).max() < (q @ n).min() or (q @ n).max() < (p @ n).min():
                return False
    return True


def _overlapping_pairs(split: str, b) -> list[tuple[int, int, int]]:
    fp = _footprints(scene.build_model(EnvConfig(), split))
    bad = []
    for i in range(len(b)):
        on = _on_slots(b, i)
        poly = {}
        for k in on:
            c, s = np.cos(b.yaw[i, k]), np.sin(b.yaw[i, k])
            poly[k] = _hull(fp[k] @ np.array([[c, s], [-s, c]]) + b.pos[i, k, :2])
        bad += [(i, j, k) for j in on for k in on if j < k and _overlap(poly[j], poly[k])]
    return bad


def test_bank_objects_on_the_table_do_not_overlap(bank):
    """The objects' true footprints at their sampled yaw are disjoint, they rest on the
    table (centre at half height) and lie in the workspace."""
    split, b = bank
    assert _overlapping_pairs(split, b) == []
    cat = scene.catalogue(split)
    for i in range(len(b)):
        on = _on_slots(b, i)
        np.testing.assert_allclose(b.pos[i, on, 2], [cat[k].half_height for k in on], atol=1e-6)
        xy = b.pos[i, on, :2]
        assert np.all(xy >= scene.WORKSPACE_LO) and np.all(xy <= scene.WORKSPACE_HI)


@pytest.mark.parametrize("seed", [7, 8])
def test_bank_layouts_do_not_overlap_with_many_distractors(seed):
    """7-8 objects on the table at random yaws: footprints never intersect (seed 7 once
    put a plate's and a bowl's corners into each other when the layout used inscribed
    half widths)."""
    b = bank_lib.sample_bank(EnvConfig(distractors="high"), "seen", 60, seed=seed)
    assert _overlapping_pairs("seen", b) == []
