"""XLA flags that must be set before jax is imported.

MJX on XLA:CPU with jaxlib < 0.11 needs ``--xla_cpu_use_fusion_emitters=false``
(with the fusion emitters a Panda step took ~500 ms instead of ~1 ms; see
BUILD_NOTES.md). jaxlib 0.11 no longer knows the flag and aborts on it, so it is
added only for older jaxlib, and never over a user's own XLA_FLAGS setting of it.
"""

from __future__ import annotations

import importlib.metadata
import os

FLAG = "--xla_cpu_use_fusion_emitters=false"


def _jaxlib_version() -> tuple[int, int]:
    try:
        major, minor = importlib.metadata.version("jaxlib").split(".")[:2]
        return int(major), int(minor)
    except (importlib.metadata.PackageNotFoundError, ValueError):
        return (0, 0)


def set_mjx_cpu_flags() -> None:
    """Add FLAG to XLA_FLAGS when the installed jaxlib needs and accepts it."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags or _jaxlib_version() >= (0, 11):
        return
    os.environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
