#!/usr/bin/env bash
# Rewrites the committed study summaries in results/ from the sweep folders
# under runs/sweeps/ (which are not committed): `fgrl report SWEEP --out
# results/STUDY/report` for every study whose sweep folder exists here.
# The READMEs in results/ are written by hand from these tables.
#
#   scripts/results.sh            # all studies found
#   scripts/results.sh clustering-n10 mujoco-fgnn
set -euo pipefail
cd "$(dirname "$0")/.."
fgrl=${FGRL:-target/release/fgrl}
[ -x "$fgrl" ] || cargo build --release --bin fgrl
# sweep name -> results folder
declare -A dest=(
    [clustering-n10]=results/clustering/n10
    [clustering-n40]=results/clustering/n40
    [probe-fds-cut]=results/clustering/probe-fds-cut
    [mujoco-fgnn]=results/mujoco/fgnn
    [walker-comparison]=results/mujoco/walker-comparison
    [probe-walker-reward]=results/mujoco/probe-walker-reward
    [probe-walker-small-sigma]=results/mujoco/probe-walker-small-sigma
    [probe-walker-optimizer]=results/mujoco/probe-walker-optimizer
)
names=("$@")
[ ${#names[@]} -gt 0 ] || names=("${!dest[@]}")
for name in "${names[@]}"; do
    out=${dest[$name]:-}
    [ -n "$out" ] || { echo "results: unknown study $name" >&2; exit 2; }
    sweep=runs/sweeps/$name
    if [ ! -f "$sweep/index.json" ]; then
        echo "results: $sweep not here, $out left as it is"
        continue
    fi
    mkdir -p "$out"
    "$fgrl" report "$sweep" --out "$out/report" | tail -n 1
    cp "$sweep/index.csv" "$out/index.csv"
done
