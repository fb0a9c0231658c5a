//! Cornell grasping dataset I/O and evaluation pre-processing (DESIGN sections 3 and 4), as the
//! reference (GR-ConvNet's `cornell_data.py`, `grasp.py`, `image.py`) does it:
//!
//! - a sample is `pcdXXXXr.png` (RGB8), `pcdXXXXd.tiff` (float32 depth) and
//!   `pcdXXXXcpos.txt` (positive rectangles), with an optional `pcdXXXXcneg.txt`;
//! - rectangle files hold 4 lines `x y` (column, row) per rectangle; points become
//!   `[round(y), round(x)]` with Python's round-half-to-even; a rectangle with a NaN is skipped;
//! - the evaluation crop is centred on the truncated mean of all ground-truth corner points,
//!   clamped into the image;
//! - depth: `clip(d - mean(d), -1, 1)` over the crop; RGB: `/ 255` minus the single mean of the
//!   crop's three channels: computed by the runtime crate's one definition,
//!   [`eca_grasp::preprocess`] (the same code the firmware runs), bit-identical with the
//!   reference input; this module only reads files and builds the frame it takes
//!   ([`RawImages`]).
//!
//! Missing depth: the reference has no handling (the Cornell TIFFs hold none). Non-finite
//! depth pixels are left out of the mean and set to 0 (the crop's mean depth) after centring,
//! so NaN never reaches the network; a crop without any finite depth is an error.
//!
//! ```no_run
//! use quantize_tool::cornell::{discover, load_input};
//! let samples = discover(std::path::Path::new("../shared/cornell"))?;
//! let prepared = load_input(&samples[0], 4, 224)?;
//! assert_eq!(prepared.input.shape.c, 4);
//! # Ok::<(), quantize_tool::cornell::CornellError>(())
//! ```

use std::io;
use std::path::{Path, PathBuf};

use eca_grasp::float_ref::Tensor;
use eca_grasp::graph::Shape;
use eca_grasp::grasp::GraspRect;
use eca_grasp::preprocess::{
    self, ColourFormat, ColourImage, Crop, DepthFormat, Frame, PreprocessError,
};
use eca_grasp::quant::QuantParams;

/// A rectangle as read from a Cornell file: four `[row, col]` integer corners (full image).
pub type RectPoints = [[i32; 2]; 4];

/// Cornell I/O and pre-processing errors; every variant names the file or folder concerned.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CornellError {
    /// A folder or file could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// The OS error.
        source: io::Error,
    },
    /// The dataset folder holds no sample.
    #[error("no Cornell samples (pcdXXXXcpos.txt with pcdXXXXr.png and pcdXXXXd.tiff) under {}", .0.display())]
    NoSamples(PathBuf),
    /// A `cpos.txt` exists but its image or depth file does not.
    #[error("incomplete sample {stem}: {} is missing", missing.display())]
    MissingFile {
        /// The sample stem (`pcd0100`).
        stem: String,
        /// The missing file.
        missing: PathBuf,
    },
    /// A rectangle file line is not `x y` with two numbers.
    #[error("{}:{line}: {msg}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What was wrong, with the text found.
        msg: String,
    },
    /// A PNG could not be decoded.
    #[error("{}: cannot decode PNG: {msg}", path.display())]
    Png {
        /// The file.
        path: PathBuf,
        /// The decoder's message.
        msg: String,
    },
    /// A TIFF could not be decoded.
    #[error("{}: cannot decode TIFF: {msg}", path.display())]
    Tiff {
        /// The file.
        path: PathBuf,
        /// The decoder's message.
        msg: String,
    },
    /// An image decoded, but is not what the dataset format says.
    #[error("{}: found {found}, expected {expected}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What the file holds.
        found: String,
        /// What is accepted.
        expected: &'static str,
    },
    /// RGB and depth images of one sample differ in size.
    #[error("{stem}: RGB is {rgb:?} (w x h), depth is {depth:?}")]
    SizeMismatch {
        /// The sample stem.
        stem: String,
        /// RGB width and height.
        rgb: (usize, usize),
        /// Depth width and height.
        depth: (usize, usize),
    },
    /// The crop is larger than the image.
    #[error("{}: crop {size} x {size} does not fit the {width} x {height} image", path.display())]
    CropTooLarge {
        /// The file.
        path: PathBuf,
        /// Crop side.
        size: usize,
        /// Image width.
        width: usize,
        /// Image height.
        height: usize,
    },
    /// A sample has no usable positive rectangle (the crop centre is undefined).
    #[error("{}: no ground-truth rectangle", .0.display())]
    NoRects(PathBuf),
    /// The depth crop holds no finite value.
    #[error("{}: no finite depth value in the crop", .0.display())]
    NoValidDepth(PathBuf),
    /// [`prepare`] was not given an image its channel count needs.
    #[error("{stem}: a {channels}-channel input needs the {what} image, none was given")]
    MissingImage {
        /// The sample stem.
        stem: String,
        /// Channels asked for.
        channels: usize,
        /// `"depth"` or `"RGB"`.
        what: &'static str,
    },
    /// The frame cannot be pre-processed ([`eca_grasp::preprocess`]'s typed error).
    #[error("{stem}: {error}")]
    Preprocess {
        /// The sample stem or file.
        stem: String,
        /// What is wrong.
        error: PreprocessError,
    },
    /// An image whose header gives a size over [`MAX_FRAME_SIDE`] on a side (refused before
    /// it is decoded).
    #[error(
        "{}: a {width} x {height} image, larger than the {MAX_FRAME_SIDE} x {MAX_FRAME_SIDE} frames this tool reads",
        path.display()
    )]
    FrameTooLarge {
        /// The file.
        path: PathBuf,
        /// Width from the header.
        width: u64,
        /// Height from the header.
        height: u64,
    },
    /// A camera-frame file that is not one.
    #[error("{}: {error}", path.display())]
    Camera {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        error: preprocess::CameraFileError,
    },
    /// Channel count other than 1 (depth), 3 (RGB) or 4 (depth, R, G, B), or a zero crop size.
    #[error(
        "unsupported input: {channels} channels at {size} x {size} (channels 1, 3 or 4; size > 0)"
    )]
    Unsupported {
        /// Channels asked for.
        channels: usize,
        /// Crop size asked for.
        size: usize,
    },
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> CornellError + '_ {
    move |source| CornellError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// One Cornell sample: its stem and files.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Sample {
    /// `pcdXXXX`.
    pub stem: String,
    /// `pcdXXXXr.png`.
    pub rgb: PathBuf,
    /// `pcdXXXXd.tiff`.
    pub depth: PathBuf,
    /// `pcdXXXXcpos.txt`.
    pub cpos: PathBuf,
    /// `pcdXXXXcneg.txt`, when present.
    pub cneg: Option<PathBuf>,
}

impl Sample {
    /// The positive rectangles (full-image coordinates).
    pub fn positives(&self) -> Result<Vec<RectPoints>, CornellError> {
        read_rects(&self.cpos)
    }

    /// The negative rectangles (empty when there is no `cneg.txt`).
    pub fn negatives(&self) -> Result<Vec<RectPoints>, CornellError> {
        match &self.cneg {
            Some(p) => read_rects(p),
            None => Ok(Vec::new()),
        }
    }

    /// The sample's files: `r.png`, `d.tiff`, `cpos.txt` and, when present, `cneg.txt`.
    pub fn files(&self) -> Vec<PathBuf> {
        let mut v = vec![self.rgb.clone(), self.depth.clone(), self.cpos.clone()];
        v.extend(self.cneg.iter().cloned());
        v
    }
}

/// The largest image file (PNG or TIFF) read from a data folder: a 4096 x 4096 float32 TIFF
/// is 64 MiB.
pub const MAX_IMAGE_FILE: u64 = 128 << 20;

/// The largest rectangle file read (Cornell's hold a few hundred bytes).
pub const MAX_RECT_FILE: u64 = 16 << 20;

/// The largest image side read (width or height, in pixels): the camera-frame limit, 4096 x
/// 4096. An image's header is read first, and a larger image is refused before it is
/// decoded ([`CornellError::FrameTooLarge`]).
pub const MAX_FRAME_SIDE: usize = 4096;

/// The most the PNG decoder may allocate: a 4096 x 4096 image of the widest pixel type
/// (16-bit RGBA, 8 bytes) is 128 MiB; twice that leaves room for the decoder's own buffers.
const MAX_DECODE_ALLOC: u64 = 2 * (MAX_FRAME_SIDE as u64 * MAX_FRAME_SIDE as u64 * 8);

/// Refuses an image of `width x height` pixels (from its header) larger than
/// [`MAX_FRAME_SIDE`] on either side.
pub fn check_frame_size(path: &Path, width: u64, height: u64) -> Result<(), CornellError> {
    let max = MAX_FRAME_SIDE as u64;
    if width > max || height > max {
        return Err(CornellError::FrameTooLarge {
            path: path.to_path_buf(),
            width,
            height,
        });
    }
    Ok(())
}

/// Reads `path`, opened once ([`crate::fsutil::read_once`]: a pipe works), at most `max`
/// bytes (a longer or endless file is an error naming it).
pub(crate) fn read_file(path: &Path, max: u64) -> Result<Vec<u8>, CornellError> {
    let bytes = crate::fsutil::read_once(path, |f| crate::fsutil::read_up_to(f, max))
        .map_err(io_err(path))?;
    if bytes.len() as u64 > max {
        return Err(CornellError::Io {
            path: path.to_path_buf(),
            source: io::Error::new(
                io::ErrorKind::InvalidData,
                format!("larger than {max} bytes"),
            ),
        });
    }
    Ok(bytes)
}

/// Finds the samples under `root` (recursively, following links to folders), sorted by stem
/// (then path). Each real folder is walked once, so links that lead back to a folder already
/// walked (`d/loop -> .`) neither loop nor count a sample twice. A missing or unreadable
/// folder, a folder without samples, and a `cpos.txt` without its `r.png` or `d.tiff` are
/// errors.
pub fn discover(root: &Path) -> Result<Vec<Sample>, CornellError> {
    let mut out = Vec::new();
    crate::fsutil::walk_files(
        root,
        |p, e| io_err(p)(e),
        |dir, path, name| {
            let Some(stem) = name.strip_suffix("cpos.txt") else {
                return Ok(());
            };
            if !stem.starts_with("pcd") {
                return Ok(());
            }
            let sib = |suffix: &str| dir.join(format!("{stem}{suffix}"));
            let (rgb, depth, cneg) = (sib("r.png"), sib("d.tiff"), sib("cneg.txt"));
            for f in [&rgb, &depth] {
                if !f.is_file() {
                    return Err(CornellError::MissingFile {
                        stem: stem.to_string(),
                        missing: f.clone(),
                    });
                }
            }
            out.push(Sample {
                stem: stem.to_string(),
                rgb,
                depth,
                cpos: path.to_path_buf(),
                cneg: cneg.is_file().then_some(cneg),
            });
            Ok(())
        },
    )?;
    if out.is_empty() {
        return Err(CornellError::NoSamples(root.to_path_buf()));
    }
    out.sort_by(|a, b| a.stem.cmp(&b.stem).then_with(|| a.cpos.cmp(&b.cpos)));
    Ok(out)
}

/// Parses a rectangle file's text (`path` only names it in errors).
///
/// Four lines per rectangle, each `x y` (two whitespace-separated numbers, column then row;
/// CRLF accepted). A rectangle with a NaN coordinate is skipped whole. Malformed lines
/// (wrong token count, not a number, an infinity, a coordinate beyond +-1e9), blank lines
/// before the end, and a trailing partial rectangle are errors with the 1-based line number.
/// Trailing blank lines are ignored.
pub fn parse_rects(text: &str, path: &Path) -> Result<Vec<RectPoints>, CornellError> {
    let lines: Vec<&str> = text.lines().collect();
    let used = lines
        .iter()
        .rposition(|l| !l.trim().is_empty())
        .map_or(0, |i| i + 1);
    let err = |line: usize, msg: String| CornellError::Parse {
        path: path.to_path_buf(),
        line,
        msg,
    };
    let mut out = Vec::new();
    let mut rect = [[0i32; 2]; 4];
    let mut has_nan = false;
    for (i, raw) in lines[..used].iter().enumerate() {
        let lineno = i + 1;
        let toks: Vec<&str> = raw.split_whitespace().collect();
        if toks.len() != 2 {
            return Err(err(
                lineno,
                format!("expected `x y`, found {:?}", raw.trim_end()),
            ));
        }
        let mut pt = [0i32; 2];
        // [row, col] = [round(y), round(x)]
        for (k, tok) in [toks[1], toks[0]].iter().enumerate() {
            let v: f64 = tok
                .parse()
                .map_err(|_| err(lineno, format!("not a number: {tok:?}")))?;
            if v.is_nan() {
                has_nan = true;
                continue;
            }
            if v.is_infinite() || v.abs() > 1e9 {
                return Err(err(lineno, format!("coordinate out of range: {tok:?}")));
            }
            pt[k] = v.round_ties_even() as i32;
        }
        rect[i % 4] = pt;
        if i % 4 == 3 {
            if !has_nan {
                out.push(rect);
            }
            has_nan = false;
        }
    }
    if used % 4 != 0 {
        return Err(err(
            used,
            format!(
                "file ends inside a rectangle ({} of 4 corner lines)",
                used % 4
            ),
        ));
    }
    Ok(out)
}

/// Reads and parses a rectangle file ([`parse_rects`]).
pub fn read_rects(path: &Path) -> Result<Vec<RectPoints>, CornellError> {
    let bytes = read_file(path, MAX_RECT_FILE)?;
    let text = String::from_utf8(bytes).map_err(|e| CornellError::Io {
        path: path.to_path_buf(),
        source: io::Error::new(io::ErrorKind::InvalidData, e),
    })?;
    parse_rects(&text, path)
}

/// An 8-bit RGB image, interleaved, row-major.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `height * width * 3` bytes.
    pub data: Vec<u8>,
}

/// A float32 depth image (metres), row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthImage {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `height * width` values.
    pub data: Vec<f32>,
}

/// Whether `bytes` start with the PNG signature (else a depth image is taken for a TIFF).
pub fn is_png(bytes: &[u8]) -> bool {
    bytes.starts_with(b"\x89PNG\r\n\x1a\n")
}

/// Decodes the PNG `bytes` (`path` names it in errors): its header first, refusing an image
/// larger than [`MAX_FRAME_SIDE`] before anything is decoded, then the image, with the
/// decoder's limits set to the same size.
fn decode_png(bytes: &[u8], path: &Path) -> Result<image::DynamicImage, CornellError> {
    let png_err = |e: image::ImageError| CornellError::Png {
        path: path.to_path_buf(),
        msg: e.to_string(),
    };
    let reader =
        || image::ImageReader::with_format(io::Cursor::new(bytes), image::ImageFormat::Png);
    let (w, h) = reader().into_dimensions().map_err(png_err)?;
    check_frame_size(path, w.into(), h.into())?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_FRAME_SIDE as u32);
    limits.max_image_height = Some(MAX_FRAME_SIDE as u32);
    limits.max_alloc = Some(MAX_DECODE_ALLOC);
    let mut r = reader();
    r.limits(limits);
    r.decode().map_err(png_err)
}

/// Loads a PNG as RGB8 (RGBA8 is accepted and its alpha dropped; other pixel types are
/// errors), read once and bounded; an image larger than [`MAX_FRAME_SIDE`] is refused
/// before it is decoded.
pub fn load_rgb(path: &Path) -> Result<RgbImage, CornellError> {
    decode_rgb(&read_file(path, MAX_IMAGE_FILE)?, path)
}

/// [`load_rgb`] on the file's bytes (`path` names it in errors).
pub fn decode_rgb(bytes: &[u8], path: &Path) -> Result<RgbImage, CornellError> {
    let img = decode_png(bytes, path)?;
    let (width, height) = (img.width() as usize, img.height() as usize);
    let data = match img {
        image::DynamicImage::ImageRgb8(b) => b.into_raw(),
        image::DynamicImage::ImageRgba8(b) => b
            .into_raw()
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect(),
        other => {
            return Err(CornellError::Format {
                path: path.to_path_buf(),
                found: format!("{:?} pixels", other.color()),
                expected: "8-bit RGB (or RGBA) PNG",
            })
        }
    };
    Ok(RgbImage {
        width,
        height,
        data,
    })
}

/// Loads a single-channel float32 TIFF depth image (other sample formats, several channels
/// or a truncated file are errors), read once and bounded; an image larger than
/// [`MAX_FRAME_SIDE`] is refused before it is decoded.
pub fn load_depth(path: &Path) -> Result<DepthImage, CornellError> {
    decode_depth(&read_file(path, MAX_IMAGE_FILE)?, path)
}

/// [`load_depth`] on the file's bytes (`path` names it in errors).
pub fn decode_depth(bytes: &[u8], path: &Path) -> Result<DepthImage, CornellError> {
    let terr = |e: tiff::TiffError| CornellError::Tiff {
        path: path.to_path_buf(),
        msg: e.to_string(),
    };
    let mut dec = tiff::decoder::Decoder::new(io::Cursor::new(bytes)).map_err(terr)?;
    let (w, h) = dec.dimensions().map_err(terr)?;
    check_frame_size(path, w.into(), h.into())?;
    let ct = dec.colortype().map_err(terr)?;
    let fmt_err = |found: String| CornellError::Format {
        path: path.to_path_buf(),
        found,
        expected: "single-channel float32 TIFF",
    };
    if ct != tiff::ColorType::Gray(32) {
        return Err(fmt_err(format!("{ct:?}")));
    }
    let data = match dec.read_image().map_err(terr)? {
        tiff::decoder::DecodingResult::F32(v) => v,
        tiff::decoder::DecodingResult::U32(_) => {
            return Err(fmt_err("32-bit unsigned integer samples".into()))
        }
        tiff::decoder::DecodingResult::I32(_) => {
            return Err(fmt_err("32-bit signed integer samples".into()))
        }
        _ => return Err(fmt_err("non-float samples".into())),
    };
    let (width, height) = (w as usize, h as usize);
    if data.len() != width * height {
        return Err(fmt_err(format!(
            "{} samples for {width} x {height}",
            data.len()
        )));
    }
    Ok(DepthImage {
        width,
        height,
        data,
    })
}

/// The dataset crop centre `[row, col]`: the mean of all corner points of `rects`, truncated
/// (NumPy `mean(...).astype(int)`); `None` without rectangles.
pub fn gt_center(rects: &[RectPoints]) -> Option<[i64; 2]> {
    if rects.is_empty() {
        return None;
    }
    let n = 4 * rects.len() as i64;
    let mut s = [0i64; 2];
    for r in rects {
        for p in r {
            s[0] += p[0] as i64;
            s[1] += p[1] as i64;
        }
    }
    // The float mean of integers is never within rounding of an integer it does not equal
    // (it is at least 1/n away), so integer division (truncating towards zero) is exact.
    Some([s[0] / n, s[1] / n])
}

/// Crop origin `(top, left)` for a `size` crop centred on `center` (`[row, col]`), clamped into
/// a `width x height` image: `left = max(0, min(cx - size / 2, width - size))`, likewise top
/// ([`Crop::CentredOn`], the one definition). A crop larger than the image starts at 0.
pub fn crop_origin(center: [i64; 2], size: usize, width: usize, height: usize) -> (usize, usize) {
    let crop = Crop::CentredOn {
        row: center[0],
        col: center[1],
    };
    // An axis the crop does not fit starts at 0 (as `max(0, ...)` gives).
    crop.window(size.min(height), size.min(width), width, height)
        .map_or((0, 0), |w| (w.top, w.left))
}

/// A 16-bit depth image in sensor units (a z16 PNG: millimetres by default), `height *
/// width` values, 0 = no reading.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DepthUnits {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `height * width` counts.
    pub data: Vec<u16>,
}

/// Loads a 16-bit single-channel PNG depth image (counts of a depth scale; 0 = no reading),
/// read once and bounded; an image larger than [`MAX_FRAME_SIDE`] is refused before it is
/// decoded. A transparency (a `tRNS` chunk, which the decoder turns into an alpha channel,
/// or a grey + alpha image) is ignored: the grey values are the depth.
pub fn load_depth_png16(path: &Path) -> Result<DepthUnits, CornellError> {
    decode_depth_png16(&read_file(path, MAX_IMAGE_FILE)?, path)
}

/// [`load_depth_png16`] on the file's bytes (`path` names it in errors).
pub fn decode_depth_png16(bytes: &[u8], path: &Path) -> Result<DepthUnits, CornellError> {
    let img = decode_png(bytes, path)?;
    let (width, height) = (img.width() as usize, img.height() as usize);
    match img {
        image::DynamicImage::ImageLuma16(b) => Ok(DepthUnits {
            width,
            height,
            data: b.into_raw(),
        }),
        image::DynamicImage::ImageLumaA16(b) => Ok(DepthUnits {
            width,
            height,
            data: b.into_raw().chunks_exact(2).map(|p| p[0]).collect(),
        }),
        other => Err(CornellError::Format {
            path: path.to_path_buf(),
            found: format!("{:?} pixels", other.color()),
            expected: "16-bit single-channel PNG depth",
        }),
    }
}

/// The raw images of a frame, owned, as one camera-frame file
/// ([`eca_grasp::preprocess::encode_camera_file`]: RGB888 / RGB565 colour, f32 metres / z16
/// depth, the formats the firmware reads), so that the int8 input is made from the same frame
/// as the float one, and `detect --save-camera` writes exactly these bytes.
#[derive(Clone, Debug, PartialEq)]
pub struct RawImages {
    /// Width and height.
    pub size: (usize, usize),
    file: Vec<u8>,
}

impl RawImages {
    /// Wraps the images `channels` input channels read (1: depth, 3: RGB, 4: both); the
    /// others are not copied. The images must be the same size.
    pub fn new(
        stem: &str,
        rgb: Option<&RgbImage>,
        depth: Option<&DepthImage>,
        channels: usize,
    ) -> Result<Self, CornellError> {
        let depth = if channels != 3 { depth } else { None };
        let d = depth.map(|d| {
            let bytes = d.data.iter().flat_map(|v| v.to_le_bytes()).collect();
            ((d.width, d.height), bytes, DepthFormat::F32Le)
        });
        Self::from_parts(stem, rgb, d, channels)
    }

    /// As [`RawImages::new`] with a z16 depth image of `metres_per_unit` metres per count.
    pub fn with_units(
        stem: &str,
        rgb: Option<&RgbImage>,
        depth: Option<&DepthUnits>,
        metres_per_unit: f32,
        channels: usize,
    ) -> Result<Self, CornellError> {
        let depth = if channels != 3 { depth } else { None };
        let d = depth.map(|d| {
            let bytes = d.data.iter().flat_map(|v| v.to_le_bytes()).collect();
            (
                (d.width, d.height),
                bytes,
                DepthFormat::Z16Le { metres_per_unit },
            )
        });
        Self::from_parts(stem, rgb, d, channels)
    }

    /// A camera-frame file's bytes (`detect --camera`), checked.
    pub fn from_camera_file(path: &Path, file: Vec<u8>) -> Result<Self, CornellError> {
        let frame = preprocess::parse_camera_file(&file).map_err(|error| CornellError::Camera {
            path: path.to_path_buf(),
            error,
        })?;
        let size = match (&frame.colour, &frame.depth) {
            (Some(c), _) => (c.width(), c.height()),
            (None, Some(d)) => (d.width(), d.height()),
            (None, None) => (0, 0),
        };
        Ok(RawImages { size, file })
    }

    fn from_parts(
        stem: &str,
        rgb: Option<&RgbImage>,
        depth: Option<((usize, usize), Vec<u8>, DepthFormat)>,
        channels: usize,
    ) -> Result<Self, CornellError> {
        if !matches!(channels, 1 | 3 | 4) {
            return Err(CornellError::Unsupported { channels, size: 0 });
        }
        let rgb = if channels != 1 { rgb } else { None };
        let missing = |what| CornellError::MissingImage {
            stem: stem.to_string(),
            channels,
            what,
        };
        if channels != 3 && depth.is_none() {
            return Err(missing("depth"));
        }
        if channels != 1 && rgb.is_none() {
            return Err(missing("RGB"));
        }
        if let (Some((ds, _, _)), Some(c)) = (&depth, rgb) {
            if *ds != (c.width, c.height) {
                return Err(CornellError::SizeMismatch {
                    stem: stem.to_string(),
                    rgb: (c.width, c.height),
                    depth: *ds,
                });
            }
        }
        let size = match (&depth, rgb) {
            (Some((ds, _, _)), _) => *ds,
            (None, Some(c)) => (c.width, c.height),
            (None, None) => return Err(missing("depth")),
        };
        let err = |error| CornellError::Preprocess {
            stem: stem.to_string(),
            error,
        };
        let colour = rgb
            .map(|c| ColourImage::new(&c.data, c.width, c.height, ColourFormat::Rgb888))
            .transpose()
            .map_err(err)?;
        let depth = depth
            .as_ref()
            .map(|((w, h), b, f)| preprocess::DepthImage::new(b, *w, *h, *f))
            .transpose()
            .map_err(err)?;
        let file = preprocess::encode_camera_file(&Frame { colour, depth }).map_err(|error| {
            CornellError::Camera {
                path: PathBuf::from(stem),
                error,
            }
        })?;
        Ok(RawImages { size, file })
    }

    /// The frame the crate pre-processes (views over the owned bytes).
    pub fn frame(&self) -> Result<Frame<'_>, CornellError> {
        preprocess::parse_camera_file(&self.file).map_err(|error| CornellError::Camera {
            path: PathBuf::from("frame"),
            error,
        })
    }

    /// The camera-frame file bytes.
    pub fn camera_file(&self) -> &[u8] {
        &self.file
    }
}

/// Maps a pre-processing error of sample `stem` to the tool's error, naming the file.
fn preprocess_error(stem: &str, file: &Path, size: usize, e: PreprocessError) -> CornellError {
    match e {
        PreprocessError::CropOutside {
            frame_width,
            frame_height,
            ..
        } => CornellError::CropTooLarge {
            path: file.to_path_buf(),
            size,
            width: frame_width,
            height: frame_height,
        },
        PreprocessError::NoValidDepth => CornellError::NoValidDepth(file.to_path_buf()),
        error => CornellError::Preprocess {
            stem: stem.to_string(),
            error,
        },
    }
}

/// Pre-processes `raw` with the crate's one definition ([`eca_grasp::preprocess::to_f32`])
/// into the `channels x size x size` float input, cropped as `crop` says; returns the input
/// and the crop origin. `file` names the image in errors.
pub fn preprocess_f32(
    stem: &str,
    file: &Path,
    raw: &RawImages,
    crop: Crop,
    channels: usize,
    size: usize,
) -> Result<(Tensor, usize, usize), CornellError> {
    if !matches!(channels, 1 | 3 | 4) || size == 0 {
        return Err(CornellError::Unsupported { channels, size });
    }
    let shape = Shape::new(channels, size, size);
    let mut data = vec![0f32; shape.len()];
    let frame = raw.frame()?;
    let w = preprocess::to_f32(&frame, crop, shape, &mut data)
        .map_err(|e| preprocess_error(stem, file, size, e))?;
    Ok((Tensor { shape, data }, w.top, w.left))
}

/// A pre-processed sample: the network input and the ground truth in crop coordinates.
#[derive(Clone, Debug)]
pub struct Prepared {
    /// The `channels x size x size` input (depth, R, G, B order; channels present only).
    pub input: Tensor,
    /// Crop top row in the full image.
    pub crop_top: usize,
    /// Crop left column in the full image.
    pub crop_left: usize,
    /// Positive rectangles shifted by `(-top, -left)`.
    pub gt: Vec<GraspRect>,
    /// The raw images the input was made from (for the int8 input, [`Prepared::int8`]).
    pub raw: RawImages,
}

impl Prepared {
    /// The quantized HWC int8 input of the same frame and crop
    /// ([`eca_grasp::preprocess::to_int8`]: the quantization of [`Prepared::input`], value
    /// for value), for a model whose input is quantized as `q`.
    pub fn int8(&self, q: QuantParams) -> Result<Vec<i8>, CornellError> {
        let shape = self.input.shape;
        let mut out = vec![0i8; shape.len()];
        let crop = Crop::At {
            top: self.crop_top,
            left: self.crop_left,
        };
        preprocess::to_int8(&self.raw.frame()?, crop, shape, q, &mut out).map_err(|error| {
            CornellError::Preprocess {
                stem: "frame".into(),
                error,
            }
        })?;
        Ok(out)
    }
}

/// Rectangles shifted by `(-top, -left)` into crop coordinates.
pub fn to_crop_coords(rects: &[RectPoints], top: usize, left: usize) -> Vec<GraspRect> {
    rects
        .iter()
        .map(|r| {
            let mut points = [[0f32; 2]; 4];
            for (o, p) in points.iter_mut().zip(r) {
                *o = [
                    (p[0] as i64 - top as i64) as f32,
                    (p[1] as i64 - left as i64) as f32,
                ];
            }
            GraspRect { points }
        })
        .collect()
}

/// Loads and pre-processes a sample for evaluation (DESIGN 4): `channels` 1 (depth), 3 (RGB)
/// or 4 (depth, R, G, B); a `size x size` crop centred on the ground truth. Reads the files
/// the channels need, then runs [`prepare`].
pub fn load_input(sample: &Sample, channels: usize, size: usize) -> Result<Prepared, CornellError> {
    if !matches!(channels, 1 | 3 | 4) || size == 0 {
        return Err(CornellError::Unsupported { channels, size });
    }
    let rects = sample.positives()?;
    if rects.is_empty() {
        return Err(CornellError::NoRects(sample.cpos.clone()));
    }
    let depth = if channels != 3 {
        Some(load_depth(&sample.depth)?)
    } else {
        None
    };
    let rgb = if channels != 1 {
        Some(load_rgb(&sample.rgb)?)
    } else {
        None
    };
    prepare(sample, rgb.as_ref(), depth.as_ref(), &rects, channels, size)
}

/// The pre-processing of [`load_input`] on images already in memory (DESIGN 4): the crop
/// centred on the ground-truth points `rects`, the depth and RGB normalisation, the
/// rectangles in crop coordinates. `names` only names the files in errors. The images the
/// channels need must be given (`depth` for 1 and 4 channels, `rgb` for 3 and 4; a missing
/// one is [`CornellError::Unsupported`]); the others are ignored.
pub fn prepare(
    names: &Sample,
    rgb: Option<&RgbImage>,
    depth: Option<&DepthImage>,
    rects: &[RectPoints],
    channels: usize,
    size: usize,
) -> Result<Prepared, CornellError> {
    if !matches!(channels, 1 | 3 | 4) || size == 0 {
        return Err(CornellError::Unsupported { channels, size });
    }
    let center = gt_center(rects).ok_or_else(|| CornellError::NoRects(names.cpos.clone()))?;
    let raw = RawImages::new(&names.stem, rgb, depth, channels)?;
    let file = if channels == 3 {
        &names.rgb
    } else {
        &names.depth
    };
    let crop = Crop::CentredOn {
        row: center[0],
        col: center[1],
    };
    let (input, top, left) = preprocess_f32(&names.stem, file, &raw, crop, channels, size)?;
    Ok(Prepared {
        input,
        crop_top: top,
        crop_left: left,
        gt: to_crop_coords(rects, top, left),
        raw,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("t.txt")
    }

    #[test]
    fn parses_rounds_half_even_and_skips_nan() {
        let text = "253 319.7 \r\n309 324 \r\n307 350 \r\n251 345.5\r\n\
                    NaN 1\r\n2 3\r\n4 5\r\n6 7\r\n\
                    0.5 1.5\n2.5 -0.5\n-1.5 3\n4 5\n\n\n";
        let r = parse_rects(text, p()).unwrap();
        assert_eq!(r.len(), 2);
        assert_eq!(r[0], [[320, 253], [324, 309], [350, 307], [346, 251]]);
        assert_eq!(r[1], [[2, 0], [-0, 2], [3, -2], [5, 4]]);
    }

    #[test]
    fn malformed_lines_name_the_line() {
        let e = parse_rects("1 2\n3 4\n5 x\n7 8\n", p()).unwrap_err();
        assert!(matches!(e, CornellError::Parse { line: 3, .. }), "{e}");
        assert!(e.to_string().contains("t.txt:3"), "{e}");
        let e = parse_rects("1 2\n3 4 5\n", p()).unwrap_err();
        assert!(matches!(e, CornellError::Parse { line: 2, .. }), "{e}");
        let e = parse_rects("1 2\n3 4\n5 6\n7 8\n1 2\n3 4\n", p()).unwrap_err();
        assert!(matches!(e, CornellError::Parse { line: 6, .. }), "{e}");
        let e = parse_rects("1 2\n\n5 6\n7 8\n", p()).unwrap_err();
        assert!(matches!(e, CornellError::Parse { line: 2, .. }), "{e}");
        let e = parse_rects("1 inf\n3 4\n5 6\n7 8\n", p()).unwrap_err();
        assert!(matches!(e, CornellError::Parse { line: 1, .. }), "{e}");
        assert!(parse_rects("", p()).unwrap().is_empty());
    }

    #[test]
    fn centre_and_crop_origin() {
        let rects = [[[300, 320], [301, 330], [310, 330], [309, 321]]];
        assert_eq!(gt_center(&rects), Some([305, 325]));
        assert_eq!(gt_center(&[]), None);
        assert_eq!(crop_origin([305, 325], 224, 640, 480), (193, 213));
        assert_eq!(crop_origin([50, 600], 224, 640, 480), (0, 416));
        assert_eq!(crop_origin([470, 10], 224, 640, 480), (256, 0));
        assert_eq!(crop_origin([100, 100], 225, 640, 480), (0, 0));
    }
}
