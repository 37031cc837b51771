#!/usr/bin/env bash
# Put the source tree of COMMIT in .old/ (git-ignored through .git/info/exclude), with today's
# profiler, so that one GPU call can time the baseline and the working tree on the same card:
#   scripts/prepare_baseline.sh 26562ab   # then carry ".old" and run gpu_call.sh's pgatr_ab extra
set -eu
commit=${1:?usage: scripts/prepare_baseline.sh COMMIT}
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
git rev-parse --verify -q "$commit^{commit}" > /dev/null || { echo "no commit $commit"; exit 1; }
exclude=$(git rev-parse --git-path info/exclude)
mkdir -p "$(dirname "$exclude")"
grep -qx "/.old/" "$exclude" 2>/dev/null || echo "/.old/" >> "$exclude"
tmp=$(mktemp -d)
git archive "$commit" hpga_fast kernels scripts | tar x -C "$tmp"
# the profiler of the working tree (its PGATr row is what is compared), over the old kernels
rm -rf "$tmp/hpga_fast/profile"
cp -r hpga_fast/profile hpga_fast/atomic.py "$tmp/hpga_fast/"
echo "$commit" > "$tmp/BASELINE"
rm -rf .old && mv "$tmp" .old
echo "baseline $commit in .old/ ($(du -sh .old | cut -f1))"
