"""Task language: instructions, paraphrases, parsing, descriptions, sampling, corpus."""

from __future__ import annotations

import random
import re

import numpy as np
import pytest

from svm_jax.env import language as L
from svm_jax.env.language import parser
from svm_jax.env.spec import (
    FAMILIES,
    SEEN_COLORS,
    SEEN_SHAPES,
    SIZES,
    UNSEEN_COLORS,
    UNSEEN_SHAPES,
    ChainSpec,
    ObjectDesc,
    TaskSpec,
    validate,
)

COLORS = SEEN_COLORS + UNSEEN_COLORS
SHAPES = SEEN_SHAPES + UNSEEN_SHAPES

SCENE = (
    ObjectDesc("red", "cube", "small"),
    ObjectDesc("blue", "plate"),
    ObjectDesc("red", "cube", "large"),
    ObjectDesc("white", "bowl"),
    ObjectDesc("green", "can"),
    ObjectDesc("yellow", "cube"),
    ObjectDesc("blue", "cube"),
    ObjectDesc("red", "mug"),
)


def random_scene(rng: random.Random) -> tuple[ObjectDesc, ...]:
    """3-7 objects; often 2-3 cubes of distinct sizes and a bowl; twins are kept out."""
    n = rng.randint(3, 7)
    objs = []
    if rng.random() < 0.6:
        objs += [
            ObjectDesc(rng.choice(COLORS), "cube", z) for z in rng.sample(SIZES, rng.randint(2, 3))
        ]
    if rng.random() < 0.5:
        objs.append(ObjectDesc(rng.choice(COLORS), "bowl"))
    while len(objs) < n:
        obj = ObjectDesc(rng.choice(COLORS), rng.choice(SHAPES), rng.choice(SIZES))
        if obj not in objs:
            objs.append(obj)
    rng.shuffle(objs)
    return tuple(objs)


def words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9]+", text.lower())


def training_texts(n: int = 300) -> list[str]:
    """Canonical and train-style instructions over sampled scenes, plus the train corpus."""
    rng = random.Random(7)
    out = L.corpus(styles=("canonical", "train"))
    for _ in range(n):
        scene = random_scene(rng)
        spec = L.sample_spec(scene, rng)
        out += [L.instruction(spec, scene, s, rng) for s in ("canonical", "train")]
    return out


# --------------------------------------------------------------------------- canonical text


@pytest.mark.parametrize(
    "spec, text",
    [
        (
            TaskSpec("place_offset", (5, 1), "left", 5.0),
            "place the yellow cube 5 cm to the left of the blue plate",
        ),
        (TaskSpec("stack", (6, 5)), "stack the blue cube on the yellow cube"),
        (TaskSpec("inside", (4, 3)), "put the green can inside the white bowl"),
        (TaskSpec("push", (5, 7)), "push the yellow cube toward the red mug"),
        (
            TaskSpec("order_by_size", (0, 6, 2)),
            "line up the small red cube, the blue cube and the large red cube "
            "in ascending order of size from left to right",
        ),
        (
            TaskSpec("place_offset", (4, 3), "behind", 12.4),
            "place the green can 12 cm behind the white bowl",
        ),
    ],
)
def test_canonical_instruction_reads_as_specified(spec, text):
    assert L.instruction(spec, SCENE) == text
    assert L.parse(text, SCENE) == dataclass_round(spec)


def dataclass_round(spec: TaskSpec) -> TaskSpec:
    """Distances come back as the integer the text states."""
    if spec.family != "place_offset":
        return spec
    return TaskSpec(spec.family, spec.objects, spec.relation, float(round(spec.distance_cm)))


def test_chain_joins_tasks_with_then():
    chain = ChainSpec(
        (
            TaskSpec("stack", (6, 5)),
            TaskSpec("push", (3, 1)),
            TaskSpec("inside", (4, 3)),
            TaskSpec("push", (7, 1)),
            TaskSpec("place_offset", (0, 1), "front", 7.0),
        )
    )
    text = L.instruction(chain, SCENE)
    assert text == (
        "stack the blue cube on the yellow cube, then push the white bowl toward the blue plate, "
        "then put the green can inside the white bowl, then push the red mug toward the blue "
        "plate, then place the small red cube 7 cm in front of the blue plate"
    )
    assert L.parse(text, SCENE) == chain


def test_generic_order_phrasing_means_all_cubes():
    scene = (ObjectDesc("red", "cube", "small"), ObjectDesc("white", "bowl"))
    scene += (ObjectDesc("blue", "cube", "large"), ObjectDesc("green", "cube", "medium"))
    assert L.parse("Put the blocks in ascending order.", scene) == TaskSpec(
        "order_by_size", (0, 2, 3)
    )
    assert L.parse("rank the cuboids by size, largest first", scene) == TaskSpec(
        "order_by_size", (0, 2, 3), order="descending"
    )
    with pytest.raises(L.LanguageError, match="distinct sizes"):
        L.parse("put the blocks in ascending order", SCENE)


def test_parse_forgives_case_spacing_hyphens_and_period():
    text = "  Place the Red  MUG twenty-one centimetres ON THE LEFT OF the blue plate. "
    assert L.parse(text, SCENE) == TaskSpec("place_offset", (7, 1), "left", 21.0)


# --------------------------------------------------------------------------- paraphrases


def test_paraphrases_keep_meaning_for_hundreds_of_specs():
    rng = random.Random(0)
    gen = np.random.default_rng(0)
    for k in range(400):
        scene = random_scene(rng)
        spec = L.sample_spec(scene, rng)
        for style in L.STYLES:
            r = gen if k % 2 else rng
            text = L.instruction(spec, scene, style, r)
            assert L.parse(text, scene) == spec, (style, text, scene)


def test_paraphrase_is_deterministic_given_rng():
    spec = TaskSpec("place_offset", (5, 1), "right", 9.0)
    for style in ("train", "heldout"):
        a = [L.instruction(spec, SCENE, style, random.Random(3)) for _ in range(2)]
        b = [L.instruction(spec, SCENE, style, np.random.default_rng(3)) for _ in range(2)]
        assert a[0] == a[1] and b[0] == b[1]
    texts = {L.instruction(spec, SCENE, "train", random.Random(s)) for s in range(30)}
    assert len(texts) > 10


def test_heldout_tables_are_disjoint_from_training_tables():
    tables = L.synonym_tables()
    training = {w for syn in tables.values() for w in syn.options("train")}
    for name, syn in tables.items():
        assert syn.heldout, f"{name} has no held-out wording"
        if name != "chain_opener":
            assert syn.train, f"{name} has no train paraphrase"
        assert not set(syn.heldout) & training, name


def heldout_phrases() -> set[str]:
    """Held-out synonyms as plain phrases (templates are checked by matching instead)."""
    out = {"centimetres"} | set(L.NUMBER_WORDS.values())
    for name, syn in L.synonym_tables().items():
        if name.startswith("template") or name == "distance":
            continue
        out |= {" ".join(words(w)) for w in syn.heldout}
    return out


def test_heldout_vocabulary_never_appears_in_training_text():
    texts = [" " + " ".join(words(t)) + " " for t in training_texts()]
    for phrase in heldout_phrases():
        hits = [t for t in texts if f" {phrase} " in t]
        assert not hits, (phrase, hits[:3])


def test_heldout_templates_never_match_training_text():
    for text in training_texts(150):
        for text_part in re.split(r", (?:then|and then|after that) ", parser._normalize(text)):
            styles = {style for _, style, _, _ in parser._strict_matches(text_part)}
            assert "heldout" not in styles, text_part


def test_heldout_style_uses_heldout_templates():
    rng = random.Random(5)
    for _ in range(100):
        scene = random_scene(rng)
        spec = L.sample_spec(scene, rng)
        text = parser._normalize(L.instruction(spec, scene, "heldout", rng))
        assert "heldout" in {style for _, style, _, _ in parser._strict_matches(text)}, text


# --------------------------------------------------------------------------- refer


def test_refer_adds_size_only_when_needed():
    assert L.refer(0, SCENE) == "the small red cube"
    assert L.refer(2, SCENE) == "the large red cube"
    assert L.refer(5, SCENE) == "the yellow cube"
    assert L.refer(7, SCENE) == "the red mug"  # a red mug is not a red cube
    assert L.refer(1, SCENE) == "the blue plate"


def test_refer_raises_when_even_size_is_ambiguous():
    scene = (ObjectDesc("red", "cube"), ObjectDesc("red", "cube"), ObjectDesc("blue", "bowl"))
    with pytest.raises(L.LanguageError, match="cannot be told apart"):
        L.refer(0, scene)
    assert L.refer(2, scene) == "the blue bowl"


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "text, message",
    [
        ("place the magenta cube 5 cm to the left of the blue plate", "unknown colour 'magenta'"),
        ("stack the red mug on the blue pyramid", "unknown shape 'pyramid'"),
        ("place the red mug 5 cm diagonal to the blue plate", "unknown relation 'diagonal to'"),
        ("stack the red mug beside the blue plate", "unknown relation 'beside'"),
        ("place the red mug 5 furlongs to the left of the blue plate", "unknown distance unit"),
        ("stack the purple cube on the blue plate", "no purple cube in the scene"),
        ("put the violet box inside the white bowl", "no purple cube in the scene"),
        ("push the red cube toward the blue plate", "'the red cube' is ambiguous"),
        ("stack the green can on the red mug", "cannot stack on a mug"),
        ("dance with the robot", "cannot parse instruction 'dance with the robot'"),
    ],
)
def test_bad_input_errors_name_the_problem(text, message):
    with pytest.raises(L.LanguageError, match=re.escape(message)):
        L.parse(text, SCENE)


def test_chain_error_names_the_task():
    text = "stack the blue cube on the yellow cube, then push the teal ball toward the bowl"
    with pytest.raises(L.LanguageError, match="chain task 2: unknown|chain task 2: no cyan ball"):
        L.parse(text, SCENE)


# --------------------------------------------------------------------------- sampling


def test_every_sampled_spec_validates():
    rng = random.Random(1)
    seen = set()
    for _ in range(500):
        scene = random_scene(rng)
        spec = L.sample_spec(scene, rng)
        validate(spec, scene)
        seen.add(spec.family)
        if spec.family == "place_offset":
            assert spec.distance_cm in {float(d) for d in range(5, 16)}
        if spec.family == "order_by_size":
            assert list(spec.objects) == sorted(spec.objects)
    assert seen == set(FAMILIES)


def test_sampled_specs_never_name_an_indistinguishable_object():
    twins = (ObjectDesc("red", "cube"), ObjectDesc("red", "cube"))
    scene = twins + (ObjectDesc("blue", "bowl"), ObjectDesc("green", "can"))
    rng = random.Random(8)
    for _ in range(50):
        spec = L.sample_spec(scene, rng)
        assert not {0, 1} & set(spec.objects), spec
        assert L.parse(L.instruction(spec, scene, "train", rng), scene) == spec


def test_sample_spec_keeps_to_requested_families():
    rng = np.random.default_rng(2)
    for fam in FAMILIES:
        spec = L.sample_spec(SCENE, rng, families=(fam,))
        assert spec.family == fam
    with pytest.raises(L.LanguageError, match="no task"):
        L.sample_spec((ObjectDesc("red", "plate"),), rng)


def replay_chain(chain: ChainSpec) -> None:
    """Independent feasibility check: nothing inside a bowl is reused, no loaded base moves."""
    inside: set[int] = set()
    on: dict[int, int] = {}
    for t in chain.tasks:
        movers = t.objects if t.family == "order_by_size" else t.objects[:1]
        assert not inside & set(t.objects), t
        for m in movers:
            assert m not in on.values(), f"{t} moves a base that bears an object"
            on.pop(m, None)
        if t.family == "stack":
            assert t.objects[1] not in on.values(), t
            on[t.objects[0]] = t.objects[1]
        if t.family == "inside":
            inside.add(t.objects[0])


def test_chains_have_5_to_10_feasible_tasks_and_parse_back():
    rng = random.Random(3)
    lengths = set()
    for _ in range(60):
        scene = random_scene(rng)
        chain = L.sample_chain(scene, rng)
        lengths.add(len(chain.tasks))
        assert 5 <= len(chain.tasks) <= 10
        validate(chain, scene)
        replay_chain(chain)
        assert all(a != b for a, b in zip(chain.tasks, chain.tasks[1:], strict=False))
        for style in L.STYLES:
            text = L.instruction(chain, scene, style, rng)
            assert L.parse(text, scene) == chain, text
    assert min(lengths) <= 6 and max(lengths) >= 9


def test_chain_sampling_never_paints_itself_into_a_corner():
    # putting the ball into a bowl would leave one push only, repeated forever
    scene = (ObjectDesc("blue", "bowl"), ObjectDesc("purple", "bowl"), ObjectDesc("orange", "ball"))
    rng = random.Random(9)
    for _ in range(30):
        chain = L.sample_chain(scene, rng, n_min=10, n_max=10)
        assert len(chain.tasks) == 10
        replay_chain(chain)


# --------------------------------------------------------------------------- descriptions


def test_description_says_what_was_done_in_past_tense():
    assert (
        L.description(TaskSpec("place_offset", (5, 1), "left", 5.0), SCENE)
        == "moved the yellow cube 5 cm to the left of the blue plate"
    )
    assert (
        L.description(TaskSpec("stack", (6, 5)), SCENE)
        == "stacked the blue cube on the yellow cube"
    )
    assert (
        L.description(TaskSpec("push", (5, 7)), SCENE)
        == "pushed the yellow cube toward the red mug"
    )
    assert (
        L.description(TaskSpec("inside", (4, 3)), SCENE, "failure")
        == "failed to put the green can inside the white bowl"
    )
    chain = ChainSpec(
        (TaskSpec("stack", (6, 5)), TaskSpec("inside", (4, 3)), TaskSpec("push", (7, 1)))
    )
    assert L.description(chain, SCENE, 1) == (
        "stacked the blue cube on the yellow cube, "
        "then failed to put the green can inside the white bowl"
    )


def test_describe_motion_counts_primitives():
    assert L.describe_motion(["move-left"] * 4 + ["stay"] * 3) == "moved left then stopped"
    assert (
        L.describe_motion(["move-down"] * 3 + ["pick", "place"], obj="the red cube")
        == "moved down then picked up the red cube and dropped it"
    )
    assert (
        L.describe_motion(["move-up"] + ["rotate-right"] * 9)
        == "moved up a little then rotated right a lot"
    )
    assert L.describe_motion(["stay"] * 4) == "stayed still"
    long = ["move-left", "move-up"] * 10 + ["pick"] + ["move-right"] * 5 + ["place"]
    assert L.describe_motion(long).count(",") <= 5
    with pytest.raises(L.LanguageError, match="fly"):
        L.describe_motion(["fly"])


# --------------------------------------------------------------------------- corpus


def test_corpus_covers_every_word_of_generated_text():
    rng = random.Random(4)
    vocab = {w for s in L.corpus() for w in words(s)}
    for _ in range(200):
        scene = random_scene(rng)
        spec = L.sample_spec(scene, rng) if rng.random() < 0.8 else L.sample_chain(scene, rng)
        texts = [L.instruction(spec, scene, style, rng) for style in L.STYLES]
        texts.append(L.description(spec, scene))
        texts.append(L.describe_motion(rng.choices(L.MOTION_PRIMITIVES, k=rng.randint(0, 30))))
        for text in texts:
            assert set(words(text)) <= vocab, (text, set(words(text)) - vocab)


def test_corpus_stays_a_few_thousand_strings():
    rng = random.Random(6)
    scenes = [random_scene(rng) for _ in range(50)]
    plain, with_scenes = L.corpus(), L.corpus(scenes)
    assert len(plain) == len(set(plain)) and len(plain) < len(with_scenes) < 5000
    assert L.corpus() == plain  # deterministic
