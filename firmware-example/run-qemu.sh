#!/usr/bin/env bash
# Builds the assets with the host tool, builds the firmware, boots it in QEMU (mps2-an500,
# Cortex-M7), decodes its defmt log and checks it against the host:
#   - the firmware must exit 0 (semihosting exit status),
#   - its `maps-crc32` must equal the one `quantize detect` prints for the same blob and frame,
#   - (Cortex-M7) its grasp message on UART0 (captured with `-serial file:`, decoded by
#     `quantize listen --file`) must carry exactly (f32 for f32) the host's grasps.
# Then reports the instruction count of one frame (QEMU TCG plugin in ../shared/tools/qemu-insn;
# QEMU has no cycle model, so instructions are the cost figure) and the memory figures.
#
# Needs: qemu-system-arm, defmt-print, the thumbv7em-none-eabihf target, a C compiler for the
# plugin (optional: without one the instruction count is skipped, not failed).
# .ci/firmware.sh installs what is missing, then runs this.
#
# Environment (all optional):
#   CPU            cortex-m7 | cortex-m55    (default: cortex-m7 on QEMU's mps2-an500;
#                  cortex-m55: thumbv8m.main-none-eabihf with -C target-cpu=cortex-m55, which
#                  selects the Helium kernels, on QEMU's mps3-an547, memory/mps3-an547.x)
#   SCHEDULE       tensors | streamed        (default: tensors; streamed: eca_grasp::stream)
#   MEMORY         full | h743               (default: full, QEMU's memories; h743: the link is
#                  limited to an STM32H743's regions: arena in 512 KiB, frame in 288 KiB,
#                  stack and the rest in 128 KiB, so it fails if anything does not fit)
#   ARCH           eca-graspnet | grconvnet3 | ggcnn | ggcnn2   (default: eca-graspnet; the
#                  GG-CNNs are depth only: 1 input channel, the others RGB-D)
#   CHANNELS       C of the network          (default: 16; 32 for ggcnn, the published width)
#   SIZE           input height and width    (default: 112; 224 for grconvnet3, 300 for ggcnn
#                  and ggcnn2: their published inputs)
#   WEIGHTS        safetensors to quantize   (default: models/eca-graspnet-c16.safetensors
#                  for ECA-GraspNet C = 16; for grconvnet3, ggcnn, ggcnn2 at the published C
#                  the shared published model, $SHARED_DIR/models/grconvnet3_cornell_rgbd_ch16,
#                  ggcnn_cornell_depth, ggcnn2_cornell_depth .safetensors; for another C of
#                  eca-graspnet or grconvnet3, seeded random weights with BatchNorm statistics
#                  measured on generated scenes, made by tests/examples/random_weights.rs)
#   CALIB          calibration images        (default: 4 generated scenes, `quantize synth`;
#                  or a Cornell folder such as ../shared/cornell)
#   FRAME          camera | quantized        (default: camera with MEMORY=full, quantized with
#                  h743): camera embeds the raw RGB888 + f32 depth frame (`detect
#                  --save-camera`, 2.1 MiB for 640 x 480), pre-processed on the device;
#                  quantized embeds the network input made on the host (`--save-frame`)
#   IMAGE          a Cornell-format sample path without suffix, e.g. ../shared/cornell/pcd0100
#                  (reads IMAGEr.png and IMAGEd.tiff)  (default: generated scene 0)
#   SHARED_DIR     shared data folder        (default: $ECA_GRASP_SHARED, else ../shared)
#   EXPECT_CRC     the maps-crc32 the README states for this run (8 hex digits; default: none):
#                  the host's and the firmware's must both equal it, not only each other
#   PACK           portable | m55            (default: m55 on cortex-m55, else portable): the
#                  blob's weight packing (`quantize --pack`); the host unpacks it for its run
#   PRECISION      int8 | int16 | auto       (default: int8, the baseline the instruction figures
#                  compare with CMSIS-NN's, not the quantizer's default, auto): the blob's
#                  activation precision (`quantize --precision`, always passed); the firmware is
#                  built with FW_INT16 set to the
#                  blob's int16 tensors (`quantize inspect`), so its arena is planned for them
#                  (either schedule: the streamed plan sizes its int16 rows at two bytes).
#   ARENA_BUDGET   bytes or Nx               (PRECISION=auto only; default: the quantizer's,
#                  the all-int8 streamed arena, or with ARENA_SCHEDULE=tensors 1.5 x the
#                  all-int8 tensor arena)
#   ARENA_SCHEDULE tensors | streamed        (PRECISION=auto only; default: the quantizer's,
#                  streamed): the schedule whose arena the budget bounds (`quantize
#                  --arena-schedule`)
#   WEIGHT_ROUNDING nearest | gptq | gptq-sequential  (default: nearest): the weights' int8
#                  codes (`quantize --weight-rounding`)
#   EXPECT_REFUSED=1  the firmware must refuse the blob when it prepares it (a blob packed for
#                  another target: exit status 4 and a WeightLayout error in its log) instead
#                  of running it; EXPECT_REFUSED=precision: refuse it at boot because its
#                  int16 tensors are not the ones the arena was planned for (exit status 8, a
#                  PrecisionMismatch error; with FW_INT16_BUILD naming other tensors);
#                  EXPECT_REFUSED=int16: an int8 build (FW_INT16_BUILD=none: no int16
#                  kernels linked) refuses an int16 blob when it prepares it (exit status 4,
#                  an Int16Unsupported error)
#   FW_INT16_BUILD the int16 tensors to build the firmware for, in place of the blob's
#                  (`none` for none): to check that a mismatched blob is refused
#   STREAM_BUDGET  bytes                     (SCHEDULE=streamed only; default: none, the
#                  smallest plan): the streamed plan that recomputes least within this arena
#                  (`quantize inspect --stream-budget`); the firmware is built with FW_KEEP set
#                  to its keep mask, and the host runs the same plan (`detect --stream-budget`)
#   FIGURES=0      skip the instruction-count runs behind the figures (the skip-inference and
#                  skip-frame builds and boots; FIRMWARE_DETAIL's too): the run checks the maps
#                  and grasps only (default 1)
#   MAX_FRAME_INSNS  fail when the frame (network + decoding) takes more instructions
#                  (needs the figures)
#   QEMU_TIMEOUT   seconds per QEMU run      (default: 300)
#   FIRMWARE_DETAIL=1  also split the frame's instructions into network and grasp decoding
#                  (one more build and QEMU run)
set -euo pipefail

FW="$(cd "$(dirname "$0")" && pwd)"
ROOT="$(cd "$FW/.." && pwd)"
SCHEDULE="${SCHEDULE:-tensors}"
MEMORY="${MEMORY:-full}"
ARCH="${ARCH:-eca-graspnet}"
case "$ARCH" in
    eca-graspnet) ARCH_NAME=ECA-GraspNet; PUBLISHED_C=16; DEFAULT_SIZE=112 ;;
    grconvnet3) ARCH_NAME=GR-ConvNet3; PUBLISHED_C=16; DEFAULT_SIZE=224 ;;
    ggcnn) ARCH_NAME=GG-CNN; PUBLISHED_C=32; DEFAULT_SIZE=300 ;;
    ggcnn2) ARCH_NAME=GG-CNN2; PUBLISHED_C=16; DEFAULT_SIZE=300 ;;
    *) echo "FAIL: ARCH=$ARCH (eca-graspnet, grconvnet3, ggcnn or ggcnn2)" >&2; exit 1 ;;
esac
CHANNELS="${CHANNELS:-$PUBLISHED_C}"
SIZE="${SIZE:-$DEFAULT_SIZE}"
CPU="${CPU:-cortex-m7}"
case "$CPU" in
    cortex-m7) TRIPLE=thumbv7em-none-eabihf; MACHINE=mps2-an500 ;;
    cortex-m55) TRIPLE=thumbv8m.main-none-eabihf; MACHINE=mps3-an547 ;;
    *) echo "FAIL: CPU=$CPU (cortex-m7 or cortex-m55)" >&2; exit 1 ;;
esac
if [ "$CPU" = cortex-m55 ]; then PACK="${PACK:-m55}"; else PACK="${PACK:-portable}"; fi
case "$PACK" in portable | m55) ;; *) echo "FAIL: PACK=$PACK (portable or m55)" >&2; exit 1 ;; esac
[ "$CPU" = cortex-m7 ] || [ "${MEMORY:-full}" = full ] || { echo "FAIL: MEMORY=$MEMORY is a Cortex-M7 (STM32H743) map" >&2; exit 1; }
case "$SCHEDULE" in tensors | streamed) ;; *) echo "FAIL: SCHEDULE=$SCHEDULE (tensors or streamed)" >&2; exit 1 ;; esac
PRECISION="${PRECISION:-int8}"
case "$PRECISION" in int8 | int16 | auto) ;; *) echo "FAIL: PRECISION=$PRECISION (int8, int16 or auto)" >&2; exit 1 ;; esac
[ -z "${ARENA_BUDGET:-}" ] || [ "$PRECISION" = auto ] || { echo "FAIL: ARENA_BUDGET is for PRECISION=auto" >&2; exit 1; }
[ -z "${ARENA_SCHEDULE:-}" ] || [ "$PRECISION" = auto ] || { echo "FAIL: ARENA_SCHEDULE is for PRECISION=auto" >&2; exit 1; }
case "${ARENA_SCHEDULE:-streamed}" in tensors | streamed) ;; *) echo "FAIL: ARENA_SCHEDULE=$ARENA_SCHEDULE (tensors or streamed)" >&2; exit 1 ;; esac
WEIGHT_ROUNDING="${WEIGHT_ROUNDING:-nearest}"
case "$WEIGHT_ROUNDING" in nearest | gptq | gptq-sequential) ;; *) echo "FAIL: WEIGHT_ROUNDING=$WEIGHT_ROUNDING (nearest, gptq or gptq-sequential)" >&2; exit 1 ;; esac
[ -z "${STREAM_BUDGET:-}" ] || [ "$SCHEDULE" = streamed ] || { echo "FAIL: STREAM_BUDGET is for SCHEDULE=streamed" >&2; exit 1; }
case "$MEMORY" in full | h743) ;; *) echo "FAIL: MEMORY=$MEMORY (full or h743)" >&2; exit 1 ;; esac
if [ "$MEMORY" = full ]; then FRAME="${FRAME:-camera}"; else FRAME="${FRAME:-quantized}"; fi
case "$FRAME" in camera | quantized) ;; *) echo "FAIL: FRAME=$FRAME (camera or quantized)" >&2; exit 1 ;; esac
SHARED_DIR="${SHARED_DIR:-${ECA_GRASP_SHARED:-$ROOT/../shared}}"
# Paths given relative to the caller's folder (the script works in $FW below).
abs_path() { case "$1" in /* | "") echo "$1" ;; *) echo "$PWD/$1" ;; esac; }
SHARED_DIR="$(abs_path "$SHARED_DIR")"
WEIGHTS="$(abs_path "${WEIGHTS:-}")"
IMAGE="$(abs_path "${IMAGE:-}")"
CALIB="$(abs_path "${CALIB:-}")"
QEMU_TIMEOUT="${QEMU_TIMEOUT:-300}"
# The firmware's SPEC (src/main.rs) is built from these (build.rs).
export FW_ARCH="$ARCH" FW_CHANNELS="$CHANNELS" FW_SIZE="$SIZE" FW_MEMORY="$MEMORY"
ELF_NAME=eca-grasp-firmware
FW_TARGET="$FW/target"  # the firmware's own target dir, whatever the caller's CARGO_TARGET_DIR
WORK="$FW_TARGET/qemu-run"
HOST_TARGET="${CARGO_TARGET_DIR:-$ROOT/target}"
case "$HOST_TARGET" in /*) ;; *) HOST_TARGET="$ROOT/$HOST_TARGET" ;; esac

step() { echo "== $*"; }
fail() { echo "FAIL: $*" >&2; exit 1; }

for tool in qemu-system-arm defmt-print; do
    command -v "$tool" >/dev/null || fail "$tool not found (.ci/firmware.sh installs it)"
done
mkdir -p "$WORK" "$FW/assets"
if [ -z "${WEIGHTS:-}" ]; then
    if [ "$CHANNELS" = "$PUBLISHED_C" ]; then
        case "$ARCH" in
            eca-graspnet) WEIGHTS="$ROOT/models/eca-graspnet-c16.safetensors" ;;
            grconvnet3) WEIGHTS="$SHARED_DIR/models/grconvnet3_cornell_rgbd_ch16.safetensors" ;;
            *) WEIGHTS="$SHARED_DIR/models/${ARCH}_cornell_depth.safetensors" ;;
        esac
    else
        case "$ARCH" in
            ggcnn | ggcnn2) fail "ARCH=$ARCH has trained weights only for C = $PUBLISHED_C (set WEIGHTS for C = $CHANNELS)" ;;
        esac
        WEIGHTS="$WORK/random-$ARCH-c$CHANNELS-$SIZE.safetensors"
        if [ ! -f "$WEIGHTS" ]; then
            step "seeded random weights, C = $CHANNELS (no trained model: BatchNorm measured on generated scenes)"
            (cd "$ROOT" && cargo run --release -q -p eca-grasp-tests --example random_weights -- \
                "$ARCH" "$CHANNELS" "$SIZE" 3 "$WEIGHTS")
        fi
    fi
fi
[ -f "$WEIGHTS" ] || fail "weights $WEIGHTS not found"
echo "configuration: $ARCH_NAME C=$CHANNELS ${SIZE}x$SIZE on $CPU ($MACHINE), schedule $SCHEDULE, memory map $MEMORY, frame $FRAME, weights packed $PACK, precision $PRECISION${ARENA_BUDGET:+ (arena budget $ARENA_BUDGET)}${ARENA_SCHEDULE:+ (budget on the $ARENA_SCHEDULE arena)}, weight rounding $WEIGHT_ROUNDING${STREAM_BUDGET:+, streamed plan within $STREAM_BUDGET bytes}"

step "host tool and assets"
(cd "$ROOT" && cargo build --release -p quantize-tool)
QUANTIZE="$HOST_TARGET/release/quantize"
[ -x "$QUANTIZE" ] || fail "$QUANTIZE not built"
# Paths relative to $FW (the blob's metadata records file names and content hashes, not
# folders, so the blob is the same bytes from any folder on any machine).
REL_WORK="target/qemu-run"
cd "$FW"
rm -rf "$REL_WORK/synth"
"$QUANTIZE" synth --out "$REL_WORK/synth" --count 4 --seed 7
"$QUANTIZE" --weights "$WEIGHTS" --calib "${CALIB:-$REL_WORK/synth}" --size "$SIZE" \
    --pack "$PACK" --precision "$PRECISION" ${ARENA_BUDGET:+--arena-budget "$ARENA_BUDGET"} \
    ${ARENA_SCHEDULE:+--arena-schedule "$ARENA_SCHEDULE"} --weight-rounding "$WEIGHT_ROUNDING" \
    --out assets/model.egq
# The blob's int16 tensors, for the firmware's arena plan (build.rs reads FW_INT16).
"$QUANTIZE" inspect assets/model.egq > "$WORK/inspect.txt"
FW_INT16="$(sed -n 's/^int16 tensors (a firmware.s FW_INT16; 0 is the input): //p' "$WORK/inspect.txt")"
case ",$FW_INT16," in *,0,*) INPUT_PRECISION=int16 ;; *) INPUT_PRECISION=int8 ;; esac
if [ "$PRECISION" != int8 ]; then
    [ -n "$FW_INT16" ] || fail "PRECISION=$PRECISION gave a blob without int16 tensors"
    grep -E '^precision:' "$WORK/inspect.txt" || true
    echo "int16 tensors: $FW_INT16"
fi
if [ -n "${FW_INT16_BUILD:-}" ]; then
    echo "the blob's int16 tensors: ${FW_INT16:-none}; the firmware is built for: $FW_INT16_BUILD"
    FW_INT16="$FW_INT16_BUILD"
    [ "$FW_INT16" != none ] || FW_INT16=""
fi
export FW_INT16
# The streamed plan's keep mask within STREAM_BUDGET, for the firmware's plan (build.rs reads
# FW_KEEP); the host runs the same plan.
FW_KEEP=0x0
if [ -n "${STREAM_BUDGET:-}" ]; then
    "$QUANTIZE" inspect assets/model.egq --stream-budget "$STREAM_BUDGET" > "$WORK/inspect-budget.txt"
    grep -E "^plan: schedule streamed within" "$WORK/inspect-budget.txt" || fail "inspect printed no budgeted plan"
    FW_KEEP="$(sed -n 's/^plan: schedule streamed within .*, keep mask \(0x[0-9a-f]*\) .*/\1/p' "$WORK/inspect-budget.txt")"
    [ -n "$FW_KEEP" ] || fail "inspect printed no keep mask for STREAM_BUDGET=$STREAM_BUDGET"
    echo "streamed plan within $STREAM_BUDGET bytes: keep mask $FW_KEEP"
fi
export FW_KEEP
if [ -n "${IMAGE:-}" ]; then
    RGB="${IMAGE}r.png"; DEPTH="${IMAGE}d.tiff"
    [ -f "$RGB" ] && [ -f "$DEPTH" ] || fail "IMAGE=$IMAGE: ${RGB} or ${DEPTH} not found"
else
    RGB="$REL_WORK/synth/pcd0000r.png"; DEPTH="$REL_WORK/synth/pcd0000d.tiff"
fi
SAVE=(--save-frame assets/frame.bin)
[ "$FRAME" = camera ] && SAVE=(--save-camera assets/frame.bin)
rm -f assets/frame.bin
"$QUANTIZE" detect --blob assets/model.egq --rgb "$RGB" --depth "$DEPTH" \
    --schedule "$SCHEDULE" ${STREAM_BUDGET:+--stream-budget "$STREAM_BUDGET"} "${SAVE[@]}" --json "$WORK/host-detect.json" | tee "$WORK/host-detect.txt"
HOST_CRC="$(grep -oE 'maps-crc32: [0-9a-f]{8}' "$WORK/host-detect.txt" | tail -n1 | cut -d' ' -f2)"
[ -n "$HOST_CRC" ] || fail "quantize detect printed no maps-crc32"
echo "host maps-crc32: $HOST_CRC"
if [ -n "${EXPECT_CRC:-}" ]; then
    [ "$HOST_CRC" = "$EXPECT_CRC" ] \
        || fail "maps-crc32 $HOST_CRC is not the README's pinned $EXPECT_CRC (re-measure and re-pin both with the reason)"
    echo "host maps-crc32 equals the README's pinned value $EXPECT_CRC"
fi

# The instruction-count plugin (optional).
PLUGIN="$WORK/libinsn_count.so"
PLUGIN_SRC="$SHARED_DIR/tools/qemu-insn/insn_count.c"
if [ -f "$PLUGIN_SRC" ] && command -v cc >/dev/null; then
    cc -O2 -shared -fPIC -o "$PLUGIN" "$PLUGIN_SRC" || PLUGIN=""
else
    echo "note: no $PLUGIN_SRC or no C compiler: instruction counts skipped"
    PLUGIN=""
fi

# fw_build FEATURES...: builds the QEMU firmware with extra features, prints the ELF path.
fw_build() {
    local features="$1" suffix="${1:-full}"
    (cd "$FW" && CARGO_TARGET_DIR="$FW_TARGET" cargo build --release --target "$TRIPLE" ${features:+--features "$features"}) >&2
    local elf="$FW_TARGET/$TRIPLE/release/$ELF_NAME"
    cp "$elf" "$WORK/$ELF_NAME-$suffix.elf"
    echo "$WORK/$ELF_NAME-$suffix.elf"
}

# qemu_run NAME FEATURES: builds, boots under QEMU through `cargo run` (the runner of
# .cargo/config.toml, with UART0 captured into $WORK/NAME.uart instead of `-serial null`),
# decodes the defmt log into $WORK/NAME.log, returns QEMU's status; the instruction count
# (if any) lands in $WORK/NAME.insns.
RUNNER_VAR="CARGO_TARGET_$(echo "$TRIPLE" | tr 'a-z.-' 'A-Z__')_RUNNER"
qemu_run() {
    local name="$1" features="$2"
    [ "$SCHEDULE" = streamed ] && features="${features:+$features,}streamed"
    [ -n "$FW_INT16" ] && features="${features:+$features,}int16"
    fw_build "$features" >/dev/null
    local plugin_args=()
    rm -f "$WORK/$name.insns" "$WORK/$name.uart"
    [ -n "$PLUGIN" ] && plugin_args=(-plugin "$PLUGIN" -d plugin -D "$WORK/$name.insns")
    local status=0
    (cd "$FW" && export "$RUNNER_VAR=qemu-system-arm -machine $MACHINE -cpu $CPU -nographic -semihosting-config enable=on,target=native -serial file:$WORK/$name.uart -kernel" \
        && CARGO_TARGET_DIR="$FW_TARGET" timeout -k 10 "$QEMU_TIMEOUT" \
        cargo run --release --target "$TRIPLE" ${features:+--features "$features"} -- "${plugin_args[@]}") \
        > "$WORK/$name.defmt" || status=$?
    defmt-print -e "$WORK/$ELF_NAME-${features:-full}.elf" < "$WORK/$name.defmt" > "$WORK/$name.log" || true
    return "$status"
}

insns_of() { [ -f "$WORK/$1.insns" ] && grep -oE 'insns: [0-9]+' "$WORK/$1.insns" | tail -n1 | cut -d' ' -f2; }

step "firmware under QEMU ($MACHINE, $CPU; schedule $SCHEDULE, memory $MEMORY)"
START=$(date +%s.%N)
STATUS=0
qemu_run full "" || STATUS=$?
END=$(date +%s.%N)
cat "$WORK/full.log"
[ "$STATUS" -ne 124 ] && [ "$STATUS" -ne 137 ] || fail "QEMU ran past ${QEMU_TIMEOUT}s"
if [ "${EXPECT_REFUSED:-}" = int16 ]; then
    [ "$STATUS" -eq 4 ] || fail "the int8 build ran an int16 blob (status $STATUS, expected 4: refused at prepare time)"
    grep -q "Int16Unsupported" "$WORK/full.log" || fail "the firmware's log names no Int16Unsupported error"
    echo "PASS: the $CPU build without int16 kernels refused the blob with a typed error (status 4, $(grep -oE 'Int16Unsupported[^}]*}' "$WORK/full.log" | head -n1))"
    exit 0
fi
if [ "${EXPECT_REFUSED:-}" = precision ]; then
    [ "$STATUS" -eq 8 ] || fail "the firmware ran a blob whose int16 tensors are not its arena's (status $STATUS, expected 8: refused at boot)"
    grep -q "PrecisionMismatch" "$WORK/full.log" || fail "the firmware's log names no PrecisionMismatch error"
    echo "PASS: $CPU refused the blob with a typed error (status 8, $(grep -oE 'PrecisionMismatch[^}]*}' "$WORK/full.log" | head -n1))"
    exit 0
fi
if [ -n "${EXPECT_REFUSED:-}" ]; then
    [ "$STATUS" -eq 4 ] || fail "the firmware ran a blob packed for $PACK on $CPU (status $STATUS, expected 4: refused at prepare time)"
    grep -q "WeightLayout" "$WORK/full.log" || fail "the firmware's log names no WeightLayout error"
    echo "PASS: $CPU refused the blob packed for $PACK with a typed error (status 4, $(grep -oE 'WeightLayout[^}]*}' "$WORK/full.log" | head -n1))"
    exit 0
fi
[ "$STATUS" -eq 0 ] || fail "firmware exited with status $STATUS"
FW_CRC="$(grep -oE 'maps-crc32: [0-9a-f]{8}' "$WORK/full.log" | tail -n1 | cut -d' ' -f2)"
[ -n "$FW_CRC" ] || fail "the firmware printed no maps-crc32"
[ "$FW_CRC" = "$HOST_CRC" ] || fail "maps-crc32 differs: firmware $FW_CRC, host $HOST_CRC"
if [ "$SCHEDULE" = streamed ]; then
    grep -qE "keep mask $FW_KEEP\)" "$WORK/full.log" || fail "the firmware's streamed plan does not log keep mask $FW_KEEP"
fi
echo "maps-crc32 matches the host: $FW_CRC (QEMU wall time $(awk -v a="$START" -v b="$END" 'BEGIN { printf "%.1f", b - a }') s)"
# The grasps: each one the firmware logs must be the host's grasp of the same rank (row and
# column exactly; angle, length, width as printed to 2 decimals, quality to 4).
grep -oE 'grasp [0-9]+: row .*' "$WORK/full.log" \
    | sed -E 's/grasp ([0-9]+): row ([^ ]+) col ([^ ]+) angle ([^ ]+) deg length ([^ ]+) px width ([^ ]+) px quality ([^ ]+)/\1 \2 \3 \4 \5 \6 \7/' \
    > "$WORK/fw-grasps.txt"
awk '/^ *[0-9]+ +[-0-9.]+ +[-0-9.]+ +[-0-9.]+ +[-0-9.]+ +[-0-9.]+ +[-0-9.]+/ { print $1, $2, $3, $4, $5, $6, $7 }' \
    "$WORK/host-detect.txt" > "$WORK/host-grasps.txt"
FW_N=$(grep -oE 'grasps: [0-9]+' "$WORK/full.log" | tail -n1 | cut -d' ' -f2)
[ -n "$FW_N" ] || fail "the firmware printed no grasp count"
[ "$(wc -l < "$WORK/fw-grasps.txt")" -eq "$FW_N" ] || fail "the firmware announced $FW_N grasps and logged $(wc -l < "$WORK/fw-grasps.txt")"
awk 'NR == FNR { h[$1] = $0; next }
     { split(h[$1], a, " ");
       if (!($1 in h) || a[2] != $2 || a[3] != $3 ||
           sprintf("%.2f", $4) != sprintf("%.2f", a[4]) || sprintf("%.2f", $5) != sprintf("%.2f", a[5]) ||
           sprintf("%.2f", $6) != sprintf("%.2f", a[6]) || sprintf("%.4f", $7) != sprintf("%.4f", a[7])) {
         printf "grasp %s: firmware %s, host %s\n", $1, $0, h[$1]; bad = 1 } }
     END { exit bad }' "$WORK/host-grasps.txt" "$WORK/fw-grasps.txt" \
    || fail "the firmware's grasps differ from the host's"
HOST_N=$(wc -l < "$WORK/host-grasps.txt")
[ "$FW_N" -ge 1 ] || [ "$HOST_N" -eq 0 ] || fail "the host found $HOST_N grasps, the firmware none"
echo "grasps match the host: $FW_N (host printed $HOST_N)"
# The grasp message on UART0 (Cortex-M7; the AN547 build sends none): decoded by
# `quantize listen` (COBS, CRC-32, version), one good frame, error 0, the firmware's grasp
# count, and each grasp exactly the host's of the same rank (the f32 values through JSON).
if [ "$CPU" = cortex-m7 ]; then
    [ -s "$WORK/full.uart" ] || fail "the firmware sent nothing on UART0 ($WORK/full.uart)"
    "$QUANTIZE" listen --file "$WORK/full.uart" --json "$WORK/uart.jsonl" | tee "$WORK/uart.txt" \
        || fail "quantize listen found a bad frame in $WORK/full.uart"
    [ "$(wc -l < "$WORK/uart.jsonl")" -eq 1 ] || fail "UART0 carried $(wc -l < "$WORK/uart.jsonl") messages, not 1"
    grep -qE '"sequence":0,"cycles":0,"error":0,' "$WORK/uart.jsonl" \
        || fail "the UART message is not sequence 0, cycles 0, error 0: $(cat "$WORK/uart.jsonl")"
    # One "KEY VALUE" line per grasp field, in order, from each JSON file.
    json_fields() { grep -oE '"(row|col|angle|length|width|quality)": ?[-0-9.eE+]+' "$1" | sed -E 's/^"([a-z]+)": ?/\1 /'; }
    json_fields "$WORK/uart.jsonl" > "$WORK/uart-fields.txt"
    # (the host's from its "grasps" list on: its top level has a "width" too)
    sed -n '/"grasps"/,$p' "$WORK/host-detect.json" > "$WORK/host-grasps.json"
    json_fields "$WORK/host-grasps.json" > "$WORK/host-fields.txt"
    UART_N=$(( $(wc -l < "$WORK/uart-fields.txt") / 6 ))
    [ "$UART_N" -eq "$FW_N" ] || fail "the UART message carries $UART_N grasps, the log $FW_N"
    awk 'NR == FNR { hk[FNR] = $1; hv[FNR] = $2; next }
         { if (hk[FNR] != $1 || hv[FNR] + 0 != $2 + 0) {
             printf "grasp %d %s: UART %s, host %s\n", int((FNR - 1) / 6) + 1, $1, $2, hv[FNR]; bad = 1 } }
         END { exit bad }' "$WORK/host-fields.txt" "$WORK/uart-fields.txt" \
        || fail "the UART's grasps differ from the host's"
    echo "UART grasps equal the host's exactly: $UART_N ($(stat -c %s "$WORK/full.uart") bytes on UART0)"
fi

step "figures"
FULL_FEATURES=""
[ "$SCHEDULE" = streamed ] && FULL_FEATURES=streamed
[ -n "$FW_INT16" ] && FULL_FEATURES="${FULL_FEATURES:+$FULL_FEATURES,}int16"
FULL_ELF="$WORK/$ELF_NAME-${FULL_FEATURES:-full}.elf"
"$FW/elf-sizes.sh" "$FULL_ELF"
echo "  of which the blob $(stat -c %s "$FW/assets/model.egq") bytes and the frame $(stat -c %s "$FW/assets/frame.bin") bytes (section .assets, $FRAME frame)"
ratio() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.3f", a / b }'; }
grep -E 'arena:|ram:' "$WORK/full.log" | sed 's/^/  /' || true
MACS="$(grep -oE '[0-9]+ MACs per frame' "$WORK/full.log" | head -n1 | cut -d' ' -f1)"

FIGURES="${FIGURES:-1}"
[ -z "${MAX_FRAME_INSNS:-}" ] || [ "$FIGURES" = 1 ] || fail "MAX_FRAME_INSNS needs the figures (FIGURES=1)"
[ -z "${MAX_FRAME_INSNS:-}" ] || [ -n "$PLUGIN" ] || fail "MAX_FRAME_INSNS needs the instruction-count plugin"
if [ "$FIGURES" != 1 ]; then
    echo "instruction-count runs skipped (FIGURES=$FIGURES)"
elif [ -n "$PLUGIN" ]; then
    STATUS=0
    qemu_run skip skip-inference || STATUS=$?
    [ "$STATUS" -eq 0 ] || { cat "$WORK/skip.log"; fail "skip-inference firmware exited with status $STATUS"; }
    FULL_I=$(insns_of full); SKIP_I=$(insns_of skip)
    if [ -n "$FULL_I" ] && [ -n "$SKIP_I" ] && [ -n "$MACS" ]; then
        FRAME_I=$((FULL_I - SKIP_I))
        echo "instructions: $FULL_I whole run, $SKIP_I without inference => $FRAME_I per frame (network + grasp decoding)"
        echo "instructions per MAC: $(ratio "$FRAME_I" "$MACS") ($MACS MACs per frame; QEMU counts instructions exactly and has no cycle model)"
        if [ -n "${MAX_FRAME_INSNS:-}" ]; then
            [ "$FRAME_I" -le "$MAX_FRAME_INSNS" ] || fail "the frame took $FRAME_I instructions, more than MAX_FRAME_INSNS=$MAX_FRAME_INSNS"
            echo "within MAX_FRAME_INSNS=$MAX_FRAME_INSNS"
        fi
        STATUS=0
        qemu_run noframe skip-inference,skip-frame || STATUS=$?
        [ "$STATUS" -eq 0 ] || { cat "$WORK/noframe.log"; fail "skip-frame firmware exited with status $STATUS"; }
        NOFRAME_I=$(insns_of noframe)
        if [ -n "$NOFRAME_I" ]; then
            PRE_I=$((SKIP_I - NOFRAME_I))
            if [ "$FRAME" = camera ]; then
                echo "  pre-processing on the device (camera frame to the $INPUT_PRECISION input): $PRE_I instructions ($(ratio "$PRE_I" "$((SIZE * SIZE))") per input pixel)"
            else
                echo "  copying the quantized frame: $PRE_I instructions"
            fi
        fi
        if [ "${FIRMWARE_DETAIL:-0}" = 1 ]; then
            STATUS=0
            qemu_run nodecode skip-decode || STATUS=$?
            [ "$STATUS" -eq 0 ] || fail "skip-decode firmware exited with status $STATUS"
            NET_I=$(( $(insns_of nodecode) - SKIP_I ))
            echo "  network: $NET_I instructions ($(ratio "$NET_I" "$MACS") per MAC); grasp decoding: $((FRAME_I - NET_I))"
        fi
    else
        [ -z "${MAX_FRAME_INSNS:-}" ] || fail "no instruction count to check MAX_FRAME_INSNS against"
        echo "note: the plugin printed no instruction count; skipped"
    fi
    # Leave the normal build as the last one, so a plain `cargo run --release` needs no rebuild.
    fw_build "$FULL_FEATURES" >/dev/null
fi
echo "firmware OK"
