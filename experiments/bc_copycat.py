"""Does the tiny BC policy rely on the previous (teacher) action? MSE with prev = teacher vs zeros."""
import json, sys
from pathlib import Path
from svm_jax.xla_flags import set_mjx_cpu_flags
set_mjx_cpu_flags()
import jax, jax.numpy as jnp, numpy as np
from svm_jax import config as config_lib, pretrain
from svm_jax.agent import instruction_table
from svm_jax.data import demos
from svm_jax.models.fusion import Gates
from svm_jax.runs import load_policy, load_text

run = Path("/work/main/runs/tiny")
cfg = config_lib.from_dict(json.loads((run / "config.json").read_text()))
text = load_text(run, cfg)
g, params = load_policy(run, cfg, phases=("pretrain",))
data, meta = demos.load(run / "demos")
table = instruction_table(text, meta["instructions"], cfg.text.max_len)
from flax import nnx

@jax.jit
def mse(params, batch, prev_scale, copy_baseline):
    policy = nnx.merge(g, params)
    a = batch.actions
    prev = jnp.concatenate([jnp.zeros_like(a[:, :1]), a[:, :-1]], axis=1)
    x = policy.encode_sequence(batch.obs, batch.text_tokens, batch.text_mask, Gates.make(), prev * prev_scale)
    out = policy.forward_sequence(x)
    v = batch.valid[..., None]
    n = jnp.maximum(v.sum(), 1.0) * 7
    return (jnp.sum(v * (out.mean - a) ** 2) / n, jnp.sum(v * (prev - a) ** 2) / n, jnp.sum(v * a ** 2) / n)

for step in (10000, 10001, 10002):
    host = demos.batch_at(data, step, 8, 32, cfg.seed)
    b = pretrain.to_batch(host, table.tokens, table.mask)
    m1 = mse(params, b, 1.0, 0)
    m0 = mse(params, b, 0.0, 0)
    print(f"policy mse (teacher prev) {float(m1[0]):.4f} | policy mse (prev=0) {float(m0[0]):.4f} | copy-prev baseline {float(m1[1]):.4f} | predict-0 baseline {float(m1[2]):.4f}", flush=True)
