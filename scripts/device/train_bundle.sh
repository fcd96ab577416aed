#!/bin/bash
# Train pi05_small on the GPU within TOTAL seconds and return the policy bundle (see README.md).
set -o pipefail
T0=$(date +%s)
TOTAL=${TOTAL:-570}
RUN=${RUN:-/tmp/run/pi05_small}
STEPS=${STEPS:-$(( (TOTAL - 160) * 18 ))}   # ~19 steps/s measured; demos + compile ~130 s
PY=${PY:-python3}
. "$(dirname "$0")/prelude.sh"   # wheels, PYTHONPATH, $OUT/gpu.txt
$PY -c "import jax, flax, orbax.checkpoint as o; print(jax.__version__, flax.__version__, o.__version__, jax.devices())" | tee -a $OUT/gpu.txt
echo "budget $TOTAL s, $STEPS steps"
$PY scripts/train.py --train.out-dir $RUN --train.steps $STEPS --train.batch-size ${BATCH:-128} \
  --train.save-every 100000 --train.log-every 50 --train.data.episodes-per-task 64 --train.data.envs-per-batch 64 \
  --job-budget-s $(( TOTAL - 25 )) $EXTRA --no-progress 2>&1 | grep -v "^W0000\|warp" | tee $OUT/train.log
echo "train job took $(( $(date +%s) - T0 )) s" | tee -a $OUT/train.log
if [ ! -d $RUN/params ]; then  # export failed: return the EMA params of the last checkpoint
RUN=$RUN STEPS=$STEPS $PY - <<'EOPY' 2>&1 | tail -3
import os, jax, numpy as np, ml_dtypes
from tempofit_jax.train import checkpoint as ckpt
from tempofit_jax.train.configs import TrainConfig, get_config
from tempofit_jax.train.optim import make_optimizer
from tempofit_jax.train.state import init_train_state
from tempofit_jax.models import pi0
from tempofit_jax.convert.tree import as_flat
import json
from tempofit_jax.train.optim import OptimConfig
tc = json.load(open(os.environ["RUN"] + "/train_config.json"))
tx = make_optimizer(OptimConfig(**tc["optim"]), tc["steps"])
like = init_train_state(pi0.init_params(get_config(tc["model"]), jax.random.key(0)), tx)
st = ckpt.restore_latest(ckpt.checkpoint_manager(os.environ["RUN"]), like)
flat = {k: np.asarray(v).astype(ml_dtypes.bfloat16).view(np.uint16) for k, v in as_flat(jax.device_get(st.ema_params)).items()}
np.savez(os.environ["OUT"] + "/ema_bf16_uint16.npz", step=int(st.step), **flat)
print("fallback: saved EMA params at step", int(st.step))
EOPY
fi
( cd $(dirname $RUN) && tar --exclude=checkpoints -cf $OUT/pi05_small.tar $(basename $RUN) )
echo "done after $(( $(date +%s) - T0 )) s"
