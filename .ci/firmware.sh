#!/usr/bin/env bash
# CI step for firmware-example/: installs what it needs on a clean machine (QEMU, the
# Cortex-M target, defmt-print), runs the firmware under QEMU and checks it against the host
# (firmware-example/run-qemu.sh: exit status 0 and maps-crc32 equal to `quantize detect`'s and
# to the value the README pins for that run, EXPECT_CRC),
# runs the per-layer kernel bench (firmware-example/layer-bench.sh: every shape's output equal
# to the Reference backend's on the device), then checks that the real-board build (STM32H743) still builds and fits.
# Called from .ci/run; runs from anywhere.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
FW="$ROOT/firmware-example"
# defmt-print must speak the wire format of the defmt in firmware-example/Cargo.lock (1.x).
DEFMT_PRINT_VERSION=1.2.0
# Each section prints the seconds the previous one took (CI's 90 minutes are budgeted per part).
t_sec=$(date +%s)
section() { echo "   ($(( $(date +%s) - t_sec )) s)"; t_sec=$(date +%s); echo "== $*"; }

section "firmware: tools"
if ! command -v qemu-system-arm >/dev/null; then
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends qemu-system-arm >/dev/null
fi
qemu-system-arm --version | head -n1
rustup target add thumbv7em-none-eabihf thumbv8m.main-none-eabihf
if ! command -v defmt-print >/dev/null \
    || ! defmt-print --version 2>/dev/null | grep -q "$DEFMT_PRINT_VERSION"; then
    # Its own target dir, so the build does not disturb the workspace's.
    CARGO_TARGET_DIR="$ROOT/target/defmt-print-build" \
        cargo install defmt-print --locked --version "$DEFMT_PRINT_VERSION"
    rm -rf "$ROOT/target/defmt-print-build"
fi
defmt-print --version
for tool in readelf cc; do
    command -v "$tool" >/dev/null || { apt-get update -qq && apt-get install -y -qq binutils gcc >/dev/null; break; }
done

# The runs check the maps and grasps against the host; the instruction-count runs behind
# the README's figures (three more builds and boots a run) are made for the first run and the
# paper's network only (FIGURES=1), which also checks issue 21's bound of 15 G per frame.
export FIGURES=0
# CI runs the heavy tests beside this step (.ci/run): room for a slower QEMU.
export QEMU_TIMEOUT="${QEMU_TIMEOUT:-600}"

section "firmware: QEMU run, checked against the host (tensor schedule, C = 16 at 112 x 112;"
echo "   a generated scene's raw camera frame, pre-processed on the device)"
FIGURES=1 EXPECT_CRC=efda7f8c "$FW/run-qemu.sh"

section "firmware: Cortex-M55 (Helium kernels) on QEMU mps3-an547, C = 16 at 112 x 112, the same app,"
echo "   weights and camera frame as the M7 run, the blob packed for the M55 (quantize --pack m55):"
echo "   maps-crc32 and grasps equal to the host's (which unpacks it)"
EXPECT_CRC=efda7f8c CPU=cortex-m55 "$FW/run-qemu.sh"

section "firmware: a mixed int8/int16 blob (quantize's default, --precision auto within the all-int8"
echo "   streamed arena: 8 of 28 node outputs int16, TFLite's 16x8) on the Cortex-M7 and the Cortex-M55,"
echo "   tensor schedule, C = 16 at 112 x 112, the same camera frame: maps-crc32 and grasps equal to the"
echo "   host's; then the all-int16 blob on the M7, its int16 input pre-processed on the device"
EXPECT_CRC=ef45610a PRECISION=auto "$FW/run-qemu.sh"
EXPECT_CRC=ef45610a PRECISION=auto CPU=cortex-m55 "$FW/run-qemu.sh"
EXPECT_CRC=14025008 PRECISION=int16 "$FW/run-qemu.sh"
section "firmware: the same mixed blob on the streamed schedule (its int16 rows, kept tensors and ECA"
echo "   sums at two bytes a value: stream_plan_mixed), Cortex-M7 and M55: the tensor schedule's maps-crc32"
EXPECT_CRC=ef45610a PRECISION=auto SCHEDULE=streamed "$FW/run-qemu.sh"
EXPECT_CRC=ef45610a PRECISION=auto SCHEDULE=streamed CPU=cortex-m55 "$FW/run-qemu.sh"
section "firmware: the mixed blob given to a build planned for other int16 tensors is refused at boot"
echo "   (typed error AppError::PrecisionMismatch, exit status 8), and given to an int8 build (no int16"
echo "   kernels linked) when it is prepared (KernelError::Int16Unsupported, exit status 4)"
PRECISION=auto FW_INT16_BUILD=2,3 EXPECT_REFUSED=precision "$FW/run-qemu.sh"
PRECISION=auto FW_INT16_BUILD=none EXPECT_REFUSED=int16 "$FW/run-qemu.sh"

section "firmware: Cortex-M55, streamed C = 16 at 224 x 224, packed blob: the streamed rows of a packed"
echo "   layer (one dot product per pixel) checked against the host"
EXPECT_CRC=705e33e4 CPU=cortex-m55 SCHEDULE=streamed SIZE=224 "$FW/run-qemu.sh"

section "firmware: the Cortex-M7 given the blob packed for the M55 refuses it when it prepares it"
echo "   (typed error KernelError::WeightLayout, exit status 4), before any frame"
PACK=m55 EXPECT_REFUSED=1 "$FW/run-qemu.sh"

section "firmware: a real Cornell image (pcd0100) as a raw RGB888 + f32 depth camera frame,"
echo "   pre-processed on the device, streamed C = 16 at 224 x 224 on the plan within 1,310,720"
echo "   arena bytes (FW_KEEP: tensors kept whole instead of recomputed): maps-crc32 and grasps"
echo "   equal to quantize detect --rgb pcd0100r.png --depth pcd0100d.tiff (the smallest plan's)"
SHARED="${ECA_GRASP_SHARED:-$ROOT/../shared}"
if [ -f "$SHARED/cornell/01/pcd0100r.png" ]; then
    EXPECT_CRC=c18532a8 SCHEDULE=streamed SIZE=224 STREAM_BUDGET=1310720 IMAGE="$SHARED/cornell/01/pcd0100" "$FW/run-qemu.sh"
elif [ -n "${CI:-}" ]; then
    echo "FAIL: $SHARED/cornell/01/pcd0100r.png not found; CI must have the shared data" >&2
    exit 1
else
    echo "NOT RUN: $SHARED/cornell not found (set ECA_GRASP_SHARED)"
fi

section "firmware: the published depth-only GG-CNN (C = 32) and GG-CNN2 (C = 16) at their 300 x 300,"
echo "   streamed on the STM32H743 memory map (arena in the 512 KiB AXI SRAM), on a real Cornell"
echo "   depth image (pcd0100) as a raw f32 depth camera frame,"
echo "   pre-processed on the device (depth only): maps-crc32 and grasps equal to quantize detect's"
if [ -f "$SHARED/cornell/01/pcd0100d.tiff" ] && [ -f "$SHARED/models/ggcnn_cornell_depth.safetensors" ] \
    && [ -f "$SHARED/models/ggcnn2_cornell_depth.safetensors" ]; then
    for arch_crc in ggcnn:dabac4fd ggcnn2:b3100275; do
        arch=${arch_crc%%:*}
        EXPECT_CRC=${arch_crc#*:} ARCH=$arch SCHEDULE=streamed MEMORY=h743 FRAME=camera SHARED_DIR="$SHARED" IMAGE="$SHARED/cornell/01/pcd0100" "$FW/run-qemu.sh"
    done
elif [ -n "${CI:-}" ]; then
    echo "FAIL: $SHARED/cornell/01/pcd0100d.tiff or $SHARED/models/ggcnn{,2}_cornell_depth.safetensors not found; CI must have the shared data" >&2
    exit 1
else
    echo "NOT RUN: $SHARED/cornell or $SHARED/models/ggcnn*_cornell_depth.safetensors not found (set ECA_GRASP_SHARED)"
fi

section "firmware: streamed schedule on the STM32H743 memory map, shipped C = 16 at 224 x 224"
EXPECT_CRC=705e33e4 SCHEDULE=streamed MEMORY=h743 SIZE=224 "$FW/run-qemu.sh"

section "firmware: streamed schedule on the STM32H743 memory map, the paper's C = 32 at 224 x 224"
echo "   (seeded random weights with BatchNorm statistics from generated scenes: C = 32 is untrained);"
echo "   at most 15 G instructions per frame, network and decoding (issue 21)"
FIGURES=1 MAX_FRAME_INSNS=15000000000 EXPECT_CRC=a9055b63 SCHEDULE=streamed MEMORY=h743 SIZE=224 CHANNELS=32 "$FW/run-qemu.sh"

section "firmware: format and lints (its own workspace; needs the assets run-qemu.sh made)"
(cd "$FW" && cargo fmt --check)
(cd "$FW" && CARGO_TARGET_DIR="$FW/target" cargo clippy --release -q -- -D warnings)
(cd "$FW" && CARGO_TARGET_DIR="$FW/target" FW_CHANNELS=32 FW_SIZE=224 FW_MEMORY=h743 \
    cargo clippy --release -q --features streamed -- -D warnings)
(cd "$FW" && CARGO_TARGET_DIR="$FW/target" cargo clippy --release -q --features layer-bench -- -D warnings)
(cd "$FW" && CARGO_TARGET_DIR="$FW/target" FW_INT16=0,2,3 cargo clippy --release -q --features int16 -- -D warnings)
(cd "$FW" && CARGO_TARGET_DIR="$FW/target" FW_INT16=0,2,3 cargo clippy --release -q --features int16,streamed -- -D warnings)
(cd "$FW" && CARGO_TARGET_DIR="$FW/target" LAYER_BENCH_PRECISION=int16 \
    cargo clippy --release -q --features layer-bench -- -D warnings)
(cd "$FW" && CARGO_TARGET_DIR="$FW/target" cargo clippy --release -q --target thumbv8m.main-none-eabihf -- -D warnings)
(cd "$FW" && CARGO_TARGET_DIR="$FW/target" cargo clippy --release -q --target thumbv8m.main-none-eabihf \
    --features layer-bench -- -D warnings)

section "firmware: per-layer kernels under QEMU (each checked against Reference on the device)"
"$FW/layer-bench.sh"

section "firmware: per-layer kernels on the Cortex-M55 (Helium; the assembly lanes checked against"
echo "   their portable model, every output against Reference, on the device)"
CPU=cortex-m55 "$FW/layer-bench.sh"

section "firmware: 16x8 convolutions (int16 activations) on the Cortex-M7 (SMLAD) and the Cortex-M55"
echo "   (Helium VMLADAVA.S16): the two odd shapes that reach every tail and the 3x3 layer, each output"
echo "   checked on the device against WideConv::run_direct (the README's other 16x8 shapes:"
echo "   PRECISION=int16 layer-bench.sh, not re-run here for time)"
PRECISION=int16 LAYER_BENCH_SHAPES=conv3x3 "$FW/layer-bench.sh"
PRECISION=int16 LAYER_BENCH_SHAPES=conv3x3 CPU=cortex-m55 "$FW/layer-bench.sh"

section "firmware: real-board build (STM32H743, defmt over RTT): streamed C = 32 at 224 x 224 in the"
echo "   board's regions (arena in the AXI SRAM, frame in SRAM1..3, stack in the DTCM)"
(cd "$FW" && CARGO_TARGET_DIR="$FW/target" FW_CHANNELS=32 FW_SIZE=224 \
    cargo build --release --no-default-features --features stm32h7,streamed)
ELF="$FW/target/thumbv7em-none-eabihf/release/eca-grasp-firmware"
"$FW/elf-sizes.sh" "$ELF"
# Leave the QEMU build in place for a later `cargo run --release`.
(cd "$FW" && CARGO_TARGET_DIR="$FW/target" cargo build --release -q)
section "firmware: done"
echo "firmware: 1 passed, 0 failed"
