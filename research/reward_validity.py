"""Does CoT-RL's reward track the task? CLIPScore against progress and success.

    python research/reward_validity.py --run RUN_DIR [--keys 16] [--episodes 64]
        [--set cotrl.field=V ...] [--out STEM]

From a trained run (its text stack, summarizer and final policy: ``runs.load_policy``):

* beam candidates: ``--keys`` calls of CoT-RL's own reset, prefix, beam search and
  reward (``train_step.make_candidate_step``: the train step's worlds for the same
  keys), each B worlds x K candidates of T steps on the seen split's "train" bank, as
  CoT-RL trains on them;
* whole episodes: the expert, random actions and the policy on ``--episodes`` episodes
  of the seen split's "eval" bank each (the evaluation's compiled rollout), every
  episode's executed actions summarized and scored as a candidate is
  (``refine.summary_embedding``: quantized, summarized greedily, embedded by phi,
  CLIPScore against phi of the episode's instruction); ``--episodes 0`` skips them.

``--set`` overrides the run's config (e.g. ``cotrl.rollout_steps=48``: the candidates
start after 48 policy steps, not from the reset).

Progress is the drop of the task's spatial error over the trajectory (cm: the world's
error where it started minus where it ended; the error is the distance the task
measures, e.g. push's gap between the objects' footprints). Per row: Spearman's rank
correlation of CLIPScore with progress and the ROC-AUC of CLIPScore for success against
failure, each with a 95 % percentile-bootstrap interval over worlds (a world's K
candidates resampled together) or episodes. Writes STEM.md (default
research/results/reward_validity_<preset>.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from svm_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

set_mjx_cpu_flags()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from phase_success import trained_as  # noqa: E402
from scipy import stats  # noqa: E402

from svm_jax import agent, report, runs  # noqa: E402
from svm_jax.cotrl import refine, reward, train_step  # noqa: E402
from svm_jax.cotrl import summarizer as sm  # noqa: E402
from svm_jax.data import demos  # noqa: E402
from svm_jax.env import expert as expert_lib  # noqa: E402
from svm_jax.env import rollout, tabletop  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
BOOT = 2000


def spearman(score: np.ndarray, progress: np.ndarray) -> float:
    """Spearman's rho (nan where either side is constant)."""
    if np.ptp(score) == 0 or np.ptp(progress) == 0:
        return float("nan")
    return float(stats.spearmanr(score, progress).statistic)


def auc(score: np.ndarray, success: np.ndarray) -> float:
    """ROC-AUC of score for success (1) against failure (0), ties counted half (the
    Mann-Whitney U over n1 n0); nan without both outcomes."""
    pos = success > 0.5
    n1, n0 = int(pos.sum()), int((~pos).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    ranks = stats.rankdata(score)
    return float((ranks[pos].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def bootstrap(fn, groups: list[np.ndarray], seed: int = 0) -> tuple[float, float, float]:
    """fn over the pooled units and its 95 % percentile interval, resampling groups (a
    world's candidates, or one episode each) with replacement. groups: arrays [n_i, c]
    of rows (score, progress, success)."""
    pooled = np.concatenate(groups)
    point = fn(pooled)
    rng = np.random.default_rng(seed)
    draws = [fn(np.concatenate([groups[i] for i in rng.integers(0, len(groups), len(groups))]))
             for _ in range(BOOT)]  # fmt: skip
    draws = np.asarray([d for d in draws if np.isfinite(d)])
    if not np.isfinite(point) or len(draws) < BOOT // 2:
        return point, float("nan"), float("nan")
    lo, hi = np.percentile(draws, [2.5, 97.5])
    return point, float(lo), float(hi)


def fmt_ci(v: tuple[float, float, float]) -> str:
    p, lo, hi = v
    if not np.isfinite(p):
        return "-"
    return f"{p:.2f}" + ("" if not np.isfinite(lo) else f" [{lo:.2f}, {hi:.2f}]")


def row(name: str, groups: list[np.ndarray]) -> list[str]:
    """A table row from groups of (CLIPScore, progress cm, success) rows."""
    pooled = np.concatenate(groups)
    s, p, ok = pooled[:, 0], pooled[:, 1], pooled[:, 2]
    mean = lambda m: f"{s[m].mean():.3f}" if m.any() else "-"  # noqa: E731
    return [name, str(len(pooled)), report.fmt_rate(ok), f"{p.mean():+.1f}",
            fmt_ci(bootstrap(lambda a: spearman(a[:, 0], a[:, 1]), groups)),
            fmt_ci(bootstrap(lambda a: auc(a[:, 0], a[:, 2]), groups)),
            f"{mean(ok > 0.5)} / {mean(ok < 0.5)}"]  # fmt: skip


def candidates(cfg, run: Path, text, g, params, keys: int) -> list[np.ndarray]:
    """Per world of ``keys`` candidate steps: rows (CLIPScore, progress, success) [K, 3]."""
    ctx = runs.cotrl_context(run, cfg, text, phases=("cotrl", "dagger", "pretrain"))
    step = train_step.make_candidate_step(cfg, ctx.env, g, ctx.sum_graphdef, text.phi_graphdef)
    out = []
    for i in range(keys):
        m = jax.device_get(
            step(params, ctx.frozen, jax.random.fold_in(jax.random.PRNGKey(cfg.seed), i))
        )
        prog = m["start_error_cm"][:, None] - m["spatial_error_cm"]
        for w in range(prog.shape[0]):
            out.append(np.stack([m["clip_score"][w], prog[w], m["success"][w]], -1))
        print(f"candidates {i + 1}/{keys}", flush=True)
    return out


ACTORS = (("expert", 1.0, False), ("random", 0.0, True), ("policy", 0.0, False))


def rollouts(cfg, text, g, params, n: int) -> tuple[Any, dict[str, dict], np.ndarray]:
    """The seen split's eval env, {actor: ``demos.generate``'s arrays of its ``n``
    episodes, with their observations} for the expert, random actions and the policy
    (the same episodes each), and the spatial error each episode starts from [n]."""
    env = tabletop.make("seen", cfg=cfg.env, seed=cfg.seed, role="eval")
    table = agent.instruction_table(text, env.bank.instructions, cfg.text.max_len)
    learner = agent.policy_actor(g, params, table)[1]
    batch = min(cfg.train.eval_batch, n)
    # the error each episode starts from: generate's chunk keys, the rollout's reset key
    start = jax.jit(
        jax.vmap(lambda k: env.reset(jax.random.split(k)[0]).metrics["spatial_error_cm"])
    )
    chunk_keys = lambda i: jax.random.split(
        jax.random.fold_in(jax.random.PRNGKey(cfg.seed), i), batch
    )  # noqa: E731
    starts = np.concatenate([np.asarray(start(chunk_keys(i))) for i in range(-(-n // batch))])[:n]
    out = {}
    for name, beta, rand in ACTORS:
        c0 = rollout.mixture_carry(beta, learner, expert_lib.init(), random=rand)
        out[name] = demos.generate(env, n, batch, cfg.seed, cfg.env.episode_steps,
                                   progress=False, actor=(agent.mixed_actor(env, g), c0),
                                   keep_obs=True)  # fmt: skip
        print(name, report.fmt_rate(out[name]["success"]), flush=True)
    return env, out, starts


def whole_world(res: dict, scenes: list, on_table: np.ndarray, tok=None) -> sm.World:
    """The ``summarizer.World`` of whole episodes (``demos.generate``'s arrays ``res``,
    with observations; their scenes and on_table [n, K]): their first observation and
    their last (and, with ``tok``, the objects' names a pointer summarizer writes)."""
    n = len(res["success"])
    last = np.maximum(res["valid"].sum(1).astype(int) - 1, 0)
    return sm.episode_world(res, np.arange(n), np.zeros(n, int), last, scenes, on_table, tok)


def summary_fn(cfg, sum_graphdef):
    """A jitted (sum_params, actions, world, valid) -> ``refine.summary_tokens``' ids, mask:
    compiled once per batch shape, whatever the summarizer's parameters."""
    return jax.jit(lambda sp, a, w, v: refine.summary_tokens(sum_graphdef, sp, a, cfg, w, v))


def episode_summaries(fn, sp, res: dict, world, batch: int) -> tuple[np.ndarray, ...]:
    """Summaries of whole episodes as a candidate's are made (``fn``: ``summary_fn``;
    sp: the summarizer's parameters): their executed actions up to the episode's end
    and, for a ``cotrl.sum_world`` summarizer, their ``world`` (``whole_world``; None
    otherwise) -> ids, mask [n, L]."""
    n = len(res["success"])
    acts, valid = res["executed"], res["valid"]
    cut = lambda a, i: jnp.asarray(a[i : i + batch])  # noqa: E731
    parts = [jax.device_get(fn(sp, cut(acts, i), None if world is None else
                               jax.tree.map(lambda a, i=i: cut(a, i), world), cut(valid, i)))
             for i in range(0, n, batch)]  # fmt: skip
    return tuple(np.concatenate([p[j] for p in parts]) for j in range(2))


def episodes(cfg, run: Path, text, g, params, n: int) -> dict[str, list[np.ndarray]]:
    """{actor: one (CLIPScore, progress, success) row [1, 3] per episode}."""
    env, res_by, starts = rollouts(cfg, text, g, params, n)
    table = agent.instruction_table(text, env.bank.instructions, cfg.text.max_len)
    sg, sp = runs.load_summarizer(run, cfg)
    summarize = summary_fn(cfg, sg)
    embed = jax.jit(lambda i, m: reward.embed(text.phi_graphdef, text.phi_params, i, m))
    rows = {}
    for name, res in res_by.items():
        bi = res["bank_index"]
        world = None
        if cfg.cotrl.sum_world:
            world = whole_world(res, [env.bank.scenes[i] for i in bi], env.bank.on_table[bi],
                                text.tok)  # fmt: skip
        ids, mask = episode_summaries(summarize, sp, res, world, min(cfg.train.eval_batch, n))
        goal = np.asarray(table.goal)[res["bank_index"]]
        emb = embed(jnp.asarray(ids), jnp.asarray(mask))
        clip = np.asarray(reward.clip_score(emb, jnp.asarray(goal), cfg.cotrl.clip_w))
        prog = starts - res["spatial_error_cm"]
        rows[name] = [np.asarray([[clip[i], prog[i], res["success"][i]]]) for i in range(n)]
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--keys", type=int, default=16, help="candidate steps (B worlds each)")
    ap.add_argument("--episodes", type=int, default=64, help="episodes per actor")
    ap.add_argument("--set", nargs="*", default=[], metavar="SECTION.FIELD=V")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    run = Path(args.run)
    try:
        cfg = runs.load_config(run, args.set)
    except FileNotFoundError as e:
        raise SystemExit(f"reward_validity: {e}") from None
    text = runs.load_text(run, cfg)
    g, params = runs.load_policy(run, cfg)
    actors = tuple(a[0] for a in ACTORS) if args.episodes > 0 else ()
    eps = episodes(cfg, run, text, g, params, args.episodes) if actors else {}
    cands = candidates(cfg, run, text, g, params, args.keys)
    c = cfg.cotrl
    rows = [row(f"beam candidates ({c.beam_width} per world, {c.beam_horizon} steps)", cands),
            *(row(f"{name} episodes", eps[name]) for name in actors)]  # fmt: skip
    if actors:
        rows.append(row("all episodes", [r for name in actors for r in eps[name]]))
    stem = Path(args.out or RESULTS / f"reward_validity_{cfg.name}")
    cols = ["trajectories", "n", "success % [Wilson 95 %]", "mean progress cm",
            "Spearman(CLIPScore, progress) [95 %]", "ROC-AUC success [95 %]",
            "CLIPScore success / failure"]  # fmt: skip
    notes = [f"- run `{run}`, its final policy, text stack and summarizer. Beam candidates: "
             f"{args.keys} calls of CoT-RL's own candidate step ({c.num_envs} worlds of the "
             f"seen split's train bank, {c.rollout_steps} prefix steps, K {c.beam_width}, T "
             f"{c.beam_horizon}); episodes: {args.episodes} of the seen split's eval bank per "
             f"actor ({cfg.env.episode_steps} steps), their executed actions summarized as a "
             f"candidate's (the summarizer reads the first {c.sum_max_runs} merged symbol runs)",
             "- progress: the task's spatial error where the trajectory started minus where "
             "it ended (cm); intervals: 95 % percentile bootstrap over worlds (a world's "
             "candidates together) or episodes; '-' where a row has one outcome or constant "
             "scores",
             f"- its summarizer: {'symbols and one token per object (cotrl.sum_world)' if c.sum_world else 'symbols only'}, "
             f"{cfg.train.sum_steps} steps"
             + (f", {cfg.train.sum_recolor} recoloured copies of each pair" if c.sum_world else ""),
             f"- its training: {trained_as(cfg)}"
             + (f"; overrides: {' '.join(args.set)}" if args.set else "")]  # fmt: skip
    title = "CoT-RL's reward against task progress"
    print(report.markdown_report(title, cfg.name, notes, cols, rows, f"{stem}.md"))


if __name__ == "__main__":
    main()
