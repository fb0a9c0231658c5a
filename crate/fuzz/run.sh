#!/usr/bin/env bash
# Fuzzes the blob reader and both runners (fuzz_targets/blob_from_bytes.rs, the logic in
# src/lib.rs) for a given count or time, from the committed seeds (seeds/) plus the corpus
# earlier runs grew, and prints the executions, the corpus size and the crashes.
#
#   crate/fuzz/run.sh [--runs N] [--time SECONDS] [--engine libfuzzer|std]
#
# --engine libfuzzer (default): libFuzzer through libfuzzer-sys, built with `cargo +nightly`
#   and the flags cargo-fuzz passes (SanitizerCoverage, AddressSanitizer, debug assertions and
#   overflow checks), coverage-guided; new inputs go to $FUZZ_WORK/corpus. Needs the nightly
#   toolchain and a C++ compiler (libFuzzer is C++); cargo-fuzz itself is not needed.
# --sanitizer none: libFuzzer without AddressSanitizer (several times faster; the crate's only
#   unsafe code on x86 is the AVX-512 module, whose loads stay inside checked slices).
# --engine std: the plain std driver (src/bin/blob_mutate.rs, stable Rust, no sanitizer, no
#   coverage feedback: seeded random mutations of the seeds; overflow checks on).
# Without --runs or --time: 60 seconds. Both limits: whichever comes first.
#
# Environment: FUZZ_WORK (corpus, artifacts, logs; default crate/fuzz/work, git-ignored),
# CARGO_TARGET_DIR (default crate/fuzz/target). RAYON_NUM_THREADS is set to 1: one core.
# The last line is `fuzz: executions N, corpus M, crashes K (...)`; the exit status is 1 when
# there was a crash (the inputs are in $FUZZ_WORK/artifacts) or the fuzzer failed.
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
ENGINE=libfuzzer
SANITIZER=address
RUNS=""
TIME=""
while [ $# -gt 0 ]; do
    case "$1" in
        --runs) RUNS="$2"; shift 2 ;;
        --time) TIME="$2"; shift 2 ;;
        --engine) ENGINE="$2"; shift 2 ;;
        --sanitizer) SANITIZER="$2"; shift 2 ;;
        *) echo "usage: $0 [--runs N] [--time SECONDS] [--engine libfuzzer|std] [--sanitizer address|none]" >&2; exit 2 ;;
    esac
done
if [ -z "$RUNS" ] && [ -z "$TIME" ]; then TIME=60; fi
WORK="${FUZZ_WORK:-$HERE/work}"
TARGET_DIR="${CARGO_TARGET_DIR:-$HERE/target}"
export RAYON_NUM_THREADS=1
mkdir -p "$WORK/corpus" "$WORK/artifacts"
# Crashes of earlier runs are not this run's.
rm -f "$WORK"/artifacts/crash-* "$WORK"/artifacts/leak-* "$WORK"/artifacts/timeout-* "$WORK"/artifacts/oom-*
start=$(date +%s)
set +e
case "$ENGINE" in
    libfuzzer)
        HOST="$(rustc +nightly -vV | sed -n 's/^host: //p')"
        case "$SANITIZER" in
            address) SAN="-Zsanitizer=address" ;;
            none) SAN="" ;;
            *) echo "unknown sanitizer $SANITIZER (address or none)" >&2; exit 2 ;;
        esac
        export CARGO_TARGET_DIR="$TARGET_DIR/libfuzzer-$SANITIZER"
        RUSTFLAGS="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 \
-Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table \
-Cllvm-args=-sanitizer-coverage-trace-compares --cfg fuzzing $SAN \
-Cdebug-assertions -Coverflow-checks" \
            cargo +nightly build --release --manifest-path "$HERE/Cargo.toml" \
            --target "$HOST" --bin blob_from_bytes || exit 1
        args=(-artifact_prefix="$WORK/artifacts/" -print_final_stats=1 -timeout=20 -rss_limit_mb=2048)
        [ -n "$RUNS" ] && args+=(-runs="$RUNS")
        [ -n "$TIME" ] && args+=(-max_total_time="$TIME")
        "$CARGO_TARGET_DIR/$HOST/release/blob_from_bytes" "${args[@]}" "$WORK/corpus" "$HERE/seeds" \
            2>&1 | tee "$WORK/libfuzzer.log" | grep -E "^#[0-9]+ +(INITED|DONE|pulse)|^==|ERROR|panicked|stat::|Done"
        status=${PIPESTATUS[0]}
        execs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$WORK/libfuzzer.log" | tail -n1)
        ;;
    std)
        export CARGO_TARGET_DIR="$TARGET_DIR/std"
        RUSTFLAGS="-Coverflow-checks -Cdebug-assertions" \
            cargo build --release --manifest-path "$HERE/Cargo.toml" --no-default-features \
            --bin blob_mutate || exit 1
        args=(--artifacts "$WORK/artifacts")
        [ -n "$RUNS" ] && args+=(--runs "$RUNS")
        [ -n "$TIME" ] && args+=(--time "$TIME")
        "$CARGO_TARGET_DIR/release/blob_mutate" "${args[@]}" "$HERE/seeds" "$WORK/corpus" \
            2>&1 | tee "$WORK/std.log"
        status=${PIPESTATUS[0]}
        execs=$(sed -n 's/^executions \([0-9]*\),.*/\1/p' "$WORK/std.log" | tail -n1)
        ;;
    *) echo "unknown engine $ENGINE (libfuzzer or std)" >&2; exit 2 ;;
esac
set -e
secs=$(( $(date +%s) - start ))
corpus=$(( $(find "$WORK/corpus" -type f | wc -l) + $(find "$HERE/seeds" -type f | wc -l) ))
crashes=$(find "$WORK/artifacts" -type f \( -name 'crash-*' -o -name 'leak-*' -o -name 'timeout-*' -o -name 'oom-*' \) | wc -l)
[ "$ENGINE" = libfuzzer ] && ENGINE="libfuzzer, sanitizer $SANITIZER"
echo "fuzz: executions ${execs:-0}, corpus $corpus, crashes $crashes (engine $ENGINE, $secs s, status $status)"
[ "$status" -eq 0 ] && [ "$crashes" -eq 0 ]
