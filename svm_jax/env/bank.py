"""The task bank: episodes sampled on the host, drawn by index inside jitted resets.

Each entry is a scene (which catalogue objects stand on the table, their
colours, positions and yaws), a task spec (atomic or a 5-10 task chain), its
instruction text, and the expert's plan: pick-and-place / push primitives whose
targets are relative to a reference object's current position. Layouts are
rejection-sampled so that objects do not overlap and every planned target lies
in the workspace, clear of the other objects.

A bank is drawn from a (seed, role) pair: the seed says which run, the role
(``ROLES``) which of its banks: "train" (demonstrations, pretraining, CoT-RL),
"dagger" (the states a learner visits to be relabelled) or "eval" (every
evaluation). Each role has its own random streams (``streams``), so no two roles
of a seed share a draw and a number on "new layouts" means layouts never trained on.
"""

from __future__ import annotations

import dataclasses
import random
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from svm_jax.config import EnvConfig
from svm_jax.env import language, scene
from svm_jax.env.spec import (
    COLOR_RGB,
    RELATIONS,
    SEEN_COLORS,
    UNSEEN_COLORS,
    ChainSpec,
    ObjectDesc,
    TaskSpec,
    validate,
)
from svm_jax.env.tasks import FAMILY_ID, MAX_CHAIN, ROW_GAP, parse_families

MAX_PRIMS = 2 * MAX_CHAIN
PICKPLACE, PUSH = 1, 2
DISTRACTORS = {"none": (3, 4), "medium": (5, 6), "high": (7, 8)}
CLEARANCE = 0.02
"""Least gap between object footprints on the table (twice this) and around targets."""
REACH_LO = np.array([0.33, -0.30])
REACH_HI = np.array([0.74, 0.30])
"""Where every planned target (and a push's start) must lie: 2 cm beyond the layout's
``scene.WORKSPACE_LO`` / ``WORKSPACE_HI`` toward the base, where grasps still hold."""
ROLES = ("train", "dagger", "eval")
"""Which bank of a seed a consumer draws from (see the module docstring)."""


class Plan(NamedTuple):
    """Expert primitives [P]: kind (0 none, 1 pick-and-place, 2 push), obj, ref,
    offset [P, 3]: target xy = ref's xy + offset xy; target z = offset z (absolute)."""

    kind: np.ndarray
    obj: np.ndarray
    ref: np.ndarray
    offset: np.ndarray


@dataclasses.dataclass
class Bank:
    """Arrays with a leading bank axis N, plus the host-side texts and specs."""

    on_table: np.ndarray  # [N, K] bool
    pos: np.ndarray  # [N, K, 3]
    yaw: np.ndarray  # [N, K]
    rgb: np.ndarray  # [N, K, 3]
    family: np.ndarray  # [N, C]
    a: np.ndarray  # [N, C]
    b: np.ndarray  # [N, C]
    row: np.ndarray  # [N, C, 3]
    offset: np.ndarray  # [N, C, 3]
    row_sign: np.ndarray  # [N, C]
    n_tasks: np.ndarray  # [N]
    plan: Plan  # each [N, P, ...]
    tokens: np.ndarray  # [N, L] int32
    token_mask: np.ndarray  # [N, L] float32
    instructions: list[str]
    specs: list[TaskSpec | ChainSpec]
    scenes: list[tuple[ObjectDesc, ...]]  # per entry: one ObjectDesc per catalogue slot

    def __len__(self) -> int:
        return len(self.instructions)


def byte_tokenize(texts: list[str], length: int) -> tuple[np.ndarray, np.ndarray]:
    """Default tokenizer: UTF-8 bytes + 1 (0 = padding), truncated to ``length``."""
    ids = np.zeros((len(texts), length), np.int32)
    for i, t in enumerate(texts):
        b = np.frombuffer(t.encode("utf-8"), np.uint8)[:length].astype(np.int32) + 1
        ids[i, : len(b)] = b
    return ids, (ids > 0).astype(np.float32)


def _half_width(o: scene.ObjectType) -> float:
    return o.radius / np.sqrt(2) if o.shape in ("cube", "plate", "bowl") else o.radius


def geometry_arrays(cat: tuple[scene.ObjectType, ...]) -> tuple[np.ndarray, ...]:
    """Static per-slot half height, half width, container inner half width [K]."""
    return (
        np.array([o.half_height for o in cat], np.float32),
        np.array([_half_width(o) for o in cat], np.float32),
        np.array([o.inner for o in cat], np.float32),
    )


def _plan_atomic(t: TaskSpec, slots: list[int], cat) -> list[tuple[int, int, int, np.ndarray]]:
    """Primitives of one atomic task, in catalogue slots."""
    hh, hw, _ = geometry_arrays(cat)
    f = t.family
    if f == "order_by_size":
        cubes = sorted((slots[s] for s in t.objects), key=lambda k: -hw[k])
        sign = 1.0 if t.order == "ascending" else -1.0
        prims = []
        for prev, cur in zip(cubes[:-1], cubes[1:], strict=True):
            off = np.array([0.0, sign * (hw[prev] + hw[cur] + ROW_GAP), hh[cur]])
            prims.append((PICKPLACE, cur, prev, off))
        return prims
    a, b = slots[t.objects[0]], slots[t.objects[1]]
    if f == "place_offset":
        d = np.array(RELATIONS[t.relation]) * (hw[b] + hw[a] + t.distance_cm / 100.0)
        return [(PICKPLACE, a, b, np.array([d[0], d[1], hh[a]]))]
    if f == "stack":
        return [(PICKPLACE, a, b, np.array([0.0, 0.0, 2 * hh[b] + hh[a]]))]
    if f == "inside":
        return [(PICKPLACE, a, b, np.array([0.0, 0.0, 0.01 + hh[a]]))]
    return [(PUSH, a, b, np.zeros(3))]  # push: target from positions at run time


def _task_row(t: TaskSpec, slots: list[int], cat) -> tuple:
    hh, hw, _ = geometry_arrays(cat)
    fam = FAMILY_ID[t.family]
    row = np.full(3, -1, np.int32)
    off = np.zeros(3, np.float32)
    if t.family == "order_by_size":
        cubes = sorted((slots[s] for s in t.objects), key=lambda k: -hw[k])
        row[: len(cubes)] = cubes
        a = b = cubes[0]
    else:
        a, b = slots[t.objects[0]], slots[t.objects[1]]
        if t.family == "place_offset":
            off[:2] = (np.array(RELATIONS[t.relation]) * (hw[b] + hw[a] + t.distance_cm / 100.0))[
                :2
            ]
    sign = 1.0 if t.order == "ascending" else -1.0
    return fam, a, b, row, off, sign


def _simulate(prims, pos: np.ndarray, on: np.ndarray, cat) -> bool:
    """Whether every primitive target is reachable and clear, moving objects as planned."""
    _, hw, _ = geometry_arrays(cat)
    pos = pos.copy()
    support: dict[int, int] = {}  # object -> the object it rests on or in
    for kind, obj, ref, off in prims:
        onto = kind == PICKPLACE and np.allclose(off[:2], 0)  # stack or inside
        if kind == PUSH:
            if obj in support:
                return False  # pushed off what it rests on, it falls (a can tipped onto its side)
            d = pos[obj, :2] - pos[ref, :2]
            d = d / (np.linalg.norm(d) + 1e-9)
            tgt = pos[ref, :2] + d * (hw[obj] + hw[ref] + 0.01)
            start = pos[obj, :2] + d * (hw[obj] + 0.05)
            if np.any(start < REACH_LO) or np.any(start > REACH_HI):
                return False
        else:
            tgt = pos[ref, :2] + off[:2]
        if np.any(tgt < REACH_LO) or np.any(tgt > REACH_HI):
            return False
        if obj in support.values():
            return False  # something rests on the object we would move
        for k in np.flatnonzero(on):
            if k == obj or k == ref or (onto and support.get(k) == ref):
                continue
            if np.linalg.norm(pos[k, :2] - tgt) < hw[k] + hw[obj] + CLEARANCE:
                return False
        pos[obj, :2] = tgt
        support.pop(obj, None)
        if onto:
            support[obj] = ref
    return True


def _one_per_base(prims) -> bool:
    """Whether no stack or inside puts a second object on a base or into a bowl that
    already holds one (a 10 cm bowl has no room for a mug and a cube)."""
    support: dict[int, int] = {}
    for kind, obj, ref, off in prims:
        onto = kind == PICKPLACE and np.allclose(off[:2], 0)
        if onto and ref in support.values():
            return False
        support.pop(obj, None)
        if onto:
            support[obj] = ref
    return True


def _layout(rng: np.random.Generator, on: np.ndarray, cat) -> np.ndarray | None:
    """Non-overlapping positions: circumscribed footprints (any yaw) + CLEARANCE apart."""
    r = np.array([o.radius for o in cat])
    pos = np.zeros((len(cat), 3), np.float32)
    placed: list[int] = []
    for k in np.flatnonzero(on):
        for _ in range(60):
            xy = rng.uniform(scene.WORKSPACE_LO, scene.WORKSPACE_HI)
            if all(np.linalg.norm(xy - pos[j, :2]) > r[k] + r[j] + CLEARANCE for j in placed):
                break
        else:
            return None
        pos[k] = (xy[0], xy[1], cat[k].half_height)
        placed.append(k)
    return pos


def streams(seed: int, role: str = "train") -> tuple[np.random.Generator, random.Random]:
    """The (numpy, Python) random streams of ``role``'s bank of ``seed`` (0 <= seed < 2**32).

    numpy's is seeded by ``SeedSequence([seed, ROLES.index(role)])``, Python's by
    ``seed + ROLES.index(role) * 2**32``: distinct for every (seed, role), and for
    "train" (index 0) the same as ``default_rng(seed)`` and ``Random(seed)``, the
    streams banks were drawn from before roles existed.
    """
    if role not in ROLES:
        raise ValueError(f"unknown bank role {role!r}; known: {list(ROLES)}")
    seed = int(seed)
    if not 0 <= seed < 2**32:
        raise ValueError(f"bank seed {seed}: must be in [0, 2**32)")
    i = ROLES.index(role)
    return np.random.default_rng(np.random.SeedSequence([seed, i])), random.Random(seed + (i << 32))


def sample_bank(
    cfg: EnvConfig,
    split: str,
    n: int,
    seed: int,
    tokenize: Callable[[list[str], int], tuple[np.ndarray, np.ndarray]] | None = None,
    role: str = "train",
) -> Bank:
    """Sample ``n`` feasible episodes of ``split`` (seen | unseen | long_horizon) from
    the streams of (``seed``, ``role``) (``streams``; ``ROLES``); the atomic splits draw
    from ``cfg.families``."""
    cat = scene.catalogue(split)
    k_all = len(cat)
    rng, prng = streams(seed, role)
    lo, hi = DISTRACTORS.get(cfg.distractors, (None, None))
    if lo is None:
        raise ValueError(f"EnvConfig.distractors={cfg.distractors!r}; known: {sorted(DISTRACTORS)}")
    style = {"canonical": "canonical", "train": "train", "heldout": "heldout"}.get(cfg.paraphrase)
    if style is None:
        raise ValueError(
            f"EnvConfig.paraphrase={cfg.paraphrase!r}; known: canonical, train, heldout"
        )
    if split == "unseen" and cfg.paraphrase == "canonical":
        style = "heldout"  # unseen = unseen objects and paraphrased instructions
    colours = SEEN_COLORS if split != "unseen" else SEEN_COLORS + UNSEEN_COLORS
    fams = parse_families(cfg.families)
    rows: list[dict] = []
    while len(rows) < n:
        n_on = int(rng.integers(lo, min(hi, k_all) + 1))
        if split == "long_horizon":
            n_on = max(n_on, 6)
        on_slots = sorted(rng.choice(k_all, size=n_on, replace=False).tolist())
        cols = rng.choice(len(colours), size=k_all, replace=True)
        descs = tuple(ObjectDesc(colours[c], cat[k].shape, cat[k].size) for k, c in enumerate(cols))
        sub = tuple(descs[k] for k in on_slots)
        try:
            if split == "long_horizon":
                spec = language.sample_chain(sub, prng, cfg.chain_min, cfg.chain_max)
            else:
                spec = language.sample_spec(sub, prng, families=fams)
            validate(spec, sub)
        except (ValueError, language.LanguageError):
            continue
        row = plan_row(rng, spec, on_slots, descs, cat,
                       lambda spec=spec, sub=sub: language.instruction(spec, sub, style=style, rng=prng))  # fmt: skip
        if row is not None:
            rows.append(row)
    return _stack(rows, cfg, tokenize, k_all)


def plan_row(
    rng: np.random.Generator,
    spec: TaskSpec | ChainSpec,
    on_slots: list[int],
    descs: tuple[ObjectDesc, ...],
    cat: tuple[scene.ObjectType, ...],
    text: Callable[[], str],
    tries: int = 20,
) -> dict | None:
    """One bank entry for ``spec`` (slots index the on-table objects ``on_slots``):
    the expert's plan, a layout on which it is feasible, the instruction ``text()``.

    None when the plan is too long for the bank's arrays, puts two objects on one
    base or bowl, or no feasible layout is found in ``tries`` draws.
    """
    tasks = spec.tasks if isinstance(spec, ChainSpec) else (spec,)
    prims = [p for t in tasks for p in _plan_atomic(t, on_slots, cat)]
    if len(prims) > MAX_PRIMS or not _one_per_base(prims):
        return None
    on = np.zeros(len(cat), bool)
    on[on_slots] = True
    for _ in range(tries):
        pos = _layout(rng, on, cat)
        if pos is not None and _simulate(prims, pos, on, cat):
            break
    else:
        return None
    return dict(on=on, pos=pos, descs=descs, spec=_to_catalogue(spec, on_slots),
                tasks=[_task_row(t, on_slots, cat) for t in tasks], prims=prims,
                text=text(), yaw=rng.uniform(-np.pi, np.pi, len(cat)))  # fmt: skip


def _to_catalogue(spec, on_slots):
    """A spec whose slots index the whole catalogue rather than the on-table subset."""
    if isinstance(spec, ChainSpec):
        return ChainSpec(tuple(_to_catalogue(t, on_slots) for t in spec.tasks))
    return dataclasses.replace(spec, objects=tuple(on_slots[s] for s in spec.objects))


def _stack(rows, cfg, tokenize, k_all) -> Bank:
    n, c, p = len(rows), MAX_CHAIN, MAX_PRIMS
    fam = np.full((n, c), -1, np.int32)
    a, b = np.zeros((n, c), np.int32), np.zeros((n, c), np.int32)
    row = np.full((n, c, 3), -1, np.int32)
    off = np.zeros((n, c, 3), np.float32)
    sign = np.ones((n, c), np.float32)
    kind, pobj, pref = (np.zeros((n, p), np.int32) for _ in range(3))
    poff = np.zeros((n, p, 3), np.float32)
    for i, r in enumerate(rows):
        for j, (f, aa, bb, rr, oo, ss) in enumerate(r["tasks"]):
            fam[i, j], a[i, j], b[i, j], row[i, j], off[i, j], sign[i, j] = f, aa, bb, rr, oo, ss
        for j, (kk, o, rf, of) in enumerate(r["prims"]):
            kind[i, j], pobj[i, j], pref[i, j], poff[i, j] = kk, o, rf, of
    texts = [r["text"] for r in rows]
    tok = tokenize or byte_tokenize
    ids, mask = tok(texts, cfg.instruction_len)
    rgb = np.array([[COLOR_RGB[d.color] for d in r["descs"]] for r in rows], np.float32)
    return Bank(
        on_table=np.stack([r["on"] for r in rows]),
        pos=np.stack([r["pos"] for r in rows]).astype(np.float32),
        yaw=np.stack([r["yaw"] for r in rows]).astype(np.float32),
        rgb=rgb, family=fam, a=a, b=b, row=row, offset=off, row_sign=sign,
        n_tasks=(fam >= 0).sum(1).astype(np.int32),
        plan=Plan(kind, pobj, pref, poff),
        tokens=np.asarray(ids, np.int32), token_mask=np.asarray(mask, np.float32),
        instructions=texts, specs=[r["spec"] for r in rows], scenes=[r["descs"] for r in rows],
    )  # fmt: skip
