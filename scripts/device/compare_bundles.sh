#!/bin/bash
# Evaluate several policy bundles on the same seeded scenes, one GPU call (see README.md):
# memoryless and TempoFit on every task, packed (both variants as rows of one batch per task),
# each bundle time-boxed to its share of TOTAL; results_partial.json after every task, and
# $OUT/cmp.tar rewritten after every bundle.
set -o pipefail
T0=$(date +%s)
POLICIES=${POLICIES:-".devrun/pi05_small tempofit_jax/assets/pi05_small"}
EPISODES=${EPISODES:-64}
BATCH=${BATCH:-128}
TOTAL=${TOTAL:-540}
EVAL_ARGS=${EVAL_ARGS:-}
PY=${PY:-python3}
. "$(dirname "$0")/prelude.sh"   # wheels, PYTHONPATH, $OUT/gpu.txt
mkdir -p /tmp/cmp
N=$(echo $POLICIES | wc -w); I=0
for P in $POLICIES; do
  I=$(( I + 1 ))
  LEFT=$(( (TOTAL - 10 - ($(date +%s) - T0)) / (N - I + 1) ))   # an equal share of what is left
  NAME=$(echo $P | tr '/.' '__')
  echo "== $P: $LEFT s"
  timeout $LEFT $PY scripts/evaluate.py --policy $P --out-dir /tmp/cmp/$NAME --variants memoryless tempofit \
    --episodes $EPISODES --batch $BATCH --compile-workers 16 --compile-cache /tmp/jax_cache --no-progress $EVAL_ARGS \
    2>&1 | grep -v "^W0000\|warp" | tee /tmp/cmp/$NAME.log | tail -25
  echo "$P took $(( $(date +%s) - T0 )) s from the start"
  ( cd /tmp && tar -cf $OUT/cmp.tar.part cmp && mv $OUT/cmp.tar.part $OUT/cmp.tar )   # after every bundle: a call
done                                                     # cut off at its limit still returns the finished ones
echo "done after $(( $(date +%s) - T0 )) s"
