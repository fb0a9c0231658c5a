//! Kernels on int16 activations: TFLite's 16x8 scheme (int16 activations, symmetric with
//! zero point 0; int8 weights; int64 bias and accumulator; TFLite's 64-bit requantization),
//! and every boundary between an int8 and an int16 tensor.
//!
//! A node runs here ([`WideKernel`]) when one of its tensors is int16; an all-int8 node runs
//! on the int8 kernels as before, so an all-int8 model gives the same bytes as ever.
//!
//! # Arithmetic
//!
//! * **Convolution**, with an int64 bias ([`ConvBias::Int64`], TFLite's 16x8 sums: every
//!   int16 input, and an int8 input with an int16 output from blob format 4): `acc = bias +
//!   sum (x - zp) * w` in int64, then [`multiply_by_quantized_multiplier_64`] (TFLite's
//!   `MultiplyByQuantizedMultiplier` for an int64 accumulator: the multiplier rounded to 16
//!   bits, one rounding shift); an int8 input is then what TFLite's 16x8 `CONV_2D` computes
//!   after a `QUANTIZE` of it to int16 at its own scale (`x - zp`, exact). With an int32 bias
//!   ([`ConvBias::Int32`], an int8 input only: a format-3 blob's convolutions from int8 to
//!   int16): the int8 recipe (int32 accumulator, gemmlowp's [`Rescale::apply`]). Either way
//!   `out = clamp(zero_point + r, min, max)` in the output's precision. For the 16x8 sums the
//!   blob reader proves `|acc| < 2^47` (TFLite's stated bound) from the weights and the bias
//!   of each channel, and a shift of at most 7.
//! * **Addition**: TFLite's ADD recipe, `rescale_out(rescale_a((a - a_zp) << ls) +
//!   rescale_b((b - b_zp) << ls))`, with `ls` at most 15 when an input is int16 (TFLite's
//!   16-bit ADD uses 15, its 8-bit one 20), clamped to the output's precision.
//! * **ECA** (int16 in and out): the int8 recipe ([`EcaScalars`]) with the channel mean in
//!   units of the input scale (no fraction bits: the int16 scale is finer already), int64
//!   channel sums, the table index in 1/256 steps with the gate interpolated between two
//!   entries ([`WIDE_ECA_INDEX_BITS`]), and `q * gate` in int32 (`32768 * 65535 < 2^31`).
//! * **Max-pooling and upsampling** (int16 in and out, one quantization): the int8
//!   definitions on the int16 values.
//!
//! These are plain loops (no `unsafe`, no intrinsics), for every backend and target. A
//! convolution has two forms giving the same bytes, both sums being exact: with `std`
//! ([`WideConv::run`]) it gathers each output pixel's patch once and takes one exact dot
//! product per output channel (int32 blocks added in int64), which LLVM vectorises; without
//! ([`WideConv::run_direct`], no heap) it sums tap by tap. A backend may run its own
//! ([`Backend::wide_conv`](super::Backend::wide_conv)): the Cortex-M's `SMLAD` and Helium
//! kernels (`optimized/wide_dsp.rs`), which the conformance suite checks against
//! `run_direct`.

use super::error::{check_len, check_rescale, Buffer, KernelError, RescaleOf};
use super::{
    ConvGeometry, EcaScalars, Precision, Resample, ResampleGeometry, Rows, WeightLayout,
    ECA_MAX_CHANNELS, ECA_TABLE_LEN,
};
use crate::graph::Shape;
use crate::quant::{I32s, I64s, Rescale, U16s};

/// Bound on a 16x8 accumulator's magnitude: TFLite's 64-bit requantization assumes
/// `|acc| < 2^47`.
pub const WIDE_ACC_LIMIT: i64 = 1 << 47;

/// Largest shift of TFLite's 64-bit requantization (`shift < 8`).
pub const WIDE_SHIFT_MAX: i32 = 7;

/// Fraction bits of an int16 ECA's table index: its gate is interpolated linearly between
/// the two table entries around the index (as TFLite's int16 LOGISTIC interpolates its
/// table), where the int8 recipe takes the nearest entry.
pub const WIDE_ECA_INDEX_BITS: u32 = 8;

/// Largest input left shift of an addition with an int16 input (TFLite's 16-bit ADD).
pub const WIDE_ADD_LEFT_SHIFT: i32 = 15;

/// TFLite's `MultiplyByQuantizedMultiplier(int64_t x, int32_t m, int shift)`: the Q31
/// multiplier rounded to Q15 (`(m + 2^15) >> 16`, or `0x7FFF` from `0x7FFF0000` up), then
/// `(x * m15 + 2^(14 - shift)) >> (15 - shift)`. For `m >= 0`, `shift` in `-31..=7` and
/// `|x| < 2^47` (what the blob reader proves) this is TFLite's value; the result saturates to
/// int32 where TFLite's would not fit.
pub const fn multiply_by_quantized_multiplier_64(x: i64, multiplier: i32, shift: i32) -> i32 {
    Rescale64::new(multiplier, shift).apply(x)
}

/// [`multiply_by_quantized_multiplier_64`] with its multiplier and shift prepared once (the
/// Q15 multiplier and the total shift), as a kernel keeps it for a channel's outputs: the
/// same value for every `x`.
#[derive(Clone, Copy, Debug)]
pub struct Rescale64 {
    reduced: i64,
    total: u32,
}

impl Rescale64 {
    /// The prepared form of `(multiplier, shift)`.
    pub const fn new(multiplier: i32, shift: i32) -> Self {
        let reduced = if multiplier < 0x7FFF_0000 {
            ((multiplier as i64) + (1 << 15)) >> 16
        } else {
            0x7FFF
        };
        let total = 15 - shift;
        let total = if total < 1 {
            1
        } else if total > 62 {
            62
        } else {
            total
        } as u32;
        Rescale64 { reduced, total }
    }

    /// `multiply_by_quantized_multiplier_64(x, multiplier, shift)`.
    #[inline(always)]
    pub const fn apply(self, x: i64) -> i32 {
        let r = self.unsaturated(x);
        if r > i32::MAX as i64 {
            i32::MAX
        } else if r < i32::MIN as i64 {
            i32::MIN
        } else {
            r as i32
        }
    }

    /// The rescaled value before its saturation to int32.
    #[inline(always)]
    const fn unsaturated(self, x: i64) -> i64 {
        x.wrapping_mul(self.reduced)
            .wrapping_add(1i64 << (self.total - 1))
            >> self.total
    }

    /// `stage.finish(self.apply(x))` in one comparison each way: the int32 saturation is
    /// implied by the stage's range, which lies within int32 (`min <= max` or not).
    #[inline(always)]
    pub const fn finish(self, stage: &WideStage, x: i64) -> i32 {
        let v = self.unsaturated(x) + stage.zero_point as i64;
        if v < stage.min as i64 {
            stage.min
        } else if v > stage.max as i64 {
            stage.max
        } else {
            v as i32
        }
    }
}

/// Value `i` of a tensor of precision `p` held in `bytes` (int16 little-endian).
#[inline(always)]
pub fn value(bytes: &[u8], p: Precision, i: usize) -> i32 {
    match p {
        Precision::Int8 => bytes[i] as i8 as i32,
        Precision::Int16 => i16::from_le_bytes([bytes[2 * i], bytes[2 * i + 1]]) as i32,
    }
}

/// The value of `W` bytes (1: int8, 2: int16 little-endian) at the start of `v`.
#[inline(always)]
fn get<const W: usize>(v: &[u8]) -> i32 {
    if W == 1 {
        v[0] as i8 as i32
    } else {
        i16::from_le_bytes([v[0], v[1]]) as i32
    }
}

/// Stores `x` (already in range) as the value of `W` bytes at the start of `v`.
#[inline(always)]
fn put<const W: usize>(v: &mut [u8], x: i32) {
    if W == 1 {
        v[0] = x as i8 as u8;
    } else {
        v[..2].copy_from_slice(&(x as i16).to_le_bytes());
    }
}

/// Stores `v` (already in `p`'s range) as value `i`.
#[inline(always)]
pub(crate) fn store(bytes: &mut [u8], p: Precision, i: usize, v: i32) {
    match p {
        Precision::Int8 => bytes[i] = v as i8 as u8,
        Precision::Int16 => bytes[2 * i..2 * i + 2].copy_from_slice(&(v as i16).to_le_bytes()),
    }
}

/// Checks that `bytes` holds `values` values of precision `p`.
fn check_bytes(
    buffer: Buffer,
    bytes: usize,
    values: usize,
    p: Precision,
) -> Result<(), KernelError> {
    if bytes != values.saturating_mul(p.bytes()) {
        return Err(KernelError::Length {
            buffer,
            found: bytes / p.bytes(),
            expected: values,
        });
    }
    Ok(())
}

/// Checks a zero point against its tensor's precision.
const fn check_zero_point_of(of: Buffer, p: Precision, zp: i32) -> Result<(), KernelError> {
    if p.zero_point_is_valid(zp) {
        Ok(())
    } else {
        Err(KernelError::ZeroPoint { of, found: zp })
    }
}

/// The output stage of a kernel with an int8 or int16 output: `clamp(zero_point + r, min,
/// max)` (the [`OutputStage`](super::OutputStage) of either precision).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct WideStage {
    /// The output's precision.
    pub precision: Precision,
    /// Output zero point (0 for int16).
    pub zero_point: i32,
    /// Lower clamp.
    pub min: i32,
    /// Upper clamp.
    pub max: i32,
}

impl WideStage {
    /// No activation: the precision's whole range.
    pub const fn none(precision: Precision, zero_point: i32) -> Self {
        WideStage {
            precision,
            zero_point,
            min: precision.min(),
            max: precision.max(),
        }
    }

    /// Fused ReLU when `relu`: clamp below at the zero point.
    pub const fn with_relu(precision: Precision, zero_point: i32, relu: bool) -> Self {
        let mut s = Self::none(precision, zero_point);
        if relu && zero_point > s.min {
            s.min = zero_point;
        }
        s
    }

    /// Checks the zero point and that the clamp is a sub-range of the precision's.
    pub const fn validate(&self) -> Result<(), KernelError> {
        if let Err(e) = check_zero_point_of(Buffer::Output, self.precision, self.zero_point) {
            return Err(e);
        }
        if self.min < self.precision.min() || self.max > self.precision.max() || self.min > self.max
        {
            return Err(KernelError::Clamp {
                min: self.min,
                max: self.max,
            });
        }
        Ok(())
    }

    /// `clamp(zero_point + r, min, max)`.
    #[inline(always)]
    pub const fn finish(&self, r: i32) -> i32 {
        let v = self.zero_point.saturating_add(r);
        if v < self.min {
            self.min
        } else if v > self.max {
            self.max
        } else {
            v
        }
    }
}

/// A convolution's per-channel bias, whose width chooses the arithmetic (see the
/// [module docs](self)).
#[derive(Clone, Copy, Debug)]
pub enum ConvBias<'a> {
    /// The int8 recipe (an int8 input only): int32 sums, gemmlowp's rounding.
    Int32(I32s<'a>),
    /// TFLite's 16x8 sums (any input): int64 sums, the 64-bit requantization.
    Int64(I64s<'a>),
}

impl ConvBias<'_> {
    /// Number of channels.
    pub const fn len(&self) -> usize {
        match self {
            ConvBias::Int32(b) => b.len(),
            ConvBias::Int64(b) => b.len(),
        }
    }

    /// True when empty.
    pub const fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Channel `c`'s bias.
    #[inline(always)]
    pub fn get(&self, c: usize) -> i64 {
        match self {
            ConvBias::Int32(b) => b.get(c) as i64,
            ConvBias::Int64(b) => b.get(c),
        }
    }

    /// True for TFLite's 16x8 sums (an int64 bias), false for the int8 recipe.
    pub const fn wide_sums(&self) -> bool {
        matches!(self, ConvBias::Int64(_))
    }
}

/// A (transposed) convolution with an int16 input or output (see the [module docs](self)).
#[derive(Clone, Copy, Debug)]
pub struct WideConv<'a> {
    /// Shapes.
    pub geometry: ConvGeometry,
    /// int8 weights, ordered as `layout` says.
    pub weights: &'a [i8],
    /// The order of `weights`.
    pub layout: WeightLayout,
    /// Per output channel bias; its width chooses the arithmetic ([`ConvBias::wide_sums`]).
    pub bias: ConvBias<'a>,
    /// Per output channel Q31 multiplier.
    pub multiplier: I32s<'a>,
    /// Per output channel shift.
    pub shift: I32s<'a>,
    /// The input's precision.
    pub input: Precision,
    /// The input's zero point (0 for int16).
    pub input_zero_point: i32,
    /// The output stage, in the output's precision.
    pub output: WideStage,
}

impl WideConv<'_> {
    /// The rescale of output channel `c`.
    pub fn rescale(&self, c: usize) -> Rescale {
        Rescale::new(self.multiplier.get(c), self.shift.get(c))
    }

    /// Checks every parameter: geometry, lengths, the bias width against the input (an
    /// int16 input takes TFLite's 16x8 sums only), zero points, clamp, rescales and, for the
    /// 16x8 sums, the shift bound and each channel's accumulator bound (`|bias| + X * sum |w|
    /// < 2^47`, `X` the largest `|x - zp|`: 32768 for an int16 input, 255 for an int8 one).
    pub fn validate(&self) -> Result<(), KernelError> {
        let g = &self.geometry;
        let checked = ConvGeometry::new(g.spec, g.input)?;
        if checked.output != g.output {
            return Err(KernelError::Geometry {
                spec: g.spec,
                input: g.input,
            });
        }
        check_len(Buffer::Weights, self.weights.len(), g.weight_len())?;
        if !self.layout.allowed_for(&g.spec) {
            return Err(KernelError::WeightLayout {
                layout: self.layout,
                backend: "any",
            });
        }
        let oc = g.spec.out_c;
        let wide = self.bias.wide_sums();
        if self.input == Precision::Int16 && !wide {
            return Err(KernelError::BiasWidth {
                input: self.input,
                found: Precision::Int8,
            });
        }
        check_len(Buffer::Bias, self.bias.len(), oc)?;
        check_len(Buffer::Multiplier, self.multiplier.len(), oc)?;
        check_len(Buffer::Shift, self.shift.len(), oc)?;
        check_zero_point_of(Buffer::Input, self.input, self.input_zero_point)?;
        self.output.validate()?;
        let per_channel = g.spec.k * g.spec.k * g.spec.in_c;
        for c in 0..oc {
            let r = self.rescale(c);
            check_rescale(RescaleOf::Channel(c), r)?;
            if wide {
                if r.shift > WIDE_SHIFT_MAX {
                    return Err(KernelError::Shift {
                        of: RescaleOf::Channel(c),
                        found: r.shift,
                    });
                }
                let w = &self.weights[c * per_channel..(c + 1) * per_channel];
                let sum: i64 = w.iter().map(|&v| (v as i64).abs()).sum();
                let reach: u128 = match self.input {
                    Precision::Int8 => 255,
                    Precision::Int16 => 32768,
                };
                let bound = self.bias.get(c).unsigned_abs() as u128 + reach * sum as u128;
                if bound >= WIDE_ACC_LIMIT as u128 {
                    return Err(KernelError::Accumulator { channel: c });
                }
            }
        }
        Ok(())
    }

    /// The whole convolution: `input` holds the input tensor in its precision, `output` the
    /// output's (int16 little-endian). Host (`std`): each output pixel's patch (the input
    /// less its zero point at every tap it reads, as int16) is gathered once, then each
    /// output channel is one dot product of the patch with that channel's int16 weights.
    #[cfg(feature = "std")]
    pub fn run(&self, input: &[u8], output: &mut [u8]) -> Result<(), KernelError> {
        use std::vec::Vec;
        self.validate()?;
        let g = self.geometry;
        check_bytes(Buffer::Input, input.len(), g.input_len(), self.input)?;
        check_bytes(
            Buffer::Output,
            output.len(),
            g.output_len(),
            self.output.precision,
        )?;
        let spec = g.spec;
        let wide = self.bias.wide_sums();
        let (k, s, pad) = (spec.k, spec.stride, spec.pad as isize);
        let (ih, iw, ic) = (g.input.h, g.input.w, g.input.c);
        let (ow, oc) = (g.output.w, g.output.c);
        let source = |o: usize, kk: usize, n: usize| tap_source(&spec, o, kk, n);
        // The taps an output reads on one axis. A transposed convolution's output `o` reads
        // tap `kk` only where `o + pad - kk` is a multiple of the stride, which depends on
        // `o % s` alone (its phase): `taps[o % phases]`. A convolution reads every tap (one
        // phase); `source` still leaves out those outside the image.
        let phases = if spec.transposed { s } else { 1 };
        let taps: Vec<Vec<usize>> = (0..phases)
            .map(|p| {
                (0..k)
                    .filter(|&kk| {
                        !spec.transposed || (p as isize + pad - kk as isize) % s as isize == 0
                    })
                    .collect()
            })
            .collect();
        // The input less its zero point (|x| <= 32768, or 255 for int8), as int16.
        let zp = self.input_zero_point;
        let x: Vec<i16> = (0..g.input_len())
            .map(|i| (value(input, self.input, i) - zp).clamp(-32768, 32767) as i16)
            .collect();
        // The length of a patch of phase `(py, px)`: its taps' values, then zeros up to a
        // multiple of DOT_LANES (they add 0 to the sum) so that `dot16` has no scalar tail.
        let patch_len = |py: usize, px: usize| {
            (taps[py].len() * taps[px].len() * ic).next_multiple_of(DOT_LANES)
        };
        // The weights as int16, for each phase (row phase, column phase) the taps it reads:
        // `[o][ky][kx][i]` over `taps[py] x taps[px]` (then zeros to the patch's length), so
        // that a channel's weights for one output pixel are one contiguous run, in the order
        // of the pixel's patch.
        let weights: Vec<Vec<i16>> = (0..phases * phases)
            .map(|ph| {
                let (py, px) = (ph / phases, ph % phases);
                let n = patch_len(py, px);
                let mut w = Vec::with_capacity(oc * n);
                for o in 0..oc {
                    for &ky in &taps[py] {
                        for &kx in &taps[px] {
                            w.extend((0..ic).map(|i| {
                                i16::from(self.weights[self.layout.index(&spec, o, ky, kx, i)])
                            }));
                        }
                    }
                    w.resize((o + 1) * n, 0);
                }
                w
            })
            .collect();
        // Each output channel's bias and rescale.
        let channels: Vec<(i64, Rescale)> = (0..oc)
            .map(|o| (self.bias.get(o), self.rescale(o)))
            .collect();
        // Output rows in parallel (rayon's pool): each value is the same dot product
        // whichever thread computes it.
        use rayon::prelude::*;
        let row_bytes = ow * oc * self.output.precision.bytes();
        if row_bytes == 0 {
            return Ok(());
        }
        output
            .par_chunks_mut(row_bytes)
            .enumerate()
            .for_each(|(oy, row)| {
                let rows: Vec<Option<usize>> = taps[oy % phases]
                    .iter()
                    .map(|&ky| source(oy, ky, ih))
                    .collect();
                let mut patch: Vec<i16> = Vec::new();
                for ox in 0..ow {
                    let px = ox % phases;
                    // The patch: the input at each tap, 0 where the tap reads no input (which
                    // adds 0 to the sum, as the tap's absence does).
                    patch.clear();
                    for &iy in &rows {
                        for &kx in &taps[px] {
                            match (iy, source(ox, kx, iw)) {
                                (Some(iy), Some(ix)) => {
                                    patch.extend_from_slice(&x[(iy * iw + ix) * ic..][..ic])
                                }
                                _ => patch.resize(patch.len() + ic, 0),
                            }
                        }
                    }
                    let n = patch_len(oy % phases, px);
                    patch.resize(n, 0);
                    let w = &weights[(oy % phases) * phases + px];
                    for (o, &(bias, rescale)) in channels.iter().enumerate() {
                        let a = dot16(&patch, &w[o * n..][..n]) + bias;
                        let r = if wide {
                            multiply_by_quantized_multiplier_64(
                                a,
                                rescale.multiplier,
                                rescale.shift,
                            )
                        } else {
                            // The int8 recipe: wrapping int32, gemmlowp's rounding.
                            rescale.apply(a as i32)
                        };
                        store(
                            row,
                            self.output.precision,
                            ox * oc + o,
                            self.output.finish(r),
                        );
                    }
                }
            });
        Ok(())
    }

    /// Checks that buffers of `input` and `output` bytes hold the input and output tensors in
    /// their precisions.
    pub fn check_buffers(&self, input: usize, output: usize) -> Result<(), KernelError> {
        let g = self.geometry;
        check_bytes(Buffer::Input, input, g.input_len(), self.input)?;
        check_bytes(
            Buffer::Output,
            output,
            g.output_len(),
            self.output.precision,
        )
    }

    /// The whole convolution on a board (no `std`): [`WideConv::run_direct`].
    #[cfg(not(feature = "std"))]
    pub fn run(&self, input: &[u8], output: &mut [u8]) -> Result<(), KernelError> {
        self.run_direct(input, output)
    }

    /// The whole convolution without a heap (what a board runs; the host's gathering
    /// [`WideConv::run`] gives the same bytes, both sums being exact): each output value is
    /// its bias plus, for every tap it reads, the tap's dot product over the input channels,
    /// summed in int32 over at most [`TAP_BLOCK`] channels (`|x * w| <= 2^22`) and added in
    /// int64.
    pub fn run_direct(&self, input: &[u8], output: &mut [u8]) -> Result<(), KernelError> {
        self.validate()?;
        self.check_buffers(input.len(), output.len())?;
        let g = self.geometry;
        let row = g.input.w * g.input.c * self.input.bytes();
        let input_row = |iy: usize| &input[iy * row..][..row];
        for oy in 0..g.output.h {
            self.row_direct(input_row, oy, output, oy * g.output.w * g.output.c);
        }
        Ok(())
    }

    /// Output row `oy` of the convolution into `output` (that row's values in the output's
    /// precision) from the input rows of `rows` (a ring or the whole input, each row
    /// `in_w * in_c` values in the input's precision, as bytes; row `iy` at
    /// [`Rows::row`]`(iy)`): the values [`WideConv::run_direct`] gives that row. What the
    /// streamed schedule runs on a board.
    pub fn run_row_direct(
        &self,
        rows: Rows<'_>,
        oy: usize,
        output: &mut [u8],
    ) -> Result<(), KernelError> {
        self.validate()?;
        self.check_row(&rows, oy, output.len())?;
        let ring = bytemuck::cast_slice::<i8, u8>(rows.data());
        let input_row = |iy: usize| &ring[rows.start(iy)..][..rows.row_len()];
        self.row_direct(input_row, oy, output, 0);
        Ok(())
    }

    /// Checks a row call's view and output bytes: rows of `in_w * in_c` values of the
    /// input's precision, `out_w * out_c` of the output's, `oy` inside the output, and at
    /// least as many rows as one output row reads ([`super::row_span`]).
    pub fn check_row(&self, rows: &Rows<'_>, oy: usize, output: usize) -> Result<(), KernelError> {
        let g = &self.geometry;
        let row_in = g.input.w * g.input.c * self.input.bytes();
        check_len(Buffer::Input, rows.row_len(), row_in)?;
        let row_out = g.output.w * g.output.c * self.output.precision.bytes();
        check_len(Buffer::Output, output, row_out)?;
        if oy >= g.output.h {
            return Err(KernelError::Row {
                row: oy,
                rows: g.output.h,
            });
        }
        let need = super::row_span(g.spec).min(g.input.h);
        if rows.slots() < need {
            return Err(KernelError::RingTooShort {
                slots: rows.slots(),
                need,
            });
        }
        Ok(())
    }

    /// Row `oy` of the output into `output` from value `at` on, input row `iy` read from
    /// `input_row(iy)`.
    #[inline(always)]
    fn row_direct<'x>(
        &self,
        input_row: impl Fn(usize) -> &'x [u8] + Copy,
        oy: usize,
        output: &mut [u8],
        at: usize,
    ) {
        let g = self.geometry;
        for ox in 0..g.output.w {
            let at = at + ox * g.output.c;
            match self.input {
                Precision::Int8 => self.pixel_direct::<1, _>(input_row, oy, ox, output, at),
                Precision::Int16 => self.pixel_direct::<2, _>(input_row, oy, ox, output, at),
            }
        }
    }

    /// Output pixel `(oy, ox)`'s channels into `output` from value `at` on, for an input of
    /// `B` bytes a value (its precision's; the caller matched it).
    #[inline(always)]
    fn pixel_direct<'x, const B: usize, R: Fn(usize) -> &'x [u8]>(
        &self,
        input_row: R,
        oy: usize,
        ox: usize,
        output: &mut [u8],
        at: usize,
    ) {
        let g = &self.geometry;
        let spec = &g.spec;
        let (ih, iw, ic) = (g.input.h, g.input.w, g.input.c);
        let zp = self.input_zero_point;
        for o in 0..g.output.c {
            let mut acc = self.bias.get(o);
            for ky in 0..spec.k {
                let Some(iy) = tap_source(spec, oy, ky, ih) else {
                    continue;
                };
                for kx in 0..spec.k {
                    let Some(ix) = tap_source(spec, ox, kx, iw) else {
                        continue;
                    };
                    let x = &input_row(iy)[ix * ic * B..][..ic * B];
                    let w = &self.weights[self.layout.index(spec, o, ky, kx, 0)..][..ic];
                    for (xb, wb) in x.chunks(TAP_BLOCK * B).zip(w.chunks(TAP_BLOCK)) {
                        let mut s = 0i32;
                        for (xv, &wv) in xb.chunks_exact(B).zip(wb) {
                            let v = if B == 2 {
                                i16::from_le_bytes([xv[0], xv[1]]) as i32
                            } else {
                                xv[0] as i8 as i32
                            };
                            s = s.wrapping_add((v - zp) * wv as i32);
                        }
                        acc += s as i64;
                    }
                }
            }
            let rescale = self.rescale(o);
            let r = if self.bias.wide_sums() {
                multiply_by_quantized_multiplier_64(acc, rescale.multiplier, rescale.shift)
            } else {
                // The int8 recipe: wrapping int32, gemmlowp's rounding.
                rescale.apply(acc as i32)
            };
            store(output, self.output.precision, at + o, self.output.finish(r));
        }
    }
}

/// Most input channels [`WideConv::run_direct`] sums in one int32: `|x - zp| <= 32768` and
/// `|w| <= 128`, so 256 products stay within `2^30`.
pub const TAP_BLOCK: usize = 256;

/// Length of [`dot16`]'s int32 blocks: `|x * w| <= 2^15 * 2^7`, so a block's sum is at most
/// `2^22 * 256 = 2^30` in magnitude.
#[cfg(feature = "std")]
const DOT_BLOCK: usize = 256;

/// [`dot16`] sums each block in `DOT_LANES` int32 lanes (a divisor of [`DOT_BLOCK`]) added
/// up at its end: LLVM keeps the lanes in vector registers and multiplies-adds with
/// full-width `pmaddwd`s on x86 (where a plain loop over a slice gets half-width ones and a
/// scalar tail).
#[cfg(feature = "std")]
const DOT_LANES: usize = 16;

/// The input coordinate output `o` reads through tap `kk` on an axis of `n` inputs of a
/// convolution `spec` (`None`: padding, or for a transposed convolution a tap that lands
/// between inputs).
fn tap_source(spec: &crate::graph::ConvSpec, o: usize, kk: usize, n: usize) -> Option<usize> {
    let (s, pad, d) = (spec.stride, spec.pad as isize, spec.dilation);
    let t = if spec.transposed {
        let t = o as isize + pad - kk as isize;
        if t % s as isize != 0 {
            return None;
        }
        t / s as isize
    } else {
        (o * s + kk * d) as isize - pad
    };
    (t >= 0 && (t as usize) < n).then_some(t as usize)
}

#[cfg(feature = "std")]
/// `sum x[i] * w[i]` exactly for `|x| <= 32768` and `|w| <= 128`: int32 sums over blocks of
/// [`DOT_BLOCK`], added in int64. A block's lanes and their total wrap, so they are the exact
/// sum modulo 2^32, which is the exact sum, since that fits an int32. Fastest for a length
/// that is a multiple of [`DOT_LANES`].
#[inline]
fn dot16(x: &[i16], w: &[i16]) -> i64 {
    let w = &w[..x.len()];
    let mut total = 0i64;
    for (xb, wb) in x.chunks(DOT_BLOCK).zip(w.chunks(DOT_BLOCK)) {
        let ((xc, xr), (wc, wr)) = (xb.as_chunks::<DOT_LANES>(), wb.as_chunks::<DOT_LANES>());
        let mut lanes = [0i32; DOT_LANES];
        for (xa, wa) in xc.iter().zip(wc) {
            for ((l, &a), &b) in lanes.iter_mut().zip(xa).zip(wa) {
                *l = l.wrapping_add(i32::from(a) * i32::from(b));
            }
        }
        // The tail (none when the length is a multiple of DOT_LANES).
        let tail = xr.iter().zip(wr);
        let s = tail.fold(0i32, |s, (&a, &b)| {
            s.wrapping_add(i32::from(a) * i32::from(b))
        });
        total += i64::from(lanes.iter().fold(s, |s, &l| s.wrapping_add(l)));
    }
    total
}

/// An addition with an int16 input or output (see the [module docs](self)).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct WideAdd {
    /// Precision of `a`.
    pub a_precision: Precision,
    /// Zero point of `a`.
    pub a_zero_point: i32,
    /// `a`'s rescale.
    pub a: Rescale,
    /// Precision of `b`.
    pub b_precision: Precision,
    /// Zero point of `b`.
    pub b_zero_point: i32,
    /// `b`'s rescale.
    pub b: Rescale,
    /// Input left shift.
    pub left_shift: i32,
    /// The output rescale.
    pub rescale: Rescale,
    /// Output stage.
    pub output: WideStage,
}

impl WideAdd {
    /// Checks zero points against precisions, the left shift (at most
    /// [`WIDE_ADD_LEFT_SHIFT`] with an int16 input, so `(q - zp) << ls` fits an int32, at
    /// most 20 otherwise), the rescales and the output stage.
    pub const fn validate(&self) -> Result<(), KernelError> {
        if let Err(e) = check_zero_point_of(Buffer::Input, self.a_precision, self.a_zero_point) {
            return Err(e);
        }
        if let Err(e) = check_zero_point_of(Buffer::InputB, self.b_precision, self.b_zero_point) {
            return Err(e);
        }
        let wide_in = matches!(self.a_precision, Precision::Int16)
            || matches!(self.b_precision, Precision::Int16);
        let max = if wide_in {
            WIDE_ADD_LEFT_SHIFT
        } else {
            super::ADD_LEFT_SHIFT
        };
        if self.left_shift < 0 || self.left_shift > max {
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

    /// The scalars an Add record stores, as [`AddParams::to_words`](super::AddParams::to_words)
    /// (the zero points and precisions are the tensors').
    pub const fn to_words(&self) -> [i32; super::AddParams::WORDS] {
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

    /// One output value from its inputs' values.
    #[inline(always)]
    pub const fn element(&self, a: i32, b: i32) -> i32 {
        let ls = self.left_shift as u32;
        let ta = self.a.apply((a - self.a_zero_point).wrapping_shl(ls));
        let tb = self.b.apply((b - self.b_zero_point).wrapping_shl(ls));
        self.output.finish(self.rescale.apply(ta.wrapping_add(tb)))
    }

    /// `out = a + b` over `n` values; `out` may be `None` to write over `a` (in place: same
    /// precision as the output).
    pub fn run(
        &self,
        n: usize,
        a: &mut [u8],
        b: &[u8],
        out: Option<&mut [u8]>,
    ) -> Result<(), KernelError> {
        self.validate()?;
        check_bytes(Buffer::Input, a.len(), n, self.a_precision)?;
        check_bytes(Buffer::InputB, b.len(), n, self.b_precision)?;
        match out {
            Some(out) => {
                check_bytes(Buffer::Output, out.len(), n, self.output.precision)?;
                self.each(n, a, b, Some(out));
            }
            None => {
                if self.a_precision != self.output.precision {
                    return Err(KernelError::Precision {
                        of: Buffer::Output,
                        found: self.output.precision,
                        expected: self.a_precision,
                    });
                }
                self.each(n, a, b, None);
            }
        }
        Ok(())
    }

    /// [`WideAdd::run`]'s loop, checked buffers: one loop per combination of the three
    /// precisions, so that no value's load or store chooses its width.
    fn each(&self, n: usize, a: &mut [u8], b: &[u8], out: Option<&mut [u8]>) {
        use Precision::{Int16 as W, Int8 as N};
        let p = (self.a_precision, self.b_precision, self.output.precision);
        match p {
            (N, N, N) => self.lanes::<1, 1, 1>(n, a, b, out),
            (N, N, W) => self.lanes::<1, 1, 2>(n, a, b, out),
            (N, W, N) => self.lanes::<1, 2, 1>(n, a, b, out),
            (N, W, W) => self.lanes::<1, 2, 2>(n, a, b, out),
            (W, N, N) => self.lanes::<2, 1, 1>(n, a, b, out),
            (W, N, W) => self.lanes::<2, 1, 2>(n, a, b, out),
            (W, W, N) => self.lanes::<2, 2, 1>(n, a, b, out),
            (W, W, W) => self.lanes::<2, 2, 2>(n, a, b, out),
        }
    }

    /// `out[i] = element(a[i], b[i])` (into `a` without `out`), values of `A`, `B` and `O`
    /// bytes.
    #[inline(always)]
    fn lanes<const A: usize, const B: usize, const O: usize>(
        &self,
        n: usize,
        a: &mut [u8],
        b: &[u8],
        out: Option<&mut [u8]>,
    ) {
        let (a, b) = (&mut a[..n * A], &b[..n * B]);
        match out {
            Some(out) => {
                let out = &mut out[..n * O];
                for ((o, x), y) in out
                    .chunks_exact_mut(O)
                    .zip(a.chunks_exact(A))
                    .zip(b.chunks_exact(B))
                {
                    put::<O>(o, self.element(get::<A>(x), get::<B>(y)));
                }
            }
            None => {
                for (x, y) in a.chunks_exact_mut(A).zip(b.chunks_exact(B)) {
                    let v = self.element(get::<A>(x), get::<B>(y));
                    put::<O>(x, v);
                }
            }
        }
    }

    /// The same addition with the roles of `a` and `b` exchanged (`b + a` gives the same
    /// values).
    pub const fn swapped(&self) -> Self {
        WideAdd {
            a_precision: self.b_precision,
            a_zero_point: self.b_zero_point,
            a: self.b,
            b_precision: self.a_precision,
            b_zero_point: self.a_zero_point,
            b: self.a,
            ..*self
        }
    }
}

/// ECA on an int16 tensor, int16 output (see the [module docs](self)).
#[derive(Clone, Copy, Debug)]
pub struct WideEca<'a> {
    /// Zero points (0) and the two rescales.
    pub scalars: EcaScalars,
    /// Conv1d weights (odd length).
    pub weights: &'a [i8],
    /// [`ECA_TABLE_LEN`] Q16 gates.
    pub table: U16s<'a>,
}

impl WideEca<'_> {
    /// Checks the parameters for an input of `shape`.
    pub fn validate(&self, shape: Shape) -> Result<(), KernelError> {
        // The int8 recipe's checks (kernel, table, channel and pixel bounds, rescales), then
        // the int16 zero points.
        let len = shape.len();
        super::EcaParams {
            scalars: self.scalars,
            weights: self.weights,
            table: self.table,
        }
        .validate(shape, len, len)?;
        let s = &self.scalars;
        check_zero_point_of(Buffer::Input, Precision::Int16, s.input_zero_point)?;
        check_zero_point_of(Buffer::Output, Precision::Int16, s.output_zero_point)
    }

    /// The gates of every channel of `data` (`shape`, int16), into `gates[..shape.c]`.
    fn gates(&self, shape: Shape, data: &[u8], gates: &mut [i32]) {
        let mut sums = [0i64; ECA_MAX_CHANNELS];
        wide_channel_sums(&mut sums[..shape.c], data);
        self.gates_of_sums(shape, &sums, gates);
    }

    /// The gates of every channel from the channel sums of the whole input (`shape`; what
    /// [`wide_channel_sums`] adds up over its rows), into `gates[..shape.c]`: the streamed
    /// schedule's row-wise ECA, which sums the rows as they pass, then scales them
    /// ([`WideEca::scale_row`]) with the same gates as [`WideEca::run_in_place`]'s.
    pub fn gates_of_sums(&self, shape: Shape, sums: &[i64], gates: &mut [i32]) {
        let (c_n, pixels) = (shape.c.min(ECA_MAX_CHANNELS), shape.h * shape.w);
        let mut means = [0i32; ECA_MAX_CHANNELS];
        let n = pixels as i64;
        for (m, &sum) in means.iter_mut().zip(sums).take(c_n) {
            // round(sum / n), ties away from zero
            *m = if n == 0 {
                0
            } else {
                ((2 * sum + if sum < 0 { -n } else { n }) / (2 * n)) as i32
            };
        }
        let k = self.weights.len();
        let r = (k - 1) / 2;
        for (c, g) in gates.iter_mut().enumerate().take(c_n) {
            let mut acc = 0i32;
            for j in 0..k {
                let src = c as isize + j as isize - r as isize;
                if src >= 0 && (src as usize) < c_n {
                    acc += self.weights[j] as i32 * means[src as usize];
                }
            }
            // The index in 1/256 steps, the gate interpolated between two table entries.
            let last = (ECA_TABLE_LEN as i32 - 1) << WIDE_ECA_INDEX_BITS;
            let fp = self
                .scalars
                .index
                .apply(acc)
                .saturating_add(128 << WIDE_ECA_INDEX_BITS)
                .clamp(0, last);
            let (i, f) = (
                (fp >> WIDE_ECA_INDEX_BITS) as usize,
                fp & ((1 << WIDE_ECA_INDEX_BITS) - 1),
            );
            let (g0, g1) = (
                self.table.get(i) as i32,
                self.table.get((i + 1).min(ECA_TABLE_LEN - 1)) as i32,
            );
            let one = 1 << WIDE_ECA_INDEX_BITS;
            *g = (g0 * (one - f) + g1 * f + one / 2) >> WIDE_ECA_INDEX_BITS;
        }
    }

    /// ECA in place over `data` (`shape`, int16).
    pub fn run_in_place(&self, shape: Shape, data: &mut [u8]) -> Result<(), KernelError> {
        self.validate(shape)?;
        check_bytes(Buffer::Input, data.len(), shape.len(), Precision::Int16)?;
        let mut gates = [0i32; ECA_MAX_CHANNELS];
        self.gates(shape, data, &mut gates);
        for i in 0..shape.len() {
            let q = value(data, Precision::Int16, i);
            store(
                data,
                Precision::Int16,
                i,
                self.scaled(q, gates[i % shape.c]),
            );
        }
        Ok(())
    }

    /// One output value from its input value `q` and its channel's gate.
    #[inline(always)]
    fn scaled(&self, q: i32, gate: i32) -> i32 {
        let s = &self.scalars;
        s.output_zero_point
            .saturating_add(s.output.apply(q * gate))
            .clamp(i16::MIN as i32, i16::MAX as i32)
    }

    /// Scales `data` (whole pixels of `gates.len()` channels, int16 bytes; one row of the
    /// streamed schedule's) in place by the channels' gates ([`WideEca::gates_of_sums`]):
    /// the values [`WideEca::run_in_place`] gives those pixels.
    pub fn scale_row(&self, gates: &[i32], data: &mut [u8]) -> Result<(), KernelError> {
        let c = gates.len();
        if c == 0 || !data.len().is_multiple_of(2 * c) {
            return Err(KernelError::Length {
                buffer: Buffer::Input,
                found: data.len(),
                expected: data.len().next_multiple_of(2 * c.max(1)),
            });
        }
        for i in 0..data.len() / 2 {
            let q = value(data, Precision::Int16, i);
            store(data, Precision::Int16, i, self.scaled(q, gates[i % c]));
        }
        Ok(())
    }
}

/// Adds the values of `data` (whole pixels of `sums.len()` channels, int16 bytes) to each
/// channel's int64 sum (an ECA's input, row by row in the streamed schedule, whole in the
/// tensor one). A trailing partial pixel is ignored (the callers pass whole rows).
pub fn wide_channel_sums(sums: &mut [i64], data: &[u8]) {
    let c = sums.len();
    if c == 0 {
        return;
    }
    for pixel in data.chunks_exact(2 * c) {
        for (s, v) in sums.iter_mut().zip(pixel.chunks_exact(2)) {
            *s += i64::from(i16::from_le_bytes([v[0], v[1]]));
        }
    }
}

/// Max-pooling or bilinear upsampling of an int16 tensor (`input`, `output`: int16 bytes).
pub fn resample16(
    g: &ResampleGeometry,
    input: &[u8],
    output: &mut [u8],
) -> Result<(), KernelError> {
    g.validate(g.input_len(), g.output_len())?;
    check_bytes(Buffer::Input, input.len(), g.input_len(), Precision::Int16)?;
    check_bytes(
        Buffer::Output,
        output.len(),
        g.output_len(),
        Precision::Int16,
    )?;
    let (c, iw) = (g.input.c, g.input.w);
    for oy in 0..g.output.h {
        for ox in 0..g.output.w {
            for ch in 0..c {
                let at = |y: usize, x: usize| value(input, Precision::Int16, (y * iw + x) * c + ch);
                let v = resampled(g, oy, ox, at);
                store(output, Precision::Int16, (oy * g.output.w + ox) * c + ch, v);
            }
        }
    }
    Ok(())
}

/// Output row `oy` of a max-pooling or bilinear upsampling of an int16 tensor, from the
/// input rows of `rows` (int16 bytes, rows of `in_w * in_c` values; a ring or the whole
/// input) into `output` (one output row): the values [`resample16`] gives that row.
pub fn resample16_row(
    g: &ResampleGeometry,
    rows: Rows<'_>,
    oy: usize,
    output: &mut [u8],
) -> Result<(), KernelError> {
    g.validate(g.input_len(), g.output_len())?;
    let (c, iw, ow) = (g.input.c, g.input.w, g.output.w);
    check_len(Buffer::Input, rows.row_len(), 2 * iw * c)?;
    check_len(Buffer::Output, output.len(), 2 * ow * g.output.c)?;
    if oy >= g.output.h {
        return Err(KernelError::Row {
            row: oy,
            rows: g.output.h,
        });
    }
    let need = g.row_span().min(g.input.h);
    if rows.slots() < need {
        return Err(KernelError::RingTooShort {
            slots: rows.slots(),
            need,
        });
    }
    let ring = bytemuck::cast_slice::<i8, u8>(rows.data());
    for ox in 0..ow {
        for ch in 0..c {
            let at = |y: usize, x: usize| {
                value(
                    &ring[rows.start(y)..][..rows.row_len()],
                    Precision::Int16,
                    x * c + ch,
                )
            };
            let v = resampled(g, oy, ox, at);
            store(output, Precision::Int16, ox * c + ch, v);
        }
    }
    Ok(())
}

/// Max-pooling of an int16 tensor in place: `data` holds the input, and its first
/// `g.output_len()` values become the output. Values are written in order, and output value
/// `v` reads input values at `v` and after only (a pooling window of stride `k` starts at
/// `k` times its output's row and column), none of which an earlier output overwrote.
/// An upsampling, whose output is larger, is [`KernelError::Length`].
pub fn maxpool16_in_place(g: &ResampleGeometry, data: &mut [u8]) -> Result<(), KernelError> {
    g.validate(g.input_len(), g.output_len())?;
    check_bytes(Buffer::Input, data.len(), g.input_len(), Precision::Int16)?;
    if !matches!(g.op, Resample::MaxPool { .. }) || g.output_len() > g.input_len() {
        return Err(KernelError::Length {
            buffer: Buffer::Output,
            found: g.input_len(),
            expected: g.output_len(),
        });
    }
    let (c, iw) = (g.input.c, g.input.w);
    for oy in 0..g.output.h {
        for ox in 0..g.output.w {
            for ch in 0..c {
                let v = {
                    let d = &*data;
                    let at = |y: usize, x: usize| value(d, Precision::Int16, (y * iw + x) * c + ch);
                    resampled(g, oy, ox, at)
                };
                store(data, Precision::Int16, (oy * g.output.w + ox) * c + ch, v);
            }
        }
    }
    Ok(())
}

/// Output value `(oy, ox)` of one channel of a max-pooling or upsampling, `at(y, x)` reading
/// that channel's input.
#[inline(always)]
fn resampled(g: &ResampleGeometry, oy: usize, ox: usize, at: impl Fn(usize, usize) -> i32) -> i32 {
    let (iw, oh, ow) = (g.input.w, g.output.h, g.output.w);
    match g.op {
        Resample::MaxPool { k } => {
            let mut m = i16::MIN as i32;
            for ky in 0..k {
                for kx in 0..k {
                    m = m.max(at(oy * k + ky, ox * k + kx));
                }
            }
            m
        }
        Resample::Upsample { .. } => {
            let (dy, dx) = ((oh - 1).max(1) as i64, (ow - 1).max(1) as i64);
            let (iy, ry) = super::resample::source(oy, g.input.h, oh);
            let (ix, rx) = super::resample::source(ox, iw, ow);
            let iy1 = if iy + 1 < g.input.h { iy + 1 } else { iy };
            let ix1 = if ix + 1 < iw { ix + 1 } else { ix };
            let v = |y, x| at(y, x) as i64 + 32768;
            let (wx0, wx1) = (dx - rx as i64, rx as i64);
            let (wy0, wy1) = (dy - ry as i64, ry as i64);
            let top = wx0 * v(iy, ix) + wx1 * v(iy, ix1);
            let bottom = wx0 * v(iy1, ix) + wx1 * v(iy1, ix1);
            let den = dy * dx;
            ((wy0 * top + wy1 * bottom + den / 2) / den - 32768) as i32
        }
    }
}

/// A [`WideConv`] that [`WideConv::validate`] accepted: what a prepared model holds
/// ([`WideKernel::Conv`]), so that the node executor's calls, a row or a whole tensor, check
/// only their buffers ([`Backend::wide_conv_checked`](super::Backend::wide_conv_checked),
/// [`Backend::wide_conv_row_checked`](super::Backend::wide_conv_row_checked)) and never the
/// parameters again. It reads as the [`WideConv`] it holds.
#[derive(Clone, Copy, Debug)]
pub struct CheckedWideConv<'a>(WideConv<'a>);

impl<'a> CheckedWideConv<'a> {
    /// `p`, once [`WideConv::validate`] accepts it.
    pub fn new(p: WideConv<'a>) -> Result<Self, KernelError> {
        p.validate()?;
        Ok(CheckedWideConv(p))
    }
}

impl<'a> core::ops::Deref for CheckedWideConv<'a> {
    type Target = WideConv<'a>;

    fn deref(&self) -> &WideConv<'a> {
        &self.0
    }
}

/// One node's kernel when one of its tensors is int16.
#[derive(Clone, Copy, Debug)]
pub enum WideKernel<'m> {
    /// A (transposed) convolution, its parameters checked.
    Conv(CheckedWideConv<'m>),
    /// ECA over a tensor of `shape` (in place).
    Eca {
        /// The parameters.
        params: WideEca<'m>,
        /// The input's (and output's) shape.
        shape: Shape,
    },
    /// An addition of `len` values.
    Add {
        /// The parameters.
        params: WideAdd,
        /// Values of each tensor.
        len: usize,
    },
    /// A max-pooling or upsampling of int16 values.
    Resample(ResampleGeometry),
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::ConvSpec;
    use crate::kernels::{Backend, ConvParams, OutputStage, Reference};
    use crate::quant::{i32_le_bytes, i64_le_bytes};
    use crate::rng::Rng;
    use std::vec::Vec;

    /// TFLite's int64 requantization on values worked by hand: `m = 2^30` (0.5) rounds to
    /// `m15 = 2^14`, so `x * 2^14 >> 15` with rounding half up; `0x7FFF0000` and above use
    /// `0x7FFF`; a left shift of 7 is `x * 2^7 * m`.
    #[test]
    fn multiply_by_quantized_multiplier_64_is_tflites() {
        let half = 1 << 30;
        assert_eq!(multiply_by_quantized_multiplier_64(5, half, 0), 3); // 2.5 -> 3
        assert_eq!(multiply_by_quantized_multiplier_64(-5, half, 0), -2); // -2.5 -> -2
        assert_eq!(multiply_by_quantized_multiplier_64(7, half, -1), 2); // 1.75 -> 2
        assert_eq!(multiply_by_quantized_multiplier_64(1 << 40, half, -31), 256);
        assert_eq!(multiply_by_quantized_multiplier_64(3, half, 7), 192);
        // m15 = round(m / 2^16): 0x4000_8000 -> 0x4001 (half up)
        assert_eq!(
            multiply_by_quantized_multiplier_64(1 << 15, 0x4000_8000, 0),
            0x4001
        );
        assert_eq!(
            multiply_by_quantized_multiplier_64(1 << 15, 0x7FFF_0000, 0),
            0x7FFF
        );
        assert_eq!(
            multiply_by_quantized_multiplier_64(1 << 15, i32::MAX, 0),
            0x7FFF
        );
        // Saturates instead of wrapping.
        assert_eq!(
            multiply_by_quantized_multiplier_64((1 << 47) - 1, i32::MAX, 7),
            i32::MAX
        );
    }

    fn spec_of(transposed: bool, k: usize, stride: usize, pad: usize, dilation: usize) -> ConvSpec {
        ConvSpec {
            transposed,
            in_c: 5,
            out_c: 3,
            k,
            stride,
            pad,
            out_pad: usize::from(transposed && stride > 1),
            dilation,
        }
    }

    const SPECS: [(bool, usize, usize, usize, usize); 5] = [
        (false, 3, 1, 1, 1),
        (false, 4, 2, 1, 1),
        (false, 3, 1, 2, 2),
        (true, 4, 2, 1, 1),
        (true, 3, 1, 1, 1),
    ];

    /// With an int8 input and output the int16 kernels compute the int8 recipe: the same
    /// bytes as the reference backend, on every geometry.
    #[test]
    fn int8_through_the_wide_conv_equals_the_reference() {
        let mut rng = Rng::new(0x16_08);
        for (t, k, s, p, d) in SPECS {
            let spec = spec_of(t, k, s, p, d);
            let g = ConvGeometry::new(spec, Shape::new(5, 6, 7)).unwrap();
            let input: Vec<i8> = (0..g.input_len()).map(|_| rng.i8()).collect();
            let weights: Vec<i8> = (0..g.weight_len()).map(|_| rng.i8().max(-127)).collect();
            let bias = i32_le_bytes(&[-300, 17, 4000]);
            let mult = i32_le_bytes(&[1 << 30, 0x5000_0000, 0x7000_0000]);
            let shift = i32_le_bytes(&[-6, -7, -8]);
            let p8 = ConvParams {
                geometry: g,
                weights: &weights,
                layout: WeightLayout::Ohwi,
                bias: I32s::new(&bias).unwrap(),
                multiplier: I32s::new(&mult).unwrap(),
                shift: I32s::new(&shift).unwrap(),
                input_zero_point: -7,
                output: OutputStage::relu(-20),
            };
            let mut want = std::vec![0i8; g.output_len()];
            Reference::conv(&p8, &input, &mut want).unwrap();
            let w = WideConv {
                geometry: g,
                weights: &weights,
                layout: WeightLayout::Ohwi,
                bias: ConvBias::Int32(p8.bias),
                multiplier: p8.multiplier,
                shift: p8.shift,
                input: Precision::Int8,
                input_zero_point: -7,
                output: WideStage::with_relu(Precision::Int8, -20, true),
            };
            let mut got = std::vec![0u8; g.output_len()];
            w.run(bytemuck::cast_slice(&input), &mut got).unwrap();
            assert_eq!(bytemuck::cast_slice::<u8, i8>(&got), &want[..], "{spec:?}");
        }
    }

    /// A 16x8 convolution against the real-valued definition: each output is within one
    /// step of `round(multiplier * 2^shift / 2^31 * acc)` (the Q15 multiplier's rounding
    /// moves it by at most 2^-16 relative), and an int16 -> int8 boundary is too.
    #[test]
    fn int16_conv_follows_the_real_arithmetic() {
        let mut rng = Rng::new(0x1616);
        for (t, k, s, p, d) in SPECS {
            let spec = spec_of(t, k, s, p, d);
            let g = ConvGeometry::new(spec, Shape::new(5, 6, 7)).unwrap();
            let input: Vec<i16> = (0..g.input_len())
                .map(|_| rng.range(-32768, 32767) as i16)
                .collect();
            let weights: Vec<i8> = (0..g.weight_len()).map(|_| rng.i8().max(-127)).collect();
            let bias = [-300_000i64, 17, 4_000_000];
            let mult = [1 << 30, 0x5000_0000, 0x7000_0000];
            let shift = [-12, -13, -14];
            let (bias_b, mult_b, shift_b) = (
                i64_le_bytes(&bias),
                i32_le_bytes(&mult),
                i32_le_bytes(&shift),
            );
            for out in Precision::ALL {
                let w = WideConv {
                    geometry: g,
                    weights: &weights,
                    layout: WeightLayout::Ohwi,
                    bias: ConvBias::Int64(I64s::new(&bias_b).unwrap()),
                    multiplier: I32s::new(&mult_b).unwrap(),
                    shift: I32s::new(&shift_b).unwrap(),
                    input: Precision::Int16,
                    input_zero_point: 0,
                    output: WideStage::none(out, 0),
                };
                let mut got = std::vec![0u8; g.output_len() * out.bytes()];
                let in_bytes: Vec<u8> = input.iter().flat_map(|v| v.to_le_bytes()).collect();
                w.run(&in_bytes, &mut got).unwrap();
                // The definition, gathered as a scatter over the input (transposed) or a
                // gather (plain), in f64.
                let mut acc = std::vec![0f64; g.output_len()];
                let (oh, ow) = (g.output.h, g.output.w);
                for iy in 0..6usize {
                    for ix in 0..7usize {
                        for ky in 0..k {
                            for kx in 0..k {
                                let (oy, ox) = if t {
                                    (
                                        (iy * s + ky) as isize - p as isize,
                                        (ix * s + kx) as isize - p as isize,
                                    )
                                } else {
                                    // out * s + k * d - p = in
                                    let (ny, nx) = (
                                        iy as isize + p as isize - (ky * d) as isize,
                                        ix as isize + p as isize - (kx * d) as isize,
                                    );
                                    if ny % s as isize != 0 || nx % s as isize != 0 {
                                        continue;
                                    }
                                    (ny / s as isize, nx / s as isize)
                                };
                                if oy < 0 || ox < 0 || oy as usize >= oh || ox as usize >= ow {
                                    continue;
                                }
                                for o in 0..3 {
                                    for i in 0..5 {
                                        let x = input[(iy * 7 + ix) * 5 + i] as f64;
                                        let wv = weights[((o * k + ky) * k + kx) * 5 + i] as f64;
                                        acc[(oy as usize * ow + ox as usize) * 3 + o] += x * wv;
                                    }
                                }
                            }
                        }
                    }
                }
                for (j, a) in acc.iter().enumerate() {
                    let o = j % 3;
                    let real =
                        (a + bias[o] as f64) * mult[o] as f64 / 2f64.powi(31) * 2f64.powi(shift[o]);
                    let want = real.round().clamp(out.min() as f64, out.max() as f64);
                    let v = value(&got, out, j) as f64;
                    assert!(
                        (v - want).abs() <= 1.0 + real.abs() / 32768.0,
                        "{spec:?} {out} [{j}]: {v} vs {want} ({real})"
                    );
                }
            }
        }
    }

    /// The 16x8 parameter bounds: a shift above 7, an accumulator that can reach 2^47, a
    /// non-zero int16 zero point, an int16 clamp on an int8 output and a bias of the other
    /// width are each refused with their error.
    #[test]
    fn int16_parameters_out_of_range_are_refused() {
        let spec = spec_of(false, 3, 1, 1, 1);
        let g = ConvGeometry::new(spec, Shape::new(5, 4, 4)).unwrap();
        let weights = std::vec![127i8; g.weight_len()];
        let ok_bias = i64_le_bytes(&[0, 0, 0]);
        let big_bias = i64_le_bytes(&[0, 1 << 47, 0]);
        let mult = i32_le_bytes(&[1 << 30; 3]);
        let shift = i32_le_bytes(&[0, 0, 0]);
        let shift8 = i32_le_bytes(&[0, 0, 8]);
        let base = WideConv {
            geometry: g,
            weights: &weights,
            layout: WeightLayout::Ohwi,
            bias: ConvBias::Int64(I64s::new(&ok_bias).unwrap()),
            multiplier: I32s::new(&mult).unwrap(),
            shift: I32s::new(&shift).unwrap(),
            input: Precision::Int16,
            input_zero_point: 0,
            output: WideStage::none(Precision::Int16, 0),
        };
        assert_eq!(base.validate(), Ok(()));
        let cases: [(WideConv<'_>, KernelError); 5] = [
            (
                WideConv {
                    shift: I32s::new(&shift8).unwrap(),
                    ..base
                },
                KernelError::Shift {
                    of: RescaleOf::Channel(2),
                    found: 8,
                },
            ),
            (
                WideConv {
                    bias: ConvBias::Int64(I64s::new(&big_bias).unwrap()),
                    ..base
                },
                KernelError::Accumulator { channel: 1 },
            ),
            (
                WideConv {
                    input_zero_point: 1,
                    ..base
                },
                KernelError::ZeroPoint {
                    of: Buffer::Input,
                    found: 1,
                },
            ),
            (
                WideConv {
                    output: WideStage {
                        max: 200,
                        ..WideStage::none(Precision::Int8, 0)
                    },
                    ..base
                },
                KernelError::Clamp {
                    min: -128,
                    max: 200,
                },
            ),
            (
                WideConv {
                    bias: ConvBias::Int32(I32s::new(&mult).unwrap()),
                    ..base
                },
                KernelError::BiasWidth {
                    input: Precision::Int16,
                    found: Precision::Int8,
                },
            ),
        ];
        for (c, e) in cases {
            assert_eq!(c.validate(), Err(e));
        }
    }

    /// Additions across precisions are within one step of the real sum; the left shift
    /// bound is 15 with an int16 input.
    #[test]
    fn wide_add_follows_the_real_sum() {
        use crate::quant::QuantParams;
        let a = (QuantParams::new(0.02, -3), Precision::Int8);
        let b = (QuantParams::new(0.0004, 0), Precision::Int16);
        let out = (QuantParams::new(0.0007, 0), Precision::Int16);
        let p = WideAdd::from_quant(a, b, out);
        assert_eq!(p.validate(), Ok(()));
        let mut rng = Rng::new(3);
        for _ in 0..20_000 {
            let (qa, qb) = (rng.range(-128, 127) as i32, rng.range(-32768, 32767) as i32);
            let real = 0.02 * (qa + 3) as f64 + 0.0004 * qb as f64;
            let want = (real / 0.0007).round().clamp(-32768.0, 32767.0);
            let got = p.element(qa, qb) as f64;
            assert!((got - want).abs() <= 1.0, "{qa} {qb}: {got} vs {want}");
        }
        assert_eq!(
            WideAdd {
                left_shift: 16,
                ..p
            }
            .validate(),
            Err(KernelError::LeftShift { found: 16 })
        );
    }

    /// `WideAdd::run` gives `element` of each pair of values, for every combination of the
    /// three precisions, into an output and in place.
    #[test]
    fn wide_add_runs_its_element_for_every_precision() {
        use crate::quant::QuantParams;
        let mut rng = Rng::new(11);
        let n = 37;
        for pa in Precision::ALL {
            for pb in Precision::ALL {
                for po in Precision::ALL {
                    let q = |p: Precision, scale: f32, zp: i32| {
                        let zp = if p == Precision::Int16 { 0 } else { zp };
                        let scale = if p == Precision::Int16 {
                            scale / 200.0
                        } else {
                            scale
                        };
                        (QuantParams::new(scale, zp), p)
                    };
                    let p = WideAdd::from_quant(q(pa, 0.02, -3), q(pb, 0.03, 5), q(po, 0.04, 2));
                    assert_eq!(p.validate(), Ok(()));
                    let values = |pr: Precision, rng: &mut Rng| -> Vec<i32> {
                        (0..n)
                            .map(|_| rng.range(pr.min() as i64, pr.max() as i64) as i32)
                            .collect()
                    };
                    let (va, vb) = (values(pa, &mut rng), values(pb, &mut rng));
                    let bytes = |v: &[i32], pr: Precision| {
                        let mut b = std::vec![0u8; v.len() * pr.bytes()];
                        for (i, &x) in v.iter().enumerate() {
                            store(&mut b, pr, i, x);
                        }
                        b
                    };
                    let (mut a, b) = (bytes(&va, pa), bytes(&vb, pb));
                    let want: Vec<i32> = (0..n).map(|i| p.element(va[i], vb[i])).collect();
                    let mut out = std::vec![0u8; n * po.bytes()];
                    p.run(n, &mut a, &b, Some(&mut out)).unwrap();
                    let got: Vec<i32> = (0..n).map(|i| value(&out, po, i)).collect();
                    assert_eq!(got, want, "{pa} + {pb} -> {po}");
                    if pa == po {
                        p.run(n, &mut a, &b, None).unwrap();
                        let got: Vec<i32> = (0..n).map(|i| value(&a, po, i)).collect();
                        assert_eq!(got, want, "{pa} + {pb} -> {po} in place");
                    } else {
                        assert!(p.run(n, &mut a, &b, None).is_err());
                    }
                }
            }
        }
    }

    /// ECA on int16 values against its real definition: the gate of each channel is within
    /// one table step of `sigmoid(conv1d(mean))`, so every output is within a few steps of
    /// `x * sigmoid(...)` requantized.
    #[test]
    fn int16_eca_follows_the_real_gate() {
        use crate::quant::{EcaQuant, QuantParams};
        let shape = Shape::new(6, 4, 5);
        let (si, so) = (0.0004f32, 0.0003f32);
        let wf = [0.4f32, -0.9, 0.7];
        let q = EcaQuant::new_int16(QuantParams::new(si, 0), QuantParams::new(so, 0), &wf).unwrap();
        let tb = q.table_bytes();
        let p = WideEca {
            scalars: q.scalars,
            weights: &q.weights,
            table: U16s::new(&tb).unwrap(),
        };
        let mut rng = Rng::new(5);
        let vals: Vec<i16> = (0..shape.len())
            .map(|i| (rng.range(-20000, 20000) + 3000 * (i % 6) as i64) as i16)
            .collect();
        let mut data: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
        p.run_in_place(shape, &mut data).unwrap();
        let n = (shape.h * shape.w) as f64;
        let mean: Vec<f64> = (0..6)
            .map(|c| (0..20).map(|px| vals[px * 6 + c] as f64).sum::<f64>() / n * si as f64)
            .collect();
        let wq: Vec<f64> = q
            .weights
            .iter()
            .map(|&w| w as f64 * q.weight_scale as f64)
            .collect();
        for c in 0..6 {
            let a: f64 = (0..3)
                .filter_map(|j| {
                    let src = c as isize + j as isize - 1;
                    (0..6).contains(&src).then(|| wq[j] * mean[src as usize])
                })
                .sum();
            let gate = 1.0 / (1.0 + (-a).exp());
            for px in 0..20 {
                let i = px * 6 + c;
                let want = vals[i] as f64 * si as f64 * gate / so as f64;
                let got = value(&data, Precision::Int16, i) as f64;
                // The interpolated gate is within step^2 / 8 * max|sigmoid''| (< step^2 / 40)
                // plus the Q16 rounding of the sigmoid.
                let gate_err = q.step * q.step / 40.0 + 2.0 / 65536.0;
                let tol = 1.5 + (vals[i] as f64 * si as f64 / so as f64).abs() * gate_err;
                assert!(
                    (got - want).abs() <= tol,
                    "c{c} px{px}: {got} vs {want} (tol {tol})"
                );
            }
        }
    }

    /// Pooling and upsampling of int16 values equal the int8 kernels on values in the int8
    /// range (the same definition, other offsets), and the pooling takes the maximum of wide
    /// values.
    #[test]
    fn int16_resampling_equals_the_int8_definition() {
        use crate::kernels::{resample_row, Rows};
        let mut rng = Rng::new(77);
        for op in [Resample::MaxPool { k: 2 }, Resample::Upsample { factor: 2 }] {
            let input = Shape::new(3, 5, 6);
            let g = ResampleGeometry::new(op, input).unwrap();
            let v8: Vec<i8> = (0..input.len()).map(|_| rng.i8()).collect();
            let mut want = std::vec![0i8; g.output_len()];
            let rows = Rows::whole(&v8, input.w * input.c, input.h).unwrap();
            for (oy, row) in want.chunks_mut(g.output.w * g.output.c).enumerate() {
                resample_row(&g, &rows, oy, row);
            }
            let wide: Vec<u8> = v8.iter().flat_map(|&v| (v as i16).to_le_bytes()).collect();
            let mut got = std::vec![0u8; 2 * g.output_len()];
            resample16(&g, &wide, &mut got).unwrap();
            for (j, &w) in want.iter().enumerate() {
                assert_eq!(value(&got, Precision::Int16, j), w as i32, "{op} [{j}]");
            }
        }
        let g = ResampleGeometry::new(Resample::MaxPool { k: 2 }, Shape::new(1, 2, 2)).unwrap();
        let wide: Vec<u8> = [-30000i16, 1000, 32767, -5]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let mut out = [0u8; 2];
        resample16(&g, &wide, &mut out).unwrap();
        assert_eq!(i16::from_le_bytes(out), 32767);
    }

    /// In-place max-pooling gives [`resample16`]'s values (odd sizes, pools 2 and 3), and an
    /// upsampling in place is refused.
    #[test]
    fn int16_maxpool_in_place_equals_the_copying_one() {
        let mut rng = Rng::new(78);
        for (k, c, h, w) in [(2, 3, 5, 6), (3, 2, 7, 9), (2, 1, 8, 8), (2, 16, 4, 2)] {
            let g = ResampleGeometry::new(Resample::MaxPool { k }, Shape::new(c, h, w)).unwrap();
            let input: Vec<u8> = (0..g.input_len())
                .flat_map(|_| (rng.range(-32768, 32767) as i16).to_le_bytes())
                .collect();
            let mut want = std::vec![0u8; 2 * g.output_len()];
            resample16(&g, &input, &mut want).unwrap();
            let mut data = input.clone();
            maxpool16_in_place(&g, &mut data).unwrap();
            assert_eq!(&data[..want.len()], &want[..], "k {k}, {c} x {h} x {w}");
        }
        let g =
            ResampleGeometry::new(Resample::Upsample { factor: 2 }, Shape::new(1, 2, 2)).unwrap();
        let mut data = std::vec![0u8; 2 * g.input_len()];
        assert!(matches!(
            maxpool16_in_place(&g, &mut data),
            Err(KernelError::Length { .. })
        ));
    }

    /// The exact definition of a [`WideConv`], written independently of [`WideConv::run`]:
    /// each (input pixel, tap) pair scattered to the output pixel it reaches, `(q - zp) * w`
    /// summed in int64. The accumulators, before the bias.
    fn exact_acc(p: &WideConv<'_>, input: &[u8]) -> Vec<i64> {
        let g = p.geometry;
        let sp = g.spec;
        let (ih, iw, ic) = (g.input.h, g.input.w, g.input.c);
        let (oh, ow, oc) = (g.output.h, g.output.w, g.output.c);
        let (s, pad) = (sp.stride as i64, sp.pad as i64);
        // The output coordinate that input `n` reaches through tap `t` on one axis, if any.
        let reach = |n: usize, t: usize, len: usize| -> Option<usize> {
            let o = if sp.transposed {
                n as i64 * s + t as i64 - pad
            } else {
                // o * s + t * dilation - pad = n
                let m = n as i64 + pad - (t * sp.dilation) as i64;
                if m % s != 0 {
                    return None;
                }
                m / s
            };
            (0..len as i64).contains(&o).then_some(o as usize)
        };
        let mut acc = std::vec![0i64; g.output_len()];
        for iy in 0..ih {
            for ix in 0..iw {
                for ky in 0..sp.k {
                    for kx in 0..sp.k {
                        let (Some(oy), Some(ox)) = (reach(iy, ky, oh), reach(ix, kx, ow)) else {
                            continue;
                        };
                        for o in 0..oc {
                            for i in 0..ic {
                                let q = value(input, p.input, (iy * iw + ix) * ic + i) as i64;
                                let x = q - p.input_zero_point as i64;
                                let w = p.weights[p.layout.index(&sp, o, ky, kx, i)] as i64;
                                acc[(oy * ow + ox) * oc + o] += x * w;
                            }
                        }
                    }
                }
            }
        }
        acc
    }

    /// [`exact_acc`] plus the bias, requantized as the bias's width says, stored in the
    /// output's precision.
    fn exact_conv(p: &WideConv<'_>, input: &[u8]) -> Vec<u8> {
        let oc = p.geometry.output.c;
        let mut out = std::vec![0u8; p.geometry.output_len() * p.output.precision.bytes()];
        for (j, a) in exact_acc(p, input).into_iter().enumerate() {
            let o = j % oc;
            let a = a + p.bias.get(o);
            let r = if p.bias.wide_sums() {
                multiply_by_quantized_multiplier_64(a, p.multiplier.get(o), p.shift.get(o))
            } else {
                p.rescale(o).apply(a as i32)
            };
            store(&mut out, p.output.precision, j, p.output.finish(r));
        }
        out
    }

    /// The kernel `WideConv::run` was before it gathered patches: for each output pixel, each
    /// tap and each output channel a dot product over the input channels. Kept as a second
    /// reference (the bytes must not change) and as the baseline of `wide_conv_speed`.
    fn per_tap_run(p: &WideConv<'_>, input: &[u8], output: &mut [u8]) {
        p.validate().unwrap();
        let g = p.geometry;
        let spec = g.spec;
        let k = spec.k;
        let (ih, iw, ic) = (g.input.h, g.input.w, g.input.c);
        let (ow, oc) = (g.output.w, g.output.c);
        let source = |o: usize, kk: usize, n: usize| tap_source(&spec, o, kk, n);
        let zp = p.input_zero_point;
        let x: Vec<i16> = (0..g.input_len())
            .map(|i| (value(input, p.input, i) - zp).clamp(-32768, 32767) as i16)
            .collect();
        let mut w = std::vec![0i16; g.weight_len()];
        for o in 0..oc {
            for ky in 0..k {
                for kx in 0..k {
                    for i in 0..ic {
                        w[((o * k + ky) * k + kx) * ic + i] =
                            p.weights[p.layout.index(&spec, o, ky, kx, i)] as i16;
                    }
                }
            }
        }
        use rayon::prelude::*;
        let row_bytes = ow * oc * p.output.precision.bytes();
        output
            .par_chunks_mut(row_bytes)
            .enumerate()
            .for_each(|(oy, row)| {
                let mut acc = std::vec![0i64; oc];
                for ox in 0..ow {
                    acc.iter_mut().for_each(|a| *a = 0);
                    for ky in 0..k {
                        let Some(iy) = source(oy, ky, ih) else {
                            continue;
                        };
                        for kx in 0..k {
                            let Some(ix) = source(ox, kx, iw) else {
                                continue;
                            };
                            let xs = &x[(iy * iw + ix) * ic..][..ic];
                            for (o, a) in acc.iter_mut().enumerate() {
                                let ws = &w[((o * k + ky) * k + kx) * ic..][..ic];
                                *a += per_tap_dot(xs, ws);
                            }
                        }
                    }
                    for (o, a) in acc.iter().enumerate() {
                        let a = a + p.bias.get(o);
                        let r = if p.bias.wide_sums() {
                            multiply_by_quantized_multiplier_64(
                                a,
                                p.multiplier.get(o),
                                p.shift.get(o),
                            )
                        } else {
                            p.rescale(o).apply(a as i32)
                        };
                        store(row, p.output.precision, ox * oc + o, p.output.finish(r));
                    }
                }
            });
    }

    /// The former `dot16`: int32 sums over blocks of 256, added in int64.
    fn per_tap_dot(x: &[i16], w: &[i16]) -> i64 {
        let mut total = 0i64;
        for (xb, wb) in x.chunks(256).zip(w.chunks(256)) {
            let mut s = 0i32;
            for (&a, &b) in xb.iter().zip(wb) {
                s += a as i32 * b as i32;
            }
            total += s as i64;
        }
        total
    }

    /// One convolution's parameters and input, owned.
    struct Case {
        geometry: ConvGeometry,
        layout: WeightLayout,
        input: Precision,
        /// TFLite's 16x8 sums (an int64 bias; always for an int16 input), else the int8
        /// recipe.
        wide_sums: bool,
        input_zero_point: i32,
        output: WideStage,
        /// Input values (in `input`'s range).
        x: Vec<i32>,
        weights: Vec<i8>,
        bias: Vec<i64>,
        multiplier: Vec<i32>,
        shift: Vec<i32>,
    }

    impl Case {
        /// Runs [`WideConv::run`], checks that its bytes are [`exact_conv`]'s,
        /// [`per_tap_run`]'s and [`WideConv::run_direct`]'s, and returns the exact accumulators (before the bias).
        fn check(&self) -> Vec<i64> {
            let bias = if self.wide_sums {
                i64_le_bytes(&self.bias)
            } else {
                i32_le_bytes(&self.bias.iter().map(|&b| b as i32).collect::<Vec<_>>())
            };
            let (mult, shift) = (i32_le_bytes(&self.multiplier), i32_le_bytes(&self.shift));
            let p = WideConv {
                geometry: self.geometry,
                weights: &self.weights,
                layout: self.layout,
                bias: if self.wide_sums {
                    ConvBias::Int64(I64s::new(&bias).unwrap())
                } else {
                    ConvBias::Int32(I32s::new(&bias).unwrap())
                },
                multiplier: I32s::new(&mult).unwrap(),
                shift: I32s::new(&shift).unwrap(),
                input: self.input,
                input_zero_point: self.input_zero_point,
                output: self.output,
            };
            let mut input = std::vec![0u8; self.x.len() * self.input.bytes()];
            for (i, &v) in self.x.iter().enumerate() {
                store(&mut input, self.input, i, v);
            }
            let len = self.geometry.output_len() * self.output.precision.bytes();
            let mut got = std::vec![0u8; len];
            p.run(&input, &mut got).unwrap();
            let what = std::format!(
                "{:?} {:?} {} -> {} {}",
                self.geometry.spec,
                self.geometry.input,
                self.input,
                self.output.precision,
                self.layout
            );
            assert_eq!(got, exact_conv(&p, &input), "definition: {what}");
            let mut old = std::vec![0u8; len];
            per_tap_run(&p, &input, &mut old);
            assert_eq!(got, old, "per-tap kernel: {what}");
            let mut direct = std::vec![0u8; len];
            p.run_direct(&input, &mut direct).unwrap();
            assert_eq!(got, direct, "the boards' kernel: {what}");
            // The SMLAD kernels (their portable model here), from a 2-aligned input.
            let aligned: Vec<u16> = input
                .chunks(2)
                .map(|b| u16::from_le_bytes([b[0], *b.get(1).unwrap_or(&0)]))
                .collect();
            let aligned = &bytemuck::cast_slice::<u16, u8>(&aligned)[..input.len()];
            let mut dsp = std::vec![0u8; len];
            <crate::kernels::optimized::SmladTiles as crate::kernels::Backend>::wide_conv(
                &p, aligned, &mut dsp,
            )
            .unwrap();
            assert_eq!(got, dsp, "the SMLAD kernel: {what}");
            if crate::kernels::optimized::wide_dsp_eligible(&p) {
                DSP_CASES.fetch_add(1, core::sync::atomic::Ordering::Relaxed);
            }
            exact_acc(&p, &input)
        }
    }

    /// `WideConv::run` gives the exact definition's bytes (and the per-tap kernel's) on
    /// random geometries: plain, strided, dilated and transposed (strides 1 to 3, with and
    /// without output padding), each of the four input and output precision pairs, odd
    /// channel counts, both weight layouts where allowed, and weights over the whole int8
    /// range.
    #[test]
    fn wide_conv_equals_the_exact_definition() {
        let mut rng = Rng::new(0x1608_1616);
        // (transposed, k, stride, dilation)
        let kinds = [
            (false, 1, 1, 1),
            (false, 3, 1, 1),
            (false, 3, 2, 1),
            (false, 4, 2, 1),
            (false, 3, 1, 2),
            (false, 2, 3, 3),
            (true, 3, 1, 1),
            (true, 4, 2, 1),
            (true, 3, 2, 1),
            (true, 5, 3, 1),
        ];
        let channels = [1, 3, 5, 17];
        let mut cases = 0;
        for _ in 0..3 {
            for (transposed, k, stride, dilation) in kinds {
                for input in Precision::ALL {
                    for out in Precision::ALL {
                        let spec = ConvSpec {
                            transposed,
                            in_c: channels[rng.below(4)],
                            out_c: channels[rng.below(4)],
                            k,
                            stride,
                            pad: rng.below(k),
                            out_pad: if transposed { rng.below(stride) } else { 0 },
                            dilation,
                        };
                        let shape = Shape::new(spec.in_c, 1 + rng.below(7), 1 + rng.below(7));
                        let Ok(geometry) = ConvGeometry::new(spec, shape) else {
                            continue;
                        };
                        let layout =
                            if WeightLayout::Columns.allowed_for(&spec) && rng.below(2) == 0 {
                                WeightLayout::Columns
                            } else {
                                WeightLayout::Ohwi
                            };
                        let input_zero_point = match input {
                            Precision::Int8 => rng.range(-128, 127) as i32,
                            Precision::Int16 => 0,
                        };
                        let x: Vec<i32> = (0..geometry.input_len())
                            .map(|_| rng.range(input.min() as i64, input.max() as i64) as i32)
                            .collect();
                        let weights: Vec<i8> =
                            (0..geometry.weight_len()).map(|_| rng.i8()).collect();
                        // A typical accumulator's magnitude, and the shift that brings it to
                        // about an eighth of the output's range.
                        let taps = (k * k * spec.in_c) as f64 / (stride * stride) as f64;
                        let typical = taps.sqrt() * 74.0 * (input.max() as f64 / 2.0 + 1.0);
                        let target = (out.max() as f64 + 1.0) / 8.0;
                        // An int8 input takes either arithmetic (format 3's int8 recipe, or
                        // the 16x8 sums of format 4).
                        let wide_sums = input == Precision::Int16 || rng.below(2) == 0;
                        let top = if wide_sums { WIDE_SHIFT_MAX } else { 30 };
                        let shift: Vec<i32> = (0..spec.out_c)
                            .map(|_| {
                                let s = (target / typical).log2().round() as i32;
                                (s + rng.range(-1, 1) as i32).clamp(-31, top)
                            })
                            .collect();
                        let multiplier: Vec<i32> = (0..spec.out_c)
                            .map(|_| rng.range(1 << 30, i32::MAX as i64) as i32)
                            .collect();
                        let bias: Vec<i64> = (0..spec.out_c)
                            .map(|_| rng.range(-2 * typical as i64, 2 * typical as i64))
                            .collect();
                        let output_zero_point = match out {
                            Precision::Int8 => rng.range(-128, 127) as i32,
                            Precision::Int16 => 0,
                        };
                        Case {
                            geometry,
                            layout,
                            input,
                            wide_sums,
                            input_zero_point,
                            output: WideStage::with_relu(out, output_zero_point, rng.below(2) == 0),
                            x,
                            weights,
                            bias,
                            multiplier,
                            shift,
                        }
                        .check();
                        cases += 1;
                    }
                }
            }
        }
        assert!(cases >= 90, "{cases} cases");
        // A quarter of them (an int16 input) take the SMLAD kernel.
        let dsp = DSP_CASES.load(core::sync::atomic::Ordering::Relaxed);
        assert!(
            dsp >= cases / 5,
            "{dsp} of {cases} cases on the SMLAD kernel"
        );
    }

    /// Cases that [`WideConv`]'s SMLAD kernel computed (an int16 input).
    static DSP_CASES: core::sync::atomic::AtomicUsize = core::sync::atomic::AtomicUsize::new(0);

    /// Extreme weights (-128 everywhere in one channel, 127 in another, either at random in a
    /// third) on extreme int16 inputs (-32768, with some 32767): every interior pixel's
    /// accumulator is beyond the int32 range (more than 512 taps of 2^22 or so), so a kernel
    /// that summed a patch in int32 would wrap, and the outputs (not saturated) would differ.
    #[test]
    fn wide_conv_is_exact_where_an_int32_sum_would_overflow() {
        let mut rng = Rng::new(0x7FFF);
        // (transposed, k, stride, pad, in_c): at least 864 taps for an interior pixel.
        let kinds = [
            (false, 3, 1, 1, 96),
            (false, 3, 2, 1, 96),
            (true, 3, 1, 1, 96),
            (true, 4, 2, 1, 256),
        ];
        for (transposed, k, stride, pad, in_c) in kinds {
            for (out, shift) in [(Precision::Int16, -17), (Precision::Int8, -25)] {
                let spec = ConvSpec {
                    transposed,
                    in_c,
                    out_c: 3,
                    k,
                    stride,
                    pad,
                    out_pad: usize::from(transposed && stride > 1),
                    dilation: 1,
                };
                let geometry = ConvGeometry::new(spec, Shape::new(in_c, 5, 4)).unwrap();
                let x: Vec<i32> = (0..geometry.input_len())
                    .map(|_| if rng.below(8) == 0 { 32767 } else { -32768 })
                    .collect();
                let weights: Vec<i8> = (0..geometry.weight_len())
                    .map(|j| match j / (k * k * in_c) {
                        0 => -128,
                        1 => 127,
                        _ => [-128, 127][rng.below(2)],
                    })
                    .collect();
                let acc = Case {
                    geometry,
                    layout: WeightLayout::Ohwi,
                    input: Precision::Int16,
                    wide_sums: true,
                    input_zero_point: 0,
                    output: WideStage::none(out, 0),
                    x,
                    weights,
                    bias: std::vec![0, 0, 0],
                    multiplier: std::vec![1 << 30; 3],
                    shift: std::vec![shift; 3],
                }
                .check();
                // The case is what it claims: accumulators beyond int32 in both directions.
                assert!(acc.iter().any(|&a| a > i32::MAX as i64), "{spec:?}");
                assert!(acc.iter().any(|&a| a < i32::MIN as i64), "{spec:?}");
            }
        }
    }

    /// Times `WideConv::run` against the former per-tap kernel on C=16 layers of a 224x224
    /// network (int16 in and out), checking they agree: `cargo test -p eca-grasp --lib
    /// wide_conv_speed -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn wide_conv_speed() {
        use std::time::Instant;
        let mut rng = Rng::new(224);
        let layers = [
            ("conv 3x3 16->16 on 224x224", false, 3, 1, 1, 224),
            ("conv 3x3/2 16->16 on 224x224", false, 3, 2, 1, 224),
            ("transposed 4x4/2 16->16 on 112x112", true, 4, 2, 1, 112),
        ];
        for (name, transposed, k, stride, pad, size) in layers {
            let spec = ConvSpec {
                transposed,
                in_c: 16,
                out_c: 16,
                k,
                stride,
                pad,
                out_pad: 0,
                dilation: 1,
            };
            let g = ConvGeometry::new(spec, Shape::new(16, size, size)).unwrap();
            let input: Vec<u8> = (0..g.input_len())
                .flat_map(|_| (rng.range(-32768, 32767) as i16).to_le_bytes())
                .collect();
            let weights: Vec<i8> = (0..g.weight_len()).map(|_| rng.i8()).collect();
            let (bias, mult, shift) = (
                i64_le_bytes(&[1000; 16]),
                i32_le_bytes(&[1 << 30; 16]),
                i32_le_bytes(&[-12; 16]),
            );
            let p = WideConv {
                geometry: g,
                weights: &weights,
                layout: WeightLayout::Ohwi,
                bias: ConvBias::Int64(I64s::new(&bias).unwrap()),
                multiplier: I32s::new(&mult).unwrap(),
                shift: I32s::new(&shift).unwrap(),
                input: Precision::Int16,
                input_zero_point: 0,
                output: WideStage::none(Precision::Int16, 0),
            };
            let mut old = std::vec![0u8; 2 * g.output_len()];
            let mut new = old.clone();
            let (mut t_old, mut t_new) = (f64::MAX, f64::MAX);
            for _ in 0..5 {
                let t = Instant::now();
                per_tap_run(&p, &input, &mut old);
                t_old = t_old.min(t.elapsed().as_secs_f64());
                let t = Instant::now();
                p.run(&input, &mut new).unwrap();
                t_new = t_new.min(t.elapsed().as_secs_f64());
            }
            assert_eq!(old, new, "{name}");
            std::println!(
                "{name}: per-tap {:.1} ms, patches {:.1} ms: {:.1}x",
                t_old * 1e3,
                t_new * 1e3,
                t_old / t_new
            );
        }
    }
}
