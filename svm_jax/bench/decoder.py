"""python -m svm_jax.bench decoder: Mamba recurrent step vs transformer KV-cache step.

    python -m svm_jax.bench decoder [--preset tiny|paper] [--horizons 10,100,1000]
                                    [--batch 1,64] [--warmup 3] [--max-gb 6] [--scan-chunk C]

For each decoder, batch and horizon h it prints one JSON line per mode:

* ``step``: closed-loop control, h calls of the jitted ``step`` (carry donated);
  ``ms_per_step`` is the median over the steps after ``warmup``. The transformer's
  KV cache has length h (``max_horizon`` = h), the Mamba state does not depend on h.
* ``sequence``: one forward over [batch, h, d]: the parallel associative scan for
  Mamba, full causal attention for the transformer; median of ``--reps`` calls.

Memory: on GPU, ``memory_stats()['peak_bytes_in_use']`` (process-wide peak so far,
so rows are cumulative; run one configuration per process for isolated peaks);
always, the compiled executable's memory analysis: arguments + outputs + temps
- aliased (``compiled_peak_bytes``), which is what the program itself needs.
A sequence forward whose compiled estimate exceeds ``--max-gb`` is compiled but
not run (``skipped``). Only the decoder runs (no encoder, no heads).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from svm_jax.config import get_preset, replace
from svm_jax.models.policy import make_decoder
from svm_jax.models.testing import fast_rngs


def compiled_memory(compiled: Any) -> dict[str, int | str]:
    """Bytes from a compiled executable's memory analysis; where the backend cannot give
    it, {"memory_error": what failed} instead (tables print "n/a" with the reason, never
    a zero)."""
    try:
        m = compiled.memory_analysis()
    except (NotImplementedError, jax.errors.JaxRuntimeError) as e:
        return {"memory_error": f"memory_analysis failed: {type(e).__name__}: {e}"}
    if m is None:
        return {"memory_error": "memory_analysis returned None on this backend"}
    fields = (
        "argument_size_in_bytes",
        "output_size_in_bytes",
        "temp_size_in_bytes",
        "alias_size_in_bytes",
    )
    out = {f: int(getattr(m, f, 0)) for f in fields}
    out["compiled_peak_bytes"] = (
        out["argument_size_in_bytes"]
        + out["output_size_in_bytes"]
        + out["temp_size_in_bytes"]
        - out["alias_size_in_bytes"]
    )
    return out


def device_peak() -> dict[str, int]:
    """Process-wide device peak (GPU/TPU); empty where the backend has no memory_stats."""
    stats = jax.devices()[0].memory_stats() or {}
    return {"device_peak_bytes": int(stats["peak_bytes_in_use"])} if stats else {}


def bench_step(graphdef, state, batch: int, horizon: int, d: int, warmup: int) -> dict:
    """Closed-loop: `horizon` jitted step calls; median ms after warm-up."""

    def step(state, carry, x):
        return nnx.merge(graphdef, state).step(carry, x)

    carry = nnx.merge(graphdef, state).init_carry(batch)
    x = jnp.ones((batch, d), jnp.float32)
    compiled = jax.jit(step, donate_argnums=(1,)).lower(state, carry, x).compile()
    times = []
    for _ in range(horizon):
        t0 = time.perf_counter()
        carry, y = compiled(state, carry, x)
        jax.block_until_ready(y)
        times.append(time.perf_counter() - t0)
    kept = times[warmup:] if len(times) > warmup else times
    return {"ms_per_step": 1e3 * statistics.median(kept), "steps_timed": len(kept)} | (
        compiled_memory(compiled)
    )


def bench_sequence(graphdef, state, batch: int, horizon: int, d: int, reps: int, max_gb: float):
    """One parallel forward over [batch, horizon, d]; median ms over reps."""

    def forward(state, x):
        return nnx.merge(graphdef, state)(x)

    x = jnp.ones((batch, horizon, d), jnp.float32)
    compiled = jax.jit(forward).lower(state, x).compile()
    mem = compiled_memory(compiled)
    if mem.get("compiled_peak_bytes", 0) > max_gb * 2**30:
        return {"skipped": f"compiled estimate above --max-gb {max_gb}"} | mem
    jax.block_until_ready(compiled(state, x))
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(state, x))
        times.append(time.perf_counter() - t0)
    return {"ms_per_sequence": 1e3 * statistics.median(times)} | mem


def rows(preset: str = "tiny", horizons=(10, 100, 1000), batches=(1, 64),
         decoders=("mamba", "transformer"), warmup: int = 3, reps: int = 3,
         max_gb: float = 6.0, sequence: bool = True, scan_chunk: int | None = None,
         emit=None) -> list[dict]:  # fmt: skip
    """One dict per (decoder, horizon, batch, mode): the recurrent step's ms per control
    step and, unless ``sequence`` is off, the parallel forward's ms per sequence, each with
    compiled and device peak memory. ``emit(row)`` is called as each row is measured."""
    base = get_preset(preset)
    d = base.model.d_model
    dev = jax.devices()[0]
    out = []
    for decoder in decoders:
        for horizon in horizons:
            model_cfg = replace(base.model, decoder=decoder, max_horizon=horizon)
            if scan_chunk is not None:
                model_cfg = replace(model_cfg, scan_chunk=scan_chunk)
            cfg = replace(base, model=model_cfg)
            graphdef, state = nnx.split(make_decoder(cfg, fast_rngs(0)))
            for batch in batches:
                row = {"bench": "decoder", "preset": preset, "decoder": decoder,
                       "horizon": horizon, "batch": batch, "d_model": d,
                       "layers": model_cfg.decoder_layers, "scan_chunk": model_cfg.scan_chunk,
                       "device": dev.device_kind, "platform": dev.platform}  # fmt: skip
                res = bench_step(graphdef, state, batch, horizon, d, warmup)
                new = [row | {"mode": "step"} | res | device_peak()]
                if sequence:
                    res = bench_sequence(graphdef, state, batch, horizon, d, reps, max_gb)
                    new.append(row | {"mode": "sequence"} | res | device_peak())
                for r in new:
                    out.append(r)
                    if emit is not None:
                        emit(r)
    return out


def main(argv: list[str]) -> None:
    p = argparse.ArgumentParser(prog="python -m svm_jax.bench decoder")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--horizons", default="10,100,1000")
    p.add_argument("--batch", default="1,64")
    p.add_argument("--decoders", default="mamba,transformer")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--max-gb", type=float, default=6.0)
    p.add_argument("--no-sequence", action="store_true", help="skip the sequence forward")
    p.add_argument("--scan-chunk", type=int, default=None, help="override ModelConfig.scan_chunk")
    args = p.parse_args(argv)
    ints = lambda text: tuple(int(x) for x in text.split(","))
    rows(args.preset, ints(args.horizons), ints(args.batch), tuple(args.decoders.split(",")),
         args.warmup, args.reps, args.max_gb, not args.no_sequence, args.scan_chunk,
         emit=lambda r: print(json.dumps(r), flush=True))  # fmt: skip


def peak_mib(res: dict) -> str:
    """A result's compiled peak in MiB ("%.2f"), or "n/a (reason)" where there is none."""
    if "compiled_peak_bytes" not in res:
        return f"n/a ({res.get('memory_error', 'no memory analysis')})"
    return f"{res['compiled_peak_bytes'] / 2**20:.2f}"
