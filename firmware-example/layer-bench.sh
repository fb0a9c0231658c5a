#!/usr/bin/env bash
# Per-layer instruction counts of the int8 convolution kernels (the `Optimized` backend, as the
# firmware runs it: no `std`, stack tiles) on a Cortex-M7 under QEMU (mps2-an500), on the layer
# shapes for which ../shared/tools/qemu-insn/README.md gives CMSIS-NN and microflow figures.
#
# For each shape it builds the firmware with `--features layer-bench` twice, running the layer
# N and 2N times (LAYER_BENCH_SHAPE / LAYER_BENCH_REPEAT, see src/layer_bench.rs), boots both
# in QEMU with the instruction-count plugin, checks that both exited 0, printed the same output
# checksum and matched the reference backend, and reports
#   (insns(2N) - insns(N)) / (N * MACs)   instructions per MAC
# next to the reference figures, as a markdown table.
#
# MACs: out_h * out_w * out_c * k * k * in_c for a convolution; for the transposed convolution
# the dense-equivalent in_h * in_w * in_c * k * k * out_c (every input pixel through every tap).
#
# Needs: qemu-system-arm, the thumbv7em-none-eabihf target, a C compiler (for the plugin);
# defmt-print (optional: without it the logs are not checked, only the exit status).
# No assets and no host tool are needed.
#
# Environment (all optional):
#   CPU                 cortex-m7 (default: mps2-an500, the DSP kernels) | cortex-m55
#                       (mps3-an547, thumbv8m.main-none-eabihf with -C target-cpu=cortex-m55:
#                       the Helium kernels); the reference figures are CMSIS-NN's on that core
#   SHARED_DIR          shared data folder (default: $ECA_GRASP_SHARED, else ../shared)
#   QEMU_TIMEOUT        seconds per QEMU run (default: 120)
#   LAYER_BENCH_N       N (default: 1)
#   LAYER_BENCH_SHAPES  shapes to run (default: conv3x3 conv4x4s2 conv9x9 convT4x4s2; also
#                       gg9x9s3 ggT9x9s3 gghead2x2 ggdil5x5d4, GG-CNN's layer kinds)
#   LAYER_BENCH_CHECK_SHAPES  odd shapes run once against the reference, not timed
#                       (default: tails3x3 tailsT3x3s2; empty: none)
#   PRECISION           int8 (default) | int16: the shapes as 16x8 convolutions (int16 input
#                       and output, int8 weights, int64 bias; TFLite's scheme), each checked on
#                       the device against WideConv::run_direct; CMSIS-NN's column is then its
#                       s8 figure, for scale (qemu-insn gives no s16 one)
set -euo pipefail

FW="$(cd "$(dirname "$0")" && pwd)"
ROOT="$(cd "$FW/.." && pwd)"
SHARED_DIR="${SHARED_DIR:-${ECA_GRASP_SHARED:-$ROOT/../shared}}"
QEMU_TIMEOUT="${QEMU_TIMEOUT:-120}"
N="${LAYER_BENCH_N:-1}"
SHAPES="${LAYER_BENCH_SHAPES:-conv3x3 conv4x4s2 conv9x9 convT4x4s2}"
# Small odd shapes run once each, for correctness only (the micro-kernel's tails).
CHECK_SHAPES="${LAYER_BENCH_CHECK_SHAPES-tails3x3 tailsT3x3s2}"
CPU="${CPU:-cortex-m7}"
case "$CPU" in
    cortex-m7) TRIPLE=thumbv7em-none-eabihf; MACHINE=mps2-an500 ;;
    cortex-m55) TRIPLE=thumbv8m.main-none-eabihf; MACHINE=mps3-an547 ;;
    *) echo "FAIL: CPU=$CPU (cortex-m7 or cortex-m55)" >&2; exit 1 ;;
esac
ELF_NAME=eca-grasp-firmware
# The firmware's own target dir, whatever the caller's CARGO_TARGET_DIR (LAYER_BENCH_TARGET: another,
# e.g. to run beside run-qemu.sh, which builds in this one).
FW_TARGET="${LAYER_BENCH_TARGET:-$FW/target}"
PRECISION="${PRECISION:-int8}"
case "$PRECISION" in int8 | int16) ;; *) echo "FAIL: PRECISION=$PRECISION (int8 or int16)" >&2; exit 1 ;; esac
WORK="$FW_TARGET/layer-bench-$CPU-$PRECISION"

fail() { echo "FAIL: $*" >&2; exit 1; }
commas() { sed ':a;s/\B[0-9]\{3\}\>/,&/;ta' <<<"$1"; }

case "$N" in '' | *[!0-9]* | 0) fail "LAYER_BENCH_N must be a positive number, not '$N'" ;; esac
command -v qemu-system-arm >/dev/null || fail "qemu-system-arm not found (.ci/firmware.sh installs it)"
command -v cc >/dev/null || fail "no C compiler (cc) to build the instruction-count plugin"
DEFMT_PRINT="$(command -v defmt-print || true)"
[ -n "$DEFMT_PRINT" ] || echo "note: defmt-print not found: logs not decoded, only exit status checked" >&2
PLUGIN_SRC="$SHARED_DIR/tools/qemu-insn/insn_count.c"
[ -f "$PLUGIN_SRC" ] || fail "$PLUGIN_SRC not found (set SHARED_DIR or ECA_GRASP_SHARED)"
mkdir -p "$WORK"
PLUGIN="$WORK/libinsn_count.so"
cc -O2 -shared -fPIC -o "$PLUGIN" "$PLUGIN_SRC"

# Reference figures (instructions per MAC) from ../shared/tools/qemu-insn/README.md.
describe() {
    case "$1" in
        conv3x3) echo "conv 3x3, 64 -> 64, 28 x 28, pad 1" ;;
        conv4x4s2) echo "conv 4x4 stride 2, 32 -> 64, 56 -> 28, pad 1" ;;
        conv9x9) echo "conv 9x9, 4 -> 16, 56 x 56, pad 4" ;;
        convT4x4s2) echo "transposed conv 4x4 stride 2, 64 -> 32, 28 -> 56, pad 1" ;;
        gg9x9s3) echo "GG-CNN conv 9x9 stride 3, 1 -> 32, 60 -> 20, pad 3" ;;
        ggT9x9s3) echo "GG-CNN transposed conv 9x9 stride 3, 16 -> 32, 20 -> 61, pad 3, output pad 1" ;;
        gghead2x2) echo "GG-CNN head conv 2x2, 32 -> 1, 61 -> 60" ;;
        ggdil5x5d4) echo "GG-CNN2 conv 5x5 dilation 4, 32 -> 32, 25 x 25, pad 8" ;;
        *) fail "unknown shape $1" ;;
    esac
}
cmsis_m7() {
    case "$1" in conv3x3) echo 1.76 ;; conv4x4s2) echo 1.78 ;; conv9x9) echo 2.54 ;; convT4x4s2) echo 7.09 ;; *) echo "-" ;; esac
}
# CMSIS-NN with Helium on the Cortex-M55 (mps3-an547); no figure for the 4x4 stride-2 conv.
cmsis_m55() {
    case "$1" in conv3x3) echo 0.21 ;; conv9x9) echo 0.49 ;; convT4x4s2) echo 0.80 ;; *) echo "-" ;; esac
}
cmsis() { if [ "$CPU" = cortex-m55 ]; then cmsis_m55 "$1"; else cmsis_m7 "$1"; fi; }
microflow() {
    case "$1" in conv3x3) echo 9.68 ;; convT4x4s2) echo "(no such op)" ;; *) echo "-" ;; esac
}

# bench SHAPE REPEAT: builds and runs one configuration; sets INSNS, CRC and MACS.
bench() {
    local shape="$1" repeat="$2" name="$1-r$2"
    (cd "$FW" && CARGO_TARGET_DIR="$FW_TARGET" LAYER_BENCH_SHAPE="$shape" LAYER_BENCH_REPEAT="$repeat" \
        LAYER_BENCH_PRECISION="$PRECISION" \
        cargo build --release --target "$TRIPLE" --features layer-bench) >&2
    local elf="$WORK/$name.elf"
    cp "$FW_TARGET/$TRIPLE/release/$ELF_NAME" "$elf"
    rm -f "$WORK/$name.insns"
    local status=0
    timeout -k 10 "$QEMU_TIMEOUT" qemu-system-arm -machine "$MACHINE" -cpu "$CPU" -nographic \
        -semihosting-config enable=on,target=native -serial null -kernel "$elf" \
        -plugin "$PLUGIN" -d plugin -D "$WORK/$name.insns" > "$WORK/$name.defmt" || status=$?
    [ "$status" -ne 124 ] && [ "$status" -ne 137 ] || fail "$name: QEMU ran past ${QEMU_TIMEOUT}s"
    CRC="" MACS=""
    if [ -n "$DEFMT_PRINT" ]; then
        "$DEFMT_PRINT" -e "$elf" < "$WORK/$name.defmt" > "$WORK/$name.log" || true
        sed "s/^/  [$name] /" "$WORK/$name.log" >&2
    fi
    [ "$status" -eq 0 ] || fail "$name: firmware exited with status $status (log: $WORK/$name.log)"
    if [ -n "$DEFMT_PRINT" ]; then
        grep -q "layer-bench: $shape: " "$WORK/$name.log" || fail "$name: the log names another layer"
        grep -q "layer-bench: [0-9]* MACs per call, $repeat calls" "$WORK/$name.log" \
            || fail "$name: the log shows another repeat count"
        grep -q "output matches the reference backend" "$WORK/$name.log" || fail "$name: no reference match"
        CRC="$(grep -oE 'output crc32 [0-9a-f]{8}' "$WORK/$name.log" | cut -d' ' -f3)"
        MACS="$(grep -oE '[0-9]+ MACs per call' "$WORK/$name.log" | cut -d' ' -f1)"
    fi
    INSNS="$(grep -oE 'insns: [0-9]+' "$WORK/$name.insns" | tail -n1 | cut -d' ' -f2)"
    [ -n "$INSNS" ] || fail "$name: the plugin printed no instruction count"
}

# MACs per call of a shape (the firmware prints the same number; see src/layer_bench.rs).
macs_of() {
    case "$1" in
        conv3x3) echo $((28 * 28 * 64 * 3 * 3 * 64)) ;;
        conv4x4s2) echo $((28 * 28 * 64 * 4 * 4 * 32)) ;;
        conv9x9) echo $((56 * 56 * 16 * 9 * 9 * 4)) ;;
        convT4x4s2) echo $((28 * 28 * 64 * 4 * 4 * 32)) ;;
        gg9x9s3) echo $((20 * 20 * 32 * 9 * 9 * 1)) ;;
        ggT9x9s3) echo $((20 * 20 * 16 * 9 * 9 * 32)) ;;
        gghead2x2) echo $((60 * 60 * 1 * 2 * 2 * 32)) ;;
        ggdil5x5d4) echo $((25 * 25 * 32 * 5 * 5 * 32)) ;;
    esac
}

for shape in $CHECK_SHAPES; do
    echo "== $shape: correctness only" >&2
    bench "$shape" 1
    echo "   $shape: exit 0${CRC:+, output crc32 $CRC, matches the reference backend}" >&2
done

ROWS=()
for shape in $SHAPES; do
    describe "$shape" >/dev/null
    echo "== $shape: N = $N and $((2 * N)) calls" >&2
    bench "$shape" "$N"; I1="$INSNS" C1="$CRC" M1="$MACS"
    bench "$shape" $((2 * N)); I2="$INSNS" C2="$CRC"
    # The difference is one layer call's cost only if both builds run the same code.
    cmp -s <(readelf -x .text "$WORK/$shape-r$N.elf" | tail -n +3) \
        <(readelf -x .text "$WORK/$shape-r$((2 * N)).elf" | tail -n +3) \
        || fail "$shape: the N and 2N builds differ in .text"
    [ "$C1" = "$C2" ] || fail "$shape: the output checksum differs between N and 2N ($C1, $C2)"
    MACS="$(macs_of "$shape")"
    [ -z "$M1" ] || [ "$M1" = "$MACS" ] || fail "$shape: the firmware counts $M1 MACs, the script $MACS"
    DIFF=$((I2 - I1))
    [ "$DIFF" -gt 0 ] || fail "$shape: $I2 instructions for 2N calls, not more than $I1 for N"
    OURS="$(awk -v d="$DIFF" -v n="$N" -v m="$MACS" 'BEGIN { printf "%.2f", d / (n * m) }')"
    REF="$(cmsis "$shape")"
    if [ "$REF" = "-" ]; then RATIO="-"; else
        RATIO="$(awk -v a="$OURS" -v b="$REF" 'BEGIN { printf "%.2fx", a / b }')"
    fi
    echo "   $I1 instructions for $N call(s), $I2 for $((2 * N)): $((DIFF / N)) per call, $OURS per MAC" >&2
    ROWS+=("| $(describe "$shape") | $(commas "$MACS") | **$OURS** | $REF | $RATIO | $(microflow "$shape") |")
done

echo
[ "$PRECISION" = int8 ] || echo "16x8 convolutions (int16 activations); the reference columns are int8 figures"
if [ "$CPU" = cortex-m55 ]; then
    echo "| layer | MACs | eca-grasp \`Optimized\` (Helium), Cortex-M55 (insn/MAC) | CMSIS-NN, Cortex-M55 Helium | eca-grasp / CMSIS-NN | microflow 0.1.3, Cortex-M7 |"
else
    echo "| layer | MACs | eca-grasp \`Optimized\`, Cortex-M7 (insn/MAC) | CMSIS-NN, Cortex-M7 DSP | eca-grasp / CMSIS-NN | microflow 0.1.3, Cortex-M7 |"
fi
echo "|---|---|---|---|---|---|"
printf '%s\n' "${ROWS[@]}"
