//! Jacquard grasping dataset I/O and evaluation pre-processing (Depierre et al. 2018), as the
//! common implementations read it (ggcnn's and GR-ConvNet's `jacquard_data.py` and
//! `GraspRectangles.load_from_jacquard_file`), feeding the same [`Prepared`] input and
//! ground truth as the Cornell path, so that `quantize eval --format jacquard` scores it with
//! the one rectangle metric ([`eca_grasp::metric`]).
//!
//! # Format
//!
//! A sample `<id>` is three files in one folder (datasets are folders of such files, in
//! sub-folders per object): `<id>_RGB.png` (1024 x 1024 RGB8), `<id>_perfect_depth.tiff`
//! (1024 x 1024 float32 depth in metres) and `<id>_grasps.txt`, one grasp per line
//! `x;y;theta;w;h`: centre column `x` and row `y` in pixels, angle `theta` in degrees,
//! opening `w` (the jaw opening, along the grasp axis) and jaw size `h` (the plate width,
//! across it), both in pixels. Other files of the dataset (`_mask.png`, `_stereo_depth.tiff`)
//! are not read.
//!
//! # Conventions
//!
//! - **Angle.** Jacquard's `theta` turns from the image x axis (columns) towards the y axis
//!   (rows, which grow downwards), i.e. clockwise as the image is shown. The project's grasp
//!   angle ([`eca_grasp::grasp::Grasp::angle`], DESIGN 5) is anticlockwise as shown, so the
//!   grasp angle is `-theta` in radians, as the references do (`-theta / 180 * pi`, "the
//!   Jacquard dataset's angles are flipped around an axis"). Jacquard `theta = 30` is thus
//!   a grasp axis pointing right and down, crate angle -30 degrees.
//! - **Rectangle.** The grasp `(row y, col x, angle a, length w, width h)` becomes its four
//!   corners with the reference's `Grasp.as_gr` (the same corners as DESIGN 5, in f64):
//!   `p1 = (y + w/2 sin a, x - w/2 cos a)`, `p2 = (y - w/2 sin a, x + w/2 cos a)`, corners
//!   `p1 - h/2 (cos a, sin a)`, `p2 - h/2 (cos a, sin a)`, `p2 + ...`, `p1 + ...` in
//!   `[row, col]`. The metric then uses the whole rectangle: the opening `w` as its length,
//!   the jaw size `h` as its width (ggcnn's `Grasp(center, angle, length=w, width=h)`;
//!   a later GR-ConvNet `Grasp` takes a `quality` argument third, so its positional call
//!   `Grasp([y, x], -theta, w, h)` reads `h` as the length and leaves the width at 30 px:
//!   this module follows the format's definition instead).
//! - **Scale.** GR-ConvNet's Jacquard evaluation does not crop: it resizes the whole
//!   1024 x 1024 image to the network size and scales the ground truth by `size / 1024`
//!   (`load_from_jacquard_file(..., scale=output_size / 1024.0)`), then its `rotate(0)` /
//!   `zoom(1.0)` steps turn the corners into integers by truncation (`astype(np.int)`, after
//!   subtracting and adding back the centre `size // 2`). This module does the same: corners
//!   at 1024, times `size / 1024`, `(p - size/2) + size/2`, truncated towards zero
//!   ([`JacquardGrasp::rect_points`]).
//! - **Resize.** Both images are resized to `size x size` by area averaging (each output
//!   pixel the mean of the input pixels it covers, weighted by the covered area; RGB rounded
//!   to 8 bits; non-finite depth left out of the mean, a block without any finite depth
//!   stays NaN), then normalised by the runtime's one definition
//!   ([`eca_grasp::preprocess`], a "crop" at (0, 0) of the whole resized frame): depth
//!   `clip(d - mean(d), -1, 1)`, non-finite depth set to 0 after centring (as the Cornell
//!   path does, [`crate::cornell`]), RGB `/ 255` minus the mean of its three channels. The
//!   reference resizes with scikit-image (a Gaussian anti-aliasing filter, then bilinear) and
//!   normalises the depth at 1024 before resizing: area averaging keeps the mean of the image
//!   (so the depth offset is the same), clipping before or after the resize differs only
//!   where the depth is more than 1 m from the mean, and the filters differ by a fraction
//!   of a grey level on smooth images; figures on real Jacquard data may differ from
//!   GR-ConvNet's by that much.
//!
//! ```no_run
//! use quantize_tool::jacquard::{discover, load_input};
//! let samples = discover(std::path::Path::new("Jacquard_Samples"))?;
//! let prepared = load_input(&samples[0], 4, 224)?;
//! assert_eq!(prepared.input.shape.c, 4);
//! # Ok::<(), quantize_tool::jacquard::JacquardError>(())
//! ```

use std::fs;
use std::io;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use eca_grasp::preprocess::Crop;

use crate::cornell::{
    self, CornellError, DepthImage, Prepared, RawImages, RectPoints, RgbImage, MAX_RECT_FILE,
};
use crate::fsutil::write_atomic;
use crate::synth::{self, Scene};

/// Side of a Jacquard image (RGB and depth are `SIDE x SIDE`).
pub const SIDE: usize = 1024;

/// Largest absolute centre coordinate or size accepted in a grasp line (pixels).
pub const MAX_COORD: f64 = 1e6;

/// Jacquard I/O and pre-processing errors; every variant names the file or folder concerned.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum JacquardError {
    /// A folder or file could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// The OS error.
        source: io::Error,
    },
    /// The dataset folder holds no sample.
    #[error("no Jacquard samples (<id>_grasps.txt with <id>_RGB.png and <id>_perfect_depth.tiff) under {}", .0.display())]
    NoSamples(PathBuf),
    /// A `grasps.txt` exists but its image or depth file does not.
    #[error("incomplete sample {id}: {} is missing", missing.display())]
    MissingFile {
        /// The sample id.
        id: String,
        /// The missing file.
        missing: PathBuf,
    },
    /// A `grasps.txt` line is not `x;y;theta;w;h` with finite numbers and positive sizes.
    #[error("{}:{line}: {msg}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What was wrong, with the text found.
        msg: String,
    },
    /// An image that is not `SIDE x SIDE`.
    #[error("{}: a {width} x {height} image, expected {SIDE} x {SIDE} (Jacquard)", path.display())]
    Size {
        /// The file.
        path: PathBuf,
        /// Its width.
        width: usize,
        /// Its height.
        height: usize,
    },
    /// A `grasps.txt` without any grasp.
    #[error("{}: no grasp", .0.display())]
    NoGrasps(PathBuf),
    /// Image decoding or pre-processing (the Cornell path's errors, which name the file).
    #[error(transparent)]
    Image(#[from] CornellError),
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> JacquardError + '_ {
    move |source| JacquardError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// One Jacquard sample: its id and files.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Sample {
    /// `<id>` (the file names without `_grasps.txt`).
    pub id: String,
    /// `<id>_RGB.png`.
    pub rgb: PathBuf,
    /// `<id>_perfect_depth.tiff`.
    pub depth: PathBuf,
    /// `<id>_grasps.txt`.
    pub grasps: PathBuf,
}

impl Sample {
    /// The sample's three files.
    pub fn files(&self) -> Vec<PathBuf> {
        vec![self.rgb.clone(), self.depth.clone(), self.grasps.clone()]
    }

    /// The grasps of `grasps.txt` ([`read_grasps`]).
    pub fn read_grasps(&self) -> Result<Vec<JacquardGrasp>, JacquardError> {
        read_grasps(&self.grasps)
    }
}

/// One line of a `grasps.txt`, as written (full-resolution pixels, degrees).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JacquardGrasp {
    /// Centre column (pixels).
    pub x: f64,
    /// Centre row (pixels).
    pub y: f64,
    /// Angle in degrees, from the x axis towards the (downward) y axis.
    pub theta: f64,
    /// Opening (jaw opening, along the grasp axis), pixels.
    pub w: f64,
    /// Jaw size (across the grasp axis), pixels.
    pub h: f64,
}

impl JacquardGrasp {
    /// The grasp angle in the crate's convention (radians, anticlockwise as shown):
    /// `-theta / 180 * pi`.
    pub fn angle(&self) -> f64 {
        -self.theta / 180.0 * std::f64::consts::PI
    }

    /// The rectangle's corners `[row, col]` at full resolution, in f64 (`Grasp.as_gr` of
    /// centre `(y, x)`, angle [`JacquardGrasp::angle`], length `w`, width `h`).
    pub fn corners(&self) -> [[f64; 2]; 4] {
        let a = self.angle();
        let (xo, yo) = (a.cos(), a.sin());
        let (l2, w2) = (self.w / 2.0, self.h / 2.0);
        let (y1, x1) = (self.y + l2 * yo, self.x - l2 * xo);
        let (y2, x2) = (self.y - l2 * yo, self.x + l2 * xo);
        [
            [y1 - w2 * xo, x1 - w2 * yo],
            [y2 - w2 * xo, x2 - w2 * yo],
            [y2 + w2 * xo, x2 + w2 * yo],
            [y1 + w2 * xo, x1 + w2 * yo],
        ]
    }

    /// The ground-truth corners for a `size x size` network input, as GR-ConvNet's
    /// evaluation makes them: [`JacquardGrasp::corners`] times `size / 1024`, then
    /// `(p - size / 2) + size / 2` and truncated towards zero (its `rotate(0)` step).
    pub fn rect_points(&self, size: usize) -> RectPoints {
        let scale = size as f64 / SIDE as f64;
        let c = (size / 2) as f64;
        self.corners()
            .map(|p| p.map(|v| ((v * scale - c) + c).trunc() as i32))
    }
}

/// Parses a `grasps.txt` text (`path` only names it in errors).
///
/// One grasp per line, `x;y;theta;w;h` (five `;`-separated numbers; spaces around a number
/// and CRLF accepted). Malformed lines are errors naming the 1-based line: another field
/// count, a field that is not a number, NaN or an infinity, a coordinate or size beyond
/// [`MAX_COORD`], a zero or negative opening `w` or jaw size `h`, and a blank line before
/// the last grasp. Trailing blank lines are ignored.
pub fn parse_grasps(text: &str, path: &Path) -> Result<Vec<JacquardGrasp>, JacquardError> {
    let lines: Vec<&str> = text.lines().collect();
    let used = lines
        .iter()
        .rposition(|l| !l.trim().is_empty())
        .map_or(0, |i| i + 1);
    let err = |line: usize, msg: String| JacquardError::Parse {
        path: path.to_path_buf(),
        line,
        msg,
    };
    let mut out = Vec::with_capacity(used);
    for (i, raw) in lines[..used].iter().enumerate() {
        let lineno = i + 1;
        let fields: Vec<&str> = raw.trim_end().split(';').map(str::trim).collect();
        if fields.len() != 5 {
            return Err(err(
                lineno,
                format!(
                    "expected `x;y;theta;w;h` (5 fields), found {} in {:?}",
                    fields.len(),
                    raw.trim_end()
                ),
            ));
        }
        let mut v = [0f64; 5];
        for (k, (tok, name)) in fields.iter().zip(["x", "y", "theta", "w", "h"]).enumerate() {
            let x: f64 = tok
                .parse()
                .map_err(|_| err(lineno, format!("{name} is not a number: {tok:?}")))?;
            if !x.is_finite() || x.abs() > MAX_COORD {
                return Err(err(lineno, format!("{name} out of range: {tok:?}")));
            }
            if k >= 3 && x <= 0.0 {
                let what = if k == 3 { "opening" } else { "jaw size" };
                return Err(err(
                    lineno,
                    format!("{name} ({what}) must be positive, found {tok:?}"),
                ));
            }
            v[k] = x;
        }
        out.push(JacquardGrasp {
            x: v[0],
            y: v[1],
            theta: v[2],
            w: v[3],
            h: v[4],
        });
    }
    Ok(out)
}

/// Reads and parses a `grasps.txt` ([`parse_grasps`]), read once and bounded.
pub fn read_grasps(path: &Path) -> Result<Vec<JacquardGrasp>, JacquardError> {
    let bytes = cornell::read_file(path, MAX_RECT_FILE)?;
    let text = String::from_utf8(bytes).map_err(|e| JacquardError::Io {
        path: path.to_path_buf(),
        source: io::Error::new(io::ErrorKind::InvalidData, e),
    })?;
    parse_grasps(&text, path)
}

/// Grasps as a `grasps.txt` text, one `x;y;theta;w;h` line each (three decimals).
pub fn grasps_text(grasps: &[JacquardGrasp]) -> String {
    grasps
        .iter()
        .map(|g| {
            format!(
                "{:.3};{:.3};{:.3};{:.3};{:.3}\n",
                g.x, g.y, g.theta, g.w, g.h
            )
        })
        .collect()
}

/// Finds the samples under `root` (recursively, following links to folders, each real
/// folder walked once, like [`cornell::discover`]), sorted by id (then path). A missing or
/// unreadable folder, a folder without samples, and a `grasps.txt` without its `RGB.png` or
/// `perfect_depth.tiff` are errors.
pub fn discover(root: &Path) -> Result<Vec<Sample>, JacquardError> {
    let mut out = Vec::new();
    crate::fsutil::walk_files(
        root,
        |p, e| io_err(p)(e),
        |dir, path, name| {
            let Some(id) = name.strip_suffix("_grasps.txt") else {
                return Ok(());
            };
            if id.is_empty() {
                return Ok(());
            }
            let sib = |suffix: &str| dir.join(format!("{id}{suffix}"));
            let (rgb, depth) = (sib("_RGB.png"), sib("_perfect_depth.tiff"));
            for f in [&rgb, &depth] {
                if !f.is_file() {
                    return Err(JacquardError::MissingFile {
                        id: id.to_string(),
                        missing: f.clone(),
                    });
                }
            }
            out.push(Sample {
                id: id.to_string(),
                rgb,
                depth,
                grasps: path.to_path_buf(),
            });
            Ok(())
        },
    )?;
    if out.is_empty() {
        return Err(JacquardError::NoSamples(root.to_path_buf()));
    }
    out.sort_by(|a, b| a.id.cmp(&b.id).then_with(|| a.grasps.cmp(&b.grasps)));
    Ok(out)
}

/// The area weights of a resize from `n` to `m` pixels along one axis: for output pixel `i`,
/// the input pixels `j` it covers and the length of `[i n/m, (i+1) n/m)` inside `[j, j+1)`.
fn area_weights(n: usize, m: usize) -> Vec<Vec<(usize, f64)>> {
    let ratio = n as f64 / m as f64;
    (0..m)
        .map(|i| {
            let (lo, hi) = (i as f64 * ratio, (i + 1) as f64 * ratio);
            let mut v = Vec::new();
            let mut j = lo.floor() as usize;
            while (j as f64) < hi && j < n {
                let w = hi.min(j as f64 + 1.0) - lo.max(j as f64);
                if w > 0.0 {
                    v.push((j, w));
                }
                j += 1;
            }
            v
        })
        .collect()
}

/// Resizes a `width x height` image of `channels` interleaved channels to `size x size` by
/// area averaging; `get(index)` reads one sample (`None`: missing, left out of the mean);
/// an output sample without any valid input is `None`.
fn resize_area(
    width: usize,
    height: usize,
    channels: usize,
    size: usize,
    get: impl Fn(usize) -> Option<f64>,
) -> Vec<Option<f64>> {
    let (wr, wc) = (area_weights(height, size), area_weights(width, size));
    let mut out = Vec::with_capacity(size * size * channels);
    let mut acc = vec![(0f64, 0f64); channels];
    for rows in &wr {
        for cols in &wc {
            acc.iter_mut().for_each(|a| *a = (0.0, 0.0));
            for &(r, a) in rows {
                for &(c, b) in cols {
                    let base = (r * width + c) * channels;
                    for (ch, s) in acc.iter_mut().enumerate() {
                        if let Some(v) = get(base + ch) {
                            s.0 += a * b * v;
                            s.1 += a * b;
                        }
                    }
                }
            }
            out.extend(acc.iter().map(|&(s, w)| (w > 0.0).then(|| s / w)));
        }
    }
    out
}

/// `rgb` resized to `size x size` by area averaging, rounded to 8 bits.
pub fn resize_rgb(rgb: &RgbImage, size: usize) -> RgbImage {
    let data = resize_area(rgb.width, rgb.height, 3, size, |i| Some(rgb.data[i] as f64))
        .into_iter()
        .map(|v| v.unwrap_or(0.0).round().clamp(0.0, 255.0) as u8)
        .collect();
    RgbImage {
        width: size,
        height: size,
        data,
    }
}

/// `depth` resized to `size x size` by area averaging of its finite values; an output pixel
/// whose block holds no finite value is NaN (the pre-processing then treats it as missing).
pub fn resize_depth(depth: &DepthImage, size: usize) -> DepthImage {
    let data = resize_area(depth.width, depth.height, 1, size, |i| {
        let v = depth.data[i];
        v.is_finite().then_some(v as f64)
    })
    .into_iter()
    .map(|v| v.map_or(f32::NAN, |v| v as f32))
    .collect();
    DepthImage {
        width: size,
        height: size,
        data,
    }
}

fn check_side(path: &Path, width: usize, height: usize) -> Result<(), JacquardError> {
    if (width, height) != (SIDE, SIDE) {
        return Err(JacquardError::Size {
            path: path.to_path_buf(),
            width,
            height,
        });
    }
    Ok(())
}

/// The pre-processing of [`load_input`] on images and grasps already in memory: both images
/// (which must be 1024 x 1024; those the channels do not read may be `None`) resized to
/// `size x size`, normalised by [`eca_grasp::preprocess`], and the grasps as ground-truth
/// rectangles of that input ([`JacquardGrasp::rect_points`]). `names` names the files in
/// errors.
pub fn prepare(
    names: &Sample,
    rgb: Option<&RgbImage>,
    depth: Option<&DepthImage>,
    grasps: &[JacquardGrasp],
    channels: usize,
    size: usize,
) -> Result<Prepared, JacquardError> {
    if !matches!(channels, 1 | 3 | 4) || size == 0 {
        return Err(CornellError::Unsupported { channels, size }.into());
    }
    if grasps.is_empty() {
        return Err(JacquardError::NoGrasps(names.grasps.clone()));
    }
    let rgb = rgb.filter(|_| channels != 1);
    let depth = depth.filter(|_| channels != 3);
    if let Some(c) = rgb {
        check_side(&names.rgb, c.width, c.height)?;
    }
    if let Some(d) = depth {
        check_side(&names.depth, d.width, d.height)?;
    }
    let small_rgb = rgb.map(|c| resize_rgb(c, size));
    let small_depth = depth.map(|d| resize_depth(d, size));
    let raw = RawImages::new(
        &names.id,
        small_rgb.as_ref(),
        small_depth.as_ref(),
        channels,
    )?;
    let file = if channels == 3 {
        &names.rgb
    } else {
        &names.depth
    };
    let crop = Crop::At { top: 0, left: 0 };
    let (input, top, left) = cornell::preprocess_f32(&names.id, file, &raw, crop, channels, size)?;
    let rects: Vec<RectPoints> = grasps.iter().map(|g| g.rect_points(size)).collect();
    Ok(Prepared {
        input,
        crop_top: top,
        crop_left: left,
        gt: cornell::to_crop_coords(&rects, top, left),
        raw,
    })
}

/// Loads and pre-processes a sample for evaluation: `channels` 1 (depth), 3 (RGB) or 4
/// (depth, R, G, B) at `size x size` (see the module documentation). Reads the grasps and
/// the images the channels need, checks their size, then runs [`prepare`].
pub fn load_input(
    sample: &Sample,
    channels: usize,
    size: usize,
) -> Result<Prepared, JacquardError> {
    if !matches!(channels, 1 | 3 | 4) || size == 0 {
        return Err(CornellError::Unsupported { channels, size }.into());
    }
    let grasps = sample.read_grasps()?;
    if grasps.is_empty() {
        return Err(JacquardError::NoGrasps(sample.grasps.clone()));
    }
    let depth = if channels != 3 {
        Some(cornell::load_depth(&sample.depth)?)
    } else {
        None
    };
    let rgb = if channels != 1 {
        Some(cornell::load_rgb(&sample.rgb)?)
    } else {
        None
    };
    prepare(
        sample,
        rgb.as_ref(),
        depth.as_ref(),
        &grasps,
        channels,
        size,
    )
}

/// Side of the window of a generated (640 x 480) scene that a generated Jacquard sample
/// shows, enlarged to 1024 x 1024: the Cornell crop's 224, so that the sample resized to
/// 224 x 224 shows what the Cornell crop of the scene shows, at the same scale.
pub const SYNTH_WINDOW: usize = 224;

/// A generated scene as a Jacquard sample: the [`SYNTH_WINDOW`]-pixel square of the scene
/// that the Cornell evaluation crops (centred on the ground truth, clamped into the image),
/// enlarged to 1024 x 1024 by pixel repetition (image pixel `(R, C)` shows window pixel
/// `(R * 224 / 1024, C * 224 / 1024)`, integer division), and its rectangles as Jacquard
/// grasps in that image, with `k = 1024 / 224`: centre `x = (c + 0.5) k - 0.5`,
/// `y = (r + 0.5) k - 0.5` (the rectangle's mean corner `(r, c)` in the window, pixel
/// centre to pixel centre), `theta` = minus the rectangle's edge angle in degrees, `w` =
/// `k` x its length (corners 0 to 1), `h` = `k` x its width (corners 1 to 2).
pub fn from_scene(scene: &Scene) -> (RgbImage, DepthImage, Vec<JacquardGrasp>) {
    let (sw, sh) = (scene.rgb.width, scene.rgb.height);
    let centre = cornell::gt_center(&scene.rects).unwrap_or([sh as i64 / 2, sw as i64 / 2]);
    let (top, left) = cornell::crop_origin(centre, SYNTH_WINDOW, sw, sh);
    let win = SYNTH_WINDOW;
    let mut rgb = vec![0u8; SIDE * SIDE * 3];
    let mut depth = vec![0f32; SIDE * SIDE];
    for r in 0..SIDE {
        let sr = (top + r * win / SIDE).min(sh - 1);
        for c in 0..SIDE {
            let sc = (left + c * win / SIDE).min(sw - 1);
            let (i, s) = (r * SIDE + c, sr * sw + sc);
            rgb[3 * i..3 * i + 3].copy_from_slice(&scene.rgb.data[3 * s..3 * s + 3]);
            depth[i] = scene.depth.data[s];
        }
    }
    let zf = SIDE as f64 / win as f64;
    let at = |v: f64| (v + 0.5) * zf - 0.5;
    let grasps = scene
        .rects
        .iter()
        .map(|r| {
            let p = r.map(|q| [(q[0] - top as i32) as f64, (q[1] - left as i32) as f64]);
            let mean = |k: usize| p.iter().map(|q| q[k]).sum::<f64>() / 4.0;
            let dist = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]);
            let angle = eca_grasp::grasp::GraspRect {
                points: p.map(|q| q.map(|v| v as f32)),
            }
            .angle();
            JacquardGrasp {
                x: at(mean(1)),
                y: at(mean(0)),
                theta: -angle.to_degrees(),
                w: zf * dist(p[0], p[1]),
                h: zf * dist(p[1], p[2]),
            }
        })
        .collect();
    (
        RgbImage {
            width: SIDE,
            height: SIDE,
            data: rgb,
        },
        DepthImage {
            width: SIDE,
            height: SIDE,
            data: depth,
        },
        grasps,
    )
}

/// Writes `count` generated scenes of the set `seed` ([`synth::scene`]) into `dir` (created
/// when absent) as Jacquard samples ([`from_scene`]) `jq0000`, `jq0001`, ...:
/// `_RGB.png`, `_perfect_depth.tiff` (float32, uncompressed) and `_grasps.txt` each. Returns
/// the files written, three per sample in that order; existing files of the same names are
/// replaced (each atomically).
pub fn write_dataset(dir: &Path, count: usize, seed: u64) -> Result<Vec<PathBuf>> {
    fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut written = Vec::with_capacity(3 * count);
    for i in 0..count {
        let (rgb, depth, grasps) = from_scene(&synth::scene(seed, i));
        let id = format!("jq{i:04}");
        let files = [
            (format!("{id}_RGB.png"), synth::png(&rgb)?),
            (
                format!("{id}_perfect_depth.tiff"),
                synth::depth_tiff(&depth)?,
            ),
            (
                format!("{id}_grasps.txt"),
                grasps_text(&grasps).into_bytes(),
            ),
        ];
        for (name, bytes) in files {
            let path = dir.join(name);
            write_atomic(&path, &bytes)?;
            written.push(path);
        }
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;
    use eca_grasp::grasp::{Grasp, GraspRect};
    use eca_grasp::metric;

    fn p() -> &'static Path {
        Path::new("s_grasps.txt")
    }

    fn rect(points: RectPoints) -> GraspRect {
        GraspRect {
            points: points.map(|q| [q[0] as f32, q[1] as f32]),
        }
    }

    fn grasp(row: f32, col: f32, angle_deg: f32, length: f32, width: f32) -> Grasp {
        Grasp {
            row,
            col,
            angle: angle_deg.to_radians(),
            length,
            width,
            quality: 1.0,
        }
    }

    #[test]
    fn parses_lines_crlf_and_trailing_blanks() {
        let g = parse_grasps("512;482.5;-90;38;20\r\n 1 ; 2 ;3;4;5\n\n\n", p()).unwrap();
        assert_eq!(g.len(), 2);
        assert_eq!(
            g[0],
            JacquardGrasp {
                x: 512.0,
                y: 482.5,
                theta: -90.0,
                w: 38.0,
                h: 20.0
            }
        );
        assert_eq!(g[1].h, 5.0);
        assert!(parse_grasps("", p()).unwrap().is_empty());
    }

    #[test]
    fn malformed_lines_name_file_and_line() {
        let cases = [
            ("1;2;3;4;5\n1;2;3;4\n", 2, "5 fields"),
            ("1;2;3;4;5;6\n", 1, "5 fields"),
            ("1 2 3 4 5\n", 1, "5 fields"),
            ("1;2;3;4;5\n1;2;3;4;5\n1;y;3;4;5\n", 3, "y is not a number"),
            ("1;2;NaN;4;5\n", 1, "theta out of range"),
            ("1;2;3;inf;5\n", 1, "w out of range"),
            ("1;2;3;-4;5\n", 1, "w (opening) must be positive"),
            ("1;2;3;4;0\n", 1, "h (jaw size) must be positive"),
            ("1;2;3;4;5\n\n1;2;3;4;5\n", 2, "5 fields"),
            ("1;2;3;4;\n", 1, "h is not a number"),
        ];
        for (text, line, what) in cases {
            let e = parse_grasps(text, p()).unwrap_err();
            assert!(
                matches!(e, JacquardError::Parse { line: l, .. } if l == line),
                "{text:?}: {e}"
            );
            let s = e.to_string();
            assert!(s.starts_with(&format!("s_grasps.txt:{line}: ")), "{s}");
            assert!(s.contains(what), "{what:?} not in {s:?}");
            assert!(!s.contains('\n'), "{s:?}");
        }
    }

    /// An axis-aligned grasp by hand: centre (row 200, col 100), theta 0, opening 40, jaw
    /// 20: corners rows 190 and 210, columns 80 and 120, the opening along the columns.
    #[test]
    fn hand_made_rectangles_and_the_angle_sign() {
        let g = JacquardGrasp {
            x: 100.0,
            y: 200.0,
            theta: 0.0,
            w: 40.0,
            h: 20.0,
        };
        assert_eq!(
            g.rect_points(SIDE),
            [[190, 80], [190, 120], [210, 120], [210, 80]]
        );
        // theta = 90: the opening along the rows.
        let v = JacquardGrasp { theta: 90.0, ..g }.rect_points(SIDE);
        assert_eq!(v, [[180, 110], [220, 110], [220, 90], [180, 90]]);
        // theta = 30 (towards the downward y axis): corner 0 -> 1 goes right and down; the
        // crate's angle is -30 degrees.
        let r = rect(JacquardGrasp { theta: 30.0, ..g }.rect_points(SIDE));
        assert!(r.points[1][0] > r.points[0][0] && r.points[1][1] > r.points[0][1]);
        assert!((r.angle().to_degrees() + 30.0).abs() < 1.5, "{}", r.angle());
        // Scaled to 224 (x 0.21875) and truncated: 1024 px -> exact quarter-ish values.
        let big = JacquardGrasp {
            x: 512.0,
            y: 512.0,
            theta: 0.0,
            w: 128.0,
            h: 64.0,
        };
        assert_eq!(
            big.rect_points(224),
            [[105, 98], [105, 126], [119, 126], [119, 98]]
        );
        // 10;10;0;4;2 at 224: columns 8 -> 1.75 -> 1 and 12 -> 2.625 -> 2, rows 9 ->
        // 1.96875 -> 1 and 11 -> 2.40625 -> 2 (truncation, not rounding).
        let small = JacquardGrasp {
            x: 10.0,
            y: 10.0,
            theta: 0.0,
            w: 4.0,
            h: 2.0,
        };
        assert_eq!(small.rect_points(224), [[1, 1], [1, 2], [2, 2], [2, 1]]);
    }

    /// The metric on the hand-made ground truth rows 190..=210, columns 80..=120 (21 x 41 =
    /// 861 pixels, boundary included). A prediction of the same size shifted by `d`
    /// columns overlaps `21 x (41 - d)`: IoU = (41 - d) / (41 + d). d = 10: 31 / 51 =
    /// 0.6078; the 0.25 boundary falls between d = 24 (17 / 65 = 0.2615, correct) and
    /// d = 25 (16 / 66 = 0.2424, incorrect).
    #[test]
    fn metric_at_pinned_iou_and_angle_boundaries() {
        let gt = [rect(
            JacquardGrasp {
                x: 100.0,
                y: 200.0,
                theta: 0.0,
                w: 40.0,
                h: 20.0,
            }
            .rect_points(SIDE),
        )];
        let at = |d: f32, angle: f32| grasp(200.0, 100.0 + d, angle, 40.0, 20.0);
        assert_eq!(metric::max_iou(&at(0.0, 0.0), &gt), 1.0);
        assert_eq!(metric::max_iou(&at(10.0, 0.0), &gt), 31.0 / 51.0);
        assert_eq!(metric::max_iou(&at(24.0, 0.0), &gt), 17.0 / 65.0);
        assert!(metric::is_correct(&at(24.0, 0.0), &gt));
        assert_eq!(metric::max_iou(&at(25.0, 0.0), &gt), 16.0 / 66.0);
        assert!(!metric::is_correct(&at(25.0, 0.0), &gt));
        // Angle: 29 degrees off is correct, 31 is not (the rectangles still overlap by more
        // than 0.25: the angle test decides).
        assert!(metric::is_correct(&at(0.0, 29.0), &gt));
        assert!(!metric::is_correct(&at(0.0, 31.0), &gt));
        assert!(metric::polygon_iou(&at(0.0, 31.0).corners_f64(), &gt[0].points_f64()) > 0.25);
        // The sign: Jacquard theta = 30 is the crate's -30 degrees; +30 is 60 degrees off.
        let gt30 = [rect(
            JacquardGrasp {
                x: 100.0,
                y: 200.0,
                theta: 30.0,
                w: 40.0,
                h: 20.0,
            }
            .rect_points(SIDE),
        )];
        assert!(metric::is_correct(&at(0.0, -30.0), &gt30));
        assert!(!metric::is_correct(&at(0.0, 30.0), &gt30));
    }

    #[test]
    fn area_resize_keeps_means_and_skips_nan() {
        // 4 x 4 -> 2 x 2: plain 2 x 2 block means; a NaN is left out of its block.
        let mut d = DepthImage {
            width: 4,
            height: 4,
            data: (0..16).map(|v| v as f32).collect(),
        };
        let r = resize_depth(&d, 2);
        assert_eq!(r.data, vec![2.5, 4.5, 10.5, 12.5]);
        d.data[0] = f32::NAN;
        assert_eq!(resize_depth(&d, 2).data[0], (1.0 + 4.0 + 5.0) / 3.0);
        for v in &mut d.data[..2] {
            *v = f32::NAN;
        }
        d.data[4] = f32::NAN;
        d.data[5] = f32::INFINITY;
        assert!(resize_depth(&d, 2).data[0].is_nan());
        // 1024 -> 224 (non-integer ratio): a constant stays constant; a ramp keeps its mean.
        let ramp = DepthImage {
            width: SIDE,
            height: SIDE,
            data: (0..SIDE * SIDE).map(|i| (i % SIDE) as f32).collect(),
        };
        let small = resize_depth(&ramp, 224);
        let mean = small.data.iter().map(|&v| v as f64).sum::<f64>() / (224.0 * 224.0);
        assert!((mean - 511.5).abs() < 1e-3, "{mean}");
        let rgb = RgbImage {
            width: SIDE,
            height: SIDE,
            data: vec![77; SIDE * SIDE * 3],
        };
        assert!(resize_rgb(&rgb, 224).data.iter().all(|&v| v == 77));
    }

    #[test]
    fn generated_samples_round_trip_and_score_their_own_ground_truth() {
        let dir = tempfile::tempdir().unwrap();
        let files = write_dataset(dir.path(), 2, 3).unwrap();
        assert_eq!(files.len(), 6);
        let samples = discover(dir.path()).unwrap();
        assert_eq!(
            samples.iter().map(|s| s.id.as_str()).collect::<Vec<_>>(),
            ["jq0000", "jq0001"]
        );
        for (k, s) in samples.iter().enumerate() {
            let scene = synth::scene(3, k);
            let (rgb, depth, grasps) = from_scene(&scene);
            assert_eq!(cornell::load_rgb(&s.rgb).unwrap(), rgb);
            assert_eq!(cornell::load_depth(&s.depth).unwrap(), depth);
            let read = s.read_grasps().unwrap();
            assert_eq!(read.len(), scene.rects.len());
            for (a, b) in read.iter().zip(&grasps) {
                for (u, v) in [
                    (a.x, b.x),
                    (a.y, b.y),
                    (a.theta, b.theta),
                    (a.w, b.w),
                    (a.h, b.h),
                ] {
                    assert!((u - v).abs() <= 5e-4, "{a:?} {b:?}");
                }
            }
            let prep = load_input(s, 4, 224).unwrap();
            assert_eq!(prep.input.shape.c, 4);
            assert_eq!((prep.crop_top, prep.crop_left), (0, 0));
            // Each ground-truth grasp, decoded as a prediction would be, is correct.
            for g in &prep.gt {
                assert!(metric::is_correct(&g.as_grasp(), &prep.gt), "{g:?}");
            }
            let same = prepare(s, Some(&rgb), Some(&depth), &grasps, 4, 224).unwrap();
            assert_eq!(same.input, prep.input);
            // The sample is the Cornell crop of the scene enlarged: resized back to 224 it is
            // that crop up to the resampling, and its ground truth is the Cornell one up to
            // the corners' rounding (Cornell) and truncation (Jacquard).
            let c = synth::scene_input(&scene, 4, 224).unwrap();
            let diff = |ch: usize| {
                let n = 224 * 224;
                let (a, b) = (
                    &prep.input.data[ch * n..][..n],
                    &c.input.data[ch * n..][..n],
                );
                a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum::<f32>() / n as f32
            };
            assert!(diff(0) < 1e-3 && diff(1) < 5e-3, "{} {}", diff(0), diff(1));
            assert_eq!(prep.gt.len(), c.gt.len());
            for (a, b) in prep.gt.iter().zip(&c.gt) {
                let (ga, gb) = (a.as_grasp(), b.as_grasp());
                let near = |u: f32, v: f32| (u - v).abs() <= 1.5;
                assert!(
                    near(ga.row, gb.row) && near(ga.col, gb.col),
                    "{ga:?} {gb:?}"
                );
                assert!(
                    near(ga.length, gb.length) && near(ga.width, gb.width),
                    "{ga:?} {gb:?}"
                );
                let da = metric::angle_diff(a.angle(), b.angle()).to_degrees();
                assert!(da < 2.0, "{da} degrees: {ga:?} {gb:?}");
                assert!(metric::polygon_iou(&a.points_f64(), &b.points_f64()) > 0.8);
            }
        }
    }

    #[test]
    fn missing_files_and_wrong_sizes_are_named() {
        let dir = tempfile::tempdir().unwrap();
        write_dataset(dir.path(), 1, 1).unwrap();
        let s = discover(dir.path()).unwrap().remove(0);
        let small = RgbImage {
            width: 640,
            height: 480,
            data: vec![0; 640 * 480 * 3],
        };
        let g = s.read_grasps().unwrap();
        let e = prepare(&s, Some(&small), None, &g, 3, 224).unwrap_err();
        let m = e.to_string();
        assert!(
            m.contains("jq0000_RGB.png") && m.contains("640 x 480"),
            "{m}"
        );
        let e = prepare(&s, Some(&small), None, &[], 3, 224).unwrap_err();
        assert!(e.to_string().contains("jq0000_grasps.txt"), "{e}");
        fs::remove_file(&s.depth).unwrap();
        let e = discover(dir.path()).unwrap_err();
        assert!(e.to_string().contains("jq0000_perfect_depth.tiff"), "{e}");
        let e = discover(&dir.path().join("absent")).unwrap_err();
        assert!(e.to_string().contains("absent"), "{e}");
    }
}
