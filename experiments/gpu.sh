#!/usr/bin/env bash
# The GPU results: one command per table, on one GPU.
#
#   bash experiments/gpu.sh TABLE [RUN_DIR]
#
# Needs jax with CUDA beside the project (pip install -U "jax[cuda12]"; pip install -e .).
# Each table writes its report, headed by command, commit, machine and date, to
# experiments/results/ or research/results/ (OUT=DIR elsewhere). RUN_DIR defaults to
# runs/small for `small` and `table1`, runs/tiny for the tables that read a trained run.
#
#   env         physics alone and physics + 32x32 RGB-D, batch 512 / 2048 / 8192
#   train_step  the compiled CoT-RL step: tiny preset, then the paper preset
#   table3      Table 3 on the paper preset at batch 1: Mamba beside the transformer
#   expert      the scripted expert per family: 512 seen episodes, 256 long-horizon chains
#   small       train the small preset (resumes RUN_DIR if it exists), then Table 1
#   table2      the tiny ablation sweep (Table 2) from RUN_DIR's demonstrations and text
#   cotrl       CoT-RL's effect on success from RUN_DIR's policy, 3 seeds
#   bc_state    cloning from perfect state: 320 expert episodes, MLPs at 64 / 128 / 256
set -euo pipefail
cd "$(dirname "$0")/.."
table=${1:-}
out=${OUT:-}
outarg() { if [ -n "$out" ]; then echo "--out $out/$1"; else echo ""; fi; }

case "$table" in
  env)
    python -m svm_jax.bench env --batch 512,2048,8192 --modes state,full ;;
  train_step)
    python -m svm_jax.bench train_step --preset tiny
    python -m svm_jax.bench train_step --preset paper --no-best-of-k ;;
  table3)
    python experiments/efficiency.py --preset paper --horizons 10,100,1000 --batch 1 ${out:+--out $out} ;;
  expert)
    python experiments/expert_table.py --seen 512 --long 256 --batch 256 --seed 1 \
      $(outarg expert_tiny_gpu) ;;
  small|table1)
    run=${2:-runs/small}
    if [ -e "$run/config.json" ]; then
      python -m svm_jax.train --resume "$run"
    else
      python -m svm_jax.train --preset small --run "$run"
    fi
    python -m svm_jax.evaluate --run "$run" --tables 1 --episodes 128
    echo "Table 1: $run/eval/table1.md" ;;
  table2)
    python experiments/ablations.py --preset tiny --seeds 3 --run "${2:-runs/tiny}" ${out:+--out $out} ;;
  cotrl)
    python experiments/cotrl_success.py --run "${2:-runs/tiny}" --steps 4,16 --seeds 0,1,2 \
      --episodes 64 $(outarg cotrl_success_gpu.md) ;;
  bc_state)
    python research/bc_state.py --episodes 320 --batch 64 --sizes 64,128,256 --chunks 1,16 \
      --dagger 2 --replay --features nearfield --input-noise 0.05 --steps 6000 \
      --eval-episodes 64 --holdout 16 ${out:+--out $out} ;;
  *)
    sed -n '2,18p' "$0" | sed 's/^# \{0,1\}//'
    [ -z "$table" ] || { echo "unknown table: $table" >&2; exit 2; } ;;
esac
