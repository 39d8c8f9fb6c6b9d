"""Where does a cloned policy's replay of its own demonstration leave it?

    python experiments/bc_divergence.py [--preset tiny] [--episodes 64] [--n 8]
        [--commanded] [--steps 3000] [--cache FILE] [--out experiments/results]

``bc_state.py --replay`` found that an MLP fitted to N expert episodes (state input,
train MSE 0.0002-0.002) reproduces almost none of those same episodes in closed loop.
This script says how it fails: it fits the MLP on the first ``--n`` successful
episodes (task-relative features, as ``bc_state.py --features relative``), replays
each of them from its own initial state, and compares the replayed states with the
recorded ones step by step:

- the first step where the hand is more than 1 cm from where it was in the
  demonstration, and the expert phase there (``--phase`` records it per step);
- the first step where any object is more than 1 cm from its recorded position;
- the largest one-step action error of the MLP on the recorded states
  (teacher-forced, no compounding), and the phase where it occurs;
- the hand's tilt from its recorded orientation, and the same replay with the MLP's
  roll and pitch not executed (``env.upright``, the default);
- a control: the recorded actions replayed open loop in the same program, which
  must reproduce the recorded states (the simulator and the resets are
  deterministic) and so separates the policy from the replay machinery.

Writes ``bc_divergence_<variant><preset>.md`` with one row per episode.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
from pathlib import Path

from svm_jax.xla_flags import set_mjx_cpu_flags

set_mjx_cpu_flags()  # before jax is imported

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import provenance  # noqa: E402
from bc_state import (  # noqa: E402
    CommandedStateEnv,
    OraclePhase,
    cached_episodes,
    episode_keys,
    fit,
    mlp_action,
    relative_features,
)

from svm_jax import config as config_lib  # noqa: E402
from svm_jax.config import PROPRIO_DIM  # noqa: E402
from svm_jax.env import expert as expert_lib  # noqa: E402
from svm_jax.env import tabletop  # noqa: E402

TOL = 0.01
"""Metres: a replayed hand or object this far from its recorded position has left."""
EXECUTE_ALL = np.ones(7, np.float32)
HOLD_TILT = tabletop.UPRIGHT
"""The MLP's roll and pitch not executed: in this script's six-DoF world
(``env.upright`` off) the same control as the default upright world."""
TILT_DEG = 5.0
"""Degrees: a replayed hand tilted this far from its recorded orientation has left."""
PHASE_NAMES = ("approach", "descend", "grasp", "lift", "carry", "lower", "release", "retreat")
"""Pick-and-place phases of ``Expert.act`` (a push's are approach, descend, line-up,
stroke, retreat)."""


def make_replay(env, steps: int, feats):
    """jit(run(keys [E], params, actions [E, T, 7], mix [], hold [7]) -> (states [E, T, D],
    actions executed [E, T, 7], success [E])): each episode reset as
    ``rollout.make_rollout`` resets it, then driven by mix * recorded action + (1 - mix)
    * hold * the MLP's action. mix = 1 replays the recording open loop, mix = 0 is the
    cloned policy, hold = ``bc_state.HOLD_TILT`` leaves out its roll and pitch; one
    program for all three."""

    def one(key, params, recorded, mix, hold):
        state = env.reset_in(env.variant, jax.random.split(key)[0])

        def body(state, a_rec):
            a = mix * a_rec + (1.0 - mix) * hold * mlp_action(params, feats(state.obs))
            return env.step(state, a), (state.obs, a)

        final, (obs, act) = jax.lax.scan(body, state, recorded)
        return obs, act, final.metrics["success"]

    return jax.jit(jax.vmap(one, in_axes=(0, None, 0, None, None)))


def tilt_deg(s: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Angle [...] in degrees between the hand's z axes in state vectors s and ref [..., D]
    (the proprio's rotation columns 0 and 1 lead the state after the hand position)."""
    z = lambda v: np.cross(v[..., 3:6], v[..., 6:9])
    cos = np.sum(z(s) * z(ref), -1) / (
        np.linalg.norm(z(s), axis=-1) * np.linalg.norm(z(ref), axis=-1)
    )
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def first(mask: np.ndarray) -> int:
    """The first index where mask [T] holds, or -1."""
    hit = np.flatnonzero(mask)
    return int(hit[0]) if len(hit) else -1


def describe(phase_cols: np.ndarray, t: int) -> str:
    """'prim P phase NAME' at step t of an episode's [T, 10] oracle columns."""
    if t < 0:
        return "-"
    ph = int(np.argmax(phase_cols[t, : expert_lib.N_PHASES]))
    return f"prim {int(phase_cols[t, expert_lib.N_PHASES])} {PHASE_NAMES[ph]}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--episodes", type=int, default=64, help="expert episodes generated")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--n", type=int, default=8, help="successful episodes fitted and replayed")
    ap.add_argument("--steps", type=int, default=3000, help="Adam steps (batch 512)")
    ap.add_argument("--commanded", action="store_true", help="add the commanded pose")
    ap.add_argument("--cache", default="", help="npz of generated episodes (read if present)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = ap.parse_args()

    # six-DoF control (env.upright off), so that one program replays the MLP with its roll
    # and pitch executed (mask EXECUTE_ALL) and without them (HOLD_TILT: the upright world)
    cfg = config_lib.get_preset(args.preset).env
    cfg = dataclasses.replace(cfg, obs_mode="state", upright=False)
    base = CommandedStateEnv if args.commanded else tabletop.TabletopEnv
    env = type("StateEnv", (OraclePhase, base), {})(cfg, "seen", seed=0)
    steps = env.cfg.episode_steps
    data = cached_episodes(env, args.cache, args.episodes, args.batch, steps)

    k = len(env.catalogue)
    feats = functools.partial(relative_features, k=k)
    ok = np.flatnonzero(data["success"] > 0)[: args.n]
    if len(ok) < args.n:
        raise SystemExit(f"bc_divergence: only {len(ok)} successful episodes, --n {args.n}")
    S, A, V = data["S"][ok], data["A"][ok], data["V"][ok]
    params, mse, pairs = fit(np.asarray(feats(S[V > 0])), A[V > 0], args.steps, seed=0)
    print(f"fitted on {pairs} pairs of {args.n} episodes: train MSE {mse:.5f}", flush=True)

    run = make_replay(env, steps, feats)
    keys = episode_keys(len(data["success"]), args.batch)[ok]
    rec = jnp.asarray(A)
    every, hold = jnp.asarray(EXECUTE_ALL), jnp.asarray(HOLD_TILT)
    S_open, _, succ_open = (np.asarray(x) for x in run(keys, params, rec, 1.0, every))
    # teacher-forced one-step errors on the recorded states
    err = np.abs(np.asarray(mlp_action(params, feats(jnp.asarray(S)))) - A).max(-1)  # [n, T]

    obj_pos = lambda s: s[..., PROPRIO_DIM : PROPRIO_DIM + 6 * k].reshape(*s.shape[:-1], k, 6)
    ph0 = S.shape[-1] - (expert_lib.N_PHASES + 2)

    def analyse(S_loop, A_loop, succ_loop) -> list[dict]:
        rows = []
        for i in range(args.n):
            live = V[i] > 0
            d_hand = np.linalg.norm(S_loop[i, :, :3] - S[i, :, :3], axis=-1)
            d_obj = np.linalg.norm(obj_pos(S_loop[i])[..., :3] - obj_pos(S[i])[..., :3], axis=-1)
            d_obj = d_obj.max(-1)
            d_open = np.abs(S_open[i] - S[i]).max(-1)
            same_phase = (S_loop[i, :, ph0:-1] == S[i, :, ph0:-1]).all(-1)
            t_hand, t_obj = first((d_hand > TOL) & live), first((d_obj > TOL) & live)
            t_phase = first(~same_phase & live)
            tilt = tilt_deg(S_loop[i], S[i])
            e = np.where(live, err[i], 0.0)
            t_err = int(np.argmax(e))
            da = np.abs(A_loop[i] - A[i]).max(-1)
            at = functools.partial(describe, S[i, :, ph0:])
            rows.append({
                "episode": int(ok[i]), "steps": int(live.sum()),
                "replay_success": int(succ_loop[i] > 0),
                "open_loop_success": int(succ_open[i] > 0),
                "open_loop_max_state_diff": float(np.where(live, d_open, 0).max()),
                "t_hand": t_hand, "at_hand": at(t_hand),
                "tilt_at_hand": float(tilt[t_hand]) if t_hand >= 0 else float("nan"),
                "t_tilt": first((tilt > TILT_DEG) & live),
                "t_phase": t_phase, "at_phase": at(t_phase),
                "t_obj": t_obj, "at_obj": at(t_obj),
                "action_diff_at_hand": float(da[t_hand]) if t_hand >= 0 else float("nan"),
                "mean_err": float(e[live].mean()), "max_err": float(e[t_err]),
                "t_max_err": t_err, "at_max_err": at(t_err),
                "final_hand_cm": 100 * float(d_hand[live][-1]),
                "final_obj_cm": 100 * float(d_obj[live][-1]),
            })  # fmt: skip
            print(rows[-1], flush=True)
        return rows

    tables = {
        name: analyse(*(np.asarray(x) for x in run(keys, params, rec, 0.0, m)))
        for name, m in (("the MLP as fitted", every), ("its roll and pitch held", hold))
    }

    variant = "commanded_" if args.commanded else ""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"bc_divergence_{variant}{args.preset}"
    lines = [
        provenance.header(
            "Where a cloned MLP's replay leaves its own demonstration"
            f" (state + expert phase{' + commanded pose' if args.commanded else ''}, "
            f"task-relative features), preset {args.preset}",
            args.preset,
        ),
        f"- an MLP (3 x 256) fitted by MSE ({args.steps} Adam steps) on the first {args.n} "
        f"successful of {args.episodes} expert episodes ({pairs} pairs, train MSE {mse:.5f}), "
        "then each episode replayed from its own initial state",
        f"- t_hand / t_obj: the first step where the hand / any object is more than "
        f"{100 * TOL:.0f} cm from its recorded position; t_phase: the first step where the "
        "oracle expert's phase or primitive differs from the recorded one; the phase named "
        "is the recording's at that step",
        "- max one-step error: the largest |MLP - expert| action component on the recorded "
        "states (teacher forcing); open loop: the recorded actions replayed without the MLP",
        f"- t_tilt: the first step where the hand's axis is more than {TILT_DEG:g} deg from its "
        "recorded direction; roll and pitch held: the same MLP with its roll and pitch "
        "commands not executed (``env.upright``, the default)",
    ]
    for name, rows in tables.items():
        n_ok = sum(r["replay_success"] for r in rows)
        lines += [
            "",
            f"## Replayed by {name}: {n_ok}/{len(rows)} episodes reproduced",
            "",
            "| episode | steps | replayed | open loop replayed (max state diff) | t_hand "
            "(phase) | tilt at t_hand deg | t_tilt | t_phase (phase) | t_obj (phase) | action "
            "diff at t_hand | mean / max one-step error (step, phase) | final hand / object "
            "offset cm |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            lines.append(
                f"| {r['episode']} | {r['steps']} | {r['replay_success']} | "
                f"{r['open_loop_success']} ({r['open_loop_max_state_diff']:.1e}) | "
                f"{r['t_hand']} ({r['at_hand']}) | {r['tilt_at_hand']:.1f} | {r['t_tilt']} | "
                f"{r['t_phase']} ({r['at_phase']}) | {r['t_obj']} ({r['at_obj']}) | "
                f"{r['action_diff_at_hand']:.2f} | {r['mean_err']:.3f} / {r['max_err']:.2f} "
                f"({r['t_max_err']}, {r['at_max_err']}) | "
                f"{r['final_hand_cm']:.1f} / {r['final_obj_cm']:.1f} |"
            )
    Path(f"{stem}.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {stem}.md")


if __name__ == "__main__":
    main()
