"""Does a trained run's policy fit its demonstrations, and does it act on them?

    python research/vla_fit.py --run runs/tiny [--episodes 16] [--phase pretrain] [--new 32]
        [--heldout 32] [--out research/results/vla_fit_tiny.md]

Reads a run directory of ``python -m svm_jax.train`` (its config, demonstrations,
frozen text side and a policy checkpoint) and measures, on the run's own successful
demonstrations:

- teacher-forced action MSE per 32-step slice of the episode, two ways: the decoder
  run over the whole episode from t = 0 (the state closed-loop control builds), and
  over 32-step windows each starting from an empty state (what ``train.bc_window`` =
  32 trains on). A gap between the two is a train / control mismatch of the decoder's
  state, not a generalisation failure;
- R^2 of the predicted translation and gripper against the expert's, over the first
  four steps (where the expert heads for the object: the action is a function of
  where the object is) and over the whole episode;
- the same R^2 with an input taken away from the trained policy: each episode given
  another's instruction, and the geometry, depth and RGB-only gates (what its fit
  relies on; a fit that ignores the instruction cannot know which object to move);
- closed-loop replay: the policy from the first ``--episodes`` demonstrations' own
  initial states (the "train" bank, the demonstrations' keys), success [Wilson 95 %]
  next to the expert's on the same layouts; with ``--new N``, the policy, the expert
  and a random policy on N layouts of the "eval" bank (none a demonstration's);
- with ``--heldout N``, the teacher-forced fit on N rendered expert episodes of the
  "eval" bank: a fit much worse there than on the demonstrations is overfitting.

Writes one markdown file with a generated provenance header.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from svm_jax import report  # noqa: E402
from svm_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

set_mjx_cpu_flags()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

from svm_jax import agent  # noqa: E402
from svm_jax.data import demos  # noqa: E402
from svm_jax.env import tabletop  # noqa: E402
from svm_jax.models.fusion import Gates  # noqa: E402
from svm_jax.models.policy import POLICY_OBS  # noqa: E402
from svm_jax.pretrain import stored_obs  # noqa: E402
from svm_jax.report import fmt_rate  # noqa: E402
from svm_jax.runs import load_config, load_policy, load_text  # noqa: E402

SLICE = 32


def teacher_forced(g, params, data, table, rows, window: int, gates=None) -> np.ndarray:
    """Predicted mean actions [len(rows), T, 7], the decoder over windows of ``window``
    steps from an empty state (0 = the whole episode); ``gates``: the input ablation."""
    gates = Gates.make() if gates is None else gates
    policy = nnx.merge(g, params)
    t_all = data["valid"].shape[1]
    w = window or t_all

    @jax.jit
    def pred(obs, tok, mask, gates):
        return policy.forward_sequence(policy.encode_sequence(obs, tok, mask, gates)).mean

    out = np.zeros((len(rows), t_all, 7), np.float32)
    for s in range(0, t_all, w):
        sl = slice(s, min(s + w, t_all))
        n = sl.stop - sl.start
        pad = lambda a, n=n: np.pad(a, [(0, 0), (0, w - n)] + [(0, 0)] * (a.ndim - 2))
        obs = stored_obs({k: pad(data[k][rows, sl]) for k in POLICY_OBS})
        out[:, sl] = np.asarray(pred(obs, table.tokens[rows], table.mask[rows], gates))[:, :n]
    return out


def pointer_accuracy(g, params, data, table, rows, targets: np.ndarray) -> float:
    """How often the policy's object pointers pick the spec's objects (A, B), over the
    first 32 valid steps of each episode and the pointers with a target; nan: none."""
    policy = nnx.merge(g, params)
    obs = stored_obs({k: data[k][rows, :SLICE] for k in POLICY_OBS})
    _, logits = jax.jit(
        lambda o, t, m: policy.encode_sequence(o, t, m, Gates.make(), pointers=True)
    )(obs, table.tokens[rows], table.mask[rows])
    pick = np.asarray(jnp.argmax(logits, axis=-1))  # [N, T, 2]
    tgt = targets[rows][:, None, :]
    has = (tgt >= 0) & (data["valid"][rows, :SLICE] > 0)[..., None]
    return float((pick == tgt)[has].mean()) if has.any() else float("nan")


def by_slice(err: np.ndarray, valid: np.ndarray) -> list[float]:
    """Mean of err [N, T] over the valid steps of each SLICE-step slice."""
    t_all = err.shape[1]
    res = []
    for s in range(0, t_all, SLICE):
        v = valid[:, s : s + SLICE]
        res.append(float((err[:, s : s + SLICE] * v).sum() / max(v.sum(), 1)))
    return res


def r2(pred: np.ndarray, target: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Coefficient of determination per action component over the steps where mask is 1."""
    p, y = pred[mask > 0], target[mask > 0]
    ss = ((y - y.mean(0)) ** 2).sum(0)
    out = 1 - ((p - y) ** 2).sum(0) / np.maximum(ss, 1e-12)
    return np.where(ss > 1e-6 * len(y), out, np.nan)  # a constant target has none


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--episodes", type=int, default=16, help="demonstrations replayed")
    ap.add_argument("--phase", default="", help="checkpoint phase (default: the latest)")
    ap.add_argument("--new", type=int, default=0, help="also this many new layouts (eval bank)")
    ap.add_argument("--heldout", type=int, default=0,
                    help="also the teacher-forced fit on this many expert episodes of the eval bank")  # fmt: skip
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    root = Path(args.run)
    cfg = load_config(root)
    text = load_text(root, cfg)
    phases = (args.phase,) if args.phase else ("cotrl", "dagger", "pretrain")
    g, params = load_policy(root, cfg, phases=phases)
    data, meta = demos.load(root / "demos")
    table = agent.instruction_table(text, meta["instructions"], cfg.text.max_len)
    ok = np.flatnonzero(data["success"] > 0)
    rows = ok[: args.episodes]
    valid = data["valid"][rows]
    acts = data["actions"][rows]
    p_full = teacher_forced(g, params, data, table, rows, 0)
    p_win = teacher_forced(g, params, data, table, rows, cfg.train.bc_window)
    full = by_slice(((p_full - acts) ** 2).mean(-1), valid)
    win = by_slice(((p_win - acts) ** 2).mean(-1), valid)
    first = valid * (np.arange(valid.shape[1]) < 4)
    r2_first, r2_all = r2(p_full, acts, first), r2(p_full, acts, valid)
    print("full", full, "window", win, flush=True)
    ptr = pointer_accuracy(g, params, data, table, rows, data["target_objects"])
    # inputs taken away from the trained policy: what its fit relies on
    nxt = np.roll(np.arange(len(meta["instructions"])), -1)  # each episode: the next one's
    other = agent.Instructions(table.tokens[nxt], table.mask[nxt], table.goal[nxt])
    mse = lambda p: float(((p - acts) ** 2).mean(-1)[valid > 0].mean())
    ablations = [("every input", r2_first, r2_all, mse(p_full))]
    for name, tab, gates in (
        ("another episode's instruction", other, None),
        ("no geometry (boxes, poses, object tokens)", table, Gates.make(use_geometry=0.0)),
        ("no depth", table, Gates.make(use_depth=0.0)),
        ("RGB and text only", table, Gates.make(rgb_only=1.0)),
    ):
        p = teacher_forced(g, params, data, tab, rows, 0, gates)
        ablations.append((name, r2(p, acts, first), r2(p, acts, valid), mse(p)))

    # closed-loop replay of the demonstrations' layouts: the demos phase's env and keys
    t = cfg.train
    env = tabletop.make("seen", cfg=cfg.env, seed=cfg.seed, role="train")
    n = int(rows.max()) + 1
    n = -(-n // t.demo_batch) * t.demo_batch
    rtable = agent.instruction_table(text, env.bank.instructions, cfg.text.max_len)
    res = demos.generate(env, n, t.demo_batch, cfg.seed, cfg.env.episode_steps,
                         record_obs=False, progress=False,
                         actor=agent.policy_actor(g, params, rtable))  # fmt: skip
    same = np.array_equal(res["bank_index"][:n], data["bank_index"][:n])
    pol = res["success"][rows]
    exp = data["success"][rows]
    held = None
    if args.heldout:  # the expert on eval-bank layouts, rendered: the fit off its own data
        env_h = tabletop.make("seen", cfg=cfg.env, seed=cfg.seed, role="eval")
        h = demos.generate(env_h, args.heldout, min(t.demo_batch, args.heldout), cfg.seed + 1,
                           cfg.env.episode_steps, progress=False)  # fmt: skip
        with tempfile.TemporaryDirectory() as d:  # the saved form: specs -> target objects
            demos.save(d, h, env_h, {"split": "seen", "role": "eval"})
            h, hmeta = demos.load(d)
        hrows = np.flatnonzero(h["success"] > 0)
        htab = agent.instruction_table(text, hmeta["instructions"], cfg.text.max_len)
        hv, ha = h["valid"][hrows], h["actions"][hrows]
        hp = teacher_forced(g, params, h, htab, hrows, 0)
        hmse = float(((hp - ha) ** 2).mean(-1)[hv > 0].mean())
        hfirst = hv * (np.arange(hv.shape[1]) < 4)
        hptr = pointer_accuracy(g, params, h, htab, hrows, h["target_objects"])
        held = (len(hrows), r2(hp, ha, hfirst), r2(hp, ha, hv), hmse, hptr)
    new = {}
    if args.new:  # the seen split on the "eval" bank: layouts no demonstration has
        from svm_jax.evaluate import Evaluator

        new = Evaluator(cfg, text, [(g, params)], args.new).condition("seen")

    md = [report.header("Fit and replay of a trained run's policy", cfg.name)]
    md.append(
        f"- run: `{root}`; policy checkpoint: {phases[0] if args.phase else 'latest phase'}; "
        f"{t.demo_episodes} demonstrations ({len(ok)} successful), {t.bc_steps} pretraining "
        f"steps on windows of {t.bc_window or 'whole'} steps; families "
        f"{cfg.env.families or 'all'}"
    )
    md.append(
        f"- measured on the first {len(rows)} successful demonstrations; replay layouts "
        f"{'equal' if same else 'DIFFER from'} the demonstrations' (bank indices)\n"
    )
    md.append("| steps | MSE, decoder from t = 0 | MSE, 32-step windows from an empty state |")
    md.append("|---|---|---|")
    for i, (a, b) in enumerate(zip(full, win, strict=True)):
        md.append(f"| {i * SLICE}-{(i + 1) * SLICE - 1} | {a:.4f} | {b:.4f} |")
    md.append("")
    md.append("| R^2 of the teacher-forced mean (decoder from t = 0) | x | y | z | gripper |")
    md.append("|---|---|---|---|---|")
    for name, v in (("first 4 steps", r2_first), ("all valid steps", r2_all)):
        cells = ("-" if np.isnan(v[i]) else f"{v[i]:.2f}" for i in (0, 1, 2, 6))
        md.append(f"| {name} | " + " | ".join(cells) + " |")
    md.append("")
    md.append("| teacher forced on (decoder from t = 0) | R^2 x, y: first 4 steps | R^2 x, y: "
              "all steps | MSE, all steps |")  # fmt: skip
    md.append("|---|---|---|---|")
    for name, a, b, mse in ablations:
        md.append(f"| {name} | {a[0]:.2f}, {a[1]:.2f} | {b[0]:.2f}, {b[1]:.2f} | {mse:.4f} |")
    if held is not None:
        n_h, a, b, mse, _ = held
        md.append(f"| held out: {n_h} successful expert episodes of the eval bank | "
                  f"{a[0]:.2f}, {a[1]:.2f} | {b[0]:.2f}, {b[1]:.2f} | {mse:.4f} |")  # fmt: skip
    md.append("")
    md.append(f"- object pointers on the spec's objects (A, B), first {SLICE} steps: "
              f"{100 * ptr:.1f} % correct"
              + ("" if held is None else f"; on the held-out episodes {100 * held[4]:.1f} %")
              + "\n")  # fmt: skip
    md.append("| replay of the same layouts | episodes | success % [95 %] |")
    md.append("|---|---|---|")
    md.append(f"| expert (the demonstrations) | {len(rows)} | {fmt_rate(exp)} |")
    md.append(f"| policy, closed loop | {len(rows)} | {fmt_rate(pol)} |")
    if new:
        md.append("")
        md.append("| new layouts (the eval bank's seen split) | episodes | success % [95 %] "
                  "| spatial error cm: median [25 %, 75 %] |")  # fmt: skip
        md.append("|---|---|---|---|")
        for name in ("policy", "expert", "random"):
            r = new[name]
            q = np.percentile(r["spatial_error_cm"], [50, 25, 75])
            md.append(f"| {name} | {len(r['success'])} | {fmt_rate(r['success'])} "
                      f"| {q[0]:.1f} [{q[1]:.1f}, {q[2]:.1f}] |")  # fmt: skip
    text_md = "\n".join(md) + "\n"
    print(text_md)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text_md)


if __name__ == "__main__":
    main()
