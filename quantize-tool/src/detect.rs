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
//! written; when a later write fails, the files written before it are removed.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use eca_grasp::float_ref::Tensor;
use eca_grasp::graph::{Graph, Head, NetSpec, Shape};
use eca_grasp::grasp::{decode_int8, decode_scratch_len, DecodeConfig, Grasp, QuantMap};
use eca_grasp::quant::QuantParams;

use crate::cli::DetectArgs;
use crate::cornell::{self, CornellError, Prepared, RgbImage};
use crate::eval::MAX_GRASPS;
use crate::fsutil;
use crate::overlay::{self, Overlay, MAX_SCALE};
use crate::quantize::{Int8Engine, Int8Frame, Schedule};

/// Where the frame comes from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum FrameSource {
    /// A camera frame: RGB PNG and/or float32 depth TIFF (what the channels need).
    Camera {
        /// `--rgb`.
        rgb: Option<PathBuf>,
        /// `--depth`.
        depth: Option<PathBuf>,
    },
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

impl DetectConfig {
    /// Validates the parsed arguments.
    pub fn from_args(a: DetectArgs) -> Result<Self> {
        let source = match (a.input_raw, a.rgb, a.depth) {
            (Some(raw), None, None) => FrameSource::Raw(raw),
            (Some(_), _, _) => bail!("--input-raw cannot be combined with --rgb / --depth"),
            (None, None, None) => {
                bail!("give the frame: --rgb R.png and/or --depth D.tiff, or --input-raw FRAME.bin")
            }
            (None, rgb, depth) => FrameSource::Camera { rgb, depth },
        };
        if a.heatmap && a.png.is_none() {
            bail!("--heatmap needs --png OUT.png");
        }
        if !(1..=MAX_SCALE).contains(&a.scale) {
            bail!("--scale must be in 1..={MAX_SCALE}, got {}", a.scale);
        }
        if !(1..=MAX_GRASPS).contains(&a.grasps) {
            bail!("--grasps must be in 1..={MAX_GRASPS}, got {}", a.grasps);
        }
        let cfg = DetectConfig {
            blob: a.blob,
            source,
            save_frame: a.save_frame,
            png: a.png,
            heatmap: a.heatmap,
            scale: a.scale,
            max_grasps: a.grasps,
            schedule: a.schedule.map(Schedule::from),
        };
        let outputs: Vec<&PathBuf> = cfg.save_frame.iter().chain(cfg.png.iter()).collect();
        let mut inputs = vec![&cfg.blob];
        match &cfg.source {
            FrameSource::Raw(p) => inputs.push(p),
            FrameSource::Camera { rgb, depth } => inputs.extend(rgb.iter().chain(depth.iter())),
        }
        for o in &outputs {
            if inputs.iter().any(|i| same_file(i, o)) {
                bail!("output {} would overwrite an input", o.display());
            }
        }
        if outputs.len() == 2 && same_file(outputs[0], outputs[1]) {
            bail!(
                "--save-frame and --png name the same file {}",
                outputs[0].display()
            );
        }
        Ok(cfg)
    }
}

fn same_file(a: &Path, b: &Path) -> bool {
    a == b
        || matches!(
            (std::fs::canonicalize(a), std::fs::canonicalize(b)),
            (Ok(x), Ok(y)) if x == y
        )
}

/// A camera frame pre-processed for the network, with the RGB image for pictures.
#[derive(Clone, Debug)]
pub struct CameraFrame {
    /// The network input and crop origin (no ground truth: `gt` is empty).
    pub prepared: Prepared,
    /// The full RGB image, when one was loaded.
    pub rgb: Option<RgbImage>,
    /// Full image width and height.
    pub image_size: (usize, usize),
}

/// Loads a live camera frame (DESIGN 4, "for a live camera frame: the image centre"): the
/// `size x size` crop centred on the image (`left = max(0, min(w/2 - size/2, w - size))`,
/// likewise top), the depth channel `clip(d - mean, -1, 1)` and the RGB channels
/// `/ 255 - mean`, exactly [`cornell::load_input`]'s normalisation. `channels` 1 needs
/// `depth`, 3 needs `rgb`, 4 both (the other one is not read).
pub fn load_frame(
    rgb: Option<&Path>,
    depth: Option<&Path>,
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
    let d = depth_path.map(cornell::load_depth).transpose()?;
    let c = rgb_path.map(cornell::load_rgb).transpose()?;
    if let (Some(d), Some(c)) = (&d, &c) {
        if (d.width, d.height) != (c.width, c.height) {
            return Err(CornellError::SizeMismatch {
                stem,
                rgb: (c.width, c.height),
                depth: (d.width, d.height),
            });
        }
    }
    let (width, height) = match (&d, &c) {
        (Some(d), _) => (d.width, d.height),
        (None, Some(c)) => (c.width, c.height),
        (None, None) => return Err(missing("depth")),
    };
    let center = [(height / 2) as i64, (width / 2) as i64];
    let (top, left) = cornell::crop_origin(center, size, width, height);
    let mut data = Vec::with_capacity(channels * size * size);
    if let (Some(d), Some(p)) = (&d, depth_path) {
        data.extend(cornell::normalise_depth(d, p, top, left, size)?);
    }
    if let (Some(c), Some(p)) = (&c, rgb_path) {
        data.extend(cornell::normalise_rgb(c, p, top, left, size)?);
    }
    Ok(CameraFrame {
        prepared: Prepared {
            input: Tensor {
                shape: Shape::new(channels, size, size),
                data,
            },
            crop_top: top,
            crop_left: left,
            gt: Vec::new(),
        },
        rgb: c,
        image_size: (width, height),
    })
}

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

/// Reads and validates a blob file (one-line errors naming the file).
pub fn read_blob(path: &Path) -> Result<Vec<u8>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading blob {}", path.display()))?;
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
    let (frame, source, crop, background) = match &cfg.source {
        FrameSource::Raw(path) => {
            let bytes =
                std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
            if bytes.len() != in_shape.len() {
                bail!(
                    "{}: {} bytes, but the model's input is {} x {} x {} (HWC int8) = {} bytes",
                    path.display(),
                    bytes.len(),
                    in_shape.h,
                    in_shape.w,
                    in_shape.c,
                    in_shape.len()
                );
            }
            let frame: Vec<i8> = bytemuck::cast_slice(&bytes).to_vec();
            let source = format!("raw frame {} ({} bytes)", path.display(), bytes.len());
            (frame, source, None, None)
        }
        FrameSource::Camera { rgb, depth } => {
            if spec.height != spec.width {
                bail!("camera frames need a square model input, the blob has {in_shape}");
            }
            let f = load_frame(
                rgb.as_deref(),
                depth.as_deref(),
                spec.in_channels,
                spec.height,
            )?;
            let frame = engine.quantize_frame(&f.prepared.input)?;
            let (top, left) = (f.prepared.crop_top, f.prepared.crop_left);
            let files: Vec<String> = [depth, rgb]
                .into_iter()
                .flatten()
                .map(|p| p.display().to_string())
                .collect();
            let source = format!(
                "{}: {} x {} image, crop {} x {} at row {top}, col {left} (image centre)",
                files.join(" + "),
                f.image_size.0,
                f.image_size.1,
                spec.height,
                spec.width
            );
            let background = match (&f.rgb, spec.in_channels) {
                (Some(c), 3 | 4) => Some(overlay::crop_rgb(c, top, left, spec.height)?),
                _ => None,
            };
            (frame, source, Some((top, left)), background)
        }
    };
    let output = engine
        .run_raw::<eca_grasp::kernels::Active>(&frame, |_, _| {})
        .context("int8 inference")?;
    let grasps = decode_maps(&graph, &output.maps, |t| engine.quant(t), cfg.max_grasps)
        .context("decoding the grasps")?;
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
        output,
        grasps,
        png,
        schedule,
        arena_bytes: engine.arena_bytes(),
    })
}

/// Writes `--save-frame` and `--png` (each atomically); when one write fails, the files
/// already written are removed.
pub fn write_outputs(cfg: &DetectConfig, r: &DetectResult) -> Result<()> {
    let mut files: Vec<(&Path, &[u8])> = Vec::new();
    if let Some(p) = &cfg.save_frame {
        files.push((p, bytemuck::cast_slice(&r.frame)));
    }
    if let (Some(p), Some(png)) = (&cfg.png, &r.png) {
        files.push((p, png));
    }
    write_all_or_nothing(&files)
}

/// Writes every `(path, bytes)` atomically, in order; on the first failure removes the ones
/// already written and returns the error.
pub fn write_all_or_nothing(files: &[(&Path, &[u8])]) -> Result<()> {
    for (i, (path, bytes)) in files.iter().enumerate() {
        if let Err(e) = fsutil::write_atomic(path, bytes) {
            for (done, _) in &files[..i] {
                let _ = std::fs::remove_file(done);
            }
            return Err(e);
        }
    }
    Ok(())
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
