#!/usr/bin/env bash
# One GPU call: hPGA-U on Lift (80 epochs, triton backend) with its EMA export returned through
# $OUT (one paper-size model fits the 64 MiB limit), then U-Net on Lift for MET (metrics only).
source "$(dirname "$0")/gpu_env.sh"
common=(--device=cuda --eval.after_training=false --train.progress=false --train.log_every=400
        --train.export_dtype=bfloat16 --data.path=data/lift.hdf5)
timeout "${HPGA_S:-250}" python3 -m hpga_fast.train --preset=lift_hpga_u --backend=triton \
    --out_dir=/tmp/runs/lift_hpga_u "${common[@]}" 2>&1 | grep -v robosuite | tail -8
mkdir -p "$OUT/lift_hpga_u"
cp /tmp/runs/lift_hpga_u/export/* "$OUT/lift_hpga_u/" 2>/dev/null
cp /tmp/runs/lift_hpga_u/metrics.jsonl /tmp/runs/lift_hpga_u/summary.json "$OUT/lift_hpga_u/" 2>/dev/null
timeout "${UNET_S:-120}" python3 -m hpga_fast.train --preset=lift_unet \
    --out_dir=/tmp/runs/lift_unet "${common[@]}" 2>&1 | grep -v robosuite | tail -6
mkdir -p "$OUT/lift_unet"
cp /tmp/runs/lift_unet/metrics.jsonl "$OUT/lift_unet/" 2>/dev/null
ls -la "$OUT"/*
