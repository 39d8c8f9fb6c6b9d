"""The text corpus a tokenizer is trained on: every template, word and description."""

from __future__ import annotations

import random
from collections.abc import Sequence

from svm_jax.env.language.generate import (
    MOTION_PRIMITIVES,
    _distance_text,
    _objs_text,
    describe_motion,
    description,
    instruction,
)
from svm_jax.env.language.sampler import sample_chain, sample_spec
from svm_jax.env.language.vocabulary import (
    CHAIN_JOINERS,
    CHAIN_OPENERS,
    COLOR_WORDS,
    CUBE_PLURALS,
    DISTANCE_FORMS,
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
    _check_style,
)
from svm_jax.env.spec import (
    ORDERS,
    RELATIONS,
    SIZES,
    ObjectDesc,
    TaskSpec,
)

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
