#!/usr/bin/env bash
# Checks that a change leaves the figures as they were: runs 3-generation
# trainings (clustering with each model, Walker, launched clustering and Walker)
# with two fgrl binaries and compares metrics.csv (time columns aside) and
# best.json byte for byte. Exit 1 when any differs.
#
#   scripts/same-figures.sh OLD_FGRL NEW_FGRL [WORK_DIR]
set -u
[ $# -ge 2 ] || { echo "usage: $0 OLD_FGRL NEW_FGRL [WORK_DIR]" >&2; exit 2; }
old=$1; new=$2; work=${3:-$(mktemp -d)}
cd "$(dirname "$0")/.."
mkdir -p "$work"
strip() {
    python3 -c "
import csv, sys
rows = list(csv.reader(open(sys.argv[1])))
drop = {i for i, h in enumerate(rows[0]) if h.endswith('_seconds')}
for r in rows:
    print(','.join(v for i, v in enumerate(r) if i not in drop))" "$1"
}
fail=0
for c in clustering/fgnn clustering/fds clustering/gnn clustering/ds clustering/mlp walker launch/clustering-fgnn launch/walker-fgnn; do
    n=${c//\//-}
    for side in old new; do
        exe=${!side}
        cmd=train
        [[ $c == launch/* ]] && cmd=launch
        rm -rf "$work/$n-$side"
        "$exe" $cmd "configs/$c.toml" --set run.generations=3 --out "$work/$n-$side" --quiet \
            >"$work/$n-$side.log" 2>&1
    done
    if [ -s "$work/$n-old/metrics.csv" ] \
        && diff <(strip "$work/$n-old/metrics.csv") <(strip "$work/$n-new/metrics.csv") >/dev/null \
        && cmp -s "$work/$n-old/best.json" "$work/$n-new/best.json"; then
        echo "$c: identical ($(($(wc -l <"$work/$n-old/metrics.csv") - 1)) generations)"
    else
        echo "$c: DIFFERENT (see $work/$n-old and $work/$n-new)"
        fail=1
    fi
done
exit $fail
