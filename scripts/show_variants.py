"""Print a compact table of a `python -m hpga_fast.profile variants` JSON file."""

import json
import sys

rows = json.load(open(sys.argv[1]))["rows"]
for x in rows:
    print(
        f"{x['module'].removeprefix('_bench_'):18s} {x['variant']:40s} {x['shape']:18s} "
        f"{x.get('fwd_ms', float('nan')):8.3f} {x.get('fwd_bwd_ms', float('nan')):8.3f} "
        f"{x.get('fwd_gbs', 0):6.0f} {x.get('error', '')[:50]}"
    )
