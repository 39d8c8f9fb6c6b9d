"""How the hand follows actions under each controller (``EnvConfig.control``).

From the home pose of a few reset layouts, each axis gets ``--on`` steps of a constant
action (magnitudes 1.0 and 0.25) and then ``--off`` steps of zero action. Per
controller the table gives the hand's displacement per step while the action holds
(as a fraction of the commanded ``a * MAX_DPOS``), the distance it goes on moving
after the action returns to zero (the integrator's lead; what no action in an
observation without the commanded pose can account for), and how far a zero action
leaves the hand from where it was one step earlier at the end (drift).

    python research/controller_tracking.py
writes research/results/controller_tracking.md.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from svm_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

set_mjx_cpu_flags()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from svm_jax import report  # noqa: E402
from svm_jax.config import get_preset  # noqa: E402
from svm_jax.env import tabletop  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def measure(control: str, on: int, off: int, layouts: int) -> list[dict]:
    cfg = dataclasses.replace(get_preset("tiny").env, obs_mode="state", control=control)
    env = tabletop.TabletopEnv(cfg, "seen", seed=0)

    def episode(key, action):
        state = env.reset(key)

        def body(s, a):
            s = env.step(s, a)
            return s, s.pipeline_state.site_xpos[env.site]

        acts = jnp.concatenate([jnp.tile(action, (on, 1)), jnp.tile(action * 0, (off, 1))])
        acts = acts.at[:, 6].set(1.0)
        _, hand = jax.lax.scan(body, state, acts)
        return jnp.concatenate([state.pipeline_state.site_xpos[env.site][None], hand])

    run = jax.jit(jax.vmap(jax.vmap(episode, (None, 0)), (0, None)))
    keys = jax.random.split(jax.random.PRNGKey(0), layouts)
    rows = []
    for mag in (1.0, 0.25):
        acts = []
        for axis in range(3):
            for sign in (1.0, -1.0):
                acts.append(np.zeros(7, np.float32))
                acts[-1][axis] = sign * mag
        acts = jnp.asarray(np.stack(acts))  # [6, 7]
        hand = np.asarray(run(keys, acts))  # [L, 6, 1 + on + off, 3]
        axis = np.repeat(np.arange(3), 2)
        sign = np.tile([1.0, -1.0], 3)
        along = np.zeros(hand.shape[:3])
        for j in range(6):
            along[:, j] = sign[j] * (hand[:, j, :, axis[j]] - hand[:, j, :1, axis[j]])
        per_step = (along[:, :, on] - along[:, :, 0]) / (on * mag * tabletop.MAX_DPOS)
        coast = along[:, :, -1] - along[:, :, on]
        drift = np.linalg.norm(hand[:, :, -1] - hand[:, :, -2], axis=-1)
        rows.append({
            "control": control, "action": mag,
            "followed per step (fraction)": f"{per_step.mean():.2f} [{per_step.min():.2f}, {per_step.max():.2f}]",
            "moves after the action stops (cm)": f"{100 * coast.mean():.2f} [{100 * coast.min():.2f}, {100 * coast.max():.2f}]",
            "last-step drift (mm)": f"{1000 * drift.mean():.2f}",
            "trials": int(per_step.size),
        })  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--on", type=int, default=8, help="steps of constant action")
    ap.add_argument("--off", type=int, default=12, help="steps of zero action after it")
    ap.add_argument("--layouts", type=int, default=4)
    ap.add_argument("--out", default=str(RESULTS / "controller_tracking.md"))
    args = ap.parse_args()
    rows = [r for c in ("hand", "integrator") for r in measure(c, args.on, args.off, args.layouts)]
    cols = list(rows[0])
    md = [report.header("Controller tracking: hand-relative vs integrator", "tiny"),
          __doc__.split("\n\n")[1].replace("\n", " "), "",
          "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]  # fmt: skip
    md += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
