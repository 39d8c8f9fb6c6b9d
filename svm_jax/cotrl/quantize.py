"""Quantize(a_t) (paper eq. 7): continuous actions -> a fixed vocabulary of primitives.

An action a [7] = (dx, dy, dz, droll, dpitch, dyaw, gripper) in [-1, 1] (scaled to
2 cm / 0.1 rad per control step; gripper -1 closed, +1 open). The frame: left =
+y, right = -y, forward (away from the robot) = +x, back = -x, up = +z.

The vocabulary (ids are static; names are ``svm_jax.env.language.MOTION_PRIMITIVES``
in order, so ``describe_motion`` reads them back)::

    0  <pad>          padding / invalid step
    1  move-left      dominant +dy        2  move-right     dominant -dy
    3  move-forward   dominant +dx        4  move-back      dominant -dx
    5  move-up        dominant +dz        6  move-down      dominant -dz
    7  rotate-left    dominant rotation component > 0 (counter-clockwise)
    8  rotate-right   dominant rotation component < 0
    9  pick           gripper command turns from open (> 0) to closed (<= 0)
    10 place          gripper command turns from closed to open
    11 stay           every motion component inside the dead-band

Per step the rule is: a gripper transition wins (it is the event that matters);
else the largest |component| of translation (dx, dy, dz) and of rotation
(droll, dpitch, dyaw) are compared in the normalised units, and the larger one
names the step if it exceeds the dead-band, else the step is "stay". The gripper
before the first step is ``init_gripper`` (open by default, as episodes start).

``quantize`` then merges repeats (run-length collapse) into a fixed-length,
left-aligned, padded sequence; ``quantize_runs`` also returns the run lengths
(the summarizer embeds them so "a little" / "a lot" stay readable). All of it is
pure JAX on trailing axes [..., T, 7] and vmaps / jits.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from svm_jax.env.language import MOTION_PRIMITIVES

PAD = 0
PRIMITIVES = MOTION_PRIMITIVES
"""Symbol names of ids 1..11 (id 0 is padding): the language's motion primitives."""
VOCAB = ("<pad>",) + PRIMITIVES
VOCAB_SIZE = len(VOCAB)
ID = {name: i for i, name in enumerate(VOCAB)}

# translation axis (x, y, z) and sign (+, -) -> id
_MOVE_IDS = np.array(
    [
        [ID["move-forward"], ID["move-back"]],
        [ID["move-left"], ID["move-right"]],
        [ID["move-up"], ID["move-down"]],
    ],
    np.int32,
)


def step_symbols(
    actions: jax.Array,
    valid: jax.Array | None = None,
    deadband: float = 0.1,
    init_gripper: float = 1.0,
) -> jax.Array:
    """One symbol per step, no merging.

    Args:
      actions: [..., T, 7] in [-1, 1].
      valid: [..., T] bool / 0-1 (None = all valid); invalid steps become PAD.
      deadband: |component| at or below it counts as no motion (normalised units).
      init_gripper: the gripper command before step 0 (+1 open).

    Returns:
      int32 [..., T].
    """
    actions = jnp.asarray(actions, jnp.float32)
    grip = actions[..., 6]
    prev = jnp.concatenate([jnp.full_like(grip[..., :1], init_gripper), grip[..., :-1]], axis=-1)
    closed, was_closed = grip <= 0.0, prev <= 0.0
    trans, rot = actions[..., 0:3], actions[..., 3:6]
    t_axis = jnp.argmax(jnp.abs(trans), axis=-1)
    t_val = jnp.take_along_axis(trans, t_axis[..., None], axis=-1)[..., 0]
    r_axis = jnp.argmax(jnp.abs(rot), axis=-1)
    r_val = jnp.take_along_axis(rot, r_axis[..., None], axis=-1)[..., 0]
    move = jnp.asarray(_MOVE_IDS)[t_axis, (t_val < 0).astype(jnp.int32)]
    turn = jnp.where(r_val > 0, ID["rotate-left"], ID["rotate-right"])
    motion = jnp.where(jnp.abs(t_val) >= jnp.abs(r_val), move, turn)
    big = jnp.maximum(jnp.abs(t_val), jnp.abs(r_val)) > deadband
    sym = jnp.where(big, motion, ID["stay"])
    sym = jnp.where(closed & ~was_closed, ID["pick"], sym)
    sym = jnp.where(~closed & was_closed, ID["place"], sym)
    if valid is not None:
        sym = jnp.where(jnp.asarray(valid) > 0, sym, PAD)
    return sym.astype(jnp.int32)


def _compact(values: jax.Array, keep: jax.Array, fill: int) -> jax.Array:
    """Left-align values[keep] in a [T] buffer (rest = fill). values, keep: [T]."""
    t = values.shape[-1]
    pos = jnp.where(keep, jnp.cumsum(keep) - 1, t)
    out = jnp.full((t,), fill, values.dtype)
    return out.at[pos].set(values, mode="drop")


def _runs_1d(sym: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """sym [T] (PAD anywhere = skipped) -> run symbols, run lengths, mask, each [T]."""
    valid = sym != PAD
    s = _compact(sym, valid, PAD)
    prev = jnp.concatenate([jnp.full((1,), -1, s.dtype), s[:-1]])
    start = (s != prev) & (s != PAD)
    run_id = jnp.cumsum(start) - 1
    t = s.shape[0]
    lengths = jnp.zeros((t,), jnp.int32).at[jnp.where(s != PAD, run_id, t)].add(1, mode="drop")
    runs = _compact(s, start, PAD)
    return runs, lengths, (runs != PAD).astype(jnp.int32)


def collapse(symbols: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Run-length collapse of per-step symbols [..., T] (PAD steps are skipped).

    Returns (run symbols int32 [..., T], run lengths int32 [..., T], mask int32 [..., T]),
    left-aligned, PAD / 0 after the last run.
    """
    lead = symbols.shape[:-1]
    flat = symbols.reshape(-1, symbols.shape[-1])
    runs, lengths, mask = jax.vmap(_runs_1d)(flat)
    shape = (*lead, symbols.shape[-1])
    return runs.reshape(shape), lengths.reshape(shape), mask.reshape(shape)


def quantize_runs(
    actions: jax.Array,
    valid: jax.Array | None = None,
    deadband: float = 0.1,
    init_gripper: float = 1.0,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """actions [..., T, 7], valid [..., T] -> (symbols, run lengths, mask), each [..., T]."""
    return collapse(step_symbols(actions, valid, deadband, init_gripper))


def quantize(
    actions: jax.Array,
    valid: jax.Array | None = None,
    deadband: float = 0.1,
    init_gripper: float = 1.0,
) -> tuple[jax.Array, jax.Array]:
    """Eq. 7 with repeats merged: actions [..., T, 7], valid [..., T] -> (symbols, mask) [..., T]."""
    symbols, _, mask = quantize_runs(actions, valid, deadband, init_gripper)
    return symbols, mask


def names(
    symbols: Sequence[int] | np.ndarray, mask: Sequence[int] | np.ndarray | None = None
) -> list[str]:
    """Host side: the names of one row of ids [T] (PAD / masked-out entries dropped)."""
    ids = np.asarray(symbols).reshape(-1)
    keep = ids != PAD if mask is None else (np.asarray(mask).reshape(-1) > 0) & (ids != PAD)
    return [VOCAB[int(i)] for i in ids[keep]]


def expand(symbols: np.ndarray, lengths: np.ndarray, mask: np.ndarray) -> list[str]:
    """Host side: one row of runs back to per-step names (what describe_motion reads)."""
    out: list[str] = []
    for s, n, m in zip(np.asarray(symbols), np.asarray(lengths), np.asarray(mask), strict=True):
        if m > 0 and s != PAD:
            out += [VOCAB[int(s)]] * int(n)
    return out
