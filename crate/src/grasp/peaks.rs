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
//! them), so each step's best remaining candidate is the next accepted peak. The window
//! maximum is separable (row maxima, then their column maxima); the row maxima are kept for
//! the `min(h, 2 d + 1)` rows the current window spans only, in a ring, so the scratch is the
//! image plus that many rows ([`peak_scratch_len`]).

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

/// Rows of row maxima peak finding keeps for window half-size `d` on an `h`-row map:
/// `min(h, 2 d + 1)`, at least 1 (which is all `d = 0` needs: the decoder's one-row smoothing
/// buffer lives there too). Saturates instead of overflowing.
pub(crate) const fn ring_rows(h: usize, d: usize) -> usize {
    let window = d.saturating_mul(2).saturating_add(1);
    let rows = if h < window { h } else { window };
    if rows == 0 {
        1
    } else {
        rows
    }
}

/// Scratch [`peak_local_max`] needs for an `h x w` image, in `f32` elements: a copy of the
/// image (`h * w`) and a ring of `min(h, 2 d + 1)` rows (at least one) of row maxima
/// (`d = params.min_distance`). Saturates instead of overflowing.
///
/// ```
/// use eca_grasp::grasp::{peak_scratch_len, PeakParams};
/// let p = PeakParams { min_distance: 5, ..PeakParams::default() };
/// assert_eq!(peak_scratch_len(50, 50, &p), 50 * 50 + 11 * 50);
/// ```
pub const fn peak_scratch_len(h: usize, w: usize, params: &PeakParams) -> usize {
    h.saturating_mul(w)
        .saturating_add(ring_rows(h, params.min_distance).saturating_mul(w))
}

/// The row maximum over the clamped window `[c - d, c + d]` of every column of `row`, into
/// `out` (the same length).
#[inline(always)]
pub(crate) fn row_maxima(row: &[f32], d: usize, out: &mut [f32]) {
    let w = row.len();
    for (c, out) in out.iter_mut().enumerate() {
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

/// [`row_maxima`] in `O(w)` instead of `O(w d)` (van Herk / Gil-Werman: blocks of `2 d + 1`
/// columns, prefix maxima into `out`, suffix maxima into `tmp`, then each window is the
/// maximum of one suffix and one prefix). A maximum of finite values is the same value
/// whatever the order it is taken in; only the sign of a zero maximum may differ from
/// [`row_maxima`]'s, which no comparison the peak finder makes (`>`, `==`) can see.
/// `tmp` needs at least `row.len()` elements.
pub(crate) fn row_maxima_sliding(row: &[f32], d: usize, out: &mut [f32], tmp: &mut [f32]) {
    let w = row.len();
    if w == 0 {
        return;
    }
    let k = d.saturating_mul(2).saturating_add(1);
    if k >= 2 * w {
        // Every window spans the whole row (clamped).
        row_maxima(row, d, out);
        return;
    }
    let (out, tmp) = (&mut out[..w], &mut tmp[..w]);
    // Prefix maxima within each block into `out`, suffix maxima into `tmp`.
    for (o, x) in out.chunks_mut(k).zip(row.chunks(k)) {
        let mut m = x[0];
        for (o, &v) in o.iter_mut().zip(x) {
            if v > m {
                m = v;
            }
            *o = m;
        }
    }
    for (t, x) in tmp.chunks_mut(k).zip(row.chunks(k)) {
        let mut m = x[x.len() - 1];
        for (t, &v) in t.iter_mut().zip(x).rev() {
            if v > m {
                m = v;
            }
            *t = m;
        }
    }
    // Window [lo, hi] (at most k columns, clamped to the row): within one block it starts
    // at the block's first column or ends at the row's last, so a prefix or a suffix is the
    // window; across two blocks it is suffix(lo) and prefix(hi). Going left to right, the
    // prefix maxima read (at `hi >= c`) are not yet overwritten.
    for c in 0..w {
        let lo = c.saturating_sub(d);
        let hi = c.saturating_add(d).min(w - 1);
        let m = if lo / k != hi / k {
            let (a, b) = (tmp[lo], out[hi]);
            if b > a {
                b
            } else {
                a
            }
        } else if lo % k == 0 {
            out[hi]
        } else {
            tmp[lo]
        };
        out[c] = m;
    }
}

/// Finds peaks of `a` (`h x w`, finite), overwriting `a` with the candidate map (non-candidates
/// become -inf) and using `s` (at least [`ring_rows`]`(h, min_distance) * w` elements) as a
/// ring of row-maximum rows. Returns `(row, col, value)`, best first.
///
/// Row `rr`'s maxima live in slot `rr % ring_rows`; they are computed lazily, from the
/// still-unmodified row `rr` of `a`, just before the first row whose window reaches `rr` is
/// marked (rows `>= r` of `a` are untouched while row `r` is marked). The window maximum of
/// `(r, c)` is then the maximum of the row maxima of rows `r - d ..= r + d` (clamped), taken in
/// increasing row order as with a full row-maximum map, so the result is bit-identical to it.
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
        // Ring of row maxima over the clamped window [c - d, c + d]: a window of rows lo..=hi
        // has at most min(h, 2 d + 1) = ring rows, so they all fit at once.
        let ring_n = ring_rows(h, d);
        let ring = &mut s[..ring_n * w];
        // Rows 0..next have their row maxima computed.
        let mut next = 0;
        // Column maxima of the row maxima = the window maximum; mark candidates in place.
        let mut trivial = true;
        for r in 0..h {
            let lo = r.saturating_sub(d);
            let hi = r.saturating_add(d).min(h - 1);
            // next >= r here (hi >= r - 1 for the previous row), so rows next..=hi of `a` are
            // not yet overwritten.
            while next <= hi {
                let slot = next % ring_n;
                row_maxima(
                    &a[next * w..(next + 1) * w],
                    d,
                    &mut ring[slot * w..(slot + 1) * w],
                );
                next += 1;
            }
            let first = lo % ring_n;
            for c in 0..w {
                let mut slot = first;
                let mut m = ring[slot * w + c];
                for _ in lo + 1..=hi {
                    slot += 1;
                    if slot == ring_n {
                        slot = 0;
                    }
                    let v = ring[slot * w + c];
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
/// `scratch` needs [`peak_scratch_len`]`(h, w, params)` elements: `h * w` plus `min(h, 2 d +
/// 1)` rows of `w` (at least one), `d = params.min_distance`. The image must be finite.
///
/// ```
/// use eca_grasp::grasp::{peak_local_max, peak_scratch_len, PeakParams};
/// let (h, w) = (50, 50);
/// let mut img = [0f32; 2500];
/// img[25 * 50 + 22] = 1.0;
/// img[25 * 50 + 26] = 0.9; // within the 11 x 11 window of a higher value: not a local max
/// img[10 * 50 + 40] = 0.5; // a second, lower peak
/// let p = PeakParams { min_distance: 5, exclude_border: 5, num_peaks: 10, ..PeakParams::default() };
/// // The image copy (2500) and a ring of 2 * 5 + 1 = 11 rows of row maxima (550).
/// let mut scratch = [0f32; 3050];
/// assert_eq!(peak_scratch_len(h, w, &p), scratch.len());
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
    let need = ring_rows(h, params.min_distance)
        .checked_mul(w)
        .and_then(|ring| ring.checked_add(n))
        .ok_or(DecodeError::MapTooLarge { h, w })?;
    if scratch.len() < need {
        return Err(DecodeError::ScratchTooSmall {
            need,
            have: scratch.len(),
        });
    }
    let (a, ring) = scratch[..need].split_at_mut(n);
    a.copy_from_slice(image);
    let found = find_peaks_in_place::<N>(a, ring, h, w, params);
    Ok(found.iter().map(|&(r, c, _)| (r, c)).collect())
}

#[cfg(test)]
pub(super) mod tests {
    extern crate std;
    use super::*;
    use crate::grasp::tests::{random_map, Rng};
    use std::vec;
    use std::vec::Vec;

    #[test]
    fn sliding_row_maxima_equal_the_direct_ones() {
        let mut rng = Rng(0x51d3);
        let mut rows = 0;
        for w in [1usize, 2, 3, 5, 8, 40, 41, 42, 83, 224, 300] {
            for d in [0usize, 1, 2, 3, 7, 20, 40, 41, 200, usize::MAX / 4] {
                for kind in 0..4 {
                    // Noise, plateaus (few levels: many equal maxima), signed zeros, infinities.
                    let row: Vec<f32> = (0..w)
                        .map(|_| match kind {
                            0 => rng.unit() * 2.0 - 1.0,
                            1 => (rng.unit() * 3.0).floor(),
                            2 => [0.0, -0.0, 1e-45, -1e-45][(rng.unit() * 4.0) as usize % 4],
                            _ => [f32::INFINITY, f32::NEG_INFINITY, 1e30, -1e30]
                                [(rng.unit() * 4.0) as usize % 4],
                        })
                        .collect();
                    let mut direct = vec![f32::NAN; w];
                    let mut sliding = vec![f32::NAN; w];
                    let mut tmp = vec![f32::NAN; w];
                    row_maxima(&row, d, &mut direct);
                    row_maxima_sliding(&row, d, &mut sliding, &mut tmp);
                    for c in 0..w {
                        // Equal as values (a zero's sign may differ, which `>` / `==` ignore).
                        assert!(
                            direct[c] == sliding[c],
                            "w {w} d {d} kind {kind} col {c}: {} vs {}",
                            direct[c],
                            sliding[c]
                        );
                    }
                    rows += 1;
                }
            }
        }
        assert_eq!(rows, 11 * 10 * 4);
    }

    fn run<const N: usize>(img: &[f32], h: usize, w: usize, p: &PeakParams) -> Vec<(u16, u16)> {
        let mut s = vec![f32::NAN; peak_scratch_len(h, w, p)];
        peak_local_max::<N>(img, h, w, p, &mut s).unwrap().to_vec()
    }

    /// The peak finder as it was before the row-maximum ring: a full `h * w` row-maximum map
    /// `s`. Kept verbatim as the reference the ring version must match bit for bit.
    pub(in crate::grasp) fn old_find_peaks_in_place<const N: usize>(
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
        let reach = d.saturating_sub(1);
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
            let _ = out.push((r as u16, c as u16, best));
            for rr in r.saturating_sub(reach)..=r.saturating_add(reach).min(h - 1) {
                for cc in c.saturating_sub(reach)..=c.saturating_add(reach).min(w - 1) {
                    a[rr * w + cc] = f32::NEG_INFINITY;
                }
            }
        }
        out
    }

    fn bits(v: &[(u16, u16, f32)]) -> Vec<(u16, u16, u32)> {
        v.iter().map(|&(r, c, x)| (r, c, x.to_bits())).collect()
    }

    #[test]
    fn ring_matches_old_full_map_bit_for_bit() {
        let mut rng = Rng(0x5eed_0001);
        let sizes = [
            (1, 1),
            (1, 9),
            (9, 1),
            (2, 3),
            (5, 5),
            (7, 40),
            (40, 7),
            (30, 30),
            (41, 43),
            (42, 17),
            (64, 50),
            (100, 33),
        ];
        let mut checked = 0;
        let mut with_peaks = 0;
        for &(h, w) in &sizes {
            for d in [0usize, 1, 2, 3, 5, 20] {
                for kind in 0..4 {
                    let img = random_map(&mut rng, h, w, kind);
                    for (thr, eb, num_peaks) in [
                        (-2.0f32, 0usize, 1000usize),
                        (0.2, d, 1),
                        (0.2, 3, 7),
                        (0.7, 0, 1000),
                    ] {
                        let p = PeakParams {
                            min_distance: d,
                            threshold_abs: thr,
                            exclude_border: eb,
                            num_peaks,
                        };
                        let mut a_old = img.clone();
                        let mut s_old = vec![0f32; h * w];
                        let old = old_find_peaks_in_place::<256>(&mut a_old, &mut s_old, h, w, &p);
                        let mut a_new = img.clone();
                        // Exactly the ring, poisoned: a stale slot read would show.
                        let mut ring = vec![f32::NAN; ring_rows(h, d) * w];
                        let new = find_peaks_in_place::<256>(&mut a_new, &mut ring, h, w, &p);
                        let ctx = (h, w, d, kind, thr, eb, num_peaks);
                        assert_eq!(bits(&new), bits(&old), "{ctx:?}");
                        let am = |a: &[f32]| a.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                        assert_eq!(am(&a_new), am(&a_old), "{ctx:?}: candidate map");
                        // The public entry point agrees too (exact scratch).
                        let mut scratch = vec![f32::NAN; peak_scratch_len(h, w, &p)];
                        let pub_peaks = peak_local_max::<256>(&img, h, w, &p, &mut scratch)
                            .unwrap()
                            .to_vec();
                        let old_rc: Vec<_> = old.iter().map(|&(r, c, _)| (r, c)).collect();
                        assert_eq!(pub_peaks, old_rc, "{ctx:?}");
                        checked += 1;
                        with_peaks += usize::from(!old.is_empty());
                    }
                }
            }
        }
        assert_eq!(checked, sizes.len() * 6 * 4 * 4);
        assert!(with_peaks > checked / 3, "{with_peaks} of {checked}");
    }

    #[test]
    fn scratch_is_image_plus_ring() {
        let p = |min_distance| PeakParams {
            min_distance,
            ..PeakParams::default()
        };
        assert_eq!(ring_rows(224, 20), 41);
        assert_eq!(ring_rows(10, 20), 10);
        assert_eq!(ring_rows(10, 0), 1);
        assert_eq!(ring_rows(0, 0), 1);
        assert_eq!(ring_rows(5, usize::MAX), 5);
        assert_eq!(peak_scratch_len(224, 224, &p(20)), 224 * 224 + 41 * 224);
        assert_eq!(peak_scratch_len(224, 224, &p(0)), 224 * 224 + 224);
        assert_eq!(peak_scratch_len(224, 224, &p(1)), 224 * 224 + 3 * 224);
        assert_eq!(peak_scratch_len(usize::MAX, 2, &p(1)), usize::MAX);
        // Exactly enough works; one less is an error, for every d.
        let (h, w) = (30, 12);
        let mut img = vec![0f32; h * w];
        img[15 * w + 6] = 1.0;
        for d in [0, 1, 3, 20] {
            let q = PeakParams {
                min_distance: d,
                exclude_border: 0,
                ..p(d)
            };
            let need = peak_scratch_len(h, w, &q);
            let mut s = vec![0f32; need];
            assert_eq!(
                &peak_local_max::<1>(&img, h, w, &q, &mut s).unwrap()[..],
                &[(15, 6)]
            );
            assert_eq!(
                peak_local_max::<1>(&img, h, w, &q, &mut s[..need - 1]),
                Err(DecodeError::ScratchTooSmall {
                    need,
                    have: need - 1
                })
            );
        }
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
