//! The bindings' work in plain Rust (no Python types): each function is a thin layer over
//! `quantize_tool`'s library, the same calls the `quantize` CLI makes, so that the same
//! inputs give the same blob, maps and report. Every failure is an [`anyhow::Error`] whose
//! one-line form ([`quantize_tool::cli::error_line`]) is the text the CLI prints after
//! `error: `.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::ValueEnum;
use eca_grasp::graph::Graph;
use eca_grasp::grasp::Grasp;
use eca_grasp::preprocess::Crop;
use eca_grasp::quant::QuantParams;
use quantize_tool::cli::{
    ArchArg, EvalArgs, FormatArg, MethodArg, PackArg, PrecisionArg, QuantizeArgs, ScheduleArg,
    WeightRoundingArg,
};
use quantize_tool::cornell::{self, DepthImage, Prepared, RawImages, RgbImage};
use quantize_tool::engine::{check_finite, Int8Engine, MAX_GRASPS};
use quantize_tool::schedule::Schedule;
use quantize_tool::{detect, eval, pipeline};

/// Parses a command-line value (`--arch`, `--method`, ...) with clap's own parser, so that
/// the accepted spellings are the CLI's; a bad one is a one-line error naming the option and
/// the possible values.
pub fn parse_value<T: ValueEnum>(option: &str, value: &str) -> Result<T> {
    T::from_str(value, false).map_err(|_| {
        let possible: Vec<String> = T::value_variants()
            .iter()
            .filter_map(|v| v.to_possible_value().map(|p| p.get_name().to_string()))
            .collect();
        anyhow::anyhow!(
            "invalid value '{value}' for '--{option}' (possible values: {})",
            possible.join(", ")
        )
    })
}

/// What `quantize --weights W (--calib DIR | --calib-synthetic N) ...` takes, as the
/// bindings' `quantize` receives it.
#[derive(Clone, Debug)]
pub struct QuantizeOptions {
    /// `--weights`.
    pub weights: PathBuf,
    /// `--calib`.
    pub calib: Option<PathBuf>,
    /// `--calib-synthetic`.
    pub calib_synthetic: Option<usize>,
    /// `--seed`.
    pub seed: u64,
    /// `--size`.
    pub size: Option<usize>,
    /// `--arch` (its command-line spelling).
    pub arch: Option<String>,
    /// `--method` (its command-line spelling).
    pub method: String,
    /// `--percentile`.
    pub percentile: f64,
    /// `--pack` (its command-line spelling).
    pub pack: String,
    /// `--precision` (its command-line spelling).
    pub precision: String,
    /// `--arena-budget` (bytes or a multiple such as `2x`), `None`: the CLI's default.
    pub arena_budget: Option<String>,
    /// `--arena-schedule` (its command-line spelling), `None`: the CLI's default.
    pub arena_schedule: Option<String>,
    /// `--weight-rounding` (its command-line spelling).
    pub weight_rounding: String,
}

/// The blob `quantize` would write for `o` (byte for byte: the blob's metadata names no
/// folder), computed without writing any file: [`pipeline::QuantizeConfig::from_args`]
/// (the CLI's validation and defaults), then [`eval::load_float_model`] and
/// [`pipeline::quantize_loaded`], as [`pipeline::run`] does.
pub fn quantize(o: &QuantizeOptions) -> Result<Vec<u8>> {
    let args = QuantizeArgs {
        weights: Some(o.weights.clone()),
        calib: o.calib.clone(),
        calib_synthetic: o.calib_synthetic,
        seed: o.seed,
        ranges: None,
        // Never written: `quantize_loaded` only names it in the report.
        out: Some(PathBuf::from("model.egq")),
        arch: o
            .arch
            .as_deref()
            .map(|a| parse_value::<ArchArg>("arch", a))
            .transpose()?,
        size: o.size,
        method: parse_value::<MethodArg>("method", &o.method)?,
        percentile: o.percentile,
        pack: parse_value::<PackArg>("pack", &o.pack)?,
        precision: Some(parse_value::<PrecisionArg>("precision", &o.precision)?),
        arena_budget: o
            .arena_budget
            .as_deref()
            .map(|b| {
                b.parse()
                    .map_err(|e| anyhow::anyhow!("invalid value '{b}' for '--arena-budget': {e}"))
            })
            .transpose()?,
        arena_schedule: o
            .arena_schedule
            .as_deref()
            .map(|a| parse_value::<ScheduleArg>("arena-schedule", a))
            .transpose()?,
        weight_rounding: parse_value::<WeightRoundingArg>("weight-rounding", &o.weight_rounding)?,
    };
    let cfg = pipeline::QuantizeConfig::from_args(args)?;
    let model = eval::load_float_model(&cfg.weights, cfg.arch, cfg.size)?;
    let (blob, _report) = pipeline::quantize_loaded(&cfg, &model)?;
    Ok(blob)
}

/// `quantize eval --weights W [--blob B] --data D --json J`'s report, as the JSON text the
/// CLI writes to `J` ([`eval::run_format`] after [`eval::EvalConfig::from_args`]).
pub fn evaluate(
    weights: &Path,
    blob: Option<&Path>,
    data: &Path,
    arch: Option<&str>,
    size: Option<usize>,
    format: &str,
) -> Result<String> {
    let format: FormatArg = parse_value("format", format)?;
    let args = EvalArgs {
        weights: weights.to_path_buf(),
        blob: blob.map(Path::to_path_buf),
        data: data.to_path_buf(),
        format,
        json: None,
        arch: arch
            .map(|a| parse_value::<ArchArg>("arch", a))
            .transpose()?,
        size,
        schedule: None,
    };
    let cfg = eval::EvalConfig::from_args(args)?;
    let report = eval::run_format(&cfg, format.into())?;
    Ok(serde_json::to_string_pretty(&report)?)
}

/// An RGB image handed over from Python: `height x width x 3` bytes, row-major.
#[derive(Clone, Debug)]
pub struct RgbIn {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// `height * width * 3` bytes.
    pub data: Vec<u8>,
}

/// A depth image handed over from Python: `height x width` metres, row-major (NaN or
/// infinity: no reading).
#[derive(Clone, Debug)]
pub struct DepthIn {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// `height * width` values.
    pub data: Vec<f32>,
}

/// A validated blob, as `detect` reads one ([`detect::read_blob`]: the weights unpacked to
/// the portable layout), and the execution schedule to run it with.
#[derive(Clone, Debug)]
pub struct Loaded {
    blob: Vec<u8>,
    graph: Graph,
    schedule: Schedule,
}

/// What one frame produced: the four int8 maps (pos, cos, sin, width; `H x W` each), their
/// CRC-32 (`detect`'s `maps-crc32`) and the crop origin in the image.
#[derive(Clone, Debug)]
pub struct RunOutput {
    /// The maps in `Head::ALL` order.
    pub maps: [Vec<i8>; 4],
    /// Map height and width.
    pub shape: (usize, usize),
    /// CRC-32 of the four maps.
    pub maps_crc32: u32,
    /// Crop `(top, left)` in the image.
    pub crop: (usize, usize),
}

impl Loaded {
    /// Validates `bytes` as `detect --blob` does (the CLI names the file; here it is
    /// `blob (N bytes)`), with `schedule` (`None`: the host default).
    pub fn new(bytes: &[u8], schedule: Option<&str>) -> Result<Self> {
        let what = || {
            format!(
                "the blob ({} bytes) is not a usable model blob",
                bytes.len()
            )
        };
        let blob = eca_grasp::blob::unpack(bytes).with_context(what)?;
        Self::checked(blob, schedule, what)
    }

    /// Reads and validates the blob file `path` exactly as `detect --blob` does.
    pub fn from_file(path: &Path, schedule: Option<&str>) -> Result<Self> {
        let blob = detect::read_blob(path)?;
        Self::checked(blob, schedule, || {
            format!("{} is not a usable model blob", path.display())
        })
    }

    fn checked(blob: Vec<u8>, schedule: Option<&str>, what: impl Fn() -> String) -> Result<Self> {
        let schedule = Schedule::choose(
            schedule
                .map(|s| parse_value::<quantize_tool::cli::ScheduleArg>("schedule", s))
                .transpose()?
                .map(Schedule::from),
        );
        let graph = {
            // The engine's own checks (scales, the streamed plan) now, not at the first run.
            let engine = Int8Engine::with_schedule(&blob, schedule).with_context(&what)?;
            if !engine.model().is_int8() {
                // The maps the bindings return are int8 arrays.
                anyhow::bail!(
                    "{}: it has int16 tensors (quantize --precision int16|auto); the bindings run int8 blobs",
                    what()
                );
            }
            *engine.model().graph()
        };
        Ok(Loaded {
            blob,
            graph,
            schedule,
        })
    }

    /// The model's graph.
    pub fn graph(&self) -> &Graph {
        &self.graph
    }

    /// The execution schedule.
    pub fn schedule(&self) -> Schedule {
        self.schedule
    }

    /// Runs one camera frame as `detect --rgb R --depth D` does: the crop of the model's
    /// input size centred on the image, pre-processed by the runtime's code
    /// ([`cornell::preprocess_f32`] for the crop, [`Prepared::int8`] for the int8 input),
    /// then the int8 runtime. The images the model's input channels need must be given
    /// (depth for 1 and 4 channels, RGB for 3 and 4), the same size; the other is ignored.
    pub fn run(&self, rgb: Option<&RgbIn>, depth: Option<&DepthIn>) -> Result<RunOutput> {
        let spec = self.graph.spec();
        let in_shape = self.graph.input_shape();
        if spec.height != spec.width {
            bail!("camera frames need a square model input, the blob has {in_shape}");
        }
        let channels = spec.in_channels;
        let rgb = rgb.map(|c| RgbImage {
            width: c.width,
            height: c.height,
            data: c.data.clone(),
        });
        let depth = depth.map(|d| DepthImage {
            width: d.width,
            height: d.height,
            data: d.data.clone(),
        });
        for (name, size) in [
            ("rgb", rgb.as_ref().map(|c| (c.width, c.height))),
            ("depth", depth.as_ref().map(|d| (d.width, d.height))),
        ] {
            if let Some((w, h)) = size {
                cornell::check_frame_size(Path::new(name), w as u64, h as u64)?;
            }
        }
        let stem = "frame";
        let missing = |what| cornell::CornellError::MissingImage {
            stem: stem.to_string(),
            channels,
            what,
        };
        if channels != 3 && depth.is_none() {
            return Err(missing("depth").into());
        }
        if channels != 1 && rgb.is_none() {
            return Err(missing("RGB").into());
        }
        let raw = RawImages::new(stem, rgb.as_ref(), depth.as_ref(), channels)?;
        // The file named in pre-processing errors, as `detect` names its depth (else RGB) file.
        let file = Path::new(if channels != 3 { "depth" } else { "rgb" });
        let (input, top, left) =
            cornell::preprocess_f32(stem, file, &raw, Crop::Centre, channels, spec.height)?;
        let prepared = Prepared {
            input,
            crop_top: top,
            crop_left: left,
            gt: Vec::new(),
            raw,
        };
        let mut engine = Int8Engine::with_schedule(&self.blob, self.schedule)?;
        let frame = engine.frame_of(&prepared)?;
        let output = engine
            .run_raw::<eca_grasp::kernels::Active>(&frame, |_, _| {})
            .context("int8 inference")?;
        let out = self.graph.output_shape();
        Ok(RunOutput {
            maps_crc32: output.maps_crc32(),
            maps: output.maps,
            shape: (out.h, out.w),
            crop: (top, left),
        })
    }

    /// Decodes up to `n` grasps (1 to [`MAX_GRASPS`], as `detect --grasps`) from `maps` with
    /// the blob's output quantization and the reference settings, best first
    /// ([`detect::decode_maps`], checked as `detect` checks them).
    pub fn grasps(&self, maps: &[Vec<i8>; 4], n: usize) -> Result<Vec<Grasp>> {
        if !(1..=MAX_GRASPS).contains(&n) {
            bail!("--grasps must be in 1..={MAX_GRASPS}, got {n}");
        }
        let model = eca_grasp::blob::Model::from_bytes(&self.blob)?;
        let quant = |t| {
            model.tensor_quant(t).map_or(QuantParams::new(1.0, 0), |q| {
                QuantParams::new(q.scale, q.zero_point)
            })
        };
        let grasps =
            detect::decode_maps(&self.graph, maps, quant, n).context("decoding the grasps")?;
        check_finite(&grasps, "blob")?;
        Ok(grasps)
    }
}
