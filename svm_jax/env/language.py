"""Task language: instructions, paraphrases, descriptions and a parser for task specs.

Everything here is host-side Python over the vocabulary of ``svm_jax.env.spec``.

Instructions
    ``instruction(spec, scene, style, rng)`` renders a ``TaskSpec`` or ``ChainSpec``.
    ``style="canonical"`` is one fixed sentence per spec::

        place_offset   place the red cube 5 cm to the left of the blue plate
        stack          stack the red cube on the blue cube
        inside         put the green can inside the white bowl
        push           push the yellow cube toward the red mug
        order_by_size  line up the red cube, the blue cube and the green cube
                       in ascending order of size from left to right
        chain          <task 1>, then <task 2>, then ... (5-10 tasks)

    Objects are named by ``refer``: "the <colour> <shape>", with the size word
    put in front ("the small red cube") only when colour and shape alone do not
    pick out one object of the scene. Distances are rendered as integer cm.

Paraphrases
    ``style="train"`` draws every slot (template, verb, preposition, relation,
    distance form, colour, shape, size, order phrase, chain joiner) uniformly
    from the canonical choice plus the *train* synonyms of the tables below;
    ``style="heldout"`` draws only from the *held-out* synonyms and templates,
    which never occur in canonical or train text (``tests/test_language.py``
    checks this). Every table is a ``Synonyms(canonical, train, heldout)``:

    ===============  ==================================  =================================
    slot             train (besides the canonical word)  held-out
    ===============  ==================================  =================================
    colours          red->crimson, green->emerald,       scarlet, lime, azure, lemon,
                     blue->navy, yellow->golden,         snowy, ebony, lilac, tangerine,
                     white->ivory, black->dark,          salmon, teal
                     purple->violet, orange->amber,
                     pink->rose, cyan->turquoise
    shapes           cube->block/box, can->tin,          cuboid/die, canister, tumbler,
                     mug->cup, plate->dish, bowl->basin, platter, vessel, ladle, ingot,
                     spoon->teaspoon, brick->slab,       jar, orb
                     bottle->flask, ball->sphere
    sizes            small->little, medium->middle,      tiny, midsize, huge
                     large->big
    relations        to the left side of / left of,      on the left of / on the left hand
                     (same for right), in back of /      side of, on the far side of /
                     to the rear of, to the front of /   beyond, on the near side of /
                     nearer to the robot than            before
    distances        "5 centimeters"                     "five centimetres", "5 centimetres",
                                                         "five cm"
    verbs            place->put/set/move, stack->put/    position/relocate, balance/rest,
                     place/set/pile, put->place/drop/    deposit/stow, nudge/scoot,
                     set, push->slide/shove, line up->   rank/organize
                     arrange/put/sort
    chain joiners    ", and then ", ", after that "      ", next ", ", afterwards ",
                                                         ", subsequently "
    ===============  ==================================  =================================

    The template sets (``FAMILY_LANGUAGE``) add reordered clauses in train
    ("5 cm to the left of the blue plate, place the red cube", "on top of the
    blue cube, stack the red cube") and new frames in held-out ("grab the red
    cube and set it ...", "the red cube should end up ...", "using the blue
    cube as the base, ...", "without lifting it, ...", "... by size, smallest
    first"). order_by_size over every cube of the scene may also be said
    generically: "put the blocks in ascending order" (train), "rank the
    cuboids by size, smallest first" (held-out). Paraphrases may drop the
    colour of an object whose shape is unique in the scene ("the bowl") or add
    a size that is not needed. All text is lower case without a final period.
    Paraphrasing is deterministic given ``rng`` (``random.Random`` or a numpy
    ``Generator``); ``rng=None`` means ``random.Random(0)``.

Parsing
    ``parse(text, scene)`` inverts all three styles (case, hyphens, extra
    spaces and a final period are forgiven) and raises ``LanguageError`` naming
    the problem: an unknown colour, shape, relation, verb or distance word, an
    object the scene lacks ("no purple cube in the scene"), an ambiguous one,
    or the quoted instruction when nothing fits.

Descriptions
    ``description(spec, scene, outcome)`` is the past-tense target text of the
    trajectory summarizer ("moved the red cube 5 cm to the left of the blue
    plate", "stacked the red cube on the blue cube"); ``describe_motion``
    describes a trajectory that did something else from its symbolic primitives
    (``MOTION_PRIMITIVES``): "picked up the red cube and dropped it", "moved
    left then stopped".

Sampling and the tokenizer corpus
    ``sample_spec`` / ``sample_chain`` draw specs that ``spec.validate`` accepts
    (chains stay feasible step by step); ``corpus`` lists every word the
    tokenizer must know (a few thousand strings).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import random
import re
from collections.abc import Iterable, Sequence
from typing import Any

from svm_jax.env.spec import (
    CONTAINER_SHAPES,
    FAMILIES,
    GRASPABLE_SHAPES,
    ORDERS,
    RELATIONS,
    SIZES,
    STACKABLE_BASES,
    ChainSpec,
    ObjectDesc,
    SpecError,
    TaskSpec,
    can_stack,
    validate,
)

__all__ = [
    "CHAIN_JOINERS",
    "CHAIN_OPENERS",
    "COLOR_WORDS",
    "CUBE_PLURALS",
    "DISTANCE_FORMS",
    "FAMILY_LANGUAGE",
    "MOTION_PRIMITIVES",
    "ORDER_WORDS",
    "RELATION_WORDS",
    "SHAPE_WORDS",
    "SIZE_WORDS",
    "STYLES",
    "FamilyLanguage",
    "LanguageError",
    "Synonyms",
    "corpus",
    "describe_motion",
    "description",
    "instruction",
    "parse",
    "refer",
    "sample_chain",
    "sample_spec",
    "synonym_tables",
]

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


# --------------------------------------------------------------------------- referring


def _needs_size(slot: int, scene: Scene) -> bool:
    """True when colour + shape do not single out ``slot``; raise if size does not either."""
    if not 0 <= slot < len(scene):
        raise LanguageError(f"object slot {slot} not in scene of {len(scene)} objects")
    obj = scene[slot]
    same = [i for i, o in enumerate(scene) if (o.color, o.shape) == (obj.color, obj.shape)]
    if len(same) == 1:
        return False
    twins = [i for i in same if i != slot and scene[i].size == obj.size]
    if twins:
        raise LanguageError(
            f"slot {slot} ({obj.size} {obj.color} {obj.shape}) cannot be told apart from "
            f"slot(s) {twins}: same size, colour and shape"
        )
    return True


def _referable(scene: Scene) -> list[int]:
    out = []
    for i in range(len(scene)):
        try:
            _needs_size(i, scene)
        except LanguageError:
            continue
        out.append(i)
    return out


def refer(slot: int, scene: Scene, style: str = "canonical", rng: Rng | None = None) -> str:
    """A referring expression for ``scene[slot]``: "the red cube", "the small red cube".

    The size word is added only when colour and shape are ambiguous in the scene;
    raises LanguageError when even size does not disambiguate. Paraphrase styles
    draw synonyms, may drop the colour of a shape unique in the scene and may add
    an unneeded size.
    """
    _check_style(style)
    need_size = _needs_size(slot, scene)
    obj = scene[slot]
    use_color, use_size = True, need_size
    if style != "canonical":
        rng = _rng(rng)
        shape_unique = sum(o.shape == obj.shape for o in scene) == 1
        if shape_unique and _uniform(rng) < 0.15:
            use_color = False
        if not need_size and _uniform(rng) < 0.1:
            use_size = True
    words = ["the"]
    if use_size:
        words.append(_pick(SIZE_WORDS[obj.size], style, rng))
    if use_color:
        words.append(_pick(COLOR_WORDS[obj.color], style, rng))
    words.append(_pick(SHAPE_WORDS[obj.shape], style, rng))
    return " ".join(words)


def _pick(syn: Synonyms, style: str, rng: Rng | None) -> str:
    opts = syn.options(style)
    return opts[0] if style == "canonical" else _choice(rng, opts)


def _objs_text(nps: Sequence[str]) -> str:
    return ", ".join(nps[:-1]) + " and " + nps[-1]


# --------------------------------------------------------------------------- instructions


def _distance_text(distance_cm: float, form: str) -> str:
    d = max(1, min(30, int(round(distance_cm))))
    return form.format(d=d, w=NUMBER_WORDS[d])


def _is_all_cubes(spec: TaskSpec, scene: Scene) -> bool:
    """order_by_size over exactly all cubes of the scene, in slot order: "the blocks"."""
    cubes = tuple(i for i, o in enumerate(scene) if o.shape == "cube")
    return spec.family == "order_by_size" and spec.objects == cubes


def _atomic_instruction(spec: TaskSpec, scene: Scene, style: str, rng: Rng | None) -> str:
    lang = FAMILY_LANGUAGE[spec.family]
    templates = lang.templates.options(style)
    if not _is_all_cubes(spec, scene):
        templates = tuple(t for t in templates if "{plural}" not in t)
    template = templates[0] if style == "canonical" else _choice(rng, templates)
    fills = {"verb": _pick(lang.verbs, style, rng)}
    if lang.preps is not None:
        fills["prep"] = _pick(lang.preps, style, rng)
    if spec.family == "place_offset":
        fills["rel"] = _pick(RELATION_WORDS[spec.relation], style, rng)
        fills["dist"] = _distance_text(spec.distance_cm, _pick(DISTANCE_FORMS, style, rng))
    if spec.family == "order_by_size":
        fills["order"] = _pick(ORDER_WORDS[spec.order], style, rng)
        if "{plural}" in template:
            fills["plural"] = _pick(CUBE_PLURALS, style, rng)
        else:
            fills["objs"] = _objs_text([refer(s, scene, style, rng) for s in spec.objects])
    else:
        fills["a"] = refer(spec.objects[0], scene, style, rng)
        fills["b"] = refer(spec.objects[1], scene, style, rng)
    return template.format(**fills)


def instruction(spec: Spec, scene: Scene, style: str = "canonical", rng: Rng | None = None) -> str:
    """The instruction for ``spec`` in ``scene``.

    style: "canonical" (one fixed sentence), "train" or "heldout" paraphrases
    (see the module docstring); deterministic given ``rng``. A ChainSpec's tasks
    are joined with ", then " (or a paraphrased joiner).
    """
    _check_style(style)
    validate(spec, scene)
    rng = None if style == "canonical" else _rng(rng)
    if isinstance(spec, TaskSpec):
        return _atomic_instruction(spec, scene, style, rng)
    parts = [_atomic_instruction(t, scene, style, rng) for t in spec.tasks]
    if style == "canonical":
        return CHAIN_JOINERS.canonical.join(parts)
    text = parts[0]
    for part in parts[1:]:
        text += _choice(rng, CHAIN_JOINERS.options(style)) + part
    if _uniform(rng) < 0.3:
        text = _choice(rng, [o for o in CHAIN_OPENERS.options(style) if o]) + text
    return text


# --------------------------------------------------------------------------- descriptions


def _past(spec: TaskSpec, scene: Scene) -> str:
    lang = FAMILY_LANGUAGE[spec.family]
    fills: dict[str, str] = {}
    if spec.family == "place_offset":
        fills["rel"] = RELATION_WORDS[spec.relation].canonical
        fills["dist"] = _distance_text(spec.distance_cm, DISTANCE_FORMS.canonical)
    if spec.family == "order_by_size":
        fills["order"] = ORDER_WORDS[spec.order].canonical
        fills["objs"] = _objs_text([refer(s, scene) for s in spec.objects])
    else:
        fills["a"], fills["b"] = refer(spec.objects[0], scene), refer(spec.objects[1], scene)
    return lang.past.format(**fills)


def description(spec: Spec, scene: Scene, outcome: str | int | None = None) -> str:
    """Past-tense text of what a trajectory did, the target text of the summarizer.

    outcome: None or "success": the spec was done ("stacked the red cube on the
    blue cube"); "failure": "failed to stack the red cube on the blue cube"; for a
    ChainSpec an int k = tasks completed ("stacked ..., then failed to push ...").
    """
    validate(spec, scene)
    if outcome not in (None, "success", "failure") and not (
        isinstance(spec, ChainSpec) and isinstance(outcome, int)
    ):
        raise LanguageError(f"unknown outcome {outcome!r}; known: None, 'success', 'failure', int")
    tasks = spec.tasks if isinstance(spec, ChainSpec) else (spec,)
    done = len(tasks) if outcome in (None, "success") else 0 if outcome == "failure" else outcome
    if not 0 <= done <= len(tasks):
        raise LanguageError(f"outcome {outcome} outside 0..{len(tasks)} tasks")
    parts = [_past(t, scene) for t in tasks[:done]]
    if done < len(tasks):
        parts.append("failed to " + _atomic_instruction(tasks[done], scene, "canonical", None))
    return CHAIN_JOINERS.canonical.join(parts)


MOTION_PRIMITIVES = (
    "move-left",
    "move-right",
    "move-forward",
    "move-back",
    "move-up",
    "move-down",
    "rotate-left",
    "rotate-right",
    "pick",
    "place",
    "stay",
)
"""Symbolic action primitives (the quantizer's vocabulary) that describe_motion reads."""


def _runs(symbols: Iterable[str]) -> list[list[Any]]:
    runs: list[list[Any]] = []
    for s in symbols:
        if runs and runs[-1][0] == s:
            runs[-1][1] += 1
        else:
            runs.append([s, 1])
    return runs


def _motion_phrase(sym: str, count: int) -> str:
    verb, direction = sym.split("-")
    phrase = f"{'moved' if verb == 'move' else 'rotated'} {direction}"
    if count <= 2:
        return phrase + " a little"
    return phrase + " a lot" if count >= 8 else phrase


def describe_motion(symbols: Sequence[str], obj: str | None = None, max_phrases: int = 6) -> str:
    """A short past-tense text of a primitive sequence: "moved left then stopped".

    symbols: [T] items of MOTION_PRIMITIVES. Repeats are counted into one phrase
    ("moved left a little" for <= 2 steps, "a lot" for >= 8); stays shorter than
    3 steps are ignored, a final stay reads "stopped"; the shortest movement runs
    are dropped until at most ``max_phrases`` phrases remain (pick/place kept).
    obj names what a pick lifts ("picked up the red cube and dropped it").
    """
    unknown = sorted({s for s in symbols if s not in MOTION_PRIMITIVES})
    if unknown:
        raise LanguageError(f"unknown motion primitive(s) {unknown}; known: {MOTION_PRIMITIVES}")
    runs = _runs(symbols)
    if not runs:
        return "did nothing"
    stopped = runs[-1][0] == "stay"
    runs = _runs(itertools.chain.from_iterable([s] * c for s, c in runs if s != "stay" or c >= 3))
    if runs and runs[-1][0] == "stay":
        runs.pop()
    while len(runs) + stopped > max_phrases:
        movable = [k for k, (s, _) in enumerate(runs) if s not in ("pick", "place")]
        if not movable:
            break
        k = min(movable, key=lambda k: (runs[k][1], k))
        runs = _runs(
            itertools.chain.from_iterable([s] * c for j, (s, c) in enumerate(runs) if j != k)
        )
    phrases, holding, k = [], False, 0
    while k < len(runs):
        sym, count = runs[k]
        if sym == "pick" and not holding:
            name = obj or "an object"
            if k + 1 < len(runs) and runs[k + 1][0] == "place":
                phrases.append(f"picked up {name} and dropped it")
                k += 1
            else:
                phrases.append(f"picked up {name}")
                holding = True
        elif sym == "place":
            phrases.append("put it down" if holding else "opened the gripper")
            holding = False
        elif sym == "stay":
            phrases.append("paused")
        elif sym != "pick":
            phrases.append(_motion_phrase(sym, count))
        k += 1
    if stopped:
        phrases.append("stopped")
    if not phrases or phrases == ["stopped"]:
        return "stayed still"
    if len(phrases) == 1:
        return phrases[0]
    return ", ".join(phrases[:-1]) + " then " + phrases[-1]


# --------------------------------------------------------------------------- parsing

_SLOT_RE = re.compile(r"(\{\w+\})")


def _lexicon(table: dict[str, Synonyms]) -> dict[str, str]:
    """word -> canonical key, over all styles."""
    return {w: key for key, syn in table.items() for w in syn.all()}


_COLOR_LEX = _lexicon(COLOR_WORDS)
_SHAPE_LEX = _lexicon(SHAPE_WORDS)
_SIZE_LEX = _lexicon(SIZE_WORDS)
_RELATION_LEX = _lexicon(RELATION_WORDS)
_ORDER_LEX = _lexicon(ORDER_WORDS)
_UNITS = ("cm", "centimeter", "centimeters", "centimetre", "centimetres")


def _alt(words: Iterable[str]) -> str:
    return "(?:" + "|".join(re.escape(w) for w in sorted(set(words), key=len, reverse=True)) + ")"


_NP = f"the (?:{_alt(_SIZE_LEX)} )?(?:{_alt(_COLOR_LEX)} )?{_alt(_SHAPE_LEX)}"
_NUM = rf"(?:\d+(?:\.\d+)?|{_alt(_NUMBER_VALUES)})"
_STRICT = {
    "rel": _alt(_RELATION_LEX),
    "dist": f"{_NUM} {_alt(_UNITS)}",
    "a": _NP,
    "b": _NP,
    "objs": f"{_NP}(?:, {_NP})*,? and {_NP}",
    "plural": _alt(CUBE_PLURALS.all()),
    "order": _alt(_ORDER_LEX),
}
_GENERIC = {
    "verb": r"[a-z]+",
    "prep": r"[a-z]+(?: [a-z]+)*?",
    "rel": r"[a-z]+(?: [a-z]+)*?",
    "dist": r"[a-z0-9.]+ [a-z]+",
    "a": r"the(?: [a-z]+){1,3}",
    "b": r"the(?: [a-z]+){1,3}",
    "objs": r"the [a-z ,]+?",
    "plural": r"[a-z]+",
    "order": r"[a-z]+(?: [a-z]+)*?",
}


def _templates() -> list[tuple[str, str, str]]:
    """(family, style, template) for every template."""
    return [
        (fam, style, t)
        for fam, lang in FAMILY_LANGUAGE.items()
        for style in STYLES
        for t in lang.templates.options(style)
        if style == "canonical" or t != lang.templates.canonical
    ]


@functools.cache
def _template_regex(
    family: str, template: str, generic: frozenset[str] = frozenset()
) -> re.Pattern:
    lang = FAMILY_LANGUAGE[family]
    strict = _STRICT | {"verb": _alt(lang.verbs.all())}
    if lang.preps is not None:
        strict["prep"] = _alt(lang.preps.all())
    out = []
    for piece in _SLOT_RE.split(template):
        if _SLOT_RE.fullmatch(piece):
            name = piece[1:-1]
            out.append(f"(?P<{name}>{_GENERIC[name] if name in generic else strict[name]})")
        else:
            out.append(re.escape(piece))
    return re.compile("".join(out))


def _slots(template: str) -> list[str]:
    return [p[1:-1] for p in _SLOT_RE.findall(template)]


def _normalize(text: str) -> str:
    t = text.lower().replace("-", " ")
    t = re.sub(r"\s*,\s*", ", ", t)
    t = re.sub(r"\s+", " ", t).strip()
    return re.sub(r"[.!]+$", "", t).strip()


def _np_key(np: str) -> tuple[str | None, str | None, str]:
    """'the small crimson block' -> ('small', 'red', 'cube') for a strictly matched NP."""
    words = np.split()[1:]
    size = color = None
    for w in words[:-1]:
        if w in _SIZE_LEX:
            size = _SIZE_LEX[w]
        else:
            color = _COLOR_LEX[w]
    return size, color, _SHAPE_LEX[words[-1]]


def _resolve(np: str, scene: Scene) -> int:
    size, color, shape = _np_key(np)
    hits = [
        i
        for i, o in enumerate(scene)
        if o.shape == shape and color in (None, o.color) and size in (None, o.size)
    ]
    name = " ".join(w for w in (size, color, shape) if w)
    if not hits:
        raise LanguageError(f"no {name} in the scene (from {np!r})")
    if len(hits) > 1:
        found = ", ".join(f"{scene[i].size} {scene[i].color} {scene[i].shape}" for i in hits)
        raise LanguageError(
            f"{np!r} is ambiguous: {len(hits)} objects match ({found}); name the size"
        )
    return hits[0]


def _distance_value(text: str) -> float:
    num = text.rsplit(" ", 1)[0]
    return float(_NUMBER_VALUES[num]) if num in _NUMBER_VALUES else float(num)


def _spec_from_match(family: str, m: re.Match, scene: Scene) -> TaskSpec:
    g = m.groupdict()
    if family == "order_by_size":
        order = _ORDER_LEX[g["order"]]
        if g.get("plural"):
            cubes = tuple(i for i, o in enumerate(scene) if o.shape == "cube")
            sizes = {scene[i].size for i in cubes}
            if not 2 <= len(cubes) <= 3 or len(sizes) != len(cubes):
                raise LanguageError(
                    f"'the {g['plural']}' needs 2 or 3 cubes of distinct sizes in the scene, "
                    f"found {len(cubes)} cube(s) of sizes {sorted(sizes)}"
                )
            return TaskSpec("order_by_size", cubes, order=order)
        nps = re.split(r",? and |, ", g["objs"])
        return TaskSpec("order_by_size", tuple(_resolve(np, scene) for np in nps), order=order)
    objects = (_resolve(g["a"], scene), _resolve(g["b"], scene))
    if family == "place_offset":
        return TaskSpec(family, objects, _RELATION_LEX[g["rel"]], _distance_value(g["dist"]))
    return TaskSpec(family, objects)


def _strict_matches(text: str) -> list[tuple[str, str, str, re.Match]]:
    """(family, style, template, match) of every template that fits normalized ``text``."""
    out = []
    for fam, style, template in _templates():
        m = _template_regex(fam, template).fullmatch(text)
        if m:
            out.append((fam, style, template, m))
    return out


def _np_problems(np: str) -> list[str]:
    words = np.split()[1:]
    if not words:
        return [f"no object named in {np!r}"]
    problems = []
    if words[-1] not in _SHAPE_LEX:
        problems.append(f"unknown shape {words[-1]!r}")
    for k, w in enumerate(words[:-1]):
        if w not in _SIZE_LEX and w not in _COLOR_LEX:
            kind = "colour" if k == len(words) - 2 else "word"
            problems.append(f"unknown {kind} {w!r}")
    return problems


def _slot_problems(family: str, name: str, value: str) -> list[str]:
    lang = FAMILY_LANGUAGE[family]
    if name in ("a", "b"):
        return _np_problems(value)
    if name == "objs":
        return [p for np in re.split(r",? and |, ", value) for p in _np_problems(np)]
    if name == "verb" and value not in lang.verbs.all():
        return [f"unknown verb {value!r} for {family}"]
    if name == "prep" and value not in lang.preps.all():
        return [f"unknown relation {value!r} for {family} (e.g. {lang.preps.canonical!r})"]
    if name == "rel" and value not in _RELATION_LEX:
        canon = sorted(s.canonical for s in RELATION_WORDS.values())
        return [f"unknown relation {value!r}; known e.g. {canon}"]
    if name == "order" and value not in _ORDER_LEX:
        return [f"unknown order {value!r}"]
    if name == "plural" and value not in CUBE_PLURALS.all():
        return [f"unknown shape {value!r}"]
    if name == "dist":
        num, unit = value.rsplit(" ", 1)
        problems = [] if re.fullmatch(_NUM, num) else [f"unknown distance {num!r}"]
        return problems + ([] if unit in _UNITS else [f"unknown distance unit {unit!r}"])
    return []


def _diagnose(text: str) -> LanguageError:
    """Why no template fits: relax as few slots as possible and name what is unknown."""
    for n_generic in range(1, 6):
        for fam, _, template in _templates():
            for generic in itertools.combinations(_slots(template), n_generic):
                m = _template_regex(fam, template, frozenset(generic)).fullmatch(text)
                if not m:
                    continue
                problems = [p for g in generic for p in _slot_problems(fam, g, m[g])]
                if problems:
                    return LanguageError(f"{'; '.join(problems)} in {text!r}")
    return LanguageError(f"cannot parse instruction {text!r}")


def _parse_atomic(text: str, scene: Scene) -> TaskSpec:
    matches = _strict_matches(text)
    if not matches:
        raise _diagnose(text)
    specs, errors = [], []
    for fam, _, _, m in matches:
        try:
            spec = _spec_from_match(fam, m, scene)
            validate(spec, scene)
        except (LanguageError, SpecError) as e:
            errors.append(str(e))
            continue
        if spec not in specs:
            specs.append(spec)
    if not specs:
        raise LanguageError(errors[0])
    if len(specs) > 1:
        raise LanguageError(f"instruction {text!r} is ambiguous: {specs}")
    return specs[0]


_JOINER_RE = re.compile(
    "(?:" + "|".join(re.escape(j) for j in CHAIN_JOINERS.all()) + "| (?:and )?then )"
)
_OPENER_RE = re.compile("^" + _alt(o for o in CHAIN_OPENERS.all() if o))


def parse(text: str, scene: Scene) -> Spec:
    """Parse a canonical or paraphrased instruction back into its spec.

    A text with chain joiners (", then ", ...) gives a ChainSpec, else a TaskSpec;
    distances come back as the float of the stated integer. Raises LanguageError
    naming an unknown colour / shape / relation / verb / distance, an object the
    scene lacks or cannot single out, or quoting the instruction if nothing fits.
    """
    norm = _normalize(text)
    if not norm:
        raise LanguageError(f"cannot parse empty instruction {text!r}")
    parts = _JOINER_RE.split(_OPENER_RE.sub("", norm))
    if len(parts) == 1:
        return _parse_atomic(parts[0], scene)
    tasks = []
    for i, part in enumerate(parts):
        try:
            tasks.append(_parse_atomic(part, scene))
        except LanguageError as e:
            raise LanguageError(f"chain task {i + 1}: {e}") from None
    return ChainSpec(tuple(tasks))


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


# --------------------------------------------------------------------------- corpus


def _vocab_words(table: dict[str, Synonyms], style: str) -> list[str]:
    return [w for syn in table.values() for w in syn.options(style)]


def _sweep(family: str, template: str, style: str) -> list[str]:
    """Strings of one template that use every option of every slot at least once."""
    lang = FAMILY_LANGUAGE[family]
    colors, shapes = _vocab_words(COLOR_WORDS, style), _vocab_words(SHAPE_WORDS, style)
    sizes = [None, *_vocab_words(SIZE_WORDS, style)]
    slot_opts = {
        "verb": lang.verbs.options(style),
        "prep": lang.preps.options(style) if lang.preps else ("",),
        "rel": _vocab_words(RELATION_WORDS, style),
        "dist": DISTANCE_FORMS.options(style),
        "plural": CUBE_PLURALS.options(style),
        "order": _vocab_words(ORDER_WORDS, style),
    }
    n = max(len(colors), len(shapes), len(sizes), *map(len, slot_opts.values()))

    def np(i: int) -> str:
        size = sizes[i % len(sizes)]
        return " ".join(
            w for w in ("the", size, colors[i % len(colors)], shapes[i % len(shapes)]) if w
        )

    out = []
    for i in range(n):
        fills = {k: v[i % len(v)] for k, v in slot_opts.items()}
        fills["dist"] = _distance_text(5 + i % 11, fills["dist"])
        fills |= {"a": np(i), "b": np(i + 3), "objs": _objs_text([np(i + 1), np(i + 5), np(i + 7)])}
        out.append(template.format(**fills))
    return out


def _corpus_core(styles: Sequence[str]) -> list[str]:
    out: list[str] = []
    for style in styles:
        for fam, lang in FAMILY_LANGUAGE.items():
            for template in lang.templates.options(style):
                out += _sweep(fam, template, style)
        place = FAMILY_LANGUAGE["place_offset"].templates.options(style)[0]
        for form in DISTANCE_FORMS.options(style):
            for d in range(1, 31):
                out.append(
                    place.format(
                        verb=FAMILY_LANGUAGE["place_offset"].verbs.options(style)[0],
                        a="the red cube",
                        b="the blue plate",
                        rel=RELATION_WORDS["left"].options(style)[0],
                        dist=_distance_text(d, form),
                    )
                )
        atoms = _sweep("stack", FAMILY_LANGUAGE["stack"].templates.options(style)[0], style)
        for k, joiner in enumerate(CHAIN_JOINERS.options(style)):
            for opener in CHAIN_OPENERS.options(style):
                out.append(opener + joiner.join(atoms[k : k + 3]))
    return out


def _corpus_descriptions() -> list[str]:
    colors, shapes = list(COLOR_WORDS), list(SHAPE_WORDS)
    out = []
    for i in range(max(len(colors), len(shapes))):
        scene = (
            ObjectDesc(colors[i % len(colors)], shapes[i % len(shapes)], SIZES[i % 3]),
            ObjectDesc(colors[(i + 1) % len(colors)], "cube", SIZES[(i + 1) % 3]),
            ObjectDesc(colors[(i + 2) % len(colors)], "cube", SIZES[(i + 2) % 3]),
            ObjectDesc(colors[(i + 3) % len(colors)], "bowl"),
            ObjectDesc(colors[i % len(colors)], shapes[i % len(shapes)], SIZES[(i + 1) % 3]),
        )
        specs = [
            TaskSpec("place_offset", (1, 0), sorted(RELATIONS)[i % 4], float(5 + i % 11)),
            TaskSpec("stack", (2, 1)),
            TaskSpec("inside", (1, 3)),
            TaskSpec("push", (0, 3)),
            TaskSpec("order_by_size", (1, 2), order=ORDERS[i % 2]),
        ]
        out += [description(s, scene) for s in specs]
        out += [description(s, scene, "failure") for s in specs]
    return out


def _corpus_motions() -> list[str]:
    out = ["did nothing", describe_motion(["stay"] * 5)]
    moves = [p for p in MOTION_PRIMITIVES if "-" in p]
    for p in moves:
        out += [describe_motion([p] * c) for c in (1, 4, 9)]
    out.append(describe_motion(["move-down", "pick", "place", "move-up", "stay", "stay", "stay"]))
    out.append(describe_motion(["pick", "move-up", "stay", "stay", "stay", "move-left", "place"]))
    out.append(describe_motion(["place", "move-left"], obj="the red cube"))
    out.append(describe_motion(["move-left", "pick", "move-right", "stay"], obj="the red cube"))
    return out


def corpus(
    scenes: Sequence[Scene] | None = None,
    *,
    styles: Sequence[str] = STYLES,
    seed: int = 0,
    specs_per_scene: int = 2,
) -> list[str]:
    """Every string a tokenizer must cover, deduplicated, in a fixed order.

    All templates of ``styles`` with every synonym filled over the whole colour /
    shape / size / relation / distance vocabulary, chains with every joiner,
    descriptions and motion descriptions; for each of ``scenes`` also instructions
    (every style) and descriptions of ``specs_per_scene`` sampled specs and one
    chain. Pass ``styles=("canonical", "train")`` to keep held-out paraphrases out
    of a text encoder's training text. About 700 strings without scenes.
    """
    for style in styles:
        _check_style(style)
    out = _corpus_core(styles) + _corpus_descriptions() + _corpus_motions()
    rng = random.Random(seed)
    for scene in scenes or ():
        try:
            specs: list[Spec] = [sample_spec(scene, rng) for _ in range(specs_per_scene)]
            specs.append(sample_chain(scene, rng))
        except LanguageError:
            continue
        for spec in specs:
            out += [instruction(spec, scene, style, rng) for style in styles]
            out.append(description(spec, scene))
    return list(dict.fromkeys(out))
