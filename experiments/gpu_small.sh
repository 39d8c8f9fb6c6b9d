#!/bin/bash
# The small preset on one GPU (aimed at 30 minutes; not yet measured): train it, then Table 1 (seen, unseen,
# long-horizon) on 128 episodes a split of its evaluation bank.
#   bash experiments/gpu_small.sh [RUN_DIR]      (default runs/small; rerun to resume)
# Needs jax with CUDA (pip install -U "jax[cuda12]") beside the project's dependencies.
set -euo pipefail
run=${1:-runs/small}
if [ -e "$run/config.json" ]; then
    python -m svm_jax.train --resume "$run"
else
    python -m svm_jax.train --preset small --run "$run"
fi
python -m svm_jax.evaluate --run "$run" --tables 1 --episodes 128
echo "Table 1: $run/eval/table1.md"
