#!/bin/bash
# Train-step throughput on the GPU (scripts/bench_train.py): compute dtype × batch, compile time,
# XLA temp memory. BATCHES / DTYPES / STEPS choose the rows (≈ 60 s of compile each on an H100).
set -o pipefail
T0=$(date +%s)
PY=${PY:-python3}
. "$(dirname "$0")/prelude.sh"   # wheels, PYTHONPATH, $OUT/gpu.txt
cat $OUT/gpu.txt
timeout ${LIMIT:-540} $PY scripts/bench_train.py --batches ${BATCHES:-128 256} --dtypes ${DTYPES:-float32 bfloat16} \
  --steps ${STEPS:-50} --out-dir $OUT/bench_train 2>&1 | grep -v "^W0000\|warp" | tee $OUT/bench_train.log
echo "done after $(( $(date +%s) - T0 )) s"
