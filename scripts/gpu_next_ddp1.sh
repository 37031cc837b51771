#!/usr/bin/env bash
# Issue 8 on a one-GPU host (what it allows without a multi-GPU kind; carry data/stack.hdf5):
# a 1-process NCCL run through torchrun, stack hPGA-U, 500 steps, samples/s from the log.
source "$(dirname "$0")/gpu_env.sh"
timeout 400 python3 -m torch.distributed.run --nproc_per_node=1 -m hpga_fast.train \
    --preset=stack_hpga_u --backend=triton --device=cuda --data.path=data/stack.hdf5 \
    --train.epochs=6 --train.log_every=50 --train.progress=false --eval.after_training=false \
    --out_dir=/tmp/runs/ddp1 2>&1 | grep -v robosuite | tail -20
cp /tmp/runs/ddp1/metrics.jsonl "$OUT/" 2>/dev/null
