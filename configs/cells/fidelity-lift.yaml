# Issue 28: Lift at the paper's 80 epochs, hPGA-U with the fixed defaults against the U-Net.
# data: `python -m hpga_fast.data.generate --task=lift --episodes=200
# --seed=0 --style=scripted --source=expert --out=data/lift-scripted.hdf5` (compact as generated: gzip,
# float32 observations; it travels to a GPU host as written).
# On a GPU host (python -m hpga_fast.experiment; the demo file carried):
#   HPGA_AUTOTUNE=0 bash scripts/offline_host.sh python -m hpga_fast.experiment fidelity-lift \
#     --parallel=4 --workers=4 --eval-device=cuda --deadline-s=540 --cell-s=140 \
#     --commit=SHA --pack=$OUT/fidelity-lift.tar
# then here: tar -xf fidelity-lift.tar -C profiling/results/experiments
data: data/lift-scripted.hdf5
flags: [--device=cuda, --backend=triton, --train.cuda_graph=true, --train.fp32_precision=tf32,
        --eval.after_training=false, --train.progress=false, --train.tensorboard=false,
        --train.checkpoint_every=80]
cells:
  - {name: lift-hpga_u-fixed-s0, preset: lift_hpga_u, seed: 0}
  - {name: lift-unet-s0, preset: lift_unet, seed: 0}
  - {name: lift-hpga_u-fixed-s1, preset: lift_hpga_u, seed: 1}
  - {name: lift-unet-s1, preset: lift_unet, seed: 1}
