# Issue 28's departures, measured on Stack at the paper's 30 epochs.
# "landed" is hPGA-U as it was before the fixes; each single-change cell turns one fix on
# from there; "fixed" is the current defaults (all of 1-4). Seeds 1 and 2 of the landed,
# fixed and U-Net cells and of the two best single changes come after the seed-0 screen.
# data: `python -m hpga_fast.data.generate --task=stack --episodes=200 --seed=0 --style=scripted
# --source=expert --out=data/stack-scripted.hdf5` (the generator's file is compact -- gzip, float32
# observations -- so it travels to a GPU host as written; the runs of 2026-12 used a copy
# trimmed to the trainer's keys, which loads the same tensors).
# On a GPU host (python -m hpga_fast.experiment; the demo file carried):
#   HPGA_AUTOTUNE=0 bash scripts/offline_host.sh python -m hpga_fast.experiment fidelity-stack \
#     --parallel=4 --workers=4 --eval-device=cuda --deadline-s=540 --cell-s=140 \
#     --commit=SHA --pack=$OUT/fidelity-stack.tar
# then here: tar -xf fidelity-stack.tar -C profiling/results/experiments
data: data/stack-scripted.hdf5
flags: [--device=cuda, --backend=triton, --train.cuda_graph=true, --train.fp32_precision=tf32,
        --eval.after_training=false, --train.progress=false, --train.tensorboard=false,
        --train.checkpoint_every=30]
anchors:
  landed: &landed [--diffusion.latent_norm=false, --model.encoder.distance_aware=false,
                   --model.decoder.distance_aware=false, --model.decoder_identity_init=false,
                   --diffusion.decoder_loss_over=all]
cells:
  - {name: stack-hpga_u-landed-s0, preset: stack_hpga_u, seed: 0, flags: *landed}
  - {name: stack-hpga_u-fixed-s0, preset: stack_hpga_u, seed: 0}
  - {name: stack-unet-s0, preset: stack_unet, seed: 0}
  - name: stack-hpga_u-latent-s0
    preset: stack_hpga_u
    seed: 0
    flags: [--model.encoder.distance_aware=false, --model.decoder.distance_aware=false,
            --model.decoder_identity_init=false, --diffusion.decoder_loss_over=all]
  - name: stack-hpga_u-distance-s0
    preset: stack_hpga_u
    seed: 0
    flags: [--diffusion.latent_norm=false, --model.decoder_identity_init=false,
            --diffusion.decoder_loss_over=all]
  - name: stack-hpga_u-decinit-s0
    preset: stack_hpga_u
    seed: 0
    flags: [--diffusion.latent_norm=false, --model.encoder.distance_aware=false,
            --model.decoder.distance_aware=false, --diffusion.decoder_loss_over=all]
  - name: stack-hpga_u-lossw-s0
    preset: stack_hpga_u
    seed: 0
    flags: [--diffusion.latent_norm=false, --model.encoder.distance_aware=false,
            --model.decoder.distance_aware=false, --model.decoder_identity_init=false]
  - name: stack-hpga_u-all48-s0
    preset: stack_hpga_u
    seed: 0
    flags: [--diffusion.latent_norm=false, --model.encoder.distance_aware=false,
            --model.decoder.distance_aware=false, --model.decoder_identity_init=false,
            --diffusion.decoder_loss_over=all, --diffusion.active_blades_only=false]
  - {name: stack-mlp_u-s0, preset: stack_mlp_u, seed: 0}
  - {name: stack-hpga_u-fixed-all48-s0, preset: stack_hpga_u, seed: 0, flags: [--diffusion.active_blades_only=false]}
  # documented decisions re-checked (issue 28 item 7) and the paper's "staged supervision"
  - {name: stack-hpga_u-fixed-noclip-s0, preset: stack_hpga_u, seed: 0, flags: [--diffusion.clip_decoder_input=false]}
  - {name: stack-hpga_u-fixed-detach-s0, preset: stack_hpga_u, seed: 0, flags: [--diffusion.detach_decoder_input=true]}
