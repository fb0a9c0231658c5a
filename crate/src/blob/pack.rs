//! Weights packed offline for the kernel that runs them (`std`): [`pack`] rewrites a blob's
//! convolution weights into a target's layout and records it per layer (flags bits 1..=2,
//! format version 2); [`unpack`] writes every layer back in the portable OHWI layout. Both are
//! byte permutations of the weight sections, so every other byte of the blob, and every
//! value the network computes, stays the same.

use std::vec::Vec;

use super::params::conv_params;
use super::{
    header as h, layer_table_offset, record as r, reseal, BlobError, LayerParams, Model,
    INT8_FORMAT_VERSION, RECORD_LEN,
};
use crate::kernels::optimized::mve;
use crate::kernels::{ConvParams, WeightLayout};

/// The target a blob's weights are packed for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Packing {
    /// Every layer OHWI: the portable blob every backend runs.
    #[default]
    Portable,
    /// The Cortex-M55 Helium kernels: every undilated convolution and stride-1 transposed one
    /// they run (whose strip fits their stack buffer, [`mve::fits`]) as columns,
    /// [`WeightLayout::Columns`]; the other layers (stride-2 transposed, dilated) stay OHWI. Such a blob runs on the M55 build, on the reference kernels and on the
    /// host (which unpacks it, [`unpack`]); the other board builds refuse it when they prepare
    /// it ([`KernelError::WeightLayout`](crate::kernels::KernelError::WeightLayout)).
    M55,
}

impl Packing {
    /// Its name (`portable`, `m55`).
    pub const fn name(self) -> &'static str {
        match self {
            Packing::Portable => "portable",
            Packing::M55 => "m55",
        }
    }

    /// The layout this packing gives convolution `p`.
    pub fn layout_for(self, p: &ConvParams<'_>) -> WeightLayout {
        match self {
            // Whether the Helium rows run it once packed (a stride-1 transposed layer whose
            // row exceeds the strip runs in column strips only as columns).
            Packing::M55
                if WeightLayout::Columns.allowed_for(&p.geometry.spec)
                    && mve::fits(&ConvParams {
                        layout: WeightLayout::Columns,
                        ..*p
                    }) =>
            {
                WeightLayout::Columns
            }
            _ => WeightLayout::Ohwi,
        }
    }
}

/// `blob` (validated first) with every convolution's weights in the layout `packing` gives it,
/// as a format-version-2 blob (resealed). Returns the new blob and how many layers it holds in
/// a layout other than OHWI.
pub fn pack(blob: &[u8], packing: Packing) -> Result<(Vec<u8>, usize), BlobError> {
    let model = Model::from_bytes(blob)?;
    let mut out = blob.to_vec();
    // Layout codes need version 2; a blob of version 3 or 4 (int16 tensors) keeps its version.
    let version =
        u16::from_le_bytes([blob[h::VERSION], blob[h::VERSION + 1]]).max(INT8_FORMAT_VERSION);
    out[h::VERSION..h::VERSION + 2].copy_from_slice(&version.to_le_bytes());
    let table = layer_table_offset(model.graph().len());
    let mut packed = 0;
    for layer in model.layers() {
        let LayerParams::Conv(c) = layer.params() else {
            continue;
        };
        let i = layer.index();
        // Validated at parse time: the parameters of every record build.
        let p =
            conv_params(&model, i, &c).map_err(|error| BlobError::Parameter { node: i, error })?;
        // The int16 kernels read OHWI only.
        let to = if model.node_is_wide(i) {
            WeightLayout::Ohwi
        } else {
            packing.layout_for(&p)
        };
        let rec = table + RECORD_LEN * i;
        let flags = out[rec + r::FLAGS] & !r::LAYOUT_MASK;
        out[rec + r::FLAGS] = flags | (to.code() << r::LAYOUT_SHIFT);
        packed += usize::from(to != WeightLayout::Ohwi);
        if to == c.layout {
            continue;
        }
        let (k, ic) = (c.spec.k, c.spec.in_c);
        let off = c.weights.as_ptr() as usize - blob.as_ptr() as usize;
        let dst = &mut out[off..off + c.weights.len()];
        for o in 0..c.spec.out_c {
            for ky in 0..k {
                for kx in 0..k {
                    let from = c.layout.index(&c.spec, o, ky, kx, 0);
                    let into = to.index(&c.spec, o, ky, kx, 0);
                    for j in 0..ic {
                        dst[into + j] = c.weights[from + j] as u8;
                    }
                }
            }
        }
    }
    reseal(&mut out);
    Ok((out, packed))
}

/// `blob` with every layer's weights OHWI ([`Packing::Portable`]): what the host runs, and
/// what a blob packed for one target becomes before another runs it.
pub fn unpack(blob: &[u8]) -> Result<Vec<u8>, BlobError> {
    pack(blob, Packing::Portable).map(|(b, _)| b)
}

/// How many of `model`'s layers hold weights in a layout other than OHWI.
pub fn packed_layers(model: &Model<'_>) -> usize {
    model
        .layers()
        .filter(|l| l.layout() != WeightLayout::Ohwi)
        .count()
}
