"""The task language's vocabulary: styles, synonym tables per word class, per-family
templates, and the seeded draws every generator uses."""

from __future__ import annotations

import dataclasses
import random
from collections.abc import Sequence
from typing import Any

from svm_jax.env.spec import (
    ChainSpec,
    ObjectDesc,
    TaskSpec,
)

Scene = tuple[ObjectDesc, ...]
Spec = TaskSpec | ChainSpec
Rng = Any
"""``random.Random`` or ``numpy.random.Generator``."""

STYLES = ("canonical", "train", "heldout")


class LanguageError(ValueError):
    """Text that cannot be produced or understood; the message names the problem."""


@dataclasses.dataclass(frozen=True)
class Synonyms:
    """One slot's wordings: the canonical one, train paraphrases, held-out paraphrases."""

    canonical: str
    train: tuple[str, ...] = ()
    heldout: tuple[str, ...] = ()

    def options(self, style: str) -> tuple[str, ...]:
        """The wordings ``style`` draws from (train includes the canonical one)."""
        if style == "canonical":
            return (self.canonical,)
        if style == "train":
            return (self.canonical, *self.train)
        if style == "heldout":
            return self.heldout
        raise LanguageError(f"unknown style {style!r}; known: {STYLES}")

    def all(self) -> tuple[str, ...]:
        return (self.canonical, *self.train, *self.heldout)


def _syn(canonical: str, train: str, heldout: str) -> Synonyms:
    """Synonyms from '/'-separated lists."""
    split = lambda s: tuple(w for w in s.split("/") if w)
    return Synonyms(canonical, split(train), split(heldout))


COLOR_WORDS = {
    "red": _syn("red", "crimson", "scarlet"),
    "green": _syn("green", "emerald", "lime"),
    "blue": _syn("blue", "navy", "azure"),
    "yellow": _syn("yellow", "golden", "lemon"),
    "white": _syn("white", "ivory", "snowy"),
    "black": _syn("black", "dark", "ebony"),
    "purple": _syn("purple", "violet", "lilac"),
    "orange": _syn("orange", "amber", "tangerine"),
    "pink": _syn("pink", "rose", "salmon"),
    "cyan": _syn("cyan", "turquoise", "teal"),
}
SHAPE_WORDS = {
    "cube": _syn("cube", "block/box", "cuboid/die"),
    "can": _syn("can", "tin", "canister"),
    "mug": _syn("mug", "cup", "tumbler"),
    "plate": _syn("plate", "dish", "platter"),
    "bowl": _syn("bowl", "basin", "vessel"),
    "spoon": _syn("spoon", "teaspoon", "ladle"),
    "brick": _syn("brick", "slab", "ingot"),
    "bottle": _syn("bottle", "flask", "jar"),
    "ball": _syn("ball", "sphere", "orb"),
}
SIZE_WORDS = {
    "small": _syn("small", "little", "tiny"),
    "medium": _syn("medium", "middle", "midsize"),
    "large": _syn("large", "big", "huge"),
}
CUBE_PLURALS = _syn("cubes", "blocks/boxes", "cuboids/dice")
"""Plural for the generic order_by_size phrasing ("put the blocks in ascending order")."""
RELATION_WORDS = {
    "left": _syn(
        "to the left of", "to the left side of/left of", "on the left of/on the left hand side of"
    ),
    "right": _syn(
        "to the right of",
        "to the right side of/right of",
        "on the right of/on the right hand side of",
    ),
    "behind": _syn("behind", "in back of/to the rear of", "on the far side of/beyond"),
    "front": _syn(
        "in front of", "to the front of/nearer to the robot than", "on the near side of/before"
    ),
}
DISTANCE_FORMS = _syn("{d} cm", "{d} centimeters", "{w} centimetres/{d} centimetres/{w} cm")
"""{d}: the integer in digits, {w}: in words ("twenty one")."""
ORDER_WORDS = {
    "ascending": _syn(
        "in ascending order of size from left to right",
        "in ascending order/from smallest to largest/in increasing order of size",
        "smallest first/with the smallest at the left",
    ),
    "descending": _syn(
        "in descending order of size from left to right",
        "in descending order/from largest to smallest/in decreasing order of size",
        "largest first/with the largest at the left",
    ),
}
CHAIN_JOINERS = Synonyms(
    ", then ", (", and then ", ", after that "), (", next ", ", afterwards ", ", subsequently ")
)
CHAIN_OPENERS = Synonyms("", ("first ",), ("to begin, ",))
"""Put before a paraphrased chain's first task with probability 0.3 (never canonically)."""

_NUMBER_WORDS = (
    "zero one two three four five six seven eight nine ten eleven twelve thirteen fourteen "
    "fifteen sixteen seventeen eighteen nineteen twenty"
).split()
NUMBER_WORDS = {
    n: (_NUMBER_WORDS[n] if n <= 20 else "twenty " + _NUMBER_WORDS[n - 20]) for n in range(1, 30)
} | {30: "thirty"}
_NUMBER_VALUES = {w: n for n, w in NUMBER_WORDS.items()}


@dataclasses.dataclass(frozen=True)
class FamilyLanguage:
    """How one task family is said.

    templates: slots {verb} {prep} {a} {b} {dist} {rel} {objs} {plural} {order}.
    past: the description template (canonical words).
    """

    verbs: Synonyms
    templates: Synonyms
    past: str
    preps: Synonyms | None = None


FAMILY_LANGUAGE = {
    "place_offset": FamilyLanguage(
        verbs=_syn("place", "put/set/move", "position/relocate"),
        templates=Synonyms(
            "{verb} {a} {dist} {rel} {b}",
            ("{dist} {rel} {b}, {verb} {a}", "{verb} {a} so that it is {dist} {rel} {b}"),
            ("grab {a} and {verb} it {dist} {rel} {b}", "{a} should end up {dist} {rel} {b}"),
        ),
        past="moved {a} {dist} {rel} {b}",
    ),
    "stack": FamilyLanguage(
        verbs=_syn("stack", "put/place/set/pile", "balance/rest"),
        preps=_syn("on", "on top of/onto", "atop/upon"),
        templates=Synonyms(
            "{verb} {a} {prep} {b}",
            ("{prep} {b}, {verb} {a}",),
            ("grab {a} and {verb} it {prep} {b}", "using {b} as the base, {verb} {a} {prep} it"),
        ),
        past="stacked {a} on {b}",
    ),
    "inside": FamilyLanguage(
        verbs=_syn("put", "place/drop/set", "deposit/stow"),
        preps=_syn("inside", "into/in", "within/down into"),
        templates=Synonyms(
            "{verb} {a} {prep} {b}",
            ("{prep} {b}, {verb} {a}",),
            ("grab {a} and {verb} it {prep} {b}", "{verb} {a} away {prep} {b}"),
        ),
        past="put {a} inside {b}",
    ),
    "push": FamilyLanguage(
        verbs=_syn("push", "slide/shove", "nudge/scoot"),
        preps=_syn("toward", "towards/in the direction of", "over to/closer to"),
        templates=Synonyms(
            "{verb} {a} {prep} {b}",
            ("{prep} {b}, {verb} {a}",),
            ("{verb} {a} across the table {prep} {b}", "without lifting it, {verb} {a} {prep} {b}"),
        ),
        past="pushed {a} toward {b}",
    ),
    "order_by_size": FamilyLanguage(
        verbs=_syn("line up", "arrange/put/sort", "rank/organize"),
        templates=Synonyms(
            "{verb} {objs} {order}",
            ("{verb} {objs} in a row {order}", "{verb} the {plural} {order}"),
            ("{verb} {objs} by size, {order}", "{verb} the {plural} by size, {order}"),
        ),
        past="lined up {objs} {order}",
    ),
}
"""Family -> verbs, prepositions, instruction templates (per style), description template."""


def synonym_tables() -> dict[str, Synonyms]:
    """Every paraphrase table by name (for tests and documentation)."""
    tables: dict[str, Synonyms] = {}
    for prefix, table in (
        ("colour", COLOR_WORDS),
        ("shape", SHAPE_WORDS),
        ("size", SIZE_WORDS),
        ("relation", RELATION_WORDS),
        ("order", ORDER_WORDS),
    ):
        tables |= {f"{prefix}:{k}": v for k, v in table.items()}
    for fam, lang in FAMILY_LANGUAGE.items():
        tables[f"verb:{fam}"] = lang.verbs
        tables[f"template:{fam}"] = lang.templates
        if lang.preps is not None:
            tables[f"prep:{fam}"] = lang.preps
    tables |= {
        "plural:cube": CUBE_PLURALS,
        "distance": DISTANCE_FORMS,
        "chain_joiner": CHAIN_JOINERS,
        "chain_opener": CHAIN_OPENERS,
    }
    return tables


# --------------------------------------------------------------------------- random draws


def _rng(rng: Rng | None) -> Rng:
    return random.Random(0) if rng is None else rng


def _uniform(rng: Rng) -> float:
    return float(rng.random())


def _randint(rng: Rng, lo: int, hi: int) -> int:
    """Uniform integer in [lo, hi]."""
    if hasattr(rng, "integers"):
        return int(rng.integers(lo, hi + 1))
    return rng.randint(lo, hi)


def _choice(rng: Rng, seq: Sequence[Any]) -> Any:
    if not seq:
        raise LanguageError("nothing to choose from")
    return seq[_randint(rng, 0, len(seq) - 1)]


def _sample(rng: Rng, seq: Sequence[Any], k: int) -> list[Any]:
    pool = list(seq)
    return [pool.pop(_randint(rng, 0, len(pool) - 1)) for _ in range(k)]


def _check_style(style: str) -> None:
    if style not in STYLES:
        raise LanguageError(f"unknown style {style!r}; known: {STYLES}")
