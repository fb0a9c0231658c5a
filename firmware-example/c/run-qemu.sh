#!/usr/bin/env bash
# Builds the C firmware example (main.c against libeca_grasp_capi.a, arm-none-eabi-gcc +
# newlib), boots it in QEMU and checks it against the host, as ../run-qemu.sh does for the
# Rust firmware:
#   - the assets are the Rust example's default ones, made by the same commands (4 generated
#     scenes, seed 7; the shipped ECA-GraspNet C = 16 quantized at 112 x 112; scene 0 saved
#     as a raw RGB888 + f32 depth camera frame by `quantize detect --save-camera`),
#   - the firmware must exit 0 (semihosting exit status),
#   - its maps-crc32 must equal the one `quantize detect` prints for the same blob and frame,
#     and EXPECT_CRC (the value the README pins) when set,
#   - its grasps must equal the host's (row and column exactly; angle, length, width to 2
#     decimals, quality to 4).
# Then prints the memory figures: code / read-only data / data / bss of the ELF, the arena,
# and the stack high-water mark (the stack painted at reset and scanned at the end).
#
# Needs: qemu-system-arm, arm-none-eabi-gcc with newlib, the Rust target. .ci/capi.sh
# installs what is missing, then runs this.
#
# Environment (all optional):
#   CPU           cortex-m7 (default: QEMU mps2-an500, thumbv7em-none-eabihf) | cortex-m55
#                 (QEMU mps3-an547, thumbv8m.main-none-eabihf, -C target-cpu=cortex-m55: the
#                 Helium kernels)
#   SCHEDULE      tensors (default) | streamed
#   EXPECT_CRC    the maps-crc32 the README states for this run (8 hex digits)
#   CAPI_TARGET   where the static libraries and the firmware are built
#                 (default: $CARGO_TARGET_DIR/capi-fw, else ../../target/capi-fw)
#   QUANTIZE      a built `quantize` binary (default: built here, `cargo build --release -p
#                 quantize-tool`, in $CARGO_TARGET_DIR or ../../target)
#   CAPI_LIB      a prebuilt libeca_grasp_capi.a for the CPU (default: built here)
#   QEMU_TIMEOUT  seconds (default 300)
set -euo pipefail

C_DIR="$(cd "$(dirname "$0")" && pwd)"
ROOT="$(cd "$C_DIR/../.." && pwd)"
CPU="${CPU:-cortex-m7}"
SCHEDULE="${SCHEDULE:-tensors}"
QEMU_TIMEOUT="${QEMU_TIMEOUT:-300}"
HOST_TARGET="${CARGO_TARGET_DIR:-$ROOT/target}"
case "$HOST_TARGET" in /*) ;; *) HOST_TARGET="$ROOT/$HOST_TARGET" ;; esac
CAPI_TARGET="${CAPI_TARGET:-$HOST_TARGET/capi-fw}"
case "$CPU" in
    cortex-m7)
        TRIPLE=thumbv7em-none-eabihf; MACHINE=mps2-an500; LD_SCRIPT=mps2-an500.ld
        GCC_CPU=(-mcpu=cortex-m7 -mfpu=fpv5-d16 -mfloat-abi=hard -mthumb) ;;
    cortex-m55)
        TRIPLE=thumbv8m.main-none-eabihf; MACHINE=mps3-an547; LD_SCRIPT=mps3-an547.ld
        GCC_CPU=(-mcpu=cortex-m55 -mfloat-abi=hard -mthumb) ;;
    *) echo "FAIL: CPU=$CPU (cortex-m7 or cortex-m55)" >&2; exit 1 ;;
esac
case "$SCHEDULE" in
    # The tensor schedule's input is in the arena; the streamed one's in its own buffer.
    tensors) SCHEDULE_C=EG_SCHEDULE_TENSORS; INPUT_BYTES=16 ;;
    streamed) SCHEDULE_C=EG_SCHEDULE_STREAMED; INPUT_BYTES=$((112 * 112 * 4)) ;;
    *) echo "FAIL: SCHEDULE=$SCHEDULE (tensors or streamed)" >&2; exit 1 ;;
esac
WORK="$CAPI_TARGET/$CPU-$SCHEDULE"
ASSETS="$CAPI_TARGET/assets"
SIZE=112

step() { echo "== $*"; }
fail() { echo "FAIL: $*" >&2; exit 1; }
for tool in qemu-system-arm arm-none-eabi-gcc arm-none-eabi-size; do
    command -v "$tool" >/dev/null || fail "$tool not found (.ci/capi.sh installs it)"
done
mkdir -p "$WORK" "$ASSETS"
echo "configuration: ECA-GraspNet C=16 ${SIZE}x$SIZE on $CPU ($MACHINE), schedule $SCHEDULE, C API"

step "host tool and assets (the Rust example's default blob and camera frame)"
if [ -z "${QUANTIZE:-}" ]; then
    (cd "$ROOT" && cargo build --release -q -p quantize-tool)
    QUANTIZE="$HOST_TARGET/release/quantize"
fi
[ -x "$QUANTIZE" ] || fail "$QUANTIZE not built"
# The same commands and relative paths as ../run-qemu.sh (the blob records file names and
# content hashes, not folders: the same bytes as firmware-example/assets/model.egq).
cd "$ASSETS"
rm -rf synth
"$QUANTIZE" synth --out synth --count 4 --seed 7 >/dev/null
"$QUANTIZE" --weights "$ROOT/models/eca-graspnet-c16.safetensors" --calib synth --size "$SIZE" \
    --precision int8 --out model.egq >quantize.log
rm -f frame.bin
"$QUANTIZE" detect --blob model.egq --rgb synth/pcd0000r.png --depth synth/pcd0000d.tiff \
    --schedule "$SCHEDULE" --save-camera frame.bin --json "$WORK/host-detect.json" | tee "$WORK/host-detect.txt"
HOST_CRC="$(grep -oE 'maps-crc32: [0-9a-f]{8}' "$WORK/host-detect.txt" | tail -n1 | cut -d' ' -f2)"
[ -n "$HOST_CRC" ] || fail "quantize detect printed no maps-crc32"
ARENA_BYTES="$(grep -oE '\(arena [0-9]+ bytes' "$WORK/host-detect.txt" | head -n1 | grep -oE '[0-9]+')"
[ -n "$ARENA_BYTES" ] || fail "quantize detect printed no arena size"
echo "host maps-crc32: $HOST_CRC (arena $ARENA_BYTES bytes)"
if [ -n "${EXPECT_CRC:-}" ]; then
    [ "$HOST_CRC" = "$EXPECT_CRC" ] || fail "host maps-crc32 $HOST_CRC is not the README's pinned $EXPECT_CRC"
    echo "host maps-crc32 equals the README's pinned value $EXPECT_CRC"
fi

step "static library for $TRIPLE (-C target-cpu=$CPU; LTO, one codegen unit, panic = abort)"
if [ -z "${CAPI_LIB:-}" ]; then
    (cd "$ROOT" && RUSTFLAGS="-C target-cpu=$CPU" CARGO_TARGET_DIR="$CAPI_TARGET/lib-$CPU" \
        CARGO_PROFILE_RELEASE_LTO=fat CARGO_PROFILE_RELEASE_CODEGEN_UNITS=1 \
        CARGO_PROFILE_RELEASE_PANIC=abort \
        cargo build -q -p eca-grasp-capi --release --target "$TRIPLE")
    CAPI_LIB="$CAPI_TARGET/lib-$CPU/$TRIPLE/release/libeca_grasp_capi.a"
fi
[ -f "$CAPI_LIB" ] || fail "$CAPI_LIB not built"

step "C firmware (arm-none-eabi-gcc $(arm-none-eabi-gcc -dumpversion), newlib-nano)"
CFLAGS=("${GCC_CPU[@]}" -O2 -g -std=c11 -Wall -Wextra -Werror -ffunction-sections -fdata-sections
    -I"$ROOT/capi/include")
ELF="$WORK/eca-grasp-c.elf"
arm-none-eabi-gcc "${CFLAGS[@]}" -DSCHEDULE="$SCHEDULE_C" -DARENA_BYTES="$ARENA_BYTES" \
    -DINPUT_BYTES="$INPUT_BYTES" -c "$C_DIR/main.c" -o "$WORK/main.o"
arm-none-eabi-gcc "${CFLAGS[@]}" -c "$C_DIR/startup.c" -o "$WORK/startup.o"
arm-none-eabi-gcc "${CFLAGS[@]}" -DBLOB_PATH="\"$ASSETS/model.egq\"" -DFRAME_PATH="\"$ASSETS/frame.bin\"" \
    -c "$C_DIR/assets.S" -o "$WORK/assets.o"
# The link line: startup and vectors of our own (-nostartfiles), newlib-nano for memcpy and
# friends, the static library last.
arm-none-eabi-gcc "${GCC_CPU[@]}" -nostartfiles --specs=nano.specs -Wl,--gc-sections -Wl,-z,noexecstack \
    -L"$C_DIR" -T "$LD_SCRIPT" -Wl,-Map="$WORK/eca-grasp-c.map" \
    "$WORK/main.o" "$WORK/startup.o" "$WORK/assets.o" "$CAPI_LIB" -o "$ELF"

step "C firmware under QEMU ($MACHINE, $CPU)"
STATUS=0
START=$(date +%s.%N)
timeout -k 10 "$QEMU_TIMEOUT" qemu-system-arm -machine "$MACHINE" -cpu "$CPU" -nographic \
    -semihosting-config enable=on,target=native -serial null -monitor none -kernel "$ELF" \
    > "$WORK/qemu.log" 2>&1 || STATUS=$?
END=$(date +%s.%N)
cat "$WORK/qemu.log"
[ "$STATUS" -ne 124 ] && [ "$STATUS" -ne 137 ] || fail "QEMU ran past ${QEMU_TIMEOUT}s"
[ "$STATUS" -eq 0 ] || fail "the C firmware exited with status $STATUS"
FW_CRC="$(grep -oE 'maps-crc32: [0-9a-f]{8}' "$WORK/qemu.log" | tail -n1 | cut -d' ' -f2)"
[ -n "$FW_CRC" ] || fail "the C firmware printed no maps-crc32"
[ "$FW_CRC" = "$HOST_CRC" ] || fail "maps-crc32 differs: C firmware $FW_CRC, host $HOST_CRC"
echo "maps-crc32 matches the host: $FW_CRC (QEMU wall time $(awk -v a="$START" -v b="$END" 'BEGIN { printf "%.1f", b - a }') s)"
# The grasps, compared as ../run-qemu.sh compares the Rust firmware's.
grep -oE 'grasp [0-9]+: row .*' "$WORK/qemu.log" \
    | sed -E 's/grasp ([0-9]+): row ([^ ]+) col ([^ ]+) angle ([^ ]+) deg length ([^ ]+) px width ([^ ]+) px quality ([^ ]+)/\1 \2 \3 \4 \5 \6 \7/' \
    > "$WORK/fw-grasps.txt"
awk '/^ *[0-9]+ +[-0-9.]+ +[-0-9.]+ +[-0-9.]+ +[-0-9.]+ +[-0-9.]+ +[-0-9.]+/ { print $1, $2, $3, $4, $5, $6, $7 }' \
    "$WORK/host-detect.txt" > "$WORK/host-grasps.txt"
FW_N=$(grep -oE 'grasps: [0-9]+' "$WORK/qemu.log" | tail -n1 | cut -d' ' -f2)
[ -n "$FW_N" ] || fail "the C firmware printed no grasp count"
[ "$(wc -l < "$WORK/fw-grasps.txt")" -eq "$FW_N" ] || fail "the C firmware announced $FW_N grasps and printed $(wc -l < "$WORK/fw-grasps.txt")"
HOST_N=$(wc -l < "$WORK/host-grasps.txt")
[ "$FW_N" -eq "$HOST_N" ] || fail "the host found $HOST_N grasps, the C firmware $FW_N"
awk 'NR == FNR { h[$1] = $0; next }
     { split(h[$1], a, " ");
       if (!($1 in h) || a[2] != $2 || a[3] != $3 ||
           sprintf("%.2f", $4) != sprintf("%.2f", a[4]) || sprintf("%.2f", $5) != sprintf("%.2f", a[5]) ||
           sprintf("%.2f", $6) != sprintf("%.2f", a[6]) || sprintf("%.4f", $7) != sprintf("%.4f", a[7])) {
         printf "grasp %s: C firmware %s, host %s\n", $1, $0, h[$1]; bad = 1 } }
     END { exit bad }' "$WORK/host-grasps.txt" "$WORK/fw-grasps.txt" \
    || fail "the C firmware's grasps differ from the host's"
echo "grasps match the host: $FW_N"

step "figures"
arm-none-eabi-size -B "$ELF" | sed 's/^/  /'
sec() { arm-none-eabi-size -A "$ELF" | awk -v s="$1" '$1 == s { print $2 }' | head -n1; }
VEC=$(sec .vectors) TEXT=$(sec .text) RODATA=$(sec .rodata) EXIDX=$(sec .ARM.exidx)
ASSET=$(sec .assets) DATA=$(sec .data) BSS=$(sec .bss) ARENA=$(sec .arena) FRAMEB=$(sec .frame)
echo "flash: $((VEC + TEXT + RODATA + ${EXIDX:-0} + ASSET + DATA)) bytes (vectors + text $((VEC + TEXT)), rodata $((RODATA + ${EXIDX:-0})), assets (blob + frame) $ASSET, data image $DATA)"
echo "ram (static): .data $DATA, .bss $BSS (the eg_model + eg_runner storage and the rest), .arena $ARENA, .frame $FRAMEB"
grep -E '^ram:' "$WORK/qemu.log" | sed 's/^/  /'
echo "C firmware OK"
