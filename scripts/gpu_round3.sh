#!/usr/bin/env bash
# One GPU call: hPGA-U on Lift (80 epochs, triton backend) with its EMA export returned through
# $OUT (one paper-size model fits the 64 MiB limit), then the compile comparison and CUDA-graph
# timings for the geometric product and the whole PGATr.
source "$(dirname "$0")/gpu_env.sh"
timeout "${HPGA_S:-240}" python3 -m hpga_fast.train --preset=lift_hpga_u --backend=triton \
    --out_dir=/tmp/runs/lift_hpga_u --device=cuda --eval.after_training=false \
    --train.progress=false --train.log_every=500 --train.export_dtype=bfloat16 \
    --data.path=data/lift.hdf5 2>&1 | grep -v robosuite | tail -8
mkdir -p "$OUT/lift_hpga_u"
cp /tmp/runs/lift_hpga_u/export/* /tmp/runs/lift_hpga_u/metrics.jsonl "$OUT/lift_hpga_u/" 2>/dev/null
timeout "${KERNELS_S:-150}" python3 -m hpga_fast.profile kernels --backends reference,triton,compile \
    --ops PGATr,geometric_product --partial "$OUT/partial.json" --out "$OUT/kernels-gp-pgatr.json" --no-readme 2>&1 | grep "^|"
ls -la "$OUT"/*
