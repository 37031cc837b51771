# Issue 28 (fidelity): Stack, 30 epochs, hPGA-U as-is and under named override sets, against
# the U-Net and the MLP-codec U-Net, three seeds each. Add override sets under `variants`
# (dotted config keys -> values) and list their names in the hPGA-U cell's `variant`.
description: >-
  Issue 28: Stack, 30 epochs, hPGA-U as-is and with override sets, U-Net, MLP / U-Net; seeds 0-2.
variants:
  base: {}
  # Examples of the form (not run until named below):
  # eta_timestep: {diffusion.eta_mask: timestep}
  # all_blades: {diffusion.active_blades_only: false}
cells:
  - {task: stack, network: hpga_u, seed: [0, 1, 2], variant: [base]}
  - {task: stack, network: [unet, mlp_u], seed: [0, 1, 2]}
set:
  train.epochs: 30
  train.cuda_graph: true
  train.fp32_precision: tf32
  train.checkpoint_every: 10
  train.progress: false
eval:
  rollouts: 50
