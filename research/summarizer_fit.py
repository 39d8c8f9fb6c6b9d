"""Where CoT-RL's reward loses the task: in the summarizer's text or in phi.

    python research/summarizer_fit.py --run RUN_DIR [--episodes 64] [--hold 16]
        [--variant NAME SECTION.FIELD=V ...] [--out STEM]

The reward is CLIPScore(phi(summary), phi(instruction)). This script separates its two
stages on a trained run (its demonstrations, text stack and final policy):

* it retrains the run's summarizer, once per ``--variant`` (a name and config
  overrides; none: the run's own config), on the run's demonstrations except the last
  ``--hold`` episodes (``train.summarizer_data``, ``summarizer.train_summarizer``);
* it summarizes those held-out demonstrations and ``--episodes`` episodes each of the
  expert, random actions and the policy on the seen split's eval bank
  (``reward_validity.rollouts``), whole episodes as ``reward_validity`` scores them;
* per set it reports how often the greedy summary is the summarizer's target text
  (``summarizer.demo_texts``: the task's description when the episode succeeded, else
  what it did to the objects with ``cotrl.sum_outcome``, or its motion), how often the
  summary is the task's description ("says done") on successes and on failures, and
  the ROC-AUC of CLIPScore for success, of the summary and of the target text itself
  (the reward a summarizer that wrote its targets would give; phi's part alone).

Intervals: 95 % percentile bootstrap over episodes. Writes STEM.md (default
research/results/summarizer_fit_<preset>.md).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from svm_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

set_mjx_cpu_flags()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402
from reward_validity import (  # noqa: E402
    auc,
    bootstrap,
    episode_summaries,
    fmt_ci,
    rollouts,
    summary_fn,
    whole_world,
)

from svm_jax import config as config_lib  # noqa: E402
from svm_jax import report, runs, train  # noqa: E402
from svm_jax.cotrl import reward  # noqa: E402
from svm_jax.cotrl import summarizer as sm  # noqa: E402
from svm_jax.data import demos  # noqa: E402
from svm_jax.env import language  # noqa: E402
from svm_jax.env.spec import ObjectDesc, spec_from_json  # noqa: E402
from svm_jax.text import encode  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


class Episodes:
    """One set of episodes to summarize: executed actions, valid steps, success, the
    task's spec, scene and instruction per episode, and their World."""

    def __init__(self, res: dict, specs: list, scenes: list, on_table, instructions: list, tok):
        self.res, self.specs, self.scenes, self.instructions = res, specs, scenes, instructions
        self.world = whole_world(res, scenes, on_table, tok)
        n = len(res["success"])
        last = np.maximum(res["valid"].sum(1).astype(int) - 1, 0)
        self.moved = sm.moves(sm.seen(res, np.arange(n), np.zeros(n, int)),
                              sm.seen(res, np.arange(n), last))  # fmt: skip


def from_demos(data: dict, meta: dict, tok) -> Episodes:
    """Demonstrations as Episodes: the actions they were labelled with were executed
    (up to their DART noise)."""
    res = data | {"executed": data["actions"]}
    scenes = [tuple(ObjectDesc(**o) for o in sc) for sc in meta["scenes"]]
    specs = [spec_from_json(s) for s in meta["specs"]]
    return Episodes(res, specs, scenes, np.asarray(meta["on_table"]), meta["instructions"], tok)


def from_bank(res: dict, bank, tok) -> Episodes:
    bi = res["bank_index"]
    return Episodes(res, [bank.specs[i] for i in bi], [bank.scenes[i] for i in bi],
                    bank.on_table[bi], [bank.instructions[i] for i in bi], tok)  # fmt: skip


def measure(cfg, text, embed, summarize, sp, ep: Episodes) -> dict[str, np.ndarray]:
    """Per episode: success, summary == target, says done, CLIPScore of the summary and
    of the target text (``embed``: jitted phi; ``summarize``: ``summary_fn``)."""
    world = ep.world if cfg.cotrl.sum_world else None
    ids, mask = episode_summaries(summarize, sp, ep.res, world, min(cfg.train.eval_batch, 64))
    summ = [s.strip() for s in text.tok.batch_decode(ids * mask, skip_special_tokens=True)]
    acts = ep.res["executed"] * ep.res["valid"][..., None]
    ok = ep.res["success"]
    moved = ep.moved if cfg.cotrl.sum_world and cfg.cotrl.sum_outcome else None
    _, target = sm.demo_texts(acts, ep.res["valid"], ok, ep.specs, ep.scenes,
                              cfg.cotrl.quant_deadband, moved=moved)  # fmt: skip
    done = [language.description(s, sc) for s, sc in zip(ep.specs, ep.scenes, strict=True)]

    def phi(texts, length):
        i, m = encode(text.tok, texts, length)
        return embed(*reward.ensure_eos(jnp.asarray(i), jnp.asarray(m)))

    goal = phi(ep.instructions, cfg.text.max_len)
    clip = lambda e: np.asarray(reward.clip_score(e, goal, cfg.cotrl.clip_w))  # noqa: E731
    return {
        "success": ok,
        "exact": np.asarray([s == t.strip() for s, t in zip(summ, target, strict=True)], float),
        "done": np.asarray([s == d for s, d in zip(summ, done, strict=True)], float),
        "clip": clip(embed(jnp.asarray(ids), jnp.asarray(mask))),
        "clip_target": clip(phi(target, cfg.cotrl.summary_len)),
        "example": np.asarray([f"{t} -> {s}" for s, t in zip(summ, target, strict=True)]),
    }


def row(variant: str, name: str, m: dict[str, np.ndarray]) -> list[str]:
    ok = m["success"] > 0.5
    groups = [np.stack([m["clip"], m["clip_target"], m["success"]], -1)[i : i + 1]
              for i in range(len(ok))]  # fmt: skip
    pct = lambda v: f"{100 * v.mean():.1f}" if v.size else "-"  # noqa: E731
    return [variant, name, str(len(ok)), report.fmt_rate(m["success"]), pct(m["exact"]),
            f"{pct(m['done'][ok])} / {pct(m['done'][~ok])}",
            fmt_ci(bootstrap(lambda a: auc(a[:, 0], a[:, 2]), groups)),
            fmt_ci(bootstrap(lambda a: auc(a[:, 1], a[:, 2]), groups))]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--episodes", type=int, default=64, help="eval-bank episodes per actor")
    ap.add_argument("--hold", type=int, default=16, help="demonstrations held out")
    ap.add_argument("--variant", nargs="+", action="append", default=[],
                    metavar=("NAME", "SECTION.FIELD=V"))  # fmt: skip
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    run = Path(args.run)
    try:
        base = runs.load_config(run, ())
    except FileNotFoundError as e:
        raise SystemExit(f"summarizer_fit: {e}") from None
    variants = [(v[0], v[1:]) for v in args.variant] or [("run's config", [])]
    text = runs.load_text(run, base)
    data, meta = demos.load(run / "demos")
    n = len(data["success"])
    if not 0 < args.hold < n:
        raise SystemExit(f"summarizer_fit: --hold {args.hold} outside 1..{n - 1}")
    train_d, train_m = demos.select(data, meta, np.arange(n - args.hold))
    held = from_demos(*demos.select(data, meta, np.arange(n - args.hold, n)), text.tok)
    sets = [("held-out demonstrations", held)]
    if args.episodes > 0:
        g, params = runs.load_policy(run, base)
        env, res_by, _ = rollouts(base, text, g, params, args.episodes)
        sets += [
            (f"{name} episodes", from_bank(res, env.bank, text.tok)) for name, res in res_by.items()
        ]
    rows, notes = [], []
    embed = jax.jit(lambda i, m: reward.embed(text.phi_graphdef, text.phi_params, i, m))
    for name, overrides in variants:
        cfg = config_lib.apply_overrides(base, overrides)
        pairs = train.summarizer_data(cfg, train_d, train_m, text.tok)
        t0 = time.time()
        model, hist = sm.train_summarizer(
            sm.build(cfg, nnx.Rngs(cfg.seed + 21)), pairs, steps=cfg.train.sum_steps,
            lr=cfg.cotrl.sum_lr, batch_size=cfg.train.sum_batch, seed=cfg.seed,
        )  # fmt: skip
        sg, sp = nnx.split(model)
        summarize = summary_fn(cfg, sg)  # compiled once for all the sets
        notes.append(f"- {name} ({' '.join(overrides) or 'no overrides'}): "
                     f"{pairs.symbols.shape[0]} pairs, {cfg.train.sum_steps} steps in "
                     f"{time.time() - t0:.0f} s, final token accuracy "
                     f"{hist[-1]['token_accuracy']:.3f}")  # fmt: skip
        for set_name, ep in sets:
            m = measure(cfg, text, embed, summarize, sp, ep)
            rows.append(row(name, set_name, m))
            print(" | ".join(rows[-1]), "\n  e.g.", m["example"][0], flush=True)
    c = base.cotrl
    notes = [f"- run `{run}`: its demonstrations ({n}, the last {args.hold} held out of "
             f"the summarizer's training), text stack (phi) and final policy; "
             f"{args.episodes} episodes of the seen split's eval bank per actor "
             f"({base.env.episode_steps} steps); the summarizer reads the first "
             f"{c.sum_max_runs} merged symbol runs"
             + (" and one token per object" if c.sum_world else ""),
             "- summary = target: the greedy summary is the text the summarizer is trained "
             "to write for that trajectory; says done: it is the task's description; "
             "ROC-AUC: of CLIPScore against the episode's instruction, for success; "
             "95 % percentile bootstrap over episodes",
             *notes]  # fmt: skip
    cols = ["summarizer", "episodes", "n", "success % [Wilson 95 %]", "summary = target %",
            "says done % (successes / failures)", "ROC-AUC, summary [95 %]",
            "ROC-AUC, target text [95 %]"]  # fmt: skip
    stem = Path(args.out or RESULTS / f"summarizer_fit_{base.name}")
    title = "CoT-RL's reward, stage by stage: the summarizer's text and phi"
    print(report.markdown_report(title, base.name, notes, cols, rows, f"{stem}.md"))


if __name__ == "__main__":
    main()
