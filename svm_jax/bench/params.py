"""python -m svm_jax.bench params [--preset tiny,paper]: parameter counts by component.

One JSON line per (preset, decoder_type), one flat key per component and "total".
The policy is built with ``nnx.eval_shape``, so even the paper preset allocates nothing.
"""

from __future__ import annotations

import argparse
import json
import math

import jax
from flax import nnx

from svm_jax.config import Config, get_preset, replace
from svm_jax.models import COMPONENTS, build


def count(module: nnx.Module) -> int:
    """Number of scalar parameters (nnx.Param leaves) of a (possibly abstract) module."""
    return sum(math.prod(x.shape) for x in jax.tree.leaves(nnx.state(module, nnx.Param)))


def param_counts(cfg: Config) -> dict[str, int]:
    """{component: count, ..., 'total': count} for the policy of cfg."""
    policy = nnx.eval_shape(lambda: build(cfg, nnx.Rngs(0)))
    counts = {name: count(getattr(policy, name)) for name in COMPONENTS}
    counts["total"] = count(policy)
    assert counts["total"] == sum(counts[n] for n in COMPONENTS), "a component is unlisted"
    return counts


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(prog="python -m svm_jax.bench params")
    parser.add_argument("--preset", default="tiny,paper")
    args = parser.parse_args(argv)
    for name in args.preset.split(","):
        base = get_preset(name)
        for decoder in ("mamba", "transformer"):
            cfg = replace(base, model=replace(base.model, decoder=decoder))
            row = {"bench": "params", "preset": name, "decoder_type": decoder}
            print(json.dumps(row | param_counts(cfg)), flush=True)
