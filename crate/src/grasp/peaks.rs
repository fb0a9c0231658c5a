//! Peak finding with the semantics of scikit-image 0.26 `feature.peak_local_max(image,
//! min_distance, threshold_abs, exclude_border, num_peaks)` (no labels, no footprint,
//! `p_norm = inf`):
//!
//! 1. candidates: `image == maximum_filter(image, size=2 d + 1, mode='nearest')` (the window
//!    is clamped at the borders), unless *every* pixel equals its window maximum (a "trivial"
//!    image: no peaks at all); and `image > threshold_abs` (compared in f32, as NumPy compares
//!    a float32 array with a Python float); and outside an `exclude_border` wide border. With
//!    `d = 0` (or a one-pixel image) candidates are just `image > threshold_abs`;
//! 2. candidates sorted by decreasing value, ties in row-major order (`argsort(-v,
//!    kind="stable")` over `np.nonzero`);
//! 3. greedy spacing (`ensure_spacing`): a candidate is accepted unless an accepted one lies at
//!    Chebyshev distance `< d`; stop after `num_peaks`.
//!
//! The implementation needs no candidate list: after each acceptance it clears the
//! candidates within distance `< d` (which the reference would reject whenever it reached
//! them), so each step's best remaining candidate is the next accepted peak.

use super::{check_finite, check_len, map_len, DecodeError, MapKind};

/// Peak-finding parameters ([`super::DecodeConfig::peak_params`] gives the reference's).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct PeakParams {
    /// Window half-size and minimum (Chebyshev) spacing of peaks.
    pub min_distance: usize,
    /// Peaks are strictly above this.
    pub threshold_abs: f32,
    /// Border width (pixels) without peaks.
    pub exclude_border: usize,
    /// Most peaks to return (also capped by the output capacity).
    pub num_peaks: usize,
}

impl Default for PeakParams {
    fn default() -> Self {
        super::DecodeConfig::DEFAULT.peak_params()
    }
}

/// Finds peaks of `a` (`h x w`, finite), overwriting `a` with the candidate map (non-candidates
/// become -inf) and using `s` (`h * w`) as the row-maximum scratch. Returns `(row, col,
/// value)`, best first.
pub(crate) fn find_peaks_in_place<const N: usize>(
    a: &mut [f32],
    s: &mut [f32],
    h: usize,
    w: usize,
    p: &PeakParams,
) -> heapless::Vec<(u16, u16, f32), N> {
    let mut out = heapless::Vec::new();
    let limit = p.num_peaks.min(N);
    if limit == 0 {
        return out;
    }
    let d = p.min_distance;
    let thr = p.threshold_abs;
    let eb = p.exclude_border;
    let in_border = |r: usize, c: usize| {
        r >= eb && r.saturating_add(eb) < h && c >= eb && c.saturating_add(eb) < w
    };
    // `label[-eb:] = 0` zeroes rows h-eb.. ; so a candidate needs r < h - eb, i.e. r + eb < h.

    if d == 0 || h * w == 1 {
        for r in 0..h {
            for c in 0..w {
                let v = &mut a[r * w + c];
                if !(*v > thr && in_border(r, c)) {
                    *v = f32::NEG_INFINITY;
                }
            }
        }
    } else {
        // Row maxima over the clamped window [c - d, c + d].
        for r in 0..h {
            let row = &a[r * w..(r + 1) * w];
            let srow = &mut s[r * w..(r + 1) * w];
            for (c, out) in srow.iter_mut().enumerate() {
                let lo = c.saturating_sub(d);
                let hi = c.saturating_add(d).min(w - 1);
                let mut m = row[lo];
                for &v in &row[lo + 1..=hi] {
                    if v > m {
                        m = v;
                    }
                }
                *out = m;
            }
        }
        // Column maxima of the row maxima = the window maximum; mark candidates in place.
        let mut trivial = true;
        for r in 0..h {
            let lo = r.saturating_sub(d);
            let hi = r.saturating_add(d).min(h - 1);
            for c in 0..w {
                let mut m = s[lo * w + c];
                for rr in lo + 1..=hi {
                    let v = s[rr * w + c];
                    if v > m {
                        m = v;
                    }
                }
                let v = &mut a[r * w + c];
                let is_max = *v == m;
                trivial &= is_max;
                if !(is_max && *v > thr && in_border(r, c)) {
                    *v = f32::NEG_INFINITY;
                }
            }
        }
        if trivial {
            return out;
        }
    }

    // Greedy selection in (value desc, row-major) order.
    let reach = d.saturating_sub(1); // reject at Chebyshev distance < d
    while out.len() < limit {
        let mut best = f32::NEG_INFINITY;
        let mut at = usize::MAX;
        for (i, &v) in a.iter().enumerate() {
            if v > best {
                best = v;
                at = i;
            }
        }
        if at == usize::MAX {
            break;
        }
        let (r, c) = (at / w, at % w);
        // h, w <= 65535 (checked by the callers).
        let _ = out.push((r as u16, c as u16, best));
        for rr in r.saturating_sub(reach)..=r.saturating_add(reach).min(h - 1) {
            for cc in c.saturating_sub(reach)..=c.saturating_add(reach).min(w - 1) {
                a[rr * w + cc] = f32::NEG_INFINITY;
            }
        }
    }
    out
}

/// `skimage.feature.peak_local_max` on an `h x w` float32 map (row-major): at most
/// `min(N, params.num_peaks)` peaks as `(row, col)`, highest first (see the module docs).
///
/// `scratch` needs `2 * h * w` elements. The image must be finite.
///
/// ```
/// use eca_grasp::grasp::{peak_local_max, PeakParams};
/// let (h, w) = (50, 50);
/// let mut img = [0f32; 2500];
/// img[25 * 50 + 22] = 1.0;
/// img[25 * 50 + 26] = 0.9; // within the 11 x 11 window of a higher value: not a local max
/// img[10 * 50 + 40] = 0.5; // a second, lower peak
/// let mut scratch = [0f32; 5000];
/// let p = PeakParams { min_distance: 5, exclude_border: 5, num_peaks: 10, ..PeakParams::default() };
/// let peaks = peak_local_max::<4>(&img, h, w, &p, &mut scratch)?;
/// assert_eq!(&peaks[..], &[(25, 22), (10, 40)]);
/// # Ok::<(), eca_grasp::grasp::DecodeError>(())
/// ```
pub fn peak_local_max<const N: usize>(
    image: &[f32],
    h: usize,
    w: usize,
    params: &PeakParams,
    scratch: &mut [f32],
) -> Result<heapless::Vec<(u16, u16), N>, DecodeError> {
    let n = map_len(h, w)?;
    check_len(MapKind::Input, image.len(), n)?;
    check_finite(MapKind::Input, image)?;
    let need = n.checked_mul(2).ok_or(DecodeError::MapTooLarge { h, w })?;
    if scratch.len() < need {
        return Err(DecodeError::ScratchTooSmall {
            need,
            have: scratch.len(),
        });
    }
    let (a, rest) = scratch.split_at_mut(n);
    a.copy_from_slice(image);
    let found = find_peaks_in_place::<N>(a, &mut rest[..n], h, w, params);
    Ok(found.iter().map(|&(r, c, _)| (r, c)).collect())
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use std::vec;
    use std::vec::Vec;

    fn run<const N: usize>(img: &[f32], h: usize, w: usize, p: &PeakParams) -> Vec<(u16, u16)> {
        let mut s = vec![0f32; 2 * h * w];
        peak_local_max::<N>(img, h, w, p, &mut s).unwrap().to_vec()
    }

    const P: PeakParams = PeakParams {
        min_distance: 3,
        threshold_abs: 0.2,
        exclude_border: 3,
        num_peaks: 100,
    };

    #[test]
    fn border_threshold_and_order() {
        let (h, w) = (20, 20);
        let mut img = vec![0f32; h * w];
        img[2 * w + 10] = 5.0; // inside the 3-pixel border: excluded
        img[10 * w + 10] = 0.2; // not strictly above the threshold
        img[5 * w + 5] = 0.7;
        img[14 * w + 15] = 0.9;
        img[16 * w + 16] = 0.8; // last allowed row/col is 16 (20 - 3 - 1)
        img[17 * w + 5] = 3.0; // row 17 is in the border
        let got = run::<8>(&img, h, w, &P);
        // (14,15) and (16,16) are 2 apart: (16,16) is below (14,15)'s window max? No: the
        // window of (16,16) (rows 13..19) contains (14,15)=0.9 > 0.8, so it is not a maximum.
        assert_eq!(got, vec![(14, 15), (5, 5)]);
        // The 5.0 in the border still masks its neighbourhood (window max), like skimage.
        let mut img2 = vec![0f32; h * w];
        img2[2 * w + 10] = 5.0;
        img2[4 * w + 10] = 1.0;
        assert!(run::<8>(&img2, h, w, &P).is_empty());
    }

    #[test]
    fn plateau_ties_and_spacing() {
        // A plateau of equal values: every pixel is a window maximum; the first in row-major
        // order is accepted and the rest within distance < d are rejected; a pixel exactly
        // d away (Chebyshev) survives.
        let (h, w) = (30, 30);
        let mut img = vec![0f32; h * w];
        for c in 8..=14 {
            img[10 * w + c] = 1.0;
        }
        let p = PeakParams {
            min_distance: 3,
            exclude_border: 0,
            ..P
        };
        assert_eq!(run::<8>(&img, h, w, &p), vec![(10, 8), (10, 11), (10, 14)]);
        // num_peaks caps the output, so does N.
        assert_eq!(
            run::<8>(&img, h, w, &PeakParams { num_peaks: 2, ..p }),
            vec![(10, 8), (10, 11)]
        );
        assert_eq!(run::<1>(&img, h, w, &p), vec![(10, 8)]);
        // Equal separate peaks come in row-major order.
        let mut img = vec![0f32; h * w];
        img[20 * w + 5] = 1.0;
        img[5 * w + 20] = 1.0;
        assert_eq!(run::<8>(&img, h, w, &p), vec![(5, 20), (20, 5)]);
    }

    #[test]
    fn trivial_image_and_min_distance_zero() {
        let (h, w) = (12, 12);
        let img = vec![0.5f32; h * w];
        assert!(run::<8>(&img, h, w, &P).is_empty());
        // d = 0: plain thresholding, everything above the threshold, row-major for ties.
        let p = PeakParams {
            min_distance: 0,
            exclude_border: 0,
            num_peaks: 3,
            ..P
        };
        assert_eq!(run::<8>(&img, h, w, &p), vec![(0, 0), (0, 1), (0, 2)]);
    }

    #[test]
    fn errors() {
        let img = [0f32; 16];
        let mut s = [0f32; 31];
        assert!(matches!(
            peak_local_max::<1>(&img, 4, 4, &P, &mut s),
            Err(DecodeError::ScratchTooSmall { need: 32, have: 31 })
        ));
        let mut s = [0f32; 32];
        assert!(peak_local_max::<1>(&img, 4, 5, &P, &mut s).is_err());
        let mut bad = img;
        bad[3] = f32::INFINITY;
        assert!(matches!(
            peak_local_max::<1>(&bad, 4, 4, &P, &mut s),
            Err(DecodeError::NonFinite { index: 3, .. })
        ));
    }
}
