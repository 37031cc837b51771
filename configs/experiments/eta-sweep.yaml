# The paper's Fig. 4 η ablation: success vs the decoder-loss threshold η on Stack (state), 5
# trials of 50 rollouts per value (the paper tests 12 values; these are the 8 of issue 32).
# η = 0.25 is the presets' value: those cells are the hPGA rows of the paper table's setting.
description: >-
  Fig. 4 η sweep: Stack, hPGA-U and hPGA-T, η ∈ {0, 0.05, 0.1, 0.25, 0.5, 0.75, 0.9, 1}, 5 seeds.
tasks: [stack]
networks: [hpga_u, hpga_t]
conditions: [state]
seeds: [0, 1, 2, 3, 4]
sweep:
  diffusion.eta: [0, 0.05, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0]
set:
  train.cuda_graph: true
  train.fp32_precision: tf32
  train.checkpoint_every: 10
  train.progress: false
eval:
  rollouts: 50
