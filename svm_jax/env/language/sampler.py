"""Sampling feasible task specs and long-horizon chains for a scene."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from svm_jax.env.language.generate import _referable
from svm_jax.env.language.vocabulary import LanguageError, Rng, Scene, _choice, _randint, _sample
from svm_jax.env.spec import (
    CONTAINER_SHAPES,
    FAMILIES,
    GRASPABLE_SHAPES,
    ORDERS,
    RELATIONS,
    STACKABLE_BASES,
    ChainSpec,
    TaskSpec,
    can_stack,
)

# --------------------------------------------------------------------------- sampling


@dataclasses.dataclass
class _World:
    """Symbolic state of a chain: what is inside a bowl, what bears another object."""

    inside: set[int] = dataclasses.field(default_factory=set)
    base_of: dict[int, int] = dataclasses.field(default_factory=dict)
    contents: dict[int, int] = dataclasses.field(default_factory=dict)

    def covered(self, s: int) -> bool:
        return s in self.base_of.values()

    def usable(self, s: int) -> bool:
        return s not in self.inside

    def movable(self, s: int) -> bool:
        return self.usable(s) and not self.covered(s) and not self.contents.get(s)

    def apply(self, spec: TaskSpec) -> None:
        movers = spec.objects if spec.family == "order_by_size" else spec.objects[:1]
        for s in movers:
            self.base_of.pop(s, None)
        if spec.family == "stack":
            self.base_of[spec.objects[0]] = spec.objects[1]
        if spec.family == "inside":
            self.inside.add(spec.objects[0])
            self.contents[spec.objects[1]] = self.contents.get(spec.objects[1], 0) + 1

    def after(self, spec: TaskSpec) -> _World:
        world = _World(set(self.inside), dict(self.base_of), dict(self.contents))
        world.apply(spec)
        return world


_BOWL_CAPACITY = 2
_CONSTRAINING = ("stack", "inside")
"""Families whose effect freezes objects; the others only ever free them."""


def _live(scene: Scene, world: _World, ok: list[int], families: Sequence[str]) -> bool:
    """Whether a chain can always go on with a task unlike the last one.

    place_offset (new relation / distance each time) or two distinct pushes can
    alternate forever, since neither freezes anything. Without either family in
    ``families`` no guarantee is attempted.
    """
    if "place_offset" not in families and "push" not in families:
        return True
    if "place_offset" in families and _pair_candidates("place_offset", scene, world, ok):
        return True
    return "push" in families and len(_pair_candidates("push", scene, world, ok)) >= 2


def _pair_candidates(
    family: str,
    scene: Scene,
    world: _World,
    ok: list[int],
    live_families: Sequence[str] | None = None,
) -> list[tuple]:
    """(mover, reference) pairs for ``family``; with ``live_families``, only those
    after which the chain stays ``_live``."""

    def base_ok(b: int) -> bool:
        shape = scene[b].shape
        if family == "stack":
            return shape in STACKABLE_BASES and not world.covered(b)
        if family == "inside":
            return shape in CONTAINER_SHAPES and world.contents.get(b, 0) < _BOWL_CAPACITY
        return True

    movers = [a for a in ok if world.movable(a)]
    if family != "push":
        movers = [a for a in movers if scene[a].shape in GRASPABLE_SHAPES]
    pairs = [(a, b) for a in movers for b in ok if b != a and world.usable(b) and base_ok(b)]
    if family == "stack":
        pairs = [(a, b) for a, b in pairs if can_stack(scene[a].shape, scene[b].shape)]
    if live_families is not None and family in _CONSTRAINING:
        pairs = [
            p for p in pairs if _live(scene, world.after(TaskSpec(family, p)), ok, live_families)
        ]
    return pairs


def _order_groups(scene: Scene, world: _World, ok: list[int]) -> dict[str, list[int]]:
    groups: dict[str, list[int]] = {}
    for s in ok:
        if scene[s].shape == "cube" and world.movable(s):
            groups.setdefault(scene[s].size, []).append(s)
    return groups


def _draw(
    family: str, pairs: list[tuple], scene: Scene, world: _World, ok: list[int], rng: Rng
) -> TaskSpec:
    if family == "order_by_size":
        groups = _order_groups(scene, world, ok)
        k = _randint(rng, 2, min(3, len(groups)))
        sizes = _sample(rng, sorted(groups), k)
        objects = tuple(sorted(_choice(rng, groups[z]) for z in sizes))
        return TaskSpec(family, objects, order=_choice(rng, ORDERS))
    objects = _choice(rng, pairs)
    if family == "place_offset":
        return TaskSpec(
            family, objects, _choice(rng, sorted(RELATIONS)), float(_randint(rng, 5, 15))
        )
    return TaskSpec(family, objects)


def _sample_in(
    scene: Scene, rng: Rng, families: Sequence[str], world: _World, chain: bool = False
) -> TaskSpec | None:
    """One task feasible in ``world``; in a chain, stack/inside only if it stays live."""
    ok = _referable(scene)
    options = {}
    for fam in families:
        if fam == "order_by_size":
            if len(_order_groups(scene, world, ok)) >= 2:
                options[fam] = []
        else:
            pairs = _pair_candidates(fam, scene, world, ok, families if chain else None)
            if pairs:
                options[fam] = pairs
    if not options:
        return None
    fam = _choice(rng, list(options))
    return _draw(fam, options[fam], scene, world, ok, rng)


def sample_spec(scene: Scene, rng: Rng, families: Sequence[str] = FAMILIES) -> TaskSpec:
    """A random valid TaskSpec for ``scene``: a family among ``families`` that the
    scene allows, then uniform objects (only ones ``refer`` can name); place_offset
    distances are integers 5-15 cm; order_by_size cubes come in slot order.
    """
    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        raise LanguageError(f"unknown task family {unknown}; known: {FAMILIES}")
    spec = _sample_in(scene, rng, families, _World())
    if spec is None:
        raise LanguageError(f"no task of {tuple(families)} is possible in scene {scene}")
    return spec


def sample_chain(
    scene: Scene, rng: Rng, n_min: int = 5, n_max: int = 10, families: Sequence[str] = FAMILIES
) -> ChainSpec:
    """A random feasible chain of n_min..n_max tasks.

    Tasks are drawn one by one against a symbolic world: an object inside a bowl
    is never used again, an object that bears another is never moved (nor stacked
    on twice), a bowl holds at most two objects and is not moved once filled, and
    no task repeats the one before it. A stack or inside step is taken only if
    place_offset or two distinct pushes stay possible after it, so a chain never
    paints itself into a corner.
    """
    if not 1 <= n_min <= n_max:
        raise LanguageError(f"need 1 <= n_min <= n_max, got {n_min}, {n_max}")
    n = _randint(rng, n_min, n_max)
    for _ in range(20):
        world, tasks = _World(), []
        while len(tasks) < n:
            spec = _sample_in(scene, rng, families, world, chain=True)
            for _ in range(10):
                if spec is None or not tasks or spec != tasks[-1]:
                    break
                spec = _sample_in(scene, rng, families, world, chain=True)
            if spec is None or (tasks and spec == tasks[-1]):
                break
            world.apply(spec)
            tasks.append(spec)
        if len(tasks) == n:
            return ChainSpec(tuple(tasks))
    raise LanguageError(f"could not sample a feasible chain of {n} tasks in scene {scene}")
