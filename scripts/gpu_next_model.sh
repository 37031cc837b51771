#!/usr/bin/env bash
# Issue 6 on one GPU call (~4 min; carry data/stack.hdf5): eager and CUDA-graph training steps of
# U-Net, hPGA-U, Transformer and hPGA-T on Stack, reference and triton backends.
# Afterwards here: cp <files_at>/model-h100.json profiling/results/ &&
#   python -m hpga_fast.profile model --render=profiling/results/model-h100.json
source "$(dirname "$0")/gpu_env.sh"
timeout 540 python3 -m hpga_fast.profile model --task=stack --networks=unet,hpga_u,transformer,hpga_t \
    --backends=reference,triton --epochs=1 --graph --data.path=data/stack.hdf5 --no-progress \
    --out="$OUT/model-h100.json" --readme="$OUT/README-model.md" 2>&1 | grep -v robosuite | tail -60
