#!/usr/bin/env bash
# Regenerates src/generated.rs from TensorFlow's TFLite schema.fbs with planus-cli 1.3.0
# (the version the planus dependency in Cargo.toml is pinned to).
# Usage: tflite-schema/regenerate.sh PATH/TO/schema.fbs
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
SCHEMA="${1:?usage: regenerate.sh PATH/TO/schema.fbs}"
command -v planus >/dev/null || cargo install planus-cli --version 1.3.0 --locked
planus --version 2>/dev/null || true
planus rust -o "$HERE/src/generated.rs" "$SCHEMA"
sha256sum "$SCHEMA"
