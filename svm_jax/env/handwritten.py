"""Hand-written tasks: a task bank from JSON lines instead of sampled ones.

Each line is one task::

    {"scene": [{"color": "red", "shape": "cube", "size": "medium"},
               {"color": "blue", "shape": "plate", "size": "large"}],
     "spec": {"family": "place_offset", "objects": [0, 1], "relation": "left",
              "distance_cm": 10.0},
     "instruction": "put the red cube 10 cm to the left of the blue plate"}

``scene`` lists the objects on the table (at least the ones the spec names);
``spec`` is a task spec in the ``svm_jax.env.spec`` JSON form whose ``objects``
index ``scene``; ``instruction`` is the text the policy reads (any wording).
Each scene object takes a free catalogue slot of the split with the same shape
and size; the layout is sampled (seeded) until the expert's plan is feasible.
Errors name the line and the problem (unknown colour, no slot for a shape, ...).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from svm_jax.config import EnvConfig
from svm_jax.env import bank as bank_lib
from svm_jax.env import scene as scene_lib
from svm_jax.env.spec import SEEN_COLORS, ObjectDesc, SpecError, spec_from_json, validate


class TaskFileError(ValueError):
    """A hand-written task that cannot be used; the message names the line."""


def parse_line(text: str, where: str) -> tuple[tuple[ObjectDesc, ...], Any, str]:
    """(scene, spec, instruction) of one JSON line."""
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise TaskFileError(f"{where}: not JSON ({e.msg})") from None
    missing = [k for k in ("scene", "spec", "instruction") if k not in obj]
    if missing:
        raise TaskFileError(f"{where}: missing key(s) {missing}")
    try:
        scene = tuple(ObjectDesc(**o) for o in obj["scene"])
        spec = spec_from_json(obj["spec"])
        validate(spec, scene)
    except (TypeError, ValueError) as e:
        raise TaskFileError(f"{where}: {e}") from None
    return scene, spec, str(obj["instruction"])


def _slots(scene: tuple[ObjectDesc, ...], cat, where: str) -> list[int]:
    free = list(range(len(cat)))
    out = []
    for o in scene:
        match = [k for k in free if cat[k].shape == o.shape and cat[k].size == o.size]
        if not match:
            have = sorted({(c.shape, c.size) for c in cat})
            raise TaskFileError(f"{where}: no free catalogue slot for a {o.size} {o.shape}; "
                                f"the split has {have}")  # fmt: skip
        out.append(match[0])
        free.remove(match[0])
    return out


def bank_from_file(
    cfg: EnvConfig, split: str, path: str | Path, seed: int = 0, role: str = "eval"
) -> bank_lib.Bank:
    """A Bank whose entries are the file's tasks, in order; their layouts are drawn from
    the (seed, role) stream of ``bank.streams`` (hand-written tasks are evaluated)."""
    p = Path(path)
    if not p.exists():
        raise TaskFileError(f"{p}: no such file")
    lines = [(i + 1, ln) for i, ln in enumerate(p.read_text().splitlines()) if ln.strip()]
    if not lines:
        raise TaskFileError(f"{p}: no tasks")
    cat = scene_lib.catalogue(split)
    rng, _ = bank_lib.streams(seed, role)
    rows = []
    for n, ln in lines:
        where = f"{p}:{n}"
        scene, spec, text = parse_line(ln, where)
        slots = _slots(scene, cat, where)
        descs = [ObjectDesc(SEEN_COLORS[0], c.shape, c.size) for c in cat]  # parked
        for k, o in zip(slots, scene, strict=True):
            descs[k] = o
        row = bank_lib.plan_row(rng, spec, slots, tuple(descs), cat, lambda text=text: text, 50)
        if row is None:
            raise TaskFileError(f"{where}: the expert's plan is too long, puts two objects on "
                                "one base or bowl, or has no feasible layout in 50 tries")  # fmt: skip
        rows.append(row)
    try:
        return bank_lib._stack(rows, cfg, None, len(cat))
    except SpecError as e:
        raise TaskFileError(f"{p}: {e}") from None
