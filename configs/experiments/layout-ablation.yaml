# The paper's Fig. 4 layout ablation: encoder & decoder (MLP, Transformer, P-GATr) × denoiser
# (U-Net, Transformer) on Stack (state), 5 trials of 50 rollouts. The P-GATr column is hPGA-U /
# hPGA-T; the MLP and Transformer codecs train with plain MSE, no η (paper §V).
description: >-
  Fig. 4 layout ablation: Stack, MLP / Trans. / P-GATr codecs × U-Net / Trans. denoiser, 5 seeds.
tasks: [stack]
networks: [mlp_u, trans_u, hpga_u, mlp_t, trans_t, hpga_t]
conditions: [state]
seeds: [0, 1, 2, 3, 4]
set:
  # Captured steps as for the other grids. The codec networks were never captured on a GPU
  # before: if their capture fails, drop this key for the whole grid (equal treatment).
  train.cuda_graph: true
  train.fp32_precision: tf32
  train.checkpoint_every: 10
  train.progress: false
eval:
  rollouts: 50
