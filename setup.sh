#!/usr/bin/env bash
# Set up tempofit-jax in ./.venv and run the main job on the embedded default.
#   bash setup.sh            # install + run the main job (CPU, no downloads)
#   bash setup.sh --no-run   # install only
# Needs Python >= 3.12; it is searched for (python3.12, python3.13, python3, pyenv versions, ...).
set -euo pipefail
cd "$(dirname "$0")"

py_ok() { "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1; }

find_python() {
  local c
  if [[ -n "${TEMPOFIT_PYTHON:-}" ]]; then
    if py_ok "$TEMPOFIT_PYTHON"; then echo "$TEMPOFIT_PYTHON"; return 0; fi
    echo "setup.sh: TEMPOFIT_PYTHON=$TEMPOFIT_PYTHON is not a Python >= 3.12" >&2; return 1
  fi
  for c in python3.12 python3.13 python3.14 python3 python; do
    if command -v "$c" >/dev/null 2>&1 && py_ok "$(command -v "$c")"; then command -v "$c"; return 0; fi
  done
  # pyenv installs whose shims answer only with PYENV_VERSION set: look at the interpreters directly.
  local roots=()
  if command -v pyenv >/dev/null 2>&1; then roots+=("$(pyenv root)"); fi
  roots+=("${PYENV_ROOT:-$HOME/.pyenv}")
  for r in "${roots[@]}"; do
    for c in "$r"/versions/3.12*/bin/python3 "$r"/versions/3.1[3-9]*/bin/python3; do
      if [[ -x "$c" ]] && py_ok "$c"; then echo "$c"; return 0; fi
    done
  done
  for c in /usr/local/bin/python3.1[2-9] /usr/bin/python3.1[2-9] /opt/*/bin/python3.1[2-9]; do
    if [[ -x "$c" ]] && py_ok "$c"; then echo "$c"; return 0; fi
  done
  return 1
}

if [[ -x .venv/bin/python ]] && py_ok .venv/bin/python; then
  PY=.venv/bin/python
else
  if ! BASE=$(find_python); then
    echo "setup.sh: no Python >= 3.12 found (tried python3.12/3.13/python3, pyenv versions, /usr/local/bin)." >&2
    echo "          Install one, or point TEMPOFIT_PYTHON at it: TEMPOFIT_PYTHON=/path/to/python3.12 bash setup.sh" >&2
    exit 1
  fi
  echo "setup.sh: using $BASE ($("$BASE" --version 2>&1))"
  rm -rf .venv
  "$BASE" -m venv .venv
  PY=.venv/bin/python
fi
"$PY" -m pip install -q --upgrade pip
"$PY" -m pip install -q -e '.[dev]'
# The stock openpi client, for the serving tests. Its metadata pins numpy<2 but it works with
# numpy 2, so it is installed without its pins; dm-tree gives the `tree` module its broker imports.
"$PY" -m pip install -q --no-deps openpi-client==0.1.2 dm-tree==0.1.10
echo "setup.sh: installed into .venv ($("$PY" --version 2>&1))"

if [[ "${1:-}" != "--no-run" ]]; then
  exec "$PY" -m tempofit_jax
fi
