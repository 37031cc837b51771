#!/usr/bin/env bash
# Run one command on an offline GPU host (no package index) from a copy of this tree:
#   bash scripts/offline_host.sh COMMAND [ARGS...]
# It makes hpga_fast and hpga_kernels importable from the tree without a build step, unpacks the
# simulator bundle .simbundle/sim-py312.tgz (made by shared/tools/sim_bundle.sh) and any wheels
# in .whl/ when they are there, prints the card and versions, and runs COMMAND. What COMMAND
# writes is its own business (python -m hpga_fast.experiment --pack=FILE.tar packs its results
# into one tar). `bash scripts/offline_host.sh --help` prints this.
# MUJOCO_GL is not set here: the tools bind no OpenGL unless a video is asked for, then EGL on
# a GPU host (hpga_fast/envs/gl.py); set it only to choose the renderer yourself.
set -euo pipefail
if [ $# -eq 0 ] || [ "$1" = "--help" ] || [ "$1" = "-h" ]; then
    sed -n '2,/^set -euo/p' "${BASH_SOURCE[0]}" | sed '$d' | sed 's/^# \{0,1\}//'
    [ $# -eq 0 ] && { echo "offline_host.sh: a COMMAND is required" >&2; exit 2; }
    exit 0
fi
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
tmp="${TMPDIR:-/tmp}"  # the bundle, the wheels and the import links go here
mkdir -p "$tmp/hpga_path"
ln -sfn "$root/kernels" "$tmp/hpga_path"/hpga_kernels
export PYTHONPATH="$root:$tmp/hpga_path${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1 NUMBA_CACHE_DIR="$tmp/numba-cache"
# Several copies may start at once (cells side by side): the first unpacks under a lock into a
# fresh folder and renames it into place; the others wait, then find it done.
unpack_once() {  # unpack_once DEST STAMP COMMAND... : run COMMAND into DEST.tmp once per STAMP
    local dest="$1" stamp="$2"; shift 2
    (
        flock 9
        if [ "$(cat "$dest/.unpacked" 2>/dev/null)" != "$stamp" ]; then
            rm -rf "$dest.tmp" && mkdir -p "$dest.tmp"
            "$@" "$dest.tmp"
            echo "$stamp" > "$dest.tmp/.unpacked"
            rm -rf "$dest" && mv "$dest.tmp" "$dest"
        fi
    ) 9> "$dest.lock"
}
untar_into() { tar xzf "$1" -C "$2"; }
pip_into() { python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir \
    --target "${@: -1}" "${@:1:$#-1}"; }
bundle="$root/.simbundle/sim-py312.tgz"
if [ -f "$bundle" ]; then
    unpack_once "$tmp/sim" "$(stat -c %s-%Y "$bundle")" untar_into "$bundle"
    export PYTHONPATH="$PYTHONPATH:$tmp/sim"
fi
if compgen -G "$root/.whl/*.whl" > /dev/null; then
    unpack_once "$tmp/site" "$(stat -c %n-%s-%Y "$root"/.whl/*.whl | md5sum | cut -c1-32)" \
        pip_into "$root"/.whl/*.whl
    export PYTHONPATH="$tmp/site:$PYTHONPATH"
fi
python3 -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__,
torch.cuda.get_device_name() if torch.cuda.is_available() else 'no GPU')"
cd "$root"
exec "$@"
