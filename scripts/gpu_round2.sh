#!/usr/bin/env bash
# One GPU call: full kernel-equivalence suite at real shapes, variant timings, per-op table for
# reference/triton, and compile for the geometric product and the whole PGATr.
source "$(dirname "$0")/gpu_env.sh"
timeout "${PYTEST_S:-170}" python3 -m pytest tests/kernels -q -p no:cacheprovider --maxfail=25 2>&1 | tee "$OUT/pytest.log" | tail -30
timeout "${VARIANTS_S:-120}" python3 -m hpga_fast.profile variants --modules "${VARIANTS:-attention,gated_gelu,geometric_product,geometric_bilinear,equi_linear}" --out "$OUT/variants.json" > "$OUT/variants.log" 2>&1
python3 scripts/show_variants.py "$OUT/variants.json" || tail -5 "$OUT/variants.log"
timeout "${KERNELS_S:-150}" python3 -m hpga_fast.profile kernels --backends reference,triton --out "$OUT/kernels.json" 2>&1 | tail -48
timeout "${COMPILE_S:-150}" python3 -m hpga_fast.profile kernels --backends compile --ops geometric_product,PGATr --out "$OUT/kernels-compile.json" 2>&1 | tail -12
