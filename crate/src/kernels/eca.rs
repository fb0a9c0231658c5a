//! The int8 ECA recipe: its limits and table constants, the scalars a blob stores
//! ([`EcaScalars`]) and the node's parameters with the recipe's four steps ([`EcaParams`]).
//! The host quantizer that derives them from float weights ([`EcaQuant`](crate::quant::EcaQuant))
//! lives in [`crate::quant`].

use super::error::{check_len, check_rescale, check_zero_point, Buffer, KernelError, RescaleOf};
use crate::graph::Shape;
use crate::quant::{Rescale, U16s};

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
///    [`eca_sigmoid_table`](crate::quant::eca_sigmoid_table)).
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
