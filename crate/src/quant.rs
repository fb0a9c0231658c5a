//! Fixed-point requantization: the single definition every kernel, the blob and the host
//! quantizer share (DESIGN section 7).
//!
//! Real numbers are represented the TFLite way: an int8 activation `q` stands for
//! `scale * (q - zero_point)` ([`QuantParams`]), and a positive real factor `M` is stored as a
//! Q31 multiplier `m` in `[2^30, 2^31)` plus a power-of-two `shift` (positive = left shift), so
//! that `M = m / 2^31 * 2^shift` ([`Rescale`], [`quantize_multiplier`]). Applying `M` to an
//! int32 accumulator is [`multiply_by_quantized_multiplier`]: gemmlowp's
//! `SaturatingRoundingDoublingHighMul` followed by `RoundingDivideByPOT`, bit-exact with
//! TFLite's reference integer kernels (`MultiplyByQuantizedMultiplier` without
//! `TFLITE_SINGLE_ROUNDING`) and with CMSIS-NN's `arm_nn_requantize`.
//!
//! ```
//! use eca_grasp::quant::{multiply_by_quantized_multiplier, Rescale};
//! let r = Rescale::from_real(0.3);
//! assert_eq!((r.multiplier, r.shift), (1288490189, -1));
//! assert_eq!(multiply_by_quantized_multiplier(1000, r.multiplier, r.shift), 300);
//! assert_eq!(r.apply(-5), -2); // -1.5 rounds half away from zero
//! ```
//!
//! Per-channel int32 arrays (bias, multiplier, shift) and the ECA gate table are read
//! zero-copy from a little-endian blob that need not be 4-aligned, so kernels receive them as
//! [`I32s`] / [`U16s`], thin views over `&[u8]`.
//!
//! The host-side quantizers of the op recipes live here too: [`AddParams::from_quant`]
//! (`quant/add.rs`) and [`EcaQuant`] with its gate table [`eca_sigmoid_table`]
//! (`quant/eca.rs`), which turn float scales and weights into the int32 scalars and tables a
//! blob stores. They are plain `core` + `libm` code, so a device may call them too (the
//! firmware's layer bench does); [`crate::kernels`] re-exports them under their old paths.
//!
//! [`AddParams::from_quant`]: crate::kernels::AddParams::from_quant

use core::fmt;
use fixed::types::I1F31;

mod add;
mod eca;

pub use eca::{eca_sigmoid_table, EcaQuant, ECA_TABLE_RANGE};

/// Smallest shift kernels accept (a smaller one would shift every bit out; TFLite flushes such
/// multipliers to zero instead, see [`quantize_multiplier`]).
pub const SHIFT_MIN: i32 = -31;
/// Largest shift kernels accept (`x * 2^31` would overflow int32 for every `x != 0`).
pub const SHIFT_MAX: i32 = 30;
/// Smallest non-zero Q31 multiplier kernels accept: a multiplier is normalized, 0 or in
/// `[2^30, 2^31)` (what [`quantize_multiplier`] gives for every positive factor).
pub const MULTIPLIER_MIN: i32 = 1 << 30;
/// Smallest tensor scale a model may use. A smaller one represents no activation range of
/// any use (255 steps span less than 3e-10).
pub const SCALE_MIN: f32 = 1.0e-12;
/// Largest tensor scale a model may use: 255 steps span at most 2.6e8, so every value the
/// grasp decoder derives from a dequantized map (lengths and widths in pixels, smoothed
/// maps) stays finite in f32. The scale 3.4e38 would make them infinite.
pub const SCALE_MAX: f32 = 1.0e6;

/// True when `zero_point` is an int8 value (`-128..=127`): the one zero-point rule of the
/// blob reader and the kernels.
pub const fn zero_point_is_valid(zero_point: i32) -> bool {
    zero_point >= -128 && zero_point <= 127
}

/// True when `scale` is a usable tensor scale: finite and in
/// [`SCALE_MIN`]`..=`[`SCALE_MAX`] (so also positive and not NaN).
pub fn scale_is_valid(scale: f32) -> bool {
    (SCALE_MIN..=SCALE_MAX).contains(&scale)
}

/// Per-tensor affine quantization of an int8 tensor: `real = scale * (q - zero_point)`.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct QuantParams {
    /// Size of one step (positive).
    pub scale: f32,
    /// The int8 value that represents real 0 (in `-128..=127`).
    pub zero_point: i32,
}

impl QuantParams {
    /// Bundles a scale and a zero point.
    pub const fn new(scale: f32, zero_point: i32) -> Self {
        QuantParams { scale, zero_point }
    }

    /// Asymmetric int8 parameters covering `[min, max]` (widened to include 0), TFLite's
    /// nudged-zero-point rule: `scale = (max - min) / 255`, `zp = round(-128 - min / scale)`.
    pub fn from_range(min: f32, max: f32) -> Self {
        let min = if min < 0.0 { min } else { 0.0 };
        let max = if max > 0.0 { max } else { 0.0 };
        let range = max - min;
        if range.is_nan() || range <= 0.0 || !range.is_finite() {
            return QuantParams::new(1.0, 0);
        }
        let scale = range / 255.0;
        let zp = libm::roundf(-128.0 - min / scale);
        QuantParams::new(scale, zp.clamp(-128.0, 127.0) as i32)
    }

    /// Symmetric int16 parameters for `[min, max]` (TFLite's 16x8 activations): zero point
    /// 0, `scale = max(|min|, |max|) / 32767`.
    pub fn symmetric_int16(min: f32, max: f32) -> Self {
        let m = libm::fabsf(min).max(libm::fabsf(max));
        if m.is_nan() || m <= 0.0 || !m.is_finite() {
            return QuantParams::new(1.0, 0);
        }
        QuantParams::new(m / 32767.0, 0)
    }

    /// Nearest int8 (round half away from zero, saturating).
    pub fn quantize(&self, real: f32) -> i8 {
        let q = libm::roundf(real / self.scale) + self.zero_point as f32;
        q.clamp(-128.0, 127.0) as i8
    }

    /// Nearest int16 (round half away from zero, saturating): an int16 tensor's value, its
    /// zero point 0 ([`QuantParams::symmetric_int16`]).
    pub fn quantize16(&self, real: f32) -> i16 {
        let q = libm::roundf(real / self.scale) + self.zero_point as f32;
        q.clamp(-32768.0, 32767.0) as i16
    }

    /// The real value `q` stands for.
    pub fn dequantize(&self, q: i8) -> f32 {
        self.scale * (q as i32 - self.zero_point) as f32
    }
}

/// gemmlowp `SaturatingRoundingDoublingHighMul`: `round(a * b / 2^31)` with ties rounded
/// up (towards +infinity), saturating the one overflowing case `i32::MIN * i32::MIN`.
#[inline(always)]
pub const fn saturating_rounding_doubling_high_mul(a: i32, b: i32) -> i32 {
    if a == i32::MIN && b == i32::MIN {
        return i32::MAX;
    }
    let ab = a as i64 * b as i64;
    let nudge: i64 = if ab >= 0 { 1 << 30 } else { 1 - (1 << 30) };
    // C++ integer division truncates towards zero; so does Rust's `/`.
    ((ab + nudge) / (1i64 << 31)) as i32
}

/// gemmlowp `RoundingDivideByPOT`: `x / 2^exponent` rounded to nearest, ties away from zero.
///
/// gemmlowp requires `exponent` in `0..=31`; values outside are clamped to that range here
/// so the function is total.
#[inline(always)]
pub const fn rounding_divide_by_pot(x: i32, exponent: i32) -> i32 {
    let e = if exponent < 0 {
        0
    } else if exponent > 31 {
        31
    } else {
        exponent
    };
    let mask = ((1i64 << e) - 1) as i32;
    let remainder = x & mask;
    let threshold = (mask >> 1) + if x < 0 { 1 } else { 0 };
    (x >> e) + if remainder > threshold { 1 } else { 0 }
}

/// TFLite `MultiplyByQuantizedMultiplier(x, multiplier, shift)`: `x * multiplier / 2^31 *
/// 2^shift`, as `RoundingDivideByPOT(SaturatingRoundingDoublingHighMul(x << left, m), right)`.
///
/// The left shift wraps like the two's-complement machines TFLite runs on; shifts are clamped
/// to `-31..=31` so the function never panics (kernels reject shifts outside
/// [`SHIFT_MIN`]`..=`[`SHIFT_MAX`] before calling it).
#[inline(always)]
pub const fn multiply_by_quantized_multiplier(x: i32, multiplier: i32, shift: i32) -> i32 {
    let left = if shift > 0 {
        if shift > 31 {
            31
        } else {
            shift
        }
    } else {
        0
    };
    let right = if shift > 0 { 0 } else { -shift };
    rounding_divide_by_pot(
        saturating_rounding_doubling_high_mul(x.wrapping_shl(left as u32), multiplier),
        right,
    )
}

/// TFLite `QuantizeMultiplier`: the Q31 multiplier and shift with
/// `real ~= multiplier / 2^31 * 2^shift`, `|multiplier|` in `[2^30, 2^31)`.
///
/// `0` (and any `|real| < 2^-32`, whose shift would be below -31) gives `(0, 0)`. `real` must be
/// finite; NaN or infinities also give `(0, 0)`. Rounding is `std::round` (half away from
/// zero), as in TFLite.
pub fn quantize_multiplier(real: f64) -> (i32, i32) {
    if real == 0.0 || !real.is_finite() {
        return (0, 0);
    }
    let (q, mut shift) = libm::frexp(real);
    let mut q_fixed = libm::round(q * (1i64 << 31) as f64) as i64;
    if q_fixed == (1i64 << 31) || q_fixed == -(1i64 << 31) {
        q_fixed /= 2;
        shift += 1;
    }
    if shift < -31 {
        return (0, 0);
    }
    (q_fixed as i32, shift)
}

/// A real factor as a Q31 multiplier and a shift (TFLite convention, positive = left):
/// the data of one requantization step.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Rescale {
    /// Q31 multiplier, in `[2^30, 2^31)` for positive factors, 0 for a zero factor.
    pub multiplier: i32,
    /// Power-of-two exponent (positive = left shift).
    pub shift: i32,
}

impl Rescale {
    /// The identity-free zero factor.
    pub const ZERO: Rescale = Rescale {
        multiplier: 0,
        shift: 0,
    };

    /// Bundles raw values (as stored in a blob).
    pub const fn new(multiplier: i32, shift: i32) -> Self {
        Rescale { multiplier, shift }
    }

    /// [`quantize_multiplier`] of `real`.
    pub fn from_real(real: f64) -> Self {
        let (multiplier, shift) = quantize_multiplier(real);
        Rescale { multiplier, shift }
    }

    /// From a Q1.31 fixed-point multiplier (`fixed::types::I1F31`) and a shift.
    pub const fn from_q31(multiplier: I1F31, shift: i32) -> Self {
        Rescale {
            multiplier: multiplier.to_bits(),
            shift,
        }
    }

    /// The multiplier as a Q1.31 fixed-point number (in `[0.5, 1)` for positive factors).
    pub const fn q31(&self) -> I1F31 {
        I1F31::from_bits(self.multiplier)
    }

    /// The real factor this represents.
    pub fn to_real(&self) -> f64 {
        self.multiplier as f64 / (1u64 << 31) as f64 * libm::ldexp(1.0, self.shift)
    }

    /// True when the shift is in [`SHIFT_MIN`]`..=`[`SHIFT_MAX`].
    pub const fn shift_is_valid(&self) -> bool {
        self.shift >= SHIFT_MIN && self.shift <= SHIFT_MAX
    }

    /// True when the multiplier is normalized: 0 or at least [`MULTIPLIER_MIN`] (every
    /// non-negative `i32` below 2^31 is below 2^31).
    pub const fn multiplier_is_valid(&self) -> bool {
        self.multiplier == 0 || self.multiplier >= MULTIPLIER_MIN
    }

    /// True when both the shift and the multiplier are valid: what every kernel (and so the
    /// blob reader) accepts.
    pub const fn is_valid(&self) -> bool {
        self.shift_is_valid() && self.multiplier_is_valid()
    }

    /// [`multiply_by_quantized_multiplier`]`(x, self.multiplier, self.shift)`.
    #[inline(always)]
    pub const fn apply(&self, x: i32) -> i32 {
        multiply_by_quantized_multiplier(x, self.multiplier, self.shift)
    }
}

/// A valid [`Rescale`] prepared for a kernel's inner loop: [`Rescale::apply`]'s result for
/// every `x`, in fewer instructions.
///
/// With the multiplier 0 or in `[2^30, 2^31)` (never `i32::MIN`, so the doubling high
/// multiply never saturates) `SaturatingRoundingDoublingHighMul(a, m)` is `(a m + 2^30) >> 31`
/// for either sign of `a m` (for `a m < 0`, TFLite's truncating division of `a m + 1 - 2^30`
/// by `2^31` is the floor of `a m + 2^30` divided by `2^31`), one 64-bit multiply-add; the
/// shifts, the mask and the rounding threshold of `RoundingDivideByPOT` are computed once.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PreparedRescale {
    multiplier: i32,
    left: u32,
    right: u32,
    mask: i32,
    half: i32,
}

impl PreparedRescale {
    /// The zero factor (every `x` to 0).
    pub const ZERO: PreparedRescale = PreparedRescale {
        multiplier: 0,
        left: 0,
        right: 0,
        mask: 0,
        half: 0,
    };

    /// Prepares `r`; `None` unless [`Rescale::is_valid`] (what every kernel checks first).
    pub const fn new(r: Rescale) -> Option<Self> {
        if !r.is_valid() {
            return None;
        }
        let left = if r.shift > 0 { r.shift as u32 } else { 0 };
        let right = if r.shift < 0 { (-r.shift) as u32 } else { 0 };
        let mask = ((1i64 << right) - 1) as i32;
        Some(PreparedRescale {
            multiplier: r.multiplier,
            left,
            right,
            mask,
            half: mask >> 1,
        })
    }

    /// The prepared values `(multiplier, left shift, right shift, mask, half)`: what
    /// [`PreparedRescale::apply`] computes with (`mask = 2^right - 1`, `half = mask >> 1`), for
    /// kernels that write the same steps in assembly.
    pub const fn parts(&self) -> (i32, u32, u32, i32, i32) {
        (self.multiplier, self.left, self.right, self.mask, self.half)
    }

    /// The inverse of [`PreparedRescale::parts`], for values `parts` gave.
    #[cfg_attr(eca_grasp_dsp, allow(dead_code))]
    pub(crate) const fn from_parts(parts: (i32, u32, u32, i32, i32)) -> Self {
        let (multiplier, left, right, mask, half) = parts;
        PreparedRescale {
            multiplier,
            left,
            right,
            mask,
            half,
        }
    }

    /// [`multiply_by_quantized_multiplier`]`(x, multiplier, shift)`, bit for bit.
    #[inline(always)]
    pub const fn apply(&self, x: i32) -> i32 {
        let a = x.wrapping_shl(self.left);
        let v = ((a as i64 * self.multiplier as i64 + (1 << 30)) >> 31) as i32;
        let threshold = self.half + if v < 0 { 1 } else { 0 };
        (v >> self.right) + if (v & self.mask) > threshold { 1 } else { 0 }
    }
}

impl fmt::Display for Rescale {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} * 2^{} / 2^31", self.multiplier, self.shift)
    }
}

/// Why a byte slice cannot be viewed as little-endian integers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum ViewError {
    /// The length is not a multiple of the element size.
    Length {
        /// Bytes given.
        found: usize,
        /// Element size in bytes.
        element: usize,
    },
}

impl fmt::Display for ViewError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ViewError::Length { found, element } => write!(
                f,
                "{found} bytes is not a whole number of {element}-byte elements"
            ),
        }
    }
}

impl core::error::Error for ViewError {}

/// A zero-copy view of little-endian `i64`s in a byte slice of any alignment (the int64
/// biases of 16x8 convolutions).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct I64s<'a>(&'a [u8]);

impl<'a> I64s<'a> {
    /// Views `bytes` (length a multiple of 8, any alignment).
    pub const fn new(bytes: &'a [u8]) -> Result<Self, ViewError> {
        if !bytes.len().is_multiple_of(8) {
            return Err(ViewError::Length {
                found: bytes.len(),
                element: 8,
            });
        }
        Ok(I64s(bytes))
    }

    /// Views the whole `i64`s of `bytes`, ignoring a trailing partial element.
    pub const fn truncating(bytes: &'a [u8]) -> Self {
        let whole = bytes.len() - bytes.len() % 8;
        I64s(bytes.split_at(whole).0)
    }

    /// Number of `i64`s.
    pub const fn len(&self) -> usize {
        self.0.len() / 8
    }

    /// True when empty.
    pub const fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// Element `i`; 0 past the end (kernels check lengths before reading).
    #[inline(always)]
    pub fn get(&self, i: usize) -> i64 {
        let Some(b) = i
            .checked_mul(8)
            .and_then(|o| self.0.get(o..o.checked_add(8)?))
        else {
            return 0;
        };
        i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]])
    }

    /// The elements in order.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = i64> + 'a {
        self.0
            .chunks_exact(8)
            .map(|b| i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
    }

    /// The underlying bytes.
    pub const fn as_bytes(&self) -> &'a [u8] {
        self.0
    }
}

/// A zero-copy view of little-endian `i32`s in a byte slice of any alignment.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct I32s<'a>(&'a [u8]);

impl<'a> I32s<'a> {
    /// Views `bytes` (length a multiple of 4, any alignment).
    pub const fn new(bytes: &'a [u8]) -> Result<Self, ViewError> {
        if !bytes.len().is_multiple_of(4) {
            return Err(ViewError::Length {
                found: bytes.len(),
                element: 4,
            });
        }
        Ok(I32s(bytes))
    }

    /// Views the whole `i32`s of `bytes`, ignoring a trailing partial element (for sections
    /// whose length a validator has already checked).
    pub const fn truncating(bytes: &'a [u8]) -> Self {
        let whole = bytes.len() - bytes.len() % 4;
        I32s(bytes.split_at(whole).0)
    }

    /// Number of `i32`s.
    pub const fn len(&self) -> usize {
        self.0.len() / 4
    }

    /// True when empty.
    pub const fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// Element `i`; 0 past the end (kernels check lengths before reading).
    #[inline(always)]
    pub fn get(&self, i: usize) -> i32 {
        self.try_get(i).unwrap_or(0)
    }

    /// Element `i`, or `None` past the end.
    #[inline(always)]
    pub fn try_get(&self, i: usize) -> Option<i32> {
        let b = self.0.get(i.checked_mul(4)?..i.checked_mul(4)? + 4)?;
        Some(i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    /// The elements in order.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = i32> + 'a {
        self.0
            .chunks_exact(4)
            .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    /// The underlying bytes.
    pub const fn as_bytes(&self) -> &'a [u8] {
        self.0
    }
}

/// A zero-copy view of little-endian `u16`s in a byte slice of any alignment.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct U16s<'a>(&'a [u8]);

impl<'a> U16s<'a> {
    /// Views `bytes` (even length, any alignment).
    pub const fn new(bytes: &'a [u8]) -> Result<Self, ViewError> {
        if !bytes.len().is_multiple_of(2) {
            return Err(ViewError::Length {
                found: bytes.len(),
                element: 2,
            });
        }
        Ok(U16s(bytes))
    }

    /// Views the whole `u16`s of `bytes`, ignoring a trailing odd byte (for sections whose
    /// length a validator has already checked).
    pub const fn truncating(bytes: &'a [u8]) -> Self {
        let whole = bytes.len() - bytes.len() % 2;
        U16s(bytes.split_at(whole).0)
    }

    /// Number of `u16`s.
    pub const fn len(&self) -> usize {
        self.0.len() / 2
    }

    /// True when empty.
    pub const fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// Element `i`; 0 past the end (kernels check lengths before reading).
    #[inline(always)]
    pub fn get(&self, i: usize) -> u16 {
        match i.checked_mul(2).and_then(|o| self.0.get(o..o + 2)) {
            Some(b) => u16::from_le_bytes([b[0], b[1]]),
            None => 0,
        }
    }

    /// The elements in order.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = u16> + 'a {
        self.0
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
    }

    /// The underlying bytes.
    pub const fn as_bytes(&self) -> &'a [u8] {
        self.0
    }
}

/// Little-endian bytes of `values` (host side: blob writer, tests), for [`I32s::new`].
#[cfg(feature = "std")]
pub fn i32_le_bytes(values: &[i32]) -> std::vec::Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Little-endian bytes of `values` (host side: blob writer, tests), for [`I64s::new`].
#[cfg(feature = "std")]
pub fn i64_le_bytes(values: &[i64]) -> std::vec::Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Little-endian bytes of `values` (host side: blob writer, tests), for [`U16s::new`].
#[cfg(feature = "std")]
pub fn u16_le_bytes(values: &[u16]) -> std::vec::Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

#[cfg(test)]
mod tests {
    /// [`super::PreparedRescale`] equals [`super::multiply_by_quantized_multiplier`] on every
    /// valid shift, the extreme and random multipliers, and extreme and random inputs.
    #[test]
    fn prepared_rescale_is_bit_exact() {
        use super::{multiply_by_quantized_multiplier, PreparedRescale, Rescale};
        let mut rng = crate::rng::Rng::new(0x5eed_1234);
        let mut xs = std::vec![
            0,
            1,
            -1,
            2,
            -2,
            i32::MAX,
            i32::MIN,
            i32::MAX - 1,
            i32::MIN + 1
        ];
        for e in 0..31 {
            for d in [-1i64, 0, 1] {
                for sign in [1i64, -1] {
                    let v = sign * ((1i64 << e) + d);
                    xs.push(v.clamp(i32::MIN as i64, i32::MAX as i64) as i32);
                }
            }
        }
        for _ in 0..2000 {
            xs.push(rng.next_u32() as i32);
            xs.push((rng.next_u32() as i32) >> (rng.next_u32() % 31));
        }
        let mut ms = std::vec![0, 1 << 30, (1 << 30) + 1, i32::MAX, i32::MAX - 1];
        for _ in 0..40 {
            ms.push((1 << 30) + (rng.next_u32() >> 2) as i32);
        }
        for shift in super::SHIFT_MIN..=super::SHIFT_MAX {
            for &m in &ms {
                let p = PreparedRescale::new(Rescale::new(m, shift)).unwrap();
                for &x in &xs {
                    assert_eq!(
                        p.apply(x),
                        multiply_by_quantized_multiplier(x, m, shift),
                        "x {x} m {m} shift {shift}"
                    );
                }
            }
        }
        assert_eq!(PreparedRescale::new(Rescale::new(1 << 29, 0)), None);
        assert_eq!(PreparedRescale::new(Rescale::new(1 << 30, 31)), None);
        assert_eq!(PreparedRescale::new(Rescale::new(-(1 << 30), 0)), None);
    }

    use super::*;

    #[test]
    fn srdhm_hand_cases() {
        // The one overflow: (-1) * (-1) in Q31 is +1, which saturates.
        assert_eq!(
            saturating_rounding_doubling_high_mul(i32::MIN, i32::MIN),
            i32::MAX
        );
        // -1 * x = -x exactly (2^31 * x / 2^31).
        assert_eq!(
            saturating_rounding_doubling_high_mul(i32::MIN, 12345),
            -12345
        );
        assert_eq!(
            saturating_rounding_doubling_high_mul(i32::MAX, i32::MAX),
            i32::MAX - 1
        );
        // 0.5 * 2^30 = 2^29
        assert_eq!(
            saturating_rounding_doubling_high_mul(1 << 30, 1 << 30),
            1 << 29
        );
        // x * 0.5: ties go up (towards +inf), for both signs.
        assert_eq!(saturating_rounding_doubling_high_mul(1, 1 << 30), 1); // 0.5 -> 1
        assert_eq!(saturating_rounding_doubling_high_mul(-1, 1 << 30), 0); // -0.5 -> 0
        assert_eq!(saturating_rounding_doubling_high_mul(3, 1 << 30), 2); // 1.5 -> 2
        assert_eq!(saturating_rounding_doubling_high_mul(-3, 1 << 30), -1); // -1.5 -> -1
        assert_eq!(saturating_rounding_doubling_high_mul(-5, 1 << 30), -2); // -2.5 -> -2
                                                                            // non-ties round to nearest: -7 * 0.75 = -5.25 -> -5, 7 * 0.75 = 5.25 -> 5
        assert_eq!(saturating_rounding_doubling_high_mul(-7, 3 << 29), -5);
        assert_eq!(saturating_rounding_doubling_high_mul(7, 3 << 29), 5);
        assert_eq!(saturating_rounding_doubling_high_mul(-9, 3 << 29), -7); // -6.75
    }

    #[test]
    fn rdbpot_hand_cases() {
        assert_eq!(rounding_divide_by_pot(5, 0), 5);
        assert_eq!(rounding_divide_by_pot(3, 1), 2); // 1.5 -> 2
        assert_eq!(rounding_divide_by_pot(-3, 1), -2); // -1.5 -> -2 (away from zero)
        assert_eq!(rounding_divide_by_pot(-5, 2), -1); // -1.25 -> -1
        assert_eq!(rounding_divide_by_pot(-6, 2), -2); // -1.5 -> -2
        assert_eq!(rounding_divide_by_pot(-7, 2), -2); // -1.75 -> -2
        assert_eq!(rounding_divide_by_pot(6, 2), 2); // 1.5 -> 2
        assert_eq!(rounding_divide_by_pot(5, 2), 1); // 1.25 -> 1
        assert_eq!(rounding_divide_by_pot(i32::MIN, 31), -1);
        assert_eq!(rounding_divide_by_pot(i32::MAX, 31), 1);
        assert_eq!(rounding_divide_by_pot(1 << 30, 31), 1); // 0.5 -> 1
        assert_eq!(rounding_divide_by_pot(-(1 << 30), 31), -1); // -0.5 -> -1
        assert_eq!(rounding_divide_by_pot((1 << 30) - 1, 31), 0);
    }

    #[test]
    fn mbqm_hand_cases() {
        // 100 * 0.5 * 2^-1 = 25
        assert_eq!(multiply_by_quantized_multiplier(100, 1 << 30, -1), 25);
        // double rounding: 3 * 0.5 = 1.5 -> 2, then 2 / 2 = 1 (exact 0.75 -> 1)
        assert_eq!(multiply_by_quantized_multiplier(3, 1 << 30, -1), 1);
        // -5 * 0.5 = -2.5 -> -2 (SRDHM tie up), no right shift
        assert_eq!(multiply_by_quantized_multiplier(-5, 1 << 30, 0), -2);
        // -5 * 0.25 via shift: SRDHM(-5, 2^30) = -2, RDBPOT(-2, 1) = -1
        assert_eq!(multiply_by_quantized_multiplier(-5, 1 << 30, -1), -1);
        // left shift: 7 * 0.75 * 2^2 = 21
        assert_eq!(multiply_by_quantized_multiplier(7, 3 << 29, 2), 21);
        // negative multiplier
        assert_eq!(multiply_by_quantized_multiplier(8, -(1 << 30), 0), -4);
        // zero multiplier
        assert_eq!(multiply_by_quantized_multiplier(123456, 0, 0), 0);
        // out-of-range shifts do not panic
        let _ = multiply_by_quantized_multiplier(i32::MAX, i32::MAX, 40);
        let _ = multiply_by_quantized_multiplier(i32::MIN, i32::MAX, -40);
    }

    #[test]
    fn quantize_multiplier_cases() {
        assert_eq!(quantize_multiplier(0.0), (0, 0));
        assert_eq!(quantize_multiplier(0.5), (1 << 30, 0));
        assert_eq!(quantize_multiplier(1.0), (1 << 30, 1));
        assert_eq!(quantize_multiplier(0.75), (3 << 29, 0));
        assert_eq!(quantize_multiplier(0.3), (1288490189, -1));
        assert_eq!(quantize_multiplier(-0.5), (-(1 << 30), 0));
        // rounds up to 2^31: halved, shift incremented
        assert_eq!(quantize_multiplier(1.0 - 1e-12), (1 << 30, 1));
        // below 2^-32: flushed to zero
        assert_eq!(quantize_multiplier(1e-12), (0, 0));
        assert_eq!(quantize_multiplier(f64::NAN), (0, 0));
        // round trip is accurate to 2^-31 relative
        for &r in &[1e-6, 0.001, 0.0123, 0.9, 1.7, 123.4] {
            let q = Rescale::from_real(r);
            assert!(q.multiplier >= 1 << 30, "{r}");
            assert!((q.to_real() - r).abs() <= r * 1e-9, "{r}: {}", q.to_real());
            assert_eq!(Rescale::from_q31(q.q31(), q.shift), q);
        }
    }

    #[test]
    fn mbqm_matches_real_product() {
        // Against an exact rational computation: |result - x * M| <= 1 when the double
        // rounding is accounted for (each step rounds by at most 1/2).
        let mut rng = crate::rng::Rng::new(0x1234_5678);
        let mut next = || rng.next_u32();
        for _ in 0..10_000 {
            let x = next() as i32 >> (next() % 16);
            let m = ((next() >> 1) | (1 << 30)) as i32;
            let shift = -((next() % 20) as i32);
            let exact = x as f64 * m as f64 / (1u64 << 31) as f64 * libm::ldexp(1.0, shift);
            let got = multiply_by_quantized_multiplier(x, m, shift);
            assert!((got as f64 - exact).abs() <= 1.0, "{x} {m} {shift}");
        }
    }

    #[test]
    fn views() {
        let bytes = i32_le_bytes(&[1, -2, i32::MIN]);
        // unaligned: offset by one byte
        let mut shifted = std::vec![0u8];
        shifted.extend_from_slice(&bytes);
        let v = I32s::new(&shifted[1..]).unwrap();
        assert_eq!(v.len(), 3);
        assert_eq!(v.get(1), -2);
        assert_eq!(v.get(2), i32::MIN);
        assert_eq!(v.try_get(3), None);
        assert_eq!(v.get(usize::MAX), 0);
        assert_eq!(
            v.iter().collect::<std::vec::Vec<_>>(),
            std::vec![1, -2, i32::MIN]
        );
        assert_eq!(
            I32s::new(&bytes[..5]),
            Err(ViewError::Length {
                found: 5,
                element: 4
            })
        );
        let t = u16_le_bytes(&[7, 65535]);
        let u = U16s::new(&t).unwrap();
        assert_eq!((u.len(), u.get(0), u.get(1), u.get(2)), (2, 7, 65535, 0));
        assert!(U16s::new(&t[..3]).is_err());
    }

    #[test]
    fn parameter_rules() {
        assert!(Rescale::new(0, 0).is_valid());
        assert!(Rescale::new(MULTIPLIER_MIN, SHIFT_MIN).is_valid());
        assert!(Rescale::new(i32::MAX, SHIFT_MAX).is_valid());
        assert!(!Rescale::new(MULTIPLIER_MIN - 1, 0).is_valid());
        assert!(!Rescale::new(-1, 0).multiplier_is_valid());
        assert!(!Rescale::new(i32::MIN, 0).is_valid());
        assert!(!Rescale::new(MULTIPLIER_MIN, SHIFT_MAX + 1).shift_is_valid());
        assert!(!Rescale::new(MULTIPLIER_MIN, SHIFT_MIN - 1).is_valid());
        // what the quantizer produces is always valid
        for r in [1e-9, 0.3, 1.0, 7.5e8] {
            assert!(Rescale::from_real(r).is_valid(), "{r}");
        }
        assert!(zero_point_is_valid(-128) && zero_point_is_valid(127));
        assert!(!zero_point_is_valid(128) && !zero_point_is_valid(-129));
        assert!(!zero_point_is_valid(65408));
        for ok in [SCALE_MIN, 0.004, 1.0, SCALE_MAX] {
            assert!(scale_is_valid(ok), "{ok}");
        }
        for bad in [0.0, -0.1, f32::NAN, f32::INFINITY, 3.4e38, 2.0e6, 1e-13] {
            assert!(!scale_is_valid(bad), "{bad}");
        }
        // the largest scale keeps a dequantized value times a large factor finite
        assert!((SCALE_MAX * 255.0 * 150.0 * 150.0).is_finite());
    }

    #[test]
    fn quant_params() {
        let q = QuantParams::from_range(-1.0, 3.0);
        assert!((q.scale - 4.0 / 255.0).abs() < 1e-7);
        assert_eq!(q.zero_point, -64);
        assert_eq!(q.quantize(0.0), -64);
        assert_eq!(q.quantize(100.0), 127);
        assert!((q.dequantize(q.quantize(1.5)) - 1.5).abs() <= q.scale / 2.0);
    }
}
