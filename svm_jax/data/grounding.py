"""Grounding instructions: more (instruction, named objects) pairs for the demonstrations'
own scenes, so the object pointers learn the words, not the layouts.

A demonstration pairs each scene with one instruction, so 64-128 of them name only
64-128 (object, words) pairs, and the pointers memorise them: on a push run they pick
the spec's objects on 99.5 % of its training steps and on 61 % of steps of
expert episodes on new layouts (``research/vla_fit.py --heldout``, BUILD_NOTES).
For every episode this draws ``per_episode`` further tasks of the same family on the
same table (other objects, ``language.sample_spec``), phrased as the bank phrases
them; pretraining scores the pointers on them at a few frames of each window
(``pretrain.bc_loss``). The actions are untouched: only the pointers see these.
"""

from __future__ import annotations

import random

import numpy as np

from svm_jax.data.demos import POINTED
from svm_jax.env import language
from svm_jax.env.spec import ObjectDesc


def instructions(
    meta: dict, per_episode: int, seed: int, style: str = "canonical"
) -> tuple[list[str], np.ndarray]:
    """(texts [N * per_episode], objects [N, per_episode, 2] int32): for each episode of a
    demonstration set's ``meta`` (``demos.load``), ``per_episode`` tasks of its family
    (a pointed one; any of ``POINTED`` the scene allows for other families) on its
    on-table objects, their instructions in ``style`` and the catalogue slots of their
    (A, B); -1 where a scene allows none. Deterministic in ``seed``."""
    rng = random.Random(seed)
    texts, objects = [], np.full((len(meta["scenes"]), per_episode, 2), -1, np.int32)
    for e, (descs, on, fam) in enumerate(
        zip(meta["scenes"], meta["on_table"], meta["families"], strict=True)
    ):
        slots = [k for k, v in enumerate(on) if v]
        sub = tuple(ObjectDesc(**descs[k]) for k in slots)
        fams = (fam,) if fam in POINTED else POINTED
        for m in range(per_episode):
            try:
                spec = language.sample_spec(sub, rng, families=fams)
                texts.append(language.instruction(spec, sub, style=style, rng=rng))
                objects[e, m] = [slots[s] for s in spec.objects[:2]]
            except language.LanguageError:
                texts.append(meta["instructions"][e])  # no other task here: never scored
    return texts, objects
