# Sourced by every script in this folder, after it has set PY: installs the carried wheels
# (.whl/, see README.md) unless NO_INSTALL=1, puts them and the checkout on PYTHONPATH, and
# writes the card's name, memory and driver to $OUT/gpu.txt.
if [ "${NO_INSTALL:-0}" = 0 ]; then
  $PY -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl/*.whl || exit 1
fi
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 TF_CPP_MIN_LOG_LEVEL=2
(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > $OUT/gpu.txt) 2>/dev/null
# pack_out: call it last in a command. The device returns at most 8 files from $OUT, each named
# in [A-Za-z0-9._-] and at most two folders down; a command that wrote more (one results.json
# per task and a log each, say) loses the rest. pack_out leaves $OUT as it is when everything
# would come back, and otherwise packs all of it into the one file $OUT/out.tar (unpack it here
# with `tar xf /work/.device/N/out.tar -C DIR`); it refuses to pack over an out.tar already there.
pack_out() {
  local n deep odd t
  n=$(find "$OUT" -type f | wc -l)
  deep=$(find "$OUT" -mindepth 4 -type f | wc -l)
  odd=$(find "$OUT" -mindepth 1 -name '*[!A-Za-z0-9._-]*' | wc -l)
  if [ "$n" -le 8 ] && [ "$deep" = 0 ] && [ "$odd" = 0 ]; then
    echo "pack_out: $n files under \$OUT, all come back as they are"; return 0
  fi
  if [ -e "$OUT/out.tar" ]; then
    echo "pack_out: \$OUT/out.tar exists already; not packing over it" >&2; return 1
  fi
  t=$(mktemp /tmp/pack_out.XXXXXX) || return 1
  (cd "$OUT" && tar cf "$t" .) && mv "$t" "$OUT/out.tar" || { rm -f "$t"; return 1; }
  find "$OUT" -mindepth 1 ! -name out.tar -delete
  echo "pack_out: $n files under \$OUT packed into \$OUT/out.tar"
}
