"""Text from task specs: referring expressions, instructions, past-tense descriptions
and motion descriptions of action symbols."""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence
from typing import Any

from svm_jax.env.language.vocabulary import (
    CHAIN_JOINERS,
    CHAIN_OPENERS,
    COLOR_WORDS,
    CUBE_PLURALS,
    DISTANCE_FORMS,
    FAMILY_LANGUAGE,
    NUMBER_WORDS,
    ORDER_WORDS,
    RELATION_WORDS,
    SHAPE_WORDS,
    SIZE_WORDS,
    LanguageError,
    Rng,
    Scene,
    Spec,
    Synonyms,
    _check_style,
    _choice,
    _rng,
    _uniform,
)
from svm_jax.env.spec import (
    ChainSpec,
    TaskSpec,
    validate,
)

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
