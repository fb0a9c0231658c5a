//! The (transposed) convolution recipe: [`ConvParams`], what a convolution needs besides its
//! buffers, and its checks for a whole tensor or one output row.

use super::error::{check_len, check_rescale, check_zero_point, Buffer, KernelError, RescaleOf};
use super::geometry::{row_span, ConvGeometry};
use super::rows::{check_row_view, Rows};
use super::stage::OutputStage;
use crate::quant::{I32s, Rescale};

/// Everything a (transposed) convolution needs besides its input and output buffers.
#[derive(Clone, Copy, Debug)]
pub struct ConvParams<'a> {
    /// Validated shapes.
    pub geometry: ConvGeometry,
    /// OHWI int8 weights, `out_c * k * k * in_c`.
    pub weights: &'a [i8],
    /// Per output channel int32 bias (scale `input_scale * weight_scale[c]`).
    pub bias: I32s<'a>,
    /// Per output channel Q31 multiplier (`input_scale * weight_scale[c] / output_scale`).
    pub multiplier: I32s<'a>,
    /// Per output channel shift (positive = left).
    pub shift: I32s<'a>,
    /// Input zero point.
    pub input_zero_point: i32,
    /// Output zero point and activation clamp.
    pub output: OutputStage,
}

impl ConvParams<'_> {
    /// The rescale of output channel `c`.
    #[inline(always)]
    pub fn rescale(&self, c: usize) -> Rescale {
        Rescale::new(self.multiplier.get(c), self.shift.get(c))
    }

    /// Checks every parameter and both buffer lengths (what each backend runs first).
    pub fn validate(
        &self,
        transposed: bool,
        input_len: usize,
        output_len: usize,
    ) -> Result<(), KernelError> {
        let g = &self.geometry;
        // Re-derive: the fields are public, so the geometry may have been edited.
        let checked = ConvGeometry::new(g.spec, g.input)?;
        if checked.output != g.output {
            return Err(KernelError::Geometry {
                spec: g.spec,
                input: g.input,
            });
        }
        if g.spec.transposed != transposed {
            return Err(KernelError::Transposed {
                found: g.spec.transposed,
                expected: transposed,
            });
        }
        check_len(Buffer::Input, input_len, g.input_len())?;
        check_len(Buffer::Output, output_len, g.output_len())?;
        check_len(Buffer::Weights, self.weights.len(), g.weight_len())?;
        let oc = g.spec.out_c;
        check_len(Buffer::Bias, self.bias.len(), oc)?;
        check_len(Buffer::Multiplier, self.multiplier.len(), oc)?;
        check_len(Buffer::Shift, self.shift.len(), oc)?;
        check_zero_point(Buffer::Input, self.input_zero_point)?;
        self.output.validate()?;
        for c in 0..oc {
            check_rescale(RescaleOf::Channel(c), self.rescale(c))?;
        }
        Ok(())
    }
}

impl ConvParams<'_> {
    /// Checks every parameter for computing output row `oy` (`row_len` values) from the input
    /// rows in `input`: what [`Backend::conv_row`](super::Backend::conv_row) runs first. The view must hold whole input
    /// rows and at least as many rows as one output row reads (or the whole input).
    pub fn validate_row(
        &self,
        input: &Rows<'_>,
        oy: usize,
        row_len: usize,
    ) -> Result<(), KernelError> {
        let g = &self.geometry;
        self.validate(g.spec.transposed, g.input_len(), g.output_len())?;
        check_row_view(input, oy, row_len, g.input, g.output, row_span(g.spec))
    }
}
