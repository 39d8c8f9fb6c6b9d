"""How many demonstrations does behaviour cloning need here, given perfect state?

    python research/bc_state.py [--preset tiny] [--episodes 320] [--batch 64]
        [--sizes 64,128,256] [--chunks 1,16] [--ensemble 0.1] [--dagger 2]
        [--eval-episodes 64] [--holdout 16] [--steps 3000] [--features relative|raw|egocentric|nearfield]
        [--input-noise 0.5] [--control integrator|hand] [--hand-step 0.02]
        [--replay | --no-replay] [--families F1,F2] [--six-dof] [--dart SIGMA]
        [--dart-dims 0,1,2,3,4,5] [--cache FILE] [--out research/results]

The learnability ceiling of the tabletop for behaviour cloning, without perception:
the scripted expert runs in ``obs_mode="state"`` (proprioception with the controller's
commanded pose, every object's pose, the current task's encoding: what the full policy
must infer from pixels, boxes and text) and an MLP (3 x 256, GELU) is fitted to its
actions by MSE. The defaults measure the whole table in one invocation:

- for each chunk size H of ``--chunks`` (1: one action per state; H > 1: the next H
  expert actions, run with temporal ensembling, below) and each N of ``--sizes``, an
  MLP fitted on the first N successful expert episodes of the "train" task bank;
- each followed by ``--dagger`` R rounds of DAgger (Ross et al. 2011; rows "N + DAgger
  r"): the current MLP drives ``--batch`` episodes of the "dagger" bank in closed loop
  (with its chunk ensembling), the expert labels every visited state (``Expert.act`` on
  that state: exact, the expert has no memory), the labelled states join that size's
  training set and the MLP is refitted from scratch on the aggregate (same steps, same
  seed). For H > 1 the label of the visited state t is the expert's labels at the
  visited states t .. t + H - 1 of that episode (``dagger_pairs``: the chunk the expert
  would have produced along the path the policy actually took, the last valid step's
  label repeated past the episode's end), the standard choice for chunked DAgger;
- every row rolled out closed loop on the same ``--eval-episodes`` episodes of the
  "eval" bank (``svm_jax.env.bank.ROLES``: layouts disjoint from the training ones)
  and, with ``--replay`` (default), from the exact initial states of its first
  ``--eval-episodes`` training episodes on the train bank (the reset keys of the
  expert's episodes): reproduction of what it was fitted on against generalisation;
- the expert itself on the same eval episodes (row "expert"): the reference of "of
  expert", the row's seen success over the expert's on the same layouts;
- where each row fails: of its failed eval episodes, the count per task family
  (``demos.family_of`` of the bank entry) and per expert mode at the episode's last
  step (``Expert.mode``: approach, holding, placed, push: approach, push: low, idle).

One compiled closed-loop program per chunk size serves all of it: the MLP's parameters,
its ensemble carry and the expert/learner switch (``rollout.mixture``'s beta: 1 drives
with the expert, 0 with the MLP, and the expert labels every state either way) are its
inputs, and one call rolls out up to three groups of ``--batch`` episodes, each on its
own bank (a row's eval, replay and DAgger episodes together). The expert's training
episodes come from the same program (beta = 1) unless ``--dart`` noises them.

``--holdout K`` keeps the last K successful episodes out of every training set; each
row reports the MLP's MSE on their state-action pairs beside the train MSE, which
separates "cannot fit" from "does not generalise" (open loop). ``--episodes`` must give
the largest size + K successes; sizes with too few are skipped (and said so).

``--features relative`` (default) fits on the task-relative part of the state:
proprioception, the current task's object and reference (position relative to the hand,
sin/cos yaw, on-table), the task family, offset, row sign and chain position; the other
objects and the identity one-hots are dropped (``relative_features``). ``raw`` fits on
the whole state vector; ``egocentric`` is ``relative`` without the hand's x and y (every
position then relative to the hand: nothing to key a memorised path on); ``nearfield``
adds tanh(v / 2 cm) of the task object's offset from the hand and from its target
(``nearfield_features``: resolution where the expert's funnels decide).

``--input-noise S`` (default 0.5): every fitting batch's normalised inputs get N(0, S^2)
noise, the labels stay clean (a smoothness prior; it halved the held-out MSE, BUILD_NOTES).

``--ensemble M``: a chunk i steps older weighs exp(M i) in the executed mean (ACT, Zhao
et al. 2023); -1 runs each chunk open loop instead.

``--control hand --hand-step S`` runs the env (expert and MLP alike) with each action
applied to the measured hand pose, S metres per unit (``env.control`` / ``env.hand_step``):
the expert's labels are then a function of the hand and the objects alone, with no
controller state in them.

``--six-dof`` turns ``env.upright`` off: the MLP's roll and pitch are executed (the
expert keeps the hand upright, so its demonstrations never show a tilt corrected).

``--dart SIGMA`` generates the expert's episodes with N(0, SIGMA^2) noise on its
executed motions (``--dart-dims`` of them) while recording its clean actions (DART,
Laskey et al. 2017).

``--families`` restricts the seen split to some task families (``env.families``).
``--cache FILE`` keeps the expert's episodes in an npz (read when present; with
``--replay`` it must come from the same ``--batch``, whose keys it replays).

The full VLA policy sees less than this MLP (no object identities, no 3-D object
positions, no task encoding), so its success with N demonstrations is, at best, about
this one's. Writes ``bc_state_<variant>_<preset>.md`` / ``.csv``.
"""

from __future__ import annotations

import argparse
import collections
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

from svm_jax import agent, report  # noqa: E402
from svm_jax import config as config_lib  # noqa: E402
from svm_jax.data import demos  # noqa: E402
from svm_jax.env import expert as expert_lib  # noqa: E402
from svm_jax.env import rollout, tabletop  # noqa: E402
from svm_jax.report import ci95, fmt_rate, rate_ci  # noqa: E402

GEN_SEED, EVAL_KEY, DAGGER_KEY = 100, 999, 100 + 7919
"""Roots of the episode keys (which bank entry, the reset's noise) of the expert's
episodes, of the evaluation and of the DAgger rounds; which bank they index is the
variant's role."""

FIELDS = ("S", "A", "V", "success", "spatial_error_cm", "index", "mode")
"""What a closed-loop rollout returns per episode: states S [T, D], the expert's labels
A [T, 7], valid V [T], success, spatial error (cm), bank index, the expert's mode at the
last step."""


# ----- episode keys ----------------------------------------------------------------------
def chunk_keys(i: int, batch: int) -> jax.Array:
    """The keys [batch] of the expert episodes' chunk i."""
    return jax.random.split(jax.random.PRNGKey(GEN_SEED + i), batch)


def episode_keys(episodes: int, batch: int) -> jax.Array:
    """The keys [episodes] of the expert's episodes (chunks of ``batch``)."""
    return jnp.concatenate([chunk_keys(i, batch) for i in range(-(-episodes // batch))])[:episodes]


def dagger_keys(r: int, batch: int) -> jax.Array:
    """The keys [batch] of DAgger round r (the same for every size and chunk size)."""
    return jax.random.split(jax.random.fold_in(jax.random.PRNGKey(DAGGER_KEY), r), batch)


# ----- the closed loop -------------------------------------------------------------------
def chunk_actor(params: dict, obs: jax.Array, carry: tuple, ensemble: float) -> tuple:
    """One control step of an MLP whose outputs [h * 7] are the actions of the next h
    steps: the action itself for h = 1, else ``agent.ensemble_step`` (temporal
    ensembling with weight ``ensemble``; < 0 open loop). ``carry`` =
    ``agent.ensemble_carry(h)``. Returns (action [7], carry)."""
    pred = mlp_action(params, obs).reshape(-1, 7)
    if pred.shape[0] == 1:
        return pred[0], carry
    return agent.ensemble_step(pred, carry, ensemble)


def make_closed_loop(env, h: int, ensemble: float, feats, steps: int, noise=0.0):
    """jit(run(keys [G, B], variants [G], params, beta) -> {FIELDS: [G, B, ...]}).

    ``rollout.mixture`` of the MLP (chunk size h, its ensemble carry started fresh) and
    the expert: beta = 1 drives with the expert, 0 with the MLP; the expert labels every
    state either way (A). Group g rolls out keys[g] on variants[g]'s bank (the variants
    stacked on a leading axis); ``noise``: DART noise on the executed motions."""
    ex = expert_lib.Expert(env)

    def learner(state, carry, key):
        del key
        params, chunks = carry
        a, chunks = chunk_actor(params, feats(state.obs), chunks, ensemble)
        return a, (params, chunks)

    act = rollout.mixture(learner, ex.act)
    roll = rollout.make_rollout(env, act, steps, record_obs=True, action_noise=noise)

    def group(keys, variant, carry0):
        final, traj = roll(keys, carry0, variant)
        mode = jax.vmap(lambda s: ex.mode(ex.view(s)))(final)
        m = final.metrics
        vals = (traj.obs, traj.action.label, traj.valid, m["success"], m["spatial_error_cm"],
                final.info["ep"].index, mode)  # fmt: skip
        return dict(zip(FIELDS, vals, strict=True))

    def run(keys, variants, params, beta):
        learner0 = (params, agent.ensemble_carry(h))
        carry0 = rollout.mixture_carry(beta, learner0, expert_lib.init())
        return jax.vmap(group, in_axes=(0, 0, None))(keys, variants, carry0)

    return jax.jit(run)


def roll(run, jobs: list, params: dict, beta: float, width: int, groups: int) -> list[dict]:
    """Every job (keys [n], variant) rolled out by ``run`` (``make_closed_loop``'s), packed
    into calls of ``groups`` x ``width`` episodes (a job's keys cut into slots of
    ``width``, the last padded with its own keys; empty slots repeat the first one) so
    that every call has one shape. Returns one {FIELDS: numpy [n, ...]} per job."""
    slots = []  # (job, keys [width], real episodes)
    for j, (keys, _) in enumerate(jobs):
        for s in range(0, len(keys), width):
            part = keys[s : s + width]
            slots.append((j, part[np.arange(width) % len(part)], len(part)))
    parts: list[list[dict]] = [[] for _ in jobs]
    for c in range(0, len(slots), groups):
        call = slots[c : c + groups]
        call += [call[0]] * (groups - len(call))
        variants = jax.tree.map(lambda *v: jnp.stack(v), *(jobs[j][1] for j, _, _ in call))
        out = run(jnp.stack([k for _, k, _ in call]), variants, params, jnp.float32(beta))
        out = {f: np.asarray(v) for f, v in out.items()}
        for g, (j, _, n) in enumerate(call[: len(slots) - c]):
            parts[j].append({f: v[g, :n] for f, v in out.items()})
    return [{f: np.concatenate([p[f] for p in ps]) for f in FIELDS} for ps in parts]


def cached_episodes(cache: str, dim: int, make) -> dict:
    """The expert's episodes: read from the npz ``cache`` when it exists (its states must
    be ``dim`` wide), else ``make()``, written to ``cache`` when one is named."""
    path = Path(cache) if cache else None
    if path and path.exists():
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
        print(f"expert episodes from {path}", flush=True)
        if data["S"].shape[-1] != dim:
            raise SystemExit(f"{path} holds {data['S'].shape[-1]}-D states, this env's are "
                             f"{dim}-D (made before the state layout changed?)")  # fmt: skip
        return data
    data = make()
    if path:
        np.savez(path, **data)
    return data


# ----- the MLP ---------------------------------------------------------------------------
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


def init_params(seed: int, d_in: int, d_out: int) -> dict:
    """An unfitted MLP [d_in] -> [d_out] with identity normalisation (the shapes ``fit``
    returns: what the expert's rollouts carry as the unused learner)."""
    net = mlp_init(jax.random.PRNGKey(seed), [d_in, 256, 256, 256, d_out])
    return {"net": net, "mu": jnp.zeros(d_in, jnp.float32), "sd": jnp.ones(d_in, jnp.float32)}


def mlp_action(params: dict, obs: jax.Array) -> jax.Array:
    """The fitted MLP's action for a state vector (normalised as in training), in [-1, 1]."""
    return jnp.clip(mlp(params["net"], (obs - params["mu"]) / params["sd"]), -1.0, 1.0)


_ADAM = optax.adam(1e-3)
INPUT_NOISE = 0.5
"""Default std of the Gaussian noise on normalised MLP inputs while fitting (see
``fit``; chosen by held-out MSE, BUILD_NOTES)."""


@jax.jit
def _fit_steps(net, opt, x, y, idx, mu, sd, noise, key):
    """Adam steps on the MSE over batches x[idx[i]], y[idx[i]], each normalised input
    perturbed by N(0, noise^2): one scan, one compile per data shape. Returns (net, last
    batch's MSE)."""

    def update(c, j):
        net, opt, key = c
        key, k = jax.random.split(key)
        xb = (x[j] - mu) / sd + noise * jax.random.normal(k, (j.shape[0], x.shape[1]))
        loss = lambda p: jnp.mean((mlp(p, xb) - y[j]) ** 2)
        value, grads = jax.value_and_grad(loss)(net)
        updates, opt = _ADAM.update(grads, opt)
        return (optax.apply_updates(net, updates), opt, key), value

    (net, _, _), values = jax.lax.scan(update, (net, opt, key), idx)
    return net, values[-1]


def fit(
    x: np.ndarray, y: np.ndarray, steps: int, seed: int, noise: float = 0.0
) -> tuple[dict, float, int]:
    """The MLP fitted on (x, y) pairs (batches of 512 drawn with numpy's rng from seed):
    (params, final batch MSE, pairs). ``noise``: the std of Gaussian noise added to every
    normalised input of a batch (a smoothness prior: the fitted actions vary little
    within noise of a demonstrated state). The arrays are zero-padded to a power of two
    (never drawn), so growing DAgger sets share a few compiles."""
    mu, sd = x.mean(0), x.std(0) + 1e-3
    params = init_params(seed, x.shape[1], y.shape[1])
    n = len(x)
    pad = lambda a: np.concatenate([a, np.zeros((2 ** math.ceil(math.log2(n)) - n, *a.shape[1:]), a.dtype)])  # fmt: skip
    idx = np.random.default_rng(seed).integers(0, n, (steps, 512))
    net, value = _fit_steps(
        params["net"], _ADAM.init(params["net"]), pad(x), pad(y), idx, mu, sd,
        jnp.float32(noise), jax.random.PRNGKey(seed),
    )  # fmt: skip
    return {"net": net, "mu": jnp.asarray(mu), "sd": jnp.asarray(sd)}, float(value), n


# ----- training pairs --------------------------------------------------------------------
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


def dagger_pairs(ep: dict, h: int) -> tuple[np.ndarray, np.ndarray]:
    """(visited states [M, D], chunk labels [M, h * 7]) of closed-loop episodes ep labelled
    by the expert (S [E, T, D], A [E, T, 7] the expert's action at each visited state,
    V [E, T]): the label of the visited state t is the expert's labels at the visited
    states t .. t + h - 1 of its episode (``chunk_actions``: the last valid one repeated
    past the episode's end)."""
    keep = ep["V"] > 0
    return ep["S"][keep], chunk_actions(ep["A"], ep["V"], h)[keep]


def relative_features(s, k: int):
    """The task-relative features of state vectors s [..., D] (layout of
    ``TabletopEnv._state_vector`` for a catalogue of k objects): proprio (PROPRIO_DIM
    columns, the commanded pose included), the current task's object and reference
    (position relative to the hand, sin/cos yaw, on-table), family, offset, row sign,
    chain slot."""
    xp = jnp if isinstance(s, jax.Array) else np
    lay = tabletop.state_layout(k)
    objs = s[..., lay.objects].reshape(*s.shape[:-1], k, 6)
    ee = s[..., :3]

    def pick(one_hot):
        i = xp.argmax(one_hot, -1)[..., None, None]
        o = xp.take_along_axis(objs, xp.broadcast_to(i, (*i.shape[:-1], 6)), -2)[..., 0, :]
        return [o[..., :3] - ee, o[..., 3:]]

    a, b = pick(s[..., lay.a]), pick(s[..., lay.b])
    rest = [s[..., lay.family], s[..., lay.offset.start :]]  # offset, row sign, chain slot
    return xp.concatenate([s[..., lay.proprio], *a, *b, *rest], -1)


def egocentric_features(s, k: int):
    """``relative_features`` without the hand's x and y (its first two columns): every
    horizontal position is then relative to the hand."""
    return relative_features(s, k)[..., 2:]


NEAR_SCALE = 0.02
"""Length (m) of the near-field features' tanh: one unit of the expert's motion."""


def nearfield_features(s, k: int):
    """``relative_features`` plus the near field at the expert's resolution: tanh(v / 2 cm)
    of the task object's position relative to the hand and of its offset from its target
    (the reference's position plus the task offset in xy, the offset's absolute height in
    z). Normalised by their spread over a whole episode, centimetre errors near an object
    are a small fraction of one unit; here they span the tanh's linear range."""
    xp = jnp if isinstance(s, jax.Array) else np
    p = config_lib.PROPRIO_DIM
    r = relative_features(s, k)
    a, b = r[..., p : p + 3], r[..., p + 6 : p + 9]  # task object, reference: rel. to the hand
    off = s[..., tabletop.state_layout(k).offset]
    z = a[..., 2:] + s[..., 2:3] - off[..., 2:]  # the object's height over its target height
    to_target = xp.concatenate([(b + off - a)[..., :2], z], -1)
    near = xp.tanh(xp.concatenate([a, to_target], -1) / NEAR_SCALE)
    return xp.concatenate([r, near], -1)


# ----- the report ------------------------------------------------------------------------
def counts(names: list[str]) -> str:
    """How often each name occurs, most frequent first (ties by name): "push 3, inside 1";
    "-" for none."""
    c = sorted(collections.Counter(names).items(), key=lambda kv: (-kv[1], kv[0]))
    return ", ".join(f"{k} {v}" for k, v in c) or "-"


def failures(ep: dict, specs: list) -> tuple[str, str]:
    """(by family, by mode) of the failed episodes of ep (success, index into the bank
    whose ``specs`` they drew, the expert's mode at the last step): "push 3/4, inside 1/2"
    (failed / episodes of the family, most failures first) and a ``counts`` string."""
    fail = np.asarray(ep["success"]) <= 0
    every = [demos.family_of(specs[int(i)]) for i in np.asarray(ep["index"])]
    total = collections.Counter(every)
    failed = sorted(collections.Counter(f for f, x in zip(every, fail, strict=True) if x).items(),
                    key=lambda kv: (-kv[1], kv[0]))  # fmt: skip
    fams = ", ".join(f"{k} {v}/{total[k]}" for k, v in failed) or "-"
    modes = [expert_lib.MODES[int(m)] for m in np.asarray(ep["mode"])[fail]]
    return fams, counts(modes)


def pct(r: tuple[float, float, float]) -> list[float]:
    """(rate, lo, hi) in per cent, one decimal."""
    return [round(100 * v, 1) for v in r]


def make_row(label: dict, ev: dict, rep: dict | None, fit_out: tuple, held: tuple, specs) -> dict:
    """One CSV row: ``label`` (chunk, demos, dagger), then the fit's MSEs, the eval
    episodes' success and failures, the replay's success."""
    mse, pairs, held_first, held_chunk = fit_out[1], fit_out[2], *held
    s, r = pct(rate_ci(ev["success"])), pct(rate_ci(rep["success"]) if rep else (math.nan,) * 3)
    e = ci95(ev["spatial_error_cm"])
    fam, mode = failures(ev, specs)
    return {**label, "pairs": pairs, "train_mse": round(mse, 4), "heldout_mse": round(held_first, 4),
            "heldout_chunk_mse": round(held_chunk, 4),
            "success": s[0], "success_lo": s[1], "success_hi": s[2],
            "replay_success": r[0], "replay_lo": r[1], "replay_hi": r[2],
            "replay_episodes": len(rep["success"]) if rep else 0,
            "spatial_error_cm": round(e[0], 1), "spatial_error_ci": round(e[1], 1),
            "failures_by_family": fam, "failures_by_mode": mode}  # fmt: skip


def _cell(v) -> str:
    """A table cell: "-" for an empty or nan value."""
    return "-" if v == "" or (isinstance(v, float) and math.isnan(v)) else str(v)


def table(rows: list[dict], replay: bool) -> list[str]:
    """The Markdown table of the rows (the expert's first: "of expert" divides by it)."""
    ref = rows[0]["success"]
    cols = ["chunk", "demos", "DAgger rounds", "state-action pairs", "train MSE", "held-out MSE",
            "seen success % [95 %]", *(["replay success % [95 %]"] if replay else []),
            "of expert %", "failures by family", "failures by mode"]  # fmt: skip
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        rep = f"{r['replay_success']} [{r['replay_lo']}, {r['replay_hi']}]"
        vals = [*(_cell(r[k]) for k in ("chunk", "demos", "dagger", "pairs", "train_mse",
                                        "heldout_mse")),
                f"{r['success']} [{r['success_lo']}, {r['success_hi']}]",
                *([rep if r["replay_episodes"] else "-"] if replay else []),
                _cell(round(100 * r["success"] / ref, 1) if ref > 0 else math.nan),
                r["failures_by_family"], r["failures_by_mode"]]  # fmt: skip
        out.append("| " + " | ".join(vals) + " |")
    return out


def variant_name(args) -> str:
    """The file stem's variant: features, families, options off their defaults, chunks,
    DAgger rounds, DART."""
    parts = [args.features, *filter(None, args.families.split(","))]
    parts += [] if args.replay else ["noreplay"]
    if args.control != "integrator":
        parts.append(f"{args.control}{args.hand_step:g}".replace(".", "p"))
    parts += ["sixdof"] if args.six_dof else []
    if args.input_noise != INPUT_NOISE:
        parts.append(f"noise{args.input_noise:g}".replace(".", "p"))
    parts.append("chunks" + "-".join(str(h) for h in args.chunks))
    if any(h > 1 for h in args.chunks) and args.ensemble != 0.1:
        parts.append("open" if args.ensemble < 0 else f"m{args.ensemble:g}".replace(".", "p"))
    parts += [f"dagger{args.dagger}"] if args.dagger else []
    if args.dart:
        parts.append(f"dart{args.dart:g}".replace(".", "p"))
        parts += (
            ["dims" + args.dart_dims.replace(",", "")] if args.dart_dims != "0,1,2,3,4,5" else []
        )
    return "_".join(parts)


def header_lines(args, data: dict, steps: int, held: int) -> list[str]:
    """The table's description under the provenance header."""
    ens = ("each chunk open loop, a new one every H steps" if args.ensemble < 0 else
           f"temporal ensembling of the last H chunks, weight exp({args.ensemble:g} i) i steps older")  # fmt: skip
    dart = f" with DART noise {args.dart:g} on motions {args.dart_dims}" if args.dart else ""
    return [
        f'- expert: {len(data["success"])} episodes of the "train" bank in state mode{dart}, '
        f"success {fmt_rate(data['success'])} % [Wilson 95 %]; a size N trains on the first N "
        f"successful ones, the last {args.holdout} are held out ({held} pairs: held-out MSE, "
        "over a chunk's first action; the whole chunk's in the CSV)",
        f"- MLP 3 x 256 GELU on {args.features} features, {args.steps} Adam steps (batch 512, "
        f"lr 1e-3, N(0, {args.input_noise:g}^2) noise on the normalised inputs) per row, "
        "refitted from scratch; chunk H > 1 predicts the next H expert "
        f"actions, executed by {ens}; train MSE: the last batch's, over the whole chunk",
        f"- DAgger round r: the previous row's MLP drives {args.batch} episodes of the "
        '"dagger" bank in closed loop, the expert labels every visited state (a chunk\'s '
        "label at visited state t: the expert's labels at t .. t + H - 1 of that episode), "
        "the labelled states join the size's training set",
        f"- seen success: the same {args.eval_episodes} episodes ({steps} steps) of the "
        '"eval" bank (no training layout) for every row, mean actions; replay: the row\'s '
        f"first min(N, {args.eval_episodes}) training episodes from their initial states on "
        "the train bank; of expert: seen success over the expert's on the same layouts",
        "- failures (of the seen episodes): failed / episodes per task family, and count per expert mode at the "
        "episode's last step (`Expert.mode`)",
        "",
    ]


# ----- main ------------------------------------------------------------------------------
def parse(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--episodes", type=int, default=320, help="expert episodes generated")
    ap.add_argument("--batch", type=int, default=64,
                    help="episodes per rollout group (and per DAgger round)")  # fmt: skip
    ap.add_argument("--sizes", default="64,128,256", help="successful episodes per MLP")
    ap.add_argument("--chunks", default="1,16", help="actions per prediction, one set of rows each")
    ap.add_argument("--ensemble", type=float, default=0.1,
                    help="temporal-ensembling weight m of chunks (ACT); -1 runs each chunk open loop")  # fmt: skip
    ap.add_argument("--dagger", type=int, default=2, help="DAgger rounds after every size")
    ap.add_argument("--eval-episodes", type=int, default=64)
    ap.add_argument("--holdout", type=int, default=16,
                    help="successful episodes held out for a test MSE")  # fmt: skip
    ap.add_argument("--steps", type=int, default=3000, help="Adam steps per MLP (batch 512)")
    ap.add_argument("--features", choices=("raw", "relative", "egocentric", "nearfield"),
                    default="relative")  # fmt: skip
    ap.add_argument("--input-noise", type=float, default=INPUT_NOISE,
                    help="std of noise on the normalised inputs while fitting")  # fmt: skip
    ap.add_argument("--replay", action=argparse.BooleanOptionalAction, default=True,
                    help="also roll out from the training episodes' initial states")  # fmt: skip
    ap.add_argument("--families", default="", help="env.families (comma list; empty = all)")
    ap.add_argument(
        "--control",
        choices=("integrator", "hand"),
        default="integrator",
        help="env.control: what an action moves (BUILD_NOTES, The world)",
    )
    ap.add_argument(
        "--hand-step",
        type=float,
        default=config_lib.EnvConfig.hand_step,
        help="env.hand_step: metres per unit action under --control hand",
    )
    ap.add_argument("--six-dof", action="store_true",
                    help="env.upright off: roll and pitch executed")  # fmt: skip
    ap.add_argument("--dart", type=float, default=0.0,
                    help="std of noise on the expert's executed motions (labels stay clean)")  # fmt: skip
    ap.add_argument("--dart-dims", default="0,1,2,3,4,5",
                    help="the motion components --dart noises (3, 4 = roll, pitch)")  # fmt: skip
    ap.add_argument("--cache", default="", help="npz of generated episodes (read if present)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = ap.parse_args(argv)
    args.sizes = [int(s) for s in args.sizes.split(",")]
    args.chunks = [int(h) for h in args.chunks.split(",")]
    if min(args.chunks) < 1 or args.dagger < 0:
        raise SystemExit("bc_state: --chunks must be >= 1 and --dagger >= 0")
    return args


def n_groups(args) -> int:
    """Rollout groups per call: a row's eval, replay (``--replay``) and DAgger episodes."""
    return 1 + args.replay + (args.dagger > 0)


def expert_row(ev: dict, specs: list) -> dict:
    """The reference row: the expert on the eval episodes."""
    s, e = pct(rate_ci(ev["success"])), ci95(ev["spatial_error_cm"])
    fam, mode = failures(ev, specs)
    nan = math.nan
    return {"chunk": "", "demos": "expert", "dagger": "", "pairs": "", "train_mse": nan,
            "heldout_mse": nan, "heldout_chunk_mse": nan,
            "success": s[0], "success_lo": s[1], "success_hi": s[2],
            "replay_success": nan, "replay_lo": nan, "replay_hi": nan, "replay_episodes": 0,
            "spatial_error_cm": round(e[0], 1), "spatial_error_ci": round(e[1], 1),
            "failures_by_family": fam, "failures_by_mode": mode, "seconds": 0}  # fmt: skip


def size_rows(args, h: int, n: int, chunked: dict, run, jobs: dict, feats, specs) -> list[dict]:
    """The rows of chunk size h, size n: the MLP on the first n successful episodes, then
    after each DAgger round. ``jobs``: (keys, variant) of "eval", "replay", "dagger" r (a
    function of r); one ``roll`` call per row serves its eval, replay and next round."""
    x, y = demo_pairs(chunked, n, args.holdout)
    xh, yh = holdout_pairs(chunked, args.holdout)
    rows, t0 = [], time.time()
    fitted = fit(feats(x), y, args.steps, seed=0, noise=args.input_noise)
    for r in range(args.dagger + 1):
        want = [jobs["eval"], *([jobs["replay"]] if args.replay else [])]
        want += [jobs["dagger"](r + 1)] if r < args.dagger else []
        outs = roll(run, want, fitted[0], 0.0, args.batch, n_groups(args))
        err = (np.asarray(mlp_action(fitted[0], feats(xh))) - yh) ** 2 if len(xh) else np.full((1, 7), np.nan)  # fmt: skip
        held = (float(np.mean(err[:, :7])), float(np.mean(err)))
        rep = outs[1] if args.replay else None
        row = make_row({"chunk": h, "demos": n, "dagger": r}, outs[0], rep, fitted, held, specs)
        rows.append({**row, "seconds": round(time.time() - t0)})
        print(rows[-1], flush=True)
        if r < args.dagger:  # aggregate the round's labelled states, refit from scratch
            t0 = time.time()
            dx, dy = dagger_pairs(outs[-1], h)
            x, y = np.concatenate([x, dx]), np.concatenate([y, dy])
            fitted = fit(feats(x), y, args.steps, seed=0, noise=args.input_noise)
    return rows


def main(argv=None) -> None:
    args = parse(argv)
    cfg = dataclasses.replace(
        config_lib.get_preset(args.preset).env,
        obs_mode="state", families=args.families, upright=not args.six_dof,
        control=args.control, hand_step=args.hand_step,
    )  # fmt: skip
    env = tabletop.TabletopEnv(cfg, "seen", seed=0, role="train")  # demos and their replay
    banks = {r: tabletop.TabletopEnv(cfg, "seen", seed=0, role=r) for r in ("eval", "dagger")}
    steps, k = env.cfg.episode_steps, len(env.catalogue)
    relative = functools.partial(relative_features, k=k)
    feats = {"relative": relative, "raw": lambda s: s,
             "egocentric": functools.partial(egocentric_features, k=k),
             "nearfield": functools.partial(nearfield_features, k=k)}[args.features]  # fmt: skip
    d_feat = feats(np.zeros((1, env.state_obs_size), np.float32)).shape[-1]
    runs = {h: make_closed_loop(env, h, args.ensemble, feats, steps) for h in args.chunks}
    h0 = args.chunks[0]
    unfitted = init_params(0, d_feat, 7 * h0)  # the expert drives: the learner's shapes only
    expert_roll = lambda run, jobs: roll(run, jobs, unfitted, 1.0, args.batch, n_groups(args))

    # the expert's training episodes (with --dart: their own compile, noised)
    dims = sorted({int(i) for i in args.dart_dims.split(",")})
    if not set(dims) <= set(range(6)):
        raise SystemExit(f"bc_state: --dart-dims {args.dart_dims}: motion components are 0-5")
    noise = np.zeros(6, np.float32)
    noise[dims] = args.dart
    gen = make_closed_loop(env, h0, args.ensemble, feats, steps, noise) if args.dart else runs[h0]
    all_keys = episode_keys(args.episodes, args.batch)
    t0 = time.time()
    make = lambda: expert_roll(gen, [(all_keys, env.variant)])[0]
    data = cached_episodes(args.cache, env.state_obs_size, make)
    print(f"expert: {fmt_rate(data['success'])} % of {len(data['success'])} train-bank "
          f"episodes ({time.time() - t0:.0f} s)", flush=True)  # fmt: skip
    n_ok = int(data["success"].sum()) - args.holdout
    if dropped := [n for n in args.sizes if n > n_ok]:
        print(f"sizes {dropped} skipped: {n_ok} successful episodes besides the "
              f"{args.holdout} held out", flush=True)  # fmt: skip
    sizes = [n for n in args.sizes if n <= n_ok] or [n_ok]

    specs = banks["eval"].bank.specs
    eval_keys = jax.random.split(jax.random.PRNGKey(EVAL_KEY), args.eval_episodes)
    jobs = {"eval": (eval_keys, banks["eval"].variant)}
    rows = [expert_row(expert_roll(runs[h0], [jobs["eval"]])[0], specs)]
    print(rows[-1], flush=True)
    ok = np.flatnonzero(data["success"] > 0)
    jobs["dagger"] = lambda r: (dagger_keys(r, args.batch), banks["dagger"].variant)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"bc_state_{variant_name(args)}_{args.preset}"
    title = f"Behaviour cloning from perfect state: demonstrations, chunks, DAgger; preset {args.preset}"
    n_held = len(holdout_pairs(data, args.holdout)[0])

    def write(rows: list[dict], done: bool) -> None:
        """The md + csv of the rows so far (rewritten after every size: a run cut off
        keeps what it measured, and says so)."""
        with open(f"{stem}.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        head = report.header(title, args.preset).rstrip("\n")
        state = [] if done else ["- incomplete: the run had not finished when this was written"]
        lines = [
            head,
            "",
            *state,
            *header_lines(args, data, steps, n_held),
            *table(rows, args.replay),
        ]
        Path(f"{stem}.md").write_text("\n".join(lines) + "\n")

    for h in args.chunks:
        chunked = dict(data, A=chunk_actions(data["A"], data["V"], h))
        for n in sizes:
            train = ok[: max(len(ok) - args.holdout, 0)][:n][: args.eval_episodes]
            jobs["replay"] = (all_keys[train], env.variant)
            rows += size_rows(args, h, n, chunked, runs[h], jobs, feats, specs)
            write(rows, done=False)
    write(rows, done=True)
    print(f"wrote {stem}.md / .csv")


if __name__ == "__main__":
    main()
