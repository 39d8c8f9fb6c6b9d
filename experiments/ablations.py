"""The paper's Table 2: ablations of SpatialVLA-Mamba on the unseen split.

    python experiments/ablations.py --preset tiny --seeds 3 [--run RUN_DIR]
        [--bc-steps N] [--cotrl-steps N] [--episodes E] [--no-transformer]
        [--no-references] [--out experiments/results]

From a run directory's demonstrations, frozen text stack and summarizer (``python
-m svm_jax.train --phases demos,text,summarizer``; default ``runs/<preset>``), it
pretrains (eq. 6) every variant for every seed, fine-tunes it with CoT-RL (the
compiled ``train_step``, ``train.cotrl_steps`` steps unless ``--cotrl-steps``) and
rolls all of them out on the unseen split:

* full model, w/o depth CNN, w/o geometric primitives, RGB-only: ablation gates
  (``Gates``), so all of them x all seeds are ONE ``jax.vmap`` in ONE compiled
  pretraining program (``svm_jax.sweep``), one CoT-RL program and one evaluation;
* Mamba replaced by the transformer: the same code from another config, its own
  compiles (shapes change);
* w/o CoT-RL: the full model's pretrained policy, evaluated in the gated
  variants' evaluation program. With ``--cotrl-steps 0`` (no summarizer needed)
  every variant is a pretrained policy, this row equals the full model by
  construction, and the table says so.

Seed s gives every variant the same initialisation and batch draws, and every
model sees the same evaluation episodes, so drops are paired over seeds. Writes
``ablations_<preset>.md`` / ``.csv`` / ``.png``: per variant the unseen success
and spatial error, mean ± 95 % Student-t interval over seeds (a seed's success is its
rate over the episodes), the drop from the full model and the paper's number beside
it; the expert and random references, one policy each, give their success rate over
the episodes with its Wilson 95 % interval (``svm_jax.report``). The evaluation
episodes come from the run seed's "eval" task bank of the unseen split
(``svm_jax.env.bank.ROLES``); CoT-RL fine-tunes on the seen split's "train" bank.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from svm_jax.xla_flags import set_mjx_cpu_flags

set_mjx_cpu_flags()  # before jax is imported

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from svm_jax import sweep  # noqa: E402
from svm_jax.agent import instruction_table, reference_actor  # noqa: E402
from svm_jax.data import demos as demos_lib  # noqa: E402
from svm_jax.env import bank as bank_lib  # noqa: E402
from svm_jax.env import tabletop  # noqa: E402
from svm_jax.models.fusion import Gates  # noqa: E402
from svm_jax.report import ci95, fmt, fmt_rate, rate_ci  # noqa: E402
from svm_jax.runs import load_config, load_summarizer, load_text  # noqa: E402

GATED = {  # name -> gates; trained together in one vmap
    "Full model": Gates.make(),
    "w/o Depth CNN": Gates.make(use_depth=0.0),
    "w/o Geometric primitives": Gates.make(use_geometry=0.0),
    "RGB-only (no depth / geometry)": Gates.make(rgb_only=1.0),
}
TRANSFORMER = "Replace Mamba with Transformer"
NO_COTRL = "w/o CoT-RL"
ORDER = ["Full model", "w/o Depth CNN", "w/o Geometric primitives", TRANSFORMER, NO_COTRL,
         "RGB-only (no depth / geometry)"]  # fmt: skip
PAPER = {"Full model": 67.3, "w/o Depth CNN": 58.2, "w/o Geometric primitives": 61.4,
         TRANSFORMER: 63.1, NO_COTRL: 53.5, "RGB-only (no depth / geometry)": 46.7}  # fmt: skip
"""Table 2 of the paper: unseen success (%)."""


def interval(x: np.ndarray) -> tuple[float, float, float]:
    """(mean, lo, hi) of the 95 % Student-t interval of x [S] (over seeds)."""
    m, h = ci95(x)
    return m, m - h, m + h


def eval_keys(seed: int, episodes: int) -> jax.Array:
    """The evaluation episodes' keys [E], from ``fold_in(key(seed), 2)``: apart from
    seed 0's init and batch keys, ``split(key(seed))`` (``sweep.make_pretrain``). Which
    layouts they draw is the "eval" bank's job, not the key's."""
    k = jax.random.fold_in(jax.random.key(seed), bank_lib.ROLES.index("eval"))
    return jax.random.split(k, episodes)


def took(seconds: float, cc: sweep.CompileCounter) -> str:
    return f"{seconds:.0f} s ({cc.count} compile(s), {cc.seconds:.0f} s of it compiling)"


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    dev = jax.devices()[0]
    return f"{dev.platform} ({dev.device_kind}); {cpu}, {os.cpu_count()} cores"


def commit() -> str:
    root = Path(__file__).resolve().parents[1]
    git = lambda *a: subprocess.run(["git", "-C", str(root), *a], capture_output=True,
                                    text=True).stdout.strip()  # fmt: skip
    head = git("rev-parse", "--short", "HEAD") or "unknown"
    return head + (
        " (uncommitted changes)" if git("status", "--porcelain", "--untracked-files=no") else ""
    )


# --------------------------------------------------------------------------- training, eval


def train_variants(cfg, gates: list[Gates], seeds: int, demos, steps: int) -> tuple:
    """(graphdef, params [V*S, ...], loss [V*S, steps], seconds, compiles) in one program."""
    graphdef = sweep.graphdef_of(cfg)
    run = sweep.make_sweep(cfg, graphdef, steps)
    keys, g = sweep.grid_inputs(gates, seeds, base_seed=cfg.seed)
    t0 = time.time()
    with sweep.CompileCounter() as cc:
        params, metrics = jax.block_until_ready(run(keys, g, demos))
    return graphdef, params, np.asarray(metrics["loss"]), time.time() - t0, cc


class CoTRL:
    """CoT-RL fine-tuning of stacked models (one program per policy graph): the run's
    summarizer and phi, the seen split's instruction tables, ``steps`` steps each."""

    def __init__(self, cfg, run_dir: Path, text, steps: int):
        from svm_jax.cotrl import train_step

        self.text, self.steps = text, steps
        self.env = tabletop.make("seen", cfg=cfg.env, seed=cfg.seed, role="train")
        self.sum_graphdef, sum_params = load_summarizer(run_dir, cfg)
        t = instruction_table(text, self.env.bank.instructions, cfg.text.max_len)
        self.frozen = train_step.make_frozen(
            t, self.env.bank, sum_params, text.phi_params, text.tok
        )

    def __call__(self, cfg, graphdef, params, gates: Gates, seeds: int) -> tuple:
        """(params [M, ...], clip_score [M, steps], seconds, compiles). Model m of seed s
        gets the CoT-RL keys ``fold_in(key(cfg.seed + 31 + s), i)`` (as the train
        command's for s = 0), shared by every variant of that seed."""
        run = sweep.make_cotrl(cfg, self.env, graphdef, self.sum_graphdef,
                               self.text.phi_graphdef, self.steps)  # fmt: skip
        m = len(jax.tree.leaves(gates)[0])
        keys = jnp.stack([jax.random.key(cfg.seed + 31 + i % seeds) for i in range(m)])
        t0 = time.time()
        with sweep.CompileCounter() as cc:
            params, metrics = jax.block_until_ready(run(params, gates, self.frozen, keys))
        return params, np.asarray(metrics["clip_score"]), time.time() - t0, cc


def evaluate_models(env, graphdef, params, gates: Gates, table, keys, variant, steps: int):
    """Per-episode success and spatial error [M, E] of M stacked models; seconds, compiles."""
    ev = sweep.make_evaluate(env, graphdef, steps)
    t0 = time.time()
    with sweep.CompileCounter() as cc:
        m = jax.block_until_ready(ev(params, gates, table, keys, variant))
    out = {k: np.asarray(m[k]) for k in ("success", "spatial_error_cm")}
    return out, time.time() - t0, cc


def references(cfg, keys, bank, steps: int) -> dict[str, dict[str, np.ndarray]]:
    """Expert and random on the same episodes (state observations; one program)."""
    plain = tabletop.make("unseen", cfg=cfg.env, seed=cfg.seed, role="eval", obs_mode="state")
    variant = plain.make_variant(bank)
    act, ex0, rand0 = reference_actor(plain)
    from svm_jax.env import rollout

    run = jax.jit(rollout.make_rollout(plain, act, steps, record_obs=False))
    out = {}
    for name, c0 in (("Scripted expert (reference)", ex0), ("Random (reference)", rand0)):
        final, _ = run(keys, c0, variant)
        out[name] = {k: np.asarray(final.metrics[k])[None] for k in ("success", "spatial_error_cm")}
    return out


def transformer(cfg, seeds, demos, steps, env, table, keys, variant, res, timings, cotrl) -> None:
    """The transformer decoder x seeds: the same sweep code from another config."""
    cfg_tf = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, decoder="transformer"))
    full = [Gates.make()]
    g_tf, p_tf, loss_tf, sec, nc = train_variants(cfg_tf, full, seeds, demos, steps)
    timings["pretrain, transformer x seeds (second program)"] = took(sec, nc)
    print(f"pretrain transformer: {took(sec, nc)}", flush=True)
    _, g1 = sweep.grid_inputs(full, seeds, cfg.seed)
    if cotrl is not None:
        p_tf, clip, sec, nc = cotrl(cfg_tf, g_tf, p_tf, g1, seeds)
        timings["CoT-RL, transformer x seeds"] = took(sec, nc)
        print(f"cotrl transformer: {took(sec, nc)}; clip_score first/last step "
              f"{clip[:, 0].round(3)} / {clip[:, -1].round(3)}", flush=True)  # fmt: skip
    m, sec, nc = evaluate_models(env, g_tf, p_tf, g1, table, keys, variant, cfg.env.episode_steps)
    timings["unseen eval, transformer x seeds"] = took(sec, nc)
    res[TRANSFORMER] = {"success": 100.0 * m["success"].mean(-1),
                        "spatial_error_cm": m["spatial_error_cm"].mean(-1)}  # fmt: skip


# --------------------------------------------------------------------------- the table


def verdict(name: str, drop: np.ndarray, err_up: np.ndarray, cotrl_steps: int) -> str:
    if name == "Full model":
        return "reference"
    if name == NO_COTRL and cotrl_steps == 0:
        return "identical to the full model by construction (0 CoT-RL steps): CoT-RL not measured"
    d, dh = ci95(drop)
    e, eh = ci95(err_up)
    hurts_s = len(drop) > 1 and d - dh > 0
    hurts_e = len(err_up) > 1 and e - eh > 0
    paper = PAPER["Full model"] - PAPER[name]
    if hurts_s:
        return f"hurts, as in the paper (paper ↓{paper:.1f})"
    if hurts_e:
        return f"success: no measurable drop (paper ↓{paper:.1f}); spatial error rises"
    return f"no measurable drop (95 % CI includes 0): disagrees with the paper (paper ↓{paper:.1f})"


def rows_from(res: dict[str, dict[str, np.ndarray]], cotrl_steps: int) -> list[dict]:
    """res[name]: per-seed arrays [S] of success (%) and spatial error (cm)."""
    full = res["Full model"]
    rows = []
    for name in ORDER + [n for n in res if n not in ORDER]:
        if name not in res:
            rows.append({"variant": name, "vs paper": "not run by this command (--no-transformer)",
                         "_s": (math.nan,) * 3, "_e": (math.nan,) * 3})  # fmt: skip
            continue
        r = res[name]
        ref = name.endswith("(reference)")
        row = {"variant": name, "seeds": len(r["success"]),
               "unseen success %": fmt(r["success"]), "spatial error cm": fmt(r["spatial_error_cm"])}  # fmt: skip
        if not ref:
            drop = full["success"] - r["success"]
            err_up = r["spatial_error_cm"] - full["spatial_error_cm"]
            row |= {"success drop (pp)": fmt(drop), "error rise (cm)": fmt(err_up),
                    "paper success %": f"{PAPER[name]:.1f}",
                    "paper drop (pp)": f"{PAPER['Full model'] - PAPER[name]:.1f}",
                    "vs paper": verdict(name, drop, err_up, cotrl_steps)}  # fmt: skip
        rows.append(row | {"_s": interval(r["success"]), "_e": interval(r["spatial_error_cm"])})
    return rows


COLUMNS = ["variant", "seeds", "unseen success %", "success drop (pp)", "spatial error cm",
           "error rise (cm)", "paper success %", "paper drop (pp)", "vs paper"]  # fmt: skip


def write(out: Path, header: list[str], rows: list[dict]) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    md = header + ["", "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    md += ["| " + " | ".join(str(r.get(c, "")) for c in COLUMNS) + " |" for r in rows]
    Path(f"{out}.md").write_text("\n".join(md) + "\n")
    with open(f"{out}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS + ["success_mean", "success_lo", "success_hi",
                                                    "error_mean", "error_lo", "error_hi"])  # fmt: skip
        w.writeheader()
        for r in rows:
            w.writerow({c: r.get(c, "") for c in COLUMNS} | {
                "success_mean": r["_s"][0], "success_lo": r["_s"][1], "success_hi": r["_s"][2],
                "error_mean": r["_e"][0], "error_lo": r["_e"][1], "error_hi": r["_e"][2]})  # fmt: skip
    plot(Path(f"{out}.png"), rows)


def plot(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["variant"].replace(" (", "\n(") for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for ax, key, title in ((axes[0], "_s", "unseen success (%)"),
                           (axes[1], "_e", "spatial error (cm)")):  # fmt: skip
        m = [r[key][0] for r in rows]
        err = np.nan_to_num([[r[key][0] - r[key][1] for r in rows],
                             [r[key][2] - r[key][0] for r in rows]])  # fmt: skip
        colors = ["0.6" if r["variant"].endswith("(reference)") else "C0" for r in rows]
        ax.bar(range(len(rows)), m, yerr=err, capsize=3, color=colors)
        if key == "_s":
            ax.scatter([i for i, r in enumerate(rows) if r["variant"] in PAPER],
                       [PAPER[r["variant"]] for r in rows if r["variant"] in PAPER],
                       marker="_", s=300, color="C3", label="paper (Table 2)", zorder=3)  # fmt: skip
            ax.legend(fontsize=8)
        ax.set_xticks(range(len(rows)), names, rotation=35, ha="right", fontsize=7)
        ax.set_title(title + ", 95 % CI (seeds; references: episodes)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument(
        "--run", default="", help="run directory with demos/ and text/ (default runs/<preset>)"
    )
    ap.add_argument("--bc-steps", type=int, default=0, help="pretraining steps (0: train.bc_steps)")
    ap.add_argument("--cotrl-steps", type=int, default=-1,
                    help="CoT-RL steps per model (-1: train.cotrl_steps; 0: none)")  # fmt: skip
    ap.add_argument(
        "--episodes", type=int, default=0, help="unseen episodes (0: train.eval_episodes)"
    )
    ap.add_argument("--no-references", action="store_true", help="skip the expert / random rows")
    ap.add_argument("--no-transformer", action="store_true",
                    help="skip the transformer swap-in (its two compiles); its row says so")  # fmt: skip
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    ap.add_argument("--set", nargs="*", default=[], metavar="SECTION.FIELD=V",
                    help="override the run's stored config (e.g. cotrl.entropy_coef=0.0)")  # fmt: skip
    args = ap.parse_args(argv)
    run_dir = Path(args.run or f"runs/{args.preset}")
    try:
        cfg = load_config(run_dir, args.set)
    except FileNotFoundError as e:
        raise SystemExit(f"ablations: {e}: run `python -m svm_jax.train --preset {args.preset} "
                         f"--run {run_dir} --phases demos,text,summarizer` first (or pass --run)"
                         ) from None  # fmt: skip
    if cfg.name != args.preset:
        raise SystemExit(f"ablations: {run_dir} is a {cfg.name!r} run, not {args.preset!r}")
    steps = args.bc_steps or cfg.train.bc_steps
    episodes = args.episodes or cfg.train.eval_episodes
    cotrl_steps = cfg.train.cotrl_steps if args.cotrl_steps < 0 else args.cotrl_steps
    t_all, head = time.time(), commit()
    timings: dict[str, str] = {}

    text = load_text(run_dir, cfg)
    cotrl = CoTRL(cfg, run_dir, text, cotrl_steps) if cotrl_steps > 0 else None
    data, meta = demos_lib.load(run_dir / "demos")
    demos = sweep.device_demos(
        data, instruction_table(text, meta["instructions"], cfg.text.max_len)
    )
    env = tabletop.make("unseen", cfg=cfg.env, seed=cfg.seed, role="eval")
    bank, variant = env.condition()
    table = instruction_table(text, bank.instructions, cfg.text.max_len)
    keys = eval_keys(cfg.seed, episodes)
    ep_steps = cfg.env.episode_steps
    res: dict[str, dict[str, np.ndarray]] = {}
    per_seed = lambda a, v, s: a.reshape(v, s, -1).mean(-1)  # [M, E] -> [V, S]

    # 1. the gated variants x seeds: one training program, one evaluation program
    names, gates = list(GATED), list(GATED.values())
    g, params, loss, sec, nc = train_variants(cfg, gates, args.seeds, demos, steps)
    timings["pretrain, 4 gated variants x seeds (one program)"] = took(sec, nc)
    print(f"pretrain gated: {took(sec, nc)}; final loss {loss[:, -1].round(4)}", flush=True)
    _, stacked = sweep.grid_inputs(gates, args.seeds, cfg.seed)
    if cotrl is not None:  # the full model's pretrained policies join the evaluation as w/o CoT-RL
        bc_full = jax.tree.map(lambda a: a[: args.seeds], params)  # variant-major: Full first
        params, clip, sec, nc = cotrl(cfg, g, params, stacked, args.seeds)
        timings["CoT-RL, 4 gated variants x seeds (one program)"] = took(sec, nc)
        print(f"cotrl gated: {took(sec, nc)}; clip_score first/last step "
              f"{clip[:, 0].round(3)} / {clip[:, -1].round(3)}", flush=True)  # fmt: skip
        names, gates = names + [NO_COTRL], gates + [GATED["Full model"]]
        params = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), params, bc_full)
        _, stacked = sweep.grid_inputs(gates, args.seeds, cfg.seed)
    label = f"{len(names)} gated models x seeds (one program)"
    m, sec, nc = evaluate_models(env, g, params, stacked, table, keys, variant, ep_steps)
    timings[f"unseen eval, {label}"] = took(sec, nc)
    print(f"eval gated: {took(sec, nc)}", flush=True)
    for i, name in enumerate(names):
        res[name] = {"success": 100.0 * per_seed(m["success"], len(names), args.seeds)[i],
                     "spatial_error_cm": per_seed(m["spatial_error_cm"], len(names), args.seeds)[i]}  # fmt: skip
    if cotrl is None:
        res[NO_COTRL] = res["Full model"]  # 0 CoT-RL steps: the same pretrained policy

    # 2. the transformer swap-in: the same code, another config (its own compiles)
    if not args.no_transformer:
        transformer(cfg, args.seeds, demos, steps, env, table, keys, variant, res, timings, cotrl)

    # 3. references on the same episodes
    if not args.no_references:
        t0 = time.time()
        for name, r in references(cfg, keys, bank, ep_steps).items():
            res[name] = {"success": 100.0 * r["success"].mean(-1),
                         "spatial_error_cm": r["spatial_error_cm"].mean(-1),
                         "_episodes": r}  # fmt: skip
        timings["unseen expert + random (one program)"] = f"{time.time() - t0:.0f} s"

    rows = rows_from(res, cotrl_steps)
    for n, r in res.items():  # references: intervals over episodes, not seeds
        if n.endswith("(reference)"):
            ep = r["_episodes"]
            s, e = ep["success"][0], ep["spatial_error_cm"][0]
            row = next(x for x in rows if x["variant"] == n)
            row |= {"seeds": "-", "unseen success %": fmt_rate(s) + " (Wilson, over episodes)",
                    "spatial error cm": fmt(e) + " (over episodes)",
                    "_s": tuple(100.0 * v for v in rate_ci(s)), "_e": interval(e)}  # fmt: skip
    command = " ".join(
        ["python experiments/ablations.py", *(sys.argv[1:] if argv is None else argv)]
    )
    header = [
        f"# Ablations (paper Table 2), preset {args.preset}",
        "",
        f"- command: `{command}`",
        f"- preset: {args.preset}; seeds: {args.seeds} (seed s: init + batches from key({cfg.seed}+s), "
        f"shared by all variants); run: {run_dir} ({len(data['success'])} demonstrations, "
        f"{int((data['success'] > 0).sum())} successful)",
        f"- machine: {machine()}; commit: {head}; date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
        f"- training: {steps} BC steps (preset: {cfg.train.bc_steps}; eq. 6, batch {cfg.train.bc_batch}, window "
        f"{cfg.train.bc_window}) per model, then **CoT-RL steps: {cotrl_steps}** per model "
        + (
            f"(the compiled train_step: {cfg.cotrl.num_envs} worlds x {cfg.cotrl.beam_width} "
            f"candidates x {cfg.cotrl.beam_horizon} steps, {cfg.cotrl.advantage} advantages, lr "
            f"{cfg.cotrl.lr:g}, entropy bonus {cfg.cotrl.entropy_coef:g}) except *w/o CoT-RL*, the full model's pretrained policy"
            if cotrl_steps
            else "(`--cotrl-steps 0`), so every row is a pretrained policy and "
            "*w/o CoT-RL* equals the full model by construction"
        ),  # fmt: skip
        f'- evaluation: unseen split, "eval" task bank of seed {cfg.seed}, {episodes} episodes '
        f"x {ep_steps} steps, the same episodes for every model (deterministic mean actions); "
        "cells are mean ± 95 % Student-t interval over seeds (per-seed value = mean over "
        "episodes), the references' success its rate with the Wilson 95 % interval over "
        "episodes; drops are paired per seed (full − variant for success, variant − full for "
        "spatial error)",
        "- compiles and times: "
        + "; ".join(f"{k}: {v}" for k, v in timings.items())
        + f"; total {time.time() - t_all:.0f} s",
        "- nothing here is tuned to match the paper; where a variant does not hurt, "
        "the last column says so",
    ]
    out = Path(args.out) / f"ablations_{args.preset}"
    write(out, header, rows)
    print(Path(f"{out}.md").read_text())


if __name__ == "__main__":
    main()
