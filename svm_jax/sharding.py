"""Scale-out: one compiled step over a device mesh, on one host or many (``jax.sharding``).

The mesh has two axes, ("data", "fsdp"), of sizes ``mesh.data`` x ``mesh.fsdp``:

* batches (CoT-RL worlds [B, ...], behaviour-cloning windows [B, T, ...]) are
  split along "data" on their leading axis (``batch_sharding``);
* parameters and optimizer state are replicated (fsdp = 1) or each leaf is split
  along "fsdp" on its largest axis that fsdp divides (``param_shardings``).

The step itself is the single-device step: inside it ``constrain_batch`` /
``constrain_params`` pin those layouts, and XLA's SPMD partitioner inserts the
collectives (the gradient mean over a "data"-split batch is an all-reduce it
emits; there is no Python loop over devices). Placement never changes results
beyond float reassociation: the same global batch and keys give the same
parameters on 1 or N devices (``tests/test_sharding.py``).

Several hosts: every process runs the same program on the global arrays. The
CoT-RL step splits its key into B reset keys *globally* and shards them along
"data", so each host's devices reset and simulate only their own slice of the
worlds, and the worlds are the same ones a single host would simulate (a
per-host ``fold_in(key, process_index)`` would give different worlds per host
count). Host-side batches are built by each process for its own rows
(``global_batch``).
"""

from __future__ import annotations

import math
import os
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from svm_jax.config import ConfigError, MeshConfig

AXES = ("data", "fsdp")


def initialize_distributed(mc: MeshConfig) -> bool:
    """Call ``jax.distributed.initialize`` when the config (or env) asks for several processes.

    Fields left at their defaults fall back on SVM_JAX_COORDINATOR,
    SVM_JAX_NUM_PROCESSES and SVM_JAX_PROCESS_ID; ``num_processes`` 0 (or -1 ids)
    leaves detection to jax (SLURM, Open MPI, TPU, Kubernetes). Must run before
    anything touches a device. Returns whether it initialised.
    """
    coord = mc.coordinator or os.environ.get("SVM_JAX_COORDINATOR", "")
    n = mc.num_processes
    if n == 1 and "SVM_JAX_NUM_PROCESSES" in os.environ:
        n = int(os.environ["SVM_JAX_NUM_PROCESSES"])
    pid = mc.process_id
    if pid < 0 and "SVM_JAX_PROCESS_ID" in os.environ:
        pid = int(os.environ["SVM_JAX_PROCESS_ID"])
    if n == 1 and not coord:
        return False
    if n == 1:
        raise ConfigError(f"mesh.coordinator: {coord!r} is set but mesh.num_processes is 1")
    jax.distributed.initialize(
        coordinator_address=coord or None,
        num_processes=n if n > 0 else None,
        process_id=pid if pid >= 0 else None,
    )
    return True


def is_main_process() -> bool:
    """True on process 0 (the one that writes logs, config and summaries)."""
    return jax.process_index() == 0


def make_mesh(mc: MeshConfig, devices: list | None = None) -> Mesh:
    """The ("data", "fsdp") mesh over ``devices`` (default: all devices of all processes).

    ``data * fsdp`` must equal their number; the single-process 1 x 1 default takes
    the first device (so a default config runs unchanged on a multi-GPU host).
    Raises ConfigError naming the field otherwise.
    """
    devices = list(jax.devices() if devices is None else devices)
    n = mc.data * mc.fsdp
    if n == 1 and jax.process_count() == 1:
        devices = devices[:1]
    if n != len(devices):
        raise ConfigError(
            f"mesh.data: mesh.data x mesh.fsdp = {mc.data} x {mc.fsdp} = {n} "
            f"but there are {len(devices)} devices ({devices[0].platform})"
        )
    return Mesh(np.asarray(devices).reshape(mc.data, mc.fsdp), AXES)


def replicated(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole array."""
    return NamedSharding(mesh, P())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split along "data"; other axes whole (and replicated over "fsdp")."""
    return NamedSharding(mesh, P("data"))


def _leaf_spec(shape: tuple[int, ...], fsdp: int) -> P:
    """P with "fsdp" on the largest axis fsdp divides (ties: the first); P() if none."""
    if fsdp == 1:
        return P()
    axes = [i for i, d in enumerate(shape) if d % fsdp == 0]
    if not axes:
        return P()
    best = max(axes, key=lambda i: (shape[i], -i))
    return P(*([None] * best + ["fsdp"]))


def param_shardings(tree: Any, mesh: Mesh) -> Any:
    """A NamedSharding per leaf of a parameter / optimizer-state tree (shapes are enough)."""
    fsdp = mesh.shape["fsdp"]
    return jax.tree.map(lambda x: NamedSharding(mesh, _leaf_spec(np.shape(x), fsdp)), tree)


def constrain_params(tree: Any, mesh: Mesh | None) -> Any:
    """Inside jit: pin a parameter / optimizer-state tree to ``param_shardings`` (no-op w/o mesh)."""
    if mesh is None:
        return tree
    return jax.lax.with_sharding_constraint(tree, param_shardings(tree, mesh))


def constrain_batch(tree: Any, mesh: Mesh | None) -> Any:
    """Inside jit: pin every leaf's leading (batch) axis along "data" (no-op without a mesh)."""
    if mesh is None:
        return tree
    return jax.lax.with_sharding_constraint(tree, batch_sharding(mesh))


def place_params(tree: Any, mesh: Mesh) -> Any:
    """Host side: put a parameter / optimizer-state tree on the mesh (``param_shardings``)."""
    return jax.device_put(tree, param_shardings(tree, mesh))


def place_replicated(tree: Any, mesh: Mesh) -> Any:
    """Host side: put a tree (frozen tables, keys) on every device of the mesh."""
    return jax.device_put(tree, replicated(mesh))


def process_rows(global_batch: int, mesh: Mesh) -> slice:
    """The rows [start, stop) of a global batch that this process's devices hold.

    Needs the mesh's "data" rows to be ordered by process (``make_mesh`` keeps
    ``jax.devices()`` order, which is).
    """
    per = global_batch // mesh.shape["data"]
    rows = sorted(
        {i for i, d in np.ndenumerate(mesh.devices) if d.process_index == jax.process_index()}
    )
    data_idx = sorted({i for i, _ in rows})
    return slice(data_idx[0] * per, (data_idx[-1] + 1) * per)


def global_batch(batch: Any, mesh: Mesh) -> Any:
    """A host batch (every process builds the same global one) -> arrays split along "data".

    On one process this is a ``device_put``; on several, each process hands over
    only its rows (``process_rows``) and the global array is assembled from them.
    """
    s = batch_sharding(mesh)
    if jax.process_count() == 1:
        return jax.device_put(batch, s)

    def one(a):
        a = np.asarray(a)
        return jax.make_array_from_process_local_data(s, a[process_rows(a.shape[0], mesh)])

    return jax.tree.map(one, batch)


def per_device(n: float, mesh: Mesh) -> float:
    """A throughput divided by the mesh's device count."""
    return n / math.prod(mesh.shape.values())


def to_host(tree: Any) -> Any:
    """NumPy copies of a tree of (replicated or fully addressable) arrays, on any process."""

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(x.addressable_data(0))  # replicated: any local copy is the value
        return np.asarray(jax.device_get(x))

    return jax.tree.map(one, tree)


def barrier(name: str) -> None:
    """Wait for every process (a no-op on one)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
