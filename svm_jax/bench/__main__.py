"""python -m svm_jax.bench NAME [args]: the one home of benchmarks.

Each benchmark is a module ``svm_jax.bench.NAME`` with ``main(argv) -> None``
that prints one JSON object per line.
"""

from __future__ import annotations

import importlib
import sys

from svm_jax.xla_flags import set_mjx_cpu_flags

BENCHES = ("env", "decoder", "params", "pretrain", "train_step")


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in BENCHES:
        print(f"usage: python -m svm_jax.bench {{{','.join(BENCHES)}}} [args]", file=sys.stderr)
        raise SystemExit(0 if argv and argv[0] in ("-h", "--help") else 2)
    set_mjx_cpu_flags()  # before jax is imported
    try:
        mod = importlib.import_module(f"svm_jax.bench.{argv[0]}")
    except ModuleNotFoundError as e:
        raise SystemExit(f"benchmark {argv[0]!r} is not built yet ({e})") from None
    mod.main(argv[1:])


if __name__ == "__main__":
    main()
