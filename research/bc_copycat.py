"""Does a run's behaviour-cloned policy copy the previous action? (the copycat check)

    python research/bc_copycat.py --run RUN_DIR [--batches 3] [--batch 8] [--window 32]

On training batches of the run's demonstrations (``demos.batch_at``, steps 10000+),
prints the pretrained policy's MSE with the teacher's previous action as input and
with it zeroed, beside two baselines: copying the previous action and predicting
zeros. A policy whose MSE matches the copy baseline and jumps when the previous
action is zeroed has learned to copy (with ``model.prev_action`` off both MSEs agree).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from svm_jax.xla_flags import set_mjx_cpu_flags

set_mjx_cpu_flags()  # before jax is imported

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from flax import nnx  # noqa: E402

from svm_jax import pretrain  # noqa: E402
from svm_jax.agent import instruction_table  # noqa: E402
from svm_jax.data import demos  # noqa: E402
from svm_jax.models.fusion import Gates  # noqa: E402
from svm_jax.runs import load_config, load_policy, load_text  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--batches", type=int, default=3)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--window", type=int, default=32)
    args = ap.parse_args()
    run = Path(args.run)
    cfg = load_config(run)
    text = load_text(run, cfg)
    g, params = load_policy(run, cfg, phases=("pretrain",))
    data, meta = demos.load(run / "demos")
    table = instruction_table(text, meta["instructions"], cfg.text.max_len)

    @jax.jit
    def errors(params, batch, prev_scale):
        policy = nnx.merge(g, params)
        a = batch.actions
        prev = jnp.concatenate([jnp.zeros_like(a[:, :1]), a[:, :-1]], axis=1)
        x = policy.encode_sequence(
            batch.obs, batch.text_tokens, batch.text_mask, Gates.make(), prev * prev_scale
        )
        out = policy.forward_sequence(x)
        v = batch.valid[..., None]
        n = jnp.maximum(v.sum(), 1.0) * a.shape[-1]
        mse = lambda pred: jnp.sum(v * (pred - a) ** 2) / n
        return mse(out.mean), mse(prev), mse(jnp.zeros_like(a))

    for i in range(args.batches):
        host = demos.batch_at(data, 10_000 + i, args.batch, args.window, cfg.seed)
        b = pretrain.to_batch(host, table.tokens, table.mask)
        teacher, copy, zero = (float(v) for v in errors(params, b, 1.0))
        zeroed = float(errors(params, b, 0.0)[0])
        print(json.dumps({"batch": i, "policy_mse": round(teacher, 4),
                          "policy_mse_prev_zeroed": round(zeroed, 4),
                          "copy_prev_mse": round(copy, 4), "predict_zero_mse": round(zero, 4)}))  # fmt: skip


if __name__ == "__main__":
    main()
