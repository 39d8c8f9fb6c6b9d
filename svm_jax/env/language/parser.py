"""The parser: an instruction back to its task spec, with errors that name the problem."""

from __future__ import annotations

import functools
import itertools
import re
from collections.abc import Iterable

from svm_jax.env.language.vocabulary import (
    _NUMBER_VALUES,
    CHAIN_JOINERS,
    CHAIN_OPENERS,
    COLOR_WORDS,
    CUBE_PLURALS,
    FAMILY_LANGUAGE,
    ORDER_WORDS,
    RELATION_WORDS,
    SHAPE_WORDS,
    SIZE_WORDS,
    STYLES,
    LanguageError,
    Scene,
    Spec,
    Synonyms,
)
from svm_jax.env.spec import (
    ChainSpec,
    SpecError,
    TaskSpec,
    validate,
)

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
