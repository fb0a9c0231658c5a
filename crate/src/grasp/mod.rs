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
//! Two decoders give the same grasps, bit for bit. [`GraspStream`] ([`stream`]) takes the maps
//! a row at a time with a few dozen rows of scratch (84,224 bytes at 224 x 224 for int8
//! rows): both runners decode with it, the streamed schedule as its last pass makes the rows.
//! The whole-map decoder ([`decode`], [`decode_int8`], [`decode_int8_rows`]) is the reference
//! it is tested against, and stays for callers that hold whole maps.
//!
//! The whole-map decoder's scratch ([`decode_scratch_len`]) is one full map (the smoothed `q`) plus a ring of
//! `min(h, 2 min_distance + 1)` rows (at least one): the smoothing's axis-0 pass goes one row
//! at a time through its first row, and peak finding keeps the row maxima of the rows its
//! current window spans there. At 224 x 224 with the reference's `min_distance` 20 that is
//! `224 * 224 + 41 * 224` f32 (237,440 bytes). The results are bit-identical to a full
//! intermediate map's.
//!
//! Int8 head outputs are read in place and dequantized on the fly: contiguous `h x w` maps
//! with [`decode_int8`] ([`QuantMap`]), row-strided ones (e.g. the four heads' rows
//! interleaved) with [`decode_int8_rows`] ([`QuantRows`]).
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
pub mod stream;

pub use peaks::{peak_local_max, peak_scratch_len, PeakParams};
pub use smooth::{gaussian_filter, GaussKernel, Precision};
pub use stream::{
    stream_raw_len, stream_scratch_bytes, stream_scratch_len, GraspStream, RowQuant, StreamError,
    StreamLayout, StreamSample, StreamState,
};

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
    /// A row-strided map's ([`QuantRows`]) row stride is smaller than the map width `w`.
    BadRowStride {
        /// Which map.
        map: MapKind,
        /// Row stride given.
        row_stride: usize,
        /// Map width.
        w: usize,
    },
    /// A row-strided map's ([`QuantRows`]) data is shorter than `offset + (h - 1) *
    /// row_stride + w` (its last row ends past the data).
    MapTooShort {
        /// Which map.
        map: MapKind,
        /// Elements needed (`usize::MAX` if that overflows).
        need: usize,
        /// Elements given.
        found: usize,
    },
    /// The scratch buffer is too small (lengths in `f32` elements).
    ScratchTooSmall {
        /// Elements needed ([`decode_scratch_len_for`], [`peak_scratch_len`], or `w` for
        /// [`gaussian_filter`]).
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
            DecodeError::BadRowStride { map, row_stride, w } => {
                write!(f, "{map}: row stride {row_stride} is smaller than the width {w}")
            }
            DecodeError::MapTooShort { map, need, found } => write!(
                f,
                "{map} has {found} elements, its rows need {need} (offset + (h - 1) * row_stride + w)"
            ),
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

#[inline(always)]
pub(crate) fn dequant(v: i8, scale: f32, zero_point: i32) -> f32 {
    scale * ((v as i32 - zero_point) as f32)
}

impl QuantMap<'_> {
    /// The dequantized value of element `i` (panics if out of range, like indexing).
    #[inline(always)]
    pub fn dequantize(&self, i: usize) -> f32 {
        dequant(self.data[i], self.scale, self.zero_point)
    }
}

/// An int8 output map stored row-strided in a larger buffer, with its quantization: pixel
/// `(r, c)` is `data[offset + r * row_stride + c]`, and `real = scale * (q - zero_point)`
/// (computed exactly as for [`QuantMap`]).
///
/// A streaming schedule that writes output row `y` of the four heads one after the other
/// (`[pos row y][cos row y][sin row y][width row y]`) stores head `m`'s pixel `(r, c)` at
/// `data[(r * 4 + m) * w + c]`: that is `offset = m * w`, `row_stride = 4 * w`.
///
/// ```
/// use eca_grasp::grasp::QuantRows;
/// let (h, w) = (3, 2);
/// // Rows interleaved: [pos 0][cos 0][sin 0][width 0][pos 1]...
/// let data: Vec<i8> = (0..(4 * h * w) as i8).collect();
/// let head = |m: usize| QuantRows { data: &data, offset: m * w, row_stride: 4 * w, scale: 0.5, zero_point: 1 };
/// // Pixel (1, 1) of head 2 (sin) is data[(1 * 4 + 2) * w + 1] = data[13] = 13.
/// assert_eq!(head(2).dequantize(1, 1), 0.5 * (13 - 1) as f32);
/// ```
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct QuantRows<'a> {
    /// The buffer holding the map's rows (and possibly other data in between).
    pub data: &'a [i8],
    /// Index in `data` of pixel `(0, 0)`.
    pub offset: usize,
    /// Distance in `data` between the starts of consecutive rows (at least the map width).
    pub row_stride: usize,
    /// Scale.
    pub scale: f32,
    /// Zero point (-128..=127).
    pub zero_point: i32,
}

impl QuantRows<'_> {
    /// The dequantized value of pixel `(r, c)` (panics if out of range, like indexing).
    #[inline(always)]
    pub fn dequantize(&self, r: usize, c: usize) -> f32 {
        dequant(
            self.data[self.offset + r * self.row_stride + c],
            self.scale,
            self.zero_point,
        )
    }
}

/// Scratch decoding with [`DecodeConfig::DEFAULT`] needs for `h x w` maps, in `f32`
/// elements: [`decode_scratch_len_for`] with the default `min_distance` 20, i.e. `h * w +
/// min(h, 41) * w` (one map for the smoothed quality map and a ring of 41 rows for the
/// row-by-row smoothing and the peak finder's row maxima). Saturates instead of overflowing.
///
/// ```
/// use eca_grasp::grasp::{decode_scratch_bytes, decode_scratch_len};
/// assert_eq!(decode_scratch_len(224, 224), 224 * 224 + 41 * 224);
/// assert_eq!(decode_scratch_len(16, 8), 16 * 8 + 16 * 8); // fewer rows than the ring
/// assert_eq!(decode_scratch_bytes(224, 224), 237_440);
/// ```
pub const fn decode_scratch_len(h: usize, w: usize) -> usize {
    decode_scratch_len_for(h, w, &DecodeConfig::DEFAULT)
}

/// Scratch decoding with `config` needs for `h x w` maps, in `f32` elements: `h * w` (the
/// smoothed quality map) plus `min(h, 2 d + 1) * w` with `d = config.min_distance`, at least
/// one row (`d = 0` needs just the one row of the smoothing). Saturates instead of
/// overflowing. Decoding with less returns [`DecodeError::ScratchTooSmall`].
///
/// ```
/// use eca_grasp::grasp::{decode_scratch_len, decode_scratch_len_for, DecodeConfig};
/// let d0 = DecodeConfig { min_distance: 0, ..DecodeConfig::DEFAULT };
/// assert_eq!(decode_scratch_len_for(224, 224, &d0), 224 * 224 + 224);
/// assert_eq!(decode_scratch_len_for(224, 224, &DecodeConfig::DEFAULT), decode_scratch_len(224, 224));
/// ```
pub const fn decode_scratch_len_for(h: usize, w: usize, config: &DecodeConfig) -> usize {
    peaks::peak_scratch_len(h, w, &config.peak_params())
}

/// Scratch bytes grasp decoding with [`DecodeConfig::DEFAULT`] needs for `h x w` output maps
/// ([`decode_scratch_len`] f32 elements; the buffer must be 4-byte aligned to be viewed as
/// `&mut [f32]`). 237,440 bytes at 224 x 224.
pub const fn decode_scratch_bytes(h: usize, w: usize) -> usize {
    decode_scratch_len(h, w).saturating_mul(core::mem::size_of::<f32>())
}

// ---------------------------------------------------------------------------------------------
// Map sources: what the smoothing reads, so that int8 maps and the derived angle / width maps
// are dequantized or derived on the fly, value for value as if materialised first.

/// A map read by pixel.
pub(crate) trait MapSource {
    /// The value at `(r, c)` of the map, `w` being the map width (in range: the decoder
    /// checks the shapes first, see [`MapInput`]).
    fn at(&self, r: usize, c: usize, w: usize) -> f32;
}

/// A decoder input: a [`MapSource`] whose storage can be checked against the map shape.
pub(crate) trait MapInput: MapSource {
    /// `Ok` if every pixel of an `h x w` map (`h * w` = `n` elements, `h, w >= 1`) is in range.
    fn check_shape(&self, map: MapKind, h: usize, w: usize, n: usize) -> Result<(), DecodeError>;
}

pub(crate) struct F32Map<'a>(pub(crate) &'a [f32]);

impl MapSource for F32Map<'_> {
    #[inline(always)]
    fn at(&self, r: usize, c: usize, w: usize) -> f32 {
        self.0[r * w + c]
    }
}

impl MapInput for F32Map<'_> {
    fn check_shape(&self, map: MapKind, _h: usize, _w: usize, n: usize) -> Result<(), DecodeError> {
        check_len(map, self.0.len(), n)
    }
}

impl MapSource for QuantMap<'_> {
    #[inline(always)]
    fn at(&self, r: usize, c: usize, w: usize) -> f32 {
        self.dequantize(r * w + c)
    }
}

impl MapInput for QuantMap<'_> {
    fn check_shape(&self, map: MapKind, _h: usize, _w: usize, n: usize) -> Result<(), DecodeError> {
        check_len(map, self.data.len(), n)
    }
}

impl MapSource for QuantRows<'_> {
    #[inline(always)]
    fn at(&self, r: usize, c: usize, _w: usize) -> f32 {
        self.dequantize(r, c)
    }
}

impl MapInput for QuantRows<'_> {
    fn check_shape(&self, map: MapKind, h: usize, w: usize, _n: usize) -> Result<(), DecodeError> {
        if self.row_stride < w {
            return Err(DecodeError::BadRowStride {
                map,
                row_stride: self.row_stride,
                w,
            });
        }
        let need = h
            .saturating_sub(1)
            .checked_mul(self.row_stride)
            .and_then(|v| v.checked_add(self.offset))
            .and_then(|v| v.checked_add(w));
        match need {
            Some(need) if need <= self.data.len() => Ok(()),
            _ => Err(DecodeError::MapTooShort {
                map,
                need: need.unwrap_or(usize::MAX),
                found: self.data.len(),
            }),
        }
    }
}

/// `atan2(sin, cos) / 2` (atan2 in f64, rounded to f32: within an ulp of torch's float atan2).
pub(crate) struct AngleMap<'a, S> {
    pub(crate) cos: &'a S,
    pub(crate) sin: &'a S,
}

impl<S: MapSource> MapSource for AngleMap<'_, S> {
    #[inline(always)]
    fn at(&self, r: usize, c: usize, w: usize) -> f32 {
        (libm::atan2(self.sin.at(r, c, w) as f64, self.cos.at(r, c, w) as f64) as f32) / 2.0
    }
}

/// `width * scale` in f32 (NumPy: float32 array times a Python float stays float32).
pub(crate) struct ScaledMap<'a, S> {
    pub(crate) map: &'a S,
    pub(crate) scale: f32,
}

impl<S: MapSource> MapSource for ScaledMap<'_, S> {
    #[inline(always)]
    fn at(&self, r: usize, c: usize, w: usize) -> f32 {
        self.map.at(r, c, w) * self.scale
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

pub(crate) fn check_quant(map: MapKind, scale: f32, zero_point: i32) -> Result<(), DecodeError> {
    if !scale.is_finite() || scale <= 0.0 || !(-128..=127).contains(&zero_point) {
        return Err(DecodeError::BadQuant {
            map,
            scale,
            zero_point,
        });
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn decode_impl<const N: usize, S: MapInput>(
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
    q.check_shape(MapKind::Quality, h, w, n)?;
    cos.check_shape(MapKind::Cos, h, w, n)?;
    sin.check_shape(MapKind::Sin, h, w, n)?;
    width.check_shape(MapKind::Width, h, w, n)?;
    // The smoothed q map, then a ring of row maxima (its first row also the smoothing's).
    let need = peaks::ring_rows(h, cfg.min_distance)
        .checked_mul(w)
        .and_then(|ring| ring.checked_add(n))
        .ok_or(DecodeError::MapTooLarge { h, w })?;
    if scratch.len() < need {
        return Err(DecodeError::ScratchTooSmall {
            need,
            have: scratch.len(),
        });
    }
    let kq = GaussKernel::new(cfg.q_sigma, cfg.truncate)?;
    let ka = GaussKernel::new(cfg.angle_sigma, cfg.truncate)?;
    let kw = GaussKernel::new(cfg.width_sigma, cfg.truncate)?;
    let (qs, ring) = scratch[..need].split_at_mut(n);
    smooth::smooth_map(q, h, w, &kq, cfg.precision, qs, ring);
    let found = peaks::find_peaks_in_place::<N>(qs, ring, h, w, &cfg.peak_params());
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
/// `scratch` needs [`decode_scratch_len_for`]`(h, w, config)` elements
/// ([`decode_scratch_len`]`(h, w)` for [`DecodeConfig::DEFAULT`]). Errors (never panics) on
/// empty or mismatched maps, a short scratch, non-finite values or a bad configuration.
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
    check_quant(MapKind::Quality, q.scale, q.zero_point)?;
    check_quant(MapKind::Cos, cos.scale, cos.zero_point)?;
    check_quant(MapKind::Sin, sin.scale, sin.zero_point)?;
    check_quant(MapKind::Width, width.scale, width.zero_point)?;
    decode_impl::<N, _>(&q, &cos, &sin, &width, h, w, scratch, config)
}

/// [`decode_int8`] for row-strided int8 head outputs ([`QuantRows`], e.g. the four heads'
/// rows interleaved by a streaming schedule): the same dequantization and the same result as
/// [`decode_int8`] on the four maps copied out contiguously.
///
/// `scratch` needs [`decode_scratch_len_for`]`(h, w, config)` elements. Errors (never panics)
/// on bad quantization parameters, an empty map, a row stride below `w`
/// ([`DecodeError::BadRowStride`]), data too short for `offset + (h - 1) * row_stride + w`
/// ([`DecodeError::MapTooShort`]), a short scratch or a bad configuration.
///
/// ```
/// use eca_grasp::grasp::{decode_int8_rows, decode_scratch_len, DecodeConfig, QuantRows};
/// let (h, w) = (64, 64);
/// // Output row y of the four heads: [pos row y][cos row y][sin row y][width row y].
/// let mut data = vec![0i8; 4 * h * w];
/// for r in 0..h {
///     data[(r * 4 + 1) * w..(r * 4 + 2) * w].fill(100); // cos 2θ = 1
///     data[(r * 4 + 3) * w..(r * 4 + 4) * w].fill(50); // width 0.2
/// }
/// data[(32 * 4) * w + 30] = 127; // one bright spot in the pos head at (32, 30)
/// let head = |m: usize, scale: f32| QuantRows {
///     data: &data, offset: m * w, row_stride: 4 * w, scale, zero_point: 0,
/// };
/// let mut scratch = vec![0f32; decode_scratch_len(h, w)];
/// let g = decode_int8_rows::<1>(
///     head(0, 0.3), head(1, 0.01), head(2, 0.01), head(3, 0.004),
///     h, w, &mut scratch, &DecodeConfig::DEFAULT,
/// )?;
/// assert_eq!((g[0].row, g[0].col), (32.0, 30.0));
/// assert!((g[0].length - 30.0).abs() < 1e-3);
/// # Ok::<(), eca_grasp::grasp::DecodeError>(())
/// ```
#[allow(clippy::too_many_arguments)]
pub fn decode_int8_rows<const N: usize>(
    q: QuantRows<'_>,
    cos: QuantRows<'_>,
    sin: QuantRows<'_>,
    width: QuantRows<'_>,
    h: usize,
    w: usize,
    scratch: &mut [f32],
    config: &DecodeConfig,
) -> Result<heapless::Vec<Grasp, N>, DecodeError> {
    check_quant(MapKind::Quality, q.scale, q.zero_point)?;
    check_quant(MapKind::Cos, cos.scale, cos.zero_point)?;
    check_quant(MapKind::Sin, sin.scale, sin.zero_point)?;
    check_quant(MapKind::Width, width.scale, width.zero_point)?;
    decode_impl::<N, _>(&q, &cos, &sin, &width, h, w, scratch, config)
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::peaks::tests::old_find_peaks_in_place;
    use super::smooth::tests::old_smooth_map;
    use super::*;
    use std::vec;
    use std::vec::Vec;

    /// SplitMix64: a small deterministic generator for the randomized tests of this module
    /// and its submodules.
    pub(super) struct Rng(pub(super) u64);

    impl Rng {
        pub(super) fn next_u64(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^ (z >> 31)
        }
        /// Uniform in `0..n` (n > 0).
        pub(super) fn below(&mut self, n: usize) -> usize {
            (self.next_u64() % n as u64) as usize
        }
        /// Uniform in `[0, 1)`.
        pub(super) fn unit(&mut self) -> f32 {
            (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
        }
    }

    /// A random finite `h x w` map of one of four kinds: 0 uniform noise in [-1, 2); 1 blocky
    /// plateaus of a few levels (ties everywhere, +0.0 and -0.0 mixed); 2 Gaussian blobs plus
    /// noise, rounded to 1/64 (ties near the maxima); 3 constant 0.5, sometimes with one
    /// higher pixel (the "trivial" image and its neighbour).
    pub(super) fn random_map(rng: &mut Rng, h: usize, w: usize, kind: usize) -> Vec<f32> {
        let mut m = vec![0f32; h * w];
        match kind {
            0 => m.iter_mut().for_each(|v| *v = rng.unit() * 3.0 - 1.0),
            1 => {
                const LEVELS: [f32; 7] = [0.0, -0.0, 0.1, 0.3, 0.3, 0.8, 1.0];
                let (bh, bw) = (1 + rng.below(4), 1 + rng.below(5));
                let (gh, gw) = (h.div_ceil(bh), w.div_ceil(bw));
                let grid: Vec<f32> = (0..gh * gw).map(|_| LEVELS[rng.below(7)]).collect();
                for r in 0..h {
                    for c in 0..w {
                        m[r * w + c] = grid[(r / bh) * gw + c / bw];
                    }
                }
            }
            2 => {
                let blobs: Vec<(f32, f32, f32, f32)> = (0..1 + rng.below(4))
                    .map(|_| {
                        (
                            rng.unit() * h as f32,
                            rng.unit() * w as f32,
                            0.3 + 1.2 * rng.unit(),
                            20.0 + 60.0 * rng.unit(),
                        )
                    })
                    .collect();
                for r in 0..h {
                    for c in 0..w {
                        let mut v = 0.05 * rng.unit();
                        for &(pr, pc, a, s2) in &blobs {
                            let d2 = (r as f32 - pr).powi(2) + (c as f32 - pc).powi(2);
                            v += a * libm::expf(-d2 / s2);
                        }
                        m[r * w + c] = (v * 64.0).round() / 64.0;
                    }
                }
            }
            _ => {
                m.iter_mut().for_each(|v| *v = 0.5);
                if rng.below(2) == 1 {
                    let i = rng.below(h * w);
                    m[i] = 0.9;
                }
            }
        }
        m
    }

    fn grasp_bits(g: &[Grasp]) -> Vec<[u32; 6]> {
        g.iter()
            .map(|g| [g.row, g.col, g.angle, g.length, g.width, g.quality].map(|v| v.to_bits()))
            .collect()
    }

    /// Decoding as it was before the ring: two full maps (the old smoothing and the old peak
    /// finder, copied verbatim in their test modules), then the per-peak angle and width.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn old_decode<const N: usize>(
        q: &[f32],
        cos: &[f32],
        sin: &[f32],
        width: &[f32],
        h: usize,
        w: usize,
        cfg: &DecodeConfig,
    ) -> Vec<Grasp> {
        let n = h * w;
        let kq = GaussKernel::new(cfg.q_sigma, cfg.truncate).unwrap();
        let ka = GaussKernel::new(cfg.angle_sigma, cfg.truncate).unwrap();
        let kw = GaussKernel::new(cfg.width_sigma, cfg.truncate).unwrap();
        let (mut qs, mut tmp) = (vec![0f32; n], vec![0f32; n]);
        old_smooth_map(q, h, w, &kq, cfg.precision, &mut qs, &mut tmp);
        let found = old_find_peaks_in_place::<N>(&mut qs, &mut tmp, h, w, &cfg.peak_params());
        let (cos, sin, width) = (F32Map(cos), F32Map(sin), F32Map(width));
        let angle = AngleMap {
            cos: &cos,
            sin: &sin,
        };
        let width_px = ScaledMap {
            map: &width,
            scale: cfg.width_scale,
        };
        found
            .iter()
            .map(|&(r, c, quality)| {
                let (r, c) = (r as usize, c as usize);
                let len = smooth::smooth_at(&width_px, h, w, &kw, cfg.precision, r, c);
                Grasp {
                    row: r as f32,
                    col: c as f32,
                    angle: smooth::smooth_at(&angle, h, w, &ka, cfg.precision, r, c),
                    length: len,
                    width: len / 2.0,
                    quality,
                }
            })
            .collect()
    }

    #[test]
    fn decode_matches_old_two_map_decode_bit_for_bit() {
        let mut rng = Rng(0x5eed_0003);
        let sizes = [
            (1, 1),
            (5, 3),
            (24, 24),
            (30, 64),
            (64, 30),
            (41, 41),
            (96, 80),
            (10, 100),
        ];
        let mut checked = 0;
        let mut grasps = 0;
        for &(h, w) in &sizes {
            for kind in 0..4 {
                let q = random_map(&mut rng, h, w, kind);
                let cos: Vec<f32> = (0..h * w).map(|_| rng.unit() * 2.0 - 1.0).collect();
                let sin: Vec<f32> = (0..h * w).map(|_| rng.unit() * 2.0 - 1.0).collect();
                let width: Vec<f32> = (0..h * w).map(|_| rng.unit() * 0.5).collect();
                for d in [0usize, 1, 3, 20] {
                    for (eb, thr, num_peaks, precision) in [
                        (d, 0.2f32, 1usize, Precision::F64),
                        (0, 0.2, 16, Precision::F64),
                        (2, -1.0, 16, Precision::F32),
                        (0, 0.6, 5, Precision::F32),
                    ] {
                        let cfg = DecodeConfig {
                            num_peaks,
                            threshold_abs: thr,
                            min_distance: d,
                            exclude_border: eb,
                            precision,
                            ..DecodeConfig::DEFAULT
                        };
                        let old = old_decode::<16>(&q, &cos, &sin, &width, h, w, &cfg);
                        let mut scratch = vec![f32::NAN; decode_scratch_len_for(h, w, &cfg)];
                        let new =
                            decode::<16>(&q, &cos, &sin, &width, h, w, &mut scratch, &cfg).unwrap();
                        assert_eq!(
                            grasp_bits(&new),
                            grasp_bits(&old),
                            "{h}x{w} kind {kind} {cfg:?}"
                        );
                        checked += 1;
                        grasps += old.len();
                    }
                }
            }
        }
        assert_eq!(checked, sizes.len() * 4 * 4 * 4);
        assert!(grasps > checked, "{grasps} grasps in {checked} decodes");
    }

    /// Four random int8 head maps (`h * w` each) and their quantization, the quality map
    /// with blobs so that there are peaks.
    fn int8_heads(rng: &mut Rng, h: usize, w: usize) -> [(Vec<i8>, f32, i32); 4] {
        let qf = random_map(rng, h, w, 2);
        let q8 = qf
            .iter()
            .map(|&v| ((v / 0.01).round() as i32 - 100).clamp(-128, 127) as i8)
            .collect();
        let mut noise = || {
            (0..h * w)
                .map(|_| rng.next_u64() as i8)
                .collect::<Vec<i8>>()
        };
        [
            (q8, 0.01, -100),
            (noise(), 1.0 / 127.0, 0),
            (noise(), 1.0 / 127.0, 3),
            (noise(), 0.002, -128),
        ]
    }

    #[test]
    fn int8_rows_equal_int8_on_contiguous_maps() {
        let mut rng = Rng(0x5eed_0004);
        let (mut compared, mut grasps) = (0, 0);
        for &(h, w) in &[(1, 1), (8, 5), (40, 40), (64, 48), (23, 90), (50, 1)] {
            let heads = int8_heads(&mut rng, h, w);
            let contiguous = |m: usize| QuantMap {
                data: &heads[m].0,
                scale: heads[m].1,
                zero_point: heads[m].2,
            };
            // Three layouts: the streaming schedule's interleaved rows; interleaved with
            // padding around each row and before the first; the four maps one after another.
            let (pre, lpad, rpad) = (7, 2, 3);
            let layouts: [(usize, [usize; 4], usize); 3] = [
                (4 * w, [0, w, 2 * w, 3 * w], 4 * h * w),
                (
                    lpad + 4 * w + rpad,
                    [0, 1, 2, 3].map(|m| pre + lpad + m * w),
                    pre + h * (lpad + 4 * w + rpad),
                ),
                (w, [0, 1, 2, 3].map(|m| m * h * w), 4 * h * w),
            ];
            for (stride, offsets, len) in layouts {
                // Garbage in the unused bytes.
                let mut data: Vec<i8> = (0..len).map(|_| rng.next_u64() as i8).collect();
                for (m, &off) in offsets.iter().enumerate() {
                    for r in 0..h {
                        let dst = off + r * stride;
                        data[dst..dst + w].copy_from_slice(&heads[m].0[r * w..(r + 1) * w]);
                    }
                }
                let rows = |m: usize| QuantRows {
                    data: &data,
                    offset: offsets[m],
                    row_stride: stride,
                    scale: heads[m].1,
                    zero_point: heads[m].2,
                };
                for r in 0..h {
                    for c in 0..w {
                        for m in 0..4 {
                            assert_eq!(
                                rows(m).dequantize(r, c).to_bits(),
                                contiguous(m).dequantize(r * w + c).to_bits()
                            );
                        }
                    }
                }
                for cfg in [
                    DecodeConfig::DEFAULT,
                    DecodeConfig {
                        num_peaks: 8,
                        min_distance: 3,
                        exclude_border: 1,
                        ..DecodeConfig::DEFAULT
                    },
                    DecodeConfig {
                        num_peaks: 8,
                        min_distance: 0,
                        exclude_border: 2,
                        threshold_abs: 0.5,
                        precision: Precision::F32,
                        ..DecodeConfig::DEFAULT
                    },
                ] {
                    let mut scratch = vec![f32::NAN; decode_scratch_len_for(h, w, &cfg)];
                    let a = decode_int8::<8>(
                        contiguous(0),
                        contiguous(1),
                        contiguous(2),
                        contiguous(3),
                        h,
                        w,
                        &mut scratch,
                        &cfg,
                    )
                    .unwrap();
                    scratch.fill(f32::NAN);
                    let b = decode_int8_rows::<8>(
                        rows(0),
                        rows(1),
                        rows(2),
                        rows(3),
                        h,
                        w,
                        &mut scratch,
                        &cfg,
                    )
                    .unwrap();
                    assert_eq!(grasp_bits(&b), grasp_bits(&a), "{h}x{w} stride {stride}");
                    compared += 1;
                    grasps += a.len();
                }
            }
        }
        assert_eq!(compared, 6 * 3 * 3);
        assert!(grasps > compared, "{grasps} grasps in {compared} decodes");
    }

    #[test]
    fn scratch_too_small_for_config() {
        let (h, w) = (100, 100);
        let heads = int8_heads(&mut Rng(0x5eed_0005), h, w);
        let qm = |m: usize| QuantMap {
            data: &heads[m].0,
            scale: heads[m].1,
            zero_point: heads[m].2,
        };
        let qr = |m: usize| QuantRows {
            data: &heads[m].0,
            offset: 0,
            row_stride: w,
            scale: heads[m].1,
            zero_point: heads[m].2,
        };
        let f: Vec<Vec<f32>> = (0..4)
            .map(|m| (0..h * w).map(|i| qm(m).dequantize(i)).collect())
            .collect();
        let default_len = decode_scratch_len(h, w);
        assert_eq!(default_len, h * w + 41 * w);
        assert_eq!(
            decode_scratch_len_for(h, w, &DecodeConfig::DEFAULT),
            default_len
        );
        for (d, ring) in [
            (0usize, 1usize),
            (1, 3),
            (20, 41),
            (30, 61),
            (60, 100),
            (1000, 100),
        ] {
            let cfg = DecodeConfig {
                min_distance: d,
                exclude_border: 0,
                num_peaks: 4,
                ..DecodeConfig::DEFAULT
            };
            let need = decode_scratch_len_for(h, w, &cfg);
            assert_eq!(need, h * w + ring * w, "d {d}");
            let mut scratch = vec![0f32; need];
            // Exactly enough works, one less does not: for every entry point.
            let all = |s: &mut [f32]| {
                [
                    decode::<4>(&f[0], &f[1], &f[2], &f[3], h, w, s, &cfg),
                    decode_int8::<4>(qm(0), qm(1), qm(2), qm(3), h, w, s, &cfg),
                    decode_int8_rows::<4>(qr(0), qr(1), qr(2), qr(3), h, w, s, &cfg),
                ]
            };
            let ok = all(&mut scratch);
            assert!(ok.iter().all(|r| r.is_ok()), "d {d}: {ok:?}");
            assert!(ok.iter().all(|r| r == &ok[0]));
            for r in all(&mut scratch[..need - 1]) {
                assert_eq!(
                    r,
                    Err(DecodeError::ScratchTooSmall {
                        need,
                        have: need - 1
                    })
                );
            }
        }
        // The default-sized scratch is too small for a wider window.
        let mut scratch = vec![0f32; default_len];
        let wide = DecodeConfig {
            min_distance: 21,
            ..DecodeConfig::DEFAULT
        };
        assert_eq!(
            decode_int8_rows::<1>(qr(0), qr(1), qr(2), qr(3), h, w, &mut scratch, &wide),
            Err(DecodeError::ScratchTooSmall {
                need: h * w + 43 * w,
                have: default_len
            })
        );
        // Maps with fewer rows than the window need only their rows.
        assert_eq!(decode_scratch_len(10, 7), 10 * 7 + 10 * 7);
    }

    #[test]
    fn bad_rows_are_errors_not_panics() {
        let (h, w) = (6, 5);
        let data = vec![1i8; 4 * h * w];
        let good = |m: usize| QuantRows {
            data: &data,
            offset: m * w,
            row_stride: 4 * w,
            scale: 0.1,
            zero_point: 0,
        };
        let cfg = DecodeConfig::DEFAULT;
        let mut scratch = vec![0f32; decode_scratch_len(h, w)];
        let mut dec = |maps: [QuantRows<'_>; 4], h: usize, w: usize| {
            decode_int8_rows::<1>(maps[0], maps[1], maps[2], maps[3], h, w, &mut scratch, &cfg)
        };
        let g = [good(0), good(1), good(2), good(3)];
        assert!(dec(g, h, w).is_ok());
        // Row stride below the width.
        let mut m = g;
        m[2].row_stride = w - 1;
        assert_eq!(
            dec(m, h, w),
            Err(DecodeError::BadRowStride {
                map: MapKind::Sin,
                row_stride: w - 1,
                w
            })
        );
        m[2].row_stride = 0;
        assert!(matches!(
            dec(m, h, w),
            Err(DecodeError::BadRowStride { row_stride: 0, .. })
        ));
        // The last row of the width head ends exactly at the end of the data; one element
        // further is out of range.
        let mut m = g;
        m[3].offset += 1;
        assert_eq!(
            dec(m, h, w),
            Err(DecodeError::MapTooShort {
                map: MapKind::Width,
                need: 4 * h * w + 1,
                found: 4 * h * w
            })
        );
        let mut m = g;
        m[0].data = &data[..4 * h * w - 3 * w - 1];
        assert!(matches!(
            dec(m, h, w),
            Err(DecodeError::MapTooShort {
                map: MapKind::Quality,
                ..
            })
        ));
        // Overflowing layouts.
        let mut m = g;
        m[1].offset = usize::MAX;
        assert_eq!(
            dec(m, h, w),
            Err(DecodeError::MapTooShort {
                map: MapKind::Cos,
                need: usize::MAX,
                found: 4 * h * w
            })
        );
        let mut m = g;
        m[1].row_stride = usize::MAX / 2;
        assert!(matches!(
            dec(m, h, w),
            Err(DecodeError::MapTooShort {
                map: MapKind::Cos,
                need: usize::MAX,
                ..
            })
        ));
        // Empty data, empty and oversized maps, a too-wide map.
        let mut m = g;
        m[0].data = &[];
        assert!(matches!(
            dec(m, h, w),
            Err(DecodeError::MapTooShort { found: 0, .. })
        ));
        assert!(matches!(dec(g, 0, w), Err(DecodeError::EmptyMap { .. })));
        assert!(matches!(dec(g, h, 0), Err(DecodeError::EmptyMap { .. })));
        assert!(matches!(
            dec(g, 70_000, w),
            Err(DecodeError::MapTooLarge { .. })
        ));
        assert!(matches!(
            dec(g, h, 4 * w + 1),
            Err(DecodeError::BadRowStride {
                map: MapKind::Quality,
                ..
            })
        ));
        // One row: the stride only needs to be the width.
        let one = QuantRows {
            data: &data[..w],
            offset: 0,
            row_stride: w,
            ..g[0]
        };
        assert!(dec([one; 4], 1, w).is_ok());
        // Bad quantization, as for contiguous maps.
        let mut m = g;
        m[3].zero_point = 128;
        assert!(matches!(
            dec(m, h, w),
            Err(DecodeError::BadQuant {
                map: MapKind::Width,
                zero_point: 128,
                ..
            })
        ));
        let mut m = g;
        m[1].scale = f32::NAN;
        assert!(matches!(
            dec(m, h, w),
            Err(DecodeError::BadQuant {
                map: MapKind::Cos,
                ..
            })
        ));
        // The new errors print.
        extern crate alloc;
        use alloc::string::ToString;
        let e = DecodeError::BadRowStride {
            map: MapKind::Sin,
            row_stride: 3,
            w: 5,
        };
        assert!(e.to_string().contains("row stride 3"));
        let e = DecodeError::MapTooShort {
            map: MapKind::Width,
            need: 9,
            found: 8,
        };
        assert!(e.to_string().contains("width map has 8 elements"));
    }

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
        assert_eq!(decode_scratch_bytes(224, 224), (224 * 224 + 41 * 224) * 4);
    }
}
