#!/usr/bin/env bash
# One GPU call under one deadline: train TASK NET (paper preset, triton backend for the geometric
# networks) and return its EMA export, then run the named extra measurements while time is left.
#   [PRE="graph_check ..."] [ALSO="stack:hpga_u stack:unet"] scripts/gpu_call.sh TASK NET [kernels_compile|model_profile|ddp1|variants|sweep|kernels_suite|pgatr_ab|pgatr_envs|model_envs|layout_probe|host_profile|graph_check ...]
# ALSO trains more models after the first; only their small files come back (metrics, summary,
# check_export); `scripts/gpu_call.sh fetch TASK NET final|EPOCH` returns an export afterwards.
# carry: data/TASK.hdf5 (and data/stack.hdf5 for model_profile / ddp1). Everything in $OUT but
# the safetensors shards comes back packed in small.tar ($OUT returns at most 8 files).
# A paper-size export in bf16 is ~45 MB and a call returns at most 64 MiB: one model per call.
# If the training timeout hits, the last checkpoint (every 10 epochs) is exported instead and
# config.json says which epoch it is. HPGA_AUTOTUNE=0 skips the autotuner (on an H100 it took
# ~300 s of the first hPGA-U epoch); CALL_S sets the deadline, MODEL_ARGS the model-profile length,
# TRAIN_ARGS extra training flags (e.g. --train.cuda_graph=true), MODEL_PRECISION the model
# profile's --precision (tf32 | ieee | torch; default tf32, the same for every network), MODEL_COMPILE=0
# skips its compile-backend pass, KERNEL_BACKENDS / KERNEL_OPS the kernels_compile backends / ops, SWEEP_ARGS the
# kernel_sweep flags (e.g. --shapes pgatr-denoiser --variants ieee/fused,auto/default
# --linear-shapes hpga_u-encoder-proj --graph), KSUITE_ARGS the kernels_suite pytest arguments;
# pgatr_ab times the PGATr row of the working tree and of the baseline in .old/, pgatr_envs the
# working tree's under each of PGATR_ENVS (e.g. "HPGA_WGRAD_IMPL=triton HPGA_WGRAD_IMPL=torch";
# an entry sets several with commas: "HPGA_WGRAD_KMAJOR=0,HPGA_AT_SPLIT=1"; MODEL_ENVS the same;
# PGATR_BACKENDS=reference,triton adds the reference row for same-call ratios); CAP_<extra>=S
# caps one extra's seconds; layout_probe times the PGATr row's GEMMs one by one
# (scripts/gemm_layout_probe.py; PROBE_ARGS=--configs: every shape-rule config of the two GEMMs
# instead), host_profile where the eager PGATr step's host time goes.
set -u
pack_out() {
    # $OUT returns at most 8 files: everything but the safetensors shards travels as one small.tar
    # (unpack here with: tar xf small.tar)
    [ -n "${OUT:-}" ] && [ -d "$OUT" ] || return 0
    (cd "$OUT" && find . -type f ! -name '*.safetensors' ! -name small.tar | sed 's|^\./||' \
        > /tmp/small.list && [ -s /tmp/small.list ] && tar cf small.tar -T /tmp/small.list \
        && xargs -d '\n' rm -f < /tmp/small.list)
    echo "== \$OUT:"; (cd "$OUT" && find . -type f -printf '%s %p\n')
}
trap pack_out EXIT
if [ "$1" = fetch ]; then
    # scripts/gpu_call.sh fetch TASK NET EPOCH: return an intermediate export of the last run
    # (TRAIN_ARGS=--train.export_every=N). Only while the machine is still warm: it keeps the
    # git-ignored runs/ folder between calls for ~30 s of idle time, no longer.
    src="runs/gpu/${2}_${3}/export_epoch${4}"
    [ "$4" = final ] && src="runs/gpu/${2}_${3}/export"
    [ -d "$src" ] || { echo "no $src (machine not warm any more?)"; ls runs/gpu/*/ 2>&1; exit 1; }
    mkdir -p "$OUT/${2}_${3}_epoch${4}" && cp "$src"/* "$OUT/${2}_${3}_epoch${4}/"
    ls -la "$OUT/${2}_${3}_epoch${4}"; exit 0
fi
task=$1 net=$2; shift 2
source "$(dirname "$0")/gpu_env.sh"
t0=$(date +%s)
deadline=$((t0 + ${CALL_S:-570}))
left() { echo $((deadline - $(date +%s) - ${1:-0})); }
extra() {
    local x=$1 l cap
    l=$(left 10)
    # CAP_<extra>=S caps one extra's time (e.g. CAP_kernels_suite=200), so that later ones run
    cap="CAP_$x"; cap=${!cap:-}
    [ -n "$cap" ] && [ "$cap" -lt "$l" ] && l=$cap
    [ "$l" -gt 30 ] || { echo "skip $x: ${l}s left"; return; }
    echo "== $x (${l}s left)"
    case $x in
    kernels_compile)
        # kernel benchmarks autotune unless KERNEL_AUTOTUNE=0 (HPGA_AUTOTUNE=0 is for the trainings)
        HPGA_AUTOTUNE=${KERNEL_AUTOTUNE:-1} timeout "$l" python3 -m hpga_fast.profile kernels --backends ${KERNEL_BACKENDS:-reference,triton,compile} \
            --ops ${KERNEL_OPS:-PGATr,geometric_product} --partial "$OUT/partial.json" \
            --out "$OUT/kernels-gp-pgatr.json" 2>&1 | grep "^|" ;;
    model_profile)
        # every network with the triton and reference backends first (~2 min with
        # HPGA_AUTOTUNE=0), then the compile backend merged into the same file (slow to compile)
        timeout "$l" python3 -m hpga_fast.profile model --task=stack \
            --networks=${MODEL_NETS:-unet,hpga_u,transformer,hpga_t,pgatr} --backends=${MODEL_BACKENDS:-triton,reference} \
            ${MODEL_ARGS:---epochs=1} --modes=${MODEL_MODES:-eager,graph,trace} --data.path=data/stack.hdf5 \
            --precision=${MODEL_PRECISION:-tf32} \
            --no-progress --out="$OUT/model-gpu-${MODEL_PRECISION:-tf32}.json" 2>&1 | grep -v robosuite | tail -40
        l=$(left 10)
        [ "$l" -gt 60 ] && [ "${MODEL_COMPILE:-1}" = 1 ] && timeout "$l" python3 -m hpga_fast.profile model --task=stack \
            --networks=hpga_u,hpga_t,pgatr --backends=compile ${MODEL_ARGS:---epochs=1} \
            --precision=${MODEL_PRECISION:-tf32} \
            --data.path=data/stack.hdf5 --no-progress --merge --out="$OUT/model-gpu-${MODEL_PRECISION:-tf32}.json" \
            2>&1 | grep -v robosuite | tail -12 ;;
    model_envs)
        # MODEL_ENV_NETS (default hpga_u), captured, under each of MODEL_ENVS (VAR=VALUE each), to
        # set beside model_profile's rows of the same call
        local e i=0
        for e in ${MODEL_ENVS:-}; do
            i=$((i + 1)); l=$(left 10); [ "$l" -gt 30 ] || { echo "skip $e: ${l}s left"; break; }
            echo "-- $e"
            env ${e//,/ } timeout "$l" python3 -m hpga_fast.profile model --task=stack \
                --networks=${MODEL_ENV_NETS:-hpga_u} --backends=triton ${MODEL_ARGS:---epochs=1} \
                --modes=graph --data.path=data/stack.hdf5 --precision=${MODEL_PRECISION:-tf32} \
                --no-progress --out="$OUT/model-env$i.json" 2>&1 | grep -v robosuite | tail -6
        done ;;
    ddp1)
        # 1-GPU NCCL run through torchrun against the plain trainer (issue 8 without a multi-GPU host)
        timeout "$l" python3 -m hpga_fast.profile ddp --task=stack --network=hpga_u --nprocs=1 \
            --steps=${DDP_STEPS:-300} --device=cuda --backend=triton --data.path=data/stack.hdf5 \
            --work-dir=runs/gpu/ddp --out="$OUT/ddp-gpu-x1.json" 2>&1 \
            | grep -v robosuite | tail -8 ;;
    variants)
        HPGA_AUTOTUNE=1 timeout "$l" python3 -m hpga_fast.profile variants \
            --modules geometric_product,geometric_bilinear --out "$OUT/variants-2.json" \
            > "$OUT/variants-2.log" 2>&1
        python3 scripts/show_variants.py "$OUT/variants-2.json" ;;
    sweep)
        # attention / bilinear / equi-linear variants at the networks' shapes
        # (scripts/kernel_sweep.py); autotuner on, so that its /cfg0 variants differ from the rest
        HPGA_AUTOTUNE=1 timeout "$l" python3 scripts/kernel_sweep.py "$OUT/sweep.json" --budget-s $((l - 20)) \
            ${SWEEP_ARGS:-} 2>&1 | grep -v Warn | cut -c1-200 ;;
    kernels_suite)
        # the equivalence suite at GPU shapes; KSUITE_ARGS picks files / -k (the whole suite
        # takes > 4 min on an H100: split it over calls). Full log in $OUT/kernels-suite.log.
        # with pytest-xdist carried in .whl/, KSUITE_N workers compile the kernels in parallel
        local par=""
        # (more than ~4 workers ran an 80 GB card out of memory: the large cases take up to 8 GB)
        python3 -c "import xdist" 2>/dev/null && par="-n ${KSUITE_N:-4}"
        # the @pytest.mark.gpu cases (multi-GB float64 references) run one at a time afterwards:
        # two of them side by side ran the card out of memory. The log names every case that
        # passed (-v): when the cap stops the run, it still says which ones did (the cut-off
        # log of 2026-12-17 had only dots)
        HPGA_AUTOTUNE=0 timeout "$l" python3 -m pytest ${KSUITE_ARGS:-tests/kernels} -v $par \
            -m "not gpu" -p no:cacheprovider -rf --tb=line 2>&1 | tee "$OUT/kernels-suite.log" \
            | grep -vE " PASSED|^\.+ *(\[|$)" | tail -20
        echo "kernels_suite: $(grep -c " PASSED" "$OUT/kernels-suite.log") passed," \
            "$(grep -cE " (FAILED|ERROR)" "$OUT/kernels-suite.log") failed or errored (log)"
        l=$(left 10)
        [ "$l" -gt 30 ] && HPGA_AUTOTUNE=0 timeout "$l" python3 -m pytest ${KSUITE_ARGS:-tests/kernels} \
            -q -m gpu -p no:cacheprovider -rf --tb=line 2>&1 | tee "$OUT/kernels-suite-gpu.log" \
            | grep -vE "^\.+ *(\[|$)" | tail -10 ;;
    pgatr_ab)
        # the PGATr benchmark row (triton, autotuned) of the working tree, then of the baseline in
        # .old/ (scripts/prepare_baseline.sh COMMIT; carry ".old"), on the same card
        local d v
        for v in new old; do
            d=.; [ $v = old ] && d=.old
            [ -d "$d/kernels" ] || { echo "no $d/kernels (prepare_baseline.sh, carry .old)"; continue; }
            (cd "$d" && mkdir -p /tmp/hpga_$v && ln -sfn "$PWD/kernels" /tmp/hpga_$v/hpga_kernels \
                && PYTHONPATH="$PWD:/tmp/hpga_$v:/tmp/site" HPGA_AUTOTUNE=${PGATR_AUTOTUNE:-1} timeout $(( l / 2 )) \
                python3 -m hpga_fast.profile kernels --backends triton --ops PGATr \
                --out "$OUT/pgatr-$v.json" 2>&1 | grep "^|" | tail -3)
        done ;;
    pgatr_envs)
        # the PGATr row of the working tree under each of PGATR_ENVS (space-separated VAR=VALUE
        # settings, e.g. "HPGA_WGRAD_IMPL=triton HPGA_WGRAD_IMPL=torch"), same card, same call
        local e i=0 n
        n=$(wc -w <<< "${PGATR_ENVS:-}")
        [ "$n" -gt 0 ] || { echo "pgatr_envs: set PGATR_ENVS"; return; }
        local end=$(( $(date +%s) + l )) t r
        # the first run compiles and autotunes every kernel (later ones reuse Triton's cache):
        # each run gets what is left but r s per run still to come (PGATR_MIN_S, default 45,
        # at most l / (n + 1))
        r=$(( l / (n + 1) )); [ "${PGATR_MIN_S:-45}" -lt "$r" ] && r=${PGATR_MIN_S:-45}
        for e in ${PGATR_ENVS}; do
            i=$((i + 1))
            echo "-- $e"
            t=$(( end - $(date +%s) - (n - i) * r ))
            [ "$t" -gt 10 ] || { echo "skip $e: ${t}s left"; continue; }
            env ${e//,/ } HPGA_AUTOTUNE=${PGATR_AUTOTUNE:-1} timeout "$t" python3 -m hpga_fast.profile \
                kernels --backends "${PGATR_BACKENDS:-triton}" --ops PGATr \
                --out "$OUT/pgatr-env$i.json" 2>&1 | grep "^|" | tail -2
        done ;;
    layout_probe)
        # the folded GEMMs of the PGATr row one by one, per kernel variant (baseline wgrad from
        # .old/ when there is one; scripts/gemm_layout_probe.py)
        local oldk=""; [ -f .old/kernels/equi_linear.py ] && oldk="--old .old/kernels/equi_linear.py"
        # (PROBE_ARGS=--configs: every shape-rule config of the two GEMMs instead)
        HPGA_AUTOTUNE=1 timeout "$l" python3 scripts/gemm_layout_probe.py $oldk ${PROBE_ARGS:-} \
            --out "$OUT/gemm-layout.json" 2>&1 | grep -v Warn | cut -c1-140 | tail -${PROBE_LINES:-40} ;;
    host_profile)
        # where the eager PGATr row's host time goes (scripts/host_profile.py, cProfile). Shape
        # rule, not the autotuner, by default (HOST_AUTOTUNE=1 for it): the host path is the
        # same, and re-tuning every kernel in a new process took more than a 40 s cap (H200, 2026-12-15)
        HPGA_AUTOTUNE=${HOST_AUTOTUNE:-0} timeout "$l" python3 scripts/host_profile.py \
            --out "$OUT/host-profile.txt" 2>&1 | grep -v Warn | head -45 ;;
    graph_check)
        # --train.cuda_graph against eager on the same short run: losses alike, export consistent
        # (GCHECK_EAGER=0: the captured run only, gated on its export check)
        gs="false true"; [ "${GCHECK_EAGER:-1}" = 0 ] && gs=true
        for g in $gs; do
            timeout "$(left 10)" python3 -m hpga_fast.train --preset=lift_hpga_u --backend=triton \
                --device=cuda --train.epochs=4 --train.log_every=34 --train.progress=false \
                --train.tensorboard=false --eval.after_training=false --train.cuda_graph=$g \
                --out_dir=runs/gpu/gcheck_$g --overwrite --data.path=data/lift.hdf5 2>&1 \
                | grep -E "epoch [0-9]+/|Error|error" | tail -5
            python3 scripts/check_export.py runs/gpu/gcheck_$g/export data/lift.hdf5 2>&1 \
                | grep check_export | tee runs/gpu/gcheck_$g.txt
        done
        # the main training uses --train.cuda_graph only if the captured run trained and exported
        # a model that scores the same under the reference ops
        if grep -q "(ok)" runs/gpu/gcheck_true.txt 2>/dev/null; then GRAPH_OK=1; else
            GRAPH_OK=0; echo "graph_check failed: training without --train.cuda_graph"; fi ;;
    *) echo "unknown extra $x" ;;
    esac
}
train_one() {
    # train TASK NET into runs/gpu/TASK_NET; MAIN=1 copies the export to $OUT, otherwise only the
    # small files (the export stays for `fetch TASK NET final` while the machine is warm)
    local task=$1 net=$2 main=$3 run=runs/gpu/${1}_${2} backend=triton every
    case $net in unet|transformer) backend=auto;; esac
    case $task in lift) every=20;; *) every=10;; esac  # intermediate exports (convergence)
    local l; l=$(left "${RESERVE_S:-30}")
    [ "$l" -gt 60 ] || { echo "skip training $task $net: ${l}s left"; return; }
    echo "== train $task $net (${l}s left)"
    local args=$TRAIN_ARGS
    for try in 1 2; do
        timeout "$l" python3 -m hpga_fast.train --preset="${task}_${net}" \
            --backend=$backend --out_dir="$run" --overwrite --device=cuda --eval.after_training=false \
            --train.progress=false --train.log_every=500 --train.export_dtype=bfloat16 \
            --train.checkpoint_every=10 --train.export_every=$every --data.path="data/${task}.hdf5" \
            $args 2>&1 | grep -v robosuite | grep -E "epoch [0-9]+/|summary|Error|error|wall" \
            | tail -8
        # a captured step that fails does so within the first steps: then train eager instead
        if [ -f "$run/summary.json" ] || [ -f "$run/checkpoint.pt" ] \
            || [[ "$args" != *cuda_graph=true* ]]; then break; fi
        args=${args//--train.cuda_graph=true/}; l=$(left "${RESERVE_S:-30}")
        [ "$l" -gt 60 ] || break
        echo "training with --train.cuda_graph=true failed: again eager (${l}s left)"
        rm -rf "$run"; TRAIN_ARGS=$args  # the later trainings too
    done
    if [ ! -f "$run/summary.json" ] && [ -f "$run/checkpoint.pt" ]; then
        echo "training did not finish: exporting the last checkpoint"
        python3 -c "from hpga_fast.train import export_checkpoint; export_checkpoint('$run/checkpoint.pt')"
    fi
    local dst="$OUT/${task}_${net}"
    mkdir -p "$dst"
    cp "$run"/metrics.jsonl "$run"/intervals.jsonl "$run"/summary.json "$run"/config.yaml "$dst/" 2>/dev/null
    if [ "$main" = 1 ]; then cp "$run"/export/* "$dst/"; else cp "$run"/export/config.json "$dst/" 2>/dev/null; fi
    if [ "$backend" = triton ] && [ -f "$run/export/config.json" ]; then
        # the trained weights must score the same under the reference ops (catches kernel/cache bugs)
        timeout 120 python3 scripts/check_export.py "$run/export" "data/${task}.hdf5" 2>&1 \
            | grep check_export | tee "$dst/check_export.txt"
    fi
}
GRAPH_OK=1
mkdir -p runs/gpu
for x in ${PRE:-}; do extra "$x"; done  # measurements wanted before the training
TRAIN_ARGS=${TRAIN_ARGS:-}
[ "$GRAPH_OK" = 1 ] || TRAIN_ARGS=${TRAIN_ARGS//--train.cuda_graph=true/}
train_one "$task" "$net" 1
for tn in ${ALSO:-}; do train_one "${tn%%:*}" "${tn##*:}" 0; done  # ALSO="stack:unet ..."
echo "training part took $(( $(date +%s) - t0 )) s"
for x in "$@"; do extra "$x"; done
echo "call took $(( $(date +%s) - t0 )) s"
