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
from pathlib import Path

from jax import monitoring

_DURATIONS = {
    "/jax/core/compile/backend_compile_duration": "compile_s",
    "/jax/core/compile/jaxpr_trace_duration": "lower_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
}
_COUNTS = {"/jax/compilation_cache/cache_hits": "cache_hits"}
_lock = threading.Lock()
_totals = {"compile_s": 0.0, "lower_s": 0.0, "programs": 0, "cache_hits": 0}
_installed = False

DEFAULT_CACHE = "~/.cache/svm_jax/jax"
"""Where ``python -m svm_jax.train`` keeps compiled programs (``$XDG_CACHE_HOME`` is
honoured); ``$SVM_JAX_COMPILE_CACHE`` or ``--compile-cache`` change it, "off" disables."""


def _on_duration(event: str, secs: float, **_: object) -> None:
    key = _DURATIONS.get(event)
    if key is None:
        return
    with _lock:
        _totals[key] += secs
        if key == "compile_s":
            _totals["programs"] += 1


def _on_event(event: str, **_: object) -> None:
    key = _COUNTS.get(event)
    if key is not None:
        with _lock:
            _totals[key] += 1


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
