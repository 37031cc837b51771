# Source on the GPU host (no package registry there): makes hpga_fast and hpga_kernels importable
# from the source tree without a build step, and prints the card and versions.
set -u
_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
mkdir -p /tmp/hpga_path
ln -sfn "$_root/kernels" /tmp/hpga_path/hpga_kernels
export PYTHONPATH="$_root:/tmp/hpga_path${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1
export NUMBA_CACHE_DIR=/tmp/numba-cache
# wheels carried in .whl/ (e.g. pytest-xdist for the kernels suite): installed into /tmp/site
if compgen -G "$_root/.whl/*.whl" > /dev/null; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target /tmp/site "$_root"/.whl/*.whl && export PYTHONPATH="/tmp/site:$PYTHONPATH"
fi
python3 -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__, torch.cuda.get_device_name())"
