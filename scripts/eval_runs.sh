#!/usr/bin/env bash
# CPU evaluation of GPU-trained runs fetched into RUN_DIR (export/ and export_epochE/ folders):
# DDPM-20 on every export (the convergence curve: ddpm20-epochE.json, ddpm20-final.json), then the
# preset's sampler (DDPM-100) on the final export (eval.json). Existing result files are kept, so
# the script can be re-run as more exports arrive.
#   [ROLLOUTS=50] [FINAL=1] scripts/eval_runs.sh RUN_DIR...
set -eu
rollouts=${ROLLOUTS:-50}
ev() {  # ev EXPORT OUT [extra eval flags]
    local ex=$1 out=$2; shift 2
    [ -f "$out" ] && { echo "keep $out"; return; }
    echo "== $out"
    python -m hpga_fast.eval --checkpoint="$ex" --rollouts="$rollouts" --workers=2 "$@" \
        --out="$out" 2>&1 | grep -v robosuite | tail -2
}
for run in "$@"; do
    for ex in "$run"/export_epoch*; do
        [ -d "$ex" ] && ev "$ex" "$run/ddpm20-epoch${ex##*export_epoch}.json" --sampler=ddpm --steps=20
    done
    [ -d "$run/export" ] && ev "$run/export" "$run/ddpm20-final.json" --sampler=ddpm --steps=20
done
if [ "${FINAL:-1}" = 1 ]; then
    for run in "$@"; do [ -d "$run/export" ] && ev "$run/export" "$run/eval.json"; done
fi
