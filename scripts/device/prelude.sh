# Sourced by every script in this folder, after it has set PY: installs the carried wheels
# (.whl/, see README.md) unless NO_INSTALL=1, puts them and the checkout on PYTHONPATH, and
# writes the card's name, memory and driver to $OUT/gpu.txt.
if [ "${NO_INSTALL:-0}" = 0 ]; then
  $PY -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl/*.whl || exit 1
fi
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 TF_CPP_MIN_LOG_LEVEL=2
(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > $OUT/gpu.txt) 2>/dev/null
