#!/bin/bash
# GPU env-steps/s table (issue 4) and policy_step latency rows (issue 5) in one device call.
# ROWS: bench_latency.py rows (the memoryless B=1 baseline first, so ratios come from this card).
set -o pipefail
T0=$(date +%s)
TOTAL=${TOTAL:-570}
PY=${PY:-python3}
# default: the online-retrieval rows against their dense twins (the env table and issue 5's rows
# were measured in session 6; ENV_S=150 ROWS=... re-runs them)
ROWS=${ROWS:-online}
ENV_S=${ENV_S:-0}
. "$(dirname "$0")/prelude.sh"   # wheels, PYTHONPATH, $OUT/gpu.txt
cat $OUT/gpu.txt
if [ "$ENV_S" -gt 0 ]; then
  timeout $ENV_S $PY scripts/bench_envs.py --batches 16 64 256 1024 --out $OUT/bench_envs_gpu.json \
    2>&1 | grep -v "^W0000\|warp" | tee $OUT/bench_envs.log
fi
LEFT=$(( TOTAL - 10 - ($(date +%s) - T0) ))
echo "latency budget $LEFT s"
timeout $LEFT $PY scripts/bench_latency.py --config pi05_libero --rows $ROWS --no-split --calls ${CALLS:-20} \
  --out-dir $OUT/latency ${LAT_EXTRA:-} 2>&1 | grep -v "^W0000" | tee $OUT/latency.log
echo "done after $(( $(date +%s) - T0 )) s"
