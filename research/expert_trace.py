"""Step-by-step traces of the scripted expert's episodes: where and why it fails.

    python research/expert_trace.py [--split seen] [--batch 32] [--calls 0,1] [--seed 1]
        [--every 10] [--all] [--entries 84,200]

Rolls out the same episodes as ``expert_table.py`` (calls ``--calls`` of its batched
rollout: keys ``fold_in(PRNGKey(seed), call)`` split ``--batch`` ways, "train" bank,
state observations) and prints, for every failed episode (``--all``: every episode;
``--entries``: those of the given bank entries), its instruction, then one line per
``--every`` steps and at every change of the expert's mode or subtask: step, mode,
subtask, hand xyz and finger opening, the active object's xyz and its target xy, and
the action. Modes and views are rebuilt from the recorded observations
(``Expert.view_of_state_vector``), which is what the policy sees.
"""

from __future__ import annotations

import argparse
import dataclasses

from svm_jax.xla_flags import set_mjx_cpu_flags

set_mjx_cpu_flags()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from svm_jax.config import get_preset  # noqa: E402
from svm_jax.data import demos  # noqa: E402
from svm_jax.env import expert as expert_lib  # noqa: E402
from svm_jax.env import rollout, tabletop  # noqa: E402


def trace(args) -> None:
    cfg = dataclasses.replace(get_preset(args.preset).env, obs_mode="state", control=args.control)
    env = tabletop.TabletopEnv(cfg, args.split, seed=args.seed, role="train")
    ex = expert_lib.Expert(env)
    steps = cfg.long_horizon_steps if args.split == "long_horizon" else cfg.episode_steps
    roll = rollout.make_rollout(env, ex.act, steps, record_obs=True)

    def go(keys):
        final, traj = roll(keys, expert_lib.init())
        ep = final.info["ep"]

        def per_step(obs, task, plan):
            v = ex.view_of_state_vector(obs, task, plan)
            p = ex._primitive(v)
            obj, ref, off = plan.obj[p], plan.ref[p], plan.offset[p]
            tgt = v.pos[ref, :2] + off[:2]
            return ex.mode(v), v.current, v.hand, v.width, v.pos[obj], tgt, obj

        per_ep = jax.vmap(per_step, in_axes=(0, None, None))
        info = jax.vmap(per_ep)(traj.obs, ep.task, ep.plan)
        return final.metrics, ep.index, traj.valid, traj.action, info

    go = jax.jit(go)
    n_ok = n = 0
    for call in [int(c) for c in args.calls.split(",")]:
        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(args.seed), call), args.batch)
        metrics, index, valid, action, info = jax.tree.map(np.asarray, go(keys))
        show(env, args, call, metrics, index, valid, action, info)
        n_ok, n = n_ok + int(metrics["success"].sum()), n + args.batch
    print(f"\nsuccess {n_ok}/{n}")


def show(env, args, call, metrics, index, valid, action, info) -> None:
    """Print the traces of one call's episodes."""
    mode, current, hand, width, pos, tgt, obj = info
    entries = {int(e) for e in args.entries.split(",") if e}
    np.set_printoptions(precision=3, suppress=True)
    for b in range(args.batch):
        i = int(index[b])
        ok = metrics["success"][b] > 0
        if entries and i not in entries or not entries and ok and not args.all:
            continue
        spec = env.bank.specs[i]
        print(f"\n=== episode {call * args.batch + b} (bank entry {i}, "
              f"{demos.family_of(spec)}): {env.bank.instructions[i]!r}  "
              f"success {int(ok)}, subtasks {metrics['subtasks'][b]:.0f}/"
              f"{metrics['n_subtasks'][b]:.0f}, error {metrics['spatial_error_cm'][b]:.1f} cm, "
              f"length {int(valid[b].sum())}")  # fmt: skip
        last = None
        for t in range(int(valid[b].sum())):
            key = (int(mode[b, t]), int(current[b, t]), int(obj[b, t]))
            if key == last and t % args.every:
                continue
            last = key
            print(f"{t:4d} {expert_lib.MODES[key[0]]:15s} sub {key[1]} obj {key[2]} "
                  f"hand {hand[b, t]} w {width[b, t]:.3f} obj {pos[b, t]} tgt {tgt[b, t]} "
                  f"a {action[b, t]}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--split", default="seen", choices=("seen", "unseen", "long_horizon"))
    ap.add_argument("--control", default="integrator")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--calls", default="0", help="which batched calls of expert_table (0,1,..)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--all", action="store_true", help="trace successes too")
    ap.add_argument("--entries", default="", help="only these bank entries (comma separated)")
    trace(ap.parse_args())


if __name__ == "__main__":
    main()
