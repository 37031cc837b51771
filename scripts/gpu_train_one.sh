#!/usr/bin/env bash
# One GPU call per trained model (a paper-size EMA export in bf16 is ~45 MB, and a call returns
# at most 64 MiB): scripts/gpu_train_one.sh TASK NETWORK [extra flags...]
# carry: data/TASK.hdf5. Then here: python -m hpga_fast.eval --checkpoint=<fetched dir> --rollouts=50
set -u
task=$1 net=$2; shift 2
source "$(dirname "$0")/gpu_env.sh"
run=/tmp/runs/${task}_${net}
backend=triton; case $net in unet|transformer) backend=auto;; esac
timeout "${TRAIN_S:-540}" python3 -m hpga_fast.train --preset="${task}_${net}" --backend=$backend \
    --out_dir="$run" --device=cuda --eval.after_training=false --train.progress=false \
    --train.log_every=500 --train.export_dtype=bfloat16 --data.path="data/${task}.hdf5" "$@" \
    2>&1 | grep -v robosuite | tail -12
mkdir -p "$OUT/${task}_${net}"
cp "$run"/export/* "$run"/metrics.jsonl "$OUT/${task}_${net}/" 2>/dev/null
ls -la "$OUT/${task}_${net}"
