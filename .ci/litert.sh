#!/usr/bin/env bash
# CI step: the exported TFLite files run by TFLite's own int8 reference kernels (LiteRT,
# OpResolverType.BUILTIN_REF) on the 50 shared Cornell images, against the eca-grasp runtime
# on the same network inputs (tools/npu/litert_check.py; inputs from `quantize detect
# --save-frame`, comparison by `quantize detect --compare-maps`):
#   GR-ConvNet3 and GG-CNN (convolutions, transposed convolutions, additions; GG-CNN's
#   stride-3 transposed convolution as stride phases): every map byte-identical (--exact);
#   ECA-GraspNet C = 16 (shipped) and GG-CNN2 (ECA, resp. bilinear upsampling, computed by
#   TFLite's own arithmetic): top-1 grasps agree on at least 48 of 50 images;
#   the four networks quantized with every tensor int16 (`--precision int16`), exported as
#   16x8 models (int16 activations, int8 weights, int64 biases), on the first
#   LITERT16_IMAGES (10) images: GR-ConvNet3 and GG-CNN every map byte-identical, ECA-GraspNet
#   (and GG-CNN2 with LITERT16_ALL=1) every top-1 grasp agreeing; Vela puts every operator of
#   the first three on the NPU.
#   the same for the four networks' mixed blobs (`--precision auto`, quantize's default), whose
#   TFLite form has a QUANTIZE at each int8/int16 boundary, except that the mixed ECA-GraspNet,
#   whose heads stay int8, takes the int8 file's 48 of every 50 images.
# Needs ../shared (or $ECA_GRASP_SHARED); without it: NOT RUN locally, a failure under CI.
# A missing interpreter is a failure (litert_check.py exits 2). Runs from anywhere.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
cd "$ROOT"
TARGET="${CARGO_TARGET_DIR:-target}"
WORK="${NPU_WORK:-$TARGET/npu}/litert"
SHARED="${ECA_GRASP_SHARED:-$ROOT/../shared}"
t_all=$(date +%s)
if [ ! -f "$SHARED/cornell/01/pcd0100r.png" ] || [ ! -f "$SHARED/models/grconvnet3_cornell_rgbd_ch16.safetensors" ]; then
    if [ -n "${CI:-}" ]; then
        echo "FAIL: $SHARED/cornell or $SHARED/models not found; CI must have the shared data" >&2
        exit 1
    fi
    echo "NOT RUN: $SHARED/cornell or $SHARED/models not found (set ECA_GRASP_SHARED)"
    exit 0
fi
mkdir -p "$WORK"

echo "== litert: the pinned Vela / LiteRT venv"
VENV="$(bash .ci/npu-venv.sh)"
cargo build --release -p quantize-tool
QUANTIZE="$TARGET/release/quantize"
JOBS="$(nproc 2>/dev/null || echo 2)"

# check NAME WEIGHTS REQUIREMENT...: quantize (calibrated on the 50 images), export, compare.
# PRECISION=int16 quantizes every tensor int16 (the export is then a 16x8 model).
check() {
    local name="$1" weights="$2"; shift 2
    local t0; t0=$(date +%s)
    "$QUANTIZE" --weights "$weights" --calib "$SHARED/cornell" --precision "${PRECISION:-int8}" \
        --out "$WORK/$name.egq" >"$WORK/$name.quantize.log" 2>&1 \
        || { echo "FAIL: quantize $name:"; tail -n 5 "$WORK/$name.quantize.log"; exit 1; }
    "$QUANTIZE" export --blob "$WORK/$name.egq" --tflite "$WORK/$name.tflite"
    "$VENV/bin/python" tools/npu/litert_check.py --quantize "$QUANTIZE" --blob "$WORK/$name.egq" \
        --tflite "$WORK/$name.tflite" --data "$SHARED/cornell" --name "$name" --jobs "$JOBS" \
        --work "$WORK/$name" --json "$WORK/$name.json" "$@"
    echo "   $name: $(( $(date +%s) - t0 )) s"
}

echo "== litert: GR-ConvNet3 (published): every map byte-identical"
check grconvnet3 "$SHARED/models/grconvnet3_cornell_rgbd_ch16.safetensors" --exact
echo "== litert: GG-CNN (published): every map byte-identical"
check ggcnn "$SHARED/models/ggcnn_cornell_depth.safetensors" --exact
echo "== litert: ECA-GraspNet C = 16 (shipped): top-1 agreement at least 48/50"
check eca-graspnet-c16 models/eca-graspnet-c16.safetensors --min-agree 48
echo "== litert: GG-CNN2 (published): top-1 agreement at least 48/50"
check ggcnn2 "$SHARED/models/ggcnn2_cornell_depth.safetensors" --min-agree 48
# The 16x8 models on the first LITERT16_IMAGES images (default 10, to keep CI's time; the
# README's figures are LITERT16_IMAGES=50 LITERT16_ALL=1), the blobs calibrated on all 50 as
# above.
N16="${LITERT16_IMAGES:-10}"
# wide_checks P: the four networks quantized with `--precision P` (int16: every tensor, a 16x8
# model; auto: the mixed format-4 blob of quantize's default budget, the all-int8 streamed
# arena, whose TFLite form converts each int8 tensor into or out of a 16x8 operator by a
# QUANTIZE):
# GR-ConvNet3 and GG-CNN byte-identical, ECA-GraspNet top-1 agreement (below), and with
# LITERT16_ALL=1 GG-CNN2 (its upsampling computed by each side's own arithmetic as in int8)
# top-1 agreement on all images;
# then Vela for the Ethos-U55-256 must put every operator of the first three on the NPU (the
# QUANTIZEs too; GG-CNN2's RESIZE_BILINEARs stay on the CPU, as in its int8 file).
wide_checks() {
    local p="$1"
    # ECA-GraspNet's ECA gates compute as each side's own arithmetic, so its maps differ: the
    # int16 model's by under one int8 step, agreeing on every image; the default mixed blob
    # keeps its heads int8, so it takes the int8 file's requirement, 48 of every 50 images.
    local eca_min="$N16"
    [ "$p" = int16 ] || eca_min=$(( N16 * 48 / 50 ))
    echo "== litert: --precision $p, $N16 images: GR-ConvNet3 and GG-CNN byte-identical, ECA-GraspNet top-1 agreement on at least $eca_min (and with LITERT16_ALL=1 GG-CNN2 on all)"
    PRECISION=$p check "grconvnet3-$p" "$SHARED/models/grconvnet3_cornell_rgbd_ch16.safetensors" --images "$N16" --exact
    PRECISION=$p check "ggcnn-$p" "$SHARED/models/ggcnn_cornell_depth.safetensors" --images "$N16" --exact
    PRECISION=$p check "eca-graspnet-c16-$p" models/eca-graspnet-c16.safetensors --images "$N16" --min-agree "$eca_min"
    if [ -n "${LITERT16_ALL:-}" ]; then
        PRECISION=$p check "ggcnn2-$p" "$SHARED/models/ggcnn2_cornell_depth.safetensors" --images "$N16" --min-agree "$N16"
    fi
    echo "== litert: the --precision $p models compiled by Vela for the Ethos-U55-256: every operator on the NPU"
    "$VENV/bin/python" tools/npu/vela_report.py --vela "$VENV/bin/vela" --config ethos-u55-256 --require-npu-only \
        --output-dir "$WORK/vela-$p" --json "$WORK/vela-$p.json" \
        "$WORK/grconvnet3-$p.tflite" "$WORK/ggcnn-$p.tflite" "$WORK/eca-graspnet-c16-$p.tflite"
}
wide_checks int16
wide_checks auto
echo "== litert: OK in $(( $(date +%s) - t_all )) s"
