#!/usr/bin/env bash
# Creates (when absent or out of date) the Python venv for the NPU checks: Arm's Vela
# (the Ethos-U compiler, which estimates time and memory from an int8 TFLite file) and LiteRT
# (the TFLite interpreter), pinned. Prints the venv's path on stdout, and nothing else there, so
#     VENV="$(bash .ci/npu-venv.sh)" && "$VENV/bin/vela" --version
# Progress and timing go to stderr. Idempotent: a venv whose stamp file matches the pins is
# reused as it is (seconds); otherwise it is rebuilt from scratch.
#   NPU_VENV   where the venv lives (default target/npu-venv, relative to the repository root)
#   PYTHON     the interpreter to build it from (default python3; numpy 2.4 needs Python >= 3.11)
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
cd "$ROOT"

VELA_VERSION=5.2.0
LITERT_VERSION=2.4.1
NUMPY_VERSION=2.4.6
PINS=("ethos-u-vela==$VELA_VERSION" "ai-edge-litert==$LITERT_VERSION" "numpy==$NUMPY_VERSION")

VENV="${NPU_VENV:-target/npu-venv}"
case "$VENV" in /*) ;; *) VENV="$ROOT/$VENV" ;; esac
PYTHON="${PYTHON:-python3}"
STAMP="$VENV/.npu-venv-stamp"
WANT="$(printf '%s\n' "${PINS[@]}")"
start=$(date +%s.%N)

log() { echo "npu-venv: $*" >&2; }
elapsed() { awk -v a="$start" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }'; }

if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$WANT" ] && [ -x "$VENV/bin/vela" ] \
    && "$VENV/bin/python" -c "import ai_edge_litert, numpy" 2>/dev/null; then
    log "reusing $VENV ($(tr '\n' ' ' <"$STAMP")) in $(elapsed) s"
    echo "$VENV"
    exit 0
fi

if [ -e "$VENV" ]; then
    # Only ever remove something that is a venv (or an empty folder), never an arbitrary path.
    if [ -f "$VENV/pyvenv.cfg" ] || [ -z "$(ls -A "$VENV" 2>/dev/null)" ]; then
        log "rebuilding $VENV (absent or stale stamp)"
        rm -rf "$VENV"
    else
        log "error: $VENV exists and is not a venv; set NPU_VENV elsewhere or remove it"
        exit 1
    fi
fi

command -v "$PYTHON" >/dev/null || { log "error: $PYTHON not found (set PYTHON)"; exit 1; }
"$PYTHON" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' \
    || { log "error: $("$PYTHON" --version 2>&1) is too old; numpy $NUMPY_VERSION needs Python >= 3.11 (set PYTHON)"; exit 1; }
log "creating $VENV with $("$PYTHON" --version 2>&1)"
mkdir -p "$(dirname "$VENV")"
"$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "${PINS[@]}" >&2
"$VENV/bin/vela" --version >/dev/null
"$VENV/bin/python" -c "from ai_edge_litert.interpreter import Interpreter; import numpy" >&2
echo "$WANT" >"$STAMP"
log "installed ${PINS[*]} in $(elapsed) s"
echo "$VENV"
