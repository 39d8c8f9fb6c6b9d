"""PhaseCheckpoints: items that are single arrays (CoT-RL's step counter) save and restore."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from svm_jax.checkpoint import PhaseCheckpoints


def test_a_scalar_item_beside_a_pytree_saves_and_restores_as_latest_and_best(tmp_path):
    """orbax's StandardSave rejects a bare array; the CoT-RL phase's train state holds one
    (its step), and saving it stopped the README's train command at its last CoT-RL step."""
    tree = {"params": {"w": jnp.arange(6.0).reshape(2, 3)}, "step": jnp.asarray(4, jnp.int32)}
    assert PhaseCheckpoints(tmp_path).save(4, tree, {"step": 4}, score=1.0)
    target = {"params": {"w": jnp.zeros((2, 3))}, "step": jnp.asarray(0, jnp.int32)}
    for which in ("latest", "best"):
        out, meta = PhaseCheckpoints(tmp_path).restore(target, which)
        assert int(out["step"]) == 4 and meta["step"] == 4
        np.testing.assert_array_equal(out["params"]["w"], tree["params"]["w"])
    only, _ = PhaseCheckpoints(tmp_path).restore({"step": jnp.asarray(0, jnp.int32)})
    assert int(only["step"]) == 4
