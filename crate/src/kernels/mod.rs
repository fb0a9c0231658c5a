//! Int8 kernels: convolution, transposed convolution, addition and ECA, each in a
//! [`reference`](mod@reference) backend (scalar, written straight from the definition) and an
//! [`optimized`] backend with bit-identical outputs, both behind the [`Backend`] trait.
//!
//! # Data
//!
//! * Activations: int8, NHWC with batch 1, so element `(y, x, ch)` of an `h x w x c` tensor
//!   is at `(y * w + x) * c + ch`; asymmetric per tensor (`real = scale * (q - zero_point)`).
//! * Conv2d and ConvTranspose2d weights: int8 OHWI `[out_c][ky][kx][in_c]`, symmetric per
//!   output channel. Transposed weights use the same layout (the quantizer transposes
//!   PyTorch's `[in][out][k][k]`), and `(ky, kx)` keeps PyTorch's meaning:
//!   `out[iy * s - p + ky][ix * s - p + kx] += in[iy][ix] * w[ky][kx]`.
//! * Per output channel: bias `i32`, Q31 multiplier `i32` and shift `i32` ([`Rescale`]),
//!   read zero-copy from the blob through [`I32s`].
//! * Requantization is data, not code: every kernel ends in the one [`OutputStage`]
//!   (`clamp(zero_point + multiply_by_quantized_multiplier(acc, m, shift), min, max)`), so the
//!   reference and every optimized kernel share a single definition of rounding. A fused ReLU
//!   is just `min = max(zero_point, -128)` ([`OutputStage::relu`]).
//!
//! # Why channels last
//!
//! In HWC order the `in_c` values of one pixel are contiguous, and so are the `kx * in_c`
//! values of one kernel row (weights OHWI: `[ky][kx][in_c]` contiguous per output channel). The
//! innermost loop of every convolution is therefore a dot product of two contiguous int8 runs.
//! On Cortex-M4/M7 that is what the DSP extension wants: two int8 pairs are sign-extended into
//! packed int16 halves and multiplied-accumulated two at a time with `SMLAD` over adjacent input
//! channels, which is why CMSIS-NN chose NHWC/OHWI for `arm_convolve_s8`. On x86 the portable
//! kernels widen the same contiguous runs to int16 and LLVM's vectorizer turns the plain
//! widening dot-product loop into `pmaddwd`; the AVX-512 VNNI kernel
//! ([`optimized`], x86_64 with `std`) instead feeds groups of four bytes straight to
//! `vpdpbusd` (unsigned input bytes, offset by 128, times signed weights). In CHW order the
//! reduction axis would be strided by `h * w` and none of these would apply.
//!
//! # Memory
//!
//! No kernel needs arena scratch ([`scratch_bytes`] is 0 for every node) and none needs an
//! int32 buffer the size of its output (TFLite Micro's transposed convolution does: 6.4 MB for
//! conv6 at C = 32). The optimized convolutions keep their accumulators in registers and widen
//! what they read into int16 tiles: with `std`, one output row's worth per worker thread on the
//! heap (a few hundred KiB at most); without `std`, stack tiles of
//! [`optimized::TILE_CAPACITY`] + [`optimized::WEIGHT_CAPACITY`] int16 values (28 KiB), falling
//! back to buffer-free int8 loops for layers whose weight block does not fit. The addition uses
//! two 256-entry int32 tables (2 KiB of stack), ECA its channel means (2 bytes per channel, at
//! most [`ECA_MAX_CHANNELS`]) and two 64-entry int32 blocks (2.5 KiB of stack).
//!
//! ```
//! use eca_grasp::graph::{ConvSpec, Shape};
//! use eca_grasp::kernels::{Backend, ConvGeometry, ConvParams, Optimized, OutputStage, Reference};
//! use eca_grasp::quant::{i32_le_bytes, I32s};
//! let spec = ConvSpec::dense(false, 2, 1, 1, 1, 0, 0);
//! let geometry = ConvGeometry::new(spec, Shape::new(2, 1, 2))?;
//! let (bias, mult, shift) = (i32_le_bytes(&[10]), i32_le_bytes(&[1 << 30]), i32_le_bytes(&[0]));
//! let p = ConvParams {
//!     geometry,
//!     weights: &[1, 2],
//!     bias: I32s::new(&bias)?,
//!     multiplier: I32s::new(&mult)?,
//!     shift: I32s::new(&shift)?,
//!     input_zero_point: 0,
//!     output: OutputStage::none(0),
//! };
//! let mut out = [0i8; 2];
//! Optimized::conv(&p, &[3, 4, -1, 5], &mut out)?;
//! // (10 + 3 + 8) / 2 = 10.5 -> 11, (10 - 1 + 10) / 2 = 9.5 -> 10
//! assert_eq!(out, [11, 10]);
//! let mut reference = [0i8; 2];
//! Reference::conv(&p, &[3, 4, -1, 5], &mut reference)?;
//! assert_eq!(out, reference);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use core::fmt;

use crate::graph::{ConvSpec, Graph, Op, Shape};
pub use crate::quant::I32s;
use crate::quant::{zero_point_is_valid, QuantParams, Rescale, U16s};
pub use resample::{max_pool_in_place, resample_row, Resample, ResampleGeometry};

pub mod optimized;
pub mod reference;
mod resample;
mod rows;

pub use rows::Rows;

pub use optimized::Optimized;
pub use reference::Reference;

/// The backend the runtime uses (chosen at compile time).
pub type Active = Optimized;

/// Which buffer a [`KernelError`] is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum Buffer {
    /// The (first) input activation.
    Input,
    /// The second input of an addition.
    InputB,
    /// The output activation.
    Output,
    /// Convolution or ECA weights.
    Weights,
    /// Per-channel bias.
    Bias,
    /// Per-channel multiplier.
    Multiplier,
    /// Per-channel shift.
    Shift,
    /// ECA gate table.
    Table,
}

impl fmt::Display for Buffer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Buffer::Input => "input",
            Buffer::InputB => "second input",
            Buffer::Output => "output",
            Buffer::Weights => "weights",
            Buffer::Bias => "bias",
            Buffer::Multiplier => "multiplier",
            Buffer::Shift => "shift",
            Buffer::Table => "table",
        })
    }
}

/// Which requantization step a [`KernelError::Shift`] or [`KernelError::Multiplier`] is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum RescaleOf {
    /// Output channel `c` of a (transposed) convolution.
    Channel(usize),
    /// The addition's rescale of its first input ([`AddParams::a`]).
    AddInputA,
    /// The addition's rescale of its second input ([`AddParams::b`]).
    AddInputB,
    /// The addition's output rescale ([`AddParams::rescale`]).
    AddOutput,
    /// ECA's Conv1d-to-table-index rescale ([`EcaScalars::index`]).
    EcaIndex,
    /// ECA's output rescale ([`EcaScalars::output`]).
    EcaOutput,
}

impl fmt::Display for RescaleOf {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RescaleOf::Channel(c) => write!(f, "output channel {c} rescale"),
            RescaleOf::AddInputA => f.write_str("addition's first-input rescale"),
            RescaleOf::AddInputB => f.write_str("addition's second-input rescale"),
            RescaleOf::AddOutput => f.write_str("addition's output rescale"),
            RescaleOf::EcaIndex => f.write_str("ECA table-index rescale"),
            RescaleOf::EcaOutput => f.write_str("ECA output rescale"),
        }
    }
}

/// Why a kernel refused its arguments (nothing was written).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum KernelError {
    /// A buffer has the wrong number of elements.
    Length {
        /// Which buffer.
        buffer: Buffer,
        /// Elements given.
        found: usize,
        /// Elements expected.
        expected: usize,
    },
    /// The input shape does not fit the convolution (channel count, empty output, zero kernel
    /// or stride, or sizes that overflow `usize`).
    Geometry {
        /// The convolution.
        spec: ConvSpec,
        /// The input shape given.
        input: Shape,
    },
    /// The input shape does not fit the max-pooling or upsampling (zero window or factor,
    /// empty output, sizes that overflow `usize`), or the output shape is not the one it
    /// derives.
    ResampleGeometry {
        /// The operation.
        op: Resample,
        /// The input shape given.
        input: Shape,
    },
    /// A plain convolution was given to the transposed kernel or the other way round.
    Transposed {
        /// What the spec says.
        found: bool,
        /// What the kernel computes.
        expected: bool,
    },
    /// A rescale's shift outside [`SHIFT_MIN`](crate::quant::SHIFT_MIN)`..=`[`SHIFT_MAX`](crate::quant::SHIFT_MAX).
    Shift {
        /// Which rescale.
        of: RescaleOf,
        /// The shift.
        found: i32,
    },
    /// A rescale's Q31 multiplier that is neither 0 nor in `[2^30, 2^31)`
    /// ([`MULTIPLIER_MIN`](crate::quant::MULTIPLIER_MIN)).
    Multiplier {
        /// Which rescale.
        of: RescaleOf,
        /// The multiplier.
        found: i32,
    },
    /// A zero point outside `-128..=127`.
    ZeroPoint {
        /// Whose zero point: [`Buffer::Input`], [`Buffer::InputB`] or [`Buffer::Output`].
        of: Buffer,
        /// The zero point.
        found: i32,
    },
    /// An activation clamp that is not a sub-range of `-128..=127`.
    Clamp {
        /// Lower bound.
        min: i32,
        /// Upper bound.
        max: i32,
    },
    /// The addition's input left shift is outside `0..=20`.
    LeftShift {
        /// The shift.
        found: i32,
    },
    /// More channels than the kernel's stack buffers hold.
    TooManyChannels {
        /// Channels given.
        found: usize,
        /// Most supported.
        max: usize,
    },
    /// More pixels than int32 channel sums can hold.
    TooManyPixels {
        /// Pixels given.
        found: usize,
        /// Most supported.
        max: usize,
    },
    /// ECA's Conv1d kernel must have odd length in `1..=`[`ECA_MAX_K`].
    EcaKernel {
        /// Length given.
        found: usize,
    },
    /// An output row past the tensor's last.
    Row {
        /// Row asked for.
        row: usize,
        /// Rows the output has.
        rows: usize,
    },
    /// A ring of input rows holds fewer rows than one output row reads.
    RingTooShort {
        /// Rows the ring holds.
        slots: usize,
        /// Rows one output row reads.
        need: usize,
    },
}

impl fmt::Display for KernelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            KernelError::Length {
                buffer,
                found,
                expected,
            } => write!(f, "{buffer} has {found} elements, expected {expected}"),
            KernelError::Geometry { spec, input } => write!(
                f,
                "input {input} does not fit a {}convolution {} -> {} k{} s{} p{} op{} d{}",
                if spec.transposed { "transposed " } else { "" },
                spec.in_c,
                spec.out_c,
                spec.k,
                spec.stride,
                spec.pad,
                spec.out_pad,
                spec.dilation
            ),
            KernelError::ResampleGeometry { op, input } => {
                write!(f, "input {input} does not fit a {op}")
            }
            KernelError::Transposed { found, expected } => write!(
                f,
                "spec says transposed = {found}, kernel computes transposed = {expected}"
            ),
            KernelError::Shift { of, found } => write!(
                f,
                "shift {found} of the {of} is outside {}..={}",
                crate::quant::SHIFT_MIN,
                crate::quant::SHIFT_MAX
            ),
            KernelError::Multiplier { of, found } => write!(
                f,
                "multiplier {found} of the {of} is neither 0 nor in [2^30, 2^31)"
            ),
            KernelError::ZeroPoint { of, found } => {
                write!(f, "{of} zero point {found} is outside -128..=127")
            }
            KernelError::Clamp { min, max } => {
                write!(f, "clamp {min}..={max} is not a sub-range of -128..=127")
            }
            KernelError::LeftShift { found } => {
                write!(f, "addition left shift {found} is outside 0..=20")
            }
            KernelError::TooManyChannels { found, max } => {
                write!(f, "{found} channels, at most {max} supported")
            }
            KernelError::TooManyPixels { found, max } => {
                write!(f, "{found} pixels, at most {max} supported")
            }
            KernelError::EcaKernel { found } => {
                write!(f, "ECA kernel length {found} is not odd in 1..={ECA_MAX_K}")
            }
            KernelError::Row { row, rows } => {
                write!(f, "output row {row} of a tensor of {rows} rows")
            }
            KernelError::RingTooShort { slots, need } => write!(
                f,
                "a ring of {slots} input rows, one output row reads {need}"
            ),
        }
    }
}

impl core::error::Error for KernelError {}

/// The output stage shared by every kernel: add the output zero point to the rescaled
/// accumulator and clamp (the fused activation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct OutputStage {
    /// Output zero point.
    pub zero_point: i32,
    /// Lower clamp (`-128`, or the zero point for a fused ReLU).
    pub min: i32,
    /// Upper clamp (`127`).
    pub max: i32,
}

impl OutputStage {
    /// No activation: clamp to the int8 range.
    pub const fn none(zero_point: i32) -> Self {
        OutputStage {
            zero_point,
            min: -128,
            max: 127,
        }
    }

    /// Fused ReLU: clamp below at the zero point (`max(zero_point, -128)`).
    pub const fn relu(zero_point: i32) -> Self {
        OutputStage {
            zero_point,
            min: if zero_point > -128 { zero_point } else { -128 },
            max: 127,
        }
    }

    /// [`OutputStage::relu`] when `relu`, else [`OutputStage::none`].
    pub const fn with_relu(zero_point: i32, relu: bool) -> Self {
        if relu {
            Self::relu(zero_point)
        } else {
            Self::none(zero_point)
        }
    }

    /// Checks the zero point and the clamp range.
    pub const fn validate(&self) -> Result<(), KernelError> {
        if let Err(e) = check_zero_point(Buffer::Output, self.zero_point) {
            return Err(e);
        }
        if self.min < -128 || self.max > 127 || self.min > self.max {
            return Err(KernelError::Clamp {
                min: self.min,
                max: self.max,
            });
        }
        Ok(())
    }

    /// `clamp(zero_point + r(acc), min, max)`: the one requantization every kernel ends in.
    #[inline(always)]
    pub const fn requantize(&self, acc: i32, r: Rescale) -> i8 {
        let v = self.zero_point.saturating_add(r.apply(acc));
        let v = if v < self.min {
            self.min
        } else if v > self.max {
            self.max
        } else {
            v
        };
        v as i8
    }
}

/// The zero-point rule ([`zero_point_is_valid`]) as a kernel error about buffer `of`.
const fn check_zero_point(of: Buffer, zp: i32) -> Result<(), KernelError> {
    if zero_point_is_valid(zp) {
        Ok(())
    } else {
        Err(KernelError::ZeroPoint { of, found: zp })
    }
}

/// The rescale rule ([`Rescale::is_valid`]) as a kernel error about rescale `of`.
const fn check_rescale(of: RescaleOf, r: Rescale) -> Result<(), KernelError> {
    if !r.shift_is_valid() {
        Err(KernelError::Shift { of, found: r.shift })
    } else if !r.multiplier_is_valid() {
        Err(KernelError::Multiplier {
            of,
            found: r.multiplier,
        })
    } else {
        Ok(())
    }
}

const fn check_len(buffer: Buffer, found: usize, expected: usize) -> Result<(), KernelError> {
    if found == expected {
        Ok(())
    } else {
        Err(KernelError::Length {
            buffer,
            found,
            expected,
        })
    }
}

const fn shape_len(s: Shape) -> Option<usize> {
    match s.c.checked_mul(s.h) {
        Some(ch) => ch.checked_mul(s.w),
        None => None,
    }
}

/// A convolution's spec with its validated input and output shapes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ConvGeometry {
    /// Kernel size, stride, padding, channels, transposed or not.
    pub spec: ConvSpec,
    /// Input shape (`c == spec.in_c`).
    pub input: Shape,
    /// Output shape (`c == spec.out_c`).
    pub output: Shape,
}

impl ConvGeometry {
    /// Validates `spec` against `input` and derives the output shape.
    pub const fn new(spec: ConvSpec, input: Shape) -> Result<Self, KernelError> {
        let bad = Err(KernelError::Geometry { spec, input });
        if spec.k == 0 || spec.stride == 0 || spec.in_c == 0 || spec.out_c == 0 {
            return bad;
        }
        // Dilation: at least 1; transposed convolutions are dense.
        if spec.dilation == 0 || (spec.transposed && spec.dilation != 1) {
            return bad;
        }
        if input.c != spec.in_c || input.h == 0 || input.w == 0 {
            return bad;
        }
        // out_hw computes (n - 1) * s + k + out_pad and n + 2p unchecked: bound the inputs so
        // that cannot overflow.
        const LIMIT: usize = 1 << 24;
        if input.h > LIMIT
            || input.w > LIMIT
            || spec.k > LIMIT
            || spec.stride > LIMIT
            || spec.pad > LIMIT
            || spec.out_pad > LIMIT
            || spec.dilation > LIMIT / spec.k
        {
            return bad;
        }
        let (h, w) = match spec.out_hw(input.h, input.w) {
            Some(hw) => hw,
            None => return bad,
        };
        let output = Shape::new(spec.out_c, h, w);
        // Every length the kernels index with must fit in usize.
        let weights = match spec.out_c.checked_mul(spec.k) {
            Some(a) => match a.checked_mul(spec.k) {
                Some(b) => b.checked_mul(spec.in_c),
                None => None,
            },
            None => None,
        };
        if shape_len(input).is_none() || shape_len(output).is_none() || weights.is_none() {
            return bad;
        }
        Ok(ConvGeometry {
            spec,
            input,
            output,
        })
    }

    /// The geometry of node `node` of `graph` (which must be a convolution).
    pub const fn for_node(graph: &Graph, node: usize) -> Option<Result<Self, KernelError>> {
        if node >= graph.len() {
            return None;
        }
        let n = graph.node(node);
        match n.op {
            Op::Conv { spec, .. } => Some(Self::new(spec, graph.shape(n.inputs[0]))),
            _ => None,
        }
    }

    /// Elements of the input.
    pub const fn input_len(&self) -> usize {
        self.input.c * self.input.h * self.input.w
    }

    /// Elements of the output.
    pub const fn output_len(&self) -> usize {
        self.output.c * self.output.h * self.output.w
    }

    /// Number of weights (`out_c * k * k * in_c`).
    pub const fn weight_len(&self) -> usize {
        self.spec.out_c * self.spec.k * self.spec.k * self.spec.in_c
    }
}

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
    /// rows in `input`: what [`Backend::conv_row`] runs first. The view must hold whole input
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

/// What every row kernel checks of its view and output row (after its own parameters): whole
/// input rows of `input` shape, an output row of `output` shape, `oy` inside the output, and
/// a view of at least `span` rows (or the whole input, if shorter).
fn check_row_view(
    view: &Rows<'_>,
    oy: usize,
    row_len: usize,
    input: Shape,
    output: Shape,
    span: usize,
) -> Result<(), KernelError> {
    check_len(Buffer::Input, view.row_len(), input.w * input.c)?;
    check_len(Buffer::Output, row_len, output.w * output.c)?;
    if oy >= output.h {
        return Err(KernelError::Row {
            row: oy,
            rows: output.h,
        });
    }
    let need = span.min(input.h);
    if view.slots() < need {
        return Err(KernelError::RingTooShort {
            slots: view.slots(),
            need,
        });
    }
    Ok(())
}

/// Most input rows one output row of a (transposed) convolution reads: `(k - 1) d + 1` for a
/// convolution of dilation `d`, `ceil(k / s)` for a transposed one (the taps of its largest
/// stride phase).
pub const fn row_span(spec: ConvSpec) -> usize {
    if spec.transposed {
        spec.k.div_ceil(spec.stride)
    } else {
        spec.span()
    }
}

/// Left shift applied to both addition inputs before rescaling (TFLite's ADD uses 20).
pub const ADD_LEFT_SHIFT: i32 = 20;

/// Element-wise addition (TFLite ADD recipe): with `ls = left_shift`,
/// `out = stage(rescale_out(rescale_a((a - a_zp) << ls) + rescale_b((b - b_zp) << ls)))`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct AddParams {
    /// Zero point of `a`.
    pub a_zero_point: i32,
    /// `a_scale / (2 * max(a_scale, b_scale))`.
    pub a: Rescale,
    /// Zero point of `b`.
    pub b_zero_point: i32,
    /// `b_scale / (2 * max(a_scale, b_scale))`.
    pub b: Rescale,
    /// Input left shift ([`ADD_LEFT_SHIFT`]).
    pub left_shift: i32,
    /// `2 * max(a_scale, b_scale) / (2^left_shift * out_scale)`.
    pub rescale: Rescale,
    /// Output zero point and clamp.
    pub output: OutputStage,
}

impl AddParams {
    /// TFLite's `PrepareGeneralSubOp`/`PrepareAdd` parameters for `a + b` quantized as `out`
    /// (no activation).
    pub fn from_quant(a: QuantParams, b: QuantParams, out: QuantParams) -> Self {
        let twice_max = 2.0 * f64::from(if a.scale > b.scale { a.scale } else { b.scale });
        AddParams {
            a_zero_point: a.zero_point,
            a: Rescale::from_real(f64::from(a.scale) / twice_max),
            b_zero_point: b.zero_point,
            b: Rescale::from_real(f64::from(b.scale) / twice_max),
            left_shift: ADD_LEFT_SHIFT,
            rescale: Rescale::from_real(
                twice_max / (f64::from(1u32 << ADD_LEFT_SHIFT) * f64::from(out.scale)),
            ),
            output: OutputStage::none(out.zero_point),
        }
    }

    /// The same addition with the roles of `a` and `b` exchanged (the recipe computes both
    /// terms alike, so `b + a` gives the same bytes): for writing in place over `b`.
    pub const fn swapped(&self) -> Self {
        AddParams {
            a_zero_point: self.b_zero_point,
            a: self.b,
            b_zero_point: self.a_zero_point,
            b: self.a,
            ..*self
        }
    }

    /// Checks the parameters: the zero points are int8, `left_shift` is in
    /// `0..=`[`ADD_LEFT_SHIFT`] (so `(q - zp) << left_shift` fits an int32) and every rescale
    /// is valid ([`Rescale::is_valid`]). The blob reader runs this same check on every Add
    /// record, and every backend before computing.
    pub const fn validate(&self) -> Result<(), KernelError> {
        if let Err(e) = check_zero_point(Buffer::Input, self.a_zero_point) {
            return Err(e);
        }
        if let Err(e) = check_zero_point(Buffer::InputB, self.b_zero_point) {
            return Err(e);
        }
        if self.left_shift < 0 || self.left_shift > ADD_LEFT_SHIFT {
            return Err(KernelError::LeftShift {
                found: self.left_shift,
            });
        }
        if let Err(e) = check_rescale(RescaleOf::AddInputA, self.a) {
            return Err(e);
        }
        if let Err(e) = check_rescale(RescaleOf::AddInputB, self.b) {
            return Err(e);
        }
        if let Err(e) = check_rescale(RescaleOf::AddOutput, self.rescale) {
            return Err(e);
        }
        self.output.validate()
    }

    /// Number of int32 words in [`AddParams::to_words`] (the scalars of a blob's Add record).
    pub const WORDS: usize = 7;

    /// `[left_shift, a.multiplier, a.shift, b.multiplier, b.shift, rescale.multiplier,
    /// rescale.shift]`: the scalars an Add record stores (its zero points are the tensors').
    pub const fn to_words(&self) -> [i32; Self::WORDS] {
        [
            self.left_shift,
            self.a.multiplier,
            self.a.shift,
            self.b.multiplier,
            self.b.shift,
            self.rescale.multiplier,
            self.rescale.shift,
        ]
    }

    /// Inverse of [`AddParams::to_words`], with the zero points of `a`, `b` and the output
    /// (no activation).
    pub const fn from_words(w: [i32; Self::WORDS], zero_points: [i32; 3]) -> Self {
        AddParams {
            a_zero_point: zero_points[0],
            a: Rescale::new(w[1], w[2]),
            b_zero_point: zero_points[1],
            b: Rescale::new(w[3], w[4]),
            left_shift: w[0],
            rescale: Rescale::new(w[5], w[6]),
            output: OutputStage::none(zero_points[2]),
        }
    }

    /// `a` input term: `rescale_a((q - a_zp) << left_shift)`.
    #[inline(always)]
    pub const fn term_a(&self, q: i8) -> i32 {
        self.a
            .apply((q as i32 - self.a_zero_point).wrapping_shl(self.left_shift as u32))
    }

    /// `b` input term: `rescale_b((q - b_zp) << left_shift)`.
    #[inline(always)]
    pub const fn term_b(&self, q: i8) -> i32 {
        self.b
            .apply((q as i32 - self.b_zero_point).wrapping_shl(self.left_shift as u32))
    }

    /// The output of one element from its two input terms.
    #[inline(always)]
    pub const fn finish(&self, term_a: i32, term_b: i32) -> i8 {
        self.output
            .requantize(term_a.wrapping_add(term_b), self.rescale)
    }
}

/// Fraction bits of ECA's fixed-point channel means.
pub const ECA_MEAN_FRAC_BITS: u32 = 4;
/// Entries of ECA's gate table (indexed by the requantized Conv1d output + 128).
pub const ECA_TABLE_LEN: usize = 256;
/// The gate table is Q16: entry `g` stands for `g / 65536` (sigmoid saturated at 65535).
pub const ECA_GATE_ONE: u32 = 1 << 16;
/// Most channels an ECA node may have (its channel means live on the stack: 2 bytes each).
pub const ECA_MAX_CHANNELS: usize = 1024;
/// Longest ECA Conv1d kernel.
pub const ECA_MAX_K: usize = 63;
/// Most pixels an ECA input may have (so `sum(q)` over a channel fits an `i32`).
pub const ECA_MAX_PIXELS: usize = 1 << 24;

/// The eight-or-fewer int32 scalars of an int8 ECA node (stored in the blob as
/// [`EcaScalars::to_words`]).
///
/// The recipe, for an `h x w x C` input `q` with `N = h * w` and `F` = [`ECA_MEAN_FRAC_BITS`]:
///
/// 1. `S_c = sum_p q[p][c]` (int32), `m_c = round((S_c - N * in_zp) * 2^F / N)` (ties away
///    from zero, computed in int64): the channel mean in units of `in_scale / 2^F`.
/// 2. `a_c = sum_j w[j] * m[c + j - (k - 1) / 2]`, zero outside `0..C` (PyTorch's Conv1d
///    cross-correlation, zero padding, no bias), int8 weights, per-tensor symmetric.
/// 3. `i_c = clamp(128 + index(a_c), 0, 255)`; `g_c = table[i_c]`, a Q16 gate
///    (`table[i] = min(65535, round(65536 * sigmoid((i - 128) * step)))`, see
///    [`eca_sigmoid_table`]).
/// 4. `out = clamp(out_zp + output((q - in_zp) * g_c), -128, 127)`.
///
/// `index` is `in_scale * w_scale / (2^F * step)`, `output` is `in_scale / (out_scale * 2^16)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct EcaScalars {
    /// Input zero point.
    pub input_zero_point: i32,
    /// Output zero point.
    pub output_zero_point: i32,
    /// Conv1d accumulator to table-index offset.
    pub index: Rescale,
    /// `(q - in_zp) * gate` to output units.
    pub output: Rescale,
}

impl EcaScalars {
    /// Number of int32 words in [`EcaScalars::to_words`].
    pub const WORDS: usize = 6;

    /// `[in_zp, out_zp, index.multiplier, index.shift, output.multiplier, output.shift]`.
    pub const fn to_words(&self) -> [i32; Self::WORDS] {
        [
            self.input_zero_point,
            self.output_zero_point,
            self.index.multiplier,
            self.index.shift,
            self.output.multiplier,
            self.output.shift,
        ]
    }

    /// Inverse of [`EcaScalars::to_words`].
    pub const fn from_words(w: [i32; Self::WORDS]) -> Self {
        EcaScalars {
            input_zero_point: w[0],
            output_zero_point: w[1],
            index: Rescale::new(w[2], w[3]),
            output: Rescale::new(w[4], w[5]),
        }
    }

    /// Checks the scalars: both zero points int8, both rescales valid
    /// ([`Rescale::is_valid`]). Part of [`EcaParams::validate`] and
    /// [`EcaParams::sums_to_gates`], and so of the blob reader's check of every ECA record.
    pub const fn validate(&self) -> Result<(), KernelError> {
        if let Err(e) = check_zero_point(Buffer::Input, self.input_zero_point) {
            return Err(e);
        }
        if let Err(e) = check_zero_point(Buffer::Output, self.output_zero_point) {
            return Err(e);
        }
        if let Err(e) = check_rescale(RescaleOf::EcaIndex, self.index) {
            return Err(e);
        }
        check_rescale(RescaleOf::EcaOutput, self.output)
    }
}

/// An int8 ECA node: scalars, Conv1d weights and gate table.
#[derive(Clone, Copy, Debug)]
pub struct EcaParams<'a> {
    /// Zero points and the two rescales.
    pub scalars: EcaScalars,
    /// Conv1d weights (odd length `k`).
    pub weights: &'a [i8],
    /// [`ECA_TABLE_LEN`] Q16 gates.
    pub table: U16s<'a>,
}

impl EcaParams<'_> {
    /// Checks the parameters against a `shape` input and both buffer lengths.
    pub fn validate(
        &self,
        shape: Shape,
        input_len: usize,
        output_len: usize,
    ) -> Result<(), KernelError> {
        let k = self.weights.len();
        if k.is_multiple_of(2) || k > ECA_MAX_K {
            return Err(KernelError::EcaKernel { found: k });
        }
        check_len(Buffer::Table, self.table.len(), ECA_TABLE_LEN)?;
        if shape.c > ECA_MAX_CHANNELS {
            return Err(KernelError::TooManyChannels {
                found: shape.c,
                max: ECA_MAX_CHANNELS,
            });
        }
        let pixels = shape.h.saturating_mul(shape.w);
        if pixels > ECA_MAX_PIXELS {
            return Err(KernelError::TooManyPixels {
                found: pixels,
                max: ECA_MAX_PIXELS,
            });
        }
        let len = pixels * shape.c;
        check_len(Buffer::Input, input_len, len)?;
        check_len(Buffer::Output, output_len, len)?;
        self.scalars.validate()
    }

    /// Step 1: the fixed-point mean of a channel from its int32 sum over `pixels` pixels.
    #[inline]
    pub fn channel_mean(&self, sum: i32, pixels: usize) -> i32 {
        let n = pixels as i64;
        if n == 0 {
            return 0;
        }
        let num =
            (i64::from(sum) - n * i64::from(self.scalars.input_zero_point)) << ECA_MEAN_FRAC_BITS;
        // round(num / n), ties away from zero
        let q = (2 * num + if num < 0 { -n } else { n }) / (2 * n);
        q as i32
    }

    /// Step 3: the Q16 gate of a channel from its Conv1d accumulator.
    #[inline]
    pub fn gate(&self, conv: i32) -> i32 {
        let idx = self.scalars.index.apply(conv).saturating_add(128);
        let idx = idx.clamp(0, ECA_TABLE_LEN as i32 - 1) as usize;
        self.table.get(idx) as i32
    }

    /// Step 4: one output element.
    #[inline(always)]
    pub fn scale(&self, q: i8, gate: i32) -> i8 {
        let s = &self.scalars;
        let v = s
            .output_zero_point
            .saturating_add(s.output.apply((q as i32 - s.input_zero_point) * gate));
        v.clamp(-128, 127) as i8
    }
}

impl EcaParams<'_> {
    /// Steps 1 to 3 of the recipe from the channel sums `sums[c] = sum_p q[p][c]` (wrapping
    /// int32) over `pixels` pixels, in place: each sum becomes its channel's Q16 gate (at
    /// most [`ECA_MAX_CHANNELS`] channels). The streamed schedule accumulates the sums row by
    /// row; the gates equal the whole-tensor kernels'.
    pub fn sums_to_gates(&self, buf: &mut [i32], pixels: usize) -> Result<(), KernelError> {
        let c = buf.len();
        if c > ECA_MAX_CHANNELS {
            return Err(KernelError::TooManyChannels {
                found: c,
                max: ECA_MAX_CHANNELS,
            });
        }
        let k = self.weights.len();
        if k.is_multiple_of(2) || k > ECA_MAX_K {
            return Err(KernelError::EcaKernel { found: k });
        }
        if pixels > ECA_MAX_PIXELS {
            return Err(KernelError::TooManyPixels {
                found: pixels,
                max: ECA_MAX_PIXELS,
            });
        }
        check_len(Buffer::Table, self.table.len(), ECA_TABLE_LEN)?;
        self.scalars.validate()?;
        // |mean| <= 255 * 2^ECA_MEAN_FRAC_BITS fits an i16.
        let mut means = [0i16; ECA_MAX_CHANNELS];
        for (m, &s) in means.iter_mut().zip(buf.iter()) {
            *m = self.channel_mean(s, pixels) as i16;
        }
        let r = (k - 1) / 2;
        for (ch, g) in buf.iter_mut().enumerate() {
            let mut acc = 0i32;
            for (j, &w) in self.weights.iter().enumerate() {
                let src = ch as isize + j as isize - r as isize;
                if src >= 0 && (src as usize) < c {
                    acc += w as i32 * means[src as usize] as i32;
                }
            }
            *g = self.gate(acc);
        }
        Ok(())
    }

    /// Step 4 over whole pixels: `out[px][c] = scale(input[px][c], gates[c])` for an HWC run
    /// of pixels with `gates.len()` channels (`input` and `out` of equal length).
    pub fn scale_pixels(&self, gates: &[i32], input: &[i8], out: &mut [i8]) {
        let c = gates.len().max(1);
        for (src, dst) in input.chunks_exact(c).zip(out.chunks_exact_mut(c)) {
            for ((o, &q), &g) in dst.iter_mut().zip(src).zip(gates) {
                *o = self.scale(q, g);
            }
        }
    }

    /// [`EcaParams::scale_pixels`] in place.
    pub fn scale_pixels_in_place(&self, gates: &[i32], data: &mut [i8]) {
        let c = gates.len().max(1);
        for px in data.chunks_exact_mut(c) {
            for (q, &g) in px.iter_mut().zip(gates) {
                *q = self.scale(*q, g);
            }
        }
    }
}

/// The Q16 sigmoid table for an index step of `step` (real Conv1d output per table index):
/// `table[i] = min(65535, round(65536 * sigmoid((i - 128) * step)))`. Host and device read the
/// same bytes from the blob, so nothing here runs on the device.
pub fn eca_sigmoid_table(step: f64) -> [u16; ECA_TABLE_LEN] {
    let mut t = [0u16; ECA_TABLE_LEN];
    for (i, e) in t.iter_mut().enumerate() {
        let x = (i as f64 - 128.0) * step;
        let s = 1.0 / (1.0 + libm::exp(-x));
        *e = libm::round(s * f64::from(ECA_GATE_ONE)).min(65535.0) as u16;
    }
    t
}

/// Largest |Conv1d output| (real units) the gate table resolves; beyond it sigmoid is within
/// 3.4e-4 of 0 or 1 and the index saturates.
pub const ECA_TABLE_RANGE: f64 = 8.0;

/// Host-side quantization of one ECA node.
#[derive(Clone, Debug, PartialEq)]
pub struct EcaQuant {
    /// The scalars to store.
    pub scalars: EcaScalars,
    /// Int8 Conv1d weights.
    pub weights: heapless::Vec<i8, ECA_MAX_K>,
    /// Their (symmetric, per-tensor) scale.
    pub weight_scale: f32,
    /// Real Conv1d output per table index.
    pub step: f64,
    /// The gate table.
    pub table: [u16; ECA_TABLE_LEN],
}

impl EcaQuant {
    /// Quantizes an ECA node with float Conv1d `weights` whose input is quantized as `input`
    /// and output as `output`.
    ///
    /// The weights get a symmetric per-tensor scale `max|w| / 127`. The table covers the Conv1d
    /// outputs the int8 input can produce (`|a| <= 255 * in_scale * sum|w|`), capped at
    /// [`ECA_TABLE_RANGE`], so small layers get a finer gate resolution.
    pub fn new(
        input: QuantParams,
        output: QuantParams,
        weights: &[f32],
    ) -> Result<EcaQuant, KernelError> {
        let k = weights.len();
        if k.is_multiple_of(2) || k > ECA_MAX_K {
            return Err(KernelError::EcaKernel { found: k });
        }
        check_zero_point(Buffer::Input, input.zero_point)?;
        check_zero_point(Buffer::Output, output.zero_point)?;
        let max_abs = weights.iter().fold(0f32, |m, w| m.max(w.abs()));
        let weight_scale = if max_abs > 0.0 { max_abs / 127.0 } else { 1.0 };
        let mut wq = heapless::Vec::new();
        let mut sum_abs = 0f64;
        for w in weights {
            let q = libm::roundf(w / weight_scale).clamp(-127.0, 127.0) as i8;
            sum_abs += f64::from(q).abs();
            // cannot fail: k <= ECA_MAX_K
            let _ = wq.push(q);
        }
        let in_scale = f64::from(input.scale);
        let wscale = f64::from(weight_scale);
        let reach = 255.0 * in_scale * wscale * sum_abs;
        let range = reach.clamp(1.0 / 16.0, ECA_TABLE_RANGE);
        let step = range / 128.0;
        let frac = f64::from(1u32 << ECA_MEAN_FRAC_BITS);
        let scalars = EcaScalars {
            input_zero_point: input.zero_point,
            output_zero_point: output.zero_point,
            index: clamp_rescale(Rescale::from_real(in_scale * wscale / (frac * step))),
            output: clamp_rescale(Rescale::from_real(
                in_scale / (f64::from(output.scale) * f64::from(ECA_GATE_ONE)),
            )),
        };
        Ok(EcaQuant {
            scalars,
            weights: wq,
            weight_scale,
            step,
            table: eca_sigmoid_table(step),
        })
    }

    /// The kernel parameters, borrowing `table_bytes` (the table as little-endian bytes, as
    /// stored in a blob: [`EcaQuant::table_bytes`]).
    pub fn params<'a>(&'a self, table_bytes: &'a [u8; 2 * ECA_TABLE_LEN]) -> EcaParams<'a> {
        EcaParams {
            scalars: self.scalars,
            weights: &self.weights,
            table: U16s::new(table_bytes).unwrap_or_default(),
        }
    }

    /// The table as little-endian bytes.
    pub fn table_bytes(&self) -> [u8; 2 * ECA_TABLE_LEN] {
        let mut b = [0u8; 2 * ECA_TABLE_LEN];
        for (i, v) in self.table.iter().enumerate() {
            b[2 * i..2 * i + 2].copy_from_slice(&v.to_le_bytes());
        }
        b
    }
}

/// A factor too large for the accepted shift range saturates; one too small is zero already.
fn clamp_rescale(r: Rescale) -> Rescale {
    if r.shift > crate::quant::SHIFT_MAX {
        Rescale::new(i32::MAX, crate::quant::SHIFT_MAX)
    } else {
        r
    }
}

/// The int8 operations, implemented by [`Reference`] and [`Optimized`]; every backend passes
/// the same conformance tests (`crate/tests/all/kernels_conformance.rs`).
pub trait Backend {
    /// Name for reports.
    const NAME: &'static str;

    /// Conv2d: `out[oy][ox][o] = stage(bias[o] + sum (in[oy*s-p+ky][ox*s-p+kx][i] - in_zp) *
    /// w[o][ky][kx][i])`, zero padding (padded taps contribute nothing).
    fn conv2d(p: &ConvParams<'_>, input: &[i8], output: &mut [i8]) -> Result<(), KernelError>;

    /// ConvTranspose2d: `out[iy*s-p+ky][ix*s-p+kx][o] += (in[iy][ix][i] - in_zp) *
    /// w[o][ky][kx][i]`, plus bias, then the output stage (output padding only adds bias).
    fn conv_transpose2d(
        p: &ConvParams<'_>,
        input: &[i8],
        output: &mut [i8],
    ) -> Result<(), KernelError>;

    /// [`Backend::conv2d`] or [`Backend::conv_transpose2d`] as the spec says.
    fn conv(p: &ConvParams<'_>, input: &[i8], output: &mut [i8]) -> Result<(), KernelError> {
        if p.geometry.spec.transposed {
            Self::conv_transpose2d(p, input, output)
        } else {
            Self::conv2d(p, input, output)
        }
    }

    /// Output row `oy` of [`Backend::conv`] (`row` holds `out_w * out_c` values), its input
    /// rows read from `input` (a ring or the whole tensor): the same bytes as row `oy` of the
    /// whole-tensor call, provided the rows it reads are in the view (the caller's duty; the
    /// kernel checks the view's row length and that it holds enough rows).
    fn conv_row(
        p: &ConvParams<'_>,
        input: Rows<'_>,
        oy: usize,
        row: &mut [i8],
    ) -> Result<(), KernelError>;

    /// Element-wise `a + b` ([`AddParams`]).
    fn add(p: &AddParams, a: &[i8], b: &[i8], output: &mut [i8]) -> Result<(), KernelError>;

    /// `a = a + b` in place.
    fn add_in_place(p: &AddParams, a: &mut [i8], b: &[i8]) -> Result<(), KernelError>;

    /// ECA of an HWC `shape` tensor ([`EcaScalars`] gives the recipe).
    fn eca(
        p: &EcaParams<'_>,
        shape: Shape,
        input: &[i8],
        output: &mut [i8],
    ) -> Result<(), KernelError>;

    /// ECA in place (output buffer = input buffer).
    fn eca_in_place(p: &EcaParams<'_>, shape: Shape, data: &mut [i8]) -> Result<(), KernelError>;

    /// Output row `oy` of a max-pooling or a bilinear upsampling ([`Resample`]), its input rows
    /// read from `input` (a ring or the whole tensor). Input and output share one
    /// quantization, so the kernel works on the int8 values directly. The default is the
    /// scalar definition ([`resample_row`]); a backend may override it.
    fn resample_row(
        g: &ResampleGeometry,
        input: Rows<'_>,
        oy: usize,
        row: &mut [i8],
    ) -> Result<(), KernelError> {
        g.validate_row(&input, oy, row.len())?;
        resample_row(g, &input, oy, row);
        Ok(())
    }

    /// The whole-tensor [`Backend::resample_row`].
    fn resample(g: &ResampleGeometry, input: &[i8], output: &mut [i8]) -> Result<(), KernelError> {
        g.validate(input.len(), output.len())?;
        let rows = Rows::whole(input, g.input.w * g.input.c, g.input.h)?;
        let row_len = g.output.w * g.output.c;
        if row_len == 0 {
            return Ok(());
        }
        for (oy, row) in output.chunks_mut(row_len).enumerate() {
            resample_row(g, &rows, oy, row);
        }
        Ok(())
    }

    /// Max-pooling in place: `data` holds the input; the output is written over its first
    /// `output.len()` values (safe in raster order: every value is written at or before the
    /// lowest position any later value reads). Only [`Resample::MaxPool`].
    fn max_pool_in_place(g: &ResampleGeometry, data: &mut [i8]) -> Result<(), KernelError> {
        g.validate(data.len(), g.output_len())?;
        max_pool_in_place(g, data)
    }
}

/// Arena scratch bytes node `node` of `graph` needs in the optimized backend (0 for every
/// kernel: see the module docs; out-of-range nodes also give 0).
pub const fn scratch_bytes(graph: &Graph, node: usize) -> usize {
    if node >= graph.len() {
        return 0;
    }
    let n = graph.node(node);
    match n.op {
        Op::Conv { spec, .. } => {
            let input = graph.shape(n.inputs[0]);
            if spec.transposed {
                optimized::conv_transpose2d_scratch_bytes(&spec, input)
            } else {
                optimized::conv2d_scratch_bytes(&spec, input)
            }
        }
        Op::Eca { .. } => optimized::eca_scratch_bytes(n.out_shape),
        Op::Add => optimized::add_scratch_bytes(n.out_shape),
        Op::MaxPool { .. } | Op::Upsample { .. } => 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::{Arch, NetSpec};

    #[test]
    fn every_graph_node_has_geometry_and_no_scratch() {
        for arch in Arch::ALL {
            let size = 12 * arch.default_size().div_ceil(12);
            let g = Graph::new(NetSpec::new(arch, 4, 32, size, size)).unwrap();
            for (i, n) in g.nodes().iter().enumerate() {
                assert_eq!(scratch_bytes(&g, i), 0);
                match n.op {
                    Op::Conv { .. } => {
                        let geom = ConvGeometry::for_node(&g, i).unwrap().unwrap();
                        assert_eq!(geom.output, n.out_shape, "{}", n.label);
                    }
                    Op::Eca { .. } => assert!(n.out_shape.c <= ECA_MAX_CHANNELS),
                    Op::Add => assert!(ConvGeometry::for_node(&g, i).is_none()),
                    Op::MaxPool { .. } | Op::Upsample { .. } => {
                        let r = ResampleGeometry::for_node(&g, i).unwrap().unwrap();
                        assert_eq!(r.output, n.out_shape, "{}", n.label);
                    }
                }
            }
            assert_eq!(scratch_bytes(&g, 1000), 0);
        }
    }

    #[test]
    fn geometry_rejects_bad_shapes() {
        let spec = ConvSpec {
            transposed: false,
            in_c: 3,
            out_c: 2,
            k: 9,
            stride: 1,
            pad: 0,
            out_pad: 0,
            dilation: 1,
        };
        // wrong channel count
        assert!(ConvGeometry::new(spec, Shape::new(2, 10, 10)).is_err());
        // valid conv larger than the input
        assert!(ConvGeometry::new(spec, Shape::new(3, 8, 8)).is_err());
        assert!(ConvGeometry::new(spec, Shape::new(3, 9, 9)).is_ok());
        let zero_k = ConvSpec { k: 0, ..spec };
        assert!(ConvGeometry::new(zero_k, Shape::new(3, 9, 9)).is_err());
        let huge = ConvSpec {
            out_c: usize::MAX / 2,
            ..spec
        };
        assert!(ConvGeometry::new(huge, Shape::new(3, 9, 9)).is_err());
        assert!(ConvGeometry::new(spec, Shape::new(3, usize::MAX, 9)).is_err());
    }

    #[test]
    fn output_stage() {
        let r = Rescale::new(1 << 30, 0); // 0.5
        assert_eq!(OutputStage::none(3).requantize(-20, r), -7);
        assert_eq!(OutputStage::relu(3).requantize(-20, r), 3);
        assert_eq!(OutputStage::relu(-128).min, -128);
        assert_eq!(OutputStage::none(0).requantize(1000, r), 127);
        assert_eq!(OutputStage::none(0).requantize(i32::MIN, r), -128);
        assert_eq!(
            OutputStage::none(100).requantize(1000, Rescale::new(i32::MAX, 10)),
            127
        );
        // the left shift wraps like TFLite's compiled `x * (1 << shift)`; no panic
        assert_eq!(
            OutputStage::none(0).requantize(i32::MAX, Rescale::new(1 << 30, 1)),
            -1
        );
        assert!(OutputStage::none(128).validate().is_err());
        assert!(OutputStage {
            zero_point: 0,
            min: 5,
            max: 4
        }
        .validate()
        .is_err());
    }

    #[test]
    fn add_params_follow_tflite() {
        let a = QuantParams::new(0.02, -3);
        let b = QuantParams::new(0.05, 10);
        let out = QuantParams::new(0.06, 1);
        let p = AddParams::from_quant(a, b, out);
        p.validate().unwrap();
        assert!((p.a.to_real() - 0.2).abs() < 1e-6);
        assert!((p.b.to_real() - 0.5).abs() < 1e-6);
        // every pair within 1 LSB of the real sum
        for qa in i8::MIN..=i8::MAX {
            for qb in (i8::MIN..=i8::MAX).step_by(7) {
                let real = a.dequantize(qa) + b.dequantize(qb);
                let want = (real / out.scale + out.zero_point as f32)
                    .round()
                    .clamp(-128.0, 127.0);
                let got = p.finish(p.term_a(qa), p.term_b(qb));
                assert!(
                    (got as f32 - want).abs() <= 1.0,
                    "{qa} {qb}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn validators_name_the_parameter() {
        let ok = EcaScalars {
            input_zero_point: -3,
            output_zero_point: 4,
            index: Rescale::new(1 << 30, -5),
            output: Rescale::new(i32::MAX, 30),
        };
        assert_eq!(ok.validate(), Ok(()));
        let bad = [
            (
                EcaScalars {
                    input_zero_point: 200,
                    ..ok
                },
                KernelError::ZeroPoint {
                    of: Buffer::Input,
                    found: 200,
                },
            ),
            (
                EcaScalars {
                    output_zero_point: -129,
                    ..ok
                },
                KernelError::ZeroPoint {
                    of: Buffer::Output,
                    found: -129,
                },
            ),
            (
                EcaScalars {
                    index: Rescale::new(1 << 30, 31),
                    ..ok
                },
                KernelError::Shift {
                    of: RescaleOf::EcaIndex,
                    found: 31,
                },
            ),
            (
                EcaScalars {
                    output: Rescale::new(-1_042_808_844, 0),
                    ..ok
                },
                KernelError::Multiplier {
                    of: RescaleOf::EcaOutput,
                    found: -1_042_808_844,
                },
            ),
        ];
        let table = [0u8; 2 * ECA_TABLE_LEN];
        for (scalars, want) in bad {
            assert_eq!(scalars.validate(), Err(want));
            let p = EcaParams {
                scalars,
                weights: &[1, 2, 3],
                table: U16s::new(&table).unwrap(),
            };
            // both the whole-tensor and the streamed entry points refuse it
            assert_eq!(p.validate(Shape::new(2, 1, 1), 2, 2), Err(want));
            assert_eq!(p.sums_to_gates(&mut [0, 0], 1), Err(want));
        }
        let a = AddParams::from_quant(
            QuantParams::new(0.02, -3),
            QuantParams::new(0.05, 10),
            QuantParams::new(0.06, 1),
        );
        assert_eq!(AddParams::from_words(a.to_words(), [-3, 10, 1]), a);
        for (words, want) in [
            (
                [21, 1 << 30, 0, 1 << 30, 0, 1 << 30, 0],
                KernelError::LeftShift { found: 21 },
            ),
            (
                [20, 1 << 30, 31, 1 << 30, 0, 1 << 30, 0],
                KernelError::Shift {
                    of: RescaleOf::AddInputA,
                    found: 31,
                },
            ),
            (
                [20, 1 << 30, 0, 5, 0, 1 << 30, 0],
                KernelError::Multiplier {
                    of: RescaleOf::AddInputB,
                    found: 5,
                },
            ),
            (
                [20, 1 << 30, 0, 1 << 30, 0, 1 << 30, -32],
                KernelError::Shift {
                    of: RescaleOf::AddOutput,
                    found: -32,
                },
            ),
        ] {
            assert_eq!(
                AddParams::from_words(words, [0, 0, 0]).validate(),
                Err(want)
            );
        }
    }

    #[test]
    fn eca_quant_and_table() {
        let t = eca_sigmoid_table(1.0 / 16.0);
        assert_eq!(t[128], 32768);
        assert!(t.windows(2).all(|w| w[0] <= w[1]));
        assert!(t[0] > 0 && t[255] < 65535);
        let q = EcaQuant::new(
            QuantParams::new(0.05, -20),
            QuantParams::new(0.04, -30),
            &[0.3, -0.8, 0.5],
        )
        .unwrap();
        assert_eq!(q.weights.as_slice(), &[48, -127, 79]);
        assert_eq!(EcaScalars::from_words(q.scalars.to_words()), q.scalars);
        assert!(EcaQuant::new(
            QuantParams::new(0.1, 0),
            QuantParams::new(0.1, 0),
            &[1.0, 2.0]
        )
        .is_err());
        // zero weights: every gate is sigmoid(0) = 1/2
        let z = EcaQuant::new(
            QuantParams::new(0.1, 0),
            QuantParams::new(0.1, 0),
            &[0.0; 3],
        )
        .unwrap();
        let bytes = z.table_bytes();
        let p = z.params(&bytes);
        assert_eq!(p.gate(0), 32768);
    }
}
