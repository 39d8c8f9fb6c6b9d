"""Tasks as arrays and their success predicates: pure JAX.

An episode holds up to C = ``MAX_CHAIN`` atomic tasks (one for atomic
episodes); the current one advances when its predicate holds, so a chain
reports how many subtasks were completed.

Targets (all documented in BUILD_NOTES.md):
- place_offset(A, B, rel, d): A's centre at B's centre + dir(rel) * (w_B + w_A + d),
  with w the objects' half widths, so d is the gap between their footprints;
  success: within ``PLACE_TOL`` (xy) and resting on the table.
- stack(A, B): A's centre above B's, resting on B's top; xy within ``STACK_TOL``.
- inside(A, bowl): A's centre within the bowl's inner half width (minus 1 cm)
  and below its rim.
- push(A, B): A's footprint within ``PUSH_TOL`` of B's (gap between radii).
- order_by_size(c1..c3): cubes in a row along y, sorted by size (ascending:
  smallest at +y, the robot's left), each within ``ROW_TOL`` of its place next
  to the largest cube (gap ``ROW_GAP``).
Spatial error: the 3-D distance (metres) between the moved object's centre and
its target point.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

MAX_CHAIN = 10
PLACE_TOL = 0.03
STACK_TOL = 0.025
PUSH_TOL = 0.04
ROW_TOL = 0.03
ROW_GAP = 0.02
REST_TOL = 0.015
REST_SPEED = 0.05
FAMILY_ID = {"place_offset": 0, "stack": 1, "inside": 2, "push": 3, "order_by_size": 4}


def parse_families(text: str) -> tuple[str, ...]:
    """``EnvConfig.families`` ("stack,push"; empty = all) as a tuple of known family names."""
    fams = tuple(f.strip() for f in text.split(",") if f.strip()) or tuple(FAMILY_ID)
    if unknown := [f for f in fams if f not in FAMILY_ID]:
        raise ValueError(f"task families {unknown} unknown; known: {list(FAMILY_ID)}")
    return fams


class TaskArrays(NamedTuple):
    """One episode's tasks. family [C] int (-1 = none); a, b [C] object slots;
    row [C, 3] order_by_size slots sorted by row position (-1 = none), row[0] is the
    largest cube (the anchor); offset [C, 3] place_offset target relative to B;
    row_sign [C] +1 = ascending (row grows to +y), -1 = descending; n [] tasks."""

    family: jax.Array
    a: jax.Array
    b: jax.Array
    row: jax.Array
    offset: jax.Array
    row_sign: jax.Array
    n: jax.Array


class Geometry(NamedTuple):
    """Static per-slot geometry [K]: half height, half width, container inside."""

    half_h: jax.Array
    half_w: jax.Array
    inner: jax.Array


def row_targets(task: TaskArrays, i: jax.Array, pos: jax.Array, g: Geometry) -> jax.Array:
    """Targets [3, 3] of the row slots of task i, relative to the anchor's position."""
    slots = task.row[i]
    valid = slots >= 0
    s = jnp.clip(slots, 0)
    w = jnp.where(valid, g.half_w[s], 0.0)
    step = jnp.concatenate([jnp.zeros(1), w[:-1] + w[1:] + ROW_GAP])
    y = task.row_sign[i] * jnp.cumsum(step)
    anchor = pos[s[0]]
    return jnp.stack([anchor[0] + 0 * y, anchor[1] + y, g.half_h[s]], -1)


def target_and_error(
    task: TaskArrays, i: jax.Array, pos: jax.Array, g: Geometry
) -> tuple[jax.Array, jax.Array]:
    """Target point [3] of task i's moved object and the spatial error (metres)."""
    f, a, b = task.family[i], task.a[i], task.b[i]
    pa, pb = pos[a], pos[b]
    place = jnp.array([pb[0], pb[1], 0.0]) + task.offset[i] + jnp.array([0, 0, g.half_h[a]])
    stack = jnp.array([pb[0], pb[1], pb[2] + g.half_h[b] + g.half_h[a]])
    inside = jnp.array([pb[0], pb[1], pb[2] - g.half_h[b] + 0.01 + g.half_h[a]])
    gap = pa[:2] - pb[:2]
    gap = gap / (jnp.linalg.norm(gap) + 1e-9) * (g.half_w[a] + g.half_w[b] + 0.01)
    push = jnp.array([pb[0] + gap[0], pb[1] + gap[1], g.half_h[a]])
    tgt = jnp.stack([place, stack, inside, push, pa])[jnp.clip(f, 0, 4)]
    err = jnp.linalg.norm(pa - tgt)
    rows = row_targets(task, i, pos, g)
    valid = task.row[i] >= 0
    rerr = jnp.linalg.norm(pos[jnp.clip(task.row[i], 0)] - rows, axis=-1)
    n_moved = jnp.maximum(valid[1:].sum(), 1)
    row_err = jnp.sum(jnp.where(valid[1:], rerr[1:], 0.0)) / n_moved
    err = jnp.where(f == 4, row_err, err)
    return tgt, err


def success(
    task: TaskArrays, i: jax.Array, pos: jax.Array, vel: jax.Array, g: Geometry
) -> jax.Array:
    """Whether task i holds now. pos [K, 3] object centres; vel [K] speeds."""
    f, a, b = task.family[i], task.a[i], task.b[i]
    tgt, _ = target_and_error(task, i, pos, g)
    pa, pb = pos[a], pos[b]
    still = vel[a] < REST_SPEED
    dxy = jnp.linalg.norm(pa[:2] - tgt[:2])
    on_table = jnp.abs(pa[2] - g.half_h[a]) < REST_TOL
    place = (dxy < PLACE_TOL) & on_table & still
    stack = (dxy < STACK_TOL) & (jnp.abs(pa[2] - tgt[2]) < REST_TOL) & still
    inside_xy = jnp.linalg.norm(pa[:2] - pb[:2]) < g.inner[b] - 0.01
    inside = inside_xy & (pa[2] < pb[2] + g.half_h[b]) & still
    sep = jnp.linalg.norm(pa[:2] - pb[:2]) - g.half_w[a] - g.half_w[b]
    push = (sep < PUSH_TOL) & on_table & still
    slots = jnp.clip(task.row[i], 0)
    valid = task.row[i] >= 0
    rows = row_targets(task, i, pos, g)
    close = jnp.linalg.norm(pos[slots][:, :2] - rows[:, :2], axis=-1) < ROW_TOL
    settled = jnp.abs(pos[slots][:, 2] - g.half_h[slots]) < REST_TOL
    row = jnp.all(jnp.where(valid, close & settled & (vel[slots] < REST_SPEED), True))
    ok = jnp.stack([place, stack, inside, push, row])[jnp.clip(f, 0, 4)]
    return ok & (f >= 0) & (i < task.n)


def advance(
    task: TaskArrays, current: jax.Array, pos: jax.Array, vel: jax.Array, g: Geometry
) -> tuple[jax.Array, jax.Array]:
    """(next current index, error of the task that just completed or nan)."""
    done = success(task, current, pos, vel, g)
    _, err = target_and_error(task, current, pos, g)
    return current + done.astype(current.dtype), jnp.where(done, err, jnp.nan)


def batch_success(task: TaskArrays, pos: jax.Array, vel: jax.Array, g: Geometry) -> jax.Array:
    """success of every task slot [C] (for tests and diagnostics)."""
    return jax.vmap(lambda i: success(task, i, pos, vel, g))(jnp.arange(task.family.shape[0]))
