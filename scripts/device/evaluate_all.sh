#!/bin/bash
# GPU env benchmark, then every variant + frame stacking + the search on the bundled policy (see README.md).
set -o pipefail
T0=$(date +%s)
POLICY=${POLICY:-.devrun/pi05_small}
EPISODES=${EPISODES:-32}
SEARCH_S=${SEARCH_S:-200}   # seconds kept for the search
TOTAL=${TOTAL:-570}
EVAL_ARGS=${EVAL_ARGS:-}    # passed to both evaluate.py calls, e.g. "--max-steps-scale 2"
# TABLE=0 skips the Table IV call, leaving the whole budget to the search
PY=${PY:-python3}
. "$(dirname "$0")/prelude.sh"   # wheels, PYTHONPATH, $OUT/gpu.txt
mkdir -p /tmp/eval
pack() { ( cd /tmp && tar -cf $OUT/eval.tar.part eval && mv $OUT/eval.tar.part $OUT/eval.tar ); }  # after every
# part: a call cut off at its limit still returns what it finished
[ "${BENCH_ENVS:-1}" = 1 ] && timeout 100 $PY scripts/bench_envs.py --out /tmp/eval/bench_envs_gpu.json \
  2>&1 | grep -v "^W0000\|warp" | tee /tmp/eval/bench_envs.log
# Table IV + frame stacking + the long-span row (session 16/17's best) first (results written
# after each task), then the search (layers, the load side, β, then every C x write stride), gated: a stage
# moves only on paired evidence (session 18: ungated, 12 validation scenes chose noise); the
# ungated choice can be recomputed from search.json (every trial's per-episode scores)
LEFT=$(( TOTAL - 15 - SEARCH_S - ($(date +%s) - T0) ))
echo "table budget $LEFT s"
[ "${TABLE:-1}" = 1 ] && timeout $LEFT $PY scripts/evaluate.py --policy $POLICY --out-dir /tmp/eval/table4 --variants all \
  --custom span256:capacity=32,write_every=4 --episodes $EPISODES --batch 128 --compile-workers 16 --gif --no-progress $EVAL_ARGS 2>&1 | grep -v "^W0000\|warp" \
  | tee /tmp/eval/table4.log
pack
LEFT=$(( TOTAL - 15 - ($(date +%s) - T0) ))
echo "search budget $LEFT s"
[ $LEFT -gt 60 ] && timeout $LEFT $PY scripts/evaluate.py --policy $POLICY --out-dir /tmp/eval/search \
  --variants memoryless tempofit --search --search-gate 0.1 --episodes $EPISODES --batch 128 --compile-workers 16 --no-progress $EVAL_ARGS \
  2>&1 | grep -v "^W0000\|warp" | tee /tmp/eval/search.log
pack
echo "done after $(( $(date +%s) - T0 )) s"
