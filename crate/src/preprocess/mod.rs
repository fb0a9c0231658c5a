//! Pre-processing (DESIGN 4): a raw RGB-D camera frame in, the network's input out, with no
//! heap and no f32 image in RAM: the one definition the host tool (calibration, `eval`,
//! `detect`) and the firmware share.
//!
//! * **Input**: a [`Frame`] of a colour image ([`ColourImage`]: RGB888 or RGB565, any row
//!   stride) and / or a depth image ([`DepthImage`]: f32 metres or z16 counts with a depth
//!   scale), the same size. The graph's input channels pick what is read: 1 = depth, 3 = RGB,
//!   4 = depth, R, G, B.
//! * **Crop**: a window of the network's input size, [`Crop::Centre`] of the frame for a live
//!   camera (DESIGN 4), [`Crop::CentredOn`] a point and clamped into the frame (the dataset
//!   evaluation), or [`Crop::At`] an origin.
//! * **Depth**: `clip(d - mean, -1, 1)` with the mean over the window's valid pixels; an
//!   invalid pixel (non-finite f32, z16 0) is left out of the mean and becomes 0 (the mean)
//!   after centring. **RGB**: `v / 255` minus the single mean of the window's three
//!   channels.
//! * **Output**: [`to_int8`] writes the quantized HWC int8 tensor the runners read;
//!   [`to_f32`] writes the f32 CHW tensor the float reference reads.
//!
//! # Identical bytes on every target
//!
//! Every value is computed in f32 (or f64 for one mean, below) by IEEE-754 additions,
//! subtractions, multiplications and divisions in one fixed order, with no transcendental
//! function and no fused multiply-add (Rust never contracts), and rounded to int8 by
//! [`QuantParams::quantize`] (`libm::roundf`, exact). The Cortex-M7 FPU and x86-64 SSE
//! compute these operations correctly rounded, so host and device give the same bits:
//!
//! * the depth mean, when every window pixel is valid, is NumPy's: the window in row-major
//!   chunks of 8192 values, each summed pairwise in f32 ([`crate::pairwise`]) into an f32
//!   accumulator, divided by the count in f32; with invalid pixels, the f64 sum of the valid
//!   ones (left to right) divided by their count, rounded to f32 (f64 is IEEE in software
//!   on a single-precision FPU);
//! * the RGB mean is the pairwise f32 sum of `v as f32 / 255.0` over the HWC window, divided
//!   by the count in f32;
//! * an int8 RGB value depends on `v` only, so [`to_int8`] evaluates the formula once per
//!   `v` into a 256-entry table per frame and looks pixels up (the same bytes, fewer
//!   instructions).
//!
//! So `to_int8(frame) == quantize(to_f32(frame))` element for element, and both reproduce
//! the NumPy reference input to the bit on the Cornell images (tested on all 50).
//!
//! ```
//! use eca_grasp::graph::Shape;
//! use eca_grasp::preprocess::{to_int8, ColourFormat, ColourImage, Crop, DepthFormat, DepthImage, Frame};
//! use eca_grasp::quant::QuantParams;
//!
//! // An 8 x 6 RGB565 + z16 frame (millimetres), cropped to the network's 4 x 4 input.
//! let colour = [0x00u8, 0xf8].repeat(8 * 6); // pure red: little-endian 0xf800
//! let depth: Vec<u8> = (0..8 * 6).flat_map(|i: u16| (500 + i).to_le_bytes()).collect();
//! let frame = Frame {
//!     colour: Some(ColourImage::new(&colour, 8, 6, ColourFormat::Rgb565Le)?),
//!     depth: Some(DepthImage::new(&depth, 8, 6, DepthFormat::Z16Le { metres_per_unit: 0.001 })?),
//! };
//! let mut input = [0i8; 4 * 4 * 4];
//! let window = to_int8(&frame, Crop::Centre, Shape::new(4, 4, 4), QuantParams::new(1.0 / 128.0, 0), &mut input)?;
//! assert_eq!((window.top, window.left), (1, 2));
//! # Ok::<(), eca_grasp::preprocess::PreprocessError>(())
//! ```

#![forbid(unsafe_code)]

mod camera;
mod image;

use core::fmt;

use crate::graph::Shape;
use crate::pairwise::numpy_pairwise_sum_by;
use crate::quant::QuantParams;

pub use camera::{CameraFileError, CAMERA_FILE_HEADER, CAMERA_FILE_MAGIC, CAMERA_FILE_VERSION};
pub use image::{rgb565, ColourFormat, ColourImage, DepthFormat, DepthImage};

#[cfg(feature = "std")]
pub use camera::encode_camera_file;
pub use camera::parse_camera_file;

/// Which image of a frame an error is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum ImageKind {
    /// The colour image.
    Colour,
    /// The depth image.
    Depth,
}

impl fmt::Display for ImageKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ImageKind::Colour => "colour",
            ImageKind::Depth => "depth",
        })
    }
}

/// Why a frame cannot be pre-processed.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum PreprocessError {
    /// The network's input has a channel count other than 1 (depth), 3 (RGB) or 4 (RGB-D).
    Channels {
        /// The input's channel count.
        channels: usize,
    },
    /// The network reads an image the frame does not have.
    MissingImage {
        /// The missing image.
        what: ImageKind,
    },
    /// An image of width or height 0.
    EmptyImage {
        /// The image.
        what: ImageKind,
    },
    /// An image whose row of pixels, `width * bytes per pixel`, does not fit a `usize`.
    RowTooLong {
        /// The image.
        what: ImageKind,
        /// The width given, in pixels.
        width: usize,
        /// Bytes per pixel of its format.
        bytes_per_pixel: usize,
    },
    /// A row stride smaller than a row of pixels.
    StrideTooSmall {
        /// The image.
        what: ImageKind,
        /// The stride given, in bytes.
        stride: usize,
        /// Bytes one row of pixels takes.
        min: usize,
    },
    /// A buffer shorter than the width, height, stride and pixel format need.
    BufferTooShort {
        /// The image.
        what: ImageKind,
        /// Bytes needed.
        needed: usize,
        /// Bytes given.
        found: usize,
    },
    /// The colour and depth images differ in size.
    SizeMismatch {
        /// Colour width and height.
        colour: (usize, usize),
        /// Depth width and height.
        depth: (usize, usize),
    },
    /// The crop window does not lie inside the frame.
    CropOutside {
        /// Window top row (for [`Crop::At`]; the centred crops report where they would start).
        top: usize,
        /// Window left column.
        left: usize,
        /// Window height (the network's input height).
        height: usize,
        /// Window width.
        width: usize,
        /// Frame width.
        frame_width: usize,
        /// Frame height.
        frame_height: usize,
    },
    /// No pixel of the crop window has a depth reading.
    NoValidDepth,
    /// The depth mean over the window is not finite (readings near the f32 range).
    DepthOutOfRange,
    /// A z16 depth scale that is zero, negative, NaN, infinite, or makes 65535 counts
    /// overflow.
    DepthScale,
    /// Input quantization with a scale that is not finite and positive, or a zero point
    /// outside the input precision's (int8: -128..=127; int16: 0).
    InputQuant,
    /// The output buffer is not the network input's size.
    OutputLength {
        /// Values the input tensor has.
        needed: usize,
        /// Values the buffer has.
        found: usize,
    },
}

impl fmt::Display for PreprocessError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use PreprocessError::*;
        match *self {
            Channels { channels } => write!(
                f,
                "the network's input has {channels} channels; pre-processing gives 1 (depth), 3 (RGB) or 4 (RGB-D)"
            ),
            MissingImage { what } => write!(f, "the network reads a {what} image the frame does not have"),
            EmptyImage { what } => write!(f, "the {what} image has no pixels (width or height 0)"),
            RowTooLong { what, width, bytes_per_pixel } => write!(
                f,
                "the {what} image's rows of {width} pixels of {bytes_per_pixel} bytes do not fit in memory"
            ),
            StrideTooSmall { what, stride, min } => write!(
                f,
                "the {what} image's row stride {stride} is smaller than a row of pixels ({min} bytes)"
            ),
            BufferTooShort { what, needed, found } => write!(
                f,
                "the {what} buffer holds {found} bytes, its width, height and stride need {needed}"
            ),
            SizeMismatch { colour, depth } => write!(
                f,
                "the colour image is {} x {}, the depth image {} x {}",
                colour.0, colour.1, depth.0, depth.1
            ),
            CropOutside { top, left, height, width, frame_width, frame_height } => write!(
                f,
                "the {width} x {height} crop at row {top}, column {left} does not fit the {frame_width} x {frame_height} frame"
            ),
            NoValidDepth => f.write_str("no pixel of the crop window has a depth reading"),
            DepthOutOfRange => f.write_str("the mean depth of the crop window is not finite"),
            DepthScale => f.write_str(
                "the depth scale must be a finite positive number of metres per unit (65535 units finite)",
            ),
            InputQuant => f.write_str(
                "the input quantization scale is not finite and positive, or its zero point is outside the precision (int16: 0)",
            ),
            OutputLength { needed, found } => write!(
                f,
                "the input buffer holds {found} values, the network's input {needed}"
            ),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for PreprocessError {}

/// A camera frame: the images the network's input channels need (the others may be `None`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame<'a> {
    /// The colour image (for 3 and 4 input channels).
    pub colour: Option<ColourImage<'a>>,
    /// The depth image (for 1 and 4 input channels).
    pub depth: Option<DepthImage<'a>>,
}

/// Where the crop window lies in the frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Crop {
    /// Centred on the frame (DESIGN 4 for a live camera frame): [`Crop::CentredOn`] the
    /// point `(height / 2, width / 2)`.
    Centre,
    /// Centred on `(row, col)` and clamped into the frame (the dataset evaluation, on the
    /// ground truth's centre): `left = max(0, min(col - w / 2, frame width - w))`, likewise
    /// `top`. A window larger than the frame is [`PreprocessError::CropOutside`].
    CentredOn {
        /// Centre row.
        row: i64,
        /// Centre column.
        col: i64,
    },
    /// The window with this top-left corner; it must lie inside the frame.
    At {
        /// Top row.
        top: usize,
        /// Left column.
        left: usize,
    },
}

/// The crop window in frame coordinates.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Window {
    /// Top row.
    pub top: usize,
    /// Left column.
    pub left: usize,
    /// Rows (the network's input height).
    pub height: usize,
    /// Columns (the network's input width).
    pub width: usize,
}

impl Crop {
    /// The `height x width` window of this crop in a `frame_width x frame_height` frame.
    pub fn window(
        self,
        height: usize,
        width: usize,
        frame_width: usize,
        frame_height: usize,
    ) -> Result<Window, PreprocessError> {
        let clamp = |c: i64, size: usize, extent: usize| -> usize {
            let hi = extent as i64 - size as i64;
            (c.saturating_sub((size / 2) as i64)).min(hi).max(0) as usize
        };
        let (top, left) = match self {
            Crop::Centre => (
                clamp((frame_height / 2) as i64, height, frame_height),
                clamp((frame_width / 2) as i64, width, frame_width),
            ),
            Crop::CentredOn { row, col } => (
                clamp(row, height, frame_height),
                clamp(col, width, frame_width),
            ),
            Crop::At { top, left } => (top, left),
        };
        let fits = |o: usize, size: usize, extent: usize| {
            o.checked_add(size).is_some_and(|end| end <= extent)
        };
        if height == 0
            || width == 0
            || !fits(top, height, frame_height)
            || !fits(left, width, frame_width)
        {
            return Err(PreprocessError::CropOutside {
                top,
                left,
                height,
                width,
                frame_width,
                frame_height,
            });
        }
        Ok(Window {
            top,
            left,
            height,
            width,
        })
    }
}

/// Elements NumPy's buffered iterator copies per chunk when it reduces a non-contiguous view
/// (`np.getbufsize()`): the depth mean sums the window in chunks of this many values.
pub const NUMPY_BUFSIZE: usize = 8192;

/// The per-frame statistics of the window: the means the normalisation subtracts.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Stats {
    /// The window, in frame coordinates.
    pub window: Window,
    /// Mean depth over the window's valid pixels (metres), when depth is read.
    pub depth_mean: Option<f32>,
    /// Mean of `v / 255` over the window's three colour channels, when colour is read.
    pub rgb_mean: Option<f32>,
}

/// The images `channels` input channels read: `(depth, colour)`.
fn images<'f, 'a>(
    frame: &'f Frame<'a>,
    channels: usize,
) -> Result<(Option<&'f DepthImage<'a>>, Option<&'f ColourImage<'a>>), PreprocessError> {
    let (need_depth, need_colour) = match channels {
        1 => (true, false),
        3 => (false, true),
        4 => (true, true),
        _ => return Err(PreprocessError::Channels { channels }),
    };
    let depth = if need_depth {
        Some(frame.depth.as_ref().ok_or(PreprocessError::MissingImage {
            what: ImageKind::Depth,
        })?)
    } else {
        None
    };
    let colour = if need_colour {
        Some(frame.colour.as_ref().ok_or(PreprocessError::MissingImage {
            what: ImageKind::Colour,
        })?)
    } else {
        None
    };
    if let (Some(d), Some(c)) = (depth, colour) {
        if (d.width(), d.height()) != (c.width(), c.height()) {
            return Err(PreprocessError::SizeMismatch {
                colour: (c.width(), c.height()),
                depth: (d.width(), d.height()),
            });
        }
    }
    Ok((depth, colour))
}

/// The window and means of `frame` for a network input of shape `input` (channels, height,
/// width): the part of the pre-processing that reads the whole window before the first value
/// can be written.
pub fn stats(frame: &Frame<'_>, crop: Crop, input: Shape) -> Result<Stats, PreprocessError> {
    let (depth, colour) = images(frame, input.c)?;
    let (fw, fh) = match (depth, colour) {
        (Some(d), _) => (d.width(), d.height()),
        (None, Some(c)) => (c.width(), c.height()),
        (None, None) => return Err(PreprocessError::Channels { channels: input.c }),
    };
    let window = crop.window(input.h, input.w, fw, fh)?;
    let depth_mean = depth.map(|d| depth_mean(d, window)).transpose()?;
    let rgb_mean = colour.map(|c| rgb_mean(c, window));
    Ok(Stats {
        window,
        depth_mean,
        rgb_mean,
    })
}

/// The depth mean of the window (see the module documentation for the summation order).
fn depth_mean(d: &DepthImage<'_>, w: Window) -> Result<f32, PreprocessError> {
    let n = w.height * w.width;
    let at = |i: usize| d.metres(w.top + i / w.width, w.left + i % w.width);
    let valid = (0..n).filter(|&i| at(i).is_some()).count();
    let mean = if valid == 0 {
        return Err(PreprocessError::NoValidDepth);
    } else if valid == n {
        let mut acc = 0f32;
        let mut start = 0;
        while start < n {
            let len = NUMPY_BUFSIZE.min(n - start);
            acc += numpy_pairwise_sum_by(len, |k| at(start + k).unwrap_or(0.0));
            start += len;
        }
        acc / n as f32
    } else {
        let mut s = 0f64;
        for i in 0..n {
            if let Some(v) = at(i) {
                s += v as f64;
            }
        }
        (s / valid as f64) as f32
    };
    if !mean.is_finite() {
        return Err(PreprocessError::DepthOutOfRange);
    }
    Ok(mean)
}

/// The RGB mean of the window: pairwise f32 sum of `v / 255` over the HWC window.
fn rgb_mean(c: &ColourImage<'_>, w: Window) -> f32 {
    let n = 3 * w.height * w.width;
    let sum = numpy_pairwise_sum_by(n, |i| {
        let p = i / 3;
        c.rgb(w.top + p / w.width, w.left + p % w.width)[i % 3] as f32 / 255.0
    });
    sum / n as f32
}

/// The normalised depth value of a pixel: `clip(d - mean, -1, 1)`, 0 without a reading.
#[inline]
fn depth_value(d: Option<f32>, mean: f32) -> f32 {
    match d {
        Some(v) => (v - mean).clamp(-1.0, 1.0),
        None => 0.0,
    }
}

/// The normalised colour value of an 8-bit sample: `v / 255 - mean`.
#[inline]
fn colour_value(v: u8, mean: f32) -> f32 {
    v as f32 / 255.0 - mean
}

/// Pre-processes `frame` into the f32 CHW tensor of shape `input` (depth plane first, then
/// R, G, B; the channels present only) that the float reference reads. Returns the window.
pub fn to_f32(
    frame: &Frame<'_>,
    crop: Crop,
    input: Shape,
    out: &mut [f32],
) -> Result<Window, PreprocessError> {
    if out.len() != input.len() {
        return Err(PreprocessError::OutputLength {
            needed: input.len(),
            found: out.len(),
        });
    }
    let st = stats(frame, crop, input)?;
    let w = st.window;
    let plane = w.height * w.width;
    let mut ch = 0;
    if let (Some(d), Some(mean)) = (frame.depth.as_ref(), st.depth_mean) {
        for y in 0..w.height {
            for x in 0..w.width {
                out[y * w.width + x] = depth_value(d.metres(w.top + y, w.left + x), mean);
            }
        }
        ch = 1;
    }
    if let (Some(c), Some(mean)) = (frame.colour.as_ref(), st.rgb_mean) {
        for y in 0..w.height {
            for x in 0..w.width {
                let px = c.rgb(w.top + y, w.left + x);
                for (k, &v) in px.iter().enumerate() {
                    out[(ch + k) * plane + y * w.width + x] = colour_value(v, mean);
                }
            }
        }
    }
    Ok(w)
}

fn check_quant(q: QuantParams) -> Result<(), PreprocessError> {
    if !(q.scale.is_finite() && q.scale > 0.0 && (-128..=127).contains(&q.zero_point)) {
        return Err(PreprocessError::InputQuant);
    }
    Ok(())
}

/// Pre-processes `frame` straight into the quantized HWC int8 tensor of shape `input` that
/// the runners read (`q`: the model's input quantization). Every byte equals
/// `q.quantize` of the [`to_f32`] value at the same place. Returns the window.
pub fn to_int8(
    frame: &Frame<'_>,
    crop: Crop,
    input: Shape,
    q: QuantParams,
    out: &mut [i8],
) -> Result<Window, PreprocessError> {
    if out.len() != input.len() {
        return Err(PreprocessError::OutputLength {
            needed: input.len(),
            found: out.len(),
        });
    }
    check_quant(q)?;
    quantized(frame, crop, input, out, |v| q.quantize(v))
}

/// [`to_int8`] for a model whose input is int16 (TFLite's 16x8 scheme: `q`'s zero point is
/// 0): every value equals `q.quantize16` of the [`to_f32`] value at the same place.
pub fn to_int16(
    frame: &Frame<'_>,
    crop: Crop,
    input: Shape,
    q: QuantParams,
    out: &mut [i16],
) -> Result<Window, PreprocessError> {
    if out.len() != input.len() {
        return Err(PreprocessError::OutputLength {
            needed: input.len(),
            found: out.len(),
        });
    }
    if !(q.scale.is_finite() && q.scale > 0.0 && q.zero_point == 0) {
        return Err(PreprocessError::InputQuant);
    }
    quantized(frame, crop, input, out, |v| q.quantize16(v))
}

/// What [`to_int8`] and [`to_int16`] share: each normalised value of the window, through
/// `quantize`, into `out` (of the input's length, checked by the callers) in HWC order.
#[inline(always)]
fn quantized<T: Copy + Default>(
    frame: &Frame<'_>,
    crop: Crop,
    input: Shape,
    out: &mut [T],
    quantize: impl Fn(f32) -> T,
) -> Result<Window, PreprocessError> {
    let st = stats(frame, crop, input)?;
    let w = st.window;
    let c = input.c;
    let depth = frame.depth.as_ref().zip(st.depth_mean);
    let colour = frame.colour.as_ref().zip(st.rgb_mean);
    let mut lut = [T::default(); 256];
    if let Some((_, mean)) = colour {
        for (v, l) in lut.iter_mut().enumerate() {
            *l = quantize(colour_value(v as u8, mean));
        }
    }
    let off = usize::from(depth.is_some());
    for y in 0..w.height {
        let row = &mut out[y * w.width * c..][..w.width * c];
        for (x, px) in row.chunks_exact_mut(c).enumerate() {
            if let Some((d, mean)) = depth {
                px[0] = quantize(depth_value(d.metres(w.top + y, w.left + x), mean));
            }
            if let Some((img, _)) = colour {
                let rgb = img.rgb(w.top + y, w.left + x);
                px[off] = lut[rgb[0] as usize];
                px[off + 1] = lut[rgb[1] as usize];
                px[off + 2] = lut[rgb[2] as usize];
            }
        }
    }
    Ok(w)
}

/// Quantizes an f32 CHW tensor of shape `shape` into HWC int8 (`q.quantize` per value): the
/// layout change and rounding [`to_int8`] applies, for inputs that are already tensors.
pub fn quantize_chw(
    data: &[f32],
    shape: Shape,
    q: QuantParams,
    out: &mut [i8],
) -> Result<(), PreprocessError> {
    if data.len() != shape.len() || out.len() != shape.len() {
        return Err(PreprocessError::OutputLength {
            needed: shape.len(),
            found: if data.len() != shape.len() {
                data.len()
            } else {
                out.len()
            },
        });
    }
    check_quant(q)?;
    for c in 0..shape.c {
        for y in 0..shape.h {
            for x in 0..shape.w {
                out[(y * shape.w + x) * shape.c + c] =
                    q.quantize(data[(c * shape.h + y) * shape.w + x]);
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests;
