"""brax's own PPO trainer runs on the environment unchanged (obs_mode="state")."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest


@pytest.mark.slow
def test_brax_ppo_trains_on_the_state_observation():
    path = Path(__file__).parents[1] / "research" / "brax_ppo_state.py"
    spec = importlib.util.spec_from_file_location("brax_ppo_state", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    _, params, metrics = mod.run(timesteps=800, envs=4, episode_length=20, num_evals=2)
    assert "eval/episode_reward" in metrics
    assert math.isfinite(float(metrics["eval/episode_reward"]))
    assert params is not None
