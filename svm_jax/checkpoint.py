"""Orbax checkpoints of a run phase: ``latest`` (for --resume) and ``best``.

A phase directory holds ``latest/<step>/`` and ``best/<step>/`` (orbax
CheckpointManager layouts, one step kept each). Every checkpoint carries the
pytree (parameters, optimizer state, step, key) and a JSON dict (metrics, the
phase's host-side counters). Saves are synchronous and atomic (orbax writes a
temporary directory and renames it), so a killed run keeps its last checkpoint.

Sharded state: jax arrays are saved as they lie (each process writes the shards
it holds; every process must call ``save``), and ``restore`` lays each array out
as its target does, so a state saved on N devices restores onto a mesh of any
size (``svm_jax.sharding.place_params`` builds such a target). Multi-host runs
need the run directory on a filesystem all hosts share.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(RuntimeError):
    """A checkpoint that is missing or does not fit the tree it restores into."""


def _manager(path: Path) -> ocp.CheckpointManager:
    opts = ocp.CheckpointManagerOptions(max_to_keep=1, enable_async_checkpointing=False)
    return ocp.CheckpointManager(path.absolute(), options=opts)


_LEAF = "value"
"""An item that is a single array (a step counter) is stored as {_LEAF: array}: orbax's
StandardSave takes pytrees only ("does not support single arrays or scalars")."""


def _wrap(item: Any) -> Any:
    return {_LEAF: item} if jax.tree_util.treedef_is_leaf(jax.tree.structure(item)) else item


def _unwrap(restored: Any, target: Any) -> Any:
    return (
        restored[_LEAF] if jax.tree_util.treedef_is_leaf(jax.tree.structure(target)) else restored
    )


class PhaseCheckpoints:
    """``save(step, tree, meta, score=None)``; ``restore(target, which) -> (tree, meta)``."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.latest = _manager(self.root / "latest")
        self.best = _manager(self.root / "best")
        self._best_score = self._read_best_score()

    def _read_best_score(self) -> float | None:
        step = self.best.latest_step()
        if step is None:
            return None
        meta = self.best.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
        return meta.get("score")

    def save(self, step: int, tree: dict[str, Any], meta: dict, score: float | None = None) -> bool:
        """Save as latest; also as best when ``score`` (lower is better) improves. Returns that.

        ``tree``: a dict of pytrees (e.g. params, opt); each is its own orbax item, so
        a reader may restore some of them (the policy's params without its optimizer).
        """
        # jax arrays stay sharded (orbax writes each process's shards); the rest is host data
        tree = jax.tree.map(lambda x: x if isinstance(x, jax.Array) else np.asarray(x), tree)
        tree = {k: _wrap(v) for k, v in tree.items()}
        args = lambda m: ocp.args.Composite(
            meta=ocp.args.JsonSave(m), **{k: ocp.args.StandardSave(v) for k, v in tree.items()}
        )
        self.latest.save(step, args=args(meta), force=True)
        improved = score is not None and (self._best_score is None or score < self._best_score)
        if improved:
            self.best.save(step, args=args(meta | {"score": score}), force=True)
            self._best_score = score
        return improved

    def latest_step(self) -> int | None:
        return self.latest.latest_step()

    def restore(self, target: dict[str, Any], which: str = "latest") -> tuple[dict, dict]:
        """The saved items named by ``target``'s keys (each shaped like its value) and the
        JSON dict. Items saved but not asked for are not read.

        A jax-array leaf of ``target`` (or a ``jax.ShapeDtypeStruct`` with a sharding)
        gives its layout to the restored array, whatever mesh the checkpoint was saved on.
        """
        mgr = {"latest": self.latest, "best": self.best}[which]
        step = mgr.latest_step()
        if step is None:
            raise CheckpointError(f"no {which} checkpoint under {self.root}")
        items = {
            k: ocp.args.StandardRestore(jax.tree.map(ocp.utils.to_shape_dtype_struct, _wrap(v)))
            for k, v in target.items()
        }
        try:
            out = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore(), **items))
        except (ValueError, KeyError, TypeError, FileNotFoundError) as e:
            raise CheckpointError(
                f"checkpoint {self.root / which / str(step)} does not match the config's model: {e}"
            ) from e
        return {k: _unwrap(out[k], target[k]) for k in target}, out.meta
