# Issue 31: hPGA-U on Stack at the paper's 30 epochs, the fused P-GATr block kernels against the
# per-op kernels, same seed; compare the curves with `python scripts/compare_loss_curves.py
# RUN_A RUN_B --out PNG` (the tar's fused-block-stack/runs/<cell>/).
# data: as configs/cells/fidelity-stack.yaml (data/stack-scripted.hdf5).
# On a GPU host (python -m hpga_fast.experiment; the demo file carried):
#   HPGA_AUTOTUNE=0 bash scripts/offline_host.sh python -m hpga_fast.experiment fused-block-stack \
#     --parallel=2 --workers=4 --eval-device=cuda --deadline-s=540 --cell-s=140 \
#     --commit=SHA --pack=$OUT/fused-block-stack.tar
# then here: tar -xf fused-block-stack.tar -C profiling/results/experiments
data: data/stack-scripted.hdf5
flags: [--device=cuda, --backend=triton, --train.cuda_graph=true, --train.fp32_precision=tf32,
        --eval.after_training=false, --train.progress=false, --train.tensorboard=false,
        --train.checkpoint_every=30]
cells:
  - {name: stack-hpga_u-fused-s0, preset: stack_hpga_u, seed: 0, flags: [--train.fused_blocks=true]}
  - {name: stack-hpga_u-per-op-s0, preset: stack_hpga_u, seed: 0}
