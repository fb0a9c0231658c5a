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

/// How a backend computes the rows of one convolution: chosen once, when the layer is
/// prepared ([`Backend::prepare_conv`](super::Backend::prepare_conv)), instead of for every
/// row. Only the optimized backends read it; [`Route::Generic`] leaves the choice to the
/// backend at each call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum Route {
    /// No route chosen: the backend decides per call (the reference backend, or a kernel
    /// built without a backend).
    Generic,
    /// The host's rows (`std`): per-thread int16 buffers, AVX2 where the CPU has it, long rows
    /// split across threads; whole tensors with rows in parallel.
    HostRows,
    /// AVX-512 VNNI (x86_64 with `std`, detected at prepare time).
    Vnni,
    /// Helium: int8 strips and `VMLADAVA` (Cortex-M55).
    Helium,
    /// One output channel straight from the int8 rows (`SXTB16` + `SMLAD`: the grasp heads).
    OneChannel,
    /// int16 tiles of this many output pixels on the stack (the `SMLAD` micro-kernel or the
    /// dot-product one).
    Tiles {
        /// Output pixels per tile.
        tile: usize,
    },
    /// Buffer-free int8 rows (a layer whose weight block does not fit the stack tiles).
    Int8,
}

/// A convolution prepared once for one backend: its [`ConvParams`] checked by
/// [`ConvParams::validate`] for its own geometry, and the [`Route`] its rows take. The
/// fields are private, so a `ConvKernel` always holds checked parameters: what is left to
/// check per call is the buffers' lengths (whole tensors) or the row view (rows).
#[derive(Clone, Copy, Debug)]
pub struct ConvKernel<'a> {
    params: ConvParams<'a>,
    route: Route,
    /// Which backend configuration chose `route` (a backend given another's kernel chooses
    /// again).
    chosen_by: &'static str,
}

impl<'a> ConvKernel<'a> {
    /// Checks `params` ([`ConvParams::validate`] with its own geometry's buffer lengths) and
    /// wraps them with no route chosen ([`Route::Generic`]).
    pub fn new(params: ConvParams<'a>) -> Result<Self, KernelError> {
        let g = params.geometry;
        params.validate(g.spec.transposed, g.input_len(), g.output_len())?;
        Ok(Self::checked(params, Route::Generic, ""))
    }

    /// Parameters the caller has just checked with [`ConvParams::validate`] (or
    /// [`ConvParams::validate_row`]), with `route` chosen by backend `chosen_by`.
    pub(crate) const fn checked(
        params: ConvParams<'a>,
        route: Route,
        chosen_by: &'static str,
    ) -> Self {
        ConvKernel {
            params,
            route,
            chosen_by,
        }
    }

    /// The checked parameters.
    pub const fn params(&self) -> &ConvParams<'a> {
        &self.params
    }

    /// The route its rows take.
    pub const fn route(&self) -> Route {
        self.route
    }

    /// The route, if backend `name` chose it (`None`: another backend's kernel, or none).
    pub(crate) fn route_for(&self, name: &str) -> Option<Route> {
        (self.chosen_by == name && self.route != Route::Generic).then_some(self.route)
    }

    /// Checks the buffers of a whole-tensor call: `input_len` and `output_len` values.
    pub fn check_tensor(&self, input_len: usize, output_len: usize) -> Result<(), KernelError> {
        let g = &self.params.geometry;
        check_len(Buffer::Input, input_len, g.input_len())?;
        check_len(Buffer::Output, output_len, g.output_len())
    }

    /// Checks the row view and output row of a row call (what
    /// [`ConvParams::validate_row`] checks after the parameters).
    pub fn check_row(
        &self,
        input: &Rows<'_>,
        oy: usize,
        row_len: usize,
    ) -> Result<(), KernelError> {
        let g = &self.params.geometry;
        check_row_view(input, oy, row_len, g.input, g.output, row_span(g.spec))
    }
}
