"""The contacts MJX's broad-phase cap (``EnvConfig.max_geom_pairs``) would miss.

    python research/broadphase_cap.py [--families push] [--distractors none]
        [--episodes 32] [--noise 0.3] [--caps 2,4,6,8,12] [--preset tiny]

MJX collides, each substep and in each collision-function group, only the
``max_geom_pairs`` candidate pairs whose bounding spheres are nearest; the cost of a
group grows with the cap, not with the pairs in contact. Along the expert's
trajectories (with DART noise ``--noise``, as the demonstrations are recorded) this
collides every candidate pair of every capped group at each control step, counts the
pairs in contact (distance < 0), and counts those that a cap of k would have left
out (k pairs of the group with nearer bounding spheres). A cap that misses none on
a task set changes nothing the solver sees there. Writes
research/results/broadphase_cap_<preset>_<families>.md / .csv.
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
from mujoco.mjx._src import collision_driver as cd  # noqa: E402

from svm_jax import report  # noqa: E402
from svm_jax.config import get_preset  # noqa: E402
from svm_jax.data import demos  # noqa: E402
from svm_jax.env import tabletop  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
TYPES = {0: "plane", 3: "capsule", 6: "box", 7: "mesh"}


def capped_groups(mj) -> list[tuple]:
    """(key, pairs [n, 2]) of the collision groups the cap applies to (not planes)."""
    return [
        (k, np.array(p)[:, :2])
        for k, p in cd._geom_groups(mj).items()
        if not set(k.types) & cd._GEOM_NO_BROADPHASE
    ]


def missed_counts(env: tabletop.TabletopEnv, groups: list[tuple], caps: tuple[int, ...]):
    """d -> [groups, 1 + len(caps)]: pairs in contact, and those ranked past each cap."""
    m = env.mx

    def count(d):
        out = []
        for key, g in groups:
            p1, p2 = d.geom_xpos[g[:, 0]], d.geom_xpos[g[:, 1]]
            bound = m.geom_rbound[g[:, 0]] + m.geom_rbound[g[:, 1]]
            sphere = jnp.linalg.norm(p2 - p1, axis=-1) - bound
            rank = jnp.argsort(jnp.argsort(sphere))  # 0 = nearest bounding spheres
            dist, _, _ = cd._COLLISION_FUNC[key.types](m, d, key, jnp.asarray(g))
            touching = dist.reshape(len(g), -1).min(-1) < 0
            out.append(jnp.stack([touching.sum()] + [(touching & (rank >= k)).sum() for k in caps]))
        return jnp.stack(out)

    return count


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--families", default="push", help="EnvConfig.families; 'all' = all five")
    ap.add_argument("--distractors", default="none", help="EnvConfig.distractors")
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--noise", type=float, default=0.3, help="DART noise on the expert")
    ap.add_argument("--caps", default="2,4,6,8,12")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--out", default="", help="stem (default under research/results/)")
    args = ap.parse_args()
    caps = tuple(int(x) for x in args.caps.split(","))
    fams = "" if args.families == "all" else args.families
    cfg = dataclasses.replace(get_preset(args.preset).env, families=fams, obs_mode="state",
                              distractors=args.distractors)  # fmt: skip
    env = tabletop.make("seen", cfg=cfg, seed=0, role="train")
    groups = capped_groups(env.mj_model)
    count = missed_counts(env, groups, caps)
    act, carry0 = demos.expert_actor(env)
    sigma = jnp.asarray([args.noise] * 6 + [0.0])

    def episode(key):
        def body(c, k):
            s, carry = c
            a, carry = act(s, carry, k)
            a = jnp.clip(a + sigma * jax.random.normal(jax.random.fold_in(k, 1), a.shape), -1, 1)
            s = env.step(s, a)
            return (s, carry), count(s.pipeline_state)

        keys = jax.random.split(key, cfg.episode_steps)
        (s, _), c = jax.lax.scan(body, (env.reset(key), carry0), keys)
        return c, s.metrics["success"]

    run = jax.jit(jax.vmap(episode))
    counts, success = [], []
    for i in range(-(-args.episodes // args.batch)):
        c, s = run(jax.random.split(jax.random.PRNGKey(i), args.batch))
        counts.append(np.asarray(c))
        success.append(np.asarray(s))
        print(f"  {(i + 1) * args.batch} episodes", flush=True)
    c = np.concatenate(counts)[: args.episodes]  # [E, T, G, 1 + caps]
    succ = np.concatenate(success)[: args.episodes]
    rows = []
    for gi, (key, g) in enumerate(groups):
        x = c[:, :, gi]
        names = "-".join(TYPES.get(int(t), str(int(t))) for t in key.types)
        mesh = [int(i) for i in key.data_ids if int(i) >= 0]
        rows.append({
            "group": names + (f" (mesh {','.join(map(str, mesh))})" if mesh else ""),
            "candidate pairs": len(g),
            "pairs in contact, most at once": int(x[..., 0].max()),
            "pair-steps in contact": int(x[..., 0].sum()),
            **{f"missed at cap {k}": int(x[..., 1 + j].sum()) for j, k in enumerate(caps)},
        })  # fmt: skip
    name = args.families + ("" if args.distractors == "none" else f"_{args.distractors}")
    stem = Path(args.out or RESULTS / f"broadphase_cap_{args.preset}_{name}")
    stem.parent.mkdir(parents=True, exist_ok=True)
    cols = list(rows[0])
    md = [report.header("Contacts the MJX broad-phase cap misses", args.preset),
          f"- families {args.families}, distractors {args.distractors}, seen split, train bank of seed 0; {args.episodes} "
          f"expert episodes x {cfg.episode_steps} control steps with DART noise "
          f"{args.noise} (expert success {100 * succ.mean():.1f} %); at every control step "
          "each capped group's candidate pairs are all collided; a pair-step in contact is "
          "missed at cap k when k pairs of its group have nearer bounding spheres "
          "(planes are never capped)", "", *report.markdown_table(cols, rows)]  # fmt: skip
    Path(f"{stem}.md").write_text("\n".join(md) + "\n")
    report.write_csv(f"{stem}.csv", rows)
    print("\n".join(md))


if __name__ == "__main__":
    main()
