#!/usr/bin/env bash
# Does FGNN at (6, 10) solve with a larger generation budget? The n10 sweep
# stops every cell at 600 generations; the paper ran up to about 10^4. This
# continues the four FGNN (6, 10) cells of runs/sweeps/clustering-n10 (run
# `fgrl sweep experiments/clustering/n10.toml --only 'fgnn-beta6-*'` first)
# to GENERATIONS (default 2000), each from a copy of its run folder, with
# `fgrl resume --generations`: each continues its cell's CMA-ES state where
# the 600-generation run ended, so its first 600 generations are the n10
# table's. Resumable: run it again to continue.
# Then: fgrl report runs/probe-b6-budget/*/ --out results/clustering/probe-b6-budget/report --keep-runs
#
#   experiments/clustering/probe-b6-budget.sh [GENERATIONS] [PARALLEL]
set -euo pipefail
cd "$(dirname "$0")/../.."
generations=${1:-2000}
parallel=${2:-2}
fgrl=${FGRL:-target/release/fgrl}
out=runs/probe-b6-budget
mkdir -p "$out"
for s in 1 2 3 4; do
    src=runs/sweeps/clustering-n10/fgnn-beta6-s$s
    dst=$out/fgnn-beta6-s$s
    if [ ! -d "$dst" ]; then
        [ -f "$src/checkpoint.msgpack" ] || { echo "probe: $src has no checkpoint; run the n10 cell first" >&2; exit 2; }
        cp -r "$src" "$dst"
    fi
done
printf '%s\n' "$out"/fgnn-beta6-s{1,2,3,4} |
    xargs -P "$parallel" -I{} "$fgrl" resume {} --generations "$generations" --quiet
