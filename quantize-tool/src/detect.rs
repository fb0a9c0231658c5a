//! `quantize detect`: one frame through the int8 runtime, the grasps it finds, the CRC of
//! its output maps (the figure the firmware prints), and optionally a PNG overlay and the
//! quantized input saved for embedding in firmware.
//!
//! The input is either a camera frame (`--rgb` / `--depth`, whichever the model's input
//! channels need), pre-processed as DESIGN section 4 says for a live frame (the crop is
//! centred on the image, since there is no ground truth), or `--input-raw`, the bytes the
//! firmware copies into `Runner::input_mut()`: HWC int8, `H * W * channels` bytes, quantized
//! with the blob's input parameters. `--save-frame` writes exactly those bytes, so
//! `detect --input-raw` of a saved frame reproduces the run bit for bit.
//!
//! Everything (inference, decoding, the PNG encoding) is computed before the first file is
//! written; the files are then written all or nothing, and a failure keeps the files that
//! were there before ([`fsutil::write_all_atomic`]).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use eca_grasp::graph::{Graph, Head, NetSpec};
use eca_grasp::grasp::{decode_int8, decode_scratch_len, DecodeConfig, Grasp, QuantMap};
use eca_grasp::preprocess::Crop;
use eca_grasp::quant::QuantParams;

use crate::cornell::{self, CornellError, Prepared, RawImages, RgbImage};
use crate::eval::MAX_GRASPS;
use crate::fsutil;
use crate::overlay::{self, Overlay};
use crate::quantize::{Int8Engine, Int8Frame, Schedule};

/// Where the frame comes from.
#[derive(Clone, Debug, PartialEq)]
pub enum FrameSource {
    /// A camera frame: RGB PNG and/or depth (float32 TIFF in metres or 16-bit PNG), what the
    /// channels need.
    Camera {
        /// `--rgb`.
        rgb: Option<PathBuf>,
        /// `--depth`.
        depth: Option<PathBuf>,
        /// `--depth-scale` (16-bit PNG depth only).
        depth_scale: Option<f32>,
    },
    /// `--camera`: a camera-frame file (raw buffers behind a header).
    CameraFile(PathBuf),
    /// `--input-raw`: the quantized HWC int8 network input.
    Raw(PathBuf),
}

/// Validated configuration of `quantize detect`.
#[derive(Clone, Debug)]
pub struct DetectConfig {
    /// The blob.
    pub blob: PathBuf,
    /// The frame.
    pub source: FrameSource,
    /// Where to save the quantized input.
    pub save_frame: Option<PathBuf>,
    /// Where to save the raw camera frame (camera-frame file).
    pub save_camera: Option<PathBuf>,
    /// Where to write the PNG overlay.
    pub png: Option<PathBuf>,
    /// Put the quality heat map beside the crop.
    pub heatmap: bool,
    /// PNG enlargement.
    pub scale: u32,
    /// Most grasps to report.
    pub max_grasps: usize,
    /// Execution schedule; `None`: the one with the smaller arena ([`Schedule::smallest`]).
    pub schedule: Option<Schedule>,
}

/// A camera frame pre-processed for the network, with the RGB image for pictures.
#[derive(Clone, Debug)]
pub struct CameraFrame {
    /// The network input (float), the crop origin and the raw frame (no ground truth: `gt`
    /// is empty).
    pub prepared: Prepared,
    /// The full RGB image, when one was loaded from a PNG.
    pub rgb: Option<RgbImage>,
    /// Full image width and height.
    pub image_size: (usize, usize),
}

/// The z16 depth scale `detect` assumes for a 16-bit PNG depth image: millimetres.
pub const DEFAULT_DEPTH_SCALE: f32 = 0.001;

/// Whether `path` starts with the PNG signature (a 16-bit depth PNG rather than a TIFF).
fn is_png(path: &Path) -> Result<bool, CornellError> {
    use std::io::Read;
    let mut head = [0u8; 8];
    let mut f = std::fs::File::open(path).map_err(|source| CornellError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let n = f.read(&mut head).map_err(|source| CornellError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(n == 8 && head == *b"\x89PNG\r\n\x1a\n")
}

/// Loads a live camera frame (DESIGN 4, "for a live camera frame: the image centre"): the
/// `size x size` crop centred on the image ([`Crop::Centre`]), pre-processed by the crate's
/// one definition ([`eca_grasp::preprocess`]). `depth` is a float32 TIFF in metres or a
/// 16-bit PNG in counts of `depth_scale` metres (default [`DEFAULT_DEPTH_SCALE`]; giving a
/// scale with a TIFF is an error). `channels` 1 needs `depth`, 3 needs `rgb`, 4 both (the
/// other one is not read).
pub fn load_frame(
    rgb: Option<&Path>,
    depth: Option<&Path>,
    depth_scale: Option<f32>,
    channels: usize,
    size: usize,
) -> Result<CameraFrame, CornellError> {
    if !matches!(channels, 1 | 3 | 4) || size == 0 {
        return Err(CornellError::Unsupported { channels, size });
    }
    let stem = rgb
        .or(depth)
        .and_then(|p| p.file_stem())
        .map_or_else(|| "frame".to_string(), |s| s.to_string_lossy().into_owned());
    let missing = |what| CornellError::MissingImage {
        stem: stem.clone(),
        channels,
        what,
    };
    let depth_path = if channels != 3 {
        Some(depth.ok_or_else(|| missing("depth"))?)
    } else {
        None
    };
    let rgb_path = if channels != 1 {
        Some(rgb.ok_or_else(|| missing("RGB"))?)
    } else {
        None
    };
    let c = rgb_path.map(cornell::load_rgb).transpose()?;
    let raw = match depth_path {
        Some(p) if is_png(p)? => {
            let d = cornell::load_depth_png16(p)?;
            let scale = depth_scale.unwrap_or(DEFAULT_DEPTH_SCALE);
            RawImages::with_units(&stem, c.as_ref(), Some(&d), scale, channels)?
        }
        Some(p) => {
            if depth_scale.is_some() {
                return Err(CornellError::Format {
                    path: p.to_path_buf(),
                    found: "a float32 TIFF (metres) with --depth-scale".into(),
                    expected: "--depth-scale only with a 16-bit PNG depth image",
                });
            }
            let d = cornell::load_depth(p)?;
            RawImages::new(&stem, c.as_ref(), Some(&d), channels)?
        }
        None => RawImages::new(&stem, c.as_ref(), None, channels)?,
    };
    let file = depth_path.or(rgb_path).unwrap_or(Path::new("frame"));
    centred_frame(&stem, file, raw, c, channels, size)
}

/// The live-frame pre-processing of `raw` (crop at the image centre) as a [`CameraFrame`].
fn centred_frame(
    stem: &str,
    file: &Path,
    raw: RawImages,
    rgb: Option<RgbImage>,
    channels: usize,
    size: usize,
) -> Result<CameraFrame, CornellError> {
    let (input, top, left) =
        cornell::preprocess_f32(stem, file, &raw, Crop::Centre, channels, size)?;
    Ok(CameraFrame {
        image_size: raw.size,
        prepared: Prepared {
            input,
            crop_top: top,
            crop_left: left,
            gt: Vec::new(),
            raw,
        },
        rgb,
    })
}

/// Loads a camera-frame file (`--camera`: raw RGB888 / RGB565 and f32 / z16 buffers behind a
/// header, as a camera's DMA buffers are recorded; [`eca_grasp::preprocess`]) and
/// pre-processes it as [`load_frame`] does. The file may not be larger than
/// [`MAX_CAMERA_FILE`].
pub fn load_camera_file(
    path: &Path,
    channels: usize,
    size: usize,
) -> Result<CameraFrame, CornellError> {
    let bytes = fsutil::read_bounded(path, MAX_CAMERA_FILE).map_err(|e| CornellError::Format {
        path: path.to_path_buf(),
        found: format!("{e:#}"),
        expected: "a camera frame file",
    })?;
    let raw = RawImages::from_camera_file(path, bytes)?;
    let stem = path
        .file_stem()
        .map_or_else(|| "frame".to_string(), |s| s.to_string_lossy().into_owned());
    centred_frame(&stem, path, raw, None, channels, size)
}

/// The largest camera-frame file `detect --camera` reads (a 4096 x 4096 RGB888 + f32 frame
/// is 112 MiB).
pub const MAX_CAMERA_FILE: u64 = 128 << 20;

/// What `detect` found.
#[derive(Clone, Debug)]
pub struct DetectResult {
    /// The blob's spec.
    pub spec: NetSpec,
    /// The blob file.
    pub blob: PathBuf,
    /// One line describing the input.
    pub source: String,
    /// Crop origin `(top, left)` in the camera image (camera frames only).
    pub crop: Option<(usize, usize)>,
    /// The quantized HWC input that was run.
    pub frame: Vec<i8>,
    /// The raw camera frame as a camera-frame file (camera inputs only).
    pub camera: Option<Vec<u8>>,
    /// The int8 maps and the top-1 grasp as the runtime decoded them.
    pub output: Int8Frame,
    /// The grasps, best first (up to `max_grasps`; the first is the runtime's top-1).
    pub grasps: Vec<Grasp>,
    /// The PNG overlay, encoded (with `--png`).
    pub png: Option<Vec<u8>>,
    /// The execution schedule that ran (the maps do not depend on it).
    pub schedule: Schedule,
    /// Arena bytes of that schedule.
    pub arena_bytes: usize,
}

impl DetectResult {
    /// `Int8Frame::maps_crc32` of the run.
    pub fn maps_crc32(&self) -> u32 {
        self.output.maps_crc32()
    }
}

/// Reads ([`fsutil::read_blob_file`], bounded) and validates a blob file (one-line errors
/// naming the file).
pub fn read_blob(path: &Path) -> Result<Vec<u8>> {
    let bytes = fsutil::read_blob_file(path)?;
    eca_grasp::blob::Model::from_bytes(&bytes)
        .with_context(|| format!("{} is not a usable model blob", path.display()))?;
    Ok(bytes)
}

/// Decodes up to `n` grasps from the int8 output maps of `graph` (quantized as `quant`
/// gives), with the reference settings otherwise ([`DecodeConfig::DEFAULT`]).
pub fn decode_maps(
    graph: &Graph,
    maps: &[Vec<i8>; 4],
    quant: impl Fn(usize) -> QuantParams,
    n: usize,
) -> Result<Vec<Grasp>> {
    let shape = graph.output_shape();
    let outs = graph.outputs();
    let m = |k: usize| {
        let q = quant(outs[k]);
        QuantMap {
            data: &maps[k],
            scale: q.scale,
            zero_point: q.zero_point,
        }
    };
    let mut scratch = vec![0f32; decode_scratch_len(shape.h, shape.w)];
    let config = DecodeConfig {
        num_peaks: n.clamp(1, MAX_GRASPS),
        ..DecodeConfig::DEFAULT
    };
    let grasps = decode_int8::<MAX_GRASPS>(
        m(0),
        m(1),
        m(2),
        m(3),
        shape.h,
        shape.w,
        &mut scratch,
        &config,
    )?;
    Ok(grasps.into_iter().collect())
}

/// Runs the detection (nothing is written; see [`write_outputs`]).
pub fn run(cfg: &DetectConfig) -> Result<DetectResult> {
    let blob = read_blob(&cfg.blob)?;
    let not_usable = || format!("{} is not a usable model blob", cfg.blob.display());
    let model = eca_grasp::blob::Model::from_bytes(&blob).with_context(not_usable)?;
    let schedule = Schedule::choose(cfg.schedule, model.graph());
    let mut engine = Int8Engine::with_schedule(&blob, schedule).with_context(not_usable)?;
    let graph = *engine.model().graph();
    let spec = graph.spec();
    let in_shape = graph.input_shape();
    let in_q = engine.quant(0);
    let (frame, source, crop, background, camera) = match &cfg.source {
        FrameSource::Raw(path) => {
            // One byte more than the input: enough to tell a longer file, never unbounded.
            let mut bytes = Vec::new();
            std::fs::File::open(path)
                .and_then(|f| {
                    use std::io::Read;
                    f.take(in_shape.len() as u64 + 1).read_to_end(&mut bytes)
                })
                .with_context(|| format!("reading {}", path.display()))?;
            if bytes.len() != in_shape.len() {
                let found = if bytes.len() > in_shape.len() {
                    format!("more than {}", in_shape.len())
                } else {
                    bytes.len().to_string()
                };
                bail!(
                    "{}: {found} bytes, but the model's input is {} x {} x {} (HWC int8) = {} bytes",
                    path.display(),
                    in_shape.h,
                    in_shape.w,
                    in_shape.c,
                    in_shape.len()
                );
            }
            let frame: Vec<i8> = bytemuck::cast_slice(&bytes).to_vec();
            let source = format!("raw frame {} ({} bytes)", path.display(), bytes.len());
            (frame, source, None, None, None)
        }
        FrameSource::Camera { .. } | FrameSource::CameraFile(_) => {
            if spec.height != spec.width {
                bail!("camera frames need a square model input, the blob has {in_shape}");
            }
            let (f, files) = match &cfg.source {
                FrameSource::Camera {
                    rgb,
                    depth,
                    depth_scale,
                } => {
                    let f = load_frame(
                        rgb.as_deref(),
                        depth.as_deref(),
                        *depth_scale,
                        spec.in_channels,
                        spec.height,
                    )?;
                    let files: Vec<String> = [depth, rgb]
                        .into_iter()
                        .flatten()
                        .map(|p| p.display().to_string())
                        .collect();
                    (f, files.join(" + "))
                }
                FrameSource::CameraFile(p) | FrameSource::Raw(p) => (
                    load_camera_file(p, spec.in_channels, spec.height)?,
                    format!("camera frame {}", p.display()),
                ),
            };
            let frame = f.prepared.int8(in_q)?;
            let (top, left) = (f.prepared.crop_top, f.prepared.crop_left);
            let source = format!(
                "{files}: {} x {} image, crop {} x {} at row {top}, col {left} (image centre)",
                f.image_size.0, f.image_size.1, spec.height, spec.width
            );
            let background = match (&f.rgb, spec.in_channels) {
                (Some(c), 3 | 4) => Some(overlay::crop_rgb(c, top, left, spec.height)?),
                _ => None,
            };
            let camera = f.prepared.raw.camera_file().to_vec();
            (frame, source, Some((top, left)), background, Some(camera))
        }
    };
    let output = engine
        .run_raw::<eca_grasp::kernels::Active>(&frame, |_, _| {})
        .context("int8 inference")?;
    let grasps = decode_maps(&graph, &output.maps, |t| engine.quant(t), cfg.max_grasps)
        .context("decoding the grasps")?;
    check_finite(&grasps, &format!("{}", cfg.blob.display()))?;
    let png = match &cfg.png {
        None => None,
        Some(_) => {
            let background = match background {
                Some(b) => b,
                None => overlay::input_picture(&frame, in_shape, in_q)?,
            };
            let quality: Option<Vec<f32>> = cfg.heatmap.then(|| {
                let q = engine.quant(graph.outputs()[Head::Pos as usize]);
                output.maps[Head::Pos as usize]
                    .iter()
                    .map(|&v| q.dequantize(v))
                    .collect()
            });
            let img = overlay::render(&Overlay {
                background: &background,
                grasps: &grasps,
                quality: quality.as_deref(),
                scale: cfg.scale,
            });
            Some(overlay::encode_png(&img)?)
        }
    };
    Ok(DetectResult {
        spec,
        blob: cfg.blob.clone(),
        source,
        crop,
        frame,
        camera,
        output,
        grasps,
        png,
        schedule,
        arena_bytes: engine.arena_bytes(),
    })
}

/// Refuses grasps with a non-finite field (a blob whose output scales overflow would
/// otherwise print `inf` lengths as a success): the error names `origin`.
pub fn check_finite(grasps: &[Grasp], origin: &str) -> Result<()> {
    for (i, g) in grasps.iter().enumerate() {
        let fields = [
            ("row", g.row),
            ("col", g.col),
            ("angle", g.angle),
            ("length", g.length),
            ("width", g.width),
            ("quality", g.quality),
        ];
        if let Some((name, v)) = fields.iter().find(|(_, v)| !v.is_finite()) {
            bail!(
                "{origin}: grasp {} has a non-finite {name} ({v}); the blob's output scales are not usable",
                i + 1
            );
        }
    }
    Ok(())
}

/// Writes `--save-frame`, `--save-camera` and `--png`, all or nothing
/// ([`fsutil::write_all_atomic`]: on a failure the files that were there before are kept).
pub fn write_outputs(cfg: &DetectConfig, r: &DetectResult) -> Result<()> {
    let mut files: Vec<(&Path, &[u8])> = Vec::new();
    if let Some(p) = &cfg.save_frame {
        files.push((p, bytemuck::cast_slice(&r.frame)));
    }
    if let (Some(p), Some(cam)) = (&cfg.save_camera, &r.camera) {
        files.push((p, cam));
    }
    if let (Some(p), Some(png)) = (&cfg.png, &r.png) {
        files.push((p, png));
    }
    fsutil::write_all_atomic(&files)
}

/// Writes the grasps and the `maps-crc32:` line (to stdout in the CLI).
pub fn write_result(w: &mut impl std::io::Write, r: &DetectResult) -> std::io::Result<()> {
    let s = r.spec;
    writeln!(
        w,
        "model: {} C={} input {} x {} x {} ({}), schedule {} (arena {} bytes)",
        s.arch,
        s.channels,
        s.in_channels,
        s.height,
        s.width,
        r.blob.display(),
        r.schedule,
        r.arena_bytes
    )?;
    writeln!(w, "input: {}", r.source)?;
    if r.grasps.is_empty() {
        writeln!(
            w,
            "no grasp: no quality peak above {}",
            DecodeConfig::DEFAULT.threshold_abs
        )?;
    } else {
        write!(
            w,
            "{:>2} {:>5} {:>5} {:>9} {:>7} {:>7} {:>8}",
            "#", "row", "col", "angle_deg", "length", "width", "quality"
        )?;
        if r.crop.is_some() {
            write!(w, " {:>8} {:>8}", "img_row", "img_col")?;
        }
        writeln!(w)?;
        for (i, g) in r.grasps.iter().enumerate() {
            write!(
                w,
                "{:>2} {:>5} {:>5} {:>9.2} {:>7.2} {:>7.2} {:>8.4}",
                i + 1,
                g.row,
                g.col,
                g.angle.to_degrees(),
                g.length,
                g.width,
                g.quality
            )?;
            if let Some((top, left)) = r.crop {
                write!(w, " {:>8} {:>8}", g.row + top as f32, g.col + left as f32)?;
            }
            writeln!(w)?;
        }
    }
    writeln!(w, "maps-crc32: {:08x}", r.maps_crc32())?;
    Ok(())
}
