# Issue 45's Stack acceptance cells for hPGA-U, trained and rolled out on a CPU: the same preset,
# demos, seeds, epochs, validation demos and rollout seeds as fidelity-final-stack's hPGA-U cells
# (configs/cells/fidelity-final-stack.yaml), for when no GPU is at hand. fp32 throughout (no
# TF32) on the native backend (the CPU default), so the weights differ from a GPU run's by
# rounding and by the random draws (CPU generators). One cell takes about 85 min of training
# on two cores (1.2 s a step, 4,260 steps) and about 15 min of rollouts with two workers.
#   python -m hpga_fast.data.generate --task=stack --seed=0 --out=data/full/stack.hdf5
#   python -m hpga_fast.data.generate --task=stack --episodes=40 --seed=200000 \
#       --out=data/full/stack-val-200000.hdf5
#   python -m hpga_fast.data.trim data/full/stack.hdf5 data/stack.hdf5   (and the val file)
#   python -m hpga_fast.experiment fidelity-final-stack-cpu --cells=stack-hpga_u-s0 \
#       --device=cpu --eval-device=cpu --workers=2
description: the defaults (hPGA-U) on stack, trained and rolled out on a CPU (recipe demos, 30 epochs)
data: data/stack.hdf5
flags: [--device=cpu, --backend=native, --eval.after_training=false, --train.progress=false,
        --train.tensorboard=false, --train.checkpoint_every=1,
        --data.val_path=data/stack-val-200000.hdf5]
cells:
  - {name: stack-hpga_u-s0, preset: stack_hpga_u, seed: 0}
  - {name: stack-hpga_u-s1, preset: stack_hpga_u, seed: 1}
  - {name: stack-hpga_u-s2, preset: stack_hpga_u, seed: 2}
