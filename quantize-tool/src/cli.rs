//! Command-line parsing (clap derive) and dispatch. Parsed arguments are turned into the
//! validated configuration types of each command before any work starts, and every command
//! computes all its results before it writes the first file, so a failure leaves nothing
//! behind.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};

use eca_grasp::graph::Arch;

use crate::calibrate::Method;
use crate::demo::{self, shown, DemoConfig, DEFAULT_DATA, DEFAULT_WEIGHTS};
use crate::detect::{self, DetectConfig, FrameSource};
use crate::engine::MAX_GRASPS;
use crate::eval::{self, EvalConfig};
use crate::export::{self, ExportConfig};
use crate::inspect;
use crate::listen::{self, ListenConfig, ListenSource};
use crate::overlay::MAX_SCALE;
use crate::pipeline::{self, CalibSource, QuantizeConfig};
use crate::schedule::Schedule;
use crate::{fsutil, synth};

/// `quantize`: PyTorch safetensors in, a calibrated int8 blob out; evaluation and detection.
#[derive(Debug, Parser)]
#[command(
    name = "quantize",
    version,
    about,
    args_conflicts_with_subcommands = true
)]
pub struct Cli {
    /// Sub-command; without one, `quantize` quantizes `--weights` into `--out`.
    #[command(subcommand)]
    pub command: Option<Command>,
    /// Arguments of the default (quantize) command.
    #[command(flatten)]
    pub quantize: QuantizeArgs,
}

/// The sub-commands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Evaluate the float reference (and, with --blob, the int8 runtime) on a Cornell-format
    /// (default) or Jacquard-format (--format jacquard) folder.
    Eval(EvalArgs),
    /// Run the int8 runtime on one camera frame (or a raw quantized input) and print the grasps.
    Detect(Box<DetectArgs>),
    /// Print a blob's header, per-layer table, sizes and arena plan.
    Inspect(InspectArgs),
    /// Write generated scenes to a folder: Cornell format (r.png, d.tiff, cpos.txt, cneg.txt),
    /// or with --format jacquard Jacquard format (_RGB.png, _perfect_depth.tiff, _grasps.txt).
    Synth(SynthArgs),
    /// Quantize the shipped model on generated scenes, evaluate float and int8, print the
    /// accuracy / memory / flash table and write the blob and a grasp overlay (no data needed).
    Demo(DemoArgs),
    /// Write a blob's int8 model as a TFLite flatbuffer with the same quantization (for
    /// Vela / Ethos-U, TFLite Micro, ST Edge AI, eIQ).
    Export(ExportArgs),
    /// Read the firmware's grasp messages (the UART protocol, `eca_grasp::wire`) from a
    /// serial port or a captured file and print one line per frame; exit status 2 when any
    /// frame was bad.
    Listen(ListenArgs),
}

/// Arguments of `quantize listen`.
#[derive(Debug, Args)]
pub struct ListenArgs {
    /// Serial port of the board (e.g. /dev/ttyACM0, COM3).
    #[arg(long, value_name = "PORT")]
    pub port: Option<String>,
    /// With --port: baud rate [default: 115200].
    #[arg(long)]
    pub baud: Option<u32>,
    /// With --port: stop after N frames (good or bad) [default: read until interrupted].
    #[arg(long, value_name = "N")]
    pub count: Option<u64>,
    /// A captured byte stream (e.g. QEMU's `-serial file:PATH`), read to its end, instead of
    /// a port.
    #[arg(long, value_name = "CAPTURE.bin")]
    pub file: Option<PathBuf>,
    /// Write one JSON object per good frame here (JSON lines: sequence, cycles, error,
    /// grasps), atomically.
    #[arg(long, value_name = "OUT.jsonl")]
    pub json: Option<PathBuf>,
}

/// Arguments of `quantize export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// The int8 model blob (.egq).
    #[arg(long)]
    pub blob: PathBuf,
    /// The TFLite file to write (atomically).
    #[arg(long, value_name = "MODEL.tflite")]
    pub tflite: PathBuf,
}

/// Network architecture (`--arch`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ArchArg {
    /// ECA-GraspNet.
    #[value(name = "eca-graspnet")]
    EcaGraspnet,
    /// GR-ConvNet3.
    #[value(name = "grconvnet3")]
    Grconvnet3,
    /// GG-CNN (depth only, 300 x 300).
    #[value(name = "ggcnn")]
    Ggcnn,
    /// GG-CNN2 (depth only, 300 x 300).
    #[value(name = "ggcnn2")]
    Ggcnn2,
}

impl From<ArchArg> for Arch {
    fn from(a: ArchArg) -> Self {
        match a {
            ArchArg::EcaGraspnet => Arch::EcaGraspNet,
            ArchArg::Grconvnet3 => Arch::GrConvNet3,
            ArchArg::Ggcnn => Arch::GgCnn,
            ArchArg::Ggcnn2 => Arch::GgCnn2,
        }
    }
}

/// Dataset layout (`--format` of `eval` and `synth`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    /// Cornell: pcdXXXXr.png, pcdXXXXd.tiff, pcdXXXXcpos.txt; a crop centred on the
    /// ground truth.
    #[default]
    Cornell,
    /// Jacquard: ID_RGB.png, ID_perfect_depth.tiff, ID_grasps.txt (x;y;theta;w;h);
    /// the whole 1024 x 1024 image resized to the input size.
    Jacquard,
}

impl From<FormatArg> for eval::DataFormat {
    fn from(a: FormatArg) -> Self {
        match a {
            FormatArg::Cornell => eval::DataFormat::Cornell,
            FormatArg::Jacquard => eval::DataFormat::Jacquard,
        }
    }
}

/// Calibration range method.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum MethodArg {
    /// Full observed range.
    Minmax,
    /// `--percentile` of each tail.
    Percentile,
    /// Clipping range minimising the quantization MSE.
    Mse,
}

/// Execution schedule of the int8 runtime (`--schedule`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ScheduleArg {
    /// One node at a time over whole tensors (the input frame is in the arena).
    Tensors,
    /// The whole network a few rows at a time (smaller arena, some recomputation).
    Streamed,
}

impl From<ScheduleArg> for Schedule {
    fn from(a: ScheduleArg) -> Self {
        match a {
            ScheduleArg::Tensors => Schedule::Tensors,
            ScheduleArg::Streamed => Schedule::Streamed,
        }
    }
}

/// Arguments of the default command: quantize a state dict into a blob.
#[derive(Debug, Args)]
pub struct QuantizeArgs {
    /// PyTorch state_dict (.safetensors).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Cornell-format calibration folder (searched recursively).
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// Calibrate on N generated scenes instead of `--calib` (no data needed; N at most 1000).
    #[arg(long, value_name = "N")]
    pub calib_synthetic: Option<usize>,
    /// Seed of the generated calibration scenes (`--calib-synthetic`).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Do not calibrate: use the activation ranges of this JSON file verbatim (one
    /// `{"min", "max"}` per tensor, e.g. written by training/qat.py), so that the blob
    /// computes what quantization-aware training saw. Instead of `--calib` /
    /// `--calib-synthetic`; `--method` does not apply, and the report has no SQNR.
    #[arg(long, value_name = "R.json")]
    pub ranges: Option<PathBuf>,
    /// Output blob (.egq); written atomically, with a report `<out>.report.json` beside it.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Architecture; inferred from the state_dict keys when absent.
    #[arg(long, value_enum)]
    pub arch: Option<ArchArg>,
    /// Network input size (square crop), a multiple of 4 [default: the architecture's, 224;
    /// 300 for GG-CNN and GG-CNN2].
    #[arg(long)]
    pub size: Option<usize>,
    /// Calibration method.
    #[arg(long, value_enum, default_value_t = MethodArg::Mse)]
    pub method: MethodArg,
    /// Percentile for `--method percentile`.
    #[arg(long, default_value_t = 99.99)]
    pub percentile: f64,
    /// Pack the weights offline for one target's kernels (the same values, reordered): `m55`
    /// stores the dense convolutions the Cortex-M55 Helium kernels run as columns, so that the
    /// board reorders nothing per call; such a blob runs on the M55 build, the reference
    /// kernels and the host, and the other boards refuse it. `portable`: OHWI, every backend.
    #[arg(long, value_enum, default_value_t = PackArg::Portable)]
    pub pack: PackArg,
    /// Activation precision: `int8` everywhere; `int16` everywhere, the input frame included
    /// (TFLite's 16x8: int8 weights, symmetric int16 activations); `auto`: the tensors whose
    /// int16 removes the most output error (measured on the first 64 calibration inputs),
    /// promoted while the arena of `--arena-schedule` stays within `--arena-budget` (every
    /// tensor int16 where that fits and removes more). Int16 and mixed blobs run on both
    /// schedules, on the host and the boards. [default: auto, within the all-int8 streamed
    /// arena; int8 with `--ranges`, which gives no images to measure on]
    #[arg(long, value_enum)]
    pub precision: Option<PrecisionArg>,
    /// Arena budget of `--precision auto`: bytes, or a multiple of the all-int8 arena of
    /// `--arena-schedule` such as `2x` or `1.5x` [default: 1x, the all-int8 streamed arena;
    /// with `--arena-schedule tensors`, 1.5x the all-int8 tensor arena].
    #[arg(long, value_name = "BYTES|Nx")]
    pub arena_budget: Option<crate::pipeline::BudgetSize>,
    /// The schedule whose arena `--arena-budget` bounds (`--precision auto`): `streamed` (the
    /// smallest streamed plan, int16 rows at two bytes a value), or `tensors` (every tensor
    /// whole) [default: streamed].
    #[arg(long, value_enum, value_name = "SCHEDULE")]
    pub arena_schedule: Option<ScheduleArg>,
    /// How the convolutions' weights get their int8 codes (the same per-channel grid either
    /// way): `nearest`, or `gptq`, GPTQ's codes chosen on the calibration images so that each
    /// layer's outputs on them move least (a pass over the calibration set and a factorisation
    /// per layer more; not with `--ranges`), or `gptq-sequential`, the layers in order, each
    /// on the inputs the earlier layers' codes give, towards the float model's outputs (the
    /// calibration images' tensors of two models held at once).
    #[arg(long, value_enum, default_value_t = WeightRoundingArg::Nearest)]
    pub weight_rounding: WeightRoundingArg,
}

/// `--weight-rounding`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum WeightRoundingArg {
    /// Each weight to its nearest code.
    Nearest,
    /// GPTQ on the calibration images.
    Gptq,
    /// Sequential GPTQ on the calibration images.
    GptqSequential,
}

impl From<WeightRoundingArg> for crate::pipeline::WeightRounding {
    fn from(a: WeightRoundingArg) -> Self {
        match a {
            WeightRoundingArg::Nearest => Self::Nearest,
            WeightRoundingArg::Gptq => Self::Gptq,
            WeightRoundingArg::GptqSequential => Self::GptqSequential,
        }
    }
}

/// `--precision`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum PrecisionArg {
    /// Every tensor int8.
    Int8,
    /// Every tensor int16, the input frame included.
    Int16,
    /// Greedy promotion under `--arena-budget` (or every tensor int16, where that fits and
    /// removes more error).
    Auto,
}

impl From<PrecisionArg> for crate::precision::PrecisionMode {
    fn from(a: PrecisionArg) -> Self {
        match a {
            PrecisionArg::Int8 => Self::Int8,
            PrecisionArg::Int16 => Self::Int16,
            PrecisionArg::Auto => Self::Auto,
        }
    }
}

/// The target the weights are packed for (`--pack`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum PackArg {
    /// OHWI weights: every backend runs the blob.
    Portable,
    /// The Cortex-M55 Helium kernels' column order.
    M55,
}

impl From<PackArg> for eca_grasp::blob::Packing {
    fn from(a: PackArg) -> Self {
        match a {
            PackArg::Portable => eca_grasp::blob::Packing::Portable,
            PackArg::M55 => eca_grasp::blob::Packing::M55,
        }
    }
}

/// Arguments of `quantize eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// PyTorch state_dict (.safetensors).
    #[arg(long)]
    pub weights: PathBuf,
    /// Int8 blob to evaluate beside the float reference.
    #[arg(long)]
    pub blob: Option<PathBuf>,
    /// Data folder (searched recursively), in the layout --format names.
    #[arg(long)]
    pub data: PathBuf,
    /// Layout of the --data folder.
    #[arg(long, value_enum, default_value_t = FormatArg::Cornell)]
    pub format: FormatArg,
    /// Write the per-image results as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Architecture; inferred from the state_dict keys when absent.
    #[arg(long, value_enum)]
    pub arch: Option<ArchArg>,
    /// Network input size (square crop), a multiple of 4 [default: the blob's with --blob,
    /// else the architecture's, 224; 300 for GG-CNN and GG-CNN2].
    #[arg(long)]
    pub size: Option<usize>,
    /// With --blob: execution schedule of the int8 runtime (same maps either way; the
    /// summary and the JSON name the one that ran) [default: tensors, the faster one on the
    /// host].
    #[arg(long, value_enum)]
    pub schedule: Option<ScheduleArg>,
}

/// Arguments of `quantize detect`.
#[derive(Debug, Args)]
pub struct DetectArgs {
    /// The int8 model blob (.egq).
    #[arg(long)]
    pub blob: PathBuf,
    /// Camera RGB image (PNG, RGB8); the crop is centred on the image.
    #[arg(long)]
    pub rgb: Option<PathBuf>,
    /// Camera depth image: single-channel float32 TIFF (metres), or 16-bit PNG (counts of
    /// --depth-scale metres; 0 = no reading).
    #[arg(long)]
    pub depth: Option<PathBuf>,
    /// Metres per count of a 16-bit PNG depth image [default: 0.001, millimetres].
    #[arg(long, value_name = "METRES", allow_negative_numbers = true)]
    pub depth_scale: Option<f32>,
    /// A camera-frame file (raw RGB888/RGB565 and f32/z16 buffers behind a header, as the
    /// firmware embeds; see --save-camera); the crop is centred on the image.
    #[arg(long, value_name = "FRAME.egcf")]
    pub camera: Option<PathBuf>,
    /// The already-quantized network input (HWC int8, the bytes of `Runner::input_mut()`;
    /// int16 little-endian for a blob whose input is int16).
    #[arg(long, value_name = "FRAME.bin")]
    pub input_raw: Option<PathBuf>,
    /// Write the quantized network input here (atomically), e.g. to embed it in firmware.
    #[arg(long, value_name = "FRAME.bin")]
    pub save_frame: Option<PathBuf>,
    /// Write the raw camera frame (the images the channels read) as a camera-frame file,
    /// the form the firmware pre-processes on the device.
    #[arg(long, value_name = "FRAME.egcf")]
    pub save_camera: Option<PathBuf>,
    /// Write the crop with the grasp rectangles drawn over it as a PNG.
    #[arg(long, value_name = "OUT.png")]
    pub png: Option<PathBuf>,
    /// With --png: put the quality map, as a heat map, beside the crop.
    #[arg(long)]
    pub heatmap: bool,
    /// With --png: enlarge the picture this many times (1 to 8).
    #[arg(long, default_value_t = 2)]
    pub scale: u32,
    /// Most grasps to print and draw (1 to 8).
    #[arg(long, default_value_t = 5)]
    pub grasps: usize,
    /// Execution schedule of the int8 runtime (same maps either way; the output names the
    /// one that ran) [default: tensors, the faster one on the host].
    #[arg(long, value_enum)]
    pub schedule: Option<ScheduleArg>,
    /// With --schedule streamed: the plan that recomputes least within this many arena
    /// bytes (it keeps more tensors whole; the same maps) [default: the smallest plan].
    #[arg(long, value_name = "BYTES")]
    pub stream_budget: Option<usize>,
    /// Write the four output maps here (atomically): raw bytes, planar pos, cos, sin,
    /// width, each H x W row-major (the layout --maps-raw reads); int8, or int16
    /// little-endian for int16 heads.
    #[arg(long, value_name = "MAPS.bin")]
    pub save_maps: Option<PathBuf>,
    /// Do not run the network: decode the grasps from these four output maps (the layout
    /// --save-maps writes, 4 x H x W values of the heads' precision), e.g. another
    /// engine's (an NPU's, a TFLite model's), with the blob's output quantization.
    #[arg(long, value_name = "MAPS.bin")]
    pub maps_raw: Option<PathBuf>,
    /// Another engine's four output maps for the same input (the layout of --save-maps, the
    /// heads' precision): print per-map differences from the runtime's and whether the
    /// top-1 grasps agree (with --json, also there).
    #[arg(long, value_name = "MAPS.bin")]
    pub compare_maps: Option<PathBuf>,
    /// Also write the result (model, input, crop, maps-crc32, grasps) as JSON here.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
}

/// Arguments of `quantize inspect`.
#[derive(Debug, Args)]
pub struct InspectArgs {
    /// The model blob (.egq).
    pub blob: PathBuf,
    /// Also plan the streamed schedule within this many arena bytes: the plan that
    /// recomputes least, and its keep mask (a firmware's FW_KEEP).
    #[arg(long, value_name = "BYTES")]
    pub stream_budget: Option<usize>,
}

/// Arguments of `quantize synth`.
#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Output folder (created when absent).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of scenes (1 to 1000).
    #[arg(long)]
    pub count: usize,
    /// Seed of the scene set.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Layout of the files written: Cornell (640 x 480) or Jacquard (1024 x 1024: the
    /// 224-pixel window the Cornell evaluation crops, enlarged).
    #[arg(long, value_enum, default_value_t = FormatArg::Cornell)]
    pub format: FormatArg,
}

/// Arguments of `quantize demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// PyTorch state_dict (.safetensors) [default: the shipped models/eca-graspnet-c16.safetensors].
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Generated scenes: the first half calibrate, the others are evaluated (2 to 1000).
    #[arg(long, default_value_t = 16)]
    pub scenes: usize,
    /// Seed of the generated scenes.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Real Cornell-format folder to evaluate as well [default: ../shared/cornell beside the
    /// workspace, when it exists].
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Evaluate generated scenes only, even when ../shared/cornell exists.
    #[arg(long)]
    pub no_data: bool,
    /// Output folder for model.egq, model.egq.report.json and overlay.png.
    #[arg(long, default_value = "target/demo")]
    pub out_dir: PathBuf,
    /// Network input size (square crop), a multiple of 4 [default: the architecture's, 224;
    /// 300 for GG-CNN and GG-CNN2].
    #[arg(long)]
    pub size: Option<usize>,
    /// Activation precision, as the quantize command's `--precision`: `auto` (the default)
    /// promotes tensors to int16 while the streamed schedule's arena stays within the
    /// all-int8 one; `int8`; `int16`.
    #[arg(long, value_enum, default_value_t = PrecisionArg::Auto)]
    pub precision: PrecisionArg,
}

impl MethodArg {
    /// The calibration method.
    pub fn method(self, percentile: f64) -> Result<Method> {
        Ok(match self {
            MethodArg::Minmax => Method::MinMax,
            MethodArg::Mse => Method::Mse,
            MethodArg::Percentile => {
                if !(50.0..=100.0).contains(&percentile) {
                    bail!("--percentile must be in [50, 100], got {percentile}");
                }
                Method::Percentile(percentile)
            }
        })
    }
}

/// The one-line form of an error: its context chain joined by `": "`, leaving out a cause
/// whose text the message already ends with (error types that print their source in their
/// own message would otherwise repeat it), with any line break turned into a space.
pub fn error_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if line.is_empty() {
            line = text;
        } else if !line.ends_with(&text) {
            line.push_str(": ");
            line.push_str(&text);
        }
    }
    line.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// The one-line form of a command-line parsing error (clap's own message spans several
/// lines): its text without the `Usage:` and `For more information` lines, every line break
/// turned into a space, starting with `error: `.
pub fn clap_error_line(e: &clap::Error) -> String {
    let text = e.render().to_string();
    let kept: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| {
            !l.is_empty() && !l.starts_with("Usage:") && !l.starts_with("For more information")
        })
        .collect();
    let line = kept.join(" ");
    let line = line.split_whitespace().collect::<Vec<_>>().join(" ");
    if line.starts_with("error:") {
        line
    } else {
        format!("error: {line}")
    }
}

/// Runs `print` on stdout (every command's results go through it, after its files are
/// written); a closed pipe (`quantize inspect M.egq | head`) ends the output quietly with
/// success, other write errors are errors.
fn to_stdout(
    print: impl FnOnce(&mut std::io::StdoutLock<'static>) -> std::io::Result<()>,
) -> Result<ExitCode> {
    let mut out = std::io::stdout().lock();
    match print(&mut out).and_then(|()| std::io::Write::flush(&mut out)) {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(ExitCode::SUCCESS),
        r => {
            r.context("writing to stdout")?;
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// Runs the parsed command line.
pub fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Some(Command::Eval(a)) => {
            let format = eval::DataFormat::from(a.format);
            let cfg = EvalConfig::from_args(a)?;
            let report = eval::run_format(&cfg, format)?;
            // The file first: a closed stdout (`| head -1`) must not lose it.
            if let Some(path) = &cfg.json {
                crate::fsutil::write_atomic(
                    path,
                    serde_json::to_string_pretty(&report)?.as_bytes(),
                )?;
                eprintln!("wrote {}", path.display());
            }
            to_stdout(|w| eval::write_summary(w, &report))
        }
        Some(Command::Detect(a)) => {
            let cfg = DetectConfig::from_args(*a)?;
            let result = detect::run(&cfg)?;
            detect::write_outputs(&cfg, &result)?;
            to_stdout(|w| detect::write_result(w, &result))
        }
        Some(Command::Export(a)) => {
            let report = export::run(&ExportConfig {
                blob: a.blob,
                tflite: a.tflite,
            })?;
            to_stdout(|w| export::write_report(w, &report))
        }
        Some(Command::Listen(a)) => {
            let cfg = ListenConfig::from_args(a)?;
            let mut out = std::io::stdout().lock();
            let mut err = std::io::stderr().lock();
            let summary = match listen::run(&cfg, &mut out, &mut err) {
                Ok(s) => s,
                // A closed stdout (`| head -1`) ends the output quietly.
                Err(e)
                    if e.chain().any(|c| {
                        c.downcast_ref::<std::io::Error>()
                            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
                    }) =>
                {
                    return Ok(ExitCode::SUCCESS)
                }
                Err(e) => return Err(e),
            };
            Ok(if summary.bad == 0 {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(2)
            })
        }
        Some(Command::Inspect(a)) => {
            let mut report = inspect::inspect_file(&a.blob)?;
            if let Some(b) = a.stream_budget {
                report = report.with_stream_budget(b);
            }
            to_stdout(|w| inspect::write_report(w, &report))
        }
        Some(Command::Synth(a)) => {
            let max = crate::synth::MAX_SCENES;
            if !(1..=max).contains(&a.count) {
                bail!("--count must be in 1..={max}, got {}", a.count);
            }
            let (files, what) = match a.format {
                FormatArg::Cornell => (crate::synth::write_dataset(&a.out, a.count, a.seed)?, ""),
                FormatArg::Jacquard => (
                    crate::jacquard::write_dataset(&a.out, a.count, a.seed)?,
                    " Jacquard-format",
                ),
            };
            to_stdout(|w| {
                writeln!(
                    w,
                    "wrote {}{what} scenes ({} files, seed {}) to {}",
                    a.count,
                    files.len(),
                    a.seed,
                    a.out.display()
                )
            })
        }
        Some(Command::Demo(a)) => {
            let cfg = DemoConfig::from_args(a)?;
            let report = demo::run(&cfg)?;
            to_stdout(|w| demo::write(w, &report, &cfg.shown.0))
        }
        None => {
            let cfg = QuantizeConfig::from_args(cli.quantize)?;
            let report = pipeline::run(&cfg)?;
            to_stdout(|w| pipeline::write_report(w, &report))
        }
    }
}

// The parsed arguments become each command's plain configuration here, so that the command
// modules do not depend on the command line.

impl DemoConfig {
    /// Validates the parsed arguments: the weights file must exist, at least 2 scenes,
    /// a `--data` folder must exist; without `--data` (and without `--no-data`)
    /// [`DEFAULT_DATA`] is used when it exists.
    pub fn from_args(a: DemoArgs) -> Result<Self> {
        let (weights_given, data_given) = (a.weights.is_some(), a.data.is_some());
        let weights = match a.weights {
            Some(w) => {
                if !w.is_file() {
                    bail!("--weights {}: no such file", w.display());
                }
                w
            }
            None => {
                // Canonical, so that the output names the file without `quantize-tool/..`.
                let w = std::fs::canonicalize(DEFAULT_WEIGHTS)
                    .unwrap_or_else(|_| PathBuf::from(DEFAULT_WEIGHTS));
                if !w.is_file() {
                    bail!(
                        "the shipped default weights {} are missing (pass --weights FILE.safetensors)",
                        w.display()
                    );
                }
                w
            }
        };
        if !(2..=synth::MAX_SCENES).contains(&a.scenes) {
            bail!(
                "--scenes must be in 2..={} (half calibrate, half are evaluated), got {}",
                synth::MAX_SCENES,
                a.scenes
            );
        }
        let size = input_size(a.size, None, &weights)?;
        let data = match (a.data, a.no_data) {
            (Some(_), true) => bail!("--data and --no-data are mutually exclusive"),
            (Some(d), false) => {
                if !d.is_dir() {
                    bail!("--data {}: no such folder", d.display());
                }
                Some(d)
            }
            (None, true) => None,
            (None, false) => std::fs::canonicalize(DEFAULT_DATA)
                .ok()
                .filter(|d| d.is_dir()),
        };
        // The defaults relative to the current folder, what the user gave as given.
        let shown = (
            if weights_given {
                weights.display().to_string()
            } else {
                shown(&weights)
            },
            data.as_deref().map(|d| {
                if data_given {
                    d.display().to_string()
                } else {
                    shown(d)
                }
            }),
        );
        Ok(DemoConfig {
            shown,
            weights,
            scenes: a.scenes,
            seed: a.seed,
            data,
            out_dir: a.out_dir,
            size,
            precision: a.precision.into(),
        })
    }

    /// Scenes used for calibration (the first ones of the set).
    pub fn calib_scenes(&self) -> usize {
        self.scenes / 2
    }
}

impl ListenConfig {
    /// Validates the parsed arguments: exactly one of `--port` and `--file`; `--baud` and
    /// `--count` go with `--port`; `--json` must not be the capture file.
    pub fn from_args(a: ListenArgs) -> Result<Self> {
        let source = match (a.port, a.file) {
            (Some(_), Some(_)) => bail!("--port and --file are mutually exclusive"),
            (None, None) => bail!("give the bytes: --port /dev/ttyACM0 or --file CAPTURE.bin"),
            (Some(path), None) => {
                let baud = a.baud.unwrap_or(listen::DEFAULT_BAUD);
                if baud == 0 {
                    bail!("--baud must be positive");
                }
                if a.count == Some(0) {
                    bail!("--count must be at least 1");
                }
                ListenSource::Port {
                    path,
                    baud,
                    count: a.count,
                }
            }
            (None, Some(file)) => {
                if a.baud.is_some() {
                    bail!("--baud goes with --port (a file has no baud rate)");
                }
                if a.count.is_some() {
                    bail!("--count goes with --port (a file is read to its end)");
                }
                ListenSource::File(file)
            }
        };
        let inputs: Vec<PathBuf> = match &source {
            ListenSource::File(f) => vec![f.clone()],
            ListenSource::Port { path, .. } => vec![PathBuf::from(path)],
        };
        let outputs: Vec<&Path> = a.json.iter().map(PathBuf::as_path).collect();
        fsutil::refuse_overwrite(&outputs, &inputs)?;
        Ok(ListenConfig {
            source,
            json: a.json,
        })
    }
}

impl DetectConfig {
    /// Validates the parsed arguments. `--maps-raw` replaces the frame and the network run,
    /// so it goes with no frame source and with none of the options that need a frame or a
    /// run (`--save-frame`, `--save-camera`, `--png`, `--heatmap`, `--schedule`).
    pub fn from_args(a: DetectArgs) -> Result<Self> {
        if a.maps_raw.is_some() {
            let frame_options = [
                ("--rgb", a.rgb.is_some()),
                ("--depth", a.depth.is_some()),
                ("--camera", a.camera.is_some()),
                ("--input-raw", a.input_raw.is_some()),
            ];
            if let Some((flag, _)) = frame_options.iter().find(|(_, given)| *given) {
                bail!("--maps-raw and {flag} are mutually exclusive: --maps-raw gives the output maps in place of a frame");
            }
            let run_options = [
                ("--save-frame", a.save_frame.is_some()),
                ("--save-camera", a.save_camera.is_some()),
                ("--png", a.png.is_some()),
                ("--heatmap", a.heatmap),
                ("--schedule", a.schedule.is_some()),
            ];
            let run_options = [
                run_options.as_slice(),
                &[("--compare-maps", a.compare_maps.is_some())],
            ]
            .concat();
            if let Some((flag, _)) = run_options.iter().find(|(_, given)| *given) {
                bail!("--maps-raw and {flag} are mutually exclusive: with --maps-raw there is no frame and no network run");
            }
        }
        let source = match (a.input_raw, a.camera, a.rgb, a.depth) {
            (Some(raw), None, None, None) => FrameSource::Raw(raw),
            (None, Some(cam), None, None) => FrameSource::CameraFile(cam),
            (None, None, None, None) => match a.maps_raw {
                Some(maps) => FrameSource::Maps(maps),
                None => bail!("give the frame: --rgb R.png and/or --depth D.tiff|D.png, --camera FRAME.egcf, or --input-raw FRAME.bin"),
            },
            (None, None, rgb, depth) => FrameSource::Camera {
                rgb,
                depth,
                depth_scale: a.depth_scale,
            },
            _ => bail!("give one frame: --rgb / --depth, --camera, or --input-raw"),
        };
        if a.depth_scale.is_some() && !matches!(source, FrameSource::Camera { depth: Some(_), .. })
        {
            bail!("--depth-scale goes with --depth D.png (a 16-bit depth image)");
        }
        if a.save_camera.is_some() && matches!(source, FrameSource::Raw(_)) {
            bail!(
                "--save-camera needs a camera frame (--rgb / --depth or --camera), not --input-raw"
            );
        }
        if a.heatmap && a.png.is_none() {
            bail!("--heatmap needs --png OUT.png");
        }
        if !(1..=MAX_SCALE).contains(&a.scale) {
            bail!("--scale must be in 1..={MAX_SCALE}, got {}", a.scale);
        }
        if !(1..=MAX_GRASPS).contains(&a.grasps) {
            bail!("--grasps must be in 1..={MAX_GRASPS}, got {}", a.grasps);
        }
        if a.stream_budget.is_some() && a.schedule != Some(ScheduleArg::Streamed) {
            bail!("--stream-budget needs --schedule streamed (it sizes the streamed plan)");
        }
        let cfg = DetectConfig {
            blob: a.blob,
            source,
            save_frame: a.save_frame,
            save_camera: a.save_camera,
            png: a.png,
            heatmap: a.heatmap,
            scale: a.scale,
            max_grasps: a.grasps,
            schedule: a.schedule.map(Schedule::from),
            stream_budget: a.stream_budget,
            save_maps: a.save_maps,
            json: a.json,
            compare_maps: a.compare_maps,
        };
        let outputs: Vec<&Path> = cfg
            .save_frame
            .iter()
            .chain(cfg.save_camera.iter())
            .chain(cfg.png.iter())
            .chain(cfg.save_maps.iter())
            .chain(cfg.json.iter())
            .map(PathBuf::as_path)
            .collect();
        let mut inputs = vec![cfg.blob.clone()];
        match &cfg.source {
            FrameSource::Raw(p) | FrameSource::CameraFile(p) | FrameSource::Maps(p) => {
                inputs.push(p.clone())
            }
            FrameSource::Camera { rgb, depth, .. } => {
                inputs.extend(rgb.iter().chain(depth.iter()).cloned())
            }
        }
        inputs.extend(cfg.compare_maps.iter().cloned());
        fsutil::refuse_overwrite(&outputs, &inputs)?;
        Ok(cfg)
    }
}

/// `--size`, or the input size of the architecture (`--arch`, else inferred from the weights'
/// keys): 300 for the GG-CNNs, 224 otherwise. Weights that cannot be read give 224 here; the
/// command then reports why they cannot be read.
fn input_size(size: Option<usize>, arch: Option<Arch>, weights: &std::path::Path) -> Result<usize> {
    let size = size.unwrap_or_else(|| {
        let arch = arch.or_else(|| {
            let sd = crate::weights::load_state_dict(weights).ok()?;
            Some(sd.infer_spec(300, 300).ok()?.arch)
        });
        arch.map_or(224, Arch::default_size)
    });
    if size == 0 || !size.is_multiple_of(4) {
        bail!("--size must be a positive multiple of 4, got {size}");
    }
    Ok(size)
}

/// The input size of the blob at `blob` (square), when it can be read; `None` otherwise (the
/// command then says why the blob is not usable).
fn blob_size(blob: &Path) -> Option<usize> {
    let bytes = fsutil::read_blob_file(blob).ok()?;
    let spec = eca_grasp::blob::Model::from_bytes(&bytes).ok()?.spec();
    (spec.height == spec.width).then_some(spec.height)
}

impl EvalConfig {
    /// Validates the parsed arguments. `--schedule` needs `--blob` (it says how the int8
    /// runtime runs); without `--size`, the input size is the blob's, or without a blob the
    /// architecture's ([`Arch::default_size`]).
    pub fn from_args(a: EvalArgs) -> Result<Self> {
        if a.schedule.is_some() && a.blob.is_none() {
            bail!("--schedule needs --blob MODEL.egq (it chooses how the int8 runtime runs)");
        }
        let arch = a.arch.map(Arch::from);
        let size = match (a.size, a.blob.as_deref().and_then(blob_size)) {
            (None, Some(size)) => size,
            _ => input_size(a.size, arch, &a.weights)?,
        };
        Ok(EvalConfig {
            weights: a.weights,
            blob: a.blob,
            data: a.data,
            json: a.json,
            arch,
            size,
            schedule: a.schedule.map(Schedule::from),
        })
    }
}

impl QuantizeConfig {
    /// Validates the parsed arguments.
    pub fn from_args(a: QuantizeArgs) -> Result<Self> {
        let weights = a
            .weights
            .context("--weights is required (see `quantize --help`)")?;
        let calib = match (a.calib, a.calib_synthetic, a.ranges) {
            (Some(_), _, Some(_)) => {
                bail!("--calib and --ranges are mutually exclusive (--ranges replaces calibration)")
            }
            (_, Some(_), Some(_)) => bail!(
                "--calib-synthetic and --ranges are mutually exclusive (--ranges replaces calibration)"
            ),
            (None, None, Some(file)) => CalibSource::Ranges(file),
            (Some(_), Some(_), None) => {
                bail!("--calib and --calib-synthetic are mutually exclusive")
            }
            (None, None, None) => {
                bail!("--calib DIR, --calib-synthetic N or --ranges R.json is required")
            }
            (Some(dir), None, None) => CalibSource::Dir(dir),
            (None, Some(n), None) if !(1..=crate::synth::MAX_SCENES).contains(&n) => bail!(
                "--calib-synthetic must be in 1..={}, got {n}",
                crate::synth::MAX_SCENES
            ),
            (None, Some(count), None) => CalibSource::Synthetic {
                count,
                seed: a.seed,
            },
        };
        let out = a.out.context("--out MODEL.egq is required")?;
        // `auto` by default; int8 where --ranges leaves no images to measure on.
        let precision = a.precision.unwrap_or(match calib {
            CalibSource::Ranges(_) => PrecisionArg::Int8,
            _ => PrecisionArg::Auto,
        });
        let ranges_note = match (&calib, a.precision) {
            (CalibSource::Ranges(_), None) => " (with --ranges, the default precision is int8)",
            _ => "",
        };
        let arch = a.arch.map(Arch::from);
        let size = input_size(a.size, arch, &weights)?;
        Ok(QuantizeConfig {
            weights,
            calib,
            out,
            arch,
            size,
            method: a.method.method(a.percentile)?,
            pack: a.pack.into(),
            precision: precision.into(),
            arena_budget: match (a.arena_budget, precision) {
                (Some(_), p) if p != PrecisionArg::Auto => {
                    bail!("--arena-budget applies to --precision auto only{ranges_note}")
                }
                (b, _) => b,
            },
            arena_schedule: match (a.arena_schedule, precision) {
                (Some(_), p) if p != PrecisionArg::Auto => {
                    bail!("--arena-schedule applies to --precision auto only{ranges_note}")
                }
                (s, _) => s.map(Schedule::from).unwrap_or(Schedule::Streamed),
            },
            weight_rounding: a.weight_rounding.into(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::precision::PrecisionMode;

    #[test]
    fn error_line_drops_repeated_causes_and_line_breaks() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "gone");
        #[derive(Debug, thiserror::Error)]
        #[error("x.bin: {source}")]
        struct Wrapped {
            source: std::io::Error,
        }
        let e = anyhow::Error::new(Wrapped { source: io }).context("reading\nthe frame");
        assert_eq!(error_line(&e), "reading the frame: x.bin: gone");
        let e = anyhow::anyhow!("inner").context("outer");
        assert_eq!(error_line(&e), "outer: inner");
    }

    #[test]
    fn schedule_values_parse_and_bad_ones_give_one_line() {
        let cli = Cli::try_parse_from([
            "quantize",
            "detect",
            "--blob",
            "m",
            "--schedule",
            "streamed",
        ])
        .unwrap();
        let Some(Command::Detect(a)) = cli.command else {
            panic!("not detect");
        };
        assert_eq!(a.schedule.map(Schedule::from), Some(Schedule::Streamed));
        let e = Cli::try_parse_from(["quantize", "detect", "--blob", "m", "--schedule", "bogus"])
            .unwrap_err();
        let line = clap_error_line(&e);
        assert!(!line.contains('\n'), "{line:?}");
        assert!(line.starts_with("error: "), "{line:?}");
        for w in ["bogus", "--schedule", "tensors", "streamed"] {
            assert!(line.contains(w), "{w:?} not in {line:?}");
        }
        assert!(!line.contains("For more information"), "{line:?}");
    }

    /// The quantize command's configuration from `--weights w --out o.egq`, the `calib`
    /// arguments and then `args`.
    fn quantize_config(calib: &[&str], args: &[&str]) -> anyhow::Result<QuantizeConfig> {
        let mut all = vec!["quantize", "--weights", "w", "--out", "o.egq"];
        all.extend_from_slice(calib);
        all.extend_from_slice(args);
        QuantizeConfig::from_args(Cli::try_parse_from(all).unwrap().quantize)
    }

    #[test]
    fn precision_defaults_to_auto_within_the_streamed_arena() {
        let cfg =
            |args: &[&str]| quantize_config(&["--calib-synthetic", "2", "--size", "32"], args);
        // The default: auto, bounded by the streamed schedule's all-int8 arena (issue 23).
        let c = cfg(&[]).unwrap();
        assert_eq!(c.precision, PrecisionMode::Auto);
        assert_eq!(c.arena_schedule, Schedule::Streamed);
        assert_eq!(c.arena_budget, None);
        let c = cfg(&["--precision", "auto"]).unwrap();
        assert_eq!(c.arena_schedule, Schedule::Streamed);
        let c = cfg(&["--arena-schedule", "tensors"]).unwrap();
        assert_eq!(
            (c.precision, c.arena_schedule),
            (PrecisionMode::Auto, Schedule::Tensors)
        );
        for p in ["int8", "int16"] {
            let e = cfg(&["--precision", p, "--arena-schedule", "streamed"])
                .err()
                .unwrap();
            assert_eq!(
                e.to_string(),
                "--arena-schedule applies to --precision auto only"
            );
            let e = cfg(&["--precision", p, "--arena-budget", "2x"])
                .err()
                .unwrap();
            assert_eq!(
                e.to_string(),
                "--arena-budget applies to --precision auto only"
            );
        }
    }

    #[test]
    fn ranges_default_to_int8_and_refuse_the_auto_options() {
        let cfg = |args: &[&str]| quantize_config(&["--ranges", "r.json"], args);
        assert_eq!(cfg(&[]).unwrap().precision, PrecisionMode::Int8);
        let e = cfg(&["--arena-budget", "1x"]).err().unwrap();
        assert_eq!(
            e.to_string(),
            "--arena-budget applies to --precision auto only (with --ranges, the default precision is int8)"
        );
        // An explicit auto reaches the pipeline, which names why --ranges cannot take it.
        assert_eq!(
            cfg(&["--precision", "auto"]).unwrap().precision,
            PrecisionMode::Auto
        );
    }

    #[test]
    fn the_documented_scene_limit_is_the_enforced_one() {
        assert_eq!(crate::synth::MAX_SCENES, 1000);
    }

    #[test]
    fn default_method_is_the_documented_one() {
        let cli = Cli::try_parse_from(["quantize", "--weights", "w"]).unwrap();
        let m = cli.quantize.method.method(cli.quantize.percentile).unwrap();
        assert_eq!(m, crate::calibrate::DEFAULT_METHOD);
    }

    #[test]
    fn size_defaults_to_the_architecture_s() {
        use eca_grasp::float_ref::StateDict;
        use eca_grasp::graph::{Graph, NetSpec};
        let dir = std::env::temp_dir().join(format!("eca-grasp-cli-size-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for (arch, c, want) in [
            (Arch::GgCnn, 8, 300),
            (Arch::GgCnn2, 4, 300),
            (Arch::EcaGraspNet, 4, 224),
            (Arch::GrConvNet3, 4, 224),
        ] {
            let n = if matches!(arch, Arch::GgCnn | Arch::GgCnn2) {
                1
            } else {
                4
            };
            let g = Graph::new(NetSpec::new(arch, n, c, 24, 24)).unwrap();
            let path = dir.join(format!("{}.safetensors", arch.name()));
            crate::weights::save_state_dict(&StateDict::random(&g, 1), &path).unwrap();
            assert_eq!(input_size(None, None, &path).unwrap(), want, "{arch}");
            assert_eq!(input_size(Some(112), None, &path).unwrap(), 112);
            assert_eq!(input_size(None, Some(arch), &dir).unwrap(), want);
        }
        assert_eq!(input_size(None, None, &dir.join("absent")).unwrap(), 224);
        assert!(input_size(Some(30), None, &dir.join("absent")).is_err());
        std::fs::remove_dir_all(&dir).ok();
        let cli = Cli::try_parse_from(["quantize", "--weights", "w", "--arch", "ggcnn2"]).unwrap();
        assert_eq!(cli.quantize.arch.map(Arch::from), Some(Arch::GgCnn2));
        let cli = Cli::try_parse_from(["quantize", "--weights", "w", "--arch", "ggcnn"]).unwrap();
        assert_eq!(cli.quantize.arch.map(Arch::from), Some(Arch::GgCnn));
    }
}
