"""python -m svm_jax.train: text -> demonstrations -> summarizer -> pretraining -> DAgger -> CoT-RL -> eval.

    python -m svm_jax.train                          # the tiny preset, a new run directory
    python -m svm_jax.train --preset paper --model.decoder transformer
    python -m svm_jax.train --resume runs/tiny-20261214-2100
    python -m svm_jax.train --mesh.data 4 --cotrl.num_envs 8   # 4 GPUs of one host

Scale-out (``svm_jax.sharding``): ``--mesh.data N`` splits the pretraining and
CoT-RL batches over N devices, ``--mesh.fsdp M`` shards parameters and optimizer
state; several hosts start the same command with ``--mesh.coordinator``,
``--mesh.num_processes``, ``--mesh.process_id`` (or SVM_JAX_* env vars). Only
process 0 writes the run directory's logs, config and summaries; the host-side
phases (text, demos, summarizer, eval) run on process 0 while the others wait;
pretraining and CoT-RL run on all. ``--resume`` accepts ``--mesh.*`` overrides:
a checkpoint restores onto any mesh.

Every config field is a flag (``--section.field VALUE``; ``--help`` lists them
with their documentation). Phases run in order and each is skipped when its
output exists, so ``--resume`` after a kill (even ``kill -9``) picks up the
phase that was running from its last checkpoint (``train.ckpt_every``).

A run directory holds:
  config.json         the resolved config (``--resume`` reads it back)
  metrics.jsonl       one JSON row per logged step: {"phase", "step", ...metrics}
  tb/                 TensorBoard event files (same scalars)
  demos/              the expert demonstrations (``svm_jax.data.demos`` format)
  dagger/round_<i>/   DAgger round i's relabelled episodes (same format; ``phase_dagger``)
  text/               tokenizer, phi (CLIP-style, HF format), the instruction encoder
  ckpt/<phase>/       orbax checkpoints: latest/ and best/
  phases/<phase>.json the one-line summary of a finished phase, with its wall seconds
                      and compile figures (compile:compile_s, compile:lower_s,
                      compile:programs, compile:cache_hits; ``svm_jax.compile_stats``)
  eval.md, eval.csv   the evaluation table (seen split: policy, expert, random)
  curves.png          learning curves (curves.md: metrics logged at fewer than 5 steps)
  episodes.gif        the first evaluation episodes from a viewing camera, the policy
                      beside the expert, with instruction and outcome
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import json
import math
import os
import shutil
import signal
import time
from pathlib import Path
from typing import Any

from svm_jax.xla_flags import set_mjx_cpu_flags

set_mjx_cpu_flags()  # before jax is imported

import jax  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

from svm_jax import compile_stats, report, sharding  # noqa: E402
from svm_jax import config as config_lib  # noqa: E402
from svm_jax.config import Config  # noqa: E402
from svm_jax.runs import TrainingError, load_config, load_text, stand_in  # noqa: E402

PHASES = ("text", "demos", "summarizer", "pretrain", "dagger", "cotrl", "eval")
HOST_PHASES = ("text", "demos", "summarizer", "eval")
"""Phases that run on process 0 only (the others wait); pretrain, dagger and cotrl run on all
(dagger's rollouts on process 0)."""


# --------------------------------------------------------------------------- command line


def field_docs() -> dict[str, str]:
    """ "section.field" -> the docstring under the field in config.py (first line)."""
    tree = ast.parse(inspect.getsource(config_lib))
    kinds = {f.name: config_lib.field_type(f.name) for f in dataclasses.fields(Config)}
    sections = {k.__name__: name for name, k in kinds.items() if dataclasses.is_dataclass(k)}
    docs: dict[str, str] = {}
    for node in tree.body:
        if not isinstance(node, ast.ClassDef) or node.name not in sections:
            continue
        body = node.body
        for a, b in zip(body, body[1:] + [None], strict=True):
            if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name):
                doc = ""
                if isinstance(b, ast.Expr) and isinstance(getattr(b, "value", None), ast.Constant):
                    doc = str(b.value.value).strip().split("\n")[0]
                docs[f"{sections[node.name]}.{a.target.id}"] = doc
    return docs


def config_paths() -> list[str]:
    out = []
    for f in dataclasses.fields(Config):
        kind = config_lib.field_type(f.name)
        if dataclasses.is_dataclass(kind):
            out += [f"{f.name}.{g.name}" for g in dataclasses.fields(kind)]
    return out


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m svm_jax.train",
        usage="%(prog)s [--preset P] [--run DIR | --resume DIR] [--phases A,B] [--section.field V ...]",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Presets: "
        + ", ".join(sorted(config_lib.PRESETS))
        + ". Phases: "
        + ", ".join(PHASES),
    )
    ap.add_argument("--preset", default="tiny", help="named preset (default: tiny)")
    ap.add_argument("--run", default="", help="run directory (default: runs/<preset>-<time>)")
    ap.add_argument("--resume", default="", metavar="RUN_DIR", help="continue a run")
    ap.add_argument("--phases", default=",".join(PHASES), help="comma-separated phases to run")
    ap.add_argument("--demos", default="", help="use this demonstration directory (copied in)")
    ap.add_argument("--seed", type=int, default=None, help="config seed")
    compile_stats.add_flag(ap)
    docs = field_docs()
    base = config_lib.PRESETS["tiny"]
    g = ap.add_argument_group("config fields (--section.field VALUE)")
    for path in config_paths():
        section, name = path.split(".")
        default = getattr(getattr(base, section), name)
        g.add_argument(f"--{path}", dest=f"cfg:{path}", default=None, metavar="V",
                       help=f"{docs.get(path, '')} [tiny: {default}]".replace("%", "%%"))  # fmt: skip
    return ap


def resolve(args: argparse.Namespace) -> tuple[Config, Path]:
    """(config, run dir) from the parsed flags; ConfigError names a bad field."""
    overrides = [
        f"{k[4:]}={v}" for k, v in vars(args).items() if k.startswith("cfg:") and v is not None
    ]
    if args.resume:
        root = Path(args.resume)
        try:
            cfg = load_config(root)
        except FileNotFoundError as e:
            raise TrainingError(f"--resume {e}") from None
        placement = [o for o in overrides if o.startswith("mesh.")]  # never changes results
        if len(placement) < len(overrides) or args.seed is not None:
            raise config_lib.ConfigError(
                "--resume takes the run's config; drop the overrides (only --mesh.* may change)"
            )
        return config_lib.apply_overrides(cfg, placement), root
    cfg = config_lib.get_preset(args.preset)
    if args.seed is not None:
        cfg = dataclasses.replace(cfg, seed=args.seed)
    cfg = config_lib.apply_overrides(cfg, overrides)
    root = Path(args.run or f"runs/{cfg.name}-{time.strftime('%Y%m%d-%H%M%S')}")
    return cfg, root


# --------------------------------------------------------------------------- the run directory


class Run:
    """Files of a run directory; metrics go to metrics.jsonl and TensorBoard.

    Only process 0 (``sharding.is_main_process``) writes; on the others ``log``,
    ``finish`` and ``truncate`` do nothing, so a multi-host run has one writer.
    """

    def __init__(self, root: Path, cfg: Config):
        self.root, self.cfg = root, cfg
        self.main = sharding.is_main_process()
        self._mesh = None
        if self.main:
            root.mkdir(parents=True, exist_ok=True)
            (root / "phases").mkdir(exist_ok=True)
            f = root / "config.json"
            if not f.exists():
                f.write_text(json.dumps(config_lib.to_dict(cfg), indent=1))
        self._tb = None
        self.ahead = compile_stats.Ahead()

    @property
    def mesh(self):
        """The ("data", "fsdp") device mesh of ``cfg.mesh`` (built on first use)."""
        if self._mesh is None:
            self._mesh = sharding.make_mesh(self.cfg.mesh)
        return self._mesh

    @property
    def tb(self):
        if self._tb is None:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(str(self.root / "tb"))
        return self._tb

    def done(self, phase: str) -> bool:
        return (self.root / "phases" / f"{phase}.json").exists()

    def finish(self, phase: str, summary: dict) -> None:
        if not self.main:
            return
        f = self.root / "phases" / f"{phase}.json"
        f.write_text(json.dumps(summary))
        print(f"[{phase}] done: " + json.dumps(summary), flush=True)

    def truncate(self, phase: str, after: int) -> None:
        """Drop metric rows of ``phase`` past step ``after`` (they are redone on resume)."""
        f = self.root / "metrics.jsonl"
        if not self.main or not f.exists():
            return
        rows = [json.loads(x) for x in f.read_text().splitlines() if x.strip()]
        keep = [r for r in rows if not (r["phase"] == phase and r["step"] > after)]
        f.write_text("".join(json.dumps(r) + "\n" for r in keep))

    def log(self, phase: str, step: int, metrics: dict[str, float]) -> None:
        if not self.main:
            return
        row = {"phase": phase, "step": step, **{k: float(v) for k, v in metrics.items()}}
        with open(self.root / "metrics.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        for k, v in metrics.items():
            self.tb.add_scalar(f"{phase}/{k}", float(v), step)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def _progress(total: int, desc: str, initial: int = 0):
    return report.progress(total, desc, initial)


def _kill_point(phase: str, step: int) -> None:
    """Tests simulate ``kill -9`` here: SVM_JAX_KILL_AT="phase:step" (after that step's checkpoint)."""
    if os.environ.get("SVM_JAX_KILL_AT") == f"{phase}:{step}":
        os.kill(os.getpid(), signal.SIGKILL)


def _check_finite(phase: str, step: int, metrics: dict[str, float], ckpt_step: int | None) -> None:
    bad = {k: v for k, v in metrics.items() if not math.isfinite(v)}
    if bad:
        kept = f"the last good checkpoint is step {ckpt_step}" if ckpt_step else "no checkpoint yet"
        raise TrainingError(f"{phase} step {step}: non-finite {bad}; stopped ({kept})")


# --------------------------------------------------------------------------- phases


def env_for(cfg: Config, split: str = "seen", seed: int | None = None, **overrides: Any):
    """The training env: the run seed's "train" task bank (demonstrations, CoT-RL); the
    eval phase draws from the "eval" bank (``evaluate.Evaluator``)."""
    from svm_jax.env import tabletop

    seed = cfg.seed if seed is None else seed
    return tabletop.make(split, cfg=cfg.env, seed=seed, role="train", **overrides)


def phase_demos(run: Run, demos_from: str = "") -> dict:
    """Expert demonstrations on the seen split; chunks are saved as they finish."""
    from svm_jax.agent import mixed_actor, stand_in_learner
    from svm_jax.data import demos
    from svm_jax.env import expert as expert_lib
    from svm_jax.env import rollout

    cfg, out = run.cfg, run.root / "demos"
    if demos_from:
        shutil.copytree(demos_from, out, dirs_exist_ok=True)
        data, _ = demos.load(out)
        return {"episodes": len(data["success"]), "success": float(data["success"].mean()),
                "from": demos_from}  # fmt: skip
    parts = out / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    done = []
    for i in range(len(list(parts.glob("chunk_*.npz")))):
        with np.load(parts / f"chunk_{i:04d}.npz") as z:
            done.append({k: z[k] for k in z.files})
    env = env_for(cfg)
    t = cfg.train
    bar = _progress(
        t.demo_episodes, "demos", initial=min(len(done) * t.demo_batch, t.demo_episodes)
    )

    def on_chunk(i, chunk):
        tmp = parts / f"chunk_{i:04d}.tmp.npz"
        np.savez(tmp, **chunk)
        os.replace(tmp, parts / f"chunk_{i:04d}.npz")
        bar.update(len(chunk["success"]))
        bar.set_postfix(success=f"{chunk['success'].mean():.2f}")
        _kill_point("demos", i)

    # the expert through the policy's mixture (beta 1, DART noise as an input): the
    # rollout DAgger and the evaluation run, compiled once (the learner never runs here)
    g, learner0 = stand_in_learner(cfg, len(env.bank))
    actor = (mixed_actor(env, g), rollout.mixture_carry(1.0, learner0, expert_lib.init(),
                                                        noise=t.demo_noise))  # fmt: skip
    data = demos.generate(env, t.demo_episodes, t.demo_batch, cfg.seed, cfg.env.episode_steps,
                          progress=False, done_chunks=done, on_chunk=on_chunk, actor=actor,
                          record_executed=False)  # fmt: skip
    bar.close()
    demos.save(out, data, env, {"split": "seen", "preset": cfg.name, "seed": cfg.seed})
    shutil.rmtree(parts)
    return {"episodes": len(data["success"]), "success": float(data["success"].mean()),
            "diverged": int(data["diverged"].sum())}  # fmt: skip


def phase_text(run: Run) -> dict:
    """Tokenizer (BPE on the task language), phi (contrastive, then frozen), encoder T."""
    from svm_jax.cotrl import reward
    from svm_jax.env import language
    from svm_jax.text import build_encoder, save_checkpoint, train_tokenizer

    cfg, out = run.cfg, run.root / "text"
    t0 = time.time()
    tok = train_tokenizer(language.corpus(), cfg.text.vocab_size, out / "tokenizer")
    t = cfg.train
    items = reward.task_texts(t.phi_specs, seed=cfg.seed, paraphrases=2)
    data = reward.phi_batch(tok, items, cfg.text.max_len)
    phi = reward.build_phi(cfg, nnx.Rngs(cfg.seed + 11))
    summary: dict[str, Any] = {}
    if not cfg.text.clip_dir and t.phi_steps > 0:
        phi, hist = reward.train_phi(phi, data, steps=t.phi_steps, lr=cfg.cotrl.phi_lr,
                                     groups_per_batch=min(t.phi_groups, len(items)),
                                     temperature=cfg.cotrl.phi_temperature, seed=cfg.seed)  # fmt: skip
        for i, h in enumerate(hist):
            if (i + 1) % t.log_every == 0:
                run.log("text", i + 1, h)
        _check_finite("text", len(hist), hist[-1], None)
        summary = {"phi_loss": hist[-1]["loss"], "phi_top1": hist[-1]["top1"]}
    save_checkpoint(phi, out / "phi")
    if cfg.text.encoder == "t5":
        save_checkpoint(build_encoder(cfg.text, "t5", rngs=nnx.Rngs(cfg.seed + 12)), out / "t5")
    if cfg.text.encoder == "minilm":  # read from its package; the run records which one
        from svm_jax.text import minilm

        (out / "encoder.json").write_text(json.dumps(minilm.describe(), indent=1) + "\n")
    return summary | {"seconds": round(time.time() - t0, 1)}


def summarizer_data(cfg: Config, data: dict[str, np.ndarray], meta: dict, tok: Any):
    """Summarizer pairs from the demonstrations: each full episode (its description when
    it succeeded, else its motion), 4 windows of the beam horizon T per episode at
    random starts (what a CoT-RL candidate is summarised from: its motion, or the
    description where the window ends a successful episode) and ``train.sum_prefixes``
    prefixes of each episode that stop before its end (their motion). With ``cotrl.sum_world``
    each pair carries its objects and first and last observation (``summarizer.World``),
    and ``train.sum_recolor`` recoloured copies; with ``cotrl.sum_outcome`` too, a pair that
    did not succeed says what it did to the objects (``summarizer.demo_texts``' ``moved``)."""
    from svm_jax.cotrl import summarizer as sm
    from svm_jax.env.spec import ObjectDesc, spec_from_json
    from svm_jax.text import encode

    rng = np.random.default_rng(cfg.seed)
    n, t_all = data["valid"].shape
    lengths = data["valid"].sum(1).astype(int)
    h = np.minimum(cfg.cotrl.beam_horizon, lengths)
    e = rng.integers(0, n, size=4 * n)
    ws = rng.integers(0, np.maximum(lengths[e] - h[e], 0) + 1)
    # prefixes: from the start to a step before the end (episodes end when they succeed)
    pe = np.repeat(np.flatnonzero(lengths > h + 1), cfg.train.sum_prefixes)
    cut = rng.integers(h[pe] + 1, lengths[pe]) if len(pe) else pe  # in [h + 1, length)
    rows = np.concatenate([np.arange(n), e, pe])
    start = np.concatenate([np.zeros(n, int), ws, np.zeros(len(pe), int)])
    stop = np.concatenate([lengths, ws + h[e], cut])  # exclusive
    j = np.arange(t_all)
    acts = data["actions"][rows[:, None], np.minimum(start[:, None] + j, t_all - 1)]
    valid = (j[None] < (stop - start)[:, None]).astype(np.float32)
    success = np.where(stop >= lengths[rows], data["success"][rows], 0.0)
    last = np.maximum(np.minimum(stop, lengths[rows] - 1), 0)  # the window's last observation
    specs = [spec_from_json(meta["specs"][i]) for i in rows]
    scenes = [tuple(ObjectDesc(**o) for o in meta["scenes"][i]) for i in rows]
    on_table = np.asarray(meta["on_table"])[rows]
    world = cfg.cotrl.sum_world
    feats = sm.episode_world(data, rows, start, last, scenes, on_table).feats if world else None
    outcome = world and cfg.cotrl.sum_outcome
    moved = sm.moves(sm.seen(data, rows, start), sm.seen(data, rows, last)) if outcome else None
    copies = [scenes] + [recolor(scenes, rng) for _ in range(cfg.train.sum_recolor if world else 0)]
    pointer = sm.points(cfg)
    runs, texts, ids, names = None, [], [], []
    for sc in copies:  # the copies share the actions: quantized once
        runs, tx = sm.demo_texts(acts, valid, success, specs, sc, cfg.cotrl.quant_deadband, runs,
                                 moved)  # fmt: skip
        texts += tx
        if world:
            ids.append(sm.object_ids(sc, on_table))
        if pointer:
            names.append(sm.object_names(sc, on_table, tok))
    allruns = tuple(np.tile(np.asarray(a), (len(copies), 1)) for a in runs)
    w = None
    if world:
        w = sm.World(np.concatenate(ids), np.tile(feats, (len(copies), 1, 1)),
                     np.concatenate(names) if pointer else None)  # fmt: skip
    ids_t, mask_t = encode(tok, texts, cfg.cotrl.summary_len)
    if pointer:  # each object's name becomes one pointer token
        ids_t = sm.pointer_targets(ids_t, w.names, cfg.text.vocab_size)
        mask_t = (ids_t != tok.pad_token_id).astype(mask_t.dtype)
    return sm.to_batch(allruns, ids_t, mask_t, cfg.cotrl.sum_max_runs, w)


def recolor(scenes: list[tuple], rng: np.random.Generator) -> list[tuple]:
    """The scenes with their colours permuted: one random bijection of the seen colours
    per scene, so objects that shared a colour still do (the texts' references keep
    their structure) and the geometry is untouched."""
    import dataclasses

    from svm_jax.env.spec import SEEN_COLORS

    out = []
    for sc in scenes:
        perm = dict(zip(SEEN_COLORS, rng.permutation(SEEN_COLORS), strict=True))
        out.append(tuple(dataclasses.replace(o, color=str(perm.get(o.color, o.color))) for o in sc))
    return out


def phase_summarizer(run: Run, text) -> dict:
    from svm_jax.checkpoint import PhaseCheckpoints
    from svm_jax.cotrl import summarizer as sm
    from svm_jax.data import demos

    cfg = run.cfg
    data = summarizer_data(cfg, *demos.load(run.root / "demos"), text.tok)
    model = sm.build(cfg, nnx.Rngs(cfg.seed + 21))
    t = cfg.train
    model, hist = sm.train_summarizer(model, data, steps=t.sum_steps, lr=cfg.cotrl.sum_lr,
                                      batch_size=t.sum_batch, seed=cfg.seed)  # fmt: skip
    for i, h in enumerate(hist):
        if (i + 1) % t.log_every == 0:
            run.log("summarizer", i + 1, h)
    _check_finite("summarizer", len(hist), hist[-1], None)
    PhaseCheckpoints(run.root / "ckpt" / "summarizer").save(
        len(hist), {"params": nnx.state(model)}, {}
    )
    return {"loss": hist[-1]["loss"], "pairs": int(data.symbols.shape[0])}


def _demo_tables(run: Run, text):
    """(arrays, instruction tables over the demonstration episodes ([N, L, d], [N, L]),
    meta) of the run's demonstrations."""
    from svm_jax.agent import instruction_table
    from svm_jax.data import demos

    data, meta = demos.load(run.root / "demos")
    table = instruction_table(text, meta["instructions"], run.cfg.text.max_len)
    return data, table, meta


def _loop(run: Run, phase: str, total: int, state: Any, step_fn, meta_fn=None) -> tuple[Any, dict]:
    """The shared host loop: resume, checkpoints every ckpt_every, logs, NaN stop.

    ``state`` is the phase's pytree (parameters, optimizer state, ...);
    ``step_fn(state, i) -> (state, metrics)`` runs step i (0-based) on device.
    The best checkpoint is the one with the lowest mean ``loss`` over the interval
    (``score`` in the metrics overrides it).
    """
    from svm_jax.checkpoint import PhaseCheckpoints

    t = run.cfg.train
    ck = PhaseCheckpoints(run.root / "ckpt" / phase)
    start = 0
    # commit every leaf to the mesh (``param_shardings``): a mix of committed (restored)
    # and uncommitted (fresh) leaves compiles the step a second time on its second call;
    # a restore takes the layout of this target, whatever mesh the checkpoint came from
    state = sharding.place_params(state, run.mesh)
    if ck.latest_step() is not None:
        state, saved = ck.restore(state)
        start = int(saved["step"])
        print(f"[{phase}] resumed at step {start}", flush=True)
    run.truncate(phase, start)
    bar = _progress(total, phase, initial=start)
    window: list[dict] = []
    last_ck = start or None
    for i in range(start, total):
        state, m = step_fn(state, i)
        m = {k: float(v) for k, v in sharding.to_host(m).items()}
        _check_finite(phase, i + 1, m, last_ck)
        window.append(m)
        bar.update(1)
        bar.set_postfix(loss=f"{m.get('loss', float('nan')):.4f}")
        if (i + 1) % t.log_every == 0 or i + 1 == total:
            run.log(phase, i + 1, {k: np.mean([w[k] for w in window[-t.log_every :]]) for k in m})
        if (i + 1) % t.ckpt_every == 0 or i + 1 == total:
            key = "score" if "score" in m else "loss"
            score = float(np.mean([w[key] for w in window[-t.ckpt_every :]]))
            ck.save(i + 1, state, {"step": i + 1, **(meta_fn(state) if meta_fn else {})}, score)
            last_ck = i + 1
            _kill_point(phase, i + 1)
    bar.close()
    last = window[-1] if window else {}
    return state, last


def phase_pretrain(run: Run, text) -> dict:
    """Eq. 6 on the demonstrations (teacher forcing, parallel decoder)."""
    from svm_jax import pretrain
    from svm_jax.data import demos
    from svm_jax.models import build, normalize

    cfg, t = run.cfg, run.cfg.train
    data, table, meta = _demo_tables(run, text)
    ground = pretrain.grounding_table(
        text, meta, t.bc_grounding, cfg.seed,
        cfg.env.paraphrase if cfg.env.paraphrase != "heldout" else "canonical", cfg.text.max_len,
    )  # fmt: skip
    table = pretrain.trim_text(table)  # DAgger's refit pads its tables to these lengths
    stats = normalize.statistics(data)  # a function of the demonstrations: same on resume
    normalize.save(run.root / "normalization.json", stats)
    g, params = nnx.split(build(cfg, nnx.Rngs(cfg.seed)))
    params = normalize.with_statistics(params, stats)
    tx = pretrain.make_optimizer(cfg)
    step = pretrain.make_bc_step(cfg, g, tx, run.mesh)

    def step_fn(state, i):
        host = demos.batch_at(data, i, t.bc_batch, t.bc_window, cfg.seed)
        batch = pretrain.to_batch(host, table.tokens, table.mask, ground, (cfg.seed, i))
        lr = pretrain.learning_rate(cfg, i, t.bc_steps)
        opt = pretrain.with_learning_rate(state["opt"], lr)
        p, o, m = step(state["params"], opt, sharding.global_batch(batch, run.mesh))
        return {"params": p, "opt": o}, m | {"lr": lr}

    state, last = _loop(run, "pretrain", t.bc_steps, {"params": params, "opt": tx.init(params)},
                        step_fn)  # fmt: skip
    lengths = {"text_len": int(table.mask.shape[-1])}
    if ground is not None:
        lengths["ground_len"] = int(ground.mask.shape[-1])
    return {"steps": t.bc_steps, **lengths, **{k: round(v, 5) for k, v in last.items()}}


def _saved_chunks(parts: Path):
    """(chunks saved under ``parts`` by an interrupted ``demos.generate``, the ``on_chunk``
    that saves the next ones): a killed rollout goes on at its next chunk."""
    parts.mkdir(parents=True, exist_ok=True)
    done = []
    for i in range(len(list(parts.glob("chunk_*.npz")))):
        with np.load(parts / f"chunk_{i:04d}.npz") as z:
            done.append({k: z[k] for k in z.files})

    def on_chunk(i, chunk):
        tmp = parts / f"chunk_{i:04d}.tmp.npz"
        np.savez(tmp, **chunk)
        os.replace(tmp, parts / f"chunk_{i:04d}.npz")

    return done, on_chunk


def _dagger_round(run: Run, env, act, carry0, r: int) -> None:
    """Round r's beta-mixed, expert-labelled episodes -> run/dagger/round_<r>/."""
    from svm_jax.data import demos

    cfg, t = run.cfg, run.cfg.train
    out = run.root / "dagger" / f"round_{r}"
    done, on_chunk = _saved_chunks(out / "parts")
    data = demos.generate(env, t.dagger_episodes, min(t.eval_batch, t.dagger_episodes),
                          cfg.seed + 7919 * r, cfg.env.episode_steps, progress=False,
                          done_chunks=done, on_chunk=on_chunk, actor=(act, carry0))  # fmt: skip
    meta = {"split": "seen", "preset": cfg.name, "seed": cfg.seed, "round": r,
            "beta": carry0.beta.item()}  # fmt: skip
    demos.save(out, data, env, meta)
    shutil.rmtree(out / "parts")


def _round_stats(data: dict[str, np.ndarray], beta: float) -> dict[str, float]:
    """A round's episodes: the beta-mixture's success, the policy's (the expert's) over the
    episodes it drove (one coin per episode), and their valid steps."""
    ran = data["followed"][:, 0] > 0
    m = {"beta": beta, "mixture_success": float(data["success"].mean()),
         "policy_episodes": float((~ran).sum()), "valid_steps": float(data["valid"].sum())}  # fmt: skip
    if (~ran).any():
        m["policy_success"] = float(data["success"][~ran].mean())
    if ran.any():
        m["expert_success"] = float(data["success"][ran].mean())
    return m


def _aggregate(run: Run, rounds: int):
    """The demonstrations and DAgger rounds 1..rounds as one data set: (arrays, their
    meta (instructions, scenes, on_table, families: per episode, concatenated), the rows
    to train on: the successful demonstrations (as pretraining) and every relabelled
    episode, failed ones included, the last round)."""
    from svm_jax.data import demos

    dirs = [run.root / "demos"] + [run.root / "dagger" / f"round_{r}" for r in range(1, rounds + 1)]
    parts, among, n = [], [], 0
    meta: dict[str, list] = {k: [] for k in ("instructions", "scenes", "on_table", "families")}
    for i, d in enumerate(dirs):
        data, m = demos.load(d)
        rows = np.flatnonzero(data["success"] > 0) if i == 0 else np.arange(len(data["success"]))
        parts.append(data)
        for k in meta:
            meta[k] += m.get(k, [])
        among.append(n + rows)
        n += len(data["success"])
    return demos.concat(parts), meta, np.concatenate(among), parts[-1]


def _dagger_start(run: Run, tx, params) -> tuple[dict, int]:
    """(params and optimizer state the phase goes on from, the refit steps already done):
    its own latest checkpoint, or pretraining's."""
    from svm_jax.checkpoint import PhaseCheckpoints

    state = sharding.place_params({"params": params, "opt": tx.init(params)}, run.mesh)
    for phase in ("dagger", "pretrain"):
        ck = PhaseCheckpoints(run.root / "ckpt" / phase)
        if ck.latest_step() is not None:
            state, _ = ck.restore(state)
            return state, ck.latest_step() if phase == "dagger" else 0
    raise TrainingError(f"{run.root}: no pretrain checkpoint: run the pretrain phase first")


def phase_dagger(run: Run, text) -> dict:
    """DAgger (Ross et al. 2011) from the pretrained policy, ``dagger_rounds`` rounds of:
    (1) ``dagger_episodes`` episodes on the "dagger" task bank in which the policy and the
    expert act on every state, the expert's action executed in an episode with
    probability beta ** round, else the policy's (``rollout.mixture``), every visited
    state labelled with the expert's action, saved to dagger/round_<i>/ (process 0);
    (2) ``dagger_steps`` pretraining steps on the demonstrations and rounds 1..i, the
    pretraining optimizer continued, each episode's grounding instructions scored as
    in pretraining, the text tables padded to pretraining's lengths (its program). Metrics: "dagger" rows for the refit (steps
    counted over rounds), a "dagger_round" row per round (the mixture's success, the
    policy's on the episodes it drove, the aggregate's size). A killed run resumes in
    the round it stopped in: a saved round is not rolled out again."""
    from svm_jax import pretrain
    from svm_jax.agent import instruction_table, mixed_actor, policy_actor
    from svm_jax.data import demos
    from svm_jax.env import expert as expert_lib
    from svm_jax.env import rollout, tabletop
    from svm_jax.models import build

    cfg, t = run.cfg, run.cfg.train
    g, params = stand_in(lambda: build(cfg, nnx.Rngs(cfg.seed)))  # restored
    tx = pretrain.make_optimizer(cfg)
    state, done = _dagger_start(run, tx, params)
    step = pretrain.make_bc_step(cfg, g, tx, run.mesh)
    pre = run.root / "phases" / "pretrain.json"
    lens = json.loads(pre.read_text()) if pre.exists() else {}
    style = cfg.env.paraphrase if cfg.env.paraphrase != "heldout" else "canonical"
    env = act = ex0 = table = None
    summary: dict[str, Any] = {}
    for r in range(1, t.dagger_rounds + 1):
        if done >= r * t.dagger_steps:
            continue  # a finished round (rollout and refit)
        beta = t.dagger_beta**r
        if run.main and not (run.root / "dagger" / f"round_{r}" / "episodes.npz").exists():
            if env is None:  # one env, actor and compiled rollout for every round
                env = tabletop.make("seen", cfg=cfg.env, seed=cfg.seed, role="dagger")
                table = instruction_table(text, env.bank.instructions, cfg.text.max_len)
                act, ex0 = mixed_actor(env, g), expert_lib.init()
            pol = pretrain.policy_params(state)  # the moving average, with train.bc_ema
            _, pol0 = policy_actor(g, jax.device_put(sharding.to_host(pol)), table)
            _dagger_round(run, env, act, rollout.mixture_carry(beta, pol0, ex0), r)
            _kill_point("dagger_rollout", r)
        sharding.barrier(f"dagger round {r}")
        data, meta, among, last_round = _aggregate(run, r)
        m = _round_stats(last_round, beta) | {
            "aggregate_episodes": float(len(among)),
            "aggregate_steps": float(data["valid"][among].sum()),
        }
        run.truncate("dagger_round", r - 1)
        run.log("dagger_round", r, m)
        if run.main:
            print(f"[dagger] round {r}: " + json.dumps({k: round(v, 4) for k, v in m.items()}),
                  flush=True)  # fmt: skip
        # the aggregate's tables, padded to pretraining's lengths: its compiled step again
        tab = pretrain.trim_text(
            instruction_table(text, meta["instructions"], cfg.text.max_len), lens.get("text_len")
        )
        ground = pretrain.grounding_table(
            text, meta, t.bc_grounding, cfg.seed, style, cfg.text.max_len, lens.get("ground_len")
        )

        def step_fn(state, i, data=data, among=among, tab=tab, ground=ground, r=r):
            host = demos.batch_at(data, t.bc_steps + i, t.bc_batch, t.bc_window, cfg.seed,
                                  among=among)  # fmt: skip
            batch = pretrain.to_batch(
                host, tab.tokens, tab.mask, ground, (cfg.seed, t.bc_steps + i)
            )
            lr = pretrain.learning_rate(cfg, i - (r - 1) * t.dagger_steps, t.dagger_steps)
            opt = pretrain.with_learning_rate(state["opt"], lr)
            p, o, mb = step(state["params"], opt, sharding.global_batch(batch, run.mesh))
            return {"params": p, "opt": o}, mb | {"lr": lr}

        state, last = _loop(run, "dagger", r * t.dagger_steps, state, step_fn)
        summary = m | {k: round(v, 5) for k, v in last.items()}
    return {"rounds": t.dagger_rounds, "steps": t.dagger_rounds * t.dagger_steps, **summary}


def _cotrl_program(run: Run) -> tuple[Any, tuple]:
    """(the jitted CoT-RL step, arguments of its shapes and placements): stand-ins for the
    policy and the summarizer, so it compiles (``Run.ahead``) while the demonstrations
    and pretraining run; only the text stack must exist."""
    from svm_jax.cotrl import train_step
    from svm_jax.runs import cotrl_context

    cfg = run.cfg
    ctx = cotrl_context(run.root, cfg, load_text(run.root, cfg), mesh=run.mesh, stand_ins=True)
    ts0 = train_step.init_train_state(ctx.params, ctx.tx)._asdict()
    state = sharding.place_params(ts0, run.mesh)  # as _loop places it
    key = sharding.place_replicated(jax.random.fold_in(jax.random.key(cfg.seed + 31), 0), run.mesh)
    return ctx.train_step, (train_step.TrainState(**state), ctx.frozen, key)


def phase_cotrl(run: Run, text) -> dict:
    """CoT-RL fine-tuning: the one compiled train_step, from the pretrained policy (its
    executable compiled ahead, ``_cotrl_program``, when the run started before it)."""
    from svm_jax.cotrl import train_step
    from svm_jax.runs import cotrl_context

    cfg = run.cfg
    ctx = cotrl_context(run.root, cfg, text, mesh=run.mesh)
    ts0 = train_step.init_train_state(ctx.params, ctx.tx)._asdict()
    base = jax.random.key(cfg.seed + 31)
    compiled, ahead = run.ahead.take("cotrl")

    def step_fn(state, i):
        nonlocal compiled
        key = sharding.place_replicated(jax.random.fold_in(base, i), run.mesh)
        args = (train_step.TrainState(**state), ctx.frozen, key)
        if compiled is not None:
            try:  # checked before it runs: nothing is donated when it refuses
                ts, m = compiled(*args)
            except (TypeError, ValueError) as e:
                print(f"[cotrl] the step compiled ahead does not fit its inputs, compiling "
                      f"it again: {str(e)[:200]}", flush=True)  # fmt: skip
                compiled = None
        if compiled is None:
            ts, m = ctx.train_step(*args)
        m = dict(m)
        m["score"] = -m["clip_score"]
        return ts._asdict(), m

    _, last = _loop(run, "cotrl", cfg.train.cotrl_steps, ts0, step_fn)
    return {"steps": cfg.train.cotrl_steps, **{k: round(v, 5) for k, v in last.items()}} | ahead


def phase_eval(run: Run, text) -> dict:
    """The seen split: trained policy vs the expert and a random policy; eval.md/.csv,
    curves.png and episodes.gif."""
    from svm_jax import evaluate

    rows = evaluate.quick_table(run.root, run.cfg, text, run.cfg.train.eval_episodes)
    evaluate.write_table(run.root / "eval", "Seen split (the run's final evaluation)", rows)
    evaluate.plot_curves(run.root)
    return {r["policy"]: r["success"] for r in rows}


# --------------------------------------------------------------------------- main


def _start_ahead(run: Run, phases: list[str]) -> None:
    """Compile CoT-RL's step in the background once the text stack exists (one process:
    a multi-host run compiles it in its phase, on every host together)."""
    if (
        "cotrl" in phases
        and run.cfg.train.cotrl_steps > 0
        and run.done("text")
        and not run.done("cotrl")
        and jax.process_count() == 1
    ):
        run.ahead.start("cotrl", lambda: _cotrl_program(run))


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    try:
        cfg, root = resolve(args)
        sharding.initialize_distributed(cfg.mesh)  # before anything touches a device
    except config_lib.ConfigError as e:
        raise SystemExit(f"config error: {e}") from None
    phases = [p.strip() for p in args.phases.split(",") if p.strip()]
    unknown = sorted(set(phases) - set(PHASES))
    if unknown:
        raise SystemExit(f"unknown phase(s) {unknown}; known: {list(PHASES)}")
    cache = compile_stats.setup(args.compile_cache)
    run = Run(root, cfg)
    print(f"run {root} (preset {cfg.name}, decoder {cfg.model.decoder}, backend "
          f"{jax.default_backend()}, process {jax.process_index()}/{jax.process_count()}, "
          f"mesh {cfg.mesh.data}x{cfg.mesh.fsdp}, compile cache {cache or 'off'})",
          flush=True)  # fmt: skip
    text = None
    t0 = time.time()
    try:
        for phase in PHASES:
            if phase not in phases:
                continue
            if phase == "cotrl" and cfg.train.cotrl_steps == 0:
                continue
            if phase == "dagger" and cfg.train.dagger_rounds == 0:
                continue
            if phase not in ("demos", "text") and text is None:
                text = load_text(root, cfg)
            if run.done(phase):
                print(
                    f"[{phase}] skipped: {root / 'phases' / (phase + '.json')} exists", flush=True
                )
                continue
            p0 = time.time()
            _start_ahead(run, phases)
            if phase in HOST_PHASES and not run.main:
                sharding.barrier(f"phase {phase}")  # process 0 writes its outputs
                continue
            with compile_stats.Clock() as clock:
                if phase == "demos":
                    summary = phase_demos(run, args.demos)
                elif phase == "text":
                    summary = phase_text(run)
                else:
                    summary = globals()[f"phase_{phase}"](run, text)
            compiled = {f"compile:{k}": v for k, v in clock.result().items()}
            run.finish(phase, summary | {"seconds": round(time.time() - p0, 1)} | compiled)
            if phase in HOST_PHASES:
                sharding.barrier(f"phase {phase}")
    except TrainingError as e:
        run.close()
        raise SystemExit(f"training stopped: {e}") from None
    run.close()
    print(f"run {root} finished in {time.time() - t0:.0f}s", flush=True)


if __name__ == "__main__":
    main()
