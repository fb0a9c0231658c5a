//! Zero-copy, validate-everything-up-front blob reader.

use super::params::validate_params;
use super::{
    align16, crc32, header as h, layer_table_offset, metadata_offset, record as r, BlobError,
    LayerOp, TensorQuant, CRC_LEN, ECA_TABLE_BYTES, FORMAT_VERSION, HEADER_LEN, MAGIC,
    MAX_FRAME_MACS, MAX_INPUT_SIDE, MAX_SCALARS, MAX_SECTIONS, NO_INPUT, RECORD_LEN, SECTION_ALIGN,
    TENSOR_QUANT_LEN,
};
use crate::graph::{Arch, ConvSpec, Graph, NetSpec, Node, Op, TensorId};
use crate::kernels::Precision;
use crate::kernels::{Resample, WeightLayout};
use crate::quant::{scale_is_valid, I32s, I64s, U16s};
use core::fmt;

// Panic-free little-endian reads: a range outside `b` reads as 0. Every read the validated
// accessors do is inside ranges `from_bytes` has checked, so the fallback never shows.
fn rd<const N: usize>(b: &[u8], off: usize) -> [u8; N] {
    let mut out = [0u8; N];
    if let Some(s) = b.get(off..off.saturating_add(N)) {
        out.copy_from_slice(s);
    }
    out
}
fn u16_at(b: &[u8], off: usize) -> u16 {
    u16::from_le_bytes(rd(b, off))
}
fn u32_at(b: &[u8], off: usize) -> u32 {
    u32::from_le_bytes(rd(b, off))
}
fn i32_at(b: &[u8], off: usize) -> i32 {
    i32::from_le_bytes(rd(b, off))
}
fn sub(b: &[u8], off: usize, len: usize) -> &[u8] {
    b.get(off..off.saturating_add(len)).unwrap_or(&[])
}

/// The scalars of a layer record (at most [`MAX_SCALARS`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Scalars {
    vals: [i32; MAX_SCALARS],
    len: usize,
}

impl Scalars {
    /// The scalars present.
    pub fn as_slice(&self) -> &[i32] {
        &self.vals[..self.len.min(MAX_SCALARS)]
    }
    /// Scalar `i`, or 0 when the record has fewer.
    pub fn get_or_zero(&self, i: usize) -> i32 {
        self.as_slice().get(i).copied().unwrap_or(0)
    }
    /// Number of scalars present.
    pub const fn len(&self) -> usize {
        self.len
    }
    /// True when the record has none.
    pub const fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// Parameters of a `Conv2d` or `ConvTranspose2d` layer.
#[derive(Clone, Copy, Debug)]
pub struct ConvLayer<'a> {
    /// Geometry (from the graph; equal to the record's).
    pub spec: ConvSpec,
    /// ReLU fused (also expressed by `act_min`).
    pub relu: bool,
    /// Weights, ordered as `layout` says (OHWI `[out_c][ky][kx][in_c]` unless the blob was
    /// packed for a target), in [-127, 127].
    pub weights: &'a [i8],
    /// The order of `weights` (format version 2; always OHWI in version 1).
    pub layout: WeightLayout,
    /// Bias per output channel, for the int8 recipe (empty where `bias64` is not).
    pub bias: I32s<'a>,
    /// Bias per output channel, for TFLite's 16x8 sums (format version 3 on; an int16 input,
    /// or from version 4 an int16 output: [`conv_sums_wide`](super::conv_sums_wide); empty
    /// where `bias` is not).
    pub bias64: I64s<'a>,
    /// Q31 requantization multiplier per output channel (0 or in [2^30, 2^31)).
    pub multiplier: I32s<'a>,
    /// Requantization shift per output channel, in [-31, 30] (positive = left).
    pub shift: I32s<'a>,
    /// Output clamp, low end.
    pub act_min: i8,
    /// Output clamp, high end (>= `act_min`).
    pub act_max: i8,
    /// All scalars of the record (`[0]`, `[1]` are `act_min`, `act_max`).
    pub scalars: Scalars,
}

/// Parameters of an ECA layer.
#[derive(Clone, Copy, Debug)]
pub struct EcaLayer<'a> {
    /// Conv1d kernel size.
    pub k: usize,
    /// Conv1d weights, `k` of them.
    pub weights: &'a [i8],
    /// The 256-entry sigmoid table.
    pub table: U16s<'a>,
    /// Kernel-defined scalars.
    pub scalars: Scalars,
}

/// Parameters of an element-wise addition (TFLite ADD recipe; absent scalars read 0).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct AddLayer {
    /// Scalar 0.
    pub left_shift: i32,
    /// Scalar 1.
    pub in1_multiplier: i32,
    /// Scalar 2.
    pub in1_shift: i32,
    /// Scalar 3.
    pub in2_multiplier: i32,
    /// Scalar 4.
    pub in2_shift: i32,
    /// Scalar 5.
    pub out_multiplier: i32,
    /// Scalar 6.
    pub out_shift: i32,
    /// All scalars of the record.
    pub scalars: Scalars,
}

/// A layer's parameters, by op.
#[derive(Clone, Copy, Debug)]
pub enum LayerParams<'a> {
    /// `Conv2d` or `ConvTranspose2d` (see `spec.transposed`).
    Conv(ConvLayer<'a>),
    /// ECA.
    Eca(EcaLayer<'a>),
    /// Addition.
    Add(AddLayer),
    /// Max-pooling or upsampling (no parameters: the geometry is the graph's).
    Resample(ResampleLayer),
}

/// A max-pooling or upsampling layer: no weights, its output quantized like its input.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ResampleLayer {
    /// The operation (from the graph; equal to the record's geometry).
    pub op: Resample,
    /// Kernel-defined scalars (read by no kernel).
    pub scalars: Scalars,
}

/// One validated layer record, borrowing its sections from the blob.
#[derive(Clone, Copy, Debug)]
pub struct LayerView<'a> {
    index: usize,
    op: LayerOp,
    node_op: Op,
    relu: bool,
    layout: WeightLayout,
    /// A convolution with TFLite's 16x8 sums ([`conv_sums_wide`](super::conv_sums_wide): its
    /// bias section holds int64s).
    wide_sums: bool,
    scalars: Scalars,
    sections: [&'a [u8]; MAX_SECTIONS],
    n_sections: usize,
}

impl<'a> LayerView<'a> {
    /// Node index.
    pub const fn index(&self) -> usize {
        self.index
    }
    /// The op.
    pub const fn op(&self) -> LayerOp {
        self.op
    }
    /// ReLU fused (convolutions only).
    pub const fn relu(&self) -> bool {
        self.relu
    }
    /// The order of the weights (OHWI for every op but a packed Conv2d).
    pub const fn layout(&self) -> WeightLayout {
        self.layout
    }
    /// The record's scalars.
    pub fn scalars(&self) -> &[i32] {
        self.scalars.as_slice()
    }
    /// The record's sections, raw.
    pub fn sections(&self) -> &[&'a [u8]] {
        &self.sections[..self.n_sections.min(MAX_SECTIONS)]
    }
    /// Section `i`, or an empty slice when the record has fewer.
    pub fn section(&self, i: usize) -> &'a [u8] {
        self.sections().get(i).copied().unwrap_or(&[])
    }
    /// The int8 weights (section 0 of a conv or ECA record; empty for Add).
    pub fn weights(&self) -> &'a [i8] {
        match self.op {
            LayerOp::Add | LayerOp::MaxPool2d | LayerOp::Upsample => &[],
            _ => bytemuck::cast_slice(self.section(0)),
        }
    }
    /// The typed parameters.
    pub fn params(&self) -> LayerParams<'a> {
        let s = self.scalars;
        match self.node_op {
            Op::Conv { spec, relu, .. } => LayerParams::Conv(ConvLayer {
                spec,
                relu,
                weights: self.weights(),
                layout: self.layout,
                bias: if self.wide_sums {
                    I32s::default()
                } else {
                    I32s::truncating(self.section(1))
                },
                bias64: if self.wide_sums {
                    I64s::truncating(self.section(1))
                } else {
                    I64s::default()
                },
                multiplier: I32s::truncating(self.section(2)),
                shift: I32s::truncating(self.section(3)),
                act_min: s.get_or_zero(0).clamp(-128, 127) as i8,
                act_max: s.get_or_zero(1).clamp(-128, 127) as i8,
                scalars: s,
            }),
            Op::Eca { k, .. } => LayerParams::Eca(EcaLayer {
                k,
                weights: self.weights(),
                table: U16s::truncating(self.section(1)),
                scalars: s,
            }),
            Op::Add => LayerParams::Add(AddLayer {
                left_shift: s.get_or_zero(0),
                in1_multiplier: s.get_or_zero(1),
                in1_shift: s.get_or_zero(2),
                in2_multiplier: s.get_or_zero(3),
                in2_shift: s.get_or_zero(4),
                out_multiplier: s.get_or_zero(5),
                out_shift: s.get_or_zero(6),
                scalars: s,
            }),
            Op::MaxPool { k } => LayerParams::Resample(ResampleLayer {
                op: Resample::MaxPool { k },
                scalars: s,
            }),
            Op::Upsample { factor } => LayerParams::Resample(ResampleLayer {
                op: Resample::Upsample { factor },
                scalars: s,
            }),
        }
    }
}

/// A validated model blob: the graph it describes plus zero-copy views of its parameters.
#[derive(Clone, Copy)]
pub struct Model<'a> {
    bytes: &'a [u8],
    graph: Graph,
    metadata: &'a str,
}

impl fmt::Debug for Model<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Model")
            .field("spec", &self.graph.spec())
            .field("bytes", &self.bytes.len())
            .field("metadata", &self.metadata)
            .finish()
    }
}

/// Expected geometry of a record: (field name, value) in record order.
fn expected_geometry(node: &Node) -> [(&'static str, usize, u32); 6] {
    let c = node.out_shape.c;
    let (in_c, out_c, k, stride, pad, out_pad) = match node.op {
        Op::Conv { spec, .. } => (
            spec.in_c,
            spec.out_c,
            spec.k,
            spec.stride,
            spec.pad,
            spec.out_pad,
        ),
        Op::Eca { k, .. } => (c, c, k, 0, 0, 0),
        Op::Add => (c, c, 0, 0, 0, 0),
        Op::MaxPool { k } => (c, c, k, k, 0, 0),
        Op::Upsample { factor } => (c, c, 0, factor, 0, 0),
    };
    [
        ("in_c", r::IN_C, in_c as u32),
        ("out_c", r::OUT_C, out_c as u32),
        ("k", r::K, k as u32),
        ("stride", r::STRIDE, stride as u32),
        ("pad", r::PAD, pad as u32),
        ("out_pad", r::OUT_PAD, out_pad as u32),
    ]
}

/// Exact byte lengths of a node's sections.
fn expected_section_lens(node: &Node, wide_sums: bool) -> [u64; MAX_SECTIONS] {
    match node.op {
        Op::Conv { spec, .. } => {
            let oc = spec.out_c as u64;
            [
                oc * (spec.k as u64) * (spec.k as u64) * (spec.in_c as u64),
                if wide_sums { 8 * oc } else { 4 * oc },
                4 * oc,
                4 * oc,
            ]
        }
        Op::Eca { k, .. } => [k as u64, ECA_TABLE_BYTES as u64, 0, 0],
        Op::Add | Op::MaxPool { .. } | Op::Upsample { .. } => [0; MAX_SECTIONS],
    }
}

fn section_entry(bytes: &[u8], rec: usize, j: usize) -> (u32, u32) {
    let at = rec + r::SECTIONS + 8 * j;
    (u32_at(bytes, at), u32_at(bytes, at + 4))
}

impl<'a> Model<'a> {
    /// The blob length the header at the start of `bytes` declares (checks magic, version
    /// and that the header is complete), e.g. to cut a blob out of a flash partition.
    pub fn peek_len(bytes: &[u8]) -> Result<usize, BlobError> {
        let have = bytes.len();
        let mut found = [0u8; 8];
        let n = have.min(8);
        found[..n].copy_from_slice(&bytes[..n]);
        if found[..n] != MAGIC[..n] {
            return Err(BlobError::BadMagic { found });
        }
        if have < h::VERSION + 2 {
            return Err(BlobError::Truncated {
                need: HEADER_LEN,
                have,
            });
        }
        let version = u16_at(bytes, h::VERSION);
        if version == 0 || version > FORMAT_VERSION {
            return Err(BlobError::UnsupportedVersion {
                found: version,
                expected: FORMAT_VERSION,
            });
        }
        if have < HEADER_LEN {
            return Err(BlobError::Truncated {
                need: HEADER_LEN,
                have,
            });
        }
        let declared = u32_at(bytes, h::TOTAL_LEN);
        let min = (HEADER_LEN + CRC_LEN) as u64;
        if (declared as u64) < min {
            return Err(BlobError::DeclaredLengthTooSmall { declared, min });
        }
        // usize is at least 32 bits on every target this crate supports.
        Ok(declared as usize)
    }

    /// Parses and fully validates a blob, without copying it. This includes the bounds on the
    /// work of one frame ([module docs](super#work-per-frame)): a header asking for an input
    /// over [`MAX_INPUT_SIDE`] or a graph over [`MAX_FRAME_MACS`] is refused.
    pub fn from_bytes(bytes: &'a [u8]) -> Result<Model<'a>, BlobError> {
        // Framing: magic, version, length, CRC.
        let total = Self::peek_len(bytes)?;
        let version = u16_at(bytes, h::VERSION);
        let have = bytes.len();
        if have < total {
            return Err(BlobError::Truncated { need: total, have });
        }
        if have > total {
            return Err(BlobError::TrailingBytes {
                declared: total,
                have,
            });
        }
        let end = total - CRC_LEN;
        let stored = u32_at(bytes, end);
        let computed = crc32(&bytes[..end]);
        if stored != computed {
            return Err(BlobError::CrcMismatch { stored, computed });
        }

        // Header contents.
        if bytes[h::RESERVED0] != 0 {
            return Err(BlobError::ReservedNonZero {
                offset: h::RESERVED0,
            });
        }
        if u16_at(bytes, h::RESERVED1) != 0 {
            return Err(BlobError::ReservedNonZero {
                offset: h::RESERVED1,
            });
        }
        let code = bytes[h::ARCH];
        let arch = Arch::from_code(code).ok_or(BlobError::UnknownArch { code })?;
        let spec = NetSpec::new(
            arch,
            u16_at(bytes, h::IN_CHANNELS) as usize,
            u16_at(bytes, h::CHANNELS) as usize,
            u16_at(bytes, h::HEIGHT) as usize,
            u16_at(bytes, h::WIDTH) as usize,
        );
        // The work of one frame (module docs, "Work per frame"): the side before the graph is
        // built (a side over 4096 would otherwise be a `SpecError` that names Graph's limit,
        // not the blob's), the MACs once it is.
        if spec.height > MAX_INPUT_SIDE || spec.width > MAX_INPUT_SIDE {
            return Err(BlobError::InputTooLarge {
                height: spec.height,
                width: spec.width,
                max: MAX_INPUT_SIDE,
            });
        }
        let graph = Graph::new(spec)?;
        let macs = graph.macs();
        if macs > MAX_FRAME_MACS {
            return Err(BlobError::TooManyMacs {
                macs,
                max: MAX_FRAME_MACS,
            });
        }
        let n = u16_at(bytes, h::NODE_COUNT) as usize;
        if n != graph.len() {
            return Err(BlobError::NodeCount {
                found: n,
                expected: graph.len(),
            });
        }

        // Fixed layout: tables and metadata must fit before the trailer.
        let meta_off = metadata_offset(n);
        let meta_len = u32_at(bytes, h::METADATA_LEN);
        let min = meta_off as u64 + meta_len as u64 + CRC_LEN as u64;
        if (total as u64) < min {
            return Err(BlobError::DeclaredLengthTooSmall {
                declared: total as u32,
                min,
            });
        }
        let meta_len = meta_len as usize; // fits: <= total
        let quant_end = HEADER_LEN + TENSOR_QUANT_LEN * (n + 1);
        let layer_off = layer_table_offset(n);
        let meta_end = meta_off + meta_len;
        let data_start = align16(meta_end);
        for (lo, hi) in [(quant_end, layer_off), (meta_end, data_start.min(end))] {
            if let Some(p) = bytes[lo..hi].iter().position(|&b| b != 0) {
                return Err(BlobError::ReservedNonZero { offset: lo + p });
            }
        }
        let metadata = core::str::from_utf8(&bytes[meta_off..meta_end]).map_err(|e| {
            BlobError::MetadataNotUtf8 {
                valid_up_to: e.valid_up_to(),
            }
        })?;

        // Tensor quantization and (version 3) precision.
        for t in 0..graph.tensor_count() {
            let q = read_quant(bytes, t);
            if !scale_is_valid(q.scale) {
                return Err(BlobError::BadScale {
                    tensor: t,
                    scale: q.scale,
                });
            }
            let off = HEADER_LEN + TENSOR_QUANT_LEN * t;
            let precision = if version >= 3 {
                let code = bytes[off + 6];
                if bytes[off + 7] != 0 {
                    return Err(BlobError::ReservedNonZero { offset: off + 7 });
                }
                Precision::from_code(code).ok_or(BlobError::BadPrecision { tensor: t, code })?
            } else {
                Precision::Int8
            };
            if !precision.zero_point_is_valid(q.zero_point) {
                return Err(BlobError::BadZeroPoint {
                    tensor: t,
                    found: q.zero_point,
                });
            }
        }
        // The precision rule that holds whatever the records say: the four heads share one
        // precision (the decoder reads them alike).
        let heads = graph.outputs();
        let head0 = read_precision(bytes, heads[0]);
        for &t in &heads[1..] {
            if read_precision(bytes, t) != head0 {
                return Err(BlobError::PrecisionMismatch {
                    tensor: t,
                    found: read_precision(bytes, t),
                    expected: head0,
                });
            }
        }

        // Layer records.
        for (i, node) in graph.nodes().iter().enumerate() {
            let rec = layer_off + RECORD_LEN * i;
            validate_record(
                bytes, &graph, i, node, rec, data_start, end, layer_off, version,
            )?;
        }

        // Every record's kernel parameters, through the kernels' own validation.
        let model = Model {
            bytes,
            graph,
            metadata,
        };
        validate_params(&model)?;
        Ok(model)
    }

    /// The graph the blob describes.
    pub const fn graph(&self) -> &Graph {
        &self.graph
    }
    /// The spec from the header.
    pub const fn spec(&self) -> NetSpec {
        self.graph.spec()
    }
    /// The whole blob.
    pub const fn bytes(&self) -> &'a [u8] {
        self.bytes
    }
    /// The free-form metadata string (may be empty).
    pub const fn metadata(&self) -> &'a str {
        self.metadata
    }
    /// The format version of the blob (1 to [`FORMAT_VERSION`]).
    pub fn format_version(&self) -> u16 {
        u16_at(self.bytes, h::VERSION)
    }
    /// Whether convolution node `i` computes TFLite's 16x8 sums (an int64 bias, the 64-bit
    /// requantization: [`conv_sums_wide`](super::conv_sums_wide) of its tensors' precisions).
    pub fn conv_sums_wide(&self, i: usize) -> bool {
        self.graph.nodes().get(i).is_some_and(|node| {
            matches!(node.op, Op::Conv { .. })
                && super::conv_sums_wide(
                    self.format_version(),
                    self.precision(node.inputs[0]),
                    self.precision(i + 1),
                )
        })
    }
    /// Quantization of tensor `t` (`None` past the last tensor).
    pub fn tensor_quant(&self, t: TensorId) -> Option<TensorQuant> {
        (t < self.graph.tensor_count()).then(|| read_quant(self.bytes, t))
    }
    /// Precision of tensor `t` (int8 past the last tensor, and in every blob before format
    /// version 3).
    pub fn precision(&self, t: TensorId) -> Precision {
        if t < self.graph.tensor_count() {
            read_precision(self.bytes, t)
        } else {
            Precision::Int8
        }
    }
    /// Per tensor: int16 (what [`crate::plan::plan_mixed`] sizes the arena from).
    pub fn wide_tensors(&self) -> [bool; crate::graph::MAX_TENSORS] {
        let mut w = [false; crate::graph::MAX_TENSORS];
        for (t, v) in w.iter_mut().enumerate().take(self.graph.tensor_count()) {
            *v = self.precision(t) == Precision::Int16;
        }
        w
    }
    /// The int16 tensors as a mask (bit `t`: tensor `t`), what
    /// [`crate::stream::stream_plan_mixed`] sizes a streamed plan from.
    pub fn wide_mask(&self) -> u64 {
        (0..self.graph.tensor_count().min(64))
            .filter(|&t| self.precision(t) == Precision::Int16)
            .fold(0, |m, t| m | (1u64 << t))
    }
    /// True when every tensor is int8 (every blob before format version 3).
    pub fn is_int8(&self) -> bool {
        (0..self.graph.tensor_count()).all(|t| self.precision(t) == Precision::Int8)
    }
    /// True when node `i` reads or writes an int16 tensor (it runs on the int16 kernels,
    /// [`crate::kernels::wide`]).
    pub fn node_is_wide(&self, i: usize) -> bool {
        let Some(node) = self.graph.nodes().get(i) else {
            return false;
        };
        node.inputs()
            .iter()
            .chain(core::iter::once(&(i + 1)))
            .any(|&t| self.precision(t) == Precision::Int16)
    }
    /// The record of node `i` (`None` past the last node).
    pub fn layer(&self, i: usize) -> Option<LayerView<'a>> {
        let node = self.graph.nodes().get(i)?;
        let rec = layer_table_offset(self.graph.len()) + RECORD_LEN * i;
        let b = self.bytes;
        let op = LayerOp::of(&node.op);
        let n_scalars = (b.get(rec + r::N_SCALARS).copied().unwrap_or(0) as usize).min(MAX_SCALARS);
        let n_sections = op.section_count();
        let mut scalars = Scalars::default();
        for (j, v) in scalars.vals.iter_mut().enumerate().take(n_scalars) {
            *v = i32_at(b, rec + r::SCALARS + 4 * j);
        }
        scalars.len = n_scalars;
        let mut sections: [&'a [u8]; MAX_SECTIONS] = [&[]; MAX_SECTIONS];
        for (j, s) in sections.iter_mut().enumerate().take(n_sections) {
            let (off, len) = section_entry(b, rec, j);
            *s = sub(b, off as usize, len as usize);
        }
        Some(LayerView {
            index: i,
            op,
            node_op: node.op,
            relu: matches!(node.op, Op::Conv { relu: true, .. }),
            // Validated: a known code, allowed for the node (OHWI for every other op).
            layout: WeightLayout::from_code(
                (b[rec + r::FLAGS] & r::LAYOUT_MASK) >> r::LAYOUT_SHIFT,
            )
            .unwrap_or(WeightLayout::Ohwi),
            wide_sums: matches!(node.op, Op::Conv { .. })
                && super::conv_sums_wide(
                    u16_at(b, h::VERSION),
                    self.precision(node.inputs[0]),
                    self.precision(i + 1),
                ),
            scalars,
            sections,
            n_sections,
        })
    }
    /// All records in graph order.
    pub fn layers(&self) -> impl Iterator<Item = LayerView<'a>> + '_ {
        (0..self.graph.len()).filter_map(move |i| self.layer(i))
    }
}

/// Tensor `t`'s entry: an `i32` zero point up to version 2, an `i16` one (and the precision
/// byte after it) from version 3.
fn read_quant(bytes: &[u8], t: usize) -> TensorQuant {
    let off = HEADER_LEN + TENSOR_QUANT_LEN * t;
    let zero_point = if u16_at(bytes, h::VERSION) >= 3 {
        i16::from_le_bytes(rd(bytes, off + 4)) as i32
    } else {
        i32_at(bytes, off + 4)
    };
    TensorQuant {
        scale: f32::from_le_bytes(rd(bytes, off)),
        zero_point,
    }
}

/// Tensor `t`'s precision: int8 up to version 2, the entry's byte 6 from version 3 (an
/// unknown code reads int8; the parser refuses it).
fn read_precision(bytes: &[u8], t: usize) -> Precision {
    if u16_at(bytes, h::VERSION) < 3 {
        return Precision::Int8;
    }
    let off = HEADER_LEN + TENSOR_QUANT_LEN * t + 6;
    bytes
        .get(off)
        .and_then(|&c| Precision::from_code(c))
        .unwrap_or(Precision::Int8)
}

#[allow(clippy::too_many_arguments)]
fn validate_record(
    bytes: &[u8],
    graph: &Graph,
    i: usize,
    node: &Node,
    rec: usize,
    data_start: usize,
    end: usize,
    layer_off: usize,
    version: u16,
) -> Result<(), BlobError> {
    let code = bytes[rec + r::OP];
    let found = LayerOp::from_code(code).ok_or(BlobError::UnknownOp { node: i, code })?;
    let expected = LayerOp::of(&node.op);
    if found != expected {
        return Err(BlobError::OpMismatch {
            node: i,
            found,
            expected,
        });
    }
    let flags = bytes[rec + r::FLAGS];
    // Version 1 has no weight-layout bits: they are reserved there.
    let layout_bits = if version >= 2 { r::LAYOUT_MASK } else { 0 };
    if flags & !(r::FLAG_RELU | r::DILATION_MASK | layout_bits) != 0 {
        return Err(BlobError::ReservedNonZero {
            offset: rec + r::FLAGS,
        });
    }
    let layout_code = (flags & r::LAYOUT_MASK) >> r::LAYOUT_SHIFT;
    let layout_ok = match (WeightLayout::from_code(layout_code), node.op) {
        (Some(l), Op::Conv { spec, .. }) => l.allowed_for(&spec),
        (Some(WeightLayout::Ohwi), _) => true,
        _ => false,
    };
    if !layout_ok {
        return Err(BlobError::BadWeightLayout {
            node: i,
            code: layout_code,
        });
    }
    let relu = matches!(node.op, Op::Conv { relu: true, .. });
    if (flags & r::FLAG_RELU != 0) != relu {
        return Err(BlobError::LayerMismatch {
            node: i,
            field: "relu",
            found: (flags & r::FLAG_RELU) as u32,
            expected: relu as u32,
        });
    }
    let dilation = match node.op {
        Op::Conv { spec, .. } => spec.dilation as u32,
        _ => 1,
    };
    let found_dilation = ((flags & r::DILATION_MASK) >> r::DILATION_SHIFT) as u32 + 1;
    if found_dilation != dilation {
        return Err(BlobError::LayerMismatch {
            node: i,
            field: "dilation",
            found: found_dilation,
            expected: dilation,
        });
    }
    let inputs = node.inputs();
    let in1 = if inputs.len() > 1 {
        inputs[1] as u32
    } else {
        NO_INPUT as u32
    };
    for (field, at, want) in [
        ("input0", r::INPUT0, inputs[0] as u32),
        ("input1", r::INPUT1, in1),
    ] {
        let got = u16_at(bytes, rec + at) as u32;
        if got != want {
            return Err(BlobError::LayerMismatch {
                node: i,
                field,
                found: got,
                expected: want,
            });
        }
    }
    for (field, at, want) in expected_geometry(node) {
        let got = if at == r::IN_C || at == r::OUT_C {
            u16_at(bytes, rec + at) as u32
        } else {
            bytes[rec + at] as u32
        };
        if got != want {
            return Err(BlobError::LayerMismatch {
                node: i,
                field,
                found: got,
                expected: want,
            });
        }
    }

    // Scalars.
    let n_scalars = bytes[rec + r::N_SCALARS] as usize;
    let min = expected.min_scalars();
    if n_scalars < min || n_scalars > MAX_SCALARS {
        return Err(BlobError::ScalarCount {
            node: i,
            found: n_scalars,
            min,
            max: MAX_SCALARS,
        });
    }
    let scalar = |j: usize| i32_at(bytes, rec + r::SCALARS + 4 * j);
    for j in n_scalars..MAX_SCALARS {
        if scalar(j) != 0 {
            return Err(BlobError::ReservedNonZero {
                offset: rec + r::SCALARS + 4 * j,
            });
        }
    }
    // Scalar values: checked with the kernels' validation once every record is known
    // (`validate_params`).

    // Sections.
    let n_sections = bytes[rec + r::N_SECTIONS] as usize;
    if n_sections != expected.section_count() {
        return Err(BlobError::SectionCount {
            node: i,
            found: n_sections,
            expected: expected.section_count(),
        });
    }
    for j in n_sections..MAX_SECTIONS {
        if section_entry(bytes, rec, j) != (0, 0) {
            return Err(BlobError::ReservedNonZero {
                offset: rec + r::SECTIONS + 8 * j,
            });
        }
    }
    let wide_sums = super::conv_sums_wide(
        version,
        read_precision(bytes, inputs[0]),
        read_precision(bytes, i + 1),
    );
    let want_lens = expected_section_lens(node, wide_sums);
    for (j, &want_len) in want_lens.iter().enumerate().take(n_sections) {
        let (off, len) = section_entry(bytes, rec, j);
        if !(off as usize).is_multiple_of(SECTION_ALIGN) {
            return Err(BlobError::SectionMisaligned {
                node: i,
                section: j,
                offset: off,
            });
        }
        if len as u64 != want_len {
            return Err(BlobError::SectionLength {
                node: i,
                section: j,
                found: len,
                expected: want_len,
            });
        }
        if (off as usize) < data_start || off as u64 + len as u64 > end as u64 {
            return Err(BlobError::SectionOutOfBounds {
                node: i,
                section: j,
                offset: off,
                len,
                start: data_start,
                end,
            });
        }
        // Against every earlier section (all already validated to be in bounds).
        let (a0, a1) = (off as u64, off as u64 + len as u64);
        for pi in 0..=i {
            let prec = layer_off + RECORD_LEN * pi;
            let count = if pi == i {
                j
            } else {
                LayerOp::of(&graph.node(pi).op).section_count()
            };
            for pj in 0..count {
                let (po, pl) = section_entry(bytes, prec, pj);
                let (b0, b1) = (po as u64, po as u64 + pl as u64);
                if a0 < b1 && b0 < a1 {
                    return Err(BlobError::SectionOverlap {
                        node: i,
                        section: j,
                        other_node: pi,
                        other_section: pj,
                    });
                }
            }
        }
    }

    // Section contents.
    if let Op::Conv { .. } = node.op {
        let w = sub(
            bytes,
            section_entry(bytes, rec, 0).0 as usize,
            want_lens[0] as usize,
        );
        if let Some(index) = w.iter().position(|&b| b as i8 == -128) {
            return Err(BlobError::BadWeight { node: i, index });
        }
        // Multipliers and shifts: `validate_params`.
    }
    Ok(())
}
