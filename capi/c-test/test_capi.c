/*
 * Host test of the C API (libeca_grasp_capi.a built for the host), run by .ci/capi.sh:
 *
 *   test_capi BLOB CAMERA_FRAME EXPECT_CRC
 *
 * BLOB and CAMERA_FRAME are what `quantize` made (the blob, and `detect --save-camera`'s
 * raw RGB888 + f32 depth frame); EXPECT_CRC is the maps-crc32 `quantize detect` printed for
 * them (the script also checks it against the value the README pins). Every error path is
 * called and its status code asserted; then the success paths: both schedules, the
 * pre-processing with strides and with RGB565 + z16 buffers, the input written directly,
 * and forged blobs (a byte changed and the CRC fixed) that must be refused or run.
 * Exit status 0 when every check passed.
 */
#include "eca_grasp.h"

#include <inttypes.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int failures;
static int checks;

#define CHECK(cond, ...)                                                   \
    do {                                                                   \
        checks++;                                                          \
        if (!(cond)) {                                                     \
            failures++;                                                    \
            fprintf(stderr, "FAIL %s:%d: ", __FILE__, __LINE__);           \
            fprintf(stderr, __VA_ARGS__);                                  \
            fprintf(stderr, "\n");                                         \
        }                                                                  \
    } while (0)

/* Asserts that `call` returns status `want`. */
#define EXPECT(want, call)                                                             \
    do {                                                                               \
        eg_status got_ = (call);                                                       \
        CHECK(got_ == (want), "%s: status %d (%s), expected %d (%s)", #call, got_,      \
              eg_status_str(got_), (want), eg_status_str(want));                       \
    } while (0)

/* The arena and blob buffers: 16-aligned heap memory (the test program may allocate; the
 * library never does). */
static void *alloc16(size_t n) {
    void *p = NULL;
    if (posix_memalign(&p, 16, n ? n : 16) != 0) {
        fprintf(stderr, "out of memory\n");
        exit(2);
    }
    memset(p, 0, n);
    return p;
}

static uint8_t *read_file(const char *path, size_t *len) {
    FILE *f = fopen(path, "rb");
    if (!f) {
        fprintf(stderr, "cannot open %s\n", path);
        exit(2);
    }
    fseek(f, 0, SEEK_END);
    long n = ftell(f);
    fseek(f, 0, SEEK_SET);
    uint8_t *buf = alloc16((size_t)n);
    if (fread(buf, 1, (size_t)n, f) != (size_t)n) {
        fprintf(stderr, "cannot read %s\n", path);
        exit(2);
    }
    fclose(f);
    *len = (size_t)n;
    return buf;
}

/* CRC-32/ISO-HDLC (zlib's), table-driven: the blob's trailer, for the forged blobs. */
static uint32_t crc_table[256];

static uint32_t crc32_of(const uint8_t *p, size_t n) {
    if (!crc_table[1]) {
        for (uint32_t i = 0; i < 256; i++) {
            uint32_t c = i;
            for (int k = 0; k < 8; k++) c = (c >> 1) ^ (0xedb88320u & (0u - (c & 1u)));
            crc_table[i] = c;
        }
    }
    uint32_t c = 0xffffffffu;
    for (size_t i = 0; i < n; i++) c = crc_table[(c ^ p[i]) & 0xffu] ^ (c >> 8);
    return ~c;
}

/* Rewrites the blob's CRC trailer (the last 4 bytes, little-endian) to match its bytes. */
static void fix_crc(uint8_t *blob, size_t len) {
    uint32_t c = crc32_of(blob, len - 4);
    for (int k = 0; k < 4; k++) blob[len - 4 + k] = (uint8_t)(c >> (8 * k));
}

/* One whole frame on a fresh runner: pre-process `frame`, run, return the status and the
 * maps-crc32. */
static eg_status run_frame(const eg_model *m, uint32_t schedule, const eg_camera_frame *frame,
                           uint32_t *crc, eg_grasp *grasps, uint32_t *n) {
    static eg_runner r;
    size_t arena_bytes = 0, input_bytes = 0;
    eg_status s = eg_arena_size(m, schedule, &arena_bytes, &input_bytes);
    if (s != EG_OK) return s;
    uint8_t *arena = alloc16(arena_bytes);
    int8_t *input = input_bytes ? alloc16(input_bytes) : NULL;
    s = eg_runner_init(&r, m, schedule, arena, arena_bytes, input, input_bytes);
    if (s == EG_OK) s = eg_preprocess(&r, frame, NULL, NULL);
    eg_detection d = {0, 0};
    if (s == EG_OK) s = eg_run(&r, grasps, EG_MAX_GRASPS, &d);
    *crc = d.maps_crc32;
    *n = d.n_grasps;
    eg_runner_release(&r);
    free(arena);
    free(input);
    return s;
}

int main(int argc, char **argv) {
    if (argc != 4) {
        fprintf(stderr, "usage: %s BLOB CAMERA_FRAME EXPECT_CRC\n", argv[0]);
        return 2;
    }
    size_t blob_len = 0, file_len = 0;
    uint8_t *blob = read_file(argv[1], &blob_len);
    uint8_t *file = read_file(argv[2], &file_len);
    uint32_t expect_crc = (uint32_t)strtoul(argv[3], NULL, 16);
    printf("libeca_grasp_capi %s; blob %zu bytes, camera frame %zu bytes, expected maps-crc32 %08" PRIx32 "\n",
           eg_version(), blob_len, file_len, expect_crc);

    /* Status texts: one distinct, non-empty text per code; a text for unknown codes too. */
    for (eg_status s = 0; s < EG_STATUS_COUNT; s++) {
        const char *t = eg_status_str(s);
        CHECK(t && t[0], "status %d has no text", s);
        for (eg_status u = 0; u < s; u++)
            CHECK(strcmp(t, eg_status_str(u)) != 0, "statuses %d and %d share a text", s, u);
    }
    CHECK(strcmp(eg_status_str(-1), "unknown status code") == 0, "status -1");
    CHECK(strcmp(eg_status_str(EG_STATUS_COUNT), "unknown status code") == 0, "status COUNT");

    static eg_model m;
    static eg_runner r;
    static eg_model_info info;
    size_t arena_bytes = 0, input_bytes = 0;

    /* --- Handles: NULL, misaligned, not initialised. */
    EXPECT(EG_ERR_NULL, eg_model_open(NULL, blob, blob_len));
    EXPECT(EG_ERR_NULL, eg_model_open(&m, NULL, blob_len));
    EXPECT(EG_ERR_HANDLE, eg_model_get_info(&m, &info)); /* the failed open left it invalid */
    static uint64_t raw[EG_MODEL_WORDS + 1];
    EXPECT(EG_ERR_HANDLE_MISALIGNED, eg_model_open((eg_model *)((uint8_t *)raw + 4), blob, blob_len));
    EXPECT(EG_ERR_HANDLE_MISALIGNED, eg_model_get_info((const eg_model *)((uint8_t *)raw + 1), &info));
    EXPECT(EG_ERR_HANDLE, eg_arena_size(&m, EG_SCHEDULE_TENSORS, &arena_bytes, NULL));
    EXPECT(EG_ERR_NULL, eg_model_get_info(NULL, &info));
    EXPECT(EG_ERR_NULL, eg_model_release(NULL));
    EXPECT(EG_ERR_NULL, eg_runner_release(NULL));
    EXPECT(EG_ERR_HANDLE, eg_run(&r, NULL, 1, NULL)); /* a zeroed runner */
    EXPECT(EG_ERR_NULL, eg_run(NULL, NULL, 1, NULL));
    EXPECT(EG_ERR_NULL, eg_preprocess(NULL, NULL, NULL, NULL));
    EXPECT(EG_ERR_NULL, eg_runner_input(NULL, NULL, NULL));
    EXPECT(EG_ERR_HANDLE, eg_runner_input(&r, NULL, NULL));

    /* --- Short, long, corrupt and forged blobs. */
    EXPECT(EG_ERR_BLOB_TRUNCATED, eg_model_open(&m, blob, 0));
    EXPECT(EG_ERR_BLOB_TRUNCATED, eg_model_open(&m, blob, 10));
    EXPECT(EG_ERR_BLOB_TRUNCATED, eg_model_open(&m, blob, 31));
    EXPECT(EG_ERR_BLOB_TRUNCATED, eg_model_open(&m, blob, blob_len / 2));
    EXPECT(EG_ERR_BLOB_TRUNCATED, eg_model_open(&m, blob, blob_len - 1));
    EXPECT(EG_ERR_ARGUMENT, eg_model_open(&m, blob, SIZE_MAX));
    {
        uint8_t *longer = alloc16(blob_len + 1);
        memcpy(longer, blob, blob_len);
        EXPECT(EG_ERR_BLOB_FORMAT, eg_model_open(&m, longer, blob_len + 1));
        free(longer);
    }
    uint8_t *forged = alloc16(blob_len);
    memcpy(forged, blob, blob_len);
    forged[blob_len / 2] ^= 0x40; /* a weight byte, CRC not fixed */
    EXPECT(EG_ERR_BLOB_CRC, eg_model_open(&m, forged, blob_len));
    memcpy(forged, blob, blob_len);
    forged[0] = 'X'; /* the magic, CRC fixed */
    fix_crc(forged, blob_len);
    EXPECT(EG_ERR_BLOB_FORMAT, eg_model_open(&m, forged, blob_len));
    memcpy(forged, blob, blob_len);
    forged[8] = 5; /* format version 5 (this reader reads 1 to 4), CRC fixed */
    fix_crc(forged, blob_len);
    EXPECT(EG_ERR_BLOB_FORMAT, eg_model_open(&m, forged, blob_len));
    memcpy(forged, blob, blob_len);
    forged[10] = 9; /* an unknown architecture, CRC fixed */
    fix_crc(forged, blob_len);
    EXPECT(EG_ERR_BLOB_INVALID, eg_model_open(&m, forged, blob_len));
    memcpy(forged, blob, blob_len);
    forged[24] += 1; /* a node count the graph does not have, CRC fixed */
    fix_crc(forged, blob_len);
    EXPECT(EG_ERR_BLOB_INVALID, eg_model_open(&m, forged, blob_len));
    memcpy(forged, blob, blob_len);
    forged[32] = 0xff; forged[33] = 0xff; forged[34] = 0xff; forged[35] = 0xff; /* scale NaN */
    fix_crc(forged, blob_len);
    EXPECT(EG_ERR_BLOB_INVALID, eg_model_open(&m, forged, blob_len));

    /* The open blob, and the overlap of a handle with it. */
    EXPECT(EG_ERR_OVERLAP, eg_model_open((eg_model *)forged, forged, blob_len));
    EXPECT(EG_OK, eg_model_open(&m, blob, blob_len));
    EXPECT(EG_OK, eg_model_get_info(&m, &info));
    EXPECT(EG_ERR_NULL, eg_model_get_info(&m, NULL));
    printf("model: arch %" PRIu32 ", %" PRIu32 " input channels, C=%" PRIu32 ", %" PRIu32 "x%" PRIu32
           " -> %" PRIu32 "x%" PRIu32 ", %" PRIu64 " MACs; arena %zu bytes (tensors)\n",
           info.arch, info.in_channels, info.channels, info.height, info.width, info.out_height,
           info.out_width, info.macs, info.arena_bytes_tensors);
    CHECK(info.blob_bytes == blob_len, "blob_bytes %zu", info.blob_bytes);
    CHECK(info.input_bytes == (size_t)info.height * info.width * info.in_channels, "input_bytes");

    /* --- Arena sizes. */
    EXPECT(EG_ERR_NULL, eg_arena_size(&m, EG_SCHEDULE_TENSORS, NULL, NULL));
    EXPECT(EG_ERR_ARGUMENT, eg_arena_size(&m, 7, &arena_bytes, NULL));
    EXPECT(EG_OK, eg_arena_size(&m, EG_SCHEDULE_TENSORS, &arena_bytes, &input_bytes));
    CHECK(arena_bytes == info.arena_bytes_tensors && input_bytes == 0, "tensor arena %zu, input %zu",
          arena_bytes, input_bytes);
    size_t stream_arena = 0, stream_input = 0;
    EXPECT(EG_OK, eg_arena_size(&m, EG_SCHEDULE_STREAMED, &stream_arena, &stream_input));
    CHECK(stream_arena > 0 && stream_input == info.input_bytes,
          "streamed arena %zu, input %zu", stream_arena, stream_input);
    CHECK(stream_arena < arena_bytes, "the streamed arena (%zu) is not smaller (%zu)", stream_arena,
          arena_bytes);

    /* --- Runner: NULL, misaligned, small, overlapping arenas and input buffers. */
    uint8_t *arena = alloc16(arena_bytes + 64);
    int8_t *input = alloc16(stream_input + 16);
    EXPECT(EG_ERR_NULL, eg_runner_init(NULL, &m, EG_SCHEDULE_TENSORS, arena, arena_bytes, NULL, 0));
    EXPECT(EG_ERR_NULL, eg_runner_init(&r, NULL, EG_SCHEDULE_TENSORS, arena, arena_bytes, NULL, 0));
    EXPECT(EG_ERR_NULL, eg_runner_init(&r, &m, EG_SCHEDULE_TENSORS, NULL, arena_bytes, NULL, 0));
    EXPECT(EG_ERR_ARGUMENT, eg_runner_init(&r, &m, 2, arena, arena_bytes, NULL, 0));
    EXPECT(EG_ERR_HANDLE_MISALIGNED,
           eg_runner_init((eg_runner *)((uint8_t *)arena + 2), &m, EG_SCHEDULE_TENSORS, arena, 16, NULL, 0));
    EXPECT(EG_ERR_ARENA_MISALIGNED, eg_runner_init(&r, &m, EG_SCHEDULE_TENSORS, arena + 1, arena_bytes, NULL, 0));
    EXPECT(EG_ERR_ARENA_MISALIGNED, eg_runner_init(&r, &m, EG_SCHEDULE_TENSORS, arena + 8, arena_bytes, NULL, 0));
    EXPECT(EG_ERR_ARENA_TOO_SMALL, eg_runner_init(&r, &m, EG_SCHEDULE_TENSORS, arena, arena_bytes - 16, NULL, 0));
    EXPECT(EG_ERR_ARENA_TOO_SMALL, eg_runner_init(&r, &m, EG_SCHEDULE_TENSORS, arena, 0, NULL, 0));
    EXPECT(EG_ERR_ARENA_TOO_SMALL, eg_runner_init(&r, &m, EG_SCHEDULE_STREAMED, arena, stream_arena - 16,
                                                  input, stream_input));
    EXPECT(EG_ERR_ARGUMENT, eg_runner_init(&r, &m, EG_SCHEDULE_TENSORS, arena, SIZE_MAX, NULL, 0));
    EXPECT(EG_ERR_HANDLE, eg_run(&r, NULL, 1, NULL)); /* the failed init left it invalid */
    EXPECT(EG_ERR_OVERLAP, eg_runner_init(&r, &m, EG_SCHEDULE_TENSORS, (uint8_t *)&r, sizeof r, NULL, 0));
    EXPECT(EG_ERR_OVERLAP, eg_runner_init((eg_runner *)(void *)&m, &m, EG_SCHEDULE_TENSORS, arena, arena_bytes, NULL, 0));
    EXPECT(EG_OK, eg_model_get_info(&m, &info)); /* the refused init did not touch the model */
    EXPECT(EG_ERR_OVERLAP, eg_runner_init(&r, &m, EG_SCHEDULE_TENSORS, blob, blob_len, NULL, 0));
    EXPECT(EG_ERR_NULL, eg_runner_init(&r, &m, EG_SCHEDULE_STREAMED, arena, stream_arena, NULL, stream_input));
    EXPECT(EG_ERR_INPUT_SIZE,
           eg_runner_init(&r, &m, EG_SCHEDULE_STREAMED, arena, stream_arena, input, stream_input - 1));
    EXPECT(EG_ERR_OVERLAP, eg_runner_init(&r, &m, EG_SCHEDULE_STREAMED, arena, stream_arena,
                                          (int8_t *)arena + 16, stream_input));

    /* --- Camera frames. */
    eg_camera_frame frame;
    EXPECT(EG_ERR_NULL, eg_camera_file(NULL, file_len, &frame));
    EXPECT(EG_ERR_NULL, eg_camera_file(file, file_len, NULL));
    EXPECT(EG_ERR_CAMERA_FILE, eg_camera_file(file, 10, &frame));
    EXPECT(EG_ERR_CAMERA_FILE, eg_camera_file(file, file_len - 1, &frame));
    file[0] ^= 0xff;
    EXPECT(EG_ERR_CAMERA_FILE, eg_camera_file(file, file_len, &frame));
    file[0] ^= 0xff;
    EXPECT(EG_OK, eg_camera_file(file, file_len, &frame));
    CHECK(frame.colour.format == EG_COLOUR_RGB888 && frame.depth.format == EG_DEPTH_F32_LE,
          "frame formats %" PRIu32 " %" PRIu32, frame.colour.format, frame.depth.format);
    printf("camera frame: %zux%zu RGB888 + f32 depth\n", frame.colour.width, frame.colour.height);

    EXPECT(EG_OK, eg_runner_init(&r, &m, EG_SCHEDULE_TENSORS, arena, arena_bytes, NULL, 0));
    EXPECT(EG_ERR_NULL, eg_preprocess(&r, NULL, NULL, NULL));
    eg_camera_frame bad = frame;
    bad.colour.len -= 1; /* a frame of the wrong size */
    EXPECT(EG_ERR_FRAME_SHORT, eg_preprocess(&r, &bad, NULL, NULL));
    bad = frame;
    bad.depth.len = 640 * 4; /* one row */
    EXPECT(EG_ERR_FRAME_SHORT, eg_preprocess(&r, &bad, NULL, NULL));
    bad = frame;
    bad.colour.height += 1;
    EXPECT(EG_ERR_FRAME_SHORT, eg_preprocess(&r, &bad, NULL, NULL));
    bad = frame;
    bad.colour.width -= 2; /* 638 x 480 colour, 640 x 480 depth */
    EXPECT(EG_ERR_FRAME_LAYOUT, eg_preprocess(&r, &bad, NULL, NULL));
    bad = frame;
    bad.colour.stride = frame.colour.width * 3 - 1;
    EXPECT(EG_ERR_FRAME_LAYOUT, eg_preprocess(&r, &bad, NULL, NULL));
    bad = frame;
    bad.depth.width = 0;
    bad.depth.stride = 0;
    EXPECT(EG_ERR_FRAME_LAYOUT, eg_preprocess(&r, &bad, NULL, NULL));
    bad = frame;
    bad.colour.format = 9;
    EXPECT(EG_ERR_ARGUMENT, eg_preprocess(&r, &bad, NULL, NULL));
    bad = frame;
    bad.depth.format = 3;
    EXPECT(EG_ERR_ARGUMENT, eg_preprocess(&r, &bad, NULL, NULL));
    bad = frame;
    bad.depth.data = NULL;
    EXPECT(EG_ERR_NULL, eg_preprocess(&r, &bad, NULL, NULL));
    bad = frame;
    bad.depth.format = EG_DEPTH_NONE; /* the RGB-D network needs it */
    EXPECT(EG_ERR_FRAME_MISSING, eg_preprocess(&r, &bad, NULL, NULL));
    bad = frame;
    bad.colour.format = EG_COLOUR_NONE;
    EXPECT(EG_ERR_FRAME_MISSING, eg_preprocess(&r, &bad, NULL, NULL));
    bad = frame;
    bad.depth.format = EG_DEPTH_Z16_LE; /* z16 with scale 0 */
    bad.depth.metres_per_unit = 0.0f;
    bad.depth.len = frame.depth.len / 2;
    bad.depth.stride = 0;
    EXPECT(EG_ERR_DEPTH, eg_preprocess(&r, &bad, NULL, NULL));
    {
        /* A depth image without one valid reading (NaN everywhere). */
        float *nan_depth = alloc16(frame.depth.len);
        for (size_t i = 0; i < frame.depth.len / 4; i++) nan_depth[i] = NAN;
        bad = frame;
        bad.depth.data = (const uint8_t *)nan_depth;
        EXPECT(EG_ERR_DEPTH, eg_preprocess(&r, &bad, NULL, NULL));
        free(nan_depth);
    }
    bad = frame;
    bad.colour.data = arena; /* the frame in the runner's arena */
    bad.colour.len = 640 * 3;
    bad.colour.height = 1;
    EXPECT(EG_ERR_OVERLAP, eg_preprocess(&r, &bad, NULL, NULL));
    eg_crop crop = {EG_CROP_AT, 400, 0}; /* rows 400..511 of 480 */
    EXPECT(EG_ERR_CROP, eg_preprocess(&r, &frame, &crop, NULL));
    crop = (eg_crop){EG_CROP_AT, 0, 600};
    EXPECT(EG_ERR_CROP, eg_preprocess(&r, &frame, &crop, NULL));
    crop = (eg_crop){EG_CROP_AT, -1, 0};
    EXPECT(EG_ERR_ARGUMENT, eg_preprocess(&r, &frame, &crop, NULL));
    crop = (eg_crop){5, 0, 0};
    EXPECT(EG_ERR_ARGUMENT, eg_preprocess(&r, &frame, &crop, NULL));

    /* --- The success path, tensor schedule: crop centred, network, grasps, maps-crc32. */
    eg_window window;
    EXPECT(EG_OK, eg_preprocess(&r, &frame, NULL, &window));
    printf("crop %zux%zu at row %zu, col %zu\n", window.height, window.width, window.top, window.left);
    CHECK(window.height == info.height && window.width == info.width, "window size");
    CHECK(window.top == (frame.colour.height - info.height) / 2 &&
              window.left == (frame.colour.width - info.width) / 2,
          "window not centred");
    int8_t *in_ptr = NULL;
    size_t in_len = 0;
    EXPECT(EG_ERR_NULL, eg_runner_input(&r, NULL, &in_len));
    EXPECT(EG_OK, eg_runner_input(&r, &in_ptr, &in_len));
    CHECK(in_ptr != NULL && in_len == info.input_bytes, "input %p %zu", (void *)in_ptr, in_len);
    int8_t *saved = alloc16(in_len);
    memcpy(saved, in_ptr, in_len);
    eg_grasp grasps[EG_MAX_GRASPS + 2];
    eg_detection det = {0, 0};
    EXPECT(EG_ERR_NULL, eg_run(&r, NULL, 1, &det));
    EXPECT(EG_ERR_NULL, eg_run(&r, grasps, 1, NULL));
    EXPECT(EG_ERR_ARGUMENT, eg_run(&r, grasps, 0, &det));
    EXPECT(EG_ERR_OVERLAP, eg_run(&r, (eg_grasp *)(void *)arena, 1, &det));
    EXPECT(EG_ERR_OVERLAP, eg_run(&r, (eg_grasp *)(void *)&r, 1, &det));
    EXPECT(EG_ERR_OVERLAP, eg_run(&r, grasps, 1, (eg_detection *)(void *)(arena + 64)));
    EXPECT(EG_ERR_OVERLAP, eg_runner_input(&r, (int8_t **)(void *)&r, &in_len));
    EXPECT(EG_OK, eg_run(&r, grasps, 1, &det));
    printf("tensors: grasps %" PRIu32 "\n", det.n_grasps);
    for (uint32_t i = 0; i < det.n_grasps; i++)
        printf("grasp %" PRIu32 ": row %.2f col %.2f angle %.2f deg length %.2f px width %.2f px quality %.4f\n",
               i + 1, grasps[i].row, grasps[i].col, grasps[i].angle * 57.29577951308232, grasps[i].length,
               grasps[i].width, grasps[i].quality);
    printf("maps-crc32: %08" PRIx32 "\n", det.maps_crc32);
    CHECK(det.maps_crc32 == expect_crc, "tensors: maps-crc32 %08" PRIx32 ", expected %08" PRIx32,
          det.maps_crc32, expect_crc);
    CHECK(det.n_grasps == 1, "tensors: %" PRIu32 " grasps with max_grasps 1", det.n_grasps);
    eg_grasp first = grasps[0];

    /* The input written directly (eg_runner_input), run again: the same maps. Up to 8
     * grasps: the first is the same. */
    EXPECT(EG_OK, eg_runner_input(&r, &in_ptr, &in_len));
    memcpy(in_ptr, saved, in_len);
    eg_detection det8 = {0, 0};
    EXPECT(EG_OK, eg_run(&r, grasps, EG_MAX_GRASPS + 2, &det8));
    CHECK(det8.maps_crc32 == expect_crc, "direct input: maps-crc32 %08" PRIx32, det8.maps_crc32);
    CHECK(det8.n_grasps >= 1 && det8.n_grasps <= EG_MAX_GRASPS, "direct input: %" PRIu32 " grasps",
          det8.n_grasps);
    CHECK(memcmp(&grasps[0], &first, sizeof first) == 0, "direct input: another first grasp");
    printf("tensors, input written directly, max_grasps %d: maps-crc32 %08" PRIx32 ", %" PRIu32 " grasps\n",
           EG_MAX_GRASPS + 2, det8.maps_crc32, det8.n_grasps);

    /* Released: every call with it is refused. */
    EXPECT(EG_OK, eg_runner_release(&r));
    EXPECT(EG_ERR_HANDLE, eg_run(&r, grasps, 1, &det));
    EXPECT(EG_ERR_HANDLE, eg_preprocess(&r, &frame, NULL, NULL));

    /* --- Streamed schedule: the same maps-crc32 in a smaller arena. */
    EXPECT(EG_OK, eg_runner_init(&r, &m, EG_SCHEDULE_STREAMED, arena, stream_arena, input, stream_input));
    EXPECT(EG_ERR_OVERLAP, eg_run(&r, (eg_grasp *)(void *)input, 1, &det));
    bad = frame;
    /* A 112 x 112 f32 depth image in the runner's own input buffer. */
    bad.depth = (eg_depth_image){(const uint8_t *)input, stream_input, 112, 112, 0, EG_DEPTH_F32_LE, 0.0f};
    EXPECT(EG_ERR_OVERLAP, eg_preprocess(&r, &bad, NULL, NULL));
    EXPECT(EG_OK, eg_preprocess(&r, &frame, NULL, NULL));
    CHECK(memcmp(input, saved, in_len) == 0, "streamed: another network input");
    det = (eg_detection){0, 0};
    EXPECT(EG_OK, eg_run(&r, grasps, 1, &det));
    printf("streamed: maps-crc32 %08" PRIx32 ", %" PRIu32 " grasps (arena %zu bytes + input %zu bytes)\n",
           det.maps_crc32, det.n_grasps, stream_arena, stream_input);
    CHECK(det.maps_crc32 == expect_crc, "streamed: maps-crc32 %08" PRIx32, det.maps_crc32);
    CHECK(det.n_grasps == 1 && memcmp(&grasps[0], &first, sizeof first) == 0, "streamed: another grasp");
    EXPECT(EG_OK, eg_runner_release(&r));

    /* The runner holds a copy of the model: the eg_model may go. */
    uint32_t crc = 0, n = 0;
    {
        static eg_model m2;
        EXPECT(EG_OK, eg_model_open(&m2, blob, blob_len));
        size_t a2 = 0;
        EXPECT(EG_OK, eg_arena_size(&m2, EG_SCHEDULE_TENSORS, &a2, NULL));
        EXPECT(EG_OK, eg_runner_init(&r, &m2, EG_SCHEDULE_TENSORS, arena, a2, NULL, 0));
        EXPECT(EG_OK, eg_model_release(&m2));
        memset(&m2, 0xa5, sizeof m2);
        EXPECT(EG_ERR_HANDLE, eg_model_get_info(&m2, &info));
        EXPECT(EG_OK, eg_preprocess(&r, &frame, NULL, NULL));
        EXPECT(EG_OK, eg_run(&r, grasps, 1, &det));
        CHECK(det.maps_crc32 == expect_crc, "model released: maps-crc32 %08" PRIx32, det.maps_crc32);
        EXPECT(EG_OK, eg_runner_release(&r));
    }

    /* --- Strided buffers (rows padded as a camera's DMA may leave them): the same maps. */
    {
        size_t w = frame.colour.width, h = frame.colour.height;
        size_t cs = w * 3 + 20, ds = w * 4 + 12;
        uint8_t *c = alloc16(cs * h), *d = alloc16(ds * h);
        for (size_t y = 0; y < h; y++) {
            memcpy(c + y * cs, frame.colour.data + y * w * 3, w * 3);
            memcpy(d + y * ds, frame.depth.data + y * w * 4, w * 4);
        }
        eg_camera_frame strided = frame;
        strided.colour.data = c;
        strided.colour.len = cs * (h - 1) + w * 3; /* the least the layout needs */
        strided.colour.stride = cs;
        strided.depth.data = d;
        strided.depth.len = ds * (h - 1) + w * 4;
        strided.depth.stride = ds;
        EXPECT(EG_OK, run_frame(&m, EG_SCHEDULE_TENSORS, &strided, &crc, grasps, &n));
        CHECK(crc == expect_crc, "strided: maps-crc32 %08" PRIx32, crc);
        printf("strided rows (colour %zu, depth %zu bytes): maps-crc32 %08" PRIx32 "\n", cs, ds, crc);
        strided.colour.len -= 1;
        EXPECT(EG_ERR_FRAME_SHORT, run_frame(&m, EG_SCHEDULE_TENSORS, &strided, &crc, grasps, &n));

        /* RGB565 (big- and little-endian) and z16 millimetres: they run; the 565 values
         * whose 8-bit expansion is exact and the depths that are whole millimetres are not
         * this frame's, so only the status and the grasp count are checked here. */
        uint8_t *c565 = alloc16(w * h * 2), *z16 = alloc16(w * h * 2);
        for (size_t i = 0; i < w * h; i++) {
            const uint8_t *p = frame.colour.data + i * 3;
            uint16_t v = (uint16_t)(((p[0] >> 3) << 11) | ((p[1] >> 2) << 5) | (p[2] >> 3));
            c565[2 * i] = (uint8_t)v;
            c565[2 * i + 1] = (uint8_t)(v >> 8);
            float metres;
            memcpy(&metres, frame.depth.data + i * 4, 4);
            long mm = isfinite(metres) ? lroundf(metres * 1000.0f) : 0;
            uint16_t z = (uint16_t)(mm < 0 ? 0 : mm > 65535 ? 65535 : mm);
            z16[2 * i] = (uint8_t)z;
            z16[2 * i + 1] = (uint8_t)(z >> 8);
        }
        eg_camera_frame f565 = frame;
        f565.colour = (eg_colour_image){c565, w * h * 2, w, h, 0, EG_COLOUR_RGB565_LE};
        f565.depth = (eg_depth_image){z16, w * h * 2, w, h, 0, EG_DEPTH_Z16_LE, 0.001f};
        EXPECT(EG_OK, run_frame(&m, EG_SCHEDULE_STREAMED, &f565, &crc, grasps, &n));
        CHECK(n <= EG_MAX_GRASPS, "rgb565: %" PRIu32 " grasps", n);
        printf("RGB565 + z16 frame: maps-crc32 %08" PRIx32 ", %" PRIu32 " grasps\n", crc, n);
        f565.colour.format = EG_COLOUR_RGB565_BE;
        EXPECT(EG_OK, run_frame(&m, EG_SCHEDULE_STREAMED, &f565, &crc, grasps, &n));
        free(c);
        free(d);
        free(c565);
        free(z16);
    }

    /* --- A forged blob that is another valid network: input height 116 instead of 112 (the
     * records do not depend on it), CRC fixed. It opens, its plan is its own, and it runs. */
    {
        static eg_model fm;
        static eg_model_info finfo;
        memcpy(forged, blob, blob_len);
        forged[20] += 4;
        fix_crc(forged, blob_len);
        EXPECT(EG_OK, eg_model_open(&fm, forged, blob_len));
        EXPECT(EG_OK, eg_model_get_info(&fm, &finfo));
        CHECK(finfo.height == info.height + 4 && finfo.arena_bytes_tensors > info.arena_bytes_tensors,
              "forged height: %" PRIu32 ", arena %zu", finfo.height, finfo.arena_bytes_tensors);
        EXPECT(EG_OK, run_frame(&fm, EG_SCHEDULE_STREAMED, &frame, &crc, grasps, &n));
        printf("forged input height %" PRIu32 " opens and runs (streamed): maps-crc32 %08" PRIx32 "\n",
               finfo.height, crc);
    }

    /* --- Forged blobs: one byte changed and the CRC fixed, at every byte of the header,
     * the tensor table and the layer table and at spread positions of the data. Each must be
     * refused with a blob status, or open; of those that open, the first few run (a blob
     * that parses runs) and must give EG_OK. */
    {
        size_t opened = 0, refused = 0, ran = 0, tried = 0;
        size_t positions = 2048 + (blob_len - 2048) / 3989;
        for (size_t k = 0; k < positions; k++) {
            size_t at = k < 2048 ? k : 2048 + (k - 2048) * 3989;
            if (at >= blob_len - 4) break;
            memcpy(forged, blob, blob_len);
            forged[at] ^= (uint8_t)(1u << (k % 8));
            fix_crc(forged, blob_len);
            static eg_model fm;
            eg_status s = eg_model_open(&fm, forged, blob_len);
            tried++;
            CHECK(s == EG_OK || s == EG_ERR_BLOB_INVALID || s == EG_ERR_BLOB_FORMAT ||
                      s == EG_ERR_BLOB_TRUNCATED,
                  "forged byte %zu: status %d (%s)", at, s, eg_status_str(s));
            if (s != EG_OK) {
                refused++;
                continue;
            }
            opened++;
            if (ran < 3 && (at >= 2048 || opened == 1)) {
                EXPECT(EG_OK, run_frame(&fm, EG_SCHEDULE_TENSORS, &frame, &crc, grasps, &n));
                printf("forged byte %zu (bit %zu) opens and runs: maps-crc32 %08" PRIx32 "\n", at, k % 8, crc);
                ran++;
            }
        }
        printf("forged blobs: %zu tried, %zu refused, %zu opened (%zu of those run)\n", tried, refused,
               opened, ran);
        CHECK(refused > 0 && opened > 0, "forged: %zu refused, %zu opened", refused, opened);
    }

    free(arena);
    free(input);
    free(saved);
    free(forged);
    free(blob);
    free(file);
    printf("capi host test: %d checks, %d failed\n", checks, failures);
    return failures ? 1 : 0;
}
