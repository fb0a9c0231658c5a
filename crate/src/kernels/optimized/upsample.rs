//! The optimized resampling rows: the bilinear upsampling without 64-bit division.
//!
//! The reference definition ([`crate::kernels::resample_row`]) computes each output value as
//! `floor((num + den / 2) / den)` with `num = wy0 (wx0 a + wx1 b) + wy1 (wx0 c + wx1 d)` in
//! `i64` (values shifted by 128 to `0..=255`, all weights non-negative). Here the column
//! weights are found once per output pixel (not per value) and, when `256 den` fits a `u32`
//! (every graph size: `den = (f h - 1)(f w - 1)` is below 2^24 up to 4096 x 4096 outputs),
//! the same sum and floor division run in `u32` (a hardware `UDIV` on Cortex-M); the integer
//! value is the same, so the bytes are. Larger geometries, and max-pooling, take the
//! reference's scalar row.

use crate::kernels::resample::source;
use crate::kernels::{resample_row, Resample, ResampleGeometry, Rows};

/// Largest `den` whose numerators (`<= 255 den`) plus `den / 2` fit a `u32`.
const U32_DEN_MAX: u64 = u32::MAX as u64 / 256;

/// Output row `oy` of the validated `g` from `input` (byte-identical to [`resample_row`]).
pub(super) fn row(g: &ResampleGeometry, input: &Rows<'_>, oy: usize, row: &mut [i8]) {
    let Resample::Upsample { .. } = g.op else {
        return resample_row(g, input, oy, row);
    };
    let (dy, dx) = ((g.output.h - 1).max(1), (g.output.w - 1).max(1));
    let den = dy as u64 * dx as u64;
    if den > U32_DEN_MAX {
        return resample_row(g, input, oy, row);
    }
    let den = den as u32;
    let half = den / 2;
    let (c, n_y, n_x) = (g.input.c, g.input.h, g.input.w);
    let (iy, ry) = source(oy, n_y, g.output.h);
    let iy1 = if iy + 1 < n_y { iy + 1 } else { iy };
    let (r0, r1) = (input.row(iy), input.row(iy1));
    let (wy0, wy1) = ((dy - ry) as u32, ry as u32);
    // Shifted to 0..=255 (the reference's `+ 128`): every product is non-negative.
    let u = |v: i8| (v as u8 ^ 0x80) as u32;
    for (ox, px) in row.chunks_exact_mut(c).enumerate() {
        let (ix, rx) = source(ox, n_x, g.output.w);
        let ix1 = if ix + 1 < n_x { ix + 1 } else { ix };
        let (wx0, wx1) = ((dx - rx) as u32, rx as u32);
        let (a, b) = (&r0[ix * c..][..c], &r0[ix1 * c..][..c]);
        let (cc, d) = (&r1[ix * c..][..c], &r1[ix1 * c..][..c]);
        for ch in 0..c {
            let top = wx0 * u(a[ch]) + wx1 * u(b[ch]);
            let bottom = wx0 * u(cc[ch]) + wx1 * u(d[ch]);
            let num = wy0 * top + wy1 * bottom;
            px[ch] = ((num + half) / den) as u8 as i8 ^ i8::MIN;
        }
    }
}
