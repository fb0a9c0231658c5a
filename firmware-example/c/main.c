/*
 * The C firmware example: the same frame as the Rust firmware (firmware-example/src), through
 * the C API (eca_grasp.h, libeca_grasp_capi.a), on QEMU's mps2-an500 (Cortex-M7) and
 * mps3-an547 (Cortex-M55). It opens the embedded blob, sizes and checks the static arena
 * against the blob's plan, pre-processes the embedded raw camera frame (RGB888 + f32 depth,
 * as a camera's DMA would leave them) on the device, runs the network, decodes the grasps,
 * and prints them, the maps-crc32 and the memory figures through semihosting; the exit
 * status is 0 on success, else the failing call's status code. run-qemu.sh builds, runs and
 * checks it. Build-time settings: SCHEDULE (EG_SCHEDULE_TENSORS or EG_SCHEDULE_STREAMED),
 * ARENA_BYTES, INPUT_BYTES (streamed), MAX_GRASPS.
 */
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include "board.h"
#include "eca_grasp.h"

#ifndef SCHEDULE
#define SCHEDULE EG_SCHEDULE_TENSORS
#endif
#ifndef ARENA_BYTES
#define ARENA_BYTES (512 * 1024)
#endif
#ifndef INPUT_BYTES
#define INPUT_BYTES 16
#endif
#ifndef MAX_GRASPS
#define MAX_GRASPS 1
#endif

/* The blob and the camera-frame file, embedded by assets.S (section .assets). */
extern const uint8_t eg_blob_start[], eg_blob_end[], eg_frame_start[], eg_frame_end[];

/* The handles, the arena and (streamed) the input buffer: static, no heap. */
static eg_model model;
static eg_runner runner;
static uint8_t arena[ARENA_BYTES] __attribute__((aligned(EG_ARENA_ALIGN), section(".arena")));
static int8_t input[INPUT_BYTES] __attribute__((aligned(16), section(".frame")));

/* --- Output: decimal and fixed-point numbers without printf (no heap, no float printf). */
static char line[160];
static size_t at;

static void put(const char *s) {
    while (*s && at < sizeof line - 1) line[at++] = *s++;
}
static void put_u(uint64_t v) {
    char b[21];
    int n = 0;
    do b[n++] = (char)('0' + v % 10); while ((v /= 10) && n < 20);
    while (n) line[at < sizeof line - 1 ? at++ : at] = b[--n];
}
static void put_hex8(uint32_t v) {
    for (int k = 28; k >= 0; k -= 4) line[at < sizeof line - 1 ? at++ : at] = "0123456789abcdef"[(v >> k) & 15];
}
/* `v` with `decimals` (at most 6) decimals, correctly rounded from its exact binary value
 * (ties to even), as printf("%.*f") rounds: v = m * 2^e, so v * 10^d = m * 10^d * 2^e. */
static void put_fixed(float v, int decimals) {
    uint32_t bits;
    memcpy(&bits, &v, 4);
    int exp = (int)((bits >> 23) & 0xff);
    uint64_t mant = bits & 0x7fffffu, scale = 1, q;
    if (exp == 255) { put(mant ? "nan" : (bits >> 31) ? "-inf" : "inf"); return; }
    if (exp) mant |= 0x800000u; else exp = 1;
    int e = exp - 150; /* v = mant * 2^e */
    for (int i = 0; i < decimals; i++) scale *= 10;
    uint64_t n = mant * scale;
    if (e >= 0) {
        q = e < 20 ? n << e : UINT64_MAX; /* grasp figures are far below 2^20 */
    } else if (-e >= 64) {
        q = 0;
    } else {
        uint64_t r = n & ((1ull << -e) - 1), half = 1ull << (-e - 1);
        q = n >> -e;
        if (r > half || (r == half && (q & 1))) q++;
    }
    if ((bits >> 31) && q) put("-");
    put_u(q / scale);
    if (decimals) {
        put(".");
        for (uint64_t d = scale / 10; d; d /= 10) put_u((q / d) % 10);
    }
}
static void flush(void) {
    line[at] = 0;
    board_puts(line);
    at = 0;
}

/* Prints the failed call and stops with its status as the exit code. */
static int fail(const char *call, eg_status s) {
    put("error: ");
    put(call);
    put(": status ");
    put_u((uint64_t)s);
    put(" (");
    put(eg_status_str(s));
    put(")\n");
    flush();
    return s;
}
#ifdef STACK_TRACE
/* Prints the stack's high-water mark after each call (STACK_TRACE builds only). */
static void trace(const char *call) {
    uint32_t size = 0, used = board_stack_used(&size);
    put("stack after ");
    put(call);
    put(": ");
    put_u(used);
    put("\n");
    flush();
}
#else
#define trace(call) ((void)0)
#endif
#define TRY(call)                                 \
    do {                                          \
        eg_status s_ = (call);                    \
        if (s_ != EG_OK) return fail(#call, s_);  \
        trace(#call);                             \
    } while (0)

int main(void) {
    put("eca-grasp C firmware, libeca_grasp_capi ");
    put(eg_version());
    put("\n");
    flush();

    /* The blob, from flash: parsed and validated once; the model points into it. */
    TRY(eg_model_open(&model, eg_blob_start, (size_t)(eg_blob_end - eg_blob_start)));
    eg_model_info info;
    TRY(eg_model_get_info(&model, &info));
    put("model: arch ");
    put_u(info.arch);
    put(" C=");
    put_u(info.channels);
    put(", ");
    put_u(info.in_channels);
    put(" input channels, ");
    put_u(info.height);
    put("x");
    put_u(info.width);
    put(", ");
    put_u(info.macs);
    put(" MACs per frame, blob ");
    put_u(info.blob_bytes);
    put(" bytes\n");
    flush();

    /* The arena the blob's plan needs, against the static one. */
    size_t arena_bytes = 0, input_bytes = 0;
    TRY(eg_arena_size(&model, SCHEDULE, &arena_bytes, &input_bytes));
    if (arena_bytes > sizeof arena) return fail("static arena (ARENA_BYTES)", EG_ERR_ARENA_TOO_SMALL);
    if (input_bytes > sizeof input) return fail("static input buffer (INPUT_BYTES)", EG_ERR_INPUT_SIZE);
    TRY(eg_runner_init(&runner, &model, SCHEDULE, arena, sizeof arena, input, sizeof input));
    put("arena: ");
    put_u(arena_bytes);
    put(" bytes planned, ");
    put_u(sizeof arena);
    put(SCHEDULE == EG_SCHEDULE_TENSORS ? " bytes static (schedule tensors)\n" : " bytes static (schedule streamed)\n");
    flush();

    /* The camera frame: the raw RGB888 + f32 depth buffers, pre-processed on the device. */
    eg_camera_frame frame;
    TRY(eg_camera_file(eg_frame_start, (size_t)(eg_frame_end - eg_frame_start), &frame));
    eg_window window;
    TRY(eg_preprocess(&runner, &frame, NULL, &window));
    put("frame: camera ");
    put_u(frame.colour.width);
    put("x");
    put_u(frame.colour.height);
    put(" pre-processed on the device, crop ");
    put_u(window.height);
    put("x");
    put_u(window.width);
    put(" at row ");
    put_u(window.top);
    put(", col ");
    put_u(window.left);
    put("\n");
    flush();

    /* The network, the grasps and the maps' CRC. */
    eg_grasp grasps[MAX_GRASPS];
    eg_detection det;
    TRY(eg_run(&runner, grasps, MAX_GRASPS, &det));
    put("grasps: ");
    put_u(det.n_grasps);
    put("\n");
    flush();
    for (uint32_t i = 0; i < det.n_grasps; i++) {
        const eg_grasp *g = &grasps[i];
        put("grasp ");
        put_u(i + 1);
        put(": row ");
        put_fixed(g->row, 2);
        put(" col ");
        put_fixed(g->col, 2);
        put(" angle ");
        put_fixed(g->angle * 57.2957795130823208767981548141051703f, 2);
        put(" deg length ");
        put_fixed(g->length, 2);
        put(" px width ");
        put_fixed(g->width, 2);
        put(" px quality ");
        put_fixed(g->quality, 4);
        put("\n");
        flush();
    }
    put("maps-crc32: ");
    put_hex8(det.maps_crc32);
    put("\n");
    flush();

    uint32_t stack_size = 0, stack_used = board_stack_used(&stack_size);
    put("ram: arena ");
    put_u(sizeof arena);
    put(" bytes, input ");
    put_u(SCHEDULE == EG_SCHEDULE_TENSORS ? 0 : sizeof input);
    put(" bytes, handles ");
    put_u(sizeof model + sizeof runner);
    put(" bytes, stack ");
    put_u(stack_used);
    put(" of ");
    put_u(stack_size);
    put(" bytes used\n");
    flush();
    return 0;
}
