# The paper's Fig. 3 table: success on five tasks and MET, per network and object-pose
# condition. Epochs are the presets' (the paper's: Lift 80, Can 90, Stack 30, Square 120,
# Mug 100); 50 rollouts with the presets' DDPM-100. Suggested order (issue 32): --cells for
# '*-hpga_u-state-*,*-unet-state-*' first, then hPGA-T and Transformer, P-GATr, then the 6D rows.
description: >-
  Fig. 3 table: 5 tasks × 5 networks × State / 6D, the paper's epochs, 50 rollouts (DDPM-100).
tasks: [lift, can, stack, square, mug]
networks: [unet, transformer, pgatr, hpga_u, hpga_t]
conditions: [state, 6d]
seeds: [0]
set:
  # The same treatment for every network: the whole step captured as a CUDA graph, TF32 for
  # every matmul and convolution (as the H100 MET tables of profiling/README.md were measured).
  train.cuda_graph: true
  train.fp32_precision: tf32
  train.checkpoint_every: 10
  train.progress: false
eval:
  rollouts: 50
