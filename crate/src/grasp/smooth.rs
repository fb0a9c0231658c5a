//! Gaussian smoothing with the semantics of `scipy.ndimage.gaussian_filter` as
//! `skimage.filters.gaussian(img, sigma, preserve_range=True)` calls it on a float32 map.
//!
//! What the reference does, and what this module reproduces:
//!
//! - the 1-D kernel is `exp(-0.5 / sigma^2 * x^2)` for `x` in `-r..=r`, `r = int(truncate *
//!   sigma + 0.5)`, normalised by its (NumPy pairwise) sum, all in float64;
//! - the filter is separable: a pass along axis 0 (down the columns), then along axis 1;
//!   each pass accumulates in float64 and **rounds its output to float32** (scipy writes the
//!   float32 output array between the passes);
//! - borders are `mode='nearest'` (edge values repeated), i.e. clamped indices;
//! - the kernel is symmetric, so scipy's symmetric branch is used: `acc = x[0] * w[0]`, then
//!   `acc += (x[-k] + x[k]) * w[k]` for `k = r, r - 1, .., 1`.
//!
//! [`Precision::F64`] follows this exactly. [`Precision::F32`] does the same arithmetic in f32
//! (for cores without a double-precision FPU); its results differ by a few f32 ulps.

use super::{DecodeError, MapSource};

/// Largest kernel radius supported (`int(4 * sigma + 0.5)`: sigma up to about 7.9).
pub const MAX_RADIUS: usize = 32;

/// Accumulation precision of the Gaussian smoothing.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Precision {
    /// float64 accumulation, float32 rounding after each pass: scipy's arithmetic, bit-exact
    /// with the reference up to the last-ulp differences of `exp` between libm and NumPy.
    #[default]
    F64,
    /// float32 accumulation throughout (faster on single-precision FPUs such as the
    /// Cortex-M4F); within a few float32 ulps of [`Precision::F64`].
    F32,
}

/// The radius scipy's `gaussian_filter` gives a kernel of `sigma` truncated at `truncate`
/// standard deviations: `int(truncate * sigma + 0.5)`, 0 for "no smoothing" (a sigma of at
/// most 1e-15, an axis scipy skips); `None` for a negative or NaN sigma, a negative or
/// non-finite truncation, or a radius over [`MAX_RADIUS`]. [`GaussKernel::new`] and the
/// streaming decoder's ring sizes both use it.
pub(crate) const fn scipy_radius(sigma: f64, truncate: f64) -> Option<usize> {
    if sigma.is_nan() || sigma < 0.0 || !truncate.is_finite() || truncate < 0.0 {
        return None;
    }
    if sigma <= 1e-15 {
        return Some(0);
    }
    let rf = truncate * sigma + 0.5;
    if rf.is_nan() || rf >= (MAX_RADIUS + 1) as f64 {
        return None;
    }
    Some(rf as usize) // Python int(): truncation of a positive value
}

/// A normalised, symmetric 1-D Gaussian kernel (the half `w[0..=radius]`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GaussKernel {
    radius: usize,
    w64: [f64; MAX_RADIUS + 1],
    w32: [f32; MAX_RADIUS + 1],
}

pub use crate::pairwise::numpy_pairwise_sum;

impl GaussKernel {
    /// The kernel scipy builds for `sigma` and `truncate` (radius `int(truncate * sigma +
    /// 0.5)`). A sigma of at most 1e-15 means "no smoothing" (scipy skips such axes): the
    /// kernel is then the identity.
    pub fn new(sigma: f64, truncate: f64) -> Result<Self, DecodeError> {
        let bad = DecodeError::BadSigma {
            sigma,
            truncate,
            max_radius: MAX_RADIUS,
        };
        let Some(radius) = scipy_radius(sigma, truncate) else {
            return Err(bad);
        };
        let mut k = GaussKernel {
            radius: 0,
            w64: [0.0; MAX_RADIUS + 1],
            w32: [0.0; MAX_RADIUS + 1],
        };
        if radius == 0 {
            k.w64[0] = 1.0;
            k.w32[0] = 1.0;
            return Ok(k);
        }
        let n = 2 * radius + 1;
        let mut phi = [0f64; 2 * MAX_RADIUS + 1];
        let c = -0.5 / (sigma * sigma);
        for (i, p) in phi[..n].iter_mut().enumerate() {
            let x = i as f64 - radius as f64;
            *p = libm::exp(c * (x * x));
        }
        let sum = numpy_pairwise_sum(&phi[..n]);
        for j in 0..=radius {
            // phi is exactly symmetric (x^2 is), so the half kernel is phi[radius + j].
            k.w64[j] = phi[radius + j] / sum;
            k.w32[j] = k.w64[j] as f32;
        }
        k.radius = radius;
        Ok(k)
    }

    /// Kernel radius.
    pub const fn radius(&self) -> usize {
        self.radius
    }

    /// The half kernel `w[0..=radius]` (`w[k]` weighs offsets `-k` and `+k`).
    pub fn weights(&self) -> &[f64] {
        &self.w64[..=self.radius]
    }

    /// One output sample of a 1-D pass: `get(d)` returns the input at offset `d` from the
    /// centre (already clamped by the caller).
    #[inline(always)]
    fn apply(&self, prec: Precision, get: impl Fn(isize) -> f32) -> f32 {
        let r = self.radius as isize;
        match prec {
            Precision::F64 => {
                let mut acc = get(0) as f64 * self.w64[0];
                let mut k = r;
                while k > 0 {
                    acc += (get(-k) as f64 + get(k) as f64) * self.w64[k as usize];
                    k -= 1;
                }
                acc as f32
            }
            Precision::F32 => {
                let mut acc = get(0) * self.w32[0];
                let mut k = r;
                while k > 0 {
                    acc += (get(-k) + get(k)) * self.w32[k as usize];
                    k -= 1;
                }
                acc
            }
        }
    }
}

#[inline(always)]
fn clamp(i: isize, n: usize) -> usize {
    if i < 0 {
        0
    } else if i as usize >= n {
        n - 1
    } else {
        i as usize
    }
}

/// The axis-0 pass at `(r, c)`: the float32 value scipy stores in its intermediate array.
#[inline(always)]
fn vertical<S: MapSource>(
    src: &S,
    h: usize,
    w: usize,
    k: &GaussKernel,
    p: Precision,
    r: usize,
    c: usize,
) -> f32 {
    let r = r as isize;
    k.apply(p, |d| src.at(clamp(r + d, h), c, w))
}

/// Full-map smoothing of `src` into `out` (`h * w`), one row at a time: the axis-0 pass of
/// row `r` into `row` (at least `w` elements), then the axis-1 pass of that row into row `r`
/// of `out`. Every output element is computed exactly as with a full intermediate map (the
/// same `vertical` values, the same axis-1 sums), so the result is bit-identical to it.
pub(crate) fn smooth_map<S: MapSource>(
    src: &S,
    h: usize,
    w: usize,
    k: &GaussKernel,
    p: Precision,
    out: &mut [f32],
    row: &mut [f32],
) {
    for (r, orow) in out[..h * w].chunks_exact_mut(w).enumerate() {
        smooth_row(src, h, w, k, p, r, row, orow);
    }
}

/// Row `r` of [`smooth_map`]'s output into `out` (`w` elements), with `row` (at least `w`
/// elements) holding the axis-0 pass of that row: the same arithmetic, value for value.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(crate) fn smooth_row<S: MapSource>(
    src: &S,
    h: usize,
    w: usize,
    k: &GaussKernel,
    p: Precision,
    r: usize,
    row: &mut [f32],
    out: &mut [f32],
) {
    let row = &mut row[..w];
    for (c, v) in row.iter_mut().enumerate() {
        *v = vertical(src, h, w, k, p, r, c);
    }
    let row = &*row;
    for (c, o) in out[..w].iter_mut().enumerate() {
        let ci = c as isize;
        *o = k.apply(p, |d| row[clamp(ci + d, w)]);
    }
}

/// [`smooth_row`] reading the source a row at a time: `row_of(i)` is source row `i` (at
/// least `w` elements, read through `val`). Each output value comes from the same f32 inputs
/// with the same operations in the same order as [`smooth_row`]'s (per column: centre tap,
/// then the tap pairs from the outermost in), so the result is bit-identical; only the loop
/// order differs (taps outside, columns inside, in chunks of [`CHUNK`] columns), which saves
/// the per-tap row lookup of a ring.
#[allow(clippy::too_many_arguments)]
pub(crate) fn smooth_row_by_rows<'s, T: Copy + 's>(
    row_of: impl Fn(usize) -> &'s [T],
    val: impl Fn(T) -> f32,
    h: usize,
    w: usize,
    k: &GaussKernel,
    p: Precision,
    r: usize,
    row: &mut [f32],
    out: &mut [f32],
) {
    let row = &mut row[..w];
    let rad = k.radius as isize;
    let ri = r as isize;
    let mut c0 = 0;
    while c0 < w {
        let n = CHUNK.min(w - c0);
        let centre = &row_of(r)[c0..c0 + n];
        match p {
            Precision::F64 => {
                let mut acc = [0f64; CHUNK];
                for (a, &x) in acc.iter_mut().zip(centre) {
                    *a = val(x) as f64 * k.w64[0];
                }
                let mut t = rad;
                while t > 0 {
                    let lo = &row_of(clamp(ri - t, h))[c0..c0 + n];
                    let hi = &row_of(clamp(ri + t, h))[c0..c0 + n];
                    let wt = k.w64[t as usize];
                    for ((a, &x), &y) in acc.iter_mut().zip(lo).zip(hi) {
                        *a += (val(x) as f64 + val(y) as f64) * wt;
                    }
                    t -= 1;
                }
                for (o, &a) in row[c0..c0 + n].iter_mut().zip(&acc) {
                    *o = a as f32;
                }
            }
            Precision::F32 => {
                let mut acc = [0f32; CHUNK];
                for (a, &x) in acc.iter_mut().zip(centre) {
                    *a = val(x) * k.w32[0];
                }
                let mut t = rad;
                while t > 0 {
                    let lo = &row_of(clamp(ri - t, h))[c0..c0 + n];
                    let hi = &row_of(clamp(ri + t, h))[c0..c0 + n];
                    let wt = k.w32[t as usize];
                    for ((a, &x), &y) in acc.iter_mut().zip(lo).zip(hi) {
                        *a += (val(x) + val(y)) * wt;
                    }
                    t -= 1;
                }
                row[c0..c0 + n].copy_from_slice(&acc[..n]);
            }
        }
        c0 += n;
    }
    let row = &*row;
    let rad = k.radius;
    for (c, o) in out[..w].iter_mut().enumerate() {
        *o = if c >= rad && c + rad < w {
            // No clamping: the taps `c - rad ..= c + rad` as slices, the same sums in the
            // same order as `apply` (centre, then the pairs from the outermost in).
            let (left, right) = (&row[c - rad..c], &row[c + 1..=c + rad]);
            let taps = left.iter().zip(right.iter().rev());
            match p {
                Precision::F64 => {
                    let mut acc = row[c] as f64 * k.w64[0];
                    for ((&a, &b), &wt) in taps.zip(k.w64[1..=rad].iter().rev()) {
                        acc += (a as f64 + b as f64) * wt;
                    }
                    acc as f32
                }
                Precision::F32 => {
                    let mut acc = row[c] * k.w32[0];
                    for ((&a, &b), &wt) in taps.zip(k.w32[1..=rad].iter().rev()) {
                        acc += (a + b) * wt;
                    }
                    acc
                }
            }
        } else {
            let ci = c as isize;
            k.apply(p, |d| row[clamp(ci + d, w)])
        };
    }
}

/// Columns [`smooth_row_by_rows`] accumulates at a time (its f64 accumulators live on the
/// stack: 256 bytes).
const CHUNK: usize = 32;

/// The smoothed value at one pixel, bit-identical to `smooth_map(..)[r * w + c]` (same passes,
/// same rounding), computed from a `(2 radius + 1)^2` neighbourhood only.
pub(crate) fn smooth_at<S: MapSource>(
    src: &S,
    h: usize,
    w: usize,
    k: &GaussKernel,
    p: Precision,
    r: usize,
    c: usize,
) -> f32 {
    let rad = k.radius as isize;
    let mut line = [0f32; 2 * MAX_RADIUS + 1];
    for d in -rad..=rad {
        let cc = clamp(c as isize + d, w);
        line[(d + rad) as usize] = vertical(src, h, w, k, p, r, cc);
    }
    k.apply(p, |d| line[(d + rad) as usize])
}

/// Gaussian smoothing of an `h x w` float32 map (row-major) with scipy's
/// `gaussian_filter(img, sigma, mode='nearest', truncate=truncate)` semantics (see the module
/// docs). `tmp` holds the axis-0 pass of one row at a time and needs `w` elements (a longer
/// buffer is fine; only its first `w` elements are used).
///
/// ```
/// use eca_grasp::grasp::smooth::{gaussian_filter, Precision};
/// let mut img = [0f32; 9 * 9];
/// img[4 * 9 + 4] = 1.0;
/// let (mut out, mut tmp) = ([0f32; 81], [0f32; 9]);
/// gaussian_filter(&img, 9, 9, 1.0, 4.0, Precision::F64, &mut out, &mut tmp)?;
/// assert!((out.iter().sum::<f32>() - 1.0).abs() < 1e-6);
/// assert_eq!(out[4 * 9 + 3], out[4 * 9 + 5]); // symmetric kernel
/// assert!(out[4 * 9 + 4] > out[4 * 9 + 3]);
/// # Ok::<(), eca_grasp::grasp::DecodeError>(())
/// ```
#[allow(clippy::too_many_arguments)]
pub fn gaussian_filter(
    input: &[f32],
    h: usize,
    w: usize,
    sigma: f64,
    truncate: f64,
    precision: Precision,
    out: &mut [f32],
    tmp: &mut [f32],
) -> Result<(), DecodeError> {
    let n = super::map_len(h, w)?;
    super::check_len(super::MapKind::Input, input.len(), n)?;
    super::check_len(super::MapKind::Output, out.len(), n)?;
    if tmp.len() < w {
        return Err(DecodeError::ScratchTooSmall {
            need: w,
            have: tmp.len(),
        });
    }
    let k = GaussKernel::new(sigma, truncate)?;
    smooth_map(&super::F32Map(input), h, w, &k, precision, out, tmp);
    Ok(())
}

#[cfg(test)]
pub(super) mod tests {
    extern crate std;
    use super::*;
    use crate::grasp::tests::{random_map, Rng};
    use std::vec;
    use std::vec::Vec;

    /// The smoothing as it was before the one-row buffer: the axis-0 pass of the whole map
    /// into `tmp` (`h * w`), then the axis-1 pass. Kept verbatim (on an f32 map) as the
    /// reference the row-by-row version must match bit for bit.
    pub(in crate::grasp) fn old_smooth_map(
        src: &[f32],
        h: usize,
        w: usize,
        k: &GaussKernel,
        p: Precision,
        out: &mut [f32],
        tmp: &mut [f32],
    ) {
        for r in 0..h {
            for c in 0..w {
                let ri = r as isize;
                tmp[r * w + c] = k.apply(p, |d| src[clamp(ri + d, h) * w + c]);
            }
        }
        for r in 0..h {
            let row = &tmp[r * w..(r + 1) * w];
            for c in 0..w {
                let ci = c as isize;
                out[r * w + c] = k.apply(p, |d| row[clamp(ci + d, w)]);
            }
        }
    }

    #[test]
    fn row_buffer_matches_old_full_map_bit_for_bit() {
        let mut rng = Rng(0x5eed_0002);
        let sizes = [
            (1, 1),
            (1, 13),
            (13, 1),
            (3, 2),
            (8, 8),
            (17, 40),
            (40, 17),
            (57, 61),
        ];
        for &(h, w) in &sizes {
            for kind in 0..4 {
                let img = random_map(&mut rng, h, w, kind);
                for (sigma, truncate) in
                    [(0.0, 4.0), (0.6, 4.0), (1.0, 4.0), (2.0, 4.0), (3.3, 2.5)]
                {
                    let k = GaussKernel::new(sigma, truncate).unwrap();
                    for p in [Precision::F64, Precision::F32] {
                        let mut old = vec![0f32; h * w];
                        let mut tmp = vec![0f32; h * w];
                        old_smooth_map(&img, h, w, &k, p, &mut old, &mut tmp);
                        let mut new = vec![f32::NAN; h * w];
                        let mut row = vec![f32::NAN; w];
                        smooth_map(&super::super::F32Map(&img), h, w, &k, p, &mut new, &mut row);
                        let b = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                        assert_eq!(b(&new), b(&old), "{h}x{w} kind {kind} sigma {sigma} {p:?}");
                        let mut pub_out = vec![f32::NAN; h * w];
                        gaussian_filter(&img, h, w, sigma, truncate, p, &mut pub_out, &mut row)
                            .unwrap();
                        assert_eq!(b(&pub_out), b(&old));
                    }
                }
            }
        }
    }

    #[test]
    fn kernel_radius_and_normalisation() {
        let k2 = GaussKernel::new(2.0, 4.0).unwrap();
        assert_eq!(k2.radius(), 8);
        let k1 = GaussKernel::new(1.0, 4.0).unwrap();
        assert_eq!(k1.radius(), 4);
        let s: f64 = k2.weights()[0] + 2.0 * k2.weights()[1..].iter().sum::<f64>();
        assert!((s - 1.0).abs() < 1e-15, "sum {s}");
        // Values of scipy's _gaussian_kernel1d(1.0, 0, 4) (centre and edge), to 1e-15.
        assert!((k1.weights()[0] - 0.398_943_469_356_097_76).abs() < 1e-15);
        assert!((k1.weights()[4] - 0.000_133_830_624_614_741_75).abs() < 1e-15);
        assert!(GaussKernel::new(-1.0, 4.0).is_err());
        assert!(GaussKernel::new(f64::NAN, 4.0).is_err());
        assert!(GaussKernel::new(100.0, 4.0).is_err());
        assert_eq!(GaussKernel::new(0.0, 4.0).unwrap().radius(), 0);
    }

    #[test]
    fn point_equals_full_map() {
        let (h, w) = (23, 31);
        let mut img = [0f32; 23 * 31];
        for (i, v) in img.iter_mut().enumerate() {
            *v = libm::sinf(i as f32 * 0.37) * 3.0 + (i % 7) as f32;
        }
        for p in [Precision::F64, Precision::F32] {
            let k = GaussKernel::new(2.0, 4.0).unwrap();
            let mut out = [0f32; 23 * 31];
            let mut tmp = [0f32; 23 * 31];
            smooth_map(&super::super::F32Map(&img), h, w, &k, p, &mut out, &mut tmp);
            for r in 0..h {
                for c in 0..w {
                    let v = smooth_at(&super::super::F32Map(&img), h, w, &k, p, r, c);
                    assert_eq!(v.to_bits(), out[r * w + c].to_bits(), "({r},{c})");
                }
            }
        }
    }

    #[test]
    fn constant_map_stays_constant_and_nearest_border() {
        let img = [0.7f32; 5 * 4];
        let (mut out, mut tmp) = ([0f32; 20], [0f32; 20]);
        gaussian_filter(&img, 5, 4, 2.0, 4.0, Precision::F64, &mut out, &mut tmp).unwrap();
        for v in out {
            assert!((v - 0.7).abs() < 1e-6);
        }
        // Wrong sizes are errors, not panics.
        assert!(gaussian_filter(&img, 5, 5, 2.0, 4.0, Precision::F64, &mut out, &mut tmp).is_err());
        assert!(gaussian_filter(
            &img,
            5,
            4,
            2.0,
            4.0,
            Precision::F64,
            &mut out,
            &mut tmp[..3]
        )
        .is_err());
    }
}
