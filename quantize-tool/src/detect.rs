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
//! To compare the runtime with another engine on the same input, `--save-maps` writes the
//! four int8 output maps the runtime computed ([`maps_bytes`]: planar pos, cos, sin, width,
//! each `H x W` row-major), `--maps-raw` decodes maps in that layout instead of running the
//! network ([`FrameSource::Maps`], [`read_maps`]), and `--json` writes the result as JSON
//! ([`DetectJson`]).
//!
//! Everything (inference, decoding, the PNG encoding) is computed before the first file is
//! written; the files are then written all or nothing, and a failure keeps the files that
//! were there before ([`fsutil::write_all_atomic`]).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use eca_grasp::graph::{Graph, Head, NetSpec};
use eca_grasp::grasp::{decode_int8, decode_scratch_len, DecodeConfig, Grasp, QuantMap};
use eca_grasp::preprocess::{Crop, CAMERA_FILE_HEADER};
use eca_grasp::quant::QuantParams;
use serde::Serialize;

use crate::cornell::{self, CornellError, Prepared, RawImages, RgbImage};
use crate::engine::{check_finite, Int8Engine, Int8Frame, MAX_GRASPS};
use crate::eval::GraspJson;
use crate::fsutil;
use crate::overlay::{self, Overlay};
use crate::schedule::Schedule;

/// Where the frame comes from (or, with [`FrameSource::Maps`], the output maps in place of a
/// network run).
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
    /// `--maps-raw`: no frame and no network run; the four int8 output maps (the layout
    /// `--save-maps` writes, [`read_maps`]) are decoded with the blob's output quantization.
    Maps(PathBuf),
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
    /// Execution schedule; `None`: the host default ([`Schedule::HOST_DEFAULT`], the tensor
    /// schedule).
    pub schedule: Option<Schedule>,
    /// With the streamed schedule: its plan within this many arena bytes
    /// ([`Int8Engine::with_stream_budget`]); `None`: the smallest plan.
    pub stream_budget: Option<usize>,
    /// Where to write the four int8 output maps (`--save-maps`, [`maps_bytes`]).
    pub save_maps: Option<PathBuf>,
    /// Where to write the result as JSON (`--json`, [`DetectJson`]).
    pub json: Option<PathBuf>,
    /// Another engine's four int8 maps for the same input (`--compare-maps`, the layout of
    /// [`maps_bytes`]), compared with the runtime's ([`MapsComparison`]).
    pub compare_maps: Option<PathBuf>,
}

/// One output map of another engine against the runtime's.
#[derive(Clone, Copy, Debug, Serialize, PartialEq, Eq)]
pub struct MapDiff {
    /// `pos`, `cos`, `sin` or `width`.
    pub name: &'static str,
    /// Largest `|other - ours|` in int8 steps.
    pub max_abs_diff: u32,
    /// Pixels where the two differ.
    pub differing: usize,
    /// Pixels of the map.
    pub pixels: usize,
}

/// `--compare-maps`: another engine's maps (LiteRT, an NPU) against the runtime's on the same
/// network input, and the grasps decoded from them.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct MapsComparison {
    /// The file compared.
    pub file: String,
    /// All four maps byte-identical.
    pub identical: bool,
    /// Per map, in [`Head::ALL`] order.
    pub maps: Vec<MapDiff>,
    /// The top-1 grasps agree ([`crate::eval::top1_agree`]: the other engine's top-1 is
    /// correct against the runtime's by the Cornell rectangle metric, or both have none).
    pub agree: bool,
    /// The grasps decoded from the other maps, best first.
    pub grasps: Vec<DetectGraspJson>,
}

/// Compares `other` with the runtime's `ours` maps (value by value, in the heads' precision:
/// both of the same one); `theirs` are the grasps decoded from `other`, `our_grasps` the
/// runtime's.
pub fn compare_maps(
    file: &Path,
    ours: &Int8Frame,
    other: &Int8Frame,
    our_grasps: &[Grasp],
    theirs: &[Grasp],
) -> MapsComparison {
    let maps: Vec<MapDiff> = Head::ALL
        .iter()
        .map(|&h| {
            let (a, b) = (ours.values(h), other.values(h));
            MapDiff {
                name: match h {
                    Head::Pos => "pos",
                    Head::Cos => "cos",
                    Head::Sin => "sin",
                    Head::Width => "width",
                },
                max_abs_diff: a
                    .iter()
                    .zip(&b)
                    .map(|(&x, &y)| (x - y).unsigned_abs())
                    .max()
                    .unwrap_or(0),
                differing: a.iter().zip(&b).filter(|(x, y)| x != y).count(),
                pixels: a.len(),
            }
        })
        .collect();
    MapsComparison {
        file: file.display().to_string(),
        identical: maps.iter().all(|m| m.differing == 0),
        maps,
        agree: crate::eval::top1_agree(our_grasps, theirs),
        grasps: theirs.iter().map(DetectGraspJson::from).collect(),
    }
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

/// Loads a live camera frame (DESIGN 4, "for a live camera frame: the image centre"): the
/// `size x size` crop centred on the image ([`Crop::Centre`]), pre-processed by the crate's
/// one definition ([`eca_grasp::preprocess`]). `depth` is a float32 TIFF in metres or a
/// 16-bit PNG in counts of `depth_scale` metres (default [`DEFAULT_DEPTH_SCALE`]; giving a
/// scale with a TIFF is an error). `channels` 1 needs `depth`, 3 needs `rgb`, 4 both (the
/// other one is not read). Each file is opened once and its format told from the bytes
/// read ([`fsutil::read_once`]), so a pipe (`--depth /dev/stdin`, `<(...)`) works; an image
/// larger than [`cornell::MAX_FRAME_SIDE`] on a side is refused before it is decoded.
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
    let depth_bytes = depth_path
        .map(|p| cornell::read_file(p, cornell::MAX_IMAGE_FILE).map(|b| (p, b)))
        .transpose()?;
    let raw = match &depth_bytes {
        Some((p, bytes)) if cornell::is_png(bytes) => {
            let d = cornell::decode_depth_png16(bytes, p)?;
            let scale = depth_scale.unwrap_or(DEFAULT_DEPTH_SCALE);
            RawImages::with_units(&stem, c.as_ref(), Some(&d), scale, channels)?
        }
        Some((p, bytes)) => {
            if depth_scale.is_some() {
                return Err(CornellError::Format {
                    path: p.to_path_buf(),
                    found: "a float32 TIFF (metres) with --depth-scale".into(),
                    expected: "--depth-scale only with a 16-bit PNG depth image",
                });
            }
            let d = cornell::decode_depth(bytes, p)?;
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
/// pre-processes it as [`load_frame`] does. The file is opened once ([`fsutil::read_once`]:
/// a pipe works); a header whose frame is larger than [`cornell::MAX_FRAME_SIDE`] on a side
/// is refused before the rest is read, and the file may not be larger than
/// [`MAX_CAMERA_FILE`], the size of the largest frame of that side: the limits `--save-camera`
/// is held to as well.
pub fn load_camera_file(
    path: &Path,
    channels: usize,
    size: usize,
) -> Result<CameraFrame, CornellError> {
    let bytes = fsutil::read_once(path, |f| {
        use std::io::Read;
        let mut head = Vec::with_capacity(CAMERA_FILE_HEADER);
        (&mut *f)
            .take(CAMERA_FILE_HEADER as u64)
            .read_to_end(&mut head)?;
        if camera_header_size(&head)
            .is_some_and(|(w, h)| cornell::check_frame_size(path, w, h).is_err())
        {
            return Ok(head);
        }
        let mut rest = fsutil::read_up_to(f, MAX_CAMERA_FILE - head.len() as u64)?;
        head.append(&mut rest);
        Ok(head)
    })
    .map_err(|source| CornellError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    if let Some((w, h)) = camera_header_size(&bytes) {
        cornell::check_frame_size(path, w, h)?;
    }
    if bytes.len() as u64 > MAX_CAMERA_FILE {
        return Err(CornellError::Format {
            path: path.to_path_buf(),
            found: format!("more than {MAX_CAMERA_FILE} bytes"),
            expected: "a camera frame file of at most 4096 x 4096 pixels",
        });
    }
    let raw = RawImages::from_camera_file(path, bytes)?;
    let stem = path
        .file_stem()
        .map_or_else(|| "frame".to_string(), |s| s.to_string_lossy().into_owned());
    centred_frame(&stem, path, raw, None, channels, size)
}

/// Width and height from a camera-frame file header (`None` without a whole header with the
/// `EGCF` magic; the parser then names what is wrong).
fn camera_header_size(bytes: &[u8]) -> Option<(u64, u64)> {
    use eca_grasp::preprocess::CAMERA_FILE_MAGIC;
    if bytes.len() < CAMERA_FILE_HEADER || bytes[..4] != CAMERA_FILE_MAGIC {
        return None;
    }
    let u32_at =
        |at: usize| u32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]]);
    Some((u32_at(8).into(), u32_at(12).into()))
}

/// The length of the camera-frame file of a `width x height` frame in the widest formats
/// (RGB888 colour and f32 depth): the header, the colour rows padded to 4 bytes, the depth.
pub const fn camera_file_len(width: u64, height: u64) -> u64 {
    let pixels = width * height;
    CAMERA_FILE_HEADER as u64 + ((3 * pixels + 3) & !3) + 4 * pixels
}

/// The largest camera-frame file `detect --camera` reads and `--save-camera` writes: the
/// file of a [`cornell::MAX_FRAME_SIDE`]-square frame in the widest formats
/// ([`camera_file_len`]: 117,440,544 bytes), so that every frame the tool reads can be
/// saved and read back, and nothing is saved that `--camera` refuses.
pub const MAX_CAMERA_FILE: u64 = camera_file_len(
    cornell::MAX_FRAME_SIDE as u64,
    cornell::MAX_FRAME_SIDE as u64,
);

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
    /// The quantized HWC input that was run (empty with [`FrameSource::Maps`]).
    pub frame: Vec<i8>,
    /// The raw camera frame as a camera-frame file (camera inputs only).
    pub camera: Option<Vec<u8>>,
    /// The int8 maps and the top-1 grasp as the runtime decoded them (with
    /// [`FrameSource::Maps`]: the maps read from the file and their top-1 grasp).
    pub output: Int8Frame,
    /// The grasps, best first (up to `max_grasps`; the first is the runtime's top-1).
    pub grasps: Vec<Grasp>,
    /// The PNG overlay, encoded (with `--png`).
    pub png: Option<Vec<u8>>,
    /// The execution schedule that ran (the maps do not depend on it); `None` when the
    /// network was not run ([`FrameSource::Maps`]).
    pub schedule: Option<Schedule>,
    /// True when that schedule is the default ([`Schedule::HOST_DEFAULT`]), not one chosen
    /// with `--schedule`.
    pub schedule_default: bool,
    /// Arena bytes of that schedule (0 when the network was not run).
    pub arena_bytes: usize,
    /// The streamed plan's executed MACs over the graph's and the tensors it keeps beyond
    /// the bottleneck's ([`eca_grasp::stream::StreamPlan::keep_mask`]); `None` with the
    /// tensor schedule.
    pub stream_plan: Option<(f64, u64)>,
    /// With `--compare-maps`: the other engine's maps against these.
    pub compare: Option<MapsComparison>,
}

impl DetectResult {
    /// `Int8Frame::maps_crc32` of the run.
    pub fn maps_crc32(&self) -> u32 {
        self.output.maps_crc32()
    }

    /// The result as `--json` writes it.
    pub fn json(&self) -> DetectJson {
        let s = self.spec;
        DetectJson {
            blob: self.blob.display().to_string(),
            arch: s.arch.name().to_string(),
            channels: s.channels,
            in_channels: s.in_channels,
            height: s.height,
            width: s.width,
            source: self.source.clone(),
            crop: self.crop.map(|(top, left)| [top, left]),
            maps_crc32: format!("{:08x}", self.maps_crc32()),
            grasps: self.grasps.iter().map(DetectGraspJson::from).collect(),
            compare: self.compare.clone(),
        }
    }
}

/// One grasp as `--json` writes it: [`GraspJson`] (crop coordinates, angle in radians) and
/// the quality.
#[derive(Clone, Copy, Debug, Serialize, PartialEq)]
pub struct DetectGraspJson {
    /// Centre, angle, opening and jaw width, as in `eval`'s JSON.
    #[serde(flatten)]
    pub grasp: GraspJson,
    /// Smoothed quality at the centre.
    pub quality: f64,
}

impl From<&Grasp> for DetectGraspJson {
    fn from(g: &Grasp) -> Self {
        DetectGraspJson {
            grasp: GraspJson::from(g),
            quality: g.quality as f64,
        }
    }
}

/// The result of `detect` as `--json` writes it: `{"blob", "arch", "channels",
/// "in_channels", "height", "width", "source", "crop", "maps_crc32", "grasps"}`.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct DetectJson {
    /// The blob file, as given.
    pub blob: String,
    /// Architecture name (`eca-graspnet`, ...).
    pub arch: String,
    /// Channel size C of the model.
    pub channels: usize,
    /// Input channels (1 depth, 3 RGB, 4 depth + RGB).
    pub in_channels: usize,
    /// Input height in pixels.
    pub height: usize,
    /// Input width in pixels.
    pub width: usize,
    /// The `input:` line: what was run (or which maps were decoded).
    pub source: String,
    /// Crop origin `[top, left]` in the camera image; `null` without a camera frame.
    pub crop: Option<[usize; 2]>,
    /// [`DetectResult::maps_crc32`] as 8 lowercase hex digits (the `maps-crc32:` line).
    pub maps_crc32: String,
    /// The grasps, best first.
    pub grasps: Vec<DetectGraspJson>,
    /// With `--compare-maps`: the comparison ([`MapsComparison`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub compare: Option<MapsComparison>,
}

/// The four output maps as `--save-maps` writes them: planar, in [`Head::ALL`] order (pos,
/// cos, sin, width), each `H x W` row-major; `4 * H * W` values of the heads' precision
/// (int16 little-endian: two bytes each), what [`read_maps`] reads and what
/// [`Int8Frame::maps_crc32`] is computed over.
pub fn maps_bytes(maps: &[Vec<i8>; 4]) -> Vec<u8> {
    maps.iter()
        .flat_map(|m| bytemuck::cast_slice::<i8, u8>(m).iter().copied())
        .collect()
}

/// Reads `--maps-raw`: exactly `4 * H * W` values (`H x W` the output shape of `graph`) in
/// the layout of [`maps_bytes`], of the heads' `precision` (int8: one byte a value; int16:
/// two, little-endian, as an int16 TFLite model's outputs are), opened once
/// ([`fsutil::read_once`]). The read is bounded (one byte more than that, to tell a longer
/// file); a file of another length is a one-line error naming the file, the length found
/// and the length expected. The maps hold the file's bytes (as [`Int8Frame::maps`]).
pub fn read_maps(
    path: &Path,
    graph: &Graph,
    precision: eca_grasp::kernels::Precision,
) -> Result<[Vec<i8>; 4]> {
    let out = graph.output_shape();
    let len = out.h * out.w * precision.bytes();
    let want = 4 * len;
    let bytes = fsutil::read_once(path, |f| fsutil::read_up_to(f, want as u64))
        .with_context(|| format!("reading {}", path.display()))?;
    if bytes.len() != want {
        let found = if bytes.len() > want {
            format!("more than {want}")
        } else {
            bytes.len().to_string()
        };
        bail!(
            "{}: {found} bytes, but the model's output maps are 4 x {} x {} (pos, cos, sin, width; {}) = {want} bytes",
            path.display(),
            out.h,
            out.w,
            precision_name(precision)
        );
    }
    let maps: &[i8] = bytemuck::cast_slice(&bytes);
    Ok(std::array::from_fn(|k| {
        maps[k * len..(k + 1) * len].to_vec()
    }))
}

/// `int8` or `int16 little-endian`, for messages.
fn precision_name(p: eca_grasp::kernels::Precision) -> &'static str {
    match p {
        eca_grasp::kernels::Precision::Int8 => "int8",
        eca_grasp::kernels::Precision::Int16 => "int16 little-endian",
    }
}

/// Reads ([`fsutil::read_blob_file`], bounded) and validates a blob file (one-line errors
/// naming the file), with its weights unpacked to the portable OHWI layout
/// ([`eca_grasp::blob::unpack`]: a blob packed for a board, e.g. `--pack m55`, runs on the
/// host's kernels with the same values).
pub fn read_blob(path: &Path) -> Result<Vec<u8>> {
    let bytes = fsutil::read_blob_file(path)?;
    eca_grasp::blob::unpack(&bytes)
        .with_context(|| format!("{} is not a usable model blob", path.display()))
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
    let config = top_n_config(n);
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

/// The reference decoding with `n` peaks (at least 1, at most [`MAX_GRASPS`]).
fn top_n_config(n: usize) -> DecodeConfig {
    DecodeConfig {
        num_peaks: n.clamp(1, MAX_GRASPS),
        ..DecodeConfig::DEFAULT
    }
}

/// The grasps of a frame's maps, whatever the heads' precision ([`decode_maps`] for int8;
/// int16 maps dequantized in f32, exactly as the runtime's decoder does, then decoded as
/// floats).
pub fn decode_frame(
    graph: &Graph,
    frame: &Int8Frame,
    quant: impl Fn(usize) -> QuantParams,
    n: usize,
) -> Result<Vec<Grasp>> {
    if frame.precision == eca_grasp::kernels::Precision::Int8 {
        return decode_maps(graph, &frame.maps, quant, n);
    }
    let shape = graph.output_shape();
    let outs = graph.outputs();
    let maps: Vec<Vec<f32>> = Head::ALL
        .iter()
        .map(|&h| frame.dequantized(h, quant(outs[h as usize])))
        .collect();
    let mut scratch = vec![0f32; decode_scratch_len(shape.h, shape.w)];
    let config = top_n_config(n);
    let grasps = eca_grasp::grasp::decode::<MAX_GRASPS>(
        &maps[0],
        &maps[1],
        &maps[2],
        &maps[3],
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
    if let FrameSource::Maps(path) = &cfg.source {
        return run_maps(cfg, &model, path);
    }
    let schedule = Schedule::choose(cfg.schedule);
    let mut engine = Int8Engine::with_stream_budget(&blob, schedule, cfg.stream_budget)
        .with_context(not_usable)?;
    let graph = *engine.model().graph();
    let spec = graph.spec();
    let in_shape = graph.input_shape();
    let in_q = engine.quant(0);
    let (frame, source, crop, background, camera) = match &cfg.source {
        FrameSource::Raw(path) => {
            // An int16 input (`--precision int16`): two bytes a value, little-endian.
            let in_precision = engine.model().precision(0);
            let want = in_shape.len() * in_precision.bytes();
            // One byte more than the input: enough to tell a longer file, never unbounded.
            let bytes = fsutil::read_once(path, |f| fsutil::read_up_to(f, want as u64))
                .with_context(|| format!("reading {}", path.display()))?;
            if bytes.len() != want {
                let found = if bytes.len() > want {
                    format!("more than {want}")
                } else {
                    bytes.len().to_string()
                };
                bail!(
                    "{}: {found} bytes, but the model's input is {} x {} x {} (HWC {}) = {want} bytes",
                    path.display(),
                    in_shape.h,
                    in_shape.w,
                    in_shape.c,
                    precision_name(in_precision)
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
                FrameSource::CameraFile(p) | FrameSource::Raw(p) | FrameSource::Maps(p) => (
                    load_camera_file(p, spec.in_channels, spec.height)?,
                    format!("camera frame {}", p.display()),
                ),
            };
            let frame = engine.frame_of(&f.prepared)?;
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
            // Never saved when `--camera` would refuse it (the image decoders already hold
            // frames to the same side).
            let (w, h) = f.image_size;
            cornell::check_frame_size(Path::new(&files), w as u64, h as u64)?;
            if camera.len() as u64 > MAX_CAMERA_FILE {
                bail!("{files}: the camera frame file would be {} bytes, more than the {MAX_CAMERA_FILE} --camera reads", camera.len());
            }
            (frame, source, Some((top, left)), background, Some(camera))
        }
        FrameSource::Maps(_) => unreachable!("--maps-raw returned above"),
    };
    let output = engine
        .run_raw::<eca_grasp::kernels::Active>(&frame, |_, _| {})
        .context("int8 inference")?;
    let grasps = decode_frame(&graph, &output, |t| engine.quant(t), cfg.max_grasps)
        .context("decoding the grasps")?;
    check_finite(&grasps, &format!("{}", cfg.blob.display()))?;
    let compare = match &cfg.compare_maps {
        None => None,
        Some(path) => {
            let other = Int8Frame {
                maps: read_maps(path, &graph, output.precision)?,
                precision: output.precision,
                grasps: Vec::new(),
            };
            let theirs = decode_frame(&graph, &other, |t| engine.quant(t), cfg.max_grasps)
                .with_context(|| format!("decoding the grasps of {}", path.display()))?;
            check_finite(&theirs, &format!("{}", path.display()))?;
            Some(compare_maps(path, &output, &other, &grasps, &theirs))
        }
    };
    let png = match &cfg.png {
        None => None,
        Some(_) => {
            let background = match background {
                Some(b) => b,
                None => {
                    overlay::input_picture_of(&frame, engine.model().precision(0), in_shape, in_q)?
                }
            };
            let quality: Option<Vec<f32>> = cfg.heatmap.then(|| {
                output.dequantized(Head::Pos, engine.quant(graph.outputs()[Head::Pos as usize]))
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
        schedule: Some(schedule),
        schedule_default: cfg.schedule.is_none(),
        arena_bytes: engine.arena_bytes(),
        stream_plan: engine.stream_plan().map(|p| {
            (
                p.executed_macs() as f64 / p.graph_macs().max(1) as f64,
                p.keep_mask(),
            )
        }),
        compare,
    })
}

/// `--maps-raw`: decodes the maps of `path` ([`read_maps`]) with the output quantization of
/// `model`, without running the network.
fn run_maps(
    cfg: &DetectConfig,
    model: &eca_grasp::blob::Model<'_>,
    path: &Path,
) -> Result<DetectResult> {
    let graph = *model.graph();
    let precision = model.precision(graph.outputs()[0]);
    let frame = Int8Frame {
        maps: read_maps(path, &graph, precision)?,
        precision,
        grasps: Vec::new(),
    };
    // As `Int8Engine::quant`.
    let quant = |t| {
        model.tensor_quant(t).map_or(QuantParams::new(1.0, 0), |q| {
            QuantParams::new(q.scale, q.zero_point)
        })
    };
    let grasps =
        decode_frame(&graph, &frame, quant, cfg.max_grasps).context("decoding the grasps")?;
    check_finite(&grasps, &format!("{}", cfg.blob.display()))?;
    // The runtime's top-1 (`Runner::detect` with the reference settings).
    let top1 = decode_frame(&graph, &frame, quant, 1).context("decoding the grasps")?;
    let out = graph.output_shape();
    let source = format!(
        "output maps {} (4 x {} x {} {}, pos/cos/sin/width; network not run)",
        path.display(),
        out.h,
        out.w,
        precision_name(precision)
    );
    Ok(DetectResult {
        spec: graph.spec(),
        blob: cfg.blob.clone(),
        source,
        crop: None,
        frame: Vec::new(),
        camera: None,
        output: Int8Frame {
            grasps: top1,
            ..frame
        },
        grasps,
        png: None,
        schedule: None,
        schedule_default: false,
        arena_bytes: 0,
        stream_plan: None,
        compare: None,
    })
}

/// Writes `--save-frame`, `--save-camera`, `--png`, `--save-maps` and `--json`, all or
/// nothing ([`fsutil::write_all_atomic`]: on a failure the files that were there before are
/// kept).
pub fn write_outputs(cfg: &DetectConfig, r: &DetectResult) -> Result<()> {
    let maps = cfg.save_maps.as_ref().map(|_| maps_bytes(&r.output.maps));
    let json = match &cfg.json {
        Some(_) => Some(serde_json::to_string_pretty(&r.json())?),
        None => None,
    };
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
    if let (Some(p), Some(m)) = (&cfg.save_maps, &maps) {
        files.push((p, m));
    }
    if let (Some(p), Some(j)) = (&cfg.json, &json) {
        files.push((p, j.as_bytes()));
    }
    fsutil::write_all_atomic(&files)
}

/// Writes the model and schedule line (`schedule tensors (default; arena N bytes)`, without
/// `default; ` when `--schedule` chose it; `network not run` with `--maps-raw`), the input,
/// the grasps and the `maps-crc32:` line (to stdout in the CLI).
pub fn write_result(w: &mut impl std::io::Write, r: &DetectResult) -> std::io::Result<()> {
    let s = r.spec;
    write!(
        w,
        "model: {} C={} input {} x {} x {} ({}), ",
        s.arch,
        s.channels,
        s.in_channels,
        s.height,
        s.width,
        r.blob.display(),
    )?;
    match r.schedule {
        Some(schedule) => {
            write!(
                w,
                "schedule {schedule} ({}arena {} bytes",
                if r.schedule_default { "default; " } else { "" },
                r.arena_bytes
            )?;
            if let Some((ratio, keep)) = r.stream_plan {
                write!(w, ", {ratio:.2}x the graph's MACs, keep mask {keep:#x}")?;
            }
            writeln!(w, ")")?
        }
        None => writeln!(w, "network not run")?,
    }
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
    if let Some(c) = &r.compare {
        let diffs: Vec<String> = c
            .maps
            .iter()
            .map(|m| format!("{} {} ({} px)", m.name, m.max_abs_diff, m.differing))
            .collect();
        writeln!(
            w,
            "compare: {}: {}; max |diff| {}; top-1 {}",
            c.file,
            if c.identical {
                "byte-identical maps"
            } else {
                "maps differ"
            },
            diffs.join(", "),
            if c.agree { "agrees" } else { "disagrees" }
        )?;
        if let Some(g) = c.grasps.first() {
            writeln!(
                w,
                "compare: its top-1 row {} col {} angle {:.2} deg length {:.2}",
                g.grasp.row,
                g.grasp.col,
                g.grasp.angle.to_degrees(),
                g.grasp.length
            )?;
        }
    }
    writeln!(w, "maps-crc32: {:08x}", r.maps_crc32())?;
    Ok(())
}
