//! The (transposed) convolution recipe: [`ConvParams`], what a convolution needs besides its
//! buffers, and its checks for a whole tensor or one output row.

use super::error::{check_len, check_rescale, check_zero_point, Buffer, KernelError, RescaleOf};
use super::geometry::{row_span, ConvGeometry};
use super::rows::{check_row_view, Rows};
use super::stage::OutputStage;
use crate::quant::{I32s, Rescale};

/// How a convolution's int8 weights are ordered (the blob's per-layer layout tag, format
/// version 2; see [`crate::blob`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum WeightLayout {
    /// OHWI, `[out_c][ky][kx][in_c]`: what every backend reads (every version-1 blob).
    #[default]
    Ohwi,
    /// `[out_c][kx][ky][in_c]`, column-major taps: the order of the Cortex-M55 Helium kernels'
    /// strips, where an output pixel is one dot product over `k * k * in_c` contiguous values.
    /// Only an undilated convolution, or a stride-1 transposed one (as the convolution with
    /// flipped taps it equals, [`WeightLayout::index`]), may have it. Read by
    /// [`Reference`](super::Reference) and by the Helium route; the other board
    /// configurations refuse it at prepare time ([`KernelError::WeightLayout`]), and the
    /// host's [`Optimized`](super::Optimized) computes such a layer with the reference rows.
    Columns,
}

impl WeightLayout {
    /// The layout's code in a layer record (flags bits 1..=2).
    pub const fn code(self) -> u8 {
        match self {
            WeightLayout::Ohwi => 0,
            WeightLayout::Columns => 1,
        }
    }

    /// The layout of record code `code`, if there is one.
    pub const fn from_code(code: u8) -> Option<Self> {
        match code {
            0 => Some(WeightLayout::Ohwi),
            1 => Some(WeightLayout::Columns),
            _ => None,
        }
    }

    /// Its name (`ohwi`, `columns`).
    pub const fn name(self) -> &'static str {
        match self {
            WeightLayout::Ohwi => "ohwi",
            WeightLayout::Columns => "columns",
        }
    }

    /// Index of weight `(o, ky, kx, i)` (output channel, kernel row, kernel column, input
    /// channel) of convolution `spec` in this layout. Columns of a stride-1 transposed
    /// convolution are those of the convolution it equals (the taps flipped:
    /// `[out_c][k-1-kx][k-1-ky][in_c]`), so that a pixel's strip is read in input order.
    #[inline(always)]
    pub const fn index(
        self,
        spec: &crate::graph::ConvSpec,
        o: usize,
        ky: usize,
        kx: usize,
        i: usize,
    ) -> usize {
        let (k, ic) = (spec.k, spec.in_c);
        match self {
            WeightLayout::Ohwi => ((o * k + ky) * k + kx) * ic + i,
            WeightLayout::Columns if spec.transposed => {
                ((o * k + (k - 1 - kx)) * k + (k - 1 - ky)) * ic + i
            }
            WeightLayout::Columns => ((o * k + kx) * k + ky) * ic + i,
        }
    }

    /// Whether convolution `spec` may store its weights in this layout: columns for an
    /// undilated convolution, or a stride-1 transposed one (a convolution with flipped taps).
    pub const fn allowed_for(self, spec: &crate::graph::ConvSpec) -> bool {
        match self {
            WeightLayout::Ohwi => true,
            WeightLayout::Columns => {
                spec.dilation == 1 && (!spec.transposed || (spec.stride == 1 && spec.out_pad == 0))
            }
        }
    }
}

impl core::fmt::Display for WeightLayout {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// Everything a (transposed) convolution needs besides its input and output buffers.
#[derive(Clone, Copy, Debug)]
pub struct ConvParams<'a> {
    /// Validated shapes.
    pub geometry: ConvGeometry,
    /// int8 weights, `out_c * k * k * in_c`, ordered as `layout` says.
    pub weights: &'a [i8],
    /// The order of `weights`.
    pub layout: WeightLayout,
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
        if !self.layout.allowed_for(&g.spec) {
            return Err(KernelError::WeightLayout {
                layout: self.layout,
                backend: "any",
            });
        }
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
    /// The host's rows (`std`): per-thread int16 buffers, AVX2 where the CPU has it; whole
    /// tensors with rows in parallel.
    HostRows,
    /// AVX-512 VNNI (x86_64 with `std`, detected at prepare time): whole tensors padded once
    /// with rows in parallel, a streamed row on a padded window of the rows it reads.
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
///
/// With `std` a host backend may also hold the layer's weights packed for its kernel
/// ([`ConvKernel::packed_bytes`] says how much), so that no call or row packs them again;
/// the kernel is then `Clone` (the packed weights shared) but not `Copy`.
#[derive(Clone, Debug)]
#[cfg_attr(not(feature = "std"), derive(Copy))]
pub struct ConvKernel<'a> {
    params: ConvParams<'a>,
    route: Route,
    /// Which backend configuration chose `route` (a backend given another's kernel chooses
    /// again).
    chosen_by: &'static str,
    /// The weights packed at prepare time by the host backend that chose `route`.
    #[cfg(feature = "std")]
    host: Option<std::sync::Arc<super::optimized::HostPack>>,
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
            #[cfg(feature = "std")]
            host: None,
        }
    }

    /// `self` with the weights `pack` packed for its route (host backends, at prepare time).
    #[cfg(feature = "std")]
    pub(crate) fn with_host_pack(mut self, pack: super::optimized::HostPack) -> Self {
        self.host = Some(std::sync::Arc::new(pack));
        self
    }

    /// The weights packed when the layer was prepared, if backend `name` packed them (a
    /// kernel another backend prepared carries none for it).
    #[cfg(feature = "std")]
    pub(crate) fn host_pack(&self, name: &str) -> Option<&super::optimized::HostPack> {
        if self.chosen_by == name {
            self.host.as_deref()
        } else {
            None
        }
    }

    /// Bytes of the weights packed for the host backend that prepared it (0: none).
    #[cfg(feature = "std")]
    pub fn packed_bytes(&self) -> usize {
        self.host
            .as_deref()
            .map_or(0, super::optimized::HostPack::bytes)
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
