# Issue 45's acceptance run on lift: the tree's defaults (hPGA-U) against the U-Net, the paper's
# 80 epochs on the recipe demos (generator seed 0), 3 training seeds, 50 rollouts (DDPM-100),
# and the validation ε-loss on 40 demos of generator seed 200000. No screen used those demos:
# the CPU screen's Lift validation demos and the GPU screen's Stack ones were seed 100000.
# data (made on the CPU box in about 8 min for all three tasks, then carried as trimmed copies:
# `python -m hpga_fast.data.trim FULL data/T.hdf5` keeps what training reads, so that the
# six files of the three tasks, 14.5 MB, travel beside the 41 MB simulator bundle):
#   python -m hpga_fast.data.generate --task=lift --seed=0 --out=data/lift.hdf5
#   python -m hpga_fast.data.generate --task=lift --episodes=40 --seed=200000 \
#       --out=data/lift-val-200000.hdf5
# On the GPU host (docs/fidelity.md has the calls):
#   HPGA_AUTOTUNE=0 bash scripts/offline_host.sh python -m hpga_fast.experiment \
#     fidelity-final-lift --parallel=6 --workers=2 --eval-device=cuda --deadline-s=540 \
#     --commit=SHA --pack=$OUT/fidelity-final-lift.tar
description: the defaults against the U-Net (lift, recipe demos, 80 epochs, 3 seeds)
data: data/lift.hdf5
flags: [--device=cuda, --backend=triton, --train.cuda_graph=true, --train.fp32_precision=tf32,
        --eval.after_training=false, --train.progress=false, --train.tensorboard=false,
        --train.checkpoint_every=10, --data.val_path=data/lift-val-200000.hdf5]
cells:
  - {name: lift-unet-s0, preset: lift_unet, seed: 0}
  - {name: lift-hpga_u-s0, preset: lift_hpga_u, seed: 0}
  - {name: lift-unet-s1, preset: lift_unet, seed: 1}
  - {name: lift-hpga_u-s1, preset: lift_hpga_u, seed: 1}
  - {name: lift-unet-s2, preset: lift_unet, seed: 2}
  - {name: lift-hpga_u-s2, preset: lift_hpga_u, seed: 2}
