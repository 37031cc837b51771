#!/usr/bin/env bash
# Remaining kernel measurements of issue 3 in one call (~8 min): the compile comparison and
# CUDA-graph timings for the geometric product and the whole PGATr, the variants not yet timed,
# then the full equivalence suite at real shapes (slowest, last).
source "$(dirname "$0")/gpu_env.sh"
timeout 200 python3 -m hpga_fast.profile kernels --backends reference,triton,compile \
    --ops PGATr,geometric_product --partial "$OUT/partial.json" --out "$OUT/kernels-gp-pgatr.json" \
    --no-readme 2>&1 | grep "^|"
timeout 100 python3 -m hpga_fast.profile variants --modules geometric_product,geometric_bilinear \
    --out "$OUT/variants-2.json" > "$OUT/variants-2.log" 2>&1
python3 scripts/show_variants.py "$OUT/variants-2.json"
HPGA_AUTOTUNE=0 timeout 160 python3 -m pytest tests/kernels -q -p no:cacheprovider -x 2>&1 | tail -15
