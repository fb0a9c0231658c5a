//! Grasp decoding: the four head maps (quality, cos 2θ, sin 2θ, width) -> the best grasps.
//!
//! This reproduces the reference post-processing (GR-ConvNet's `post_process_output` and
//! `detect_grasps`, DESIGN section 5) without a heap:
//!
//! 1. `q` = the pos map (no sigmoid), smoothed with a Gaussian of sigma 2 ([`smooth`]);
//! 2. peaks of the smoothed `q` with `skimage.feature.peak_local_max(q, min_distance=20,
//!    threshold_abs=0.2, num_peaks=N)` semantics ([`peaks`]);
//! 3. at each peak, the angle map `atan2(sin, cos) / 2` smoothed with sigma 2 and the width
//!    map `width * 150` smoothed with sigma 1 give the grasp angle and length (jaw width =
//!    length / 2).
//!
//! Only `q` is smoothed over the whole map; the angle and width maps are smoothed at the
//! peak pixels only (bit-identical to smoothing the whole map and reading the peak, see
//! [`smooth`]), which saves two full-map passes and two scratch maps.
//!
//! ```
//! use eca_grasp::grasp::{decode, decode_scratch_len, DecodeConfig};
//! let (h, w) = (64, 64);
//! let mut q = vec![0f32; h * w];
//! q[32 * w + 30] = 40.0; // one bright spot
//! let cos = vec![1f32; h * w];
//! let sin = vec![0f32; h * w];
//! let width = vec![0.2f32; h * w];
//! let mut scratch = vec![0f32; decode_scratch_len(h, w)];
//! let grasps = decode::<1>(&q, &cos, &sin, &width, h, w, &mut scratch, &DecodeConfig::DEFAULT)?;
//! assert_eq!((grasps[0].row, grasps[0].col), (32.0, 30.0));
//! assert!((grasps[0].length - 30.0).abs() < 1e-4);
//! # Ok::<(), eca_grasp::grasp::DecodeError>(())
//! ```

use core::fmt;

pub mod peaks;
pub mod rect;
pub mod smooth;

pub use peaks::{peak_local_max, PeakParams};
pub use smooth::{gaussian_filter, GaussKernel, Precision};

/// A decoded grasp, in the pixel coordinates of the output map.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Grasp {
    /// Row of the grasp centre (an integer pixel coordinate).
    pub row: f32,
    /// Column of the grasp centre (an integer pixel coordinate).
    pub col: f32,
    /// Grasp angle in radians, in `[-pi/2, pi/2]`; positive is anticlockwise from the
    /// horizontal (image rows grow downwards).
    pub angle: f32,
    /// Opening along the grasp axis in pixels (the smoothed width map at the centre).
    pub length: f32,
    /// Jaw (plate) width in pixels: `length / 2` for decoded grasps.
    pub width: f32,
    /// Smoothed quality at the centre (1.0 for a ground-truth rectangle's grasp).
    pub quality: f32,
}

/// A grasp rectangle: four corners as `[row, col]`, in order; corners 0 and 1 span one
/// gripper-plate edge (the grasp axis direction).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct GraspRect {
    /// The corners, `[row, col]`.
    pub points: [[f32; 2]; 4],
}

/// Which map an error is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum MapKind {
    /// The quality (pos) head.
    Quality,
    /// The cos(2θ) head.
    Cos,
    /// The sin(2θ) head.
    Sin,
    /// The width head.
    Width,
    /// The input of a stand-alone filter.
    Input,
    /// The output of a stand-alone filter.
    Output,
}

impl fmt::Display for MapKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            MapKind::Quality => "quality map",
            MapKind::Cos => "cos map",
            MapKind::Sin => "sin map",
            MapKind::Width => "width map",
            MapKind::Input => "input map",
            MapKind::Output => "output map",
        })
    }
}

/// Why decoding (or a stand-alone filter) refused its arguments.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum DecodeError {
    /// `h` or `w` is zero.
    EmptyMap {
        /// Height given.
        h: usize,
        /// Width given.
        w: usize,
    },
    /// `h` or `w` exceeds 65535 (peak coordinates are `u16`), or `h * w` overflows.
    MapTooLarge {
        /// Height given.
        h: usize,
        /// Width given.
        w: usize,
    },
    /// A map's length is not `h * w`.
    MapSize {
        /// Which map.
        map: MapKind,
        /// `h * w`.
        expected: usize,
        /// Its length.
        found: usize,
    },
    /// The scratch buffer is too small (lengths in `f32` elements).
    ScratchTooSmall {
        /// Elements needed ([`decode_scratch_len`]).
        need: usize,
        /// Elements given.
        have: usize,
    },
    /// A float map holds NaN or an infinity.
    NonFinite {
        /// Which map.
        map: MapKind,
        /// Index of the first such element.
        index: usize,
    },
    /// A smoothing sigma is negative or not a number, the truncation is not finite and
    /// non-negative, or the kernel radius `int(truncate * sigma + 0.5)` exceeds the maximum.
    BadSigma {
        /// Sigma given.
        sigma: f64,
        /// Truncation given (in sigmas).
        truncate: f64,
        /// Largest supported radius ([`smooth::MAX_RADIUS`]).
        max_radius: usize,
    },
    /// An int8 map's quantization parameters are unusable (scale not finite and positive, or
    /// zero point outside -128..=127).
    BadQuant {
        /// Which map.
        map: MapKind,
        /// Scale given.
        scale: f32,
        /// Zero point given.
        zero_point: i32,
    },
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            DecodeError::EmptyMap { h, w } => write!(f, "empty map: {h} x {w}"),
            DecodeError::MapTooLarge { h, w } => {
                write!(f, "map {h} x {w} too large (each side at most 65535)")
            }
            DecodeError::MapSize { map, expected, found } => {
                write!(f, "{map} has {found} elements, expected {expected} (h * w)")
            }
            DecodeError::ScratchTooSmall { need, have } => {
                write!(f, "decode scratch too small: {have} f32 elements, need {need}")
            }
            DecodeError::NonFinite { map, index } => {
                write!(f, "{map} holds a non-finite value at element {index}")
            }
            DecodeError::BadSigma { sigma, truncate, max_radius } => write!(
                f,
                "bad smoothing sigma {sigma} / truncate {truncate} (sigma >= 0, radius int(truncate * sigma + 0.5) <= {max_radius})"
            ),
            DecodeError::BadQuant { map, scale, zero_point } => write!(
                f,
                "{map}: bad quantization (scale {scale}, zero point {zero_point}); expected a finite scale > 0 and a zero point in -128..=127"
            ),
        }
    }
}

impl core::error::Error for DecodeError {}

/// Decoding settings; [`DecodeConfig::DEFAULT`] is the reference's.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct DecodeConfig {
    /// Most grasps to return (also capped by the output capacity `N`). Reference: 1.
    pub num_peaks: usize,
    /// Peaks must have a smoothed quality strictly above this (compared in f32). Reference: 0.2.
    pub threshold_abs: f32,
    /// Peaks are maxima of a `(2 d + 1)^2` window and at least `d` apart (Chebyshev).
    /// Reference: 20.
    pub min_distance: usize,
    /// Border (pixels) in which no peak is reported. Reference: `min_distance` (20).
    pub exclude_border: usize,
    /// Smoothing sigma of the quality map. Reference: 2.0.
    pub q_sigma: f64,
    /// Smoothing sigma of the angle map. Reference: 2.0.
    pub angle_sigma: f64,
    /// Smoothing sigma of the width map. Reference: 1.0.
    pub width_sigma: f64,
    /// Kernel truncation in sigmas. Reference: 4.0.
    pub truncate: f64,
    /// Width map scale to pixels (the raw width output times this). Reference: 150.0.
    pub width_scale: f32,
    /// Smoothing accumulation precision.
    pub precision: Precision,
}

impl DecodeConfig {
    /// The reference settings: top-1, threshold 0.2, min distance 20, border 20, sigmas
    /// 2 / 2 / 1, truncate 4, width * 150, float64 accumulation.
    pub const DEFAULT: DecodeConfig = DecodeConfig {
        num_peaks: 1,
        threshold_abs: 0.2,
        min_distance: 20,
        exclude_border: 20,
        q_sigma: 2.0,
        angle_sigma: 2.0,
        width_sigma: 1.0,
        truncate: 4.0,
        width_scale: 150.0,
        precision: Precision::F64,
    };

    /// The peak-finding part of this configuration.
    pub const fn peak_params(&self) -> PeakParams {
        PeakParams {
            min_distance: self.min_distance,
            threshold_abs: self.threshold_abs,
            exclude_border: self.exclude_border,
            num_peaks: self.num_peaks,
        }
    }
}

impl Default for DecodeConfig {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// An int8 output map with its quantization: `real = scale * (q - zero_point)` (computed in
/// f32 as `scale * ((q - zero_point) as f32)`).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct QuantMap<'a> {
    /// The int8 values, row-major `h x w`.
    pub data: &'a [i8],
    /// Scale.
    pub scale: f32,
    /// Zero point (-128..=127).
    pub zero_point: i32,
}

impl QuantMap<'_> {
    /// The dequantized value of element `i` (panics if out of range, like indexing).
    #[inline(always)]
    pub fn dequantize(&self, i: usize) -> f32 {
        self.scale * ((self.data[i] as i32 - self.zero_point) as f32)
    }
}

/// Scratch decoding needs for `h x w` maps, in `f32` elements: two maps (the smoothed quality
/// map, and the axis-0 pass / row-maximum intermediate).
pub const fn decode_scratch_len(h: usize, w: usize) -> usize {
    h.saturating_mul(w).saturating_mul(2)
}

/// Scratch bytes grasp decoding needs for `h x w` output maps ([`decode_scratch_len`] f32
/// elements; the buffer must be 4-byte aligned to be viewed as `&mut [f32]`).
pub const fn decode_scratch_bytes(h: usize, w: usize) -> usize {
    decode_scratch_len(h, w).saturating_mul(core::mem::size_of::<f32>())
}

// ---------------------------------------------------------------------------------------------
// Map sources: what the smoothing reads, so that int8 maps and the derived angle / width maps
// are dequantized or derived on the fly, value for value as if materialised first.

pub(crate) trait MapSource {
    fn len(&self) -> usize;
    fn at(&self, i: usize) -> f32;
}

pub(crate) struct F32Map<'a>(pub(crate) &'a [f32]);

impl MapSource for F32Map<'_> {
    fn len(&self) -> usize {
        self.0.len()
    }
    #[inline(always)]
    fn at(&self, i: usize) -> f32 {
        self.0[i]
    }
}

impl MapSource for QuantMap<'_> {
    fn len(&self) -> usize {
        self.data.len()
    }
    #[inline(always)]
    fn at(&self, i: usize) -> f32 {
        self.dequantize(i)
    }
}

/// `atan2(sin, cos) / 2` (atan2 in f64, rounded to f32: within an ulp of torch's float atan2).
struct AngleMap<'a, S> {
    cos: &'a S,
    sin: &'a S,
}

impl<S: MapSource> MapSource for AngleMap<'_, S> {
    fn len(&self) -> usize {
        self.cos.len()
    }
    #[inline(always)]
    fn at(&self, i: usize) -> f32 {
        (libm::atan2(self.sin.at(i) as f64, self.cos.at(i) as f64) as f32) / 2.0
    }
}

/// `width * scale` in f32 (NumPy: float32 array times a Python float stays float32).
struct ScaledMap<'a, S> {
    map: &'a S,
    scale: f32,
}

impl<S: MapSource> MapSource for ScaledMap<'_, S> {
    fn len(&self) -> usize {
        self.map.len()
    }
    #[inline(always)]
    fn at(&self, i: usize) -> f32 {
        self.map.at(i) * self.scale
    }
}

pub(crate) fn map_len(h: usize, w: usize) -> Result<usize, DecodeError> {
    if h == 0 || w == 0 {
        return Err(DecodeError::EmptyMap { h, w });
    }
    if h > u16::MAX as usize || w > u16::MAX as usize {
        return Err(DecodeError::MapTooLarge { h, w });
    }
    h.checked_mul(w).ok_or(DecodeError::MapTooLarge { h, w })
}

pub(crate) fn check_len(map: MapKind, found: usize, expected: usize) -> Result<(), DecodeError> {
    if found != expected {
        return Err(DecodeError::MapSize {
            map,
            expected,
            found,
        });
    }
    Ok(())
}

pub(crate) fn check_finite(map: MapKind, data: &[f32]) -> Result<(), DecodeError> {
    match data.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(DecodeError::NonFinite { map, index }),
        None => Ok(()),
    }
}

fn check_quant(map: MapKind, m: &QuantMap<'_>) -> Result<(), DecodeError> {
    if !m.scale.is_finite() || m.scale <= 0.0 || !(-128..=127).contains(&m.zero_point) {
        return Err(DecodeError::BadQuant {
            map,
            scale: m.scale,
            zero_point: m.zero_point,
        });
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn decode_impl<const N: usize, S: MapSource>(
    q: &S,
    cos: &S,
    sin: &S,
    width: &S,
    h: usize,
    w: usize,
    scratch: &mut [f32],
    cfg: &DecodeConfig,
) -> Result<heapless::Vec<Grasp, N>, DecodeError> {
    let n = map_len(h, w)?;
    check_len(MapKind::Quality, q.len(), n)?;
    check_len(MapKind::Cos, cos.len(), n)?;
    check_len(MapKind::Sin, sin.len(), n)?;
    check_len(MapKind::Width, width.len(), n)?;
    let need = n.checked_mul(2).ok_or(DecodeError::MapTooLarge { h, w })?;
    if scratch.len() < need {
        return Err(DecodeError::ScratchTooSmall {
            need,
            have: scratch.len(),
        });
    }
    let kq = GaussKernel::new(cfg.q_sigma, cfg.truncate)?;
    let ka = GaussKernel::new(cfg.angle_sigma, cfg.truncate)?;
    let kw = GaussKernel::new(cfg.width_sigma, cfg.truncate)?;
    let (qs, rest) = scratch.split_at_mut(n);
    let tmp = &mut rest[..n];
    smooth::smooth_map(q, h, w, &kq, cfg.precision, qs, tmp);
    let found = peaks::find_peaks_in_place::<N>(qs, tmp, h, w, &cfg.peak_params());
    let angle = AngleMap { cos, sin };
    let width_px = ScaledMap {
        map: width,
        scale: cfg.width_scale,
    };
    let mut out = heapless::Vec::new();
    for (r, c, quality) in found {
        let (r, c) = (r as usize, c as usize);
        let a = smooth::smooth_at(&angle, h, w, &ka, cfg.precision, r, c);
        let len = smooth::smooth_at(&width_px, h, w, &kw, cfg.precision, r, c);
        // Capacity: `found` holds at most N.
        let _ = out.push(Grasp {
            row: r as f32,
            col: c as f32,
            angle: a,
            length: len,
            width: len / 2.0,
            quality,
        });
    }
    Ok(out)
}

/// Decodes the raw float head outputs (`h x w` each, row-major) into at most
/// `min(N, config.num_peaks)` grasps, best first.
///
/// `scratch` needs [`decode_scratch_len`]`(h, w)` elements. Errors (never panics) on empty or
/// mismatched maps, a short scratch, non-finite values or a bad configuration.
#[allow(clippy::too_many_arguments)]
pub fn decode<const N: usize>(
    q: &[f32],
    cos: &[f32],
    sin: &[f32],
    width: &[f32],
    h: usize,
    w: usize,
    scratch: &mut [f32],
    config: &DecodeConfig,
) -> Result<heapless::Vec<Grasp, N>, DecodeError> {
    check_finite(MapKind::Quality, q)?;
    check_finite(MapKind::Cos, cos)?;
    check_finite(MapKind::Sin, sin)?;
    check_finite(MapKind::Width, width)?;
    decode_impl::<N, _>(
        &F32Map(q),
        &F32Map(cos),
        &F32Map(sin),
        &F32Map(width),
        h,
        w,
        scratch,
        config,
    )
}

/// [`decode`] for int8 head outputs (the int8 runtime's): each map is dequantized with its
/// own scale and zero point as it is read, giving exactly the result of [`decode`] on the
/// dequantized float maps.
#[allow(clippy::too_many_arguments)]
pub fn decode_int8<const N: usize>(
    q: QuantMap<'_>,
    cos: QuantMap<'_>,
    sin: QuantMap<'_>,
    width: QuantMap<'_>,
    h: usize,
    w: usize,
    scratch: &mut [f32],
    config: &DecodeConfig,
) -> Result<heapless::Vec<Grasp, N>, DecodeError> {
    check_quant(MapKind::Quality, &q)?;
    check_quant(MapKind::Cos, &cos)?;
    check_quant(MapKind::Sin, &sin)?;
    check_quant(MapKind::Width, &width)?;
    decode_impl::<N, _>(&q, &cos, &sin, &width, h, w, scratch, config)
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use std::vec;
    use std::vec::Vec;

    fn blob(h: usize, w: usize, peaks: &[(usize, usize, f32)]) -> Vec<f32> {
        let mut q = vec![0f32; h * w];
        for r in 0..h {
            for c in 0..w {
                let mut v = 0f32;
                for &(pr, pc, a) in peaks {
                    let d2 =
                        ((r as f32 - pr as f32).powi(2) + (c as f32 - pc as f32).powi(2)) / 50.0;
                    v += a * libm::expf(-d2);
                }
                q[r * w + c] = v;
            }
        }
        q
    }

    #[test]
    fn decodes_peaks_in_order_with_angle_and_width() {
        let (h, w) = (96, 96);
        let q = blob(h, w, &[(30, 40, 0.6), (60, 70, 0.9)]);
        let theta = 0.3f32;
        let cos = vec![libm::cosf(2.0 * theta); h * w];
        let sin = vec![libm::sinf(2.0 * theta); h * w];
        let width = vec![0.4f32; h * w];
        let mut scratch = vec![0f32; decode_scratch_len(h, w)];
        let cfg = DecodeConfig {
            num_peaks: 5,
            ..DecodeConfig::DEFAULT
        };
        let g = decode::<4>(&q, &cos, &sin, &width, h, w, &mut scratch, &cfg).unwrap();
        assert_eq!(g.len(), 2);
        assert_eq!((g[0].row, g[0].col), (60.0, 70.0));
        assert_eq!((g[1].row, g[1].col), (30.0, 40.0));
        assert!(g[0].quality > g[1].quality);
        assert!((g[0].angle - theta).abs() < 1e-5, "{}", g[0].angle);
        assert!((g[0].length - 60.0).abs() < 1e-3);
        assert_eq!(g[0].width, g[0].length / 2.0);
    }

    #[test]
    fn int8_equals_float_on_dequantized_maps() {
        let (h, w) = (64, 80);
        let qf = blob(h, w, &[(30, 41, 0.8)]);
        let mk = |f: &dyn Fn(usize) -> f32, scale: f32, zp: i32| -> Vec<i8> {
            (0..h * w)
                .map(|i| ((f(i) / scale).round() as i32 + zp).clamp(-128, 127) as i8)
                .collect()
        };
        let q8 = mk(&|i| qf[i], 0.004, -100);
        let c8 = mk(&|i| libm::cosf(i as f32 * 0.01), 1.0 / 127.0, 0);
        let s8 = mk(&|i| libm::sinf(i as f32 * 0.01), 1.0 / 127.0, 3);
        let w8 = mk(&|i| 0.3 + 0.001 * (i % 13) as f32, 0.002, -128);
        fn qm(data: &[i8], scale: f32, zero_point: i32) -> QuantMap<'_> {
            QuantMap {
                data,
                scale,
                zero_point,
            }
        }
        let (q, c, s, wm) = (
            qm(&q8, 0.004, -100),
            qm(&c8, 1.0 / 127.0, 0),
            qm(&s8, 1.0 / 127.0, 3),
            qm(&w8, 0.002, -128),
        );
        let deq = |m: &QuantMap| (0..h * w).map(|i| m.dequantize(i)).collect::<Vec<f32>>();
        let mut scratch = vec![0f32; decode_scratch_len(h, w)];
        let cfg = DecodeConfig::DEFAULT;
        let a = decode_int8::<1>(q, c, s, wm, h, w, &mut scratch, &cfg).unwrap();
        let b = decode::<1>(
            &deq(&q),
            &deq(&c),
            &deq(&s),
            &deq(&wm),
            h,
            w,
            &mut scratch,
            &cfg,
        )
        .unwrap();
        assert_eq!(a.len(), 1);
        assert_eq!(a, b);
        let bad = QuantMap { scale: 0.0, ..q };
        assert!(matches!(
            decode_int8::<1>(bad, c, s, wm, h, w, &mut scratch, &cfg),
            Err(DecodeError::BadQuant {
                map: MapKind::Quality,
                ..
            })
        ));
    }

    #[test]
    fn bad_arguments_are_errors() {
        let (h, w) = (40, 50);
        let m = vec![0f32; h * w];
        let mut scratch = vec![0f32; decode_scratch_len(h, w)];
        let cfg = DecodeConfig::DEFAULT;
        assert!(matches!(
            decode::<1>(&m, &m, &m[1..], &m, h, w, &mut scratch, &cfg),
            Err(DecodeError::MapSize {
                map: MapKind::Sin,
                expected: 2000,
                found: 1999
            })
        ));
        assert!(matches!(
            decode::<1>(&m, &m, &m, &m, h, w, &mut scratch[..10], &cfg),
            Err(DecodeError::ScratchTooSmall {
                need: 4000,
                have: 10
            })
        ));
        assert!(matches!(
            decode::<1>(&m, &m, &m, &m, 0, w, &mut scratch, &cfg),
            Err(DecodeError::EmptyMap { .. })
        ));
        let mut nan = m.clone();
        nan[7] = f32::NAN;
        assert!(matches!(
            decode::<1>(&m, &m, &m, &nan, h, w, &mut scratch, &cfg),
            Err(DecodeError::NonFinite {
                map: MapKind::Width,
                index: 7
            })
        ));
        let bad = DecodeConfig {
            q_sigma: -1.0,
            ..cfg
        };
        assert!(matches!(
            decode::<1>(&m, &m, &m, &m, h, w, &mut scratch, &bad),
            Err(DecodeError::BadSigma { .. })
        ));
        // A flat map has no peaks.
        let flat = vec![0.5f32; h * w];
        assert!(decode::<1>(&flat, &m, &m, &m, h, w, &mut scratch, &cfg)
            .unwrap()
            .is_empty());
        assert_eq!(decode_scratch_bytes(224, 224), 2 * 224 * 224 * 4);
    }
}
