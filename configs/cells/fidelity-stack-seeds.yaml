# Issue 28, second call: seeds 1 and 2 of the landed, fixed and U-Net cells of
# configs/cells/fidelity-stack.yaml (same data and flags). The two best single changes of the
# seed-0 screen get their seeds 1 and 2 in a third call (which two is known only after it).
# "landed" is hPGA-U as it was before the fixes, "fixed" the current defaults (all of 1-4).
# data: `python -m hpga_fast.data.generate --task=stack --episodes=200 --seed=0 --style=scripted
# --source=expert --out=data/stack-scripted.hdf5` (the generator's file is compact -- gzip, float32
# observations -- so it travels to a GPU host as written; the runs of 2026-12 used a copy
# trimmed to the trainer's keys, which loads the same tensors).
# On a GPU host (python -m hpga_fast.experiment; the demo file carried):
#   HPGA_AUTOTUNE=0 bash scripts/offline_host.sh python -m hpga_fast.experiment \
#     fidelity-stack-seeds --parallel=4 --workers=4 --eval-device=cuda --deadline-s=540 \
#     --cell-s=140 --commit=SHA --pack=$OUT/fidelity-stack-seeds.tar
# then here: tar -xf fidelity-stack-seeds.tar -C profiling/results/experiments
data: data/stack-scripted.hdf5
flags: [--device=cuda, --backend=triton, --train.cuda_graph=true, --train.fp32_precision=tf32,
        --eval.after_training=false, --train.progress=false, --train.tensorboard=false,
        --train.checkpoint_every=30]
anchors:
  landed: &landed [--diffusion.latent_norm=false, --model.encoder.distance_aware=false,
                   --model.decoder.distance_aware=false, --model.decoder_identity_init=false,
                   --diffusion.decoder_loss_over=all]
cells:
  - {name: stack-hpga_u-landed-s1, preset: stack_hpga_u, seed: 1, flags: *landed}
  - {name: stack-hpga_u-fixed-s1, preset: stack_hpga_u, seed: 1}
  - {name: stack-unet-s1, preset: stack_unet, seed: 1}
  - {name: stack-hpga_u-landed-s2, preset: stack_hpga_u, seed: 2, flags: *landed}
  - {name: stack-hpga_u-fixed-s2, preset: stack_hpga_u, seed: 2}
  - {name: stack-unet-s2, preset: stack_unet, seed: 2}
