"""Baseline: brax's own PPO trainer on the tabletop's state observation.

    python research/brax_ppo_state.py --timesteps 200000 --envs 64

The environment is used unchanged through brax's training wrappers
(EpisodeWrapper, AutoResetWrapper, VmapWrapper); obs_mode="state" gives one
vector (proprioception, object poses, task encoding) to an MLP policy. Prints
brax's evaluation metrics (episode reward, success) as JSON lines.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

from svm_jax.xla_flags import set_mjx_cpu_flags

set_mjx_cpu_flags()  # before jax is imported

from brax.training.agents.ppo import train as ppo  # noqa: E402

from svm_jax.config import get_preset  # noqa: E402
from svm_jax.env import tabletop  # noqa: E402


def run(
    timesteps: int,
    envs: int,
    episode_length: int,
    split: str = "seen",
    families: str = "",
    seed: int = 0,
    num_evals: int = 2,
    progress=None,
):
    """Train with brax PPO; returns (make_policy, params, metrics of the last eval)."""
    cfg = dataclasses.replace(
        get_preset("tiny").env, obs_mode="state", task_bank_size=256, families=families
    )
    env = tabletop.TabletopEnv(cfg, split, seed=seed)
    last: dict = {}

    def _progress(step, metrics):
        last.update(metrics)
        if progress:
            progress(step, metrics)

    make_policy, params, _ = ppo.train(
        environment=env, num_timesteps=timesteps, num_envs=envs, episode_length=episode_length,
        unroll_length=10, batch_size=max(envs // 4, 1), num_minibatches=4,
        num_updates_per_batch=2, num_evals=num_evals, num_eval_envs=envs, seed=seed,
        normalize_observations=True, reward_scaling=1.0, entropy_cost=1e-3,
        discounting=0.97, learning_rate=3e-4, progress_fn=_progress,
    )  # fmt: skip
    return make_policy, params, last


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--timesteps", type=int, default=200_000)
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--episode-length", type=int, default=160)
    ap.add_argument("--split", default="seen")
    ap.add_argument("--families", default="", help="comma-separated task families (default all)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    t0 = time.time()

    def show(step, metrics):
        keep = {k: float(v) for k, v in metrics.items() if k.startswith("eval/episode_")}
        print(json.dumps({"step": int(step), "wall_s": round(time.time() - t0, 1)} | keep))

    run(args.timesteps, args.envs, args.episode_length, args.split, args.families, args.seed,
        progress=show)  # fmt: skip


if __name__ == "__main__":
    main()
