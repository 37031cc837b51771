#!/usr/bin/env bash
# One GPU call: kernel-equivalence suite at real shapes, variant timings, then the per-op table.
source "$(dirname "$0")/gpu_env.sh"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
timeout "${PYTEST_S:-200}" python3 -m pytest tests/kernels -q -p no:cacheprovider -x 2>&1 | tee "$OUT/pytest.log" | tail -25
timeout "${VARIANTS_S:-150}" python3 -m hpga_fast.profile variants --out "$OUT/variants.json" > "$OUT/variants.log" 2>&1
python3 - "$OUT/variants.json" <<'PY' || tail -20 "$OUT/variants.log"
import json, sys
r = json.load(open(sys.argv[1]))
for x in r["rows"]:
    print(f"{x['module'][7:]:20s} {x['variant']:38s} {x['shape']:18s} "
          f"{x.get('fwd_ms', float('nan')):8.3f} {x.get('fwd_bwd_ms', float('nan')):8.3f} "
          f"{x.get('fwd_gbs', 0):7.0f} {x.get('error', '')[:60]}")
PY
timeout "${KERNELS_S:-200}" python3 -m hpga_fast.profile kernels --backends "${BACKENDS:-reference,triton}" --out "$OUT/kernels.json" 2>&1 | tail -45
