#!/usr/bin/env bash
# Run one command on an offline GPU host (no package index) from a copy of this tree:
#   bash scripts/offline_host.sh COMMAND [ARGS...]
# It makes hpga_fast and hpga_kernels importable from the tree without a build step, unpacks the
# simulator bundle .simbundle/sim-py312.tgz (made by shared/tools/sim_bundle.sh) and any wheels
# in .whl/ when they are there, prints the card and versions, and runs COMMAND. What COMMAND
# writes is its own business (scripts/gpu_cells.py packs its results into one tar).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
mkdir -p /tmp/hpga_path
ln -sfn "$root/kernels" /tmp/hpga_path/hpga_kernels
export PYTHONPATH="$root:/tmp/hpga_path${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1 NUMBA_CACHE_DIR=/tmp/numba-cache MUJOCO_GL=${MUJOCO_GL:-egl}
if [ -f "$root/.simbundle/sim-py312.tgz" ]; then
    mkdir -p /tmp/sim && tar xzf "$root/.simbundle/sim-py312.tgz" -C /tmp/sim
    export PYTHONPATH="$PYTHONPATH:/tmp/sim"
fi
if compgen -G "$root/.whl/*.whl" > /dev/null; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target /tmp/site "$root"/.whl/*.whl
    export PYTHONPATH="/tmp/site:$PYTHONPATH"
fi
python3 -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__,
torch.cuda.get_device_name() if torch.cuda.is_available() else 'no GPU')"
cd "$root"
exec "$@"
