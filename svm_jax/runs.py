"""A run directory's trained parts, read back: text stack, summarizer, policy.

``python -m svm_jax.train`` writes them (layout in its docstring); evaluation,
benchmarks and experiments read them through these loaders, whose errors name
the missing file or phase.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

from flax import nnx

from svm_jax import config as config_lib
from svm_jax.config import Config


class TrainingError(RuntimeError):
    """A run that cannot go on (NaN loss, missing inputs); the message names phase and step."""


def load_config(run_root: Path | str, overrides: Sequence[str] = ()) -> Config:
    """A run directory's config (its ``config.json``, written by the train command), with
    ``section.field=V`` overrides applied. FileNotFoundError names the missing directory
    or file; ``config.ConfigError`` a bad field or value."""
    root = Path(run_root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such run directory")
    f = root / "config.json"
    if not f.is_file():
        raise FileNotFoundError(f"{f} does not exist (not a run directory)")
    cfg = config_lib.from_dict(json.loads(f.read_text()))
    return config_lib.apply_overrides(cfg, list(overrides))


def load_text(run_root: Path, cfg: Config):
    """The run's frozen text stack (tokenizer, instruction encoder, phi)."""
    from svm_jax.agent import TextStack
    from svm_jax.text import load_checkpoint, load_tokenizer

    d = run_root / "text"
    for sub in ("tokenizer", "phi"):
        if not (d / sub).exists():
            raise TrainingError(f"{d / sub} is missing: run the text phase first")
    tok = load_tokenizer(d / "tokenizer")
    phi = load_checkpoint(d / "phi", "CLIPTextModelWithProjection")
    enc_tok = None
    if cfg.text.encoder == "minilm":
        from svm_jax.text import minilm

        enc, enc_tok = minilm.load_model(dtype=cfg.text.dtype), minilm.load_tokenizer()
        if enc.config.hidden_size != cfg.text.instruction_width:
            raise TrainingError(
                f"{minilm.NAME} is {enc.config.hidden_size} wide, the policy's text input "
                f"{cfg.text.instruction_width} (config.MINILM_WIDTH)"
            )
    elif cfg.text.encoder == "clip":
        enc = phi
    else:
        if not (d / "t5").exists():
            raise TrainingError(f"{d / 't5'} is missing: run the text phase first")
        enc = load_checkpoint(d / "t5", "T5EncoderModel")
    eg, ep = nnx.split(enc)
    pg, pp = nnx.split(phi)
    return TextStack(tok, eg, ep, pg, pp, enc_tok)


def stand_in(build_fn) -> tuple[nnx.GraphDef, nnx.State]:
    """(graphdef, zero state) of the module ``build_fn()`` makes, shapes only
    (``nnx.eval_shape``: no initialiser runs): the inputs a program is compiled for
    before the trained values exist."""
    g, shapes = nnx.split(nnx.eval_shape(build_fn))
    return g, _zeros(shapes)


def _zeros(shapes):
    """Zeros of a tree of shapes (``jax.ShapeDtypeStruct`` leaves)."""
    import jax
    import jax.numpy as jnp

    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


def load_summarizer(run_root: Path, cfg: Config):
    from svm_jax.checkpoint import CheckpointError, PhaseCheckpoints
    from svm_jax.cotrl import summarizer as sm

    g, s = stand_in(lambda: sm.build(cfg, nnx.Rngs(0)))  # restored below
    if not (Path(run_root) / "ckpt" / "summarizer" / "latest").exists():
        raise TrainingError(f"{run_root}: no summarizer checkpoint: run the summarizer phase first")
    try:
        state, _ = PhaseCheckpoints(run_root / "ckpt" / "summarizer").restore({"params": s})
    except CheckpointError as e:
        raise TrainingError(
            f"{run_root}/ckpt/summarizer: its parameters do not fit this summarizer (another "
            f"config, e.g. cotrl.sum_world={cfg.cotrl.sum_world} or cotrl.sum_pointer="
            f"{cfg.cotrl.sum_pointer} against a checkpoint of the other kind; a run from "
            f"before sum_world read symbols only): {str(e)[:300]}"
        ) from None
    return g, state["params"]


def load_policy(
    run_root: Path,
    cfg: Config,
    which: str = "latest",
    phases: tuple[str, ...] = ("cotrl", "dagger", "pretrain"),
    raw: bool = False,
):
    """(graphdef, params) of the run's policy: the first of ``phases`` with a checkpoint
    (by default after CoT-RL when it ran, else after DAgger, else after pretraining).
    A pretraining or DAgger policy is its parameters' moving average when the run kept
    one (``train.bc_ema``; ``raw``: the last step's parameters instead)."""
    import jax

    from svm_jax import pretrain
    from svm_jax.checkpoint import PhaseCheckpoints
    from svm_jax.models import build

    g, params = stand_in(lambda: build(cfg, nnx.Rngs(0)))  # restored below
    for phase in phases:
        if not (Path(run_root) / "ckpt" / phase / "latest").exists():
            continue
        ck = PhaseCheckpoints(Path(run_root) / "ckpt" / phase)
        if ck.latest_step() is not None:
            target = {"params": params}
            if phase in ("pretrain", "dagger") and cfg.train.bc_ema > 0:
                target["opt"] = _zeros(jax.eval_shape(pretrain.make_optimizer(cfg).init, params))
            try:
                state, _ = ck.restore(target, which)
            except (ValueError, KeyError, TypeError) as e:
                raise TrainingError(
                    f"{run_root}/ckpt/{phase}: its parameters do not fit this policy "
                    f"(a checkpoint from another config or an older svm_jax, e.g. one "
                    f"without the normalisation statistics): {str(e)[:300]}"
                ) from None
            return g, state["params"] if raw or "opt" not in state else pretrain.policy_params(
                state
            )
    raise TrainingError(f"{run_root}: no policy checkpoint under ckpt/{{{','.join(phases)}}}")


class CotrlContext(NamedTuple):
    """What CoT-RL needs of a run (``cotrl_context``): the training env, the policy's
    graphdef and starting parameters, the frozen inputs, PPO's optimizer, the jitted
    ``train_step`` / ``score_step`` (``cotrl.train_step.make_steps``) and the summarizer's
    graphdef (its parameters are in ``frozen``)."""

    env: Any
    graphdef: nnx.GraphDef
    params: nnx.State
    frozen: Any
    tx: Any
    train_step: Any
    score_step: Any
    sum_graphdef: Any


def cotrl_context(
    run_root: Path,
    cfg: Config,
    text: Any,
    phases: tuple[str, ...] = ("dagger", "pretrain"),
    mesh: Any = None,
    stand_ins: bool = False,
) -> CotrlContext:
    """The CoT-RL context of a run, built one way for the train command's cotrl phase and
    the experiments: the run seed's "train" bank of the seen split, its instruction
    table, the summarizer and phi frozen, and the policy of the first of ``phases`` with
    a checkpoint (by default after DAgger, else after pretraining). ``stand_ins``: zero
    policy and summarizer parameters of the trained ones' shapes (``stand_in``), to
    compile the step before they are trained (only the text stack must exist)."""
    from svm_jax import sharding
    from svm_jax.agent import instruction_table
    from svm_jax.cotrl import ppo, train_step
    from svm_jax.cotrl import summarizer as sm
    from svm_jax.env import tabletop
    from svm_jax.models import build

    env = tabletop.make("seen", cfg=cfg.env, seed=cfg.seed, role="train")
    if stand_ins:
        g, params = stand_in(lambda: build(cfg, nnx.Rngs(0)))
        sg, sp = stand_in(lambda: sm.build(cfg, nnx.Rngs(0)))
    else:
        g, params = load_policy(run_root, cfg, phases=phases)
        sg, sp = load_summarizer(run_root, cfg)
    table = instruction_table(text, env.bank.instructions, cfg.text.max_len)
    frozen = train_step.make_frozen(table, env.bank, sp, text.phi_params, text.tok)
    if mesh is not None:
        frozen = sharding.place_replicated(frozen, mesh)
    tx = ppo.make_optimizer(cfg.cotrl)
    step, score = train_step.make_steps(cfg, env, g, sg, text.phi_graphdef, tx, mesh=mesh)
    return CotrlContext(env, g, params, frozen, tx, step, score, sg)
