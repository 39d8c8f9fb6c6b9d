"""Success after each training phase of a run: its pretraining, DAgger and CoT-RL policies.

    python research/phase_success.py --run RUN_DIR [--episodes 64] [--out STEM]

Loads the run's latest checkpoint of each phase that has one (``ckpt/pretrain``,
``ckpt/dagger``, ``ckpt/cotrl``) and rolls each policy out, alone, on the run's final
evaluation episodes: the seen split's "eval" bank, the run's seed, episode length and
evaluation batch, through the evaluation's own compiled rollout (``agent.mixed_actor``
at beta 0), so the last phase's row is the eval phase's policy row. With a moving
average of the weights (``train.bc_ema``) the pretraining and DAgger rows come twice:
the average (the policy the phase hands on) and the last step's weights. Writes STEM.md
(default research/results/phase_success_<preset>.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from svm_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

set_mjx_cpu_flags()


from svm_jax import agent, report, runs  # noqa: E402
from svm_jax.data import demos  # noqa: E402
from svm_jax.env import expert as expert_lib  # noqa: E402
from svm_jax.env import rollout, tabletop  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
PHASES = ("pretrain", "dagger", "cotrl")


def steps_of(run: Path, phase: str) -> str:
    """The phase's training steps from its phases/<phase>.json ("" when absent)."""
    p = run / "phases" / f"{phase}.json"
    return str(json.loads(p.read_text()).get("steps", "")) if p.exists() else ""


def trained_as(cfg) -> str:
    """The run's training settings that a phase's success depends on, in one line."""
    t, m = cfg.train, cfg.model
    return (f"{t.demo_episodes} demonstrations (DART {t.demo_noise}), {t.bc_steps} pretraining "
            f"steps of {t.bc_batch} x {t.bc_window} at lr {t.bc_lr} ({t.bc_schedule}, moving "
            f"average {t.bc_ema or 'none'}), "
            f"{t.dagger_rounds} DAgger rounds of {t.dagger_episodes} episodes (beta "
            f"{t.dagger_beta}, {t.dagger_steps} steps), {t.cotrl_steps} CoT-RL steps at lr "
            f"{cfg.cotrl.lr}; width {m.d_model}, pair tokens {m.pair_tokens}")  # fmt: skip


def roll(env, cfg, graphdef, learner, episodes: int) -> dict:
    """The policy whose ``policy_actor`` carry is ``learner`` on ``episodes`` of ``env``'s
    bank through the evaluation's compiled rollout (``agent.mixed_actor`` at beta 0)."""
    c0 = rollout.mixture_carry(0.0, learner, expert_lib.init())
    return demos.generate(env, episodes, min(cfg.train.eval_batch, episodes), cfg.seed,
                          cfg.env.episode_steps, progress=False,
                          actor=(agent.mixed_actor(env, graphdef), c0), keep_obs=False)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--episodes", type=int, default=0, help="0: the run's eval_episodes")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    run = Path(args.run)
    try:
        cfg = runs.load_config(run, ())
    except FileNotFoundError as e:
        raise SystemExit(f"phase_success: {e}") from None
    episodes = args.episodes or cfg.train.eval_episodes
    trained = [ph for ph in PHASES if (run / "ckpt" / ph / "latest").exists()]
    if not trained:
        raise SystemExit(f"phase_success: {run}/ckpt holds no policy checkpoint "
                         f"(of {', '.join(PHASES)}): run the pretrain phase first")  # fmt: skip
    text = runs.load_text(run, cfg)
    env = tabletop.make("seen", cfg=cfg.env, seed=cfg.seed, role="eval")
    table = agent.instruction_table(text, env.bank.instructions, cfg.text.max_len)
    rows = []
    for phase in trained:
        # with a moving average (train.bc_ema) also its last step's weights, on the same
        # episodes: what the average adds
        both = phase != "cotrl" and cfg.train.bc_ema > 0
        for raw in (False, True) if both else (False,):
            g, p = runs.load_policy(run, cfg, phases=(phase,), raw=raw)
            res = roll(env, cfg, g, agent.policy_actor(g, p, table)[1], episodes)
            name = f"{phase} (last step's weights)" if raw else phase
            if both and not raw:
                name = f"{phase} (moving average {cfg.train.bc_ema})"
            rows.append([name, steps_of(run, phase), report.fmt_rate(res["success"]),
                         report.fmt(res["spatial_error_cm"])])  # fmt: skip
            print(rows[-1], flush=True)
    stem = Path(args.out or RESULTS / f"phase_success_{cfg.name}")
    cols = ["after phase", "its steps", "success % [Wilson 95 %]", "spatial error cm"]
    notes = [f"- run `{run}`: each phase's latest checkpoint rolled out alone on {episodes} "
             f"episodes of the seen split's eval bank (seed {cfg.seed}, "
             f"{cfg.env.episode_steps} steps), the run's final evaluation episodes; success "
             "[Wilson 95 %], spatial error mean ± 95 % Student-t",
             f"- its training: {trained_as(cfg)}"]  # fmt: skip
    title = "Success after each training phase"
    print(report.markdown_report(title, cfg.name, notes, cols, rows, f"{stem}.md"))


if __name__ == "__main__":
    main()
