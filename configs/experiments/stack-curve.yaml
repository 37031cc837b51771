# The paper's Fig. 3 plot: success every 10 epochs up to 100 on Stack (state). Every 10th
# epoch's export is evaluated with strided DDPM-20 (about 5x cheaper than DDPM-100 on CPU,
# profiling/README.md "Samplers: DDPM-100, DDPM-20, DDIM"); the final export also with DDPM-100.
description: >-
  Fig. 3 plot: Stack success every 10 epochs to 100, U-Net / Transformer / hPGA-U / hPGA-T.
tasks: [stack]
networks: [unet, transformer, hpga_u, hpga_t]
conditions: [state]
seeds: [0]
set:
  train.epochs: 100
  train.cuda_graph: true
  train.fp32_precision: tf32
  train.checkpoint_every: 10
  train.progress: false
eval:
  rollouts: 50
  curve_every: 10
  curve_sampler: ddpm
  curve_steps: 20
