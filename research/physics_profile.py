"""Where an MJX physics step's time goes: each stage of ``mjx.step``, and each collision group.

    python research/physics_profile.py [--batch 16] [--preset tiny] [--reps 5]

Each stage of MJX's forward dynamics (kinematics, inertia, collision, constraints,
velocity terms, actuation, solver, implicit integration) is jitted and vmapped on its
own over ``--batch`` worlds, on the inputs the previous stages produce from freshly
reset episodes, and timed (median of ``--reps`` after a warm-up); the whole
``mjx.step`` beside them (XLA fuses across stages, so the parts add up to more than
it). Then each collision-function group of the collision stage alone, as MJX runs it:
the ``max_geom_pairs`` nearest candidate pairs (planes uncapped). Writes
research/results/physics_profile_<preset>.md.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from svm_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

set_mjx_cpu_flags()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from mujoco import mjx  # noqa: E402
from mujoco.mjx._src import collision_driver as cd  # noqa: E402
from mujoco.mjx._src import constraint, smooth, solver  # noqa: E402
from mujoco.mjx._src import forward as fw  # noqa: E402

from svm_jax import report  # noqa: E402
from svm_jax.env import tabletop  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
TYPES = {0: "plane", 3: "capsule", 6: "box", 7: "mesh"}


def stages(m) -> list[tuple[str, object]]:
    """(name, d -> d) in ``mjx.forward``'s order, then the integrator."""

    def kinematics(d):
        d = smooth.kinematics(m, d)
        return smooth.tendon(m, smooth.camlight(m, smooth.com_pos(m, d)))

    def inertia(d):
        return smooth.factor_m(m, smooth.tendon_armature(m, smooth.crb(m, d)))

    return [
        ("kinematics, com", kinematics),
        ("inertia, factor_m", inertia),
        ("collision", lambda d: cd.collision(m, d)),
        ("make_constraint", lambda d: smooth.transmission(m, constraint.make_constraint(m, d))),
        ("fwd_velocity", lambda d: fw.fwd_velocity(m, d)),
        ("actuation, acceleration", lambda d: fw.fwd_acceleration(m, fw.fwd_actuation(m, d))),
        ("solver", lambda d: solver.solve(m, d)),
        ("implicitfast", lambda d: fw.implicit(m, d)),
    ]


def timed(fn, x, reps: int) -> float:
    """Median milliseconds of jit(vmap(fn))(x) after a warm-up call."""
    g = jax.jit(jax.vmap(fn))
    jax.block_until_ready(g(x))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(g(x))
        ts.append(time.perf_counter() - t0)
    return 1e3 * sorted(ts)[len(ts) // 2]


def group_fn(m, key, cap: int):
    """One collision group as ``collision_driver.collision`` runs it (broad phase, then
    the group's function on the nearest ``cap`` pairs)."""

    def f(d):
        contact = cd._contact_groups(m, d)[key]
        capped = not set(key.types) & cd._GEOM_NO_BROADPHASE
        if cap > -1 and capped and contact.geom.shape[0] > cap:
            p1, p2 = d.geom_xpos[contact.geom.T]
            r1, r2 = m.geom_rbound[contact.geom.T]
            _, idx = jax.lax.top_k(-(jnp.linalg.norm(p2 - p1, axis=-1) - (r1 + r2)), k=cap)
            contact = jax.tree_util.tree_map(lambda x: x[idx], contact)
        return cd._COLLISION_FUNC[key.types](m, d, key, contact.geom)

    return f


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--split", default="seen")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    env = tabletop.make(args.split, preset=args.preset, obs_mode="state")
    m, mj, cap = env.mx, env.mj_model, env.cfg.max_geom_pairs
    keys = jax.random.split(jax.random.PRNGKey(0), args.batch)
    d0 = jax.jit(jax.vmap(env.reset))(keys).pipeline_state
    rows, d = [], d0
    for name, fn in stages(m):
        rows.append((name, timed(fn, d, args.reps)))
        d = jax.jit(jax.vmap(fn))(d)
        print(rows[-1], flush=True)
    full = timed(lambda x: mjx.step(m, x), d0, args.reps)
    groups = []
    for key, pairs in cd._geom_groups(mj).items():
        capped = not set(key.types) & cd._GEOM_NO_BROADPHASE
        n = len(pairs) if not capped or cap < 0 else min(len(pairs), cap)
        mesh = [int(i) for i in key.data_ids if int(i) >= 0]
        name = "-".join(TYPES.get(int(t), str(int(t))) for t in key.types)
        name += f" (mesh {','.join(map(str, mesh))})" if mesh else ""
        ms = timed(group_fn(m, key, cap), d0, args.reps)
        groups.append((name, len(pairs), n, cd._COLLISION_FUNC[key.types].ncon, ms))
        print(groups[-1], flush=True)
    md = [report.header("Where an MJX physics step's time goes", args.preset),
          f"- split {args.split}, {args.batch} freshly reset worlds, nq {mj.nq}, nv {mj.nv}, "
          f"{mj.ngeom} geoms, cap {cap} pairs per collision group; each part jitted and "
          f"vmapped on its own, median of {args.reps} timed calls after a warm-up "
          "(XLA fuses across stages inside `mjx.step`, so the parts add up to more)", "",
          "| stage | ms per batched call |", "|---|---|"]  # fmt: skip
    md += [f"| {n} | {t:.2f} |" for n, t in rows]
    md += [f"| **mjx.step (all of it)** | **{full:.2f}** |", "",
           "| collision group | candidate pairs | pairs collided | contacts per pair | ms |",
           "|---|---|---|---|---|"]  # fmt: skip
    md += [f"| {n} | {c} | {k} | {nc} | {t:.2f} |" for n, c, k, nc, t in groups]
    stem = Path(args.out or RESULTS / f"physics_profile_{args.preset}")
    stem.parent.mkdir(parents=True, exist_ok=True)
    Path(f"{stem}.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
