#!/usr/bin/env bash
# CI step for the NPU route (../shared/docs/DESIGN.md section 11): the int8 models as TFLite,
# compiled by Arm's Vela for the Ethos-U55-256 (Ethos_U55_High_End_Embedded, 500 MHz,
# Shared_Sram), which must put every operator on the NPU.
#   1. the pinned Vela venv (.ci/npu-venv.sh);
#   2. builds the quantize tool and the random_weights example;
#   3. the paper's ECA-GraspNet C = 32 at 224 (seeded random weights, seed 3, BatchNorm from
#      generated scenes) and the shipped ECA-GraspNet C = 16 (models/), quantized on 8 generated
#      scenes (no external data) and exported with `quantize export --tflite`;
#   4. tools/npu/vela_report.py --config ethos-u55-256 --require-npu-only: fails on any Vela
#      error and on any CPU fallback, and prints the estimate table.
# With VELA_ALL=1 it also exports the published GR-ConvNet3, GG-CNN and GG-CNN2 (from ../shared
# or $ECA_GRASP_SHARED, calibrated on its 50 images) and reports every network on all four
# configurations (the README's NPU table; only ECA-GraspNet must be CPU-free).
# Outputs in ${NPU_WORK:-target/npu}: the blobs, the .tflite files, vela/ (Vela's outputs and
# logs), vela.json. Called from .ci/run; runs from anywhere.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
cd "$ROOT"
TARGET="${CARGO_TARGET_DIR:-target}"
WORK="${NPU_WORK:-$TARGET/npu}"
mkdir -p "$WORK"
t_all=$(date +%s)

# step NAME CMD...: runs CMD with its output in $WORK/NAME.log; on failure prints the log's
# tail and exits nonzero; otherwise prints its last line and the seconds it took.
step() {
    local name="$1"; shift
    local log="$WORK/$name.log" t0; t0=$(date +%s)
    if ! "$@" >"$log" 2>&1; then
        echo "FAIL: $name: $* (log $log):" >&2
        tail -n 30 "$log" >&2
        exit 1
    fi
    echo "   $name: $(tail -n 1 "$log") [$(( $(date +%s) - t0 )) s]"
}

echo "== vela: the pinned Vela / LiteRT venv"
VENV="$(bash .ci/npu-venv.sh)"
"$VENV/bin/vela" --version

echo "== vela: build the quantize tool and the random_weights example"
cargo build --release -p quantize-tool
cargo build --release -p eca-grasp-tests --example random_weights
QUANTIZE="$TARGET/release/quantize"
RANDOM_WEIGHTS="$TARGET/release/examples/random_weights"

echo "== vela: int8 blobs and TFLite files (ECA-GraspNet C = 32 seeded-random and the shipped C = 16, 224 x 224)"
step weights-c32 "$RANDOM_WEIGHTS" eca-graspnet 32 224 3 "$WORK/eca-graspnet-c32-seed3.safetensors"
step quantize-c32 "$QUANTIZE" --weights "$WORK/eca-graspnet-c32-seed3.safetensors" --calib-synthetic 8 \
    --precision int8 --out "$WORK/eca-graspnet-c32.egq"
step quantize-c16 "$QUANTIZE" --weights models/eca-graspnet-c16.safetensors --calib-synthetic 8 \
    --precision int8 --out "$WORK/eca-graspnet-c16.egq"
for c in c16 c32; do
    step "export-$c" "$QUANTIZE" export --blob "$WORK/eca-graspnet-$c.egq" --tflite "$WORK/eca-graspnet-$c.tflite"
done

echo "== vela: Ethos-U55-256 (Ethos_U55_High_End_Embedded, Shared_Sram): every operator on the NPU"
rm -rf "$WORK/vela"
"$VENV/bin/python" tools/npu/vela_report.py --vela "$VENV/bin/vela" --config ethos-u55-256 --require-npu-only \
    --output-dir "$WORK/vela" --json "$WORK/vela.json" \
    "$WORK/eca-graspnet-c16.tflite" "$WORK/eca-graspnet-c32.tflite"
if [ -n "${VELA_ALL:-}" ]; then
    SHARED="${ECA_GRASP_SHARED:-$ROOT/../shared}"
    [ -d "$SHARED/models" ] && [ -d "$SHARED/cornell" ] || { echo "FAIL: VELA_ALL needs $SHARED/models and $SHARED/cornell" >&2; exit 1; }
    for m in grconvnet3:grconvnet3_cornell_rgbd_ch16 ggcnn:ggcnn_cornell_depth ggcnn2:ggcnn2_cornell_depth; do
        name="${m%%:*}"; weights="$SHARED/models/${m#*:}.safetensors"
        step "quantize-$name" "$QUANTIZE" --weights "$weights" --calib "$SHARED/cornell" --precision int8 \
            --out "$WORK/$name.egq"
        step "export-$name" "$QUANTIZE" export --blob "$WORK/$name.egq" --tflite "$WORK/$name.tflite"
    done
    echo "== vela: every network on the four configurations"
    rm -rf "$WORK/vela-all"
    "$VENV/bin/python" tools/npu/vela_report.py --vela "$VENV/bin/vela" \
        --output-dir "$WORK/vela-all" --json "$WORK/vela-all.json" \
        "$WORK/eca-graspnet-c32.tflite" "$WORK/eca-graspnet-c16.tflite" "$WORK/grconvnet3.tflite" \
        "$WORK/ggcnn.tflite" "$WORK/ggcnn2.tflite"
fi
echo "== vela: OK in $(( $(date +%s) - t_all )) s (results in $WORK/vela.json)"
