"""What one MJX physics step costs, per collision model: candidate pairs and throughput.

    python research/physics_cost.py [--batch 1,16] [--steps 20] [--reps 3]
        [--variants hand,arm] [--split seen] [--preset tiny]

For each variant (``EnvConfig.collide``; ``arm`` also restores the previous 6 solver
iterations; ``cap<k>``: the preset's model with ``max_geom_pairs`` k) it reports the geom pairs MJX lists and collides every substep (before
and after its ``max_geom_pairs`` cap per collision-function group), the contact slots
the solver sees, and ``python -m svm_jax.bench env``'s state-mode (physics-only)
rows at each batch size. Writes research/results/physics_cost_<preset>.md / .csv.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from svm_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

set_mjx_cpu_flags()

import jax  # noqa: E402
from mujoco.mjx._src import collision_driver  # noqa: E402

from svm_jax import report  # noqa: E402
from svm_jax.bench import env as bench_env  # noqa: E402
from svm_jax.config import get_preset  # noqa: E402
from svm_jax.env import scene, tabletop  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
VARIANTS = {
    "hand": {},
    "arm": {"collide": "arm", "solver_iterations": 6},
    **{f"cap{k}": {"max_geom_pairs": k} for k in (4, 6, 8, 12)},
}


def pair_counts(cfg, split: str) -> dict[str, int]:
    """Candidate pairs, pairs collided after the per-group cap, contact slots."""
    m = scene.build_model(cfg, split)
    groups = collision_driver._geom_groups(m)
    cap = cfg.max_geom_pairs

    def collided(key, pairs) -> int:  # MJX's rule: planes (no broad phase) are never capped
        uncapped = cap < 0 or set(key.types) & collision_driver._GEOM_NO_BROADPHASE
        return len(pairs) if uncapped else min(len(pairs), cap)

    return {
        "candidate pairs": sum(len(v) for v in groups.values()),
        "groups": len(groups),
        "pairs collided": sum(collided(k, v) for k, v in groups.items()),
        "contact slots": len(collision_driver.make_condim(m)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", default="1,16")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--variants", default="hand,arm", help=f"of {list(VARIANTS)}")
    ap.add_argument("--split", default="seen")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument(
        "--out", default="", help="stem (default research/results/physics_cost_<preset>)"
    )
    args = ap.parse_args()
    names = args.variants.split(",")
    unknown = sorted(set(names) - set(VARIANTS))
    if unknown:
        ap.error(f"unknown variant(s) {unknown}; known: {list(VARIANTS)}")
    rows = []
    for name in names:
        env = tabletop.make(
            args.split, preset=args.preset, obs_mode="state", task_bank_size=64, **VARIANTS[name]
        )
        counts = pair_counts(env.cfg, args.split)
        reset = jax.jit(jax.vmap(env.reset))
        for b in (int(x) for x in args.batch.split(",")):
            r = bench_env.bench_mode(env, reset, b, args.steps, args.reps, jax.random.key(0))
            rows.append({
                "variant": name, **counts, "batch": b, "compile s": r["compile_s"],
                "env steps/s": round(r["env_steps_per_s"], 1),
                "physics steps/s": round(r["physics_steps_per_s"], 0),
            })  # fmt: skip
            print(rows[-1], flush=True)
    stem = Path(args.out or RESULTS / f"physics_cost_{args.preset}")
    stem.parent.mkdir(parents=True, exist_ok=True)
    cols = list(rows[0])
    md = [report.header("Physics cost per collision model", args.preset),
          f"- split {args.split}; hand: the hand's capsules and the finger pads collide "
          f"(EnvConfig default), the preset's cap of {get_preset(args.preset).env.max_geom_pairs} pairs per "
          "collision group unless a cap<k> variant sets k; arm: every link's capsule, 6 solver iterations (the "
          f"previous model); {args.steps} control steps x {env.cfg.substeps} substeps of "
          "random actions, state observations, median of "
          f"{args.reps} timed runs after a warm-up (`svm_jax.bench env`)", "",
          *report.markdown_table(cols, rows)]  # fmt: skip
    Path(f"{stem}.md").write_text("\n".join(md) + "\n")
    report.write_csv(f"{stem}.csv", rows)
    print("\n".join(md))


if __name__ == "__main__":
    main()
