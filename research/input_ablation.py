"""Which input the trained policy's success rests on: its closed-loop success with one
input taken away at test time.

    python research/input_ablation.py --run RUN_DIR [--episodes 64] [--out STEM]

Loads the run's final policy (``runs.load_policy``: after CoT-RL, else DAgger, else
pretraining) and rolls it out on the run's final evaluation episodes (the seen split's
"eval" bank, the run's seed, episode length and evaluation batch) through the
evaluation's own compiled rollout (``agent.mixed_actor`` at beta 0), once per condition:

* full: every input, the eval phase's policy row;
* text: each episode gets another episode's instruction (the bank's table rolled by
  half its length), the observation unchanged;
* objects: the geometry gate off (``Gates.use_geometry`` 0: no object tokens, so no
  box, pose or crop, and the pointers have nothing to pick);
* depth: the depth gate off (``Gates.use_depth`` 0);
* pixels: the RGB and depth images replaced by their demonstration means (the policy's
  normalisation std of both set to 1e9, so every pixel normalises to 0, the value of a
  mean pixel); boxes, poses and the crops' positions stay.

Every condition is an input of the one compiled rollout (gates, instruction table and
parameters are carry inputs), so they share its program. Per row: success [Wilson 95
%], spatial error mean ± 95 % Student-t, and the paired difference from the full row
(episodes are the same layouts; percentile bootstrap over them). Writes STEM.md
(default research/results/input_ablation_<preset>.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from svm_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

set_mjx_cpu_flags()

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402
from phase_success import roll, trained_as  # noqa: E402

from svm_jax import agent, report, runs  # noqa: E402
from svm_jax.env import tabletop  # noqa: E402
from svm_jax.models.fusion import Gates  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
BLANK_STD = 1e9
"""The normalisation std that maps every pixel to 0 (its demonstration mean)."""


def blank_pixels(graphdef, params):
    """The policy's params with its RGB and depth normalisation std at ``BLANK_STD``
    (the statistics the checkpoint carries, ``Policy.norm``)."""
    policy = nnx.merge(graphdef, params, copy=True)  # the caller's params stay as they are
    for stats in (policy.norm.rgb, policy.norm.depth):
        stats.std[...] = jnp.full_like(stats.std[...], BLANK_STD)
    return nnx.split(policy)[1]


def conditions(table: agent.Instructions, graphdef, params) -> dict[str, tuple]:
    """{name: (params, table, gates)} of every condition."""
    n = table.tokens.shape[0]
    swapped = agent.Instructions(
        jnp.roll(table.tokens, n // 2, axis=0), jnp.roll(table.mask, n // 2, axis=0), table.goal
    )
    return {
        "full": (params, table, Gates.make()),
        "text: another episode's instruction": (params, swapped, Gates.make()),
        "objects: geometry gate off": (params, table, Gates.make(use_geometry=0.0)),
        "depth: depth gate off": (params, table, Gates.make(use_depth=0.0)),
        "pixels: RGB and depth at their mean": (
            blank_pixels(graphdef, params),
            table,
            Gates.make(),
        ),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--episodes", type=int, default=0, help="0: the run's eval_episodes")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    run = Path(args.run)
    try:
        cfg = runs.load_config(run, ())
    except FileNotFoundError as e:
        raise SystemExit(f"input_ablation: {e}") from None
    episodes = args.episodes or cfg.train.eval_episodes
    text = runs.load_text(run, cfg)
    g, params = runs.load_policy(run, cfg)
    env = tabletop.make("seen", cfg=cfg.env, seed=cfg.seed, role="eval")
    table = agent.instruction_table(text, env.bank.instructions, cfg.text.max_len)
    succ, rows = {}, []
    for name, (p, tab, gates) in conditions(table, g, params).items():
        res = roll(env, cfg, g, agent.policy_actor(g, p, tab, gates)[1], episodes)
        succ[name] = np.asarray(res["success"], np.float64)
        d, lo, hi = report.paired_bootstrap(succ["full"], succ[name])
        diff = "-" if name == "full" else f"{100 * d:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"
        rows.append([name, report.fmt_rate(res["success"]),
                     report.fmt(res["spatial_error_cm"]), diff])  # fmt: skip
        print(rows[-1], flush=True)
    stem = Path(args.out or RESULTS / f"input_ablation_{cfg.name}")
    cols = ["input taken away", "success % [Wilson 95 %]", "spatial error cm",
            "minus full, points [bootstrap 95 %]"]  # fmt: skip
    notes = [f"- run `{run}`: its final policy rolled out on {episodes} episodes of the seen "
             f"split's eval bank (seed {cfg.seed}, {cfg.env.episode_steps} steps), the run's "
             "final evaluation episodes, once per condition; success [Wilson 95 %], spatial "
             "error mean ± 95 % Student-t, difference paired over the episodes",
             f"- its training: {trained_as(cfg)}"]  # fmt: skip
    title = "Success with one input taken away at test time"
    print(report.markdown_report(title, cfg.name, notes, cols, rows, f"{stem}.md"))


if __name__ == "__main__":
    main()
