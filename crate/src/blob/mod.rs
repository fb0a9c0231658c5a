//! The versioned model-blob format, read zero-copy (e.g. straight from flash).
//!
//! A blob holds everything the int8 runtime needs besides the graph itself: which graph
//! ([`NetSpec`](crate::graph::NetSpec)), one activation quantization entry per graph tensor,
//! and one layer record per graph node with its int8 weights and fixed-point parameters. The
//! architecture is *not* stored; it is rebuilt from the header with
//! [`Graph::new`](crate::graph::Graph::new) and every record is checked against it.
//!
//! [`Model::from_bytes`] validates the whole blob up front (lengths, magic, version, CRC,
//! spec, every record against the graph, section bounds / overlap / alignment / exact length,
//! every scalar and per-channel parameter); after that no accessor can fail or panic.
//! With the `std` feature, [`write_blob`] produces exactly what the reader accepts.
//!
//! # A blob that parses runs
//!
//! The reader checks every record's parameters with the kernels' own validation
//! (`ConvParams::validate`, `EcaParams::validate`, `AddParams::validate` in
//! [`crate::kernels`]), run on exactly the parameters the runners build from the record and
//! the tensor table (one builder serves both). Every backend runs the same validation before
//! it computes, so for a model that [`Model::from_bytes`] accepted, neither
//! [`Runner::run`](crate::runner::Runner::run) nor
//! [`StreamRunner::run_rows`](crate::stream::StreamRunner::run_rows) can fail on a parameter, whatever
//! the input frame; their only errors are about the caller's arena, plan and frame length.
//! Every parameter is stored once, except an ECA record's two zero points, which must equal
//! the tensor table's ([`BlobError::ZeroPointMismatch`]). `crate/tests/all/blob_mutation.rs` and
//! the fuzz target in `crate/fuzz/` run both runners on every mutated blob that parses.
//!
//! ```
//! use eca_grasp::blob::{write_blob, LayerOp, LayerParams, LayerRecord, Model, TensorQuant};
//! use eca_grasp::graph::{Arch, Graph, NetSpec, Op};
//! use eca_grasp::kernels::EcaScalars;
//! use eca_grasp::quant::Rescale;
//!
//! let spec = NetSpec::new(Arch::GrConvNet3, 1, 4, 16, 16);
//! let graph = Graph::new(spec)?;
//! // A do-nothing model: zero weights, unit requantization.
//! let records: Vec<LayerRecord> = graph.nodes().iter().map(|n| match n.op {
//!     Op::Conv { spec, .. } => LayerRecord::conv(
//!         &spec,
//!         &vec![0; spec.weight_len()],
//!         &vec![0; spec.out_c],
//!         &vec![1 << 30; spec.out_c],
//!         &vec![0; spec.out_c],
//!         -128,
//!         127,
//!     ),
//!     // The zero points an ECA record stores must be its tensors' (here all -128).
//!     Op::Eca { k, .. } => LayerRecord::eca(&vec![0; k], &[0; 256], &EcaScalars {
//!         input_zero_point: -128,
//!         output_zero_point: -128,
//!         index: Rescale::ZERO,
//!         output: Rescale::new(1 << 30, 0),
//!     }.to_words()),
//!     Op::Add => LayerRecord::add(&[20, 1 << 30, 0, 1 << 30, 0, 1 << 30, 0]),
//!     // Pooling and upsampling carry no parameters (their output is quantized like their
//!     // input: all tensors share one quantization here).
//!     Op::MaxPool { .. } | Op::Upsample { .. } => LayerRecord::resample(LayerOp::of(&n.op)),
//! }).collect();
//! let quants = vec![TensorQuant { scale: 0.05, zero_point: -128 }; graph.tensor_count()];
//! let bytes = write_blob(spec, &quants, &records, "example")?;
//!
//! let model = Model::from_bytes(&bytes)?;
//! assert_eq!(model.metadata(), "example");
//! match model.layer(0).unwrap().params() {
//!     LayerParams::Conv(c) => assert_eq!(c.weights.len(), 4 * 1 * 9 * 9),
//!     _ => unreachable!(),
//! }
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! # Format, version 3
//!
//! All integers are little-endian; offsets are absolute byte offsets from the start of the
//! file. `n` is the graph's node count, so there are `n + 1` tensors. `align16(x)` rounds up
//! to a multiple of 16.
//!
//! ## File layout
//!
//! | offset | length | content |
//! |---|---|---|
//! | 0 | 32 | header (below) |
//! | 32 | `8 (n + 1)` | tensor-quant table: one entry per tensor, tensor 0 = input, tensor `i + 1` = output of node `i` |
//! | `align16(32 + 8 (n + 1))` =: `L` | `80 n` | layer table: one record per node, in graph order |
//! | `L + 80 n` =: `M` | `m` | metadata: free-form UTF-8 (source weights, calibration, ...), `m` may be 0 |
//! | `align16(M + m)` =: `D` | ... | data region: the layer sections, each at a 16-aligned offset, in any order, not overlapping |
//! | `total_len - 4` | 4 | CRC trailer |
//!
//! The padding bytes between the tensor-quant table and `L`, and between `M + m` and `D`,
//! must be zero. Gaps between sections are allowed (their content is covered by the CRC but
//! not otherwise checked).
//!
//! ## Header (32 bytes)
//!
//! | offset | size | type | field |
//! |---|---|---|---|
//! | 0 | 8 | `[u8; 8]` | magic [`MAGIC`] = `b"ECAGRASP"` |
//! | 8 | 2 | `u16` | format version, 1, 2, 3 or [`FORMAT_VERSION`] = 4 (version 1 is version 2 with every weight-layout code 0; version 2 is version 3 with every tensor int8, its entries' zero points `i32`; version 3 is version 4 but for a convolution from an int8 to an int16 tensor, which there keeps the int8 recipe: [`conv_sums_wide`]) |
//! | 10 | 1 | `u8` | architecture, [`Arch::code`](crate::graph::Arch::code) (1 = eca-graspnet, 2 = grconvnet3, 3 = ggcnn, 4 = ggcnn2) |
//! | 11 | 1 | `u8` | reserved, 0 |
//! | 12 | 4 | `u32` | `total_len`: length of the whole file in bytes, CRC trailer included |
//! | 16 | 2 | `u16` | input channels (1, 3 or 4) |
//! | 18 | 2 | `u16` | channel size C |
//! | 20 | 2 | `u16` | input height H |
//! | 22 | 2 | `u16` | input width W |
//! | 24 | 2 | `u16` | node count `n` (must equal the graph's) |
//! | 26 | 2 | `u16` | reserved, 0 |
//! | 28 | 4 | `u32` | metadata length `m` in bytes |
//!
//! ## Tensor-quant entry (8 bytes)
//!
//! | offset | size | type | field |
//! |---|---|---|---|
//! | 0 | 4 | `f32` | scale, in [`SCALE_MIN`](crate::quant::SCALE_MIN)` = 1e-12 ..= `[`SCALE_MAX`](crate::quant::SCALE_MAX)` = 1e6` (real = scale * (q - zero_point)) |
//! | 4 | 4 | `i32` | zero point, in [-128, 127] (versions 1 and 2) |
//!
//! From version 3 the last four bytes are:
//!
//! | offset | size | type | field |
//! |---|---|---|---|
//! | 4 | 2 | `i16` | zero point: in [-128, 127] for int8, 0 for int16 |
//! | 6 | 1 | `u8` | precision ([`Precision::code`](crate::kernels::Precision::code)): 0 int8, 1 int16 (TFLite's 16x8: symmetric int16 activations) |
//! | 7 | 1 | `u8` | reserved, 0 |
//!
//! The reader checks what the graph fixes: the four heads share one precision, an ECA,
//! pooling or upsampling output has its input's precision
//! ([`BlobError::PrecisionMismatch`]). A convolution with TFLite's 16x8 sums
//! ([`conv_sums_wide`]: an int16 input, or from version 4 an int8 input and an int16
//! output) stores its bias as `i64` (section 1 is `8 out_c` bytes), its shifts are at most 7
//! and each channel's accumulator is provably below `2^47` (`|bias| + 32768 sum |w|`, or
//! `255 sum |w|` for an int8 input); an addition with an int16 input has a left shift of at
//! most 15. Every node touching an int16 tensor is checked
//! by the int16 kernels' own validation ([`crate::kernels::wide`]).
//!
//! ## Layer record (80 bytes)
//!
//! | offset | size | type | field |
//! |---|---|---|---|
//! | 0 | 1 | `u8` | op code ([`LayerOp`]): 1 Conv2d, 2 ConvTranspose2d, 3 Eca, 4 Add, 5 MaxPool2d, 6 Upsample (bilinear, `align_corners`); must match the graph node |
//! | 1 | 1 | `u8` | flags: bit 0 = ReLU fused (must match the graph), bits 1..=2 = weight layout (version 2, Conv2d only: [`WeightLayout::code`](crate::kernels::WeightLayout::code), 0 = OHWI, 1 = columns; 0 otherwise), bits 4..=7 = dilation - 1 (Conv2d; must match the graph, 0 otherwise), other bits 0 |
//! | 2 | 1 | `u8` | scalar count (Conv: 2..=8, Eca: 6..=8, Add: 7..=8, MaxPool2d / Upsample: 0..=8; [`LayerOp::min_scalars`]) |
//! | 3 | 1 | `u8` | section count (Conv: 4, Eca: 2, Add / MaxPool2d / Upsample: 0) |
//! | 4 | 2 | `u16` | input tensor 0 |
//! | 6 | 2 | `u16` | input tensor 1 (Add), `0xFFFF` otherwise |
//! | 8 | 2 | `u16` | input channels (Eca / Add / MaxPool2d / Upsample: the channels) |
//! | 10 | 2 | `u16` | output channels (the same) |
//! | 12 | 1 | `u8` | kernel size k (Eca: the Conv1d k; MaxPool2d: the window; Add / Upsample: 0) |
//! | 13 | 1 | `u8` | stride (MaxPool2d: the window; Upsample: the scale factor; Eca / Add: 0) |
//! | 14 | 1 | `u8` | padding (Eca / Add: 0) |
//! | 15 | 1 | `u8` | output padding (transposed conv; otherwise 0) |
//! | 16 | 32 | `[i32; 8]` | scalars; the unused ones 0 |
//! | 48 | 32 | `[(u32, u32); 4]` | sections: (absolute offset, byte length); the unused ones (0, 0) |
//!
//! Geometry fields must equal the graph node's.
//!
//! ## Sections and scalars per op
//!
//! | op | section | content | exact length | checked |
//! |---|---|---|---|---|
//! | Conv2d / ConvTranspose2d | 0 | weights `i8`, OHWI `[out_c][ky][kx][in_c]`, or with layout code 1 (a dense Conv2d only) `[out_c][kx][ky][in_c]`, symmetric | `out_c k k in_c` | no -128 |
//! | | 1 | bias `i32 [out_c]` (scale = input scale * weight scale) | `4 out_c` | |
//! | | 2 | requantization multiplier `i32 [out_c]`, Q31 | `4 out_c` | 0 or in [2^30, 2^31) |
//! | | 3 | requantization shift `i32 [out_c]` (positive = left) | `4 out_c` | in [-31, 30] |
//! | | scalars | `[0]` act_min, `[1]` act_max, `[2..]` kernel-defined (read by no kernel) | | int8, min <= max, ReLU: act_min >= output zero point |
//! | Eca | 0 | Conv1d weights `i8 [k]` | `k` | |
//! | | 1 | sigmoid table, 256 x `u16` | 512 | |
//! | | scalars | `[0]` input zero point, `[1]` output zero point, `[2]` index multiplier, `[3]` index shift, `[4]` output multiplier, `[5]` output shift ([`EcaScalars::to_words`](crate::kernels::EcaScalars::to_words)), `[6..]` kernel-defined | | zero points equal to the tensor table's; multipliers 0 or in [2^30, 2^31), shifts in [-31, 30] |
//! | MaxPool2d / Upsample | scalars | `[0..]` kernel-defined (read by no kernel); the output tensor's quantization must equal the input's ([`BlobError::QuantMismatch`]) | | |
//! | Add | scalars | `[0]` left_shift, `[1]` in1_mult, `[2]` in1_shift, `[3]` in2_mult, `[4]` in2_shift, `[5]` out_mult, `[6]` out_shift ([`AddParams::to_words`](crate::kernels::AddParams::to_words)), `[7]` kernel-defined | | left_shift in [0, 20], multipliers 0 or in [2^30, 2^31), shifts in [-31, 30] |
//!
//! Zero points are the tensor table's (Conv: input and output tensors; Add: both inputs and
//! the output); the multiplier and shift ranges are [`Rescale::is_valid`](crate::quant::Rescale::is_valid)'s.
//!
//! ## CRC trailer
//!
//! The last 4 bytes (at `total_len - 4`) hold the CRC-32/ISO-HDLC (the zlib / PNG CRC,
//! [`crc::CRC_32_ISO_HDLC`]) of **every byte before it**, i.e. `bytes[0 .. total_len - 4]`:
//! header, tables, metadata, sections and padding.
//!
//! ## Validation order
//!
//! Length and framing come first, so that a short read is told apart from corruption:
//! [`BlobError::Truncated`] means "the header is intact but the slice ends early"; then the
//! CRC; then the contents: the header (its spec within the work bounds of
//! [Work per frame](#work-per-frame)), the tensor table, every record's structure (op,
//! geometry, counts, sections) and last every record's parameters. A blob embedded with `include_bytes!` has alignment 1; to get the
//! sections 16-aligned in memory wrap it, e.g.
//! `#[repr(C, align(16))] struct Aligned<T: ?Sized>(T);`
//! `static BLOB: &Aligned<[u8]> = &Aligned(*include_bytes!("model.bin"));`
//! (the runtime itself never relies on alignment: it reads `i32`s with `from_le_bytes`).
//! A blob stored in a larger flash partition can be cut to size with [`Model::peek_len`].
//!
//! ## Work per frame
//!
//! A blob's header names the graph, and the section lengths depend on the channel size but
//! not on the resolution, so a small forged blob with a valid CRC could ask for a graph that
//! takes minutes and gigabytes per frame (GG-CNN at 4092 x 4092: 98 G MACs, a 603 MB tensor
//! arena). The reader therefore bounds the work of one frame of any blob it accepts, right
//! after the framing checks: input height and width at most [`MAX_INPUT_SIDE`] (1024;
//! [`BlobError::InputTooLarge`]) and at most [`MAX_FRAME_MACS`] (16 G) multiply-accumulates
//! per frame ([`BlobError::TooManyMacs`]). Every network the project runs is far inside both
//! (the largest, GR-ConvNet3 C = 32 at 224 x 224, takes 11.02 G). Within them, over every
//! architecture, input channel count and channel size, the tensor schedule's arena is at most
//! 58.4 MB (GG-CNN, C = 52 at 1020 x 1020) and the streamed schedule executes at most 27.2 G
//! MACs, recomputation included (ECA-GraspNet, C = 9 at 944 x 944), in an arena of at most
//! 8.6 MB: `crate/tests/all/blob_budget.rs` checks both figures (against 64 MiB and 28 G) and
//! times the largest accepted graphs (`slowest_accepted_frames`: on a 2-core x86_64 without
//! AVX-512, the slowest frame, run and decode, is that ECA-GraspNet streamed, 6.7 s; with
//! the tensor schedule at most 2.5 s).

mod error;
#[cfg(feature = "std")]
mod pack;
mod params;
mod reader;
#[cfg(feature = "std")]
mod writer;

pub use error::BlobError;
#[cfg(feature = "std")]
pub use pack::{pack, packed_layers, unpack, Packing};
#[cfg(feature = "int16")]
pub(crate) use params::wide_kernel;
pub(crate) use params::{add_params, conv_params, eca_params, resample_geometry};
pub use reader::{AddLayer, ConvLayer, EcaLayer, LayerParams, LayerView, Model, Scalars};
#[cfg(feature = "std")]
pub use writer::{reseal, write_blob, write_blob_format, write_blob_mixed, LayerRecord};

use crate::graph::Op;
use crate::kernels::Precision;
use core::fmt;

/// The eight magic bytes every blob starts with.
pub const MAGIC: [u8; 8] = *b"ECAGRASP";
/// The newest format version this reader reads (it reads every version from 1: a version-1
/// blob is a version-2 blob whose layers all hold OHWI weights, a version-2 blob a version-3
/// blob whose tensors are all int8, a version-3 blob a version-4 blob whose convolutions
/// from int8 to int16 keep the int8 recipe). The writer writes version 4 for a blob with an
/// int16 tensor and version 2 otherwise, so an all-int8 blob's bytes are those of before.
pub const FORMAT_VERSION: u16 = 4;

/// The first version whose convolutions from an int8 to an int16 tensor compute TFLite's 16x8
/// sums ([`conv_sums_wide`]).
pub const WIDE_SUMS_VERSION: u16 = 4;

/// Whether a convolution from an `input` to an `output` tensor of a blob of format `version`
/// computes TFLite's 16x8 sums: an int64 bias (section 1 of `8 out_c` bytes), an int64
/// accumulator and TFLite's 64-bit requantization
/// ([`multiply_by_quantized_multiplier_64`](crate::kernels::wide::multiply_by_quantized_multiplier_64)),
/// as a TFLite 16x8 `CONV_2D` does after a `QUANTIZE` of an int8 input to int16 at its own
/// scale. That is every convolution reading an int16 tensor, and from version 4 every one
/// writing an int16 tensor; the others keep the int8 recipe (an int32 bias, gemmlowp's
/// rounding), as a version-3 blob's convolutions from int8 to int16 did.
pub const fn conv_sums_wide(version: u16, input: Precision, output: Precision) -> bool {
    matches!(input, Precision::Int16)
        || (version >= WIDE_SUMS_VERSION && matches!(output, Precision::Int16))
}
/// The version the writer gives a blob whose tensors are all int8.
pub const INT8_FORMAT_VERSION: u16 = 2;
/// Length of the fixed header.
pub const HEADER_LEN: usize = 32;
/// Length of one tensor-quant entry.
pub const TENSOR_QUANT_LEN: usize = 8;
/// Length of one layer record.
pub const RECORD_LEN: usize = 80;
/// Length of the CRC trailer.
pub const CRC_LEN: usize = 4;
/// Alignment of the layer table, the data region and every section inside the file.
pub const SECTION_ALIGN: usize = 16;
/// Most scalars a layer record holds.
pub const MAX_SCALARS: usize = 8;
/// Most sections a layer record holds.
pub const MAX_SECTIONS: usize = 4;
/// Bytes of an ECA sigmoid table section: [`ECA_TABLE_LEN`](crate::kernels::ECA_TABLE_LEN)
/// (256) `u16` entries.
pub const ECA_TABLE_BYTES: usize = 2 * crate::kernels::ECA_TABLE_LEN;
/// The largest input height and width a blob may declare: 1024 for ECA-GraspNet,
/// GR-ConvNet3 and GG-CNN2, so 1020 for GG-CNN (whose sizes are multiples of 12). A larger
/// header is [`BlobError::InputTooLarge`]. [`Graph::new`](crate::graph::Graph::new) itself
/// accepts up to 4096; the blob reader bounds what a (possibly forged) blob can make one
/// frame cost, see [the module docs](self#work-per-frame).
pub const MAX_INPUT_SIDE: usize = 1024;
/// The most multiply-accumulates one frame of a blob's graph may take
/// ([`Graph::macs`](crate::graph::Graph::macs)): 16 G, 1.45 times the largest network the
/// project runs (GR-ConvNet3 at C = 32, 224 x 224: 11.02 G; the paper's ECA-GraspNet, C = 32
/// at 224 x 224: 10.03 G). A larger graph is [`BlobError::TooManyMacs`]. See
/// [the module docs](self#work-per-frame).
pub const MAX_FRAME_MACS: u64 = 16_000_000_000;
/// Value of the second input field of a record whose node has one input.
pub const NO_INPUT: u16 = 0xFFFF;

/// Byte offsets of the header fields (see the module docs).
pub mod header {
    /// Magic, 8 bytes.
    pub const MAGIC: usize = 0;
    /// Format version, `u16`.
    pub const VERSION: usize = 8;
    /// Architecture code, `u8`.
    pub const ARCH: usize = 10;
    /// Reserved `u8`.
    pub const RESERVED0: usize = 11;
    /// Total length, `u32`.
    pub const TOTAL_LEN: usize = 12;
    /// Input channels, `u16`.
    pub const IN_CHANNELS: usize = 16;
    /// Channel size C, `u16`.
    pub const CHANNELS: usize = 18;
    /// Height, `u16`.
    pub const HEIGHT: usize = 20;
    /// Width, `u16`.
    pub const WIDTH: usize = 22;
    /// Node count, `u16`.
    pub const NODE_COUNT: usize = 24;
    /// Reserved `u16`.
    pub const RESERVED1: usize = 26;
    /// Metadata length, `u32`.
    pub const METADATA_LEN: usize = 28;
}

/// Byte offsets of the fields inside a layer record (see the module docs).
pub mod record {
    /// Op code, `u8`.
    pub const OP: usize = 0;
    /// Flags, `u8` (bit 0: ReLU).
    pub const FLAGS: usize = 1;
    /// Scalar count, `u8`.
    pub const N_SCALARS: usize = 2;
    /// Section count, `u8`.
    pub const N_SECTIONS: usize = 3;
    /// Input tensor 0, `u16`.
    pub const INPUT0: usize = 4;
    /// Input tensor 1, `u16`.
    pub const INPUT1: usize = 6;
    /// Input channels, `u16`.
    pub const IN_C: usize = 8;
    /// Output channels, `u16`.
    pub const OUT_C: usize = 10;
    /// Kernel size, `u8`.
    pub const K: usize = 12;
    /// Stride, `u8`.
    pub const STRIDE: usize = 13;
    /// Padding, `u8`.
    pub const PAD: usize = 14;
    /// Output padding, `u8`.
    pub const OUT_PAD: usize = 15;
    /// Scalars, 8 x `i32`.
    pub const SCALARS: usize = 16;
    /// Sections, 4 x (`u32` offset, `u32` length).
    pub const SECTIONS: usize = 48;
    /// Flag bit: ReLU fused.
    pub const FLAG_RELU: u8 = 1;
    /// Flags bits 4..=7: the convolution's dilation minus 1 (0 for every other op).
    pub const DILATION_SHIFT: u8 = 4;
    /// Mask of the dilation bits.
    pub const DILATION_MASK: u8 = 0xF0;
    /// Flags bits 1..=2 (format version 2): the convolution's weight layout,
    /// [`WeightLayout::code`](crate::kernels::WeightLayout::code) (0 in version 1 and for
    /// every other op).
    pub const LAYOUT_SHIFT: u8 = 1;
    /// Mask of the weight-layout bits.
    pub const LAYOUT_MASK: u8 = 0x06;
}

/// Offset of the layer table for a graph of `nodes` nodes.
pub const fn layer_table_offset(nodes: usize) -> usize {
    align16(HEADER_LEN + TENSOR_QUANT_LEN * (nodes + 1))
}

/// Offset of the metadata for a graph of `nodes` nodes.
pub const fn metadata_offset(nodes: usize) -> usize {
    layer_table_offset(nodes) + RECORD_LEN * nodes
}

/// `x` rounded up to a multiple of [`SECTION_ALIGN`] (saturating).
pub const fn align16(x: usize) -> usize {
    x.saturating_add(SECTION_ALIGN - 1) / SECTION_ALIGN * SECTION_ALIGN
}

/// The CRC the trailer must hold for `payload` (everything before the trailer).
pub fn crc32(payload: &[u8]) -> u32 {
    const CRC: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);
    CRC.checksum(payload)
}

/// What a layer record computes (byte 0 of a record).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum LayerOp {
    /// `Conv2d`.
    Conv2d,
    /// `ConvTranspose2d`.
    ConvTranspose2d,
    /// Efficient channel attention.
    Eca,
    /// Element-wise addition.
    Add,
    /// `k x k` max-pooling (GG-CNN2).
    MaxPool2d,
    /// Bilinear upsampling, `align_corners = true` (GG-CNN2).
    Upsample,
}

impl LayerOp {
    /// The op code stored in a record.
    pub const fn code(self) -> u8 {
        match self {
            LayerOp::Conv2d => 1,
            LayerOp::ConvTranspose2d => 2,
            LayerOp::Eca => 3,
            LayerOp::Add => 4,
            LayerOp::MaxPool2d => 5,
            LayerOp::Upsample => 6,
        }
    }

    /// Inverse of [`LayerOp::code`].
    pub const fn from_code(code: u8) -> Option<Self> {
        match code {
            1 => Some(LayerOp::Conv2d),
            2 => Some(LayerOp::ConvTranspose2d),
            3 => Some(LayerOp::Eca),
            4 => Some(LayerOp::Add),
            5 => Some(LayerOp::MaxPool2d),
            6 => Some(LayerOp::Upsample),
            _ => None,
        }
    }

    /// The record op a graph node needs.
    pub const fn of(op: &Op) -> Self {
        match op {
            Op::Conv { spec, .. } => {
                if spec.transposed {
                    LayerOp::ConvTranspose2d
                } else {
                    LayerOp::Conv2d
                }
            }
            Op::Eca { .. } => LayerOp::Eca,
            Op::Add => LayerOp::Add,
            Op::MaxPool { .. } => LayerOp::MaxPool2d,
            Op::Upsample { .. } => LayerOp::Upsample,
        }
    }

    /// Number of sections a record of this op has.
    pub const fn section_count(self) -> usize {
        match self {
            LayerOp::Conv2d | LayerOp::ConvTranspose2d => 4,
            LayerOp::Eca => 2,
            LayerOp::Add | LayerOp::MaxPool2d | LayerOp::Upsample => 0,
        }
    }

    /// Least number of scalars a record of this op has: the words its kernel reads (Conv:
    /// the clamp, 2; Eca: [`EcaScalars::WORDS`](crate::kernels::EcaScalars::WORDS), 6; Add:
    /// [`AddParams::WORDS`](crate::kernels::AddParams::WORDS), 7; pooling and upsampling: 0).
    /// Further scalars, up to
    /// [`MAX_SCALARS`], are kernel-defined and read by no kernel.
    pub const fn min_scalars(self) -> usize {
        match self {
            LayerOp::Conv2d | LayerOp::ConvTranspose2d => 2,
            LayerOp::Eca => crate::kernels::EcaScalars::WORDS,
            LayerOp::Add => crate::kernels::AddParams::WORDS,
            LayerOp::MaxPool2d | LayerOp::Upsample => 0,
        }
    }
}

impl fmt::Display for LayerOp {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            LayerOp::Conv2d => "Conv2d",
            LayerOp::ConvTranspose2d => "ConvTranspose2d",
            LayerOp::Eca => "Eca",
            LayerOp::Add => "Add",
            LayerOp::MaxPool2d => "MaxPool2d",
            LayerOp::Upsample => "Upsample",
        })
    }
}

/// Activation quantization of one graph tensor: `real = scale * (q - zero_point)`.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct TensorQuant {
    /// Scale, in [`SCALE_MIN`](crate::quant::SCALE_MIN)`..=`[`SCALE_MAX`](crate::quant::SCALE_MAX).
    pub scale: f32,
    /// Zero point, in [-128, 127].
    pub zero_point: i32,
}
