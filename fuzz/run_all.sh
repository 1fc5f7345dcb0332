#!/bin/sh
# Fuzz every reader in turn at low priority: fuzz/run_all.sh [RUNS] [SECONDS_PER_READER] [READERS...]
# Seeds are written to $FUZZ_WORK/corpus (default /tmp/img-fuzz); findings and stats.json go
# to fuzz/findings/<reader>/.
set -eu
cd "$(dirname "$0")/.."
RUNS=${1:-100000}; SECS=${2:-900}; shift 2 2>/dev/null || shift $#
READERS=${*:-bag db3 mcap depthai r3d stray ply pcd xyz obj}
WORK=${FUZZ_WORK:-/tmp/img-fuzz}
PY=${PYTHON:-python}
[ -d "$WORK/corpus" ] || PYTHONPATH=$PWD "$PY" fuzz/seeds.py "$WORK/corpus"
for r in $READERS; do
    mkdir -p fuzz/findings/$r
    PYTHONPATH=$PWD nice -n 19 "$PY" -m fuzz.run "$r" "$WORK/corpus/$r" -max_len=40000 \
        -runs="$RUNS" -max_total_time="$SECS" -print_final_stats=1 \
        > fuzz/findings/$r/log 2>&1 || echo "$r: exit $?" >> fuzz/findings/$r/log
    tail -n 3 fuzz/findings/$r/log
done
