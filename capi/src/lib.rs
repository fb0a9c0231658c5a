//! The C API of the `eca-grasp` int8 runtime: a static library (`libeca_grasp_capi.a`) and
//! its header `include/eca_grasp.h` (generated from this file by `cbindgen`, checked in, and
//! regenerated and compared in CI by `.ci/capi.sh`).
//!
//! The calls, in order: [`eg_model_open`] (a blob from a pointer and a length),
//! [`eg_arena_size`] (the arena the blob's plan needs, for either schedule),
//! [`eg_runner_init`] (a runner over the caller's arena), [`eg_preprocess`] (a camera frame
//! from the caller's buffers into the network input; or [`eg_runner_input`] to write an
//! already-quantized input), [`eg_run`] (the network, the grasps into the caller's array and
//! the `maps-crc32`). Every call returns an [`eg_status`]; [`eg_status_str`] names each one.
//!
//! # Memory: nothing is allocated
//!
//! The two handles, [`eg_model`] and [`eg_runner`], are plain structs of
//! [`EG_MODEL_BYTES`] and [`EG_RUNNER_BYTES`] bytes, 8-aligned, that the caller declares
//! (static, stack or wherever) and these calls fill; the arena and, for the streamed
//! schedule, the input buffer are the caller's too. A handle refers to the blob, the arena
//! and the input buffer through pointers, so those must stay valid and unmoved while it is
//! in use; the handle itself must not be copied or moved after it was filled (use it where
//! it was initialised).
//!
//! # No panics across the boundary
//!
//! Every pointer is checked for null and alignment, every length against `isize::MAX` and
//! the address space, every buffer against the others it must not overlap, every enum-like
//! code against its known values, and every handle against a magic word written by its
//! initialisation, before anything is dereferenced; the runtime's own errors are mapped to
//! status codes. The runtime validates a blob completely when it is opened, and a blob that
//! opens runs (see `eca_grasp::blob`). On the Cortex-M targets the crate is `no_std` with a
//! `#[panic_handler]` that stops in a loop: no path through the API is meant to reach it.
//! On a hosted target it links `std`, and a panic (none is expected) cannot unwind out of an
//! `extern "C"` function: Rust aborts the process instead.
#![cfg_attr(target_os = "none", no_std)]
#![deny(missing_docs)]
#![deny(unsafe_op_in_unsafe_fn)]
// The C names of the types are the Rust names (cbindgen copies them into the header).
#![allow(non_camel_case_types)]

use core::ffi::c_char;
use core::mem::{align_of, size_of};
use core::ptr;

use eca_grasp::arena::ArenaError;
use eca_grasp::blob::{BlobError, Model};
use eca_grasp::grasp::{DecodeConfig, Grasp};
use eca_grasp::plan::{plan, ALIGN};
use eca_grasp::prepare::Prepared;
use eca_grasp::preprocess::{
    parse_camera_file, to_int8, CameraFileError, ColourFormat, ColourImage, Crop, DepthFormat,
    DepthImage, Frame, PreprocessError,
};
use eca_grasp::quant::QuantParams;
use eca_grasp::runner::{RunError, Runner};
use eca_grasp::stream::{stream_plan_mixed, Detection, StreamPlan, StreamRunner};

/// A status code: [`EG_OK`] (0) or one of the `EG_ERR_*` codes. [`eg_status_str`] gives
/// its text.
pub type eg_status = i32;

/// Success.
pub const EG_OK: eg_status = 0;
/// A pointer argument that must not be NULL is NULL.
pub const EG_ERR_NULL: eg_status = 1;
/// An argument is out of range: an unknown schedule, colour, depth or crop code, a negative
/// crop origin, `max_grasps` 0, or a length past `PTRDIFF_MAX` or the end of memory.
pub const EG_ERR_ARGUMENT: eg_status = 2;
/// A handle pointer (`eg_model *`, `eg_runner *`) is not 8-aligned.
pub const EG_ERR_HANDLE_MISALIGNED: eg_status = 3;
/// A handle that was not initialised (by `eg_model_open` / `eg_runner_init`), or was
/// released, or whose initialisation failed.
pub const EG_ERR_HANDLE: eg_status = 4;
/// The buffer is shorter than the blob (its header, or the total length it declares).
pub const EG_ERR_BLOB_TRUNCATED: eg_status = 5;
/// Not a blob of this format: no `ECAGRASP` magic, another format version, or bytes past the
/// length the header declares.
pub const EG_ERR_BLOB_FORMAT: eg_status = 6;
/// The blob's CRC-32 trailer does not match its bytes (corrupt).
pub const EG_ERR_BLOB_CRC: eg_status = 7;
/// The blob's CRC matches but its content is invalid (an unsupported network, a record that
/// does not fit the graph, a parameter out of range, ...).
pub const EG_ERR_BLOB_INVALID: eg_status = 8;
/// The blob's network has no streamed schedule (`EG_SCHEDULE_STREAMED`).
pub const EG_ERR_NO_STREAMED_SCHEDULE: eg_status = 9;
/// The arena does not start at a multiple of `EG_ARENA_ALIGN` (16).
pub const EG_ERR_ARENA_MISALIGNED: eg_status = 10;
/// The arena is smaller than `eg_arena_size` says.
pub const EG_ERR_ARENA_TOO_SMALL: eg_status = 11;
/// The streamed schedule's input buffer is smaller than `eg_arena_size`'s `input_bytes`.
pub const EG_ERR_INPUT_SIZE: eg_status = 12;
/// A camera image buffer is shorter than its width, height, stride and format need.
pub const EG_ERR_FRAME_SHORT: eg_status = 13;
/// A camera image is empty, its stride is smaller than a row, its row does not fit in
/// memory, or the colour and depth images differ in size.
pub const EG_ERR_FRAME_LAYOUT: eg_status = 14;
/// The network reads an image (colour or depth) the frame does not have.
pub const EG_ERR_FRAME_MISSING: eg_status = 15;
/// The crop window does not lie inside the frame.
pub const EG_ERR_CROP: eg_status = 16;
/// The depth image has no valid reading in the crop window, a mean that is not finite, or a
/// z16 scale that is not a finite positive number.
pub const EG_ERR_DEPTH: eg_status = 17;
/// Bytes that are not a camera-frame file (`EGCF`, what `quantize detect --save-camera`
/// writes).
pub const EG_ERR_CAMERA_FILE: eg_status = 18;
/// Two buffers that must be disjoint overlap (arena, input buffer, blob, handles, camera
/// images, grasp array, the structs a call writes its results to).
pub const EG_ERR_OVERLAP: eg_status = 19;
/// The network or the grasp decoding failed (not expected for a blob that opened).
pub const EG_ERR_RUN: eg_status = 20;
/// An error of the runtime this API has no better code for (not expected).
pub const EG_ERR_INTERNAL: eg_status = 21;
/// One more than the largest status code.
pub const EG_STATUS_COUNT: eg_status = 22;

/// The tensor schedule: the whole tensors in the arena, the input too.
pub const EG_SCHEDULE_TENSORS: u32 = 0;
/// The streamed schedule: a few rows of each tensor in the arena (much smaller), the input
/// frame in its own buffer.
pub const EG_SCHEDULE_STREAMED: u32 = 1;

/// No colour image.
pub const EG_COLOUR_NONE: u32 = 0;
/// Three bytes per pixel: R, G, B.
pub const EG_COLOUR_RGB888: u32 = 1;
/// A little-endian `uint16_t` per pixel, R in bits 15..11, G in 10..5, B in 4..0.
pub const EG_COLOUR_RGB565_LE: u32 = 2;
/// `EG_COLOUR_RGB565_LE` with the two bytes swapped (big-endian).
pub const EG_COLOUR_RGB565_BE: u32 = 3;

/// No depth image.
pub const EG_DEPTH_NONE: u32 = 0;
/// A little-endian `float` of metres per pixel; a non-finite value is no reading.
pub const EG_DEPTH_F32_LE: u32 = 1;
/// A little-endian `uint16_t` count of `metres_per_unit` metres per pixel; 0 is no reading.
pub const EG_DEPTH_Z16_LE: u32 = 2;

/// The crop window centred on the frame (a live camera frame).
pub const EG_CROP_CENTRE: u32 = 0;
/// The crop window centred on (`row`, `col`), clamped into the frame.
pub const EG_CROP_CENTRED_ON: u32 = 1;
/// The crop window with its top-left corner at (`row`, `col`); it must lie in the frame.
pub const EG_CROP_AT: u32 = 2;

/// Alignment the arena must have, in bytes.
pub const EG_ARENA_ALIGN: usize = 16;
/// Most grasps one `eg_run` decodes (a larger `max_grasps` is capped to this).
pub const EG_MAX_GRASPS: usize = 8;

/// 64-bit words of an [`eg_model`].
pub const EG_MODEL_WORDS: usize = 896;
/// Bytes of an [`eg_model`].
pub const EG_MODEL_BYTES: usize = EG_MODEL_WORDS * 8;
/// 64-bit words of an [`eg_runner`].
pub const EG_RUNNER_WORDS: usize = 5120;
/// Bytes of an [`eg_runner`].
pub const EG_RUNNER_BYTES: usize = EG_RUNNER_WORDS * 8;

/// An opened model blob (storage the caller provides; filled by `eg_model_open`). It points
/// into the blob: the blob must stay valid and unchanged while the model, or a runner made
/// from it, is in use. The struct must not be copied or moved after it was filled; its
/// content is private.
#[repr(C)]
pub struct eg_model {
    /// Private.
    pub opaque: [u64; EG_MODEL_WORDS],
}

/// A runner: a model bound to an arena (storage the caller provides; filled by
/// `eg_runner_init`). It points at the blob, the arena and (streamed) the input buffer,
/// which must stay valid while it is in use and must not be used for anything else; it
/// holds a copy of the model, so the `eg_model` may be released or reused after
/// `eg_runner_init`. The struct must not be copied or moved after it was filled; one runner
/// must not be used by two threads at once; its content is private.
#[repr(C)]
pub struct eg_runner {
    /// Private.
    pub opaque: [u64; EG_RUNNER_WORDS],
}

/// What a blob holds (`eg_model_get_info`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct eg_model_info {
    /// Architecture: 1 ECA-GraspNet, 2 GR-ConvNet3, 3 GG-CNN, 4 GG-CNN2.
    pub arch: u32,
    /// Input channels: 1 (depth), 3 (RGB) or 4 (depth, R, G, B).
    pub in_channels: u32,
    /// Channel size C.
    pub channels: u32,
    /// Input height in pixels (the crop window's height).
    pub height: u32,
    /// Input width in pixels.
    pub width: u32,
    /// Height of the four output maps.
    pub out_height: u32,
    /// Width of the four output maps.
    pub out_width: u32,
    /// Graph nodes.
    pub nodes: u32,
    /// Parameters.
    pub params: u64,
    /// Multiply-accumulates per frame.
    pub macs: u64,
    /// Bytes of the blob.
    pub blob_bytes: usize,
    /// Bytes of the quantized network input (`height * width * in_channels`).
    pub input_bytes: usize,
    /// Arena bytes under the tensor schedule (`eg_arena_size` gives the streamed
    /// schedule's: computing that plan at run time takes far more stack, see there).
    pub arena_bytes_tensors: usize,
    /// The input's quantization scale (real = scale * (q - zero_point)).
    pub input_scale: f32,
    /// The input's zero point.
    pub input_zero_point: i32,
}

/// A colour image in the caller's buffer (`format` `EG_COLOUR_NONE`: none; the other fields
/// are then ignored).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct eg_colour_image {
    /// The pixels: row `y` starts at `data + y * stride`.
    pub data: *const u8,
    /// Bytes readable at `data`: at least `stride * (height - 1) + width * bytes per pixel`.
    pub len: usize,
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Bytes from one row to the next; 0: rows packed (`width * bytes per pixel`).
    pub stride: usize,
    /// `EG_COLOUR_*`.
    pub format: u32,
}

/// A depth image in the caller's buffer (`format` `EG_DEPTH_NONE`: none; the other fields
/// are then ignored).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct eg_depth_image {
    /// The pixels: row `y` starts at `data + y * stride`.
    pub data: *const u8,
    /// Bytes readable at `data`: at least `stride * (height - 1) + width * bytes per pixel`.
    pub len: usize,
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Bytes from one row to the next; 0: rows packed.
    pub stride: usize,
    /// `EG_DEPTH_*`.
    pub format: u32,
    /// Metres per count for `EG_DEPTH_Z16_LE` (0.001: millimetres); ignored otherwise.
    pub metres_per_unit: f32,
}

/// A camera frame: the images the network's input channels read (depth for 1, colour for
/// 3, both for 4), the same size. Only read during the call it is passed to.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct eg_camera_frame {
    /// The colour image.
    pub colour: eg_colour_image,
    /// The depth image.
    pub depth: eg_depth_image,
}

/// Where the network's crop window lies in the frame (NULL for `eg_preprocess`: centred).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct eg_crop {
    /// `EG_CROP_*`.
    pub kind: u32,
    /// Centre row (`EG_CROP_CENTRED_ON`) or top row (`EG_CROP_AT`, at least 0).
    pub row: i64,
    /// Centre column (`EG_CROP_CENTRED_ON`) or left column (`EG_CROP_AT`, at least 0).
    pub col: i64,
}

/// The crop window `eg_preprocess` used, in frame pixels.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct eg_window {
    /// Top row.
    pub top: usize,
    /// Left column.
    pub left: usize,
    /// Rows (the network's input height).
    pub height: usize,
    /// Columns (the network's input width).
    pub width: usize,
}

/// One decoded grasp, in the network input's pixel coordinates.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct eg_grasp {
    /// Row of the grasp centre.
    pub row: f32,
    /// Column of the grasp centre.
    pub col: f32,
    /// Angle in radians, in [-pi/2, pi/2], anticlockwise from the horizontal.
    pub angle: f32,
    /// Opening along the grasp axis, pixels.
    pub length: f32,
    /// Jaw width, pixels (`length / 2`).
    pub width: f32,
    /// Smoothed quality at the centre.
    pub quality: f32,
}

/// What `eg_run` gives besides the grasps.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct eg_detection {
    /// CRC-32/ISO-HDLC (zlib's) of the four int8 output maps (quality, cos, sin, width),
    /// each row-major: the `maps-crc32` that `quantize detect` prints for the same blob and
    /// frame.
    pub maps_crc32: u32,
    /// Grasps written to the array, best first.
    pub n_grasps: u32,
}

/// Written at the start of an [`eg_model`] by a successful [`eg_model_open`].
const MODEL_MAGIC: u32 = u32::from_le_bytes(*b"EGM1");
/// Written at the start of an [`eg_runner`] by a successful [`eg_runner_init`].
const RUNNER_MAGIC: u32 = u32::from_le_bytes(*b"EGR1");

/// What an [`eg_model`] holds.
#[repr(C)]
struct ModelSlot {
    magic: u32,
    model: Model<'static>,
}

/// What an [`eg_runner`] holds.
#[repr(C)]
struct RunnerSlot {
    magic: u32,
    engine: Engine,
}

/// One schedule's runner. The lifetimes are the C caller's promise (the blob and the arena
/// outlive the runner and are not used otherwise), not the compiler's.
// The streamed variant holds its plan by value: the storage is the caller's, sized for the
// larger variant, and there is no heap to box it on.
#[allow(clippy::large_enum_variant)]
enum Engine {
    Tensors {
        runner: Runner<'static, 'static>,
        /// The arena's address and length (for the overlap checks).
        arena: usize,
        arena_len: usize,
    },
    Streamed {
        /// The model's kernels, prepared once by `eg_runner_init`.
        prepared: Prepared<'static>,
        plan: StreamPlan,
        arena: *mut u8,
        arena_len: usize,
        input: *mut i8,
        input_len: usize,
    },
}

// The handles' sizes and alignments in the header hold on every target this is built for.
const _: () = assert!(size_of::<ModelSlot>() <= size_of::<eg_model>());
const _: () = assert!(align_of::<ModelSlot>() <= align_of::<eg_model>());
const _: () = assert!(size_of::<RunnerSlot>() <= size_of::<eg_runner>());
const _: () = assert!(align_of::<RunnerSlot>() <= align_of::<eg_runner>());
const _: () = assert!(EG_ARENA_ALIGN == ALIGN);

/// The text of each status code, indexed by the code.
const STATUS_TEXT: [&core::ffi::CStr; EG_STATUS_COUNT as usize] = [
    c"ok",
    c"a pointer argument is NULL",
    c"an argument is out of range (schedule, format or crop code, max_grasps, or a length)",
    c"a handle pointer is not 8-aligned",
    c"the handle is not initialised (or was released, or its initialisation failed)",
    c"the buffer is shorter than the blob",
    c"not a blob of this format (magic, version, or bytes past its declared length)",
    c"the blob's CRC does not match its bytes (corrupt)",
    c"the blob's content is invalid (network, records or parameters)",
    c"the network has no streamed schedule",
    c"the arena is not 16-aligned",
    c"the arena is smaller than the plan needs (eg_arena_size)",
    c"the input buffer is smaller than the network's input (eg_arena_size's input_bytes)",
    c"a camera image buffer is shorter than its width, height, stride and format need",
    c"a camera image is empty, has a stride smaller than a row, or differs in size from the other",
    c"the network reads an image (colour or depth) the frame does not have",
    c"the crop window does not lie inside the frame",
    c"no valid depth reading in the crop window, a non-finite mean, or a bad z16 scale",
    c"not a camera-frame file (EGCF)",
    c"two buffers that must be disjoint overlap",
    c"the network or the grasp decoding failed",
    c"internal error",
];

/// The text of status code `status` (a static, NUL-terminated string; never NULL; "unknown
/// status code" for a code that is none of `EG_OK`, `EG_ERR_*`).
#[no_mangle]
pub extern "C" fn eg_status_str(status: eg_status) -> *const c_char {
    match usize::try_from(status)
        .ok()
        .and_then(|i| STATUS_TEXT.get(i))
    {
        Some(s) => s.as_ptr(),
        None => c"unknown status code".as_ptr(),
    }
}

/// The library's version, e.g. "0.1.0" (a static, NUL-terminated string).
#[no_mangle]
pub extern "C" fn eg_version() -> *const c_char {
    const V: &str = concat!(env!("CARGO_PKG_VERSION"), "\0");
    V.as_ptr().cast()
}

/// The status code of a blob the reader refused.
fn blob_status(e: BlobError) -> eg_status {
    match e {
        BlobError::Truncated { .. } => EG_ERR_BLOB_TRUNCATED,
        BlobError::BadMagic { .. }
        | BlobError::UnsupportedVersion { .. }
        | BlobError::TrailingBytes { .. } => EG_ERR_BLOB_FORMAT,
        BlobError::CrcMismatch { .. } => EG_ERR_BLOB_CRC,
        _ => EG_ERR_BLOB_INVALID,
    }
}

/// The status code of an arena the runtime refused.
fn arena_status(e: ArenaError) -> eg_status {
    match e {
        ArenaError::TooSmall { .. } => EG_ERR_ARENA_TOO_SMALL,
        ArenaError::Misaligned { .. } => EG_ERR_ARENA_MISALIGNED,
        _ => EG_ERR_INTERNAL,
    }
}

/// The status code of a failed run.
fn run_status(e: RunError) -> eg_status {
    match e {
        RunError::Arena(a) => arena_status(a),
        RunError::Input { .. } => EG_ERR_INPUT_SIZE,
        RunError::Stream(_) => EG_ERR_NO_STREAMED_SCHEDULE,
        RunError::Kernel { .. } | RunError::Decode(_) | RunError::GraspStream(_) => EG_ERR_RUN,
        RunError::Layer { .. } => EG_ERR_BLOB_INVALID,
        _ => EG_ERR_INTERNAL,
    }
}

/// The status code of a frame the pre-processing refused.
fn preprocess_status(e: PreprocessError) -> eg_status {
    use PreprocessError::*;
    match e {
        BufferTooShort { .. } => EG_ERR_FRAME_SHORT,
        EmptyImage { .. } | RowTooLong { .. } | StrideTooSmall { .. } | SizeMismatch { .. } => {
            EG_ERR_FRAME_LAYOUT
        }
        MissingImage { .. } | Channels { .. } => EG_ERR_FRAME_MISSING,
        CropOutside { .. } => EG_ERR_CROP,
        NoValidDepth | DepthOutOfRange | DepthScale => EG_ERR_DEPTH,
        OutputLength { .. } => EG_ERR_INPUT_SIZE,
        InputQuant => EG_ERR_INTERNAL,
    }
}

/// Turns `Result<(), eg_status>` into the status.
fn status(r: Result<(), eg_status>) -> eg_status {
    match r {
        Ok(()) => EG_OK,
        Err(s) => s,
    }
}

/// Checks that `len` bytes at `p` (not NULL) are a valid extent for a slice: `len` at most
/// `isize::MAX` and `p + len` not past the end of the address space.
fn check_extent<T>(p: *const T, len: usize) -> Result<(), eg_status> {
    if p.is_null() {
        return Err(EG_ERR_NULL);
    }
    let bytes = len.checked_mul(size_of::<T>()).ok_or(EG_ERR_ARGUMENT)?;
    if bytes > isize::MAX as usize || (p as usize).checked_add(bytes).is_none() {
        return Err(EG_ERR_ARGUMENT);
    }
    Ok(())
}

/// True when the byte ranges `[a, a + a_len)` and `[b, b + b_len)` share a byte (empty
/// ranges share none; an end past the address space counts as its end).
fn overlaps(a: usize, a_len: usize, b: usize, b_len: usize) -> bool {
    a_len != 0 && b_len != 0 && a < b.saturating_add(b_len) && b < a.saturating_add(a_len)
}

/// Checks that an output `T` at `out` (not NULL) lies outside the runner's storage and the
/// memory it writes (`writes`): the runner keeps exclusive references to those.
fn check_out<T>(
    out: *const T,
    runner: *const eg_runner,
    writes: &[(usize, usize)],
) -> Result<(), eg_status> {
    let (at, len) = (out as usize, size_of::<T>());
    if overlaps(at, len, runner as usize, size_of::<eg_runner>())
        || writes.iter().any(|&(w, wl)| overlaps(at, len, w, wl))
    {
        return Err(EG_ERR_OVERLAP);
    }
    Ok(())
}

/// Checks a handle pointer: not NULL, aligned for its slot.
fn check_handle<H>(p: *const H) -> Result<(), eg_status> {
    if p.is_null() {
        return Err(EG_ERR_NULL);
    }
    if !(p as usize).is_multiple_of(align_of::<H>()) {
        return Err(EG_ERR_HANDLE_MISALIGNED);
    }
    Ok(())
}

/// The model in an initialised [`eg_model`].
///
/// # Safety
/// `m`, when not NULL and aligned, points at `EG_MODEL_BYTES` readable bytes.
unsafe fn model_ref(m: *const eg_model) -> Result<Model<'static>, eg_status> {
    check_handle(m)?;
    // SAFETY: `m` is non-null and 8-aligned (checked) and the caller promises it points at
    // an `eg_model`; its first four bytes are read as the magic word, which a successful
    // `eg_model_open` (and only that) sets.
    let magic = unsafe { ptr::read(m.cast::<u32>()) };
    if magic != MODEL_MAGIC {
        return Err(EG_ERR_HANDLE);
    }
    // SAFETY: the magic says `eg_model_open` wrote a whole `ModelSlot` here (size and
    // alignment fit, asserted at compile time); `Model` is `Copy`.
    Ok(unsafe { (*m.cast::<ModelSlot>()).model })
}

/// The slot of an initialised [`eg_runner`].
///
/// # Safety
/// `r`, when not NULL and aligned, points at `EG_RUNNER_BYTES` writable bytes that nothing
/// else accesses during the call.
unsafe fn runner_mut<'r>(r: *mut eg_runner) -> Result<&'r mut RunnerSlot, eg_status> {
    check_handle(r)?;
    // SAFETY: as in `model_ref`: a non-null, aligned `eg_runner` whose first word is the
    // magic that only a successful `eg_runner_init` sets.
    let magic = unsafe { ptr::read(r.cast::<u32>()) };
    if magic != RUNNER_MAGIC {
        return Err(EG_ERR_HANDLE);
    }
    // SAFETY: the magic says `eg_runner_init` wrote a whole `RunnerSlot` here; the caller
    // gives this call exclusive use of the runner.
    Ok(unsafe { &mut *r.cast::<RunnerSlot>() })
}

/// Opens the blob at `blob` (`blob_len` bytes) into `model`: parses and validates all of it
/// (lengths, magic, version, CRC, every record against the network). Nothing is copied:
/// `model` points into the blob, which must stay valid and unchanged (in flash, or in RAM
/// not written) while `model` or a runner made from it is in use. The blob need not be
/// aligned (16-aligned, as the tool writes its sections, is best).
///
/// On failure `model` is left not initialised (`EG_ERR_HANDLE` for the calls that take it).
/// Errors: `EG_ERR_NULL`, `EG_ERR_HANDLE_MISALIGNED`, `EG_ERR_ARGUMENT` (a length past the
/// address space), `EG_ERR_OVERLAP` (the blob overlaps `model`), `EG_ERR_BLOB_*`.
///
/// # Safety
/// `model` points at an `eg_model` the caller owns; `blob` at `blob_len` readable bytes that
/// outlive the model's use.
#[no_mangle]
pub unsafe extern "C" fn eg_model_open(
    model: *mut eg_model,
    blob: *const u8,
    blob_len: usize,
) -> eg_status {
    status((|| {
        check_handle(model)?;
        // Invalid until the end: a failed open leaves no usable handle.
        // SAFETY: `model` is non-null and aligned (checked) and points at an `eg_model`.
        unsafe { ptr::write(model.cast::<u32>(), 0) };
        check_extent(blob, blob_len)?;
        if overlaps(
            model as usize,
            size_of::<eg_model>(),
            blob as usize,
            blob_len,
        ) {
            return Err(EG_ERR_OVERLAP);
        }
        // SAFETY: `blob` is non-null with a valid extent (checked); the caller promises the
        // bytes are readable and unchanged while the model is in use, which the 'static
        // lifetime stands for.
        let bytes: &'static [u8] = unsafe { core::slice::from_raw_parts(blob, blob_len) };
        let parsed = Model::from_bytes(bytes).map_err(blob_status)?;
        // SAFETY: `model` is aligned and large enough for a `ModelSlot` (compile-time
        // asserts) and does not overlap the blob (checked).
        unsafe {
            ptr::write(
                model.cast::<ModelSlot>(),
                ModelSlot {
                    magic: MODEL_MAGIC,
                    model: parsed,
                },
            )
        };
        Ok(())
    })())
}

/// Marks `model` as not initialised (later calls with it give `EG_ERR_HANDLE`). Nothing is
/// freed: the storage and the blob are the caller's. Errors: `EG_ERR_NULL`,
/// `EG_ERR_HANDLE_MISALIGNED`.
///
/// # Safety
/// `model` points at an `eg_model` the caller owns.
#[no_mangle]
pub unsafe extern "C" fn eg_model_release(model: *mut eg_model) -> eg_status {
    status((|| {
        check_handle(model)?;
        // SAFETY: non-null and aligned (checked), an `eg_model` the caller owns.
        unsafe { ptr::write(model.cast::<u32>(), 0) };
        Ok(())
    })())
}

/// The streamed plan of `model`, sized for its int16 tensors (`Err`: it has none).
fn streamed_plan(model: &Model<'_>) -> Result<StreamPlan, eg_status> {
    stream_plan_mixed(model.graph(), 0, model.wide_mask()).map_err(|_| EG_ERR_NO_STREAMED_SCHEDULE)
}

/// Bytes of the streamed schedule's arena for `model` (`Err`: it has none).
fn streamed_bytes(model: &Model<'_>) -> Result<usize, eg_status> {
    streamed_plan(model).map(|p| p.bytes())
}

/// Bytes of the input frame of `model` (two a value for an int16 input).
fn frame_bytes(model: &Model<'_>) -> usize {
    model.graph().input_shape().len() * model.precision(0).bytes()
}

/// Fills `info` with what the blob in `model` holds (network, sizes, the tensor schedule's
/// arena bytes). Errors: `EG_ERR_NULL`, `EG_ERR_HANDLE_MISALIGNED`, `EG_ERR_HANDLE`.
///
/// # Safety
/// `model` points at an `eg_model`, `info` at a writable `eg_model_info`.
#[no_mangle]
pub unsafe extern "C" fn eg_model_get_info(
    model: *const eg_model,
    info: *mut eg_model_info,
) -> eg_status {
    status((|| {
        // SAFETY: the caller's promise about `model`; checked inside.
        let m = unsafe { model_ref(model) }?;
        if info.is_null() {
            return Err(EG_ERR_NULL);
        }
        let g = m.graph();
        let spec = m.spec();
        let input = g.input_shape();
        let out = g.output_shape();
        let q = m.tensor_quant(0).ok_or(EG_ERR_INTERNAL)?;
        let u32_of = |v: usize| u32::try_from(v).map_err(|_| EG_ERR_INTERNAL);
        let value = eg_model_info {
            arch: u32::from(spec.arch.code()),
            in_channels: u32_of(spec.in_channels)?,
            channels: u32_of(spec.channels)?,
            height: u32_of(input.h)?,
            width: u32_of(input.w)?,
            out_height: u32_of(out.h)?,
            out_width: u32_of(out.w)?,
            nodes: u32_of(g.len())?,
            params: g.param_count() as u64,
            macs: g.macs(),
            blob_bytes: m.bytes().len(),
            input_bytes: input.len(),
            arena_bytes_tensors: plan(g).bytes(),
            input_scale: q.scale,
            input_zero_point: q.zero_point,
        };
        // SAFETY: `info` is non-null (checked) and the caller promises a writable
        // `eg_model_info`; `write_unaligned` needs no alignment.
        unsafe { ptr::write_unaligned(info, value) };
        Ok(())
    })())
}

/// The memory `schedule` (`EG_SCHEDULE_TENSORS` or `EG_SCHEDULE_STREAMED`) needs for
/// `model`, from the blob's plan: `*arena_bytes` for the arena (aligned to
/// `EG_ARENA_ALIGN`), and `*input_bytes` (may be NULL: not asked) for the separate input
/// buffer (0 for the tensor schedule, whose input is in the arena; `height * width *
/// in_channels` for the streamed one). Errors: `EG_ERR_NULL`, `EG_ERR_HANDLE_MISALIGNED`,
/// `EG_ERR_HANDLE`, `EG_ERR_ARGUMENT` (unknown schedule), `EG_ERR_NO_STREAMED_SCHEDULE`.
///
/// Stack: the streamed schedule's plan is computed here (and in `eg_runner_init`) at run
/// time, by the runtime's `const fn` planner, which keeps its working tables on the stack:
/// about 150 KB on a Cortex-M7 for ECA-GraspNet (the tensor schedule's plan takes a few KB).
/// A firmware that knows its network can size its arena at build time instead.
///
/// # Safety
/// `model` points at an `eg_model`, `arena_bytes` (and `input_bytes` unless NULL) at a
/// writable `size_t`.
#[no_mangle]
pub unsafe extern "C" fn eg_arena_size(
    model: *const eg_model,
    schedule: u32,
    arena_bytes: *mut usize,
    input_bytes: *mut usize,
) -> eg_status {
    status((|| {
        // SAFETY: the caller's promise about `model`; checked inside.
        let m = unsafe { model_ref(model) }?;
        if arena_bytes.is_null() {
            return Err(EG_ERR_NULL);
        }
        let (arena, input) = match schedule {
            EG_SCHEDULE_TENSORS => (plan(m.graph()).bytes(), 0),
            EG_SCHEDULE_STREAMED => (streamed_bytes(&m)?, frame_bytes(&m)),
            _ => return Err(EG_ERR_ARGUMENT),
        };
        // SAFETY: `arena_bytes` is non-null (checked), a writable `size_t` (the caller's
        // promise); unaligned writes need no alignment.
        unsafe { ptr::write_unaligned(arena_bytes, arena) };
        if !input_bytes.is_null() {
            // SAFETY: as above, for `input_bytes`.
            unsafe { ptr::write_unaligned(input_bytes, input) };
        }
        Ok(())
    })())
}

/// Makes `runner`: the model in `model` under `schedule`, over the caller's arena (`arena`,
/// `arena_len` bytes, 16-aligned, at least `eg_arena_size`'s `arena_bytes`) and, for
/// `EG_SCHEDULE_STREAMED`, the caller's input buffer (`input`, `input_len` bytes, at least
/// `eg_arena_size`'s `input_bytes`; ignored, and may be NULL, for `EG_SCHEDULE_TENSORS`).
/// The runner owns neither: both must stay valid and be used for nothing else while the
/// runner is in use; the arena need not be zeroed. The runner copies the model (the
/// `eg_model` may go), but points into the blob.
///
/// On failure `runner` is left not initialised. Errors: `EG_ERR_NULL`,
/// `EG_ERR_HANDLE_MISALIGNED`, `EG_ERR_HANDLE` (model), `EG_ERR_ARGUMENT` (unknown
/// schedule, a length past the address space), `EG_ERR_NO_STREAMED_SCHEDULE`,
/// `EG_ERR_ARENA_MISALIGNED`, `EG_ERR_ARENA_TOO_SMALL`, `EG_ERR_INPUT_SIZE`,
/// `EG_ERR_OVERLAP` (arena, input buffer, blob and the runner storage must be disjoint).
///
/// # Safety
/// `runner` points at an `eg_runner` the caller owns, `model` at an `eg_model`, `arena` at
/// `arena_len` writable bytes and `input` (streamed) at `input_len` writable bytes, valid
/// for the runner's use.
#[no_mangle]
pub unsafe extern "C" fn eg_runner_init(
    runner: *mut eg_runner,
    model: *const eg_model,
    schedule: u32,
    arena: *mut u8,
    arena_len: usize,
    input: *mut i8,
    input_len: usize,
) -> eg_status {
    status((|| {
        check_handle(runner)?;
        check_handle(model)?;
        if overlaps(
            runner as usize,
            size_of::<eg_runner>(),
            model as usize,
            size_of::<eg_model>(),
        ) {
            return Err(EG_ERR_OVERLAP);
        }
        // SAFETY: non-null and aligned (checked), an `eg_runner` the caller owns: marked
        // not initialised until the end.
        unsafe { ptr::write(runner.cast::<u32>(), 0) };
        // SAFETY: the caller's promise about `model`; checked inside.
        let m = unsafe { model_ref(model) }?;
        if schedule != EG_SCHEDULE_TENSORS && schedule != EG_SCHEDULE_STREAMED {
            return Err(EG_ERR_ARGUMENT);
        }
        check_extent(arena, arena_len)?;
        let runner_at = runner as usize;
        let runner_len = size_of::<eg_runner>();
        let blob = m.bytes();
        let (blob_at, blob_len) = (blob.as_ptr() as usize, blob.len());
        let arena_at = arena as usize;
        if overlaps(arena_at, arena_len, runner_at, runner_len)
            || overlaps(arena_at, arena_len, blob_at, blob_len)
        {
            return Err(EG_ERR_OVERLAP);
        }
        if !arena_at.is_multiple_of(EG_ARENA_ALIGN) {
            return Err(EG_ERR_ARENA_MISALIGNED);
        }
        // SAFETY: `arena` is non-null with a valid extent (checked), disjoint from the
        // runner's storage and the blob (checked); the caller gives it to the runner for as
        // long as the runner is in use, which the 'static lifetime stands for.
        let arena_slice: &'static mut [u8] =
            unsafe { core::slice::from_raw_parts_mut(arena, arena_len) };
        let engine = if schedule == EG_SCHEDULE_TENSORS {
            Engine::Tensors {
                runner: Runner::new(m, arena_slice).map_err(run_status)?,
                arena: arena_at,
                arena_len,
            }
        } else {
            let plan = streamed_plan(&m)?;
            if arena_len < plan.bytes() {
                return Err(EG_ERR_ARENA_TOO_SMALL);
            }
            let need = frame_bytes(&m);
            check_extent(input, input_len)?;
            if input_len < need {
                return Err(EG_ERR_INPUT_SIZE);
            }
            let input_at = input as usize;
            if overlaps(input_at, need, runner_at, runner_len)
                || overlaps(input_at, need, blob_at, blob_len)
                || overlaps(input_at, need, arena_at, arena_len)
            {
                return Err(EG_ERR_OVERLAP);
            }
            // The model prepared once, and the runtime's own checks (plan, arena), here rather
            // than at the first run.
            let prepared = Prepared::new(m).map_err(run_status)?;
            StreamRunner::from_prepared(prepared.clone(), &plan, &mut *arena_slice)
                .map_err(run_status)?;
            Engine::Streamed {
                prepared,
                plan,
                arena,
                arena_len,
                input,
                input_len: need,
            }
        };
        // SAFETY: `runner` is aligned and large enough for a `RunnerSlot` (compile-time
        // asserts), owned by the caller, and disjoint from the buffers it refers to.
        unsafe {
            ptr::write(
                runner.cast::<RunnerSlot>(),
                RunnerSlot {
                    magic: RUNNER_MAGIC,
                    engine,
                },
            )
        };
        Ok(())
    })())
}

/// Marks `runner` as not initialised (later calls with it give `EG_ERR_HANDLE`); the arena
/// and input buffer are the caller's again. Errors: `EG_ERR_NULL`, `EG_ERR_HANDLE_MISALIGNED`.
///
/// # Safety
/// `runner` points at an `eg_runner` the caller owns.
#[no_mangle]
pub unsafe extern "C" fn eg_runner_release(runner: *mut eg_runner) -> eg_status {
    status((|| {
        check_handle(runner)?;
        // SAFETY: non-null and aligned (checked), an `eg_runner` the caller owns.
        unsafe { ptr::write(runner.cast::<u32>(), 0) };
        Ok(())
    })())
}

impl Engine {
    /// The model.
    fn model(&self) -> Model<'static> {
        match self {
            Engine::Tensors { runner, .. } => *runner.model(),
            Engine::Streamed { prepared, .. } => *prepared.model(),
        }
    }

    /// The network input (NHWC int8): in the arena (tensors) or the input buffer (streamed).
    fn input_mut(&mut self) -> &mut [i8] {
        match self {
            Engine::Tensors { runner, .. } => runner.input_mut(),
            // SAFETY: `eg_runner_init` checked `input` (non-null, valid extent of at least
            // `input_len` bytes, disjoint from the arena, blob and runner) and the caller
            // gave it to the runner; `&mut self` makes this the only reference.
            Engine::Streamed {
                input, input_len, ..
            } => unsafe { core::slice::from_raw_parts_mut(*input, *input_len) },
        }
    }

    /// The `(address, length)` of the memory the runner writes: its arena, and (streamed)
    /// its input buffer.
    fn writes(&self) -> [(usize, usize); 2] {
        match self {
            Engine::Tensors {
                arena, arena_len, ..
            } => [(*arena, *arena_len), (0, 0)],
            Engine::Streamed {
                arena,
                arena_len,
                input,
                input_len,
                ..
            } => [(*arena as usize, *arena_len), (*input as usize, *input_len)],
        }
    }
}

/// Writes the network input (the quantized NHWC int8 of the model's input size) straight
/// into `runner`'s input: `*input` is set to it and `*len` to its bytes (`height * width *
/// in_channels`). The pointer is valid until the runner is released or re-initialised; fill
/// it before `eg_run` (instead of `eg_preprocess`). Errors: `EG_ERR_NULL`,
/// `EG_ERR_HANDLE_MISALIGNED`, `EG_ERR_HANDLE`.
///
/// # Safety
/// `runner` points at an `eg_runner`, `input` at a writable `int8_t *`, `len` at a writable
/// `size_t`.
#[no_mangle]
pub unsafe extern "C" fn eg_runner_input(
    runner: *mut eg_runner,
    input: *mut *mut i8,
    len: *mut usize,
) -> eg_status {
    status((|| {
        // SAFETY: the caller's promise about `runner`; checked inside.
        let slot = unsafe { runner_mut(runner) }?;
        if input.is_null() || len.is_null() {
            return Err(EG_ERR_NULL);
        }
        let writes = slot.engine.writes();
        check_out(input, runner, &writes)?;
        check_out(len, runner, &writes)?;
        let buf = slot.engine.input_mut();
        // SAFETY: both non-null (checked) and writable (the caller's promise); unaligned
        // writes need no alignment.
        unsafe {
            ptr::write_unaligned(input, buf.as_mut_ptr());
            ptr::write_unaligned(len, buf.len());
        }
        Ok(())
    })())
}

/// Describes the camera-frame file at `bytes` (`len` bytes: what `quantize detect
/// --save-camera` writes, header `EGCF`) as an `eg_camera_frame` whose images point into
/// `bytes` (which must stay valid while the frame is used). Errors: `EG_ERR_NULL`,
/// `EG_ERR_ARGUMENT`, `EG_ERR_CAMERA_FILE`, the `EG_ERR_FRAME_*` and `EG_ERR_DEPTH` of its
/// images.
///
/// # Safety
/// `bytes` points at `len` readable bytes, `frame` at a writable `eg_camera_frame`.
#[no_mangle]
pub unsafe extern "C" fn eg_camera_file(
    bytes: *const u8,
    len: usize,
    frame: *mut eg_camera_frame,
) -> eg_status {
    status((|| {
        check_extent(bytes, len)?;
        if frame.is_null() {
            return Err(EG_ERR_NULL);
        }
        // SAFETY: non-null with a valid extent (checked), readable for this call (the
        // caller's promise).
        let file = unsafe { core::slice::from_raw_parts(bytes, len) };
        let f = parse_camera_file(file).map_err(|e| match e {
            CameraFileError::Image(p) => preprocess_status(p),
            _ => EG_ERR_CAMERA_FILE,
        })?;
        let colour = match f.colour {
            Some(c) => eg_colour_image {
                data: c.data().as_ptr(),
                len: c.data().len(),
                width: c.width(),
                height: c.height(),
                stride: c.stride(),
                format: match c.format() {
                    ColourFormat::Rgb888 => EG_COLOUR_RGB888,
                    ColourFormat::Rgb565Le => EG_COLOUR_RGB565_LE,
                    ColourFormat::Rgb565Be => EG_COLOUR_RGB565_BE,
                },
            },
            None => eg_colour_image {
                data: ptr::null(),
                len: 0,
                width: 0,
                height: 0,
                stride: 0,
                format: EG_COLOUR_NONE,
            },
        };
        let depth = match f.depth {
            Some(d) => {
                let (format, metres_per_unit) = match d.format() {
                    DepthFormat::F32Le => (EG_DEPTH_F32_LE, 0.0),
                    DepthFormat::Z16Le { metres_per_unit } => (EG_DEPTH_Z16_LE, metres_per_unit),
                };
                eg_depth_image {
                    data: d.data().as_ptr(),
                    len: d.data().len(),
                    width: d.width(),
                    height: d.height(),
                    stride: d.stride(),
                    format,
                    metres_per_unit,
                }
            }
            None => eg_depth_image {
                data: ptr::null(),
                len: 0,
                width: 0,
                height: 0,
                stride: 0,
                format: EG_DEPTH_NONE,
                metres_per_unit: 0.0,
            },
        };
        // SAFETY: `frame` is non-null (checked) and writable (the caller's promise).
        unsafe { ptr::write_unaligned(frame, eg_camera_frame { colour, depth }) };
        Ok(())
    })())
}

/// A checked `(address, length)` of an image's buffer, or `None` for an absent image.
type Extent = Option<(usize, usize)>;

/// The colour image `c` as the runtime's view, with its buffer's extent.
///
/// # Safety
/// For a present image, `c.data` points at `c.len` bytes readable during the call.
unsafe fn colour_view(c: &eg_colour_image) -> Result<(Option<ColourImage<'_>>, Extent), eg_status> {
    let format = match c.format {
        EG_COLOUR_NONE => return Ok((None, None)),
        EG_COLOUR_RGB888 => ColourFormat::Rgb888,
        EG_COLOUR_RGB565_LE => ColourFormat::Rgb565Le,
        EG_COLOUR_RGB565_BE => ColourFormat::Rgb565Be,
        _ => return Err(EG_ERR_ARGUMENT),
    };
    check_extent(c.data, c.len)?;
    // SAFETY: non-null with a valid extent (checked), readable during the call (the
    // caller's promise).
    let data = unsafe { core::slice::from_raw_parts(c.data, c.len) };
    let image = if c.stride == 0 {
        ColourImage::new(data, c.width, c.height, format)
    } else {
        ColourImage::with_stride(data, c.width, c.height, c.stride, format)
    }
    .map_err(preprocess_status)?;
    Ok((Some(image), Some((c.data as usize, c.len))))
}

/// The depth image `d` as the runtime's view, with its buffer's extent.
///
/// # Safety
/// For a present image, `d.data` points at `d.len` bytes readable during the call.
unsafe fn depth_view(d: &eg_depth_image) -> Result<(Option<DepthImage<'_>>, Extent), eg_status> {
    let format = match d.format {
        EG_DEPTH_NONE => return Ok((None, None)),
        EG_DEPTH_F32_LE => DepthFormat::F32Le,
        EG_DEPTH_Z16_LE => DepthFormat::Z16Le {
            metres_per_unit: d.metres_per_unit,
        },
        _ => return Err(EG_ERR_ARGUMENT),
    };
    check_extent(d.data, d.len)?;
    // SAFETY: non-null with a valid extent (checked), readable during the call (the
    // caller's promise).
    let data = unsafe { core::slice::from_raw_parts(d.data, d.len) };
    let image = if d.stride == 0 {
        DepthImage::new(data, d.width, d.height, format)
    } else {
        DepthImage::with_stride(data, d.width, d.height, d.stride, format)
    }
    .map_err(preprocess_status)?;
    Ok((Some(image), Some((d.data as usize, d.len))))
}

/// The runtime's crop for `crop` (NULL: centred).
///
/// # Safety
/// `crop`, when not NULL, points at a readable `eg_crop`.
unsafe fn crop_of(crop: *const eg_crop) -> Result<Crop, eg_status> {
    if crop.is_null() {
        return Ok(Crop::Centre);
    }
    // SAFETY: non-null (checked), readable (the caller's promise); unaligned reads need no
    // alignment; every bit pattern is a valid `eg_crop` (integers only).
    let c = unsafe { ptr::read_unaligned(crop) };
    match c.kind {
        EG_CROP_CENTRE => Ok(Crop::Centre),
        EG_CROP_CENTRED_ON => Ok(Crop::CentredOn {
            row: c.row,
            col: c.col,
        }),
        EG_CROP_AT => Ok(Crop::At {
            top: usize::try_from(c.row).map_err(|_| EG_ERR_ARGUMENT)?,
            left: usize::try_from(c.col).map_err(|_| EG_ERR_ARGUMENT)?,
        }),
        _ => Err(EG_ERR_ARGUMENT),
    }
}

/// Pre-processes the camera frame `frame` into `runner`'s network input, as
/// `eca_grasp::preprocess::to_int8` does (DESIGN 4): the crop window (`crop`; NULL:
/// centred on the frame), depth `clip(d - mean, -1, 1)`, RGB `v / 255 - mean`, quantized
/// with the blob's input quantization. The frame's buffers are only read during the call
/// and must not overlap the runner's storage, arena or input buffer. `window` (may be NULL)
/// receives the crop window. Errors: `EG_ERR_NULL`, `EG_ERR_HANDLE_MISALIGNED`,
/// `EG_ERR_HANDLE`, `EG_ERR_ARGUMENT` (a format or crop code), `EG_ERR_OVERLAP`,
/// `EG_ERR_FRAME_SHORT`, `EG_ERR_FRAME_LAYOUT`, `EG_ERR_FRAME_MISSING`, `EG_ERR_CROP`,
/// `EG_ERR_DEPTH`.
///
/// # Safety
/// `runner` points at an `eg_runner`; `frame` at a readable `eg_camera_frame` whose present
/// images point at `len` readable bytes each; `crop` (unless NULL) at a readable `eg_crop`;
/// `window` (unless NULL) at a writable `eg_window`.
#[no_mangle]
pub unsafe extern "C" fn eg_preprocess(
    runner: *mut eg_runner,
    frame: *const eg_camera_frame,
    crop: *const eg_crop,
    window: *mut eg_window,
) -> eg_status {
    status((|| {
        // SAFETY: the caller's promise about `runner`; checked inside.
        let slot = unsafe { runner_mut(runner) }?;
        if frame.is_null() {
            return Err(EG_ERR_NULL);
        }
        // SAFETY: non-null (checked), readable (the caller's promise); unaligned reads need
        // no alignment. Its pointers are checked before use; its format codes are `u32`s,
        // validated below.
        let f = unsafe { ptr::read_unaligned(frame) };
        // SAFETY: the caller's promise about the images' buffers.
        let (colour, colour_at) = unsafe { colour_view(&f.colour) }?;
        // SAFETY: as above.
        let (depth, depth_at) = unsafe { depth_view(&f.depth) }?;
        // SAFETY: as above, for `crop`.
        let crop = unsafe { crop_of(crop) }?;
        let model = slot.engine.model();
        let writes = slot.engine.writes();
        if !window.is_null() {
            check_out(window, runner, &writes)?;
        }
        for (at, len) in [colour_at, depth_at].into_iter().flatten() {
            let runner_hit = overlaps(at, len, runner as usize, size_of::<eg_runner>());
            let buffer_hit = writes.iter().any(|&(w, wl)| overlaps(at, len, w, wl));
            if runner_hit || buffer_hit {
                return Err(EG_ERR_OVERLAP);
            }
        }
        let q = model.tensor_quant(0).ok_or(EG_ERR_INTERNAL)?;
        let shape = model.graph().input_shape();
        let input = slot.engine.input_mut();
        let w = to_int8(
            &Frame { colour, depth },
            crop,
            shape,
            QuantParams::new(q.scale, q.zero_point),
            input,
        )
        .map_err(preprocess_status)?;
        if !window.is_null() {
            let value = eg_window {
                top: w.top,
                left: w.left,
                height: w.height,
                width: w.width,
            };
            // SAFETY: non-null (checked), writable (the caller's promise).
            unsafe { ptr::write_unaligned(window, value) };
        }
        Ok(())
    })())
}

/// The C form of a grasp.
fn c_grasp(g: &Grasp) -> eg_grasp {
    eg_grasp {
        row: g.row,
        col: g.col,
        angle: g.angle,
        length: g.length,
        width: g.width,
        quality: g.quality,
    }
}

/// Runs the network on `runner`'s input (filled by `eg_preprocess` or through
/// `eg_runner_input`), decodes up to `max_grasps` grasps (capped at `EG_MAX_GRASPS`; the
/// reference decoder otherwise: threshold 0.2, peaks 20 pixels apart, the smoothing of
/// DESIGN 5) into `grasps` (room for `max_grasps`, best first), and fills `detection` with
/// their count and the `maps-crc32`. The grasp array must not overlap the runner's storage,
/// arena or input buffer. The tensor schedule overwrites its input in the arena: fill it
/// again before the next run. Errors: `EG_ERR_NULL`, `EG_ERR_HANDLE_MISALIGNED`,
/// `EG_ERR_HANDLE`, `EG_ERR_ARGUMENT` (`max_grasps` 0), `EG_ERR_OVERLAP`, `EG_ERR_RUN`.
///
/// # Safety
/// `runner` points at an `eg_runner`, `grasps` at `max_grasps` writable `eg_grasp`s (only
/// the first `min(max_grasps, EG_MAX_GRASPS)` are written), `detection` at a writable
/// `eg_detection`.
#[no_mangle]
pub unsafe extern "C" fn eg_run(
    runner: *mut eg_runner,
    grasps: *mut eg_grasp,
    max_grasps: usize,
    detection: *mut eg_detection,
) -> eg_status {
    status((|| {
        // SAFETY: the caller's promise about `runner`; checked inside.
        let slot = unsafe { runner_mut(runner) }?;
        if detection.is_null() {
            return Err(EG_ERR_NULL);
        }
        if max_grasps == 0 {
            return Err(EG_ERR_ARGUMENT);
        }
        let n = max_grasps.min(EG_MAX_GRASPS);
        check_extent(grasps, n)?;
        let (g_at, g_len) = (grasps as usize, n * size_of::<eg_grasp>());
        let writes = slot.engine.writes();
        check_out(detection, runner, &writes)?;
        if writes.iter().any(|&(w, wl)| overlaps(g_at, g_len, w, wl))
            || overlaps(g_at, g_len, runner as usize, size_of::<eg_runner>())
        {
            return Err(EG_ERR_OVERLAP);
        }
        let config = DecodeConfig {
            num_peaks: n,
            ..DecodeConfig::DEFAULT
        };
        let (found, crc) = match &mut slot.engine {
            Engine::Tensors { runner: r, .. } => {
                r.run().map_err(run_status)?;
                let found = r.detect::<EG_MAX_GRASPS>(&config).map_err(run_status)?;
                (found, r.maps_crc32())
            }
            Engine::Streamed {
                prepared,
                plan,
                arena,
                arena_len,
                input,
                input_len,
            } => {
                // SAFETY: `eg_runner_init` checked both buffers (non-null, valid extents,
                // disjoint from each other, the blob and the runner) and the caller gave
                // them to the runner; `&mut slot` makes these the only references.
                let (a, i) = unsafe {
                    (
                        core::slice::from_raw_parts_mut(*arena, *arena_len),
                        core::slice::from_raw_parts(*input, *input_len),
                    )
                };
                let d = run_streamed(prepared, plan, a, i, &config)?;
                (d.grasps, d.maps_crc32)
            }
        };
        for (k, g) in found.iter().take(n).enumerate() {
            // SAFETY: `grasps` has room for `n` elements (the caller's promise, extent
            // checked), `k < n`, disjoint from the runner's memory (checked).
            unsafe { ptr::write_unaligned(grasps.add(k), c_grasp(g)) };
        }
        let value = eg_detection {
            maps_crc32: crc,
            n_grasps: found.len().min(n) as u32,
        };
        // SAFETY: non-null (checked), writable (the caller's promise).
        unsafe { ptr::write_unaligned(detection, value) };
        Ok(())
    })())
}

/// One streamed frame with a runner over `prepared` (copied into this frame, which is not
/// inlined into `eg_run`: the tensor schedule's calls keep no copy of it on their stack).
#[inline(never)]
fn run_streamed(
    prepared: &Prepared<'static>,
    plan: &StreamPlan,
    arena: &mut [u8],
    input: &[i8],
    config: &DecodeConfig,
) -> Result<Detection<EG_MAX_GRASPS>, eg_status> {
    let mut sr = StreamRunner::from_prepared(prepared.clone(), plan, arena).map_err(run_status)?;
    sr.run_detect::<EG_MAX_GRASPS>(input, config)
        .map_err(run_status)
}

/// The Cortex-M panic handler. No call of this API is meant to reach it (every input is
/// checked and mapped to a status code first; a blob that opens runs); if one did, it stops
/// here rather than return into C with broken state.
#[cfg(all(target_os = "none", not(test)))]
#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    loop {
        core::hint::spin_loop();
    }
}

#[cfg(test)]
mod tests;
