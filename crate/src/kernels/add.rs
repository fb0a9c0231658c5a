//! The element-wise addition recipe (TFLite's ADD): [`AddParams`] and its input left shift
//! [`ADD_LEFT_SHIFT`]. The host quantizer that derives it from float scales,
//! [`AddParams::from_quant`], lives in [`crate::quant`].

use super::error::{check_rescale, check_zero_point, Buffer, KernelError, RescaleOf};
use super::stage::OutputStage;
use crate::quant::Rescale;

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
