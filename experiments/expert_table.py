"""The scripted expert's success per task family, on seen atomic tasks and long-horizon chains.

    python experiments/expert_table.py [--seen 256] [--long 64] [--batch 32]
        [--controls integrator] [--hand-step 0.02] [--seed 1] [--preset tiny] [--set env.FIELD=V ...]

Each split's episodes are drawn from the "train" task bank of seed ``--seed`` (the
demonstrations' bank) and rolled out in batched MJX worlds with state observations.
Per family: success with its Wilson 95 % interval, spatial error, mean length, and
where the failures ended (the expert's mode at the last step, ``expert.MODES``).
``--controls integrator,hand`` measures both controllers (``EnvConfig.control``) on
the same episodes. Writes experiments/results/expert_<preset>.md / .csv.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import time
from collections import Counter
from pathlib import Path

from svm_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

set_mjx_cpu_flags()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from svm_jax import report  # noqa: E402
from svm_jax.config import ConfigError, EnvConfig, env_overrides, get_preset  # noqa: E402
from svm_jax.data import demos  # noqa: E402
from svm_jax.env import expert as expert_lib  # noqa: E402
from svm_jax.env import rollout, tabletop  # noqa: E402
from svm_jax.report import fmt, fmt_rate  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def run_split(
    preset: str, control: str, split: str, episodes: int, batch: int, seed: int,
    hand_step: float = EnvConfig.hand_step, overrides: dict | None = None,
):  # fmt: skip
    """Per-episode arrays: success, subtasks, n_subtasks, spatial_error_cm, length, mode,
    family (one rollout program, ``episodes / batch`` calls)."""
    cfg = dataclasses.replace(
        get_preset(preset).env,
        obs_mode="state",
        control=control,
        hand_step=hand_step,
        **(overrides or {}),
    )
    env = tabletop.TabletopEnv(cfg, split, seed=seed, role="train")
    ex = expert_lib.Expert(env)
    steps = cfg.long_horizon_steps if split == "long_horizon" else cfg.episode_steps
    roll = rollout.make_rollout(env, ex.act, steps, record_obs=False)

    def go(keys):
        final, traj = roll(keys, expert_lib.init())
        mode = jax.vmap(lambda s: ex.mode(ex.view(s)))(final)
        return final.metrics, final.info["ep"].index, traj.valid.sum(1), mode

    go = jax.jit(go)
    out: dict[str, list] = {}
    t0 = time.time()
    for i in range(-(-episodes // batch)):
        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), i), batch)
        metrics, index, length, mode = jax.tree.map(np.asarray, go(keys))
        cols = {k: metrics[k] for k in ("success", "subtasks", "n_subtasks", "spatial_error_cm")}
        cols |= {"length": length, "mode": mode, "index": index}
        for k, v in cols.items():
            out.setdefault(k, []).append(v)
        print(f"  {control} {split}: {(i + 1) * batch}/{episodes}, {time.time() - t0:.0f} s",
              flush=True)  # fmt: skip
    res = {k: np.concatenate(v)[:episodes] for k, v in out.items()}
    res["family"] = np.array([demos.family_of(env.bank.specs[i]) for i in res["index"]])
    res["seconds"] = time.time() - t0
    return res


def rows_of(res: dict, control: str, split: str) -> list[dict]:
    rows = []
    fams = sorted(set(res["family"].tolist()))
    for fam in [*fams, "all"] if len(fams) > 1 else fams:
        sel = np.ones(len(res["family"]), bool) if fam == "all" else res["family"] == fam
        fail = sel & (res["success"] == 0)
        modes = Counter(expert_lib.MODES[m] for m in res["mode"][fail])
        rows.append({
            "control": control, "split": split,
            "family": f"all ({split})" if fam == "all" else fam, "episodes": int(sel.sum()),
            "success": float(res["success"][sel].mean()),
            "success %": fmt_rate(res["success"][sel]),
            "subtasks done %": fmt(res["subtasks"][sel] / np.maximum(res["n_subtasks"][sel], 1), 100.0),
            "spatial error cm": fmt(res["spatial_error_cm"][sel]),
            "length": round(float(res["length"][sel].mean()), 1),
            "failures ended in": ", ".join(f"{m} {c}" for m, c in modes.most_common()) or "-",
        })  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--seen", type=int, default=256, help="seen atomic episodes (0: skip)")
    ap.add_argument("--long", type=int, default=64, help="long-horizon chains (0: skip)")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--controls", default="integrator", help="EnvConfig.control values")
    ap.add_argument(
        "--hand-step",
        type=float,
        default=EnvConfig.hand_step,
        help="EnvConfig.hand_step: metres per unit action under the hand controller",
    )
    ap.add_argument(
        "--set", nargs="*", default=[], metavar="env.FIELD=V",
        help="EnvConfig overrides, e.g. --set env.collide=arm env.substeps=5",
    )  # fmt: skip
    ap.add_argument("--out", default="", help="stem (default experiments/results/expert_<preset>)")
    args = ap.parse_args()
    try:
        overrides = env_overrides(args.set)
    except ConfigError as e:
        ap.error(str(e))
    rows, walls = [], []
    for control in args.controls.split(","):
        for split, n in (("seen", args.seen), ("long_horizon", args.long)):
            if n:
                res = run_split(
                    args.preset,
                    control,
                    split,
                    n,
                    min(args.batch, n),
                    args.seed,
                    args.hand_step,
                    overrides,
                )
                rows += rows_of(res, control, split)
                walls.append(f"{control} {split} {res['seconds']:.0f} s")
    stem = Path(args.out or RESULTS / f"expert_{args.preset}")
    stem.parent.mkdir(parents=True, exist_ok=True)
    cols = [c for c in rows[0] if c != "success"]
    md = [report.header("The scripted expert per task family", args.preset),
          f'- episodes from the "train" task bank of seed {args.seed}, state observations, '
          f"batch {args.batch}{', EnvConfig ' + ' '.join(args.set) if args.set else ''}; "
          f"success [Wilson 95 %], the other columns mean ± 95 % "
          "Student-t half-width; \"failures ended in\": the expert's mode at the last step",
          f"- wall (compile included): {'; '.join(walls)}", "",
          "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]  # fmt: skip
    md += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    Path(f"{stem}.md").write_text("\n".join(md) + "\n")
    with open(f"{stem}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print("\n".join(md))


if __name__ == "__main__":
    main()
