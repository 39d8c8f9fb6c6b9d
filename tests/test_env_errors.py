"""Bad input to the env raises an error that names the problem (nothing is compiled)."""

from __future__ import annotations

import dataclasses

import pytest

from svm_jax.config import EnvConfig
from svm_jax.env import bank, language, scene, spec, tabletop
from svm_jax.env.spec import ChainSpec, ObjectDesc, SpecError, TaskSpec

SCENE = (
    ObjectDesc("red", "cube", "small"),
    ObjectDesc("blue", "cube", "large"),
    ObjectDesc("green", "mug"),
    ObjectDesc("white", "plate", "large"),
    ObjectDesc("yellow", "bowl", "large"),
    ObjectDesc("black", "spoon", "small"),
)


def test_make_unknown_split_names_it_and_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown split 'bogus'.*long_horizon.*seen.*unseen"):
        tabletop.make("bogus")


def test_make_unknown_override_names_the_field():
    with pytest.raises(ValueError, match=r"unknown EnvConfig field\(s\) \['substepz'\]"):
        tabletop.make("seen", substepz=4)


def test_make_unknown_preset_names_it():
    with pytest.raises(ValueError, match=r"unknown preset 'huge'"):
        tabletop.make("seen", preset="huge")


def test_make_unknown_obs_mode_names_it():
    with pytest.raises(ValueError, match=r"obs_mode='pixels'; known: full, state"):
        tabletop.make("seen", obs_mode="pixels", task_bank_size=2)


@pytest.mark.parametrize(
    ("task", "message"),
    [
        (TaskSpec("juggle", (0, 1)), r"unknown task family 'juggle'"),
        (TaskSpec("stack", (0, 7)), r"object slot 7 not in scene of 6 objects"),
        (TaskSpec("stack", (0, -1)), r"object slot -1 not in scene"),
        (TaskSpec("stack", (0, 0)), r"object slots repeat"),
        (TaskSpec("stack", (0,)), r"stack needs 2 objects, got 1"),
        (TaskSpec("stack", (0, 2)), r"cannot stack on a mug"),
        (TaskSpec("stack", (5, 1)), r"a spoon overhangs a cube; it lies only on \('plate',\)"),
        (TaskSpec("inside", (0, 3)), r"a plate is not a container"),
        (TaskSpec("stack", (4, 1)), r"a bowl cannot be picked up"),
        (TaskSpec("place_offset", (0, 1), "above", 5.0), r"unknown relation 'above'"),
        (TaskSpec("place_offset", (0, 1), "left", 0.0), r"distance_cm must be in \(0, 30\]"),
        (TaskSpec("order_by_size", (0, 2)), r"order_by_size orders cubes.*mug"),
        (TaskSpec("order_by_size", (0, 1), order="sideways"), r"unknown order 'sideways'"),
    ],
)
def test_validate_names_the_problem(task, message):
    with pytest.raises(SpecError, match=message):
        spec.validate(task, SCENE)


def test_validate_chain_names_the_bad_task():
    chain = ChainSpec((TaskSpec("stack", (0, 1)), TaskSpec("stack", (1, 2))))
    with pytest.raises(SpecError, match=r"chain task 1: stack: cannot stack on a mug"):
        spec.validate(chain, SCENE)
    with pytest.raises(SpecError, match=r"chain has no tasks"):
        spec.validate(ChainSpec(()), SCENE)


@pytest.mark.parametrize(
    ("obj", "message"),
    [
        ({"family": "stack"}, r"lacks field 'objects'"),
        ({"objects": [0, 1]}, r"lacks field 'family'"),
        ({"family": "stack", "objects": [0, 1], "colour": "red"}, r"unknown .*\['colour'\]"),
        ({"family": "stack", "objects": 3}, r"'objects' must be a list"),
        ({"chain": {"family": "stack"}}, r"'chain' must be a list"),
        ({"chain": [{"family": "stack", "objects": [0, 1], "dist": 1}]}, r"\['dist'\]"),
        ([1, 2], r"must be a JSON object, got list"),
    ],
)
def test_spec_from_json_names_missing_and_unknown_fields(obj, message):
    with pytest.raises(SpecError, match=message):
        spec.spec_from_json(obj)


def test_spec_json_round_trips():
    chain = ChainSpec((TaskSpec("place_offset", (0, 1), "left", 5.0), TaskSpec("stack", (0, 1))))
    assert spec.spec_from_json(chain.to_json()) == chain


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("stack the purple cube on the blue cube", r"no purple cube in the scene"),
        ("put the red cube inside the black bowl", r"no black bowl in the scene"),
        ("stack the red cube on the blue spoon", r"no blue spoon in the scene"),
        ("stack the magenta cube on the blue cube", r"unknown colour 'magenta'"),
        ("place the red cube 5 cm above the blue cube", r"unknown relation 'above'"),
        ("", r"empty instruction"),
    ],
)
def test_parse_names_the_unknown_word_or_missing_object(text, message):
    with pytest.raises(language.LanguageError, match=message):
        language.parse(text, SCENE)


def test_parse_chain_names_the_bad_task():
    text = "stack the red cube on the blue cube, then stack the red cube on the pink mug"
    with pytest.raises(language.LanguageError, match=r"chain task 2: no pink mug"):
        language.parse(text, SCENE)


def test_missing_panda_xml_names_the_path():
    with pytest.raises(FileNotFoundError, match=r"panda_xml.*'/no/such\.xml'"):
        scene.build_model(EnvConfig(panda_xml="/no/such.xml"), "seen")


def test_model_and_catalogue_mismatch_names_both_sizes():
    with pytest.raises(ValueError, match=r"max_objects=5 but the 'seen' catalogue has 8"):
        scene.build_model(EnvConfig(max_objects=5), "seen")
    with pytest.raises(ValueError, match=r"unknown split 'kitchen'"):
        scene.catalogue("kitchen")


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("distractors", "lots", r"distractors='lots'; known: \['high', 'medium', 'none'\]"),
        ("paraphrase", "poetic", r"paraphrase='poetic'; known: canonical, train, heldout"),
    ],
)
def test_sample_bank_names_unknown_levels(field, value, message):
    cfg = dataclasses.replace(EnvConfig(), **{field: value})
    with pytest.raises(ValueError, match=message):
        bank.sample_bank(cfg, "seen", 4, seed=0)


def test_object_desc_names_unknown_colour_shape_size():
    with pytest.raises(ValueError, match=r"unknown colour 'mauve'"):
        ObjectDesc("mauve", "cube")
    with pytest.raises(ValueError, match=r"unknown shape 'teapot'"):
        ObjectDesc("red", "teapot")
    with pytest.raises(ValueError, match=r"unknown size 'huge'"):
        ObjectDesc("red", "cube", "huge")


def test_validate_lets_a_spoon_lie_on_a_plate():
    spec.validate(TaskSpec("stack", (5, 3)), SCENE)  # no error: the plate holds it flat
