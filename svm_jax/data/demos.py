"""Demonstrations from the scripted expert: generation, storage, loading.

``python -m svm_jax.data.demos --preset tiny`` rolls the expert out in batched
MJX worlds, writes the episodes and prints the success rate and spatial error
per task family.

On-disk format (a directory):
- ``episodes.npz``: arrays with leading axes [N, T] (episodes, control steps):
  ``rgb`` uint8 [N, T, H, W, 3]; ``depth`` float16 [N, T, H, W, 1] (metres);
  ``boxes`` [N, T, K, 4]; ``box_mask`` [N, T, K]; ``poses`` [N, T, K, K, 4];
  ``hand_poses`` [N, T, K, 4];
  ``proprio`` [N, T, P]; ``actions`` [N, T, 7] in [-1, 1]; ``valid`` [N, T]
  (1 while the episode runs); per episode ``tokens`` [N, L] int32,
  ``token_mask`` [N, L], ``success`` [N], ``spatial_error_cm`` [N],
  ``subtasks`` [N], ``n_subtasks`` [N], ``bank_index`` [N]. A DAgger round
  (``svm_jax.train``) records the expert's labels as ``actions`` and adds what ran:
  ``executed`` [N, T, 7] and ``followed`` [N, T] (1 where that was the expert's).
- ``meta.json``: split, preset, seed, the task bank's role (``bank.ROLES``;
  demonstrations are drawn from "train"), the env config, and per episode the
  instruction text, the task spec (JSON form of ``svm_jax.env.spec``), the
  scene (colour, shape, size per catalogue slot) and the task family.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from svm_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

set_mjx_cpu_flags()  # before jax is imported

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from svm_jax.config import EnvConfig, get_preset  # noqa: E402
from svm_jax.env import expert as expert_lib  # noqa: E402
from svm_jax.env import rollout, tabletop  # noqa: E402
from svm_jax.env.spec import ChainSpec  # noqa: E402

OBS_FIELDS = ("rgb", "depth", "boxes", "box_mask", "poses", "hand_poses", "proprio")


def family_of(spec: Any) -> str:
    return "long_horizon" if isinstance(spec, ChainSpec) else spec.family


_EXPERTS: dict[tuple, rollout.ActFn] = {}


def expert_actor(env: tabletop.TabletopEnv) -> tuple[rollout.ActFn, jax.Array]:
    """The scripted expert as a rollout actor: (act, carry0); it keeps no memory, so its
    carry is an unused zero. One act function per (env config, split), as ``_compiled``
    keys rollouts (the expert reads the model, never the bank), so calls of ``generate``
    with the default actor reuse one compiled rollout."""
    key = (env.cfg, env.split)
    if key not in _EXPERTS:
        _EXPERTS[key] = expert_lib.Expert(env).act
    return _EXPERTS[key], expert_lib.init()


_ROLLOUTS: dict[tuple, Any] = {}


def _compiled(env: tabletop.TabletopEnv, act: rollout.ActFn, steps: int, record_obs: bool):
    """One jitted rollout per (env config and split, actor function, steps, record_obs):
    calls with the same actor and another initial carry reuse the compiled
    program, and so do envs of the same config and split on other task banks (roles):
    the bank is the rollout's ``variant`` input, never a constant of the program."""
    key = (env.cfg, env.split, id(act), steps, record_obs)
    if key not in _ROLLOUTS:
        roll = rollout.make_rollout(env, act, steps, record_obs)
        _ROLLOUTS[key] = (env, act, jax.jit(roll))
    return _ROLLOUTS[key][2]


def _first_call(run) -> bool:
    """Whether ``run`` (a ``_compiled`` program) has not been called in this process: its
    first call traces and compiles it (or loads it from the persistent cache)."""
    return run._cache_size() == 0


def generate(
    env: tabletop.TabletopEnv,
    episodes: int,
    batch: int,
    seed: int,
    steps: int,
    record_obs: bool = True,
    progress: bool = True,
    done_chunks: list[dict[str, np.ndarray]] | None = None,
    on_chunk: Callable[[int, dict[str, np.ndarray]], None] | None = None,
    actor: tuple[rollout.ActFn, Any] | None = None,
    variant: tabletop.Variant | None = None,
    record_executed: bool = True,
    keep_obs: bool = True,
    keep_qpos: bool = False,
    on_progress: Callable[[int], None] | None = None,
    on_compile: Callable[[], None] | None = None,
) -> dict[str, np.ndarray]:
    """Roll the expert (or ``actor``) out on ``episodes`` bank draws; numpy arrays as on disk.

    Chunk i of ``batch`` worlds uses the key fold_in(PRNGKey(seed), i), so chunks
    are independent: ``done_chunks`` (saved by an earlier, interrupted call through
    ``on_chunk(i, arrays)``) are kept and generation goes on after them.
    ``variant`` (``env.condition(...)``'s) draws from another bank or noise with the
    same compiled rollout; None = the env's own. DART noise is the actor's
    (``rollout.mixture_carry(noise=)``). An actor that labels (``rollout.mixture``) adds
    its ``executed`` actions and ``followed`` flags, unless ``record_executed`` is false.
    ``keep_obs`` false leaves a recording rollout's observations on the device (the
    program is the one that records them; nothing is copied to the host). ``keep_qpos``
    adds a recording rollout's joint positions per step (``qpos`` [n, T, nq]: what
    ``TabletopEnv.view`` renders), never saved with the demonstrations.
    ``on_progress(n)`` is called with the episodes of each finished chunk (a progress
    bar's update), ``on_compile()`` before a chunk that compiles the rollout (its first
    call in this process: minutes on a CPU).
    """
    act, carry0 = actor or expert_actor(env)
    run = _compiled(env, act, steps, record_obs)
    variant = env.variant if variant is None else variant  # always an input: one compile
    done_chunks = list(done_chunks or [])
    chunks: dict[str, list[np.ndarray]] = defaultdict(list)
    for c in done_chunks:
        for name, v in c.items():
            chunks[name].append(v)
    t0 = time.time()
    n_chunks = -(-episodes // batch)
    for i in range(len(done_chunks), n_chunks):
        k = jax.random.fold_in(jax.random.PRNGKey(seed), i)
        if on_compile is not None and _first_call(run):
            on_compile()
        final, traj = run(jax.random.split(k, batch), carry0, variant)
        n = min(batch, episodes - i * batch)
        ep = final.info["ep"]
        labels, extra = traj.action, {}
        if isinstance(labels, rollout.Labelled):  # DAgger: labelled by one, executed by another
            extra = {"executed": labels.executed, "followed": labels.followed}
            labels, extra = labels.label, extra if record_executed else {}
        out = {
            "actions": labels, "valid": traj.valid, "tokens": ep.tokens,
            "token_mask": ep.token_mask, "bank_index": ep.index, **extra,
            **{m: final.metrics[m] for m in ("success", "spatial_error_cm", "subtasks", "n_subtasks")},
        }  # fmt: skip
        if record_obs and keep_qpos:
            out["qpos"] = traj.qpos
        if record_obs and keep_obs:
            obs = traj.obs
            out |= {f: getattr(obs, f) for f in OBS_FIELDS}
            out["rgb"] = jnp.round(obs.rgb * 255).astype(jnp.uint8)
            out["depth"] = obs.depth.astype(jnp.float16)
        chunk = sanitize({name: np.asarray(v)[:n] for name, v in out.items()})
        for name, v in chunk.items():
            chunks[name].append(v)
        if on_chunk is not None:
            on_chunk(i, chunk)
        if on_progress is not None:
            on_progress(n)
        if progress:
            done = min((i + 1) * batch, episodes)
            rate = np.concatenate(chunks["success"]).mean()
            print(
                f"  {done}/{episodes} episodes, {time.time() - t0:.0f}s, success {rate:.2f}",
                flush=True,
            )
    return {k: np.concatenate(v) for k, v in chunks.items()}


def sanitize(chunk: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Episodes whose simulation diverged (a non-finite value in a valid step, once in
    a few hundred episodes at 10 ms physics steps): their steps from the first such one
    on become invalid, those values 0, the episode a failure with no subtask done and no
    spatial error (NaN), flagged in ``diverged`` [n]. Training skips invalid steps and
    failed demonstrations, the normalisation statistics and DAgger's refit never see the
    non-finite values, and evaluation counts the episode as failed."""
    valid = chunk["valid"]
    n, t = valid.shape
    bad = np.zeros((n, t), bool)
    for v in chunk.values():
        if v.dtype.kind == "f" and v.shape[:2] == (n, t):
            bad |= ~np.isfinite(v.reshape(n, t, -1)).all(-1)
    bad &= valid > 0
    diverged = bad.any(1) | ~np.isfinite(chunk["spatial_error_cm"])
    out = dict(chunk)
    if diverged.any():
        cut = np.cumsum(bad, axis=1) > 0  # from the first bad step on
        for name, v in chunk.items():
            if v.dtype.kind == "f" and v.shape[:2] == (n, t):
                out[name] = np.where(np.isfinite(v), v, 0).astype(v.dtype)
        out["valid"] = np.where(cut, 0, valid).astype(valid.dtype)
        for m in ("success", "subtasks"):
            out[m] = np.where(diverged, 0, chunk[m]).astype(chunk[m].dtype)
        err = chunk["spatial_error_cm"]
        out["spatial_error_cm"] = np.where(diverged, np.nan, err).astype(err.dtype)
    out["diverged"] = diverged.astype(np.float32)
    return out


def save(
    out_dir: str | Path, data: dict[str, np.ndarray], env: tabletop.TabletopEnv, meta: dict
) -> None:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "episodes.tmp.npz", **data)
    os.replace(out / "episodes.tmp.npz", out / "episodes.npz")
    bank = env.bank
    idx = data["bank_index"].tolist()
    meta = meta | {
        "role": env.role,
        "env": dataclasses.asdict(env.cfg),
        "instructions": [bank.instructions[i] for i in idx],
        "specs": [bank.specs[i].to_json() for i in idx],
        "families": [family_of(bank.specs[i]) for i in idx],
        "scenes": [[dataclasses.asdict(o) for o in bank.scenes[i]] for i in idx],
        "on_table": [bank.on_table[i].tolist() for i in idx],
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=1))


def load(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, meta) of a demonstration directory; errors name a missing file."""
    p = Path(path)
    for f in ("episodes.npz", "meta.json"):
        if not (p / f).exists():
            raise FileNotFoundError(f"demonstrations: {p / f} does not exist")
    with np.load(p / "episodes.npz") as z:
        data = {k: z[k] for k in z.files}
    meta = json.loads((p / "meta.json").read_text())
    data["target_objects"] = target_objects(meta)  # derived from the specs, not stored
    return data, meta


PER_EPISODE_META = ("instructions", "specs", "families", "scenes", "on_table")


def select(
    data: dict[str, np.ndarray], meta: dict, episodes: np.ndarray
) -> tuple[dict[str, np.ndarray], dict]:
    """The demonstrations ``episodes`` (indices) of a loaded set: its arrays' rows and
    its meta's per-episode lists."""
    idx = np.asarray(episodes, int)
    sub = {k: v[idx] for k, v in data.items()}
    return sub, meta | {k: [meta[k][i] for i in idx] for k in PER_EPISODE_META if k in meta}


POINTED = ("place_offset", "stack", "inside", "push")
"""Families whose spec names (A, B): the moved object and its reference."""


def target_objects(meta: dict) -> np.ndarray:
    """[N, 2] int32: each episode's (A, B) object slots from its spec (``meta["specs"]``),
    -1 where the task has no such pair (order_by_size, long-horizon chains) and for
    every episode of a set saved without its specs."""
    specs = meta.get("specs") or [{} for _ in meta["instructions"]]
    out = np.full((len(specs), 2), -1, np.int32)
    for i, s in enumerate(specs):
        if s.get("family") in POINTED:
            out[i] = s["objects"][:2]
    return out


def batch_at(
    data: dict[str, np.ndarray],
    step: int,
    batch: int,
    window: int,
    seed: int,
    among: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """The training batch of ``step``: a pure function of (seed, step), so a resumed
    run draws exactly the batches an uninterrupted one would.

    Episodes are drawn among the rows ``among`` (None: the successful ones; DAgger
    trains on the failed episodes' relabelled steps too); a window of ``window`` steps
    (0 = the whole episode) starts inside the episode's valid steps. Returns
    per-step fields [batch, window, ...], per-episode fields [batch, ...] and
    ``episode`` [batch] (the row of ``data`` each window comes from).
    """
    rng = np.random.default_rng([seed, step])
    eps = np.flatnonzero(data["success"] > 0) if among is None else np.asarray(among)
    if len(eps) == 0:
        raise ValueError("demonstrations: no successful episode to train on")
    t_all = data["valid"].shape[1]
    window = window or t_all
    e = rng.choice(eps, size=batch)
    lengths = data["valid"].sum(1).astype(int)
    starts = np.array([rng.integers(0, max(lengths[i] - window, 0) + 1) for i in e])
    t = np.minimum(starts[:, None] + np.arange(window)[None], t_all - 1)
    per_step = [k for k in data if data[k].ndim >= 2 and data[k].shape[1] == t_all]
    out = {k: data[k][e[:, None], t] for k in per_step}
    out |= {k: data[k][e] for k in data if k not in per_step}
    out["episode"] = e
    return out


PER_STEP = (*OBS_FIELDS, "actions", "valid", "executed", "followed")
"""The fields with a time axis [N, T, ...] (the others are per episode [N, ...])."""


def concat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The episodes of several demonstration sets as one (rows in order): the fields
    every set has, per-step ones (``PER_STEP``) padded with zeros (``valid`` 0) to the
    longest episode length."""
    keys = [k for k in parts[0] if all(k in p for p in parts)]
    t_max = max(p["valid"].shape[1] for p in parts)

    def pad(k: str, a: np.ndarray) -> np.ndarray:
        if k not in PER_STEP or a.shape[1] == t_max:
            return a
        return np.pad(a, [(0, 0), (0, t_max - a.shape[1])] + [(0, 0)] * (a.ndim - 2))

    return {k: np.concatenate([pad(k, p[k]) for p in parts]) for k in keys}


def batches(data: dict[str, np.ndarray], batch: int, window: int, seed: int, start: int = 0):
    """Endless ``batch_at`` batches from step ``start`` on."""
    step = start
    while True:
        yield batch_at(data, step, batch, window, seed)
        step += 1


def report(data: dict[str, np.ndarray], families: list[str]) -> list[dict]:
    """Success, spatial error and length per task family (and overall): ``success`` the
    rate, ``success_pct`` it in per cent with its Wilson 95 % interval; the others means."""
    from svm_jax.report import fmt_rate

    rows = []
    fams = np.array(families)
    for fam in sorted(set(families)) + ["all"]:
        sel = np.ones(len(fams), bool) if fam == "all" else fams == fam
        succ = data["success"][sel]
        rows.append({
            "family": fam, "episodes": int(sel.sum()), "success": float(succ.mean()),
            "success_pct": fmt_rate(succ),
            "spatial_error_cm": float(np.mean(data["spatial_error_cm"][sel])),
            "subtasks": float(np.mean(data["subtasks"][sel] / np.maximum(data["n_subtasks"][sel], 1))),
            "length": float(data["valid"][sel].sum(1).mean()),
        })  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--split", default="seen", choices=["seen", "unseen", "long_horizon"])
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=0, help="control steps (0: the config's)")
    ap.add_argument("--out", default="", help="directory to write (empty: do not write)")
    ap.add_argument("--no-obs", action="store_true", help="skip rendering (success rates only)")
    ap.add_argument("--list-failures", action="store_true", help="print each failed episode")
    args = ap.parse_args(argv)
    cfg: EnvConfig = get_preset(args.preset).env
    if args.no_obs:
        cfg = dataclasses.replace(cfg, obs_mode="state")
    env = tabletop.TabletopEnv(cfg, args.split, seed=args.seed, role="train")
    steps = args.steps or (
        cfg.long_horizon_steps if args.split == "long_horizon" else cfg.episode_steps
    )
    print(
        f"expert on {args.split} ({args.preset}): {args.episodes} episodes x {steps} steps, batch {args.batch}"
    )
    data = generate(env, args.episodes, args.batch, args.seed, steps, record_obs=not args.no_obs)
    families = [family_of(env.bank.specs[i]) for i in data["bank_index"]]
    rows = report(data, families)
    for r in rows:
        print(json.dumps(r))
    if args.list_failures:
        for i in np.flatnonzero(data["success"] == 0):
            j = int(data["bank_index"][i])
            print(json.dumps({"episode": int(i), "bank_index": j, "family": families[i],
                              "instruction": env.bank.instructions[j],
                              "spatial_error_cm": round(float(data["spatial_error_cm"][i]), 1),
                              "subtasks": f"{data['subtasks'][i]:.0f}/{data['n_subtasks'][i]:.0f}"}))  # fmt: skip
    if args.out:
        save(args.out, data, env, {"split": args.split, "preset": args.preset, "seed": args.seed})
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
