"""agent.ensemble_step: executing action chunks open loop and by temporal ensembling."""

import jax.numpy as jnp
import numpy as np

from svm_jax import agent


def test_ensemble_step_open_loop_and_temporal_ensembling():
    h = 3
    chunks = [np.random.default_rng(i).uniform(-1, 1, (h, 7)).astype(np.float32) for i in range(5)]
    carry = agent.ensemble_carry(h)
    for t, ch in enumerate(chunks):  # open loop: chunk 0 for steps 0-2, chunk 3 for 3-5
        act, carry = agent.ensemble_step(jnp.asarray(ch), carry, -1.0)
        np.testing.assert_allclose(act, chunks[3 * (t // 3)][t % 3], rtol=1e-6)
    carry, m = agent.ensemble_carry(h), 0.5
    for t, ch in enumerate(chunks):  # the chunks made at steps t - h + 1 .. t, older heavier
        act, carry = agent.ensemble_step(jnp.asarray(ch), carry, m)
        made = range(max(0, t - h + 1), t + 1)
        w = np.array([np.exp(m * (t - s)) for s in made])
        want = sum(wi * chunks[s][t - s] for wi, s in zip(w, made, strict=True)) / w.sum()
        np.testing.assert_allclose(act, want, rtol=1e-5)
    assert agent.ensemble_carry(1) == ()
