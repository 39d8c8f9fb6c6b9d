"""Hand-written tasks (evaluate --instructions): the example file loads; bad lines are named."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from svm_jax.config import get_preset
from svm_jax.env import handwritten as hw
from svm_jax.env import tasks

EXAMPLE = Path(__file__).parent.parent / "examples" / "tasks.jsonl"
CFG = get_preset("tiny").env


def test_example_file_becomes_a_bank_with_its_instructions_and_specs():
    bank = hw.bank_from_file(CFG, "seen", EXAMPLE)
    lines = [json.loads(x) for x in EXAMPLE.read_text().splitlines() if x.strip()]
    assert bank.instructions == [x["instruction"] for x in lines]
    assert [s.family for s in bank.specs] == [x["spec"]["family"] for x in lines]
    for i, x in enumerate(lines):  # every scene object is on the table, in its colour
        on = np.flatnonzero(bank.on_table[i])
        assert len(on) == len(x["scene"])
        assert sorted(bank.scenes[i][k].color for k in on) == sorted(o["color"] for o in x["scene"])
        # the spec's objects are the scene's, moved to catalogue slots
        named = [x["scene"][j] for j in x["spec"]["objects"]]
        got = [bank.scenes[i][k] for k in bank.specs[i].objects]
        assert [(o.color, o.shape) for o in got] == [(o["color"], o["shape"]) for o in named]
    assert np.all(bank.family[:, 0] == [tasks.FAMILY_ID[x["spec"]["family"]] for x in lines])


@pytest.mark.parametrize(
    "line, message",
    [
        ("{not json", "not JSON"),
        ('{"scene": [], "spec": {}}', "missing key"),
        ('{"scene": [{"color": "mauve", "shape": "cube"}], "spec": {"family": "stack", "objects": [0, 0]}, "instruction": "x"}', "mauve"),
        ('{"scene": [{"color": "red", "shape": "cube", "size": "large"}, {"color": "blue", "shape": "cube"}, {"color": "red", "shape": "bottle", "size": "large"}], "spec": {"family": "stack", "objects": [1, 0]}, "instruction": "x"}', "no free catalogue slot"),
    ],
)  # fmt: skip
def test_bad_lines_are_named(tmp_path, line, message):
    f = tmp_path / "tasks.jsonl"
    f.write_text(EXAMPLE.read_text().splitlines()[0] + "\n" + line + "\n")
    with pytest.raises(hw.TaskFileError, match=message) as e:
        hw.bank_from_file(CFG, "seen", f)
    assert ":2:" in str(e.value)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(hw.TaskFileError, match="no such file"):
        hw.bank_from_file(CFG, "seen", tmp_path / "nope.jsonl")
