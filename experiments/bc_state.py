"""How many demonstrations does behaviour cloning need here, given perfect state?

    python experiments/bc_state.py [--preset tiny] [--episodes 128] [--sizes 8,32,128]
        [--eval-episodes 32] [--steps 3000] [--commanded] [--phase] [--holdout 8]
        [--features raw|relative] [--families F1,F2] [--replay] [--six-dof] [--dart SIGMA]
        [--chunk H] [--ensemble M] [--cache FILE]
        [--out experiments/results]

The learnability ceiling of the tabletop for behaviour cloning, without perception:
the scripted expert runs in ``obs_mode="state"`` (proprioception, every object's
pose, the current task's encoding: what the full policy must infer from pixels,
boxes and text), and an MLP (3 x 256, GELU) is fitted to its actions by MSE on the
first N successful episodes, for each N of ``--sizes``. Every MLP is then rolled out
closed-loop on the same ``--eval-episodes`` fresh seen-split episodes; one compiled
rollout serves all of them (the MLP's parameters are the actor's carry).

``--commanded`` appends the controller's commanded pose (the hand target's offset
from the hand, over the 5 cm leash, and the target rotation's first two columns),
which the expert steers and the observation otherwise lacks; it writes
``bc_state_commanded_<preset>.*``.

``--phase`` appends the scripted expert's hidden state (the phase of its state
machine, its primitive index, its phase timer), computed by an expert run alongside
on the states the driver reaches (``OraclePhase``): an oracle that tells whether the
cloned policies fail for want of the history the expert's actions depend on. It
writes ``bc_state_phase_<preset>.*``.

``--dagger I`` then runs I rounds of DAgger from the largest size: the current MLP
drives ``--batch`` new episodes while the expert labels every visited state, the
labelled states join the training set, the MLP is refitted and evaluated.

``--holdout H`` keeps the last H successful episodes out of every training set; each
row reports the MLP's MSE on their state-action pairs beside the train MSE, which
separates "cannot fit" from "does not generalise" (open loop, no rollout needed).

``--features relative`` fits on the task-relative part of the state instead of all
of it: proprioception, the current task's object and reference (position relative
to the hand, sin/cos yaw, on-table), the task family, offset, row sign and chain
position; the other objects and the identity one-hots are dropped. It is computed
from the state vector (``relative_features``), so the same cache serves both.

``--replay`` also rolls each MLP out from the initial states of its own training
episodes (the first ``--eval-episodes`` of them, repeated when there are fewer; the
reset keys of ``generate``, so the worlds are exactly the demonstrated ones): closed-loop
reproduction of what it was fitted on, against generalisation to new layouts. A
``--cache`` must then come from the same ``--batch``.

``--six-dof`` turns ``env.upright`` off: the MLP's roll and pitch are executed, as in
every table made before that option existed (session 10). The expert keeps the hand
upright (its roll and pitch are 0 at every step), so its demonstrations never show a
tilt corrected, and a cloned policy's small roll and pitch errors integrate into a tilt
no demonstration visits (``experiments/bc_divergence.py`` traced the replays'
divergence to it).

``--dart SIGMA`` generates the expert's episodes with N(0, SIGMA^2) noise on its
executed motions while recording its own (clean) actions (DART, Laskey et al. 2017):
the labels then include the expert's corrections from states off its nominal path,
which a cloned policy visits once its own errors compound.

``--chunk H`` fits the MLP to the next H expert actions from each state (action
chunking, Zhao et al. 2023, ACT) and runs it with temporal ensembling: every step
predicts a chunk and executes the weighted mean of the last H chunks' predictions for
that step (``--ensemble M``, the weight exp(M i) of a chunk i steps older; -1 executes
each chunk open loop instead). A chunk holds the expert's waits (a grasp closes for 8
steps, a release opens for 6) and commits the hand to a motion, where a one-step policy
must read both from a state that does not show them and its errors compound every step.

``--families`` restricts the seen split to some task families (``env.families``),
which narrows the task distribution the MLP must generalise over.

The full VLA policy sees less than this MLP (no object identities, no 3-D object
positions, no task encoding), so its success with N demonstrations is, at best,
about this one's. Writes ``bc_state_<preset>.md`` / ``.csv``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import math
import time
from pathlib import Path

from svm_jax.xla_flags import set_mjx_cpu_flags

set_mjx_cpu_flags()  # before jax is imported

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
import provenance  # noqa: E402

from svm_jax import agent  # noqa: E402
from svm_jax import config as config_lib  # noqa: E402
from svm_jax.data import demos  # noqa: E402
from svm_jax.env import expert as expert_lib  # noqa: E402
from svm_jax.env import rollout, tabletop  # noqa: E402
from svm_jax.evaluate import ci95  # noqa: E402

GEN_SEED, EVAL_SEED = 100, 999


class CommandedStateEnv(tabletop.TabletopEnv):
    """The state vector plus the controller's commanded pose (``--commanded``)."""

    def _state_vector(self, d, ep, pos):
        ee = d.site_xpos[self.site]
        cmd = [
            (ep.target_pos - ee) / tabletop.TARGET_LEASH,
            ep.target_rot[:, 0],
            ep.target_rot[:, 1],
        ]
        return jnp.concatenate([super()._state_vector(d, ep, pos), *cmd]).astype(jnp.float32)


class OraclePhase:
    """Mixin (``--phase``): the state vector plus the scripted expert's hidden state, the
    one-hot phase of its state machine, its primitive index and its phase timer (steps /
    60). An expert runs alongside in ``State.info["expert"]`` on whatever states the
    driver (the expert itself or a cloned MLP) reaches, so the columns mean the same in
    the demonstrations and in the MLP's closed loop. It answers one question: do the
    cloned policies fail because the expert's actions depend on history that no state
    holds? (An oracle, not a policy input a deployed robot would have.)"""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.expert = expert_lib.Expert(self)

    def _with_phase(self, state, es: expert_lib.ExpertState):
        cols = [
            jax.nn.one_hot(es.phase, expert_lib.N_PHASES),
            es.prim.astype(jnp.float32)[None],
            jnp.minimum(es.timer, 60).astype(jnp.float32)[None] / 60.0,
        ]
        obs = jnp.concatenate([state.obs, *cols]).astype(jnp.float32)
        return state.replace(obs=obs, info=dict(state.info, expert=es))

    def reset_in(self, variant, rng):
        return self._with_phase(super().reset_in(variant, rng), expert_lib.init())

    def step(self, state, action):
        _, es = self.expert.act(state, state.info["expert"])  # its next phase, from state
        return self._with_phase(super().step(state, action), es)


def chunk_keys(i: int, batch: int) -> jax.Array:
    """The episode keys [batch] of ``generate``'s chunk i."""
    return jax.random.split(jax.random.PRNGKey(GEN_SEED + i), batch)


def episode_keys(episodes: int, batch: int) -> jax.Array:
    """The keys [episodes] that ``generate(..., episodes, batch, ...)`` rolled out."""
    return jnp.concatenate([chunk_keys(i, batch) for i in range(-(-episodes // batch))])[:episodes]


def generate(env: tabletop.TabletopEnv, episodes: int, batch: int, steps: int, noise=0.0) -> dict:
    """Expert episodes in state mode: S [N, T, D], A [N, T, 7], V [N, T], success [N].
    ``noise``: std of the executed actions' DART noise, a float or one per motion
    component (``rollout.make_rollout``)."""
    act, carry0 = demos.expert_actor(env)
    run = jax.jit(rollout.make_rollout(env, act, steps, record_obs=True, action_noise=noise))
    out: dict[str, list] = {"S": [], "A": [], "V": [], "success": []}
    t0 = time.time()
    for i in range(-(-episodes // batch)):
        final, traj = run(chunk_keys(i, batch), carry0)
        for k, v in (("S", traj.obs), ("A", traj.action), ("V", traj.valid)):
            out[k].append(np.asarray(v))
        out["success"].append(np.asarray(final.metrics["success"]))
        print(f"  expert {(i + 1) * batch}/{episodes}: {time.time() - t0:.0f} s", flush=True)
    return {k: np.concatenate(v)[:episodes] for k, v in out.items()}


def cached_episodes(env, cache: str, episodes: int, batch: int, steps: int, noise=0.0) -> dict:
    """``generate``'s episodes, read from the npz ``cache`` when it exists (its states must
    have this env's width) and written there after generating otherwise."""
    path = Path(cache) if cache else None
    if path and path.exists():
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
        print(f"expert episodes from {path}", flush=True)
        dim = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs.shape[-1]
        if data["S"].shape[-1] != dim:
            raise SystemExit(f"{path} holds {data['S'].shape[-1]}-D states, this env's are "
                             f"{dim}-D (made with other --commanded / --phase?)")  # fmt: skip
        return data
    data = generate(env, episodes, batch, steps, noise)
    if path:
        np.savez(path, **data)
    return data


def mlp_init(key: jax.Array, sizes: list[int]) -> list[tuple[jax.Array, jax.Array]]:
    keys = jax.random.split(key, len(sizes) - 1)
    return [
        (jax.random.normal(k, (a, b)) * np.sqrt(2.0 / a), jnp.zeros(b))
        for k, a, b in zip(keys, sizes[:-1], sizes[1:], strict=True)
    ]


def mlp(layers: list, x: jax.Array) -> jax.Array:
    for w, b in layers[:-1]:
        x = jax.nn.gelu(x @ w + b)
    w, b = layers[-1]
    return x @ w + b


def demo_pairs(data: dict, n: int, holdout: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(states, actions) of the valid steps of the first n successful episodes, the last
    ``holdout`` successful episodes excluded (see ``holdout_pairs``)."""
    ok = np.flatnonzero(data["success"] > 0)
    eps = ok[: max(len(ok) - holdout, 0)][:n]
    if len(eps) < n:
        raise ValueError(
            f"only {len(eps)} successful expert episodes"
            f"{f' besides the {holdout} held out' if holdout else ''}; --sizes asks for {n}"
        )
    keep = data["V"][eps] > 0
    return data["S"][eps][keep], data["A"][eps][keep]


def holdout_pairs(data: dict, holdout: int) -> tuple[np.ndarray, np.ndarray]:
    """(states, actions) of the valid steps of the last ``holdout`` successful episodes."""
    ok = np.flatnonzero(data["success"] > 0)
    eps = ok[len(ok) - holdout :] if holdout else ok[:0]
    keep = data["V"][eps] > 0
    return data["S"][eps][keep], data["A"][eps][keep]


def chunk_actions(actions: np.ndarray, valid: np.ndarray, h: int) -> np.ndarray:
    """Action chunks [N, T, h * 7]: at step t the actions of steps t .. t + h - 1, each
    step past the episode's last valid one taking that step's action (the expert's
    last). h = 1 gives the actions themselves."""
    n, t, a = actions.shape
    last = np.maximum((valid > 0).sum(1) - 1, 0)  # [N]
    idx = np.minimum(np.arange(t)[None, :, None] + np.arange(h), last[:, None, None])
    out = np.take_along_axis(actions, idx.reshape(n, t * h)[..., None], 1)
    return out.reshape(n, t, h * a)


def chunk_actor(params: dict, obs: jax.Array, carry: tuple, ensemble: float) -> tuple:
    """One control step of an MLP whose outputs [h * 7] are the actions of the next h
    steps: the action itself for h = 1, else ``agent.ensemble_step`` (temporal
    ensembling with weight ``ensemble``; < 0 open loop). ``carry`` =
    ``agent.ensemble_carry(h)``. Returns (action [7], carry)."""
    pred = mlp_action(params, obs).reshape(-1, 7)
    if pred.shape[0] == 1:
        return pred[0], carry
    return agent.ensemble_step(pred, carry, ensemble)


def relative_features(s, k: int):
    """The task-relative features of state vectors s [..., D] (layout of
    ``TabletopEnv._state_vector`` for a catalogue of k objects, the ``--commanded``
    columns kept at the end): proprio, the current task's object and reference (position
    relative to the hand, sin/cos yaw, on-table), family, offset, row sign, chain slot."""
    xp = jnp if isinstance(s, jax.Array) else np
    base = tabletop.PROPRIO_DIM + 6 * k
    objs = s[..., tabletop.PROPRIO_DIM : base].reshape(*s.shape[:-1], k, 6)
    ee = s[..., :3]

    def pick(one_hot):
        i = xp.argmax(one_hot, -1)[..., None, None]
        o = xp.take_along_axis(objs, xp.broadcast_to(i, (*i.shape[:-1], 6)), -2)[..., 0, :]
        return [o[..., :3] - ee, o[..., 3:]]

    a = pick(s[..., base + 5 : base + 5 + k])
    b = pick(s[..., base + 5 + k : base + 5 + 2 * k])
    rest = [s[..., base : base + 5], s[..., base + 5 + 2 * k :]]
    return xp.concatenate([s[..., : tabletop.PROPRIO_DIM], *a, *b, *rest], -1)


def mlp_action(params: dict, obs: jax.Array) -> jax.Array:
    """The fitted MLP's action for a state vector (normalised as in training), in [-1, 1]."""
    return jnp.clip(mlp(params["net"], (obs - params["mu"]) / params["sd"]), -1.0, 1.0)


_ADAM = optax.adam(1e-3)


@jax.jit
def _fit_steps(net, opt, x, y, idx, mu, sd):
    """Adam steps on the MSE over batches x[idx[i]], y[idx[i]]: one scan, one compile per
    data shape. Returns (net, last batch's MSE)."""

    def update(c, j):
        net, opt = c
        loss = lambda p: jnp.mean((mlp(p, (x[j] - mu) / sd) - y[j]) ** 2)
        value, grads = jax.value_and_grad(loss)(net)
        updates, opt = _ADAM.update(grads, opt)
        return (optax.apply_updates(net, updates), opt), value

    (net, _), values = jax.lax.scan(update, (net, opt), idx)
    return net, values[-1]


def fit(x: np.ndarray, y: np.ndarray, steps: int, seed: int) -> tuple[dict, float, int]:
    """The MLP fitted on (x, y) pairs (batches of 512 drawn with numpy's rng from seed):
    (params, final batch MSE, pairs)."""
    mu, sd = x.mean(0), x.std(0) + 1e-3
    net = mlp_init(jax.random.PRNGKey(seed), [x.shape[1], 256, 256, 256, y.shape[1]])
    idx = np.random.default_rng(seed).integers(0, len(x), (steps, 512))
    net, value = _fit_steps(net, _ADAM.init(net), x, y, idx, mu, sd)
    return {"net": net, "mu": jnp.asarray(mu), "sd": jnp.asarray(sd)}, float(value), len(x)


def make_dagger_rollout(env: tabletop.TabletopEnv, steps: int, feats=lambda s: s):
    """jit(run(keys [E], params) -> (states [E, T, D], expert labels [E, T, 7], valid [E, T])):
    the MLP drives, the expert's state machine runs alongside on the same states and
    labels every step with the action it would take (DAgger, Ross et al. 2011)."""
    ex = expert_lib.Expert(env)

    def one(key, params):
        state = env.reset_in(env.variant, key)

        def body(c, _):
            state, es, alive = c
            label, es = ex.act(state, es)
            nxt = env.step(state, mlp_action(params, feats(state.obs)))
            return (nxt, es, alive * (1.0 - nxt.done)), (state.obs, label, alive)

        _, out = jax.lax.scan(body, (state, expert_lib.init(), jnp.ones(())), None, steps)
        return out

    return jax.jit(jax.vmap(one, in_axes=(0, None)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--episodes", type=int, default=128, help="expert episodes generated")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--sizes", default="8,32,128", help="successful episodes per MLP")
    ap.add_argument("--eval-episodes", type=int, default=32)
    ap.add_argument("--steps", type=int, default=3000, help="Adam steps per MLP (batch 512)")
    ap.add_argument("--commanded", action="store_true", help="add the commanded pose")
    ap.add_argument("--phase", action="store_true",
                    help="add the expert's hidden state (an oracle: see OraclePhase)")  # fmt: skip
    ap.add_argument(
        "--dagger",
        type=int,
        default=0,
        help="DAgger iterations after the last size (--batch episodes each)",
    )
    ap.add_argument(
        "--holdout", type=int, default=8, help="successful episodes held out for a test MSE"
    )
    ap.add_argument("--features", choices=("raw", "relative"), default="raw")
    ap.add_argument(
        "--dart",
        type=float,
        default=0.0,
        help="std of noise on the expert's executed motions (labels stay clean)",
    )
    ap.add_argument("--six-dof", action="store_true",
                    help="env.upright off: roll and pitch executed (the world before it existed)")  # fmt: skip
    ap.add_argument("--dart-dims", default="0,1,2,3,4,5",
                    help="the motion components --dart noises (3, 4 = roll, pitch)")  # fmt: skip
    ap.add_argument("--replay", action="store_true", help="also roll out on the training episodes")
    ap.add_argument("--chunk", type=int, default=1,
                    help="actions per prediction: the MLP fits the next H expert actions")  # fmt: skip
    ap.add_argument("--ensemble", type=float, default=0.1,
                    help="temporal-ensembling weight m of chunks (ACT); -1 runs each chunk open loop")  # fmt: skip
    ap.add_argument("--families", default="", help="env.families (comma list; empty = all)")
    ap.add_argument("--cache", default="", help="npz of generated episodes (read if present)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    if args.chunk < 1 or (args.chunk > 1 and args.dagger):
        raise SystemExit("bc_state: --chunk must be >= 1, and 1 with --dagger (one label a state)")

    cfg = dataclasses.replace(
        config_lib.get_preset(args.preset).env,
        obs_mode="state",
        families=args.families,
        upright=not args.six_dof,
    )
    base = CommandedStateEnv if args.commanded else tabletop.TabletopEnv
    env_cls = type("StateEnv", (OraclePhase, base), {}) if args.phase else base
    env = env_cls(cfg, "seen", seed=0)
    steps = env.cfg.episode_steps
    dims = sorted({int(i) for i in args.dart_dims.split(",")})
    if not set(dims) <= set(range(6)):
        raise SystemExit(f"bc_state: --dart-dims {args.dart_dims}: motion components are 0-5")
    noise = np.zeros(6, np.float32)
    noise[dims] = args.dart
    data = cached_episodes(env, args.cache, args.episodes, args.batch, steps, noise)
    chunked = dict(data, A=chunk_actions(data["A"], data["V"], args.chunk))
    expert = ci95(data["success"])
    n_ok = int(data["success"].sum()) - args.holdout
    if dropped := [n for n in sizes if n > n_ok]:
        print(f"sizes {dropped} skipped: {n_ok} successful episodes besides the "
              f"{args.holdout} held out", flush=True)  # fmt: skip
    sizes = [n for n in sizes if n <= n_ok] or [n_ok]

    relative = functools.partial(relative_features, k=len(env.catalogue))
    feats = relative if args.features == "relative" else (lambda s: s)

    def act(state, carry, key):
        del key
        params, chunks = carry
        a, chunks = chunk_actor(params, feats(state.obs), chunks, args.ensemble)
        return a, (params, chunks)

    run = jax.jit(rollout.make_rollout(env, act, steps, record_obs=False))
    keys = jax.random.split(jax.random.PRNGKey(EVAL_SEED), args.eval_episodes)
    rows = []

    xh, yh = holdout_pairs(chunked, args.holdout)
    xh = feats(xh)

    all_keys = episode_keys(len(data["success"]), args.batch)

    def replay(params, n):
        """Success over the first min(n, E) training episodes, rolled out from their own
        initial states (keys cycled to E so the compiled rollout is shared)."""
        ok = np.flatnonzero(data["success"] > 0)
        train = ok[: max(len(ok) - args.holdout, 0)][:n][: args.eval_episodes]
        final, _ = run(
            all_keys[np.resize(train, args.eval_episodes)],
            (params, agent.ensemble_carry(args.chunk)),
        )
        return ci95(np.asarray(final.metrics["success"])[: len(train)])

    def evaluate(params, mse, pairs, label, n=0):
        t0 = time.time()
        final, _ = run(keys, (params, agent.ensemble_carry(args.chunk)))
        m = {k: np.asarray(v) for k, v in final.metrics.items()}
        s, e = ci95(m["success"]), ci95(m["spatial_error_cm"])
        r = replay(params, n) if args.replay and n else (math.nan, math.nan)
        err = (np.asarray(mlp_action(params, xh)) - yh) ** 2 if len(xh) else np.full((1, 7), np.nan)
        held, held_chunk = float(np.mean(err[:, :7])), float(np.mean(err))
        rows.append({"demos": label, "pairs": pairs, "train_mse": round(mse, 4),
                     "heldout_mse": round(held, 4), "heldout_chunk_mse": round(held_chunk, 4),
                     "success": round(100 * s[0], 1), "success_ci": round(100 * s[1], 1),
                     "spatial_error_cm": round(e[0], 1), "spatial_error_ci": round(e[1], 1),
                     "replay_success": round(100 * r[0], 1), "replay_success_ci": round(100 * r[1], 1),
                     "seconds": round(time.time() - t0)})  # fmt: skip
        print(rows[-1], flush=True)

    for n in sizes:
        x, y = demo_pairs(chunked, n, args.holdout)
        evaluate(*fit(feats(x), y, args.steps, seed=0), str(n), n)
    if args.dagger:
        dagger = make_dagger_rollout(env, steps, feats)
        x, y = demo_pairs(data, sizes[-1], args.holdout)
        params, _, _ = fit(feats(x), y, args.steps, seed=0)
        for it in range(1, args.dagger + 1):
            round_key = jax.random.fold_in(jax.random.PRNGKey(GEN_SEED + 7919), it)
            labelled = dagger(jax.random.split(round_key, args.batch), params)
            s_, l_, v_ = (np.asarray(a) for a in labelled)
            x, y = np.concatenate([x, s_[v_ > 0]]), np.concatenate([y, l_[v_ > 0]])
            params, mse, pairs = fit(feats(x), y, args.steps, seed=0)
            evaluate(params, mse, pairs, f"{sizes[-1]} + DAgger {it} x {args.batch}")

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    variant = (
        ("commanded_" if args.commanded else "")
        + ("phase_" if args.phase else "")
        + ("relative_" if args.features == "relative" else "")
    )
    variant += "".join(f"{f}_" for f in filter(None, args.families.split(",")))
    variant += "replay_" if args.replay else ""
    variant += "sixdof_" if args.six_dof else ""
    if args.chunk > 1:
        variant += f"chunk{args.chunk}_" + (
            "open_" if args.ensemble < 0 else f"m{args.ensemble:g}_".replace(".", "p")
        )
    variant += f"dart{args.dart:g}_".replace(".", "p") if args.dart else ""
    if args.dart and args.dart_dims != "0,1,2,3,4,5":
        variant += "dims" + args.dart_dims.replace(",", "") + "_"
    stem = out / f"bc_state_{variant}{args.preset}"
    with open(f"{stem}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = [
        provenance.header(
            f"Behaviour cloning from perfect state{' + commanded pose' if args.commanded else ''}"
            f"{' + the expert phase (oracle)' if args.phase else ''}"
            f"{', task-relative features' if args.features == 'relative' else ''}"
            f"{f', families {args.families}' if args.families else ''}"
            f"{', six-DoF control (env.upright off)' if args.six_dof else ''}, preset {args.preset}",
            args.preset,
        ),
        f"- expert: {args.episodes} seen-split episodes in state mode"
        f"{f' with DART noise {args.dart:g} on its executed motions' if args.dart else ''}"
        f"{f' (components {args.dart_dims})' if args.dart and args.dart_dims != '0,1,2,3,4,5' else ''}"
        ", success "
        f"{100 * expert[0]:.1f} ± {100 * expert[1]:.1f} %; an MLP (3 x 256) per row, fitted by "
        f"MSE ({args.steps} Adam steps, batch 512) on the first N successful episodes",
        *(
            [
                f"- action chunks: each MLP predicts the next {args.chunk} expert actions; "
                + (
                    f"each chunk runs open loop, a new one every {args.chunk} steps"
                    if args.ensemble < 0
                    else f"temporal ensembling of the last {args.chunk} chunks (weight exp("
                    f"{args.ensemble:g} i), i steps older)"
                )
                + "; train MSE is over the whole chunk, held-out MSE over its first action "
                "(the chunk's own in the CSV)"
            ]
            if args.chunk > 1
            else []
        ),
        f"- evaluation: the same {args.eval_episodes} fresh seen episodes ({steps} steps) for "
        "every row, mean actions; cells are mean ± 95 % (1.96 standard errors over episodes)",
        f"- held-out MSE: on the {args.holdout} successful episodes after all training sets "
        f"({len(xh)} pairs); their action variance (7 dims pooled) is "
        f"{float(np.var(yh)) if len(yh) else math.nan:.3f}",
        "",
        *(
            [
                f"- replay: each MLP rolled out from the initial states of its first "
                f"{args.eval_episodes} (or fewer) training episodes"
            ]
            if args.replay
            else []
        ),
        "",
        "| demonstrations | state-action pairs | train MSE | held-out MSE | seen success % | spatial error cm |"
        + (" training episodes replayed: success % |" if args.replay else ""),
        "|---|---|---|---|---|---|" + ("---|" if args.replay else ""),
    ]
    for r in rows:
        lines.append(f"| {r['demos']} | {r['pairs']} | {r['train_mse']} | {r['heldout_mse']} | {r['success']} ± "
                     f"{r['success_ci']} | {r['spatial_error_cm']} ± {r['spatial_error_ci']} |"
                     + (f" {r['replay_success']} ± {r['replay_success_ci']} |" if args.replay else ""))  # fmt: skip
    Path(f"{stem}.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {stem}.md / .csv")


if __name__ == "__main__":
    main()
