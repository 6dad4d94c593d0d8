#!/usr/bin/env bash
# Rewrites the committed study summaries in results/ from the sweep folders
# under runs/sweeps/ (which are not committed) and the runs kept by earlier
# sessions: `fgrl report results/STUDY/report/runs SWEEP --out
# results/STUDY/report --keep-runs` for every study whose sweep folder exists
# here. A run in both is taken where it went furthest, so the seeds of
# several sessions (machines that do not outlive a session) join one table;
# report/runs holds each run's config.toml, metrics.csv and run.json only.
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
    [probe-b6-population]=results/clustering/probe-b6-population
    [probe-b6-full-cov]=results/clustering/probe-b6-full-cov
    [probe-b6-isotropic]=results/clustering/probe-b6-isotropic
    [probe-isotropic-fds]=results/clustering/probe-isotropic-fds
    [probe-fds-init]=results/clustering/probe-fds-init
    [probe-fds-intrinsic]=results/clustering/probe-fds-intrinsic
    [probe-fds-sigma]=results/clustering/probe-fds-sigma
    [probe-fds-sigma01]=results/clustering/probe-fds-sigma01
    [probe-fds-onestep-sigma01]=results/clustering/probe-fds-onestep-sigma01
    [fds-sigma05]=results/clustering/fds-sigma05
    [fds-sigma05-n40]=results/clustering/fds-sigma05-n40
    [mujoco-fgnn]=results/mujoco/fgnn
    [walker-comparison]=results/mujoco/walker-comparison
    [probe-walker-reward]=results/mujoco/probe-walker-reward
    [probe-walker-small-sigma]=results/mujoco/probe-walker-small-sigma
    [probe-walker-optimizer]=results/mujoco/probe-walker-optimizer
    [probe-walker-initial-mean]=results/mujoco/probe-walker-initial-mean
    [probe-walker-rounds]=results/mujoco/probe-walker-rounds
    [probe-humanoid-plateau]=results/mujoco/probe-humanoid-plateau
    [probe-velocity-scale]=results/mujoco/probe-velocity-scale
    [humanoid-vel]=results/mujoco/humanoid-vel
    [probe-goal-following]=results/mujoco/probe-goal-following
    [probe-humanoid-second-plateau]=results/mujoco/probe-humanoid-second-plateau
    [probe-walker-symmetry]=results/mujoco/probe-walker-symmetry
    [probe-walker-subordinate]=results/mujoco/probe-walker-subordinate
    [probe-walker-goal-columns]=results/mujoco/probe-walker-goal-columns
    [probe-cheetah-goal-columns]=results/mujoco/probe-cheetah-goal-columns
    [probe-cheetah-goal-scale]=results/mujoco/probe-cheetah-goal-scale
    [probe-n10-budget]=results/clustering/probe-n10-budget
    [probe-b6-episodes]=results/clustering/probe-b6-episodes
    [probe-b4-budget]=results/clustering/probe-b4-budget
    [probe-b6-fds-budget]=results/clustering/probe-b6-fds-budget
    [probe-n40-budget]=results/clustering/probe-n40-budget
    [probe-b6-restarts]=results/clustering/probe-b6-restarts
    [probe-b6-intrinsic-scale]=results/clustering/probe-b6-intrinsic-scale
    [probe-b4-restarts]=results/clustering/probe-b4-restarts
    [walker-comparison-budget]=results/mujoco/walker-comparison-budget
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
    sources=()
    [ -f "$out/report/runs/index.json" ] && sources+=("$out/report/runs")
    sources+=("$sweep")
    mkdir -p "$out"
    "$fgrl" report "${sources[@]}" --out "$out/report" --keep-runs | tail -n 1
    cp "$out/report/runs/index.csv" "$out/index.csv"
done
