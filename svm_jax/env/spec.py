"""Task specifications and the object vocabulary shared by the world and its language.

Frame convention (the robot's view): the Panda base stands at the world origin
facing +x; the table top spans x in [0.25, 0.75], y in [-0.3, 0.3]. "left of"
is +y, "right of" is -y, "behind" (farther from the robot) is +x and "in front
of" (nearer the robot) is -x.

A ``TaskSpec`` names objects by slot index into the episode's scene (a tuple of
``ObjectDesc``); ``ChainSpec`` strings 5-10 atomic specs together. Both have a
JSON form (``to_json`` / ``spec_from_json``) used by ``--instructions`` files.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

FAMILIES = ("place_offset", "stack", "inside", "push", "order_by_size")
"""Atomic task families; the index is the family id used in arrays."""

RELATIONS = {
    "left": (0.0, 1.0, 0.0),
    "right": (0.0, -1.0, 0.0),
    "behind": (1.0, 0.0, 0.0),
    "front": (-1.0, 0.0, 0.0),
}
"""Relation word -> unit direction in the world frame."""

ORDERS = ("ascending", "descending")
"""order_by_size: ascending = smallest on the left (+y) to largest on the right."""

SEEN_COLORS = ("red", "green", "blue", "yellow", "white", "black")
UNSEEN_COLORS = ("purple", "orange", "pink", "cyan")
COLOR_RGB = {
    "red": (0.85, 0.12, 0.10),
    "green": (0.15, 0.70, 0.20),
    "blue": (0.12, 0.25, 0.85),
    "yellow": (0.92, 0.85, 0.15),
    "white": (0.95, 0.95, 0.95),
    "black": (0.08, 0.08, 0.08),
    "purple": (0.55, 0.20, 0.70),
    "orange": (0.95, 0.50, 0.10),
    "pink": (0.95, 0.55, 0.70),
    "cyan": (0.15, 0.80, 0.85),
}

SIZES = ("small", "medium", "large")

SEEN_SHAPES = ("cube", "can", "mug", "plate", "bowl", "spoon")
UNSEEN_SHAPES = ("brick", "bottle", "ball")
GRASPABLE_SHAPES = ("cube", "can", "mug", "spoon", "brick", "bottle", "ball")
"""Shapes the gripper can carry; plates and bowls are references only."""
CONTAINER_SHAPES = ("bowl",)
STACKABLE_BASES = ("cube", "brick", "plate")
"""Shapes with a flat top that another object can be stacked on."""
LIES_ONLY_ON = {"spoon": ("plate",)}
"""Long objects overhang a small base and topple: they are stacked on these only."""


def can_stack(mover: str, base: str) -> bool:
    """Whether an object of shape ``mover`` can be stacked on one of shape ``base``."""
    return base in STACKABLE_BASES and base in LIES_ONLY_ON.get(mover, STACKABLE_BASES)


@dataclasses.dataclass(frozen=True)
class ObjectDesc:
    """One object of a scene as language sees it."""

    color: str
    shape: str
    size: str = "medium"

    def __post_init__(self) -> None:
        if self.color not in COLOR_RGB:
            raise ValueError(f"unknown colour {self.color!r}; known: {sorted(COLOR_RGB)}")
        if self.shape not in SEEN_SHAPES + UNSEEN_SHAPES:
            raise ValueError(f"unknown shape {self.shape!r}; known: {SEEN_SHAPES + UNSEEN_SHAPES}")
        if self.size not in SIZES:
            raise ValueError(f"unknown size {self.size!r}; known: {SIZES}")


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """One atomic task.

    objects: slot indices. place_offset / stack / push: (A, B) = (moved,
    reference); inside: (A, bowl); order_by_size: 2 or 3 cube slots, any order.
    relation / distance_cm: only for place_offset. order: only for order_by_size.
    """

    family: str
    objects: tuple[int, ...]
    relation: str = ""
    distance_cm: float = 0.0
    order: str = "ascending"

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self) | {"objects": list(self.objects)}


@dataclasses.dataclass(frozen=True)
class ChainSpec:
    """A long-horizon task: atomic tasks done in order."""

    tasks: tuple[TaskSpec, ...]

    def to_json(self) -> dict[str, Any]:
        return {"chain": [t.to_json() for t in self.tasks]}


class SpecError(ValueError):
    """A malformed task spec or one that the scene cannot satisfy."""


def validate(spec: TaskSpec | ChainSpec, scene: tuple[ObjectDesc, ...]) -> None:
    """Raise SpecError naming the first problem of ``spec`` in ``scene``."""
    if isinstance(spec, ChainSpec):
        if not spec.tasks:
            raise SpecError("chain has no tasks")
        for i, t in enumerate(spec.tasks):
            try:
                validate(t, scene)
            except SpecError as e:
                raise SpecError(f"chain task {i}: {e}") from None
        return
    if spec.family not in FAMILIES:
        raise SpecError(f"unknown task family {spec.family!r}; known: {FAMILIES}")
    n = len(scene)
    for s in spec.objects:
        if not isinstance(s, int) or not 0 <= s < n:
            raise SpecError(f"object slot {s!r} not in scene of {n} objects")
    if len(set(spec.objects)) != len(spec.objects):
        raise SpecError(f"object slots repeat: {spec.objects}")
    shapes = [scene[s].shape for s in spec.objects]
    want = 2 if spec.family != "order_by_size" else None
    if want is not None and len(spec.objects) != want:
        raise SpecError(f"{spec.family} needs {want} objects, got {len(spec.objects)}")
    if spec.family == "order_by_size":
        if not 2 <= len(spec.objects) <= 3:
            raise SpecError(f"order_by_size needs 2 or 3 objects, got {len(spec.objects)}")
        if any(sh != "cube" for sh in shapes):
            raise SpecError(f"order_by_size orders cubes, got {shapes}")
        if len({scene[s].size for s in spec.objects}) != len(spec.objects):
            raise SpecError("order_by_size needs cubes of distinct sizes")
        if spec.order not in ORDERS:
            raise SpecError(f"unknown order {spec.order!r}; known: {ORDERS}")
        return
    if shapes[0] not in GRASPABLE_SHAPES and spec.family != "push":
        raise SpecError(f"{spec.family}: a {shapes[0]} cannot be picked up")
    if spec.family == "place_offset":
        if spec.relation not in RELATIONS:
            raise SpecError(f"unknown relation {spec.relation!r}; known: {sorted(RELATIONS)}")
        if not 0.0 < spec.distance_cm <= 30.0:
            raise SpecError(f"distance_cm must be in (0, 30], got {spec.distance_cm}")
    if spec.family == "stack" and shapes[1] not in STACKABLE_BASES:
        raise SpecError(f"stack: cannot stack on a {shapes[1]}")
    if spec.family == "stack" and not can_stack(shapes[0], shapes[1]):
        raise SpecError(
            f"stack: a {shapes[0]} overhangs a {shapes[1]}; it lies only on {LIES_ONLY_ON[shapes[0]]}"
        )
    if spec.family == "inside" and shapes[1] not in CONTAINER_SHAPES:
        raise SpecError(f"inside: a {shapes[1]} is not a container")


def spec_from_json(obj: dict[str, Any]) -> TaskSpec | ChainSpec:
    """Inverse of ``to_json``; raises SpecError naming a missing or unknown field."""
    if not isinstance(obj, dict):
        raise SpecError(f"task spec must be a JSON object, got {type(obj).__name__}")
    if "chain" in obj:
        if not isinstance(obj["chain"], list):
            raise SpecError("'chain' must be a list of task specs")
        return ChainSpec(tuple(_atomic_from_json(t) for t in obj["chain"]))
    return _atomic_from_json(obj)


def _atomic_from_json(obj: Any) -> TaskSpec:
    if not isinstance(obj, dict):
        raise SpecError(f"task spec must be a JSON object, got {type(obj).__name__}")
    fields = {f.name for f in dataclasses.fields(TaskSpec)}
    unknown = set(obj) - fields
    if unknown:
        raise SpecError(f"unknown task spec field(s) {sorted(unknown)}; known: {sorted(fields)}")
    for req in ("family", "objects"):
        if req not in obj:
            raise SpecError(f"task spec lacks field {req!r}")
    if not isinstance(obj["objects"], list):
        raise SpecError("'objects' must be a list of slot indices")
    return TaskSpec(**(obj | {"objects": tuple(obj["objects"])}))


def dumps(spec: TaskSpec | ChainSpec) -> str:
    return json.dumps(spec.to_json())
