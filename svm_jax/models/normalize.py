"""Per-feature normalisation of the policy's inputs and actions, from its demonstrations.

The statistics live inside the policy (``Policy.norm``) as parameters that no
gradient reaches (``stop_gradient``) and that weight decay skips
(``decay_mask``), so every path that runs the policy (pretraining, DAgger, CoT-RL,
evaluation, ``--instructions``) normalises identically, and a checkpoint carries
them. A fresh policy holds the identity (mean 0, std 1); ``statistics`` computes
them from a demonstration set over its valid steps, ``with_statistics`` writes
them into a params state. The train command also stores them as
``RUN_DIR/normalization.json``.

    rgb      [3]   per channel, of the [0, 1] image
    depth    [1]   over pixels (metres; misses included)
    poses    [4]   per component, over the pairs of present objects (i != j)
    proprio  [P]   per component
    action   [7]   per component: the previous-action input is normalised, the
                   heads' mean (and chunk) are de-normalised, log-std shifted by log std

Boxes are not normalised: they are image coordinates, already mapped to [-1, 1]; nor
are the hand-relative poses, which ``geometry.hand_features`` encodes at fixed scales.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

FIELDS = ("rgb", "depth", "poses", "proprio", "action")
STD_FLOOR = 1e-3
"""Smallest std kept: a constant feature (a gripper that never opened) is centred, not blown up."""


class Stats(nnx.Module):
    """mean and std [n] of one field (Params, frozen by ``stop_gradient`` in use)."""

    def __init__(self, n: int):
        self.mean = nnx.Param(jnp.zeros((n,), jnp.float32))
        self.std = nnx.Param(jnp.ones((n,), jnp.float32))

    def pair(self) -> tuple[jax.Array, jax.Array]:
        return jax.lax.stop_gradient(self.mean[...]), jax.lax.stop_gradient(self.std[...])

    def __call__(self, x: jax.Array) -> jax.Array:
        """(x - mean) / std over the last axis."""
        m, s = self.pair()
        return (x - m) / s


class Normalizer(nnx.Module):
    """The statistics of every normalised field (``FIELDS``)."""

    def __init__(self, proprio_dim: int, action_dim: int):
        self.rgb, self.depth, self.poses = Stats(3), Stats(1), Stats(4)
        self.proprio, self.action = Stats(proprio_dim), Stats(action_dim)

    def obs(self, obs: Any) -> Any:
        """The observation with rgb, depth, poses and proprio normalised (``_replace``)."""
        return obs._replace(
            rgb=self.rgb(obs.rgb),
            depth=self.depth(obs.depth),
            poses=self.poses(obs.poses),
            proprio=self.proprio(obs.proprio),
        )

    def actions_out(self, mean: jax.Array, log_std: jax.Array, chunk: jax.Array | None):
        """Heads' outputs (normalised units) -> action units."""
        m, s = self.action.pair()
        chunk = None if chunk is None else m + s * chunk
        return m + s * mean, log_std + jnp.log(s), chunk


def _moments(x: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean and std over all leading axes of x [..., n] (w [...], 0/1), float64."""
    x = x.reshape(-1, x.shape[-1]).astype(np.float64)
    w = np.broadcast_to(w, x.shape[:1] if w.ndim == 1 else w.shape).reshape(-1).astype(np.float64)
    n = w.sum()
    if n <= 0:
        raise ValueError("normalisation statistics: no valid samples")
    mean = (w[:, None] * x).sum(0) / n
    var = (w[:, None] * (x - mean) ** 2).sum(0) / n
    return mean, np.maximum(np.sqrt(var), STD_FLOOR)


def statistics(data: dict[str, np.ndarray], max_episodes: int = 256) -> dict[str, dict]:
    """Per-feature mean / std of a demonstration set (``svm_jax.data.demos`` arrays:
    rgb uint8 [N, T, H, W, 3], depth [N, T, H, W, 1], box_mask [N, T, K], poses
    [N, T, K, K, 4], proprio [N, T, P], actions [N, T, 7], valid [N, T], success [N])
    over the valid steps of its successful episodes (the ones trained on; all of them
    without ``success``); the images over the first ``max_episodes`` of those.

    Returns {field: {"mean": list, "std": list}} (JSON-ready)."""
    valid = np.asarray(data["valid"]) > 0
    if "success" in data:
        valid &= (np.asarray(data["success"]) > 0)[:, None]
    e = np.flatnonzero(valid.any(1))[:max_episodes]
    v = valid[e]
    rgb = np.asarray(data["rgb"][e], np.float32) / 255.0
    px = np.broadcast_to(v[:, :, None, None], rgb.shape[:-1])
    present = np.asarray(data["box_mask"]) > 0
    k = present.shape[-1]
    pair = present[..., :, None] & present[..., None, :] & ~np.eye(k, dtype=bool)
    pair &= valid[:, :, None, None]
    out = {
        "rgb": _moments(rgb, px),
        "depth": _moments(np.asarray(data["depth"][e], np.float32), px),
        "poses": _moments(np.asarray(data["poses"]), pair),
        "proprio": _moments(np.asarray(data["proprio"]), valid),
        "action": _moments(np.asarray(data["actions"]), valid),
    }
    return {f: {"mean": m.tolist(), "std": s.tolist()} for f, (m, s) in out.items()}


def as_arrays(stats: dict[str, dict]) -> dict[str, dict]:
    """``statistics``' lists as float32 arrays (a pytree to pass into a jitted function)."""
    return {f: {k: jnp.asarray(v, jnp.float32) for k, v in d.items()} for f, d in stats.items()}


def _key(k) -> Any:
    return getattr(k, "key", getattr(k, "name", None))


def with_statistics(params: nnx.State, stats: dict[str, dict]) -> nnx.State:
    """``params`` (a Policy's ``nnx.split`` state) with ``stats`` in its ``norm`` entries
    (a new state; the given one is unchanged).

    Raises ValueError naming a field whose length does not match the policy's."""

    def put(path, x):
        keys = [_key(k) for k in path]
        if keys[0] != "norm":
            return x
        f, k = keys[1], keys[2]
        got = jnp.asarray(stats[f][k], jnp.float32)
        if got.shape != x.shape:
            raise ValueError(f"normalisation {f}.{k}: shape {got.shape}, the policy's {x.shape}")
        return got

    return jax.tree_util.tree_map_with_path(put, params)


def decay_mask(params: Any) -> Any:
    """True for every leaf weight decay applies to: all but the normalisation statistics."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _: not any(_key(k) == "norm" for k in path), params
    )


def save(path: str | Path, stats: dict[str, dict]) -> None:
    Path(path).write_text(json.dumps(stats, indent=1) + "\n")


def load(path: str | Path) -> dict[str, dict]:
    """Statistics saved by ``save``; raises FileNotFoundError / ValueError naming the file."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no normalisation statistics (run the pretrain phase)")
    stats = json.loads(p.read_text())
    if missing := [f for f in FIELDS if f not in stats]:
        raise ValueError(f"{p}: statistics of {missing} are missing")
    return stats
