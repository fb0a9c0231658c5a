//! Blob writer (host, feature `std`).

use super::{
    align16, crc32, header as h, layer_table_offset, metadata_offset, record as r, BlobError,
    LayerOp, Model, TensorQuant, CRC_LEN, FORMAT_VERSION, HEADER_LEN, INT8_FORMAT_VERSION, MAGIC,
    MAX_SCALARS, MAX_SECTIONS, NO_INPUT, RECORD_LEN, TENSOR_QUANT_LEN,
};
use crate::graph::{ConvSpec, Graph, NetSpec, Op};
use crate::kernels::Precision;
use std::vec::Vec;

/// What the writer stores for one graph node: the op, scalars and raw section bytes. The
/// geometry, inputs and ReLU flag are taken from the graph.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LayerRecord {
    /// The op (must match the graph node for the result to validate).
    pub op: LayerOp,
    /// Up to [`MAX_SCALARS`] scalars.
    pub scalars: Vec<i32>,
    /// Up to [`MAX_SECTIONS`] sections, raw little-endian bytes.
    pub sections: Vec<Vec<u8>>,
}

fn le_i32s(v: &[i32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

impl LayerRecord {
    /// A `Conv2d` / `ConvTranspose2d` record (op from `spec.transposed`): OHWI weights and
    /// per-output-channel bias, Q31 multiplier and shift, and the output clamp.
    pub fn conv(
        spec: &ConvSpec,
        weights: &[i8],
        bias: &[i32],
        multiplier: &[i32],
        shift: &[i32],
        act_min: i8,
        act_max: i8,
    ) -> Self {
        LayerRecord {
            op: if spec.transposed {
                LayerOp::ConvTranspose2d
            } else {
                LayerOp::Conv2d
            },
            scalars: std::vec![act_min as i32, act_max as i32],
            sections: std::vec![
                bytemuck::cast_slice::<i8, u8>(weights).to_vec(),
                le_i32s(bias),
                le_i32s(multiplier),
                le_i32s(shift),
            ],
        }
    }

    /// A convolution record with TFLite's 16x8 sums (format version 3 on: an int16 input, or
    /// from version 4 an int16 output, [`conv_sums_wide`](super::conv_sums_wide)): int64
    /// bias, and the output clamp in the output's precision (int8 or int16).
    pub fn conv_wide(
        spec: &ConvSpec,
        weights: &[i8],
        bias: &[i64],
        multiplier: &[i32],
        shift: &[i32],
        act_min: i32,
        act_max: i32,
    ) -> Self {
        let mut r = Self::conv(spec, weights, &[], multiplier, shift, 0, 0);
        r.scalars = std::vec![act_min, act_max];
        r.sections[1] = bias.iter().flat_map(|x| x.to_le_bytes()).collect();
        r
    }

    /// An ECA record: Conv1d weights, the 256-entry sigmoid table and kernel-defined scalars.
    pub fn eca(weights: &[i8], table: &[u16], scalars: &[i32]) -> Self {
        LayerRecord {
            op: LayerOp::Eca,
            scalars: scalars.to_vec(),
            sections: std::vec![
                bytemuck::cast_slice::<i8, u8>(weights).to_vec(),
                table.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ],
        }
    }

    /// A max-pooling or upsampling record (no sections, no scalars; the geometry is the
    /// graph's).
    pub fn resample(op: LayerOp) -> Self {
        LayerRecord {
            op,
            scalars: Vec::new(),
            sections: Vec::new(),
        }
    }

    /// An Add record: `[left_shift, in1_mult, in1_shift, in2_mult, in2_shift, out_mult,
    /// out_shift, ...]`.
    pub fn add(scalars: &[i32]) -> Self {
        LayerRecord {
            op: LayerOp::Add,
            scalars: scalars.to_vec(),
            sections: Vec::new(),
        }
    }
}

fn put(out: &mut [u8], off: usize, bytes: &[u8]) {
    out[off..off + bytes.len()].copy_from_slice(bytes);
}

fn writer_input(what: &'static str, found: usize, expected: usize) -> BlobError {
    BlobError::WriterInput {
        what,
        found,
        expected,
    }
}

/// Writes a blob for the graph of `spec`: one [`TensorQuant`] per graph tensor, one
/// [`LayerRecord`] per node, and a free-form metadata string. The result is checked with
/// [`Model::from_bytes`] before it is returned, so whatever it returns the reader accepts;
/// invalid parameters give the reader's error.
pub fn write_blob(
    spec: NetSpec,
    tensor_quants: &[TensorQuant],
    records: &[LayerRecord],
    metadata: &str,
) -> Result<Vec<u8>, BlobError> {
    write_blob_mixed(spec, tensor_quants, &[], records, metadata)
}

/// [`write_blob`] with a precision per tensor (`precisions` empty: all int8). A blob with an
/// int16 tensor is written as format version [`FORMAT_VERSION`] (4: its convolutions from
/// int8 to int16 are records of [`LayerRecord::conv_wide`]); an all-int8 one as version 2,
/// byte for byte what [`write_blob`] writes.
pub fn write_blob_mixed(
    spec: NetSpec,
    tensor_quants: &[TensorQuant],
    precisions: &[Precision],
    records: &[LayerRecord],
    metadata: &str,
) -> Result<Vec<u8>, BlobError> {
    let version = if precisions.contains(&Precision::Int16) {
        FORMAT_VERSION
    } else {
        INT8_FORMAT_VERSION
    };
    write_blob_format(version, spec, tensor_quants, precisions, records, metadata)
}

/// [`write_blob_mixed`] in format `version`: [`INT8_FORMAT_VERSION`] (every tensor int8) up
/// to [`FORMAT_VERSION`]; from version 3 the tensor table holds the precisions, and the
/// records must be those of that version (in version 3 a convolution from int8 to int16
/// keeps an int32 bias: [`conv_sums_wide`](super::conv_sums_wide)). The blob is read back
/// with [`Model::from_bytes`] before it is returned.
pub fn write_blob_format(
    version: u16,
    spec: NetSpec,
    tensor_quants: &[TensorQuant],
    precisions: &[Precision],
    records: &[LayerRecord],
    metadata: &str,
) -> Result<Vec<u8>, BlobError> {
    let graph = Graph::new(spec)?;
    if !precisions.is_empty() && precisions.len() != graph.tensor_count() {
        return Err(writer_input(
            "number of tensor precisions",
            precisions.len(),
            graph.tensor_count(),
        ));
    }
    let wide = version >= 3;
    if !(INT8_FORMAT_VERSION..=FORMAT_VERSION).contains(&version)
        || (!wide && precisions.contains(&Precision::Int16))
    {
        return Err(BlobError::UnsupportedVersion {
            found: version,
            expected: FORMAT_VERSION,
        });
    }
    let n = graph.len();
    if records.len() != n {
        return Err(writer_input("number of layer records", records.len(), n));
    }
    if tensor_quants.len() != graph.tensor_count() {
        return Err(writer_input(
            "number of tensor quants",
            tensor_quants.len(),
            graph.tensor_count(),
        ));
    }
    for rec in records {
        if rec.scalars.len() > MAX_SCALARS {
            return Err(writer_input(
                "scalars in a record",
                rec.scalars.len(),
                MAX_SCALARS,
            ));
        }
        if rec.sections.len() > MAX_SECTIONS {
            return Err(writer_input(
                "sections in a record",
                rec.sections.len(),
                MAX_SECTIONS,
            ));
        }
    }

    // Layout.
    let layer_off = layer_table_offset(n);
    let meta_off = metadata_offset(n);
    let mut cursor = align16(meta_off + metadata.len());
    let mut placed: Vec<[(usize, usize); MAX_SECTIONS]> = Vec::with_capacity(n);
    for rec in records {
        let mut p = [(0, 0); MAX_SECTIONS];
        for (slot, s) in p.iter_mut().zip(&rec.sections) {
            cursor = align16(cursor);
            *slot = (cursor, s.len());
            cursor += s.len();
        }
        placed.push(p);
    }
    let total = cursor + CRC_LEN;
    if total > u32::MAX as usize {
        return Err(writer_input("blob bytes", total, u32::MAX as usize));
    }
    let mut out = std::vec![0u8; total];

    // Header.
    put(&mut out, h::MAGIC, &MAGIC);
    put(&mut out, h::VERSION, &version.to_le_bytes());
    out[h::ARCH] = spec.arch.code();
    put(&mut out, h::TOTAL_LEN, &(total as u32).to_le_bytes());
    for (at, v) in [
        (h::IN_CHANNELS, spec.in_channels),
        (h::CHANNELS, spec.channels),
        (h::HEIGHT, spec.height),
        (h::WIDTH, spec.width),
        (h::NODE_COUNT, n),
    ] {
        // Graph::new bounds all of these far below u16::MAX.
        put(&mut out, at, &(v as u16).to_le_bytes());
    }
    put(
        &mut out,
        h::METADATA_LEN,
        &(metadata.len() as u32).to_le_bytes(),
    );

    // Tensor-quant table.
    for (t, q) in tensor_quants.iter().enumerate() {
        let off = HEADER_LEN + TENSOR_QUANT_LEN * t;
        put(&mut out, off, &q.scale.to_le_bytes());
        if wide {
            // Version 3 on: i16 zero point, precision, reserved (an out-of-range zero point is
            // written saturated, and the reader refuses it).
            let zp = q.zero_point.clamp(i16::MIN as i32, i16::MAX as i32) as i16;
            put(&mut out, off + 4, &zp.to_le_bytes());
            out[off + 6] = precisions.get(t).copied().unwrap_or_default().code();
        } else {
            put(&mut out, off + 4, &q.zero_point.to_le_bytes());
        }
    }

    // Layer table and sections.
    for (i, (node, rec)) in graph.nodes().iter().zip(records).enumerate() {
        let at = layer_off + RECORD_LEN * i;
        out[at + r::OP] = rec.op.code();
        let c = node.out_shape.c;
        let dilation = match node.op {
            Op::Conv { spec, .. } => spec.dilation,
            _ => 1,
        };
        let (relu, geom) = match node.op {
            Op::Conv { relu, spec, .. } => (
                relu,
                (
                    spec.in_c,
                    spec.out_c,
                    spec.k,
                    spec.stride,
                    spec.pad,
                    spec.out_pad,
                ),
            ),
            Op::Eca { k, .. } => (false, (c, c, k, 0, 0, 0)),
            Op::Add => (false, (c, c, 0, 0, 0, 0)),
            Op::MaxPool { k } => (false, (c, c, k, k, 0, 0)),
            Op::Upsample { factor } => (false, (c, c, 0, factor, 0, 0)),
        };
        // Dilations of the supported graphs are at most 4 (the field holds up to 16).
        let dilation_bits = ((dilation.clamp(1, 16) - 1) as u8) << r::DILATION_SHIFT;
        out[at + r::FLAGS] = if relu { r::FLAG_RELU } else { 0 } | dilation_bits;
        out[at + r::N_SCALARS] = rec.scalars.len() as u8;
        out[at + r::N_SECTIONS] = rec.sections.len() as u8;
        let inputs = node.inputs();
        let in1 = inputs.get(1).map_or(NO_INPUT, |&t| t as u16);
        put(&mut out, at + r::INPUT0, &(inputs[0] as u16).to_le_bytes());
        put(&mut out, at + r::INPUT1, &in1.to_le_bytes());
        put(&mut out, at + r::IN_C, &(geom.0 as u16).to_le_bytes());
        put(&mut out, at + r::OUT_C, &(geom.1 as u16).to_le_bytes());
        // Kernel sizes, strides and paddings of the supported graphs are single digits.
        out[at + r::K] = geom.2 as u8;
        out[at + r::STRIDE] = geom.3 as u8;
        out[at + r::PAD] = geom.4 as u8;
        out[at + r::OUT_PAD] = geom.5 as u8;
        for (j, v) in rec.scalars.iter().enumerate() {
            put(&mut out, at + r::SCALARS + 4 * j, &v.to_le_bytes());
        }
        for (j, (s, &(off, len))) in rec.sections.iter().zip(&placed[i]).enumerate() {
            put(
                &mut out,
                at + r::SECTIONS + 8 * j,
                &(off as u32).to_le_bytes(),
            );
            put(
                &mut out,
                at + r::SECTIONS + 8 * j + 4,
                &(len as u32).to_le_bytes(),
            );
            put(&mut out, off, s);
        }
    }

    put(&mut out, meta_off, metadata.as_bytes());
    reseal(&mut out);
    Model::from_bytes(&out)?;
    Ok(out)
}

/// Rewrites the CRC trailer (the last 4 bytes of `blob`) to match the bytes before it, e.g.
/// after patching a blob by hand. Slices shorter than the trailer are left alone.
pub fn reseal(blob: &mut [u8]) {
    if let Some(end) = blob.len().checked_sub(CRC_LEN) {
        let crc = crc32(&blob[..end]);
        blob[end..].copy_from_slice(&crc.to_le_bytes());
    }
}
