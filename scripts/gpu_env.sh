# Source on the GPU host (no package registry there): makes hpga_fast and hpga_kernels importable
# from the source tree without a build step, and prints the card and versions.
set -u
_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
mkdir -p /tmp/hpga_path
ln -sfn "$_root/kernels" /tmp/hpga_path/hpga_kernels
export PYTHONPATH="$_root:/tmp/hpga_path${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1
export NUMBA_CACHE_DIR=/tmp/numba-cache
python3 -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__, torch.cuda.get_device_name())"
