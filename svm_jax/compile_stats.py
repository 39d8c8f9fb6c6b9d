"""Compile time, measured from JAX's monitoring events, and the persistent compilation cache.

``Clock`` adds up what JAX reports while it is open: ``compile_s`` (XLA's backend
compile, or the load of a persistent-cache entry), ``lower_s`` (tracing to a jaxpr and
lowering to StableHLO, which the persistent cache cannot skip), ``programs`` (backend
builds: compiled, or loaded from the cache) and ``cache_hits``. ``python -m svm_jax.train`` writes them into each
``phases/<phase>.json``.

``enable_cache(path)`` turns on JAX's persistent compilation cache: a second process
that builds the same program loads it from ``path`` instead of compiling it. On
XLA:CPU with jaxlib 0.9-0.10 every load logs two "Target machine feature
+prefer-no-gather is not supported" errors (jax-ml/jax#38445: a tuning flag taken
for a CPU feature); the entry still loads and runs. A cache written on one CPU model
should not be read on another (XLA:CPU code is specialised to the host's features).
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from jax import monitoring

_DURATIONS = {
    "/jax/core/compile/backend_compile_duration": "compile_s",
    "/jax/core/compile/jaxpr_trace_duration": "lower_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
}
_COUNTS = {"/jax/compilation_cache/cache_hits": "cache_hits"}
_lock = threading.Lock()
_ZERO = {"compile_s": 0.0, "lower_s": 0.0, "programs": 0, "cache_hits": 0}
_totals = dict(_ZERO)
_ahead_totals: dict[str, dict] = {}
_local = threading.local()
_installed = False

DEFAULT_CACHE = "~/.cache/svm_jax/jax"
"""Where ``python -m svm_jax.train`` keeps compiled programs (``$XDG_CACHE_HOME`` is
honoured); ``$SVM_JAX_COMPILE_CACHE`` or ``--compile-cache`` change it, "off" disables."""


def _bucket() -> dict:
    """The totals this thread adds to: an ``Ahead`` job's own, else the process's."""
    name = getattr(_local, "ahead", None)
    return _totals if name is None else _ahead_totals.setdefault(name, dict(_ZERO))


def _on_duration(event: str, secs: float, **_: object) -> None:
    key = _DURATIONS.get(event)
    if key is None:
        return
    with _lock:
        b = _bucket()
        b[key] += secs
        if key == "compile_s":
            b["programs"] += 1


def _on_event(event: str, **_: object) -> None:
    key = _COUNTS.get(event)
    if key is not None:
        with _lock:
            _bucket()[key] += 1


def install() -> None:
    """Register the listeners (once per process)."""
    global _installed
    with _lock:
        if _installed:
            return
        _installed = True
    monitoring.register_event_duration_secs_listener(_on_duration)
    monitoring.register_event_listener(_on_event)


def totals() -> dict[str, float]:
    """What was compiled since ``install``."""
    with _lock:
        return dict(_totals)


class Clock:
    """``with Clock() as c: ...``; then ``c.result()``: the compile figures of the block."""

    def __enter__(self) -> Clock:
        install()
        self._start, self._end = totals(), None
        return self

    def __exit__(self, *exc: object) -> None:
        self._end = totals()

    def result(self) -> dict[str, float]:
        end = self._end or totals()
        out = {k: end[k] - self._start[k] for k in end}
        return {k: round(v, 1) if isinstance(v, float) else v for k, v in out.items()}


class Ahead:
    """Programs of later phases compiled in background threads while earlier ones run.

    XLA compiles a program on one core, and a phase that is compiling leaves the other
    cores idle: ``start(name, make)`` runs ``make() -> (jitted, args)`` in a thread and
    compiles ``jitted.lower(*args)`` there; ``take(name)`` waits for it and returns
    ``(compiled, figures)``, the executable (callable on arguments of the same shapes,
    dtypes and shardings; ``None`` if the job failed, with the error in the figures) and
    its compile figures, which the phases' ``Clock`` does not count. With the persistent
    cache on, the program is also stored there. The thread runs at ``nice`` (19: only
    on cores the phases leave idle; a compile at normal priority beside the
    demonstrations' two-core rollouts slowed them by 167 s in a 432-s phase).
    """

    def __init__(self, nice: int = 19) -> None:
        self._jobs: dict[str, tuple[threading.Thread, dict]] = {}
        self.nice = nice

    def start(self, name: str, make: Callable[[], tuple[Any, tuple]]) -> None:
        if name in self._jobs:
            return
        out: dict = {}

        def job() -> None:
            _local.ahead = name
            try:  # Linux: a thread is a task with its own nice value, inherited by XLA's
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self.nice)
            except (AttributeError, OSError):  # elsewhere: normal priority
                pass
            t0 = time.time()
            try:
                jitted, args = make()
                out["compiled"] = jitted.lower(*args).compile()
            except Exception as e:  # the phase compiles it itself; say why in its figures
                out["error"] = f"{type(e).__name__}: {str(e)[:300]}"
            out["wall_s"] = round(time.time() - t0, 1)

        install()
        th = threading.Thread(target=job, name=f"ahead-{name}", daemon=True)
        self._jobs[name] = (th, out)
        th.start()

    def take(self, name: str) -> tuple[Any, dict]:
        """(compiled or None, figures: ahead:compile_s, ahead:lower_s, ahead:programs,
        ahead:wait_s, ahead:wall_s, ahead:error); (None, {}) if ``name`` never started."""
        if name not in self._jobs:
            return None, {}
        th, out = self._jobs.pop(name)
        t0 = time.time()
        th.join()
        with _lock:
            figs = dict(_ahead_totals.pop(name, _ZERO))
        figs = {k: round(v, 1) if isinstance(v, float) else v for k, v in figs.items()}
        figs |= {"wait_s": round(time.time() - t0, 1), "wall_s": out.get("wall_s", 0.0)}
        if "error" in out:
            figs["error"] = out["error"]
        return out.get("compiled"), {f"ahead:{k}": v for k, v in figs.items()}


def cache_dir(setting: str | None = None) -> Path | None:
    """The cache directory of a ``--compile-cache`` value (None: the default), or None
    for "off"."""
    if setting is None:
        setting = os.environ.get("SVM_JAX_COMPILE_CACHE", "")
    if not setting:
        base = os.environ.get("XDG_CACHE_HOME")
        return Path(base) / "svm_jax/jax" if base else Path(DEFAULT_CACHE).expanduser()
    if setting.lower() in ("off", "none", "0", "false"):
        return None
    return Path(setting).expanduser()


def add_flag(ap) -> None:
    """The ``--compile-cache DIR|off`` flag of the train and evaluate commands."""
    ap.add_argument(
        "--compile-cache", default=None, metavar="DIR|off",
        help="JAX's persistent compilation cache: a later run loads the programs it "
        f"compiled (default $SVM_JAX_COMPILE_CACHE, else {DEFAULT_CACHE})",
    )  # fmt: skip


def setup(setting: str | None) -> Path | None:
    """Enable the cache of a ``--compile-cache`` value and the clock; the directory used."""
    path = cache_dir(setting)
    if path is not None:
        enable_cache(path)
    install()
    return path


def enable_cache(path: Path, min_compile_s: float = 1.0) -> None:
    """Persist every program that took at least ``min_compile_s`` to compile to ``path``."""
    import jax

    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    _reset()
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_s)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


def disable_cache() -> None:
    import jax

    jax.config.update("jax_compilation_cache_dir", None)
    _reset()


def _reset() -> None:
    """JAX decides once per process whether a cache is used, at its first compile: start
    over so that a cache set (or unset) after some compiles, as in a notebook, applies."""
    try:
        from jax._src import compilation_cache
    except ImportError:  # a later jax: its own latch, if any, is not ours to reset
        return
    compilation_cache.reset_cache()
