# Issue 45: why hPGA-U's observation path conditions worse than the flat state, on the
# paper-recipe Stack demos at the paper's 30 epochs, two seeds per cell, the held-out validation
# ε-loss (data.val_path) beside the open-loop fit and 50 rollouts (DDPM-100). "fixed" is the
# tree's defaults: the hPGA-U cells recorded on 2026-12-24 (tree 09485ba, docs/fidelity.md) ran
# before e61d374, i.e. with the 48-channel denoiser that the wide48 cells now name. The
# per-dimension observation scaling cells (stack-hpga_u-perdim-s0/s1, model.obs_scaling=per_dim,
# removed after they were measured: docs/fidelity.md) keep their run files beside the others.
# data, made on the GPU host in the same call (the generator's defaults: 200 MimicGen-style
# demos from 10 teleop-style sources; the validation demos from seeds no training demo uses):
#   python -m hpga_fast.data.generate --task=stack --seed=0 --out=data/stack.hdf5 --workers=12
#   python -m hpga_fast.data.generate --task=stack --episodes=40 --seed=100000 \
#       --out=data/stack-val.hdf5 --workers=12
# On the GPU host (python -m hpga_fast.experiment; docs/fidelity.md has the call):
#   HPGA_AUTOTUNE=0 bash scripts/offline_host.sh python -m hpga_fast.experiment \
#     fidelity-recipe-stack --parallel=4 --workers=4 --eval-device=cuda --deadline-s=540 \
#     --commit=SHA --pack=$OUT/fidelity-recipe-stack.tar
description: hPGA-U's conditioning against the flat state (Stack, recipe demos, 30 epochs)
data: data/stack.hdf5
flags: [--device=cuda, --backend=triton, --train.cuda_graph=true, --train.fp32_precision=tf32,
        --eval.after_training=false, --train.progress=false, --train.tensorboard=false,
        --train.checkpoint_every=10, --data.val_path=data/stack-val.hdf5]
cells:
  - {name: stack-unet-s0, preset: stack_unet, seed: 0}
  - {name: stack-hpga_u-fixed-s0, preset: stack_hpga_u, seed: 0}
  - {name: stack-unet-s1, preset: stack_unet, seed: 1}
  - {name: stack-hpga_u-fixed-s1, preset: stack_hpga_u, seed: 1}
  # the denoiser on all 48 channels (the 40 pinned ones included), as before e61d374
  - {name: stack-hpga_u-wide48-s0, preset: stack_hpga_u, seed: 0, flags: [--diffusion.denoiser_channels=all]}
  - {name: stack-hpga_u-wide48-s1, preset: stack_hpga_u, seed: 1, flags: [--diffusion.denoiser_channels=all]}
