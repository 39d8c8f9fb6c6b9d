"""python -m svm_jax.evaluate --run RUN_DIR: the paper's tables for a run's policy.

    python -m svm_jax.evaluate --run runs/tiny-... [--episodes 32] [--tables 1,3,4,5]
                               [--instructions FILE] [--runs RUN_DIR ...] [--which best]

Tables (markdown ``tables.md`` and one CSV per table under RUN_DIR/eval/):

* Table 1: seen, unseen and long-horizon success rate and spatial error (cm);
* Table 3: decoder runtime per control step (ms) and compiled peak memory, the
  run's decoder beside the other one at the same width and depth;
* Table 4: robustness: distractors medium / high, depth noise 10 % / 20 %;
* Table 5: canonical vs paraphrased (held-out templates) instructions.

A success cell is the rate over episodes with its Wilson 95 % interval,
"31.2 [18.0, 48.6]"; spatial error and the fraction of subtasks done (a mean of
per-episode fractions, not a proportion of episodes) are mean ± 95 % Student-t
half-width (``svm_jax.report``). With several ``--runs`` both are over the pooled
episodes of all seeds. Beside the trained policy, each table has the scripted
expert (upper reference: it reads the simulator state) and a uniform random policy
(lower reference). Every condition draws from the split's "eval" task bank
(``svm_jax.env.bank.ROLES``), disjoint from the "train" bank the demonstrations and
CoT-RL drew from.

``--instructions FILE`` evaluates on hand-written tasks instead: JSON lines, each
``{"scene": [{"color", "shape", "size"}, ...], "spec": <task spec JSON>,
"instruction": "..."}`` (format in the README); it writes ``instructions.md``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

from svm_jax.xla_flags import set_mjx_cpu_flags

set_mjx_cpu_flags()  # before jax is imported

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from svm_jax import compile_stats, report  # noqa: E402
from svm_jax import config as config_lib  # noqa: E402
from svm_jax.config import Config  # noqa: E402
from svm_jax.report import fmt, fmt_rate  # noqa: E402

# --------------------------------------------------------------------------- rollouts


SCALARS = ("success", "spatial_error_cm", "subtasks", "n_subtasks", "bank_index")


def _steps(env: Any, split: str) -> int:
    return env.cfg.long_horizon_steps if split == "long_horizon" else env.cfg.episode_steps


class Evaluator:
    """Rolls the run's policy, the expert and a random policy out under conditions.

    Per split there is one compiled rollout: the policy, the expert and random in one
    actor (``agent.mixed_actor``: ``rollout.mixture``'s beta 0, beta 1 and random
    rows), the program the demonstrations and DAgger's rounds run too.
    The conditions of a split (distractors, depth noise, paraphrases) are
    ``tabletop.Variant`` inputs of it, and checkpoints and instruction tables are
    carry inputs, so nothing recompiles between conditions, rows or pooled seeds.
    """

    def __init__(self, cfg: Config, text: Any, policies: list[tuple[Any, Any]], episodes: int):
        self.cfg, self.text, self.policies, self.episodes = cfg, text, policies, episodes
        self._envs: dict[str, Any] = {}

    bank: Any = None
    """A task bank to use for every condition instead of the split's sampled ones."""

    def env(self, split: str) -> Any:
        """The split's env, built once, on the run seed's "eval" task bank."""
        from svm_jax.env import tabletop

        if split not in self._envs:
            self._envs[split] = tabletop.make(split, cfg=self.cfg.env, seed=self.cfg.seed,
                                              role="eval")  # fmt: skip
        return self._envs[split]

    def condition(self, split: str, gif: int = 0, **overrides: Any) -> dict[str, dict]:
        """{"policy" | "expert" | "random": per-episode arrays} for one split + env overrides
        (``tabletop.BANK_FIELDS`` and ``NOISE_FIELDS``). ``gif`` > 0 keeps, for the first
        ``gif`` episodes of the policy and of the expert (the same layouts), what
        ``write_episodes_gif`` renders: "qpos" [gif, T, nq] and "valid" [gif, T], the objects' "colours"
        [gif, K, 3] and the "instruction" texts [gif]."""
        from svm_jax import agent
        from svm_jax.data import demos
        from svm_jax.env import expert as expert_lib
        from svm_jax.env import rollout, tabletop

        b, seed = self.cfg.train.eval_batch, self.cfg.seed
        env = self.env(split)
        if self.bank is None:
            bank, variant = env.condition(**overrides)
        else:
            bank = self.bank
            variant = env.make_variant(bank, **{k: v for k, v in overrides.items()
                                                if k in tabletop.NOISE_FIELDS})  # fmt: skip
        steps = _steps(env, split)
        table = agent.instruction_table(self.text, bank.instructions, self.cfg.text.max_len)
        ex0 = expert_lib.init()

        what = ", ".join(f"{k}={v}" for k, v in overrides.items()) or "as trained"
        bar = report.progress(self.episodes * (len(self.policies) + 2), f"{split} ({what})",
                              unit="episode")  # fmt: skip

        def compiling():
            bar.set_postfix_str(f"compiling the {split} rollout (once per split; minutes on a CPU)")

        def roll(graphdef, learner0, beta, random=False, view=False):
            act = agent.mixed_actor(env, graphdef)
            c0 = rollout.mixture_carry(beta, learner0, ex0, random)
            res = demos.generate(env, self.episodes, min(b, self.episodes), seed, steps,
                                 progress=False, actor=(act, c0), variant=variant,
                                 keep_obs=False, keep_qpos=view, on_compile=compiling,
                                 on_progress=lambda n: (bar.set_postfix_str(""), bar.update(n)))  # fmt: skip
            kept = {k: res[k] for k in SCALARS}
            if view:
                idx = res["bank_index"][:gif]
                kept |= {"qpos": res["qpos"][:gif], "valid": res["valid"][:gif],
                         "colours": bank.rgb[idx],
                         "instruction": np.array([bank.instructions[i] for i in idx])}  # fmt: skip
            return kept

        carries = [(g, agent.policy_actor(g, p, table)[1]) for g, p in self.policies]
        runs = [roll(g, c, 0.0, view=gif > 0 and i == 0) for i, (g, c) in enumerate(carries)]
        out = {"policy": {k: np.concatenate([r[k] for r in runs]) for k in SCALARS}}
        out["policy"] |= {k: v for k, v in runs[0].items() if k not in SCALARS}
        g, c = carries[0]  # the references' learner carry: shapes only, never run
        out["expert"] = roll(g, c, 1.0, view=gif > 0)
        out["random"] = roll(g, c, 0.0, random=True)
        bar.close()
        return out


def _row(name: str, res: dict) -> dict:
    """One policy's row: success rate (float) and its cell with the Wilson interval;
    spatial error and the fraction of subtasks done (a mean of per-episode fractions)
    as mean ± Student-t half-width."""
    return {"policy": name, "episodes": len(res["success"]),
            "success": float(np.mean(res["success"])),
            "success_pct": fmt_rate(res["success"]),
            "spatial_error_cm": fmt(res["spatial_error_cm"]),
            "subtasks_pct": fmt(res["subtasks"] / np.maximum(res["n_subtasks"], 1), 100.0)}  # fmt: skip


def quick_table(run_root: Path, cfg: Config, text: Any, episodes: int) -> list[dict]:
    """The seen split only (the train command's last phase); also writes episodes.gif."""
    from svm_jax.runs import load_policy

    ev = Evaluator(cfg, text, [load_policy(run_root, cfg)], episodes)
    res = ev.condition("seen", gif=cfg.train.gif_episodes)
    if cfg.train.gif_episodes:
        write_episodes_gif(run_root / "episodes.gif", ev.env("seen"), res["policy"], res["expert"])
    return [_row(n, res[n]) for n in ("policy", "expert", "random")]


def handwritten(ev: Evaluator, path: str) -> list[dict]:
    """Per task of a JSON-lines file (``svm_jax.env.handwritten``): success of the policy,
    the expert and random over the episodes that drew it (resets draw tasks uniformly)."""
    from svm_jax.env import handwritten as hw

    ev.bank = hw.bank_from_file(ev.cfg.env, "seen", path, seed=ev.cfg.seed, role="eval")
    res = ev.condition("seen")
    bank = ev.bank
    rows = []
    for i, text in enumerate(bank.instructions):
        r = {"task": i, "instruction": text}
        for name in ("policy", "expert", "random"):
            sel = res[name]["bank_index"] == i
            r[f"{name} success %"] = fmt_rate(res[name]["success"][sel])
            r["episodes"] = int(sel.sum())
        rows.append(r)
    return rows


# --------------------------------------------------------------------------- tables


def write_table(
    stem: Path, title: str, rows: list[dict], columns: list[str] | None = None, header: str = ""
) -> str:
    """rows -> ``stem``.md (after ``header``, a ``report.header``) and ``stem``.csv;
    returns the table's markdown (without the header)."""
    columns = columns or [k for k in rows[0] if k != "success"]
    md = [f"### {title}", "", "| " + " | ".join(columns) + " |",
          "|" + "---|" * len(columns)]  # fmt: skip
    md += ["| " + " | ".join(str(r.get(c, "")) for c in columns) + " |" for r in rows]
    text = "\n".join(md) + "\n"
    stem.parent.mkdir(parents=True, exist_ok=True)
    Path(f"{stem}.md").write_text(header + text)
    with open(f"{stem}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    return text


def table1(ev: Evaluator) -> list[dict]:
    rows = []
    results = {s: ev.condition(s) for s in ("seen", "unseen", "long_horizon")}
    for name in ("policy", "expert", "random"):
        r = {"policy": name}
        for s, res in results.items():
            r[f"{s} success %"] = fmt_rate(res[name]["success"])
            r[f"{s} error cm"] = fmt(res[name]["spatial_error_cm"])
        rows.append(r)
    return rows


def table4(ev: Evaluator) -> list[dict]:
    conds = {"distractors medium": {"distractors": "medium"},
             "distractors high": {"distractors": "high"},
             "depth noise 10%": {"depth_noise": 0.1}, "depth noise 20%": {"depth_noise": 0.2}}  # fmt: skip
    results = {c: ev.condition("seen", **o) for c, o in conds.items()}
    return [{"policy": n, **{f"{c} success %": fmt_rate(results[c][n]["success"]) for c in conds}}
            for n in ("policy", "expert", "random")]  # fmt: skip


def table5(ev: Evaluator) -> list[dict]:
    conds = {"canonical": {"paraphrase": "canonical"}, "paraphrased": {"paraphrase": "heldout"}}
    results = {c: ev.condition("seen", **o) for c, o in conds.items()}
    rows = []
    for n in ("policy", "expert", "random"):
        r = {"policy": n}
        for c in conds:
            r[f"{c} success %"] = fmt_rate(results[c][n]["success"])
            r[f"{c} error cm"] = fmt(results[c][n]["spatial_error_cm"])
        rows.append(r)
    return rows


def table3(cfg: Config) -> list[dict]:
    """Decoder runtime per closed-loop step at the episode length, and compiled memory."""
    from flax import nnx

    from svm_jax.bench.decoder import bench_step, peak_mib
    from svm_jax.models.policy import make_decoder

    rows = []
    h = cfg.env.episode_steps
    for decoder in ("mamba", "transformer"):
        c = dataclasses.replace(
            cfg, model=dataclasses.replace(cfg.model, decoder=decoder, max_horizon=h)
        )
        g, s = nnx.split(make_decoder(c, nnx.Rngs(0)))
        res = bench_step(g, s, 1, h, cfg.model.d_model, warmup=5)
        rows.append({"decoder": decoder + (" (this run)" if decoder == cfg.model.decoder else ""),
                     "ms per step": f"{res['ms_per_step']:.3f}",
                     "compiled peak MiB": peak_mib(res),
                     "horizon": h, "device": jax.devices()[0].device_kind})  # fmt: skip
    return rows


# --------------------------------------------------------------------------- plots, GIF


CURVE_MIN_POINTS = 5
"""A metric with fewer logged points than this is a table (curves.md), not a curve."""


def plot_curves(run_root: Path) -> Path | None:
    """Learning curves (loss per phase, CoT-RL CLIPScore) from metrics.jsonl -> curves.png;
    a metric logged at fewer than ``CURVE_MIN_POINTS`` steps (a 4-step CoT-RL phase) goes
    to curves.md as a table of its values instead. Returns curves.png (None if nothing
    was plotted)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = run_root / "metrics.jsonl"
    if not f.exists():
        return None
    rows = [json.loads(x) for x in f.read_text().splitlines() if x.strip()]
    panels = [("pretrain", "loss"), ("pretrain", "mse"), ("cotrl", "clip_score"),
              ("summarizer", "loss"), ("text", "loss"), ("cotrl", "loss")]  # fmt: skip
    series = {(p, k): [(r["step"], r[k]) for r in rows if r["phase"] == p and k in r]
              for p, k in panels}  # fmt: skip
    short = [(pk, pts) for pk, pts in series.items() if 0 < len(pts) < CURVE_MIN_POINTS]
    md = run_root / "curves.md"
    if short:
        lines = ["# Metrics logged at too few steps for a curve", ""]
        for (p, k), pts in short:
            lines += [f"## {p}: {k}", "", *report.markdown_table(["step", k], [
                (step, f"{v:.4g}") for step, v in pts]), ""]  # fmt: skip
        md.write_text("\n".join(lines))
    elif md.exists():
        md.unlink()
    panels = [pk for pk in panels if len(series[pk]) >= CURVE_MIN_POINTS]
    if not panels:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 2.8), squeeze=False)
    for ax, (p, k) in zip(axes[0], panels, strict=True):
        pts = series[(p, k)]
        ax.plot(*zip(*pts, strict=True), marker="o" if len(pts) < 20 else None, ms=3)
        ax.set_title(f"{p}: {k}", fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        if k in ("loss", "mse") and all(v > 0 for _, v in pts):
            ax.set_yscale("log")
    fig.tight_layout()
    out = run_root / "curves.png"
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


GIF_SIZE = 192
"""Pixels a side of an episode panel in episodes.gif (the viewing camera, not the policy's)."""


def caption(text: str, size: int, lines: int = 3) -> list[str]:
    """``text`` wrapped to ``lines`` lines of a ``size``-pixel-wide panel (PIL's default
    font, about 6 pixels a character); the last line ends in "..." where it was cut."""
    import textwrap

    out = textwrap.wrap(text, max(size // 6, 8)) or [""]
    if len(out) > lines:
        out = out[: lines - 1] + [
            textwrap.shorten(" ".join(out[lines - 1 :]), max(size // 6, 8), placeholder="...")
        ]
    return out


def write_episodes_gif(path: Path, env: Any, policy: dict, expert: dict,
                       size: int = GIF_SIZE, every: int = 4) -> Path:  # fmt: skip
    """episodes.gif: each of the first episodes (``Evaluator.condition(gif=E)``'s "qpos"
    [E, T, nq], "colours" and "instruction" of the policy and the expert)
    rendered at size x size from the viewing camera (``TabletopEnv.view``), the policy's
    panel beside the expert's on the same layout, every ``every``-th step; above the
    panels the instruction, on each its actor, outcome and final spatial error. A panel
    holds its last valid step once its episode is done (the rollout steps on after)."""
    from PIL import Image, ImageDraw

    render = jax.jit(jax.vmap(lambda q, c: env.view(q, c, size), in_axes=(0, None)))
    e, t = policy["qpos"].shape[:2]
    head, foot = 40, 14
    rows = []
    for i in range(e):
        colours = jnp.asarray(policy["colours"][i], jnp.float32)
        panels = []
        for name, res in (("policy", policy), ("expert", expert)):
            last = max(int(res["valid"][i].sum()) - 1, 0)
            q = res["qpos"][i, np.minimum(np.arange(t), last)]  # held once done
            frames = np.asarray(render(jnp.asarray(q[::every]), colours))
            ok, err = bool(res["success"][i]), float(res["spatial_error_cm"][i])
            label = f"{name}: {'success' if ok else 'failed'}, {err:.1f} cm"
            panels.append((np.round(frames * 255).astype(np.uint8), label, ok))
        rows.append((str(policy["instruction"][i]), panels))
    n = len(rows[0][1][0][0])
    width, height = 2 * size, head + size + foot
    images = []
    for k in range(n):
        img = Image.new("RGB", (width, e * height), (255, 255, 255))
        draw = ImageDraw.Draw(img)
        for r, (instruction, panels) in enumerate(rows):
            y = r * height
            for j, line in enumerate(caption(instruction, width, 3)):
                draw.text((4, y + 2 + 12 * j), line, fill=(0, 0, 0))
            for c, (frames, label, ok) in enumerate(panels):
                img.paste(Image.fromarray(frames[k]), (c * size, y + head))
                draw.text((c * size + 4, y + head + size + 1), label,
                          fill=(0, 110, 0) if ok else (170, 0, 0))  # fmt: skip
        images.append(img)
    images[0].save(path, save_all=True, append_images=images[1:], duration=150, loop=0)
    return path


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> None:
    from svm_jax.runs import TrainingError, load_config, load_policy, load_text

    ap = argparse.ArgumentParser(
        prog="python -m svm_jax.evaluate", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--run", required=True, help="run directory (its config and checkpoints)")
    ap.add_argument("--runs", nargs="*", default=[], help="more run directories (seeds) to pool")
    ap.add_argument(
        "--episodes", type=int, default=0, help="episodes per condition (0: train.eval_episodes)"
    )
    ap.add_argument("--tables", default="1,3,4,5", help="which tables (comma-separated)")
    ap.add_argument("--which", default="latest", choices=["latest", "best"], help="checkpoint")
    ap.add_argument("--instructions", default="", help="JSON-lines file of hand-written tasks")
    compile_stats.add_flag(ap)
    args = ap.parse_args(argv)
    cache = compile_stats.setup(args.compile_cache)
    print(f"evaluate {args.run} (compile cache {cache or 'off'})", flush=True)
    root = Path(args.run)
    try:
        cfg = load_config(root)
        text = load_text(root, cfg)
        policies = [load_policy(Path(r), cfg, args.which) for r in [args.run, *args.runs]]
    except FileNotFoundError as e:
        raise SystemExit(f"evaluate: --run {e}") from None
    except (TrainingError, config_lib.ConfigError) as e:
        raise SystemExit(f"evaluate: {e}") from None
    ev = Evaluator(cfg, text, policies, args.episodes or cfg.train.eval_episodes)
    out = root / "eval"
    t0 = time.time()
    heading = f"Evaluation of {root} ({ev.episodes} episodes per condition, {len(policies)} run(s))"
    argv = sys.argv[1:] if argv is None else argv
    head = report.header(heading, cfg.name, ["-m", "svm_jax.evaluate", *argv])
    md = [head]
    if args.instructions:
        from svm_jax.env.handwritten import TaskFileError

        try:
            rows = handwritten(ev, args.instructions)
        except TaskFileError as e:
            raise SystemExit(f"evaluate: {e}") from None
        print(write_table(out / "instructions", "Hand-written instructions", rows, header=head))
        return
    tables = {"1": ("Table 1: success rate (%) and spatial error (cm)", lambda: table1(ev)),
              "4": ("Table 4: robustness (success %)", lambda: table4(ev)),
              "5": ("Table 5: canonical vs paraphrased instructions", lambda: table5(ev)),
              "3": ("Table 3: decoder runtime per step and memory", lambda: table3(cfg))}  # fmt: skip
    timings = {}
    for t in args.tables.split(","):
        if t not in tables:
            raise SystemExit(f"evaluate: unknown table {t!r}; known: {sorted(tables)}")
        title, fn = tables[t]
        t1 = time.time()
        with compile_stats.Clock() as clock:
            text_md = write_table(out / f"table{t}", title, fn(), header=head)
        timings[f"table{t}"] = {"seconds": round(time.time() - t1, 1)} | clock.result()
        print(text_md, flush=True)
        print(f"[table {t}] " + json.dumps(timings[f"table{t}"]), flush=True)
        md.append(text_md)
    (out / "tables.md").write_text("\n".join(md))
    (out / "timings.json").write_text(json.dumps(timings, indent=1) + "\n")
    print(f"wrote {out}/tables.md in {time.time() - t0:.0f}s")


if __name__ == "__main__":
    main()
