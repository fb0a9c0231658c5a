//! The default command: state dict -> calibration -> blob (int8 weights; int8 activations, int16
//! where the precision mode puts them), plus the per-layer report.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use eca_grasp::blob::Packing;
use eca_grasp::float_ref::{FloatModel, Tensor};
use eca_grasp::graph::{Arch, Op};
use eca_grasp::plan::{keep_all_bytes, plan};
use eca_grasp::quant::QuantParams;
use serde::Serialize;

use crate::blob_build::{build_blob, build_blob_mixed};
use crate::calibrate::Method;
use crate::calibrate::{calibrate, tensor_qparams};
use crate::eval::load_float_model;
use crate::precision::{AutoChoice, PrecisionMode};
use crate::sqnr::measure_sqnr;
use crate::{cornell, fsutil, progress};

/// Where the calibration inputs come from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum CalibSource {
    /// Every Cornell-format sample under a folder (`--calib DIR`).
    Dir(PathBuf),
    /// `count` generated scenes of the set `seed` (`--calib-synthetic N --seed S`).
    Synthetic {
        /// Number of scenes.
        count: usize,
        /// Scene-set seed.
        seed: u64,
    },
    /// No calibration: the activation ranges of a file, used verbatim (`--ranges R.json`,
    /// [`crate::ranges`]); e.g. the ranges quantization-aware training learned.
    Ranges(PathBuf),
}

impl std::fmt::Display for CalibSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CalibSource::Dir(p) => write!(f, "{}", p.display()),
            CalibSource::Synthetic { count, seed } => {
                write!(f, "{count} synthetic scenes (seed {seed})")
            }
            CalibSource::Ranges(p) => write!(f, "ranges {}", p.display()),
        }
    }
}

/// Validated configuration of the quantize command.
#[derive(Clone, Debug)]
pub struct QuantizeConfig {
    /// State dict.
    pub weights: PathBuf,
    /// Calibration data.
    pub calib: CalibSource,
    /// Output blob.
    pub out: PathBuf,
    /// Forced architecture.
    pub arch: Option<Arch>,
    /// Input size.
    pub size: usize,
    /// Range method.
    pub method: Method,
    /// The target the weights are packed for (`--pack`; portable: OHWI, every backend).
    pub pack: Packing,
    /// Activation precision (`--precision`).
    pub precision: PrecisionMode,
    /// Arena budget of `--precision auto` (`None`: the default of `arena_schedule`,
    /// [`AutoBudget::bytes_for`]).
    pub arena_budget: Option<BudgetSize>,
    /// The schedule whose arena `arena_budget` bounds (`--arena-schedule`).
    pub arena_schedule: crate::schedule::Schedule,
    /// How the convolutions' weights get their int8 codes (`--weight-rounding`).
    pub weight_rounding: WeightRounding,
}

/// How the convolutions' weights get their int8 codes, on the blob's grid (per output
/// channel, symmetric, `max |w| / 127`) either way.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum WeightRounding {
    /// Each weight to its nearest code.
    #[default]
    Nearest,
    /// GPTQ on the calibration images ([`crate::gptq`]), each layer on the float model's
    /// activations.
    Gptq,
    /// Sequential GPTQ ([`crate::gptq::codes_sequential`]): each layer on the activations of
    /// the model whose earlier layers run their codes, towards the float model's outputs.
    GptqSequential,
}

impl WeightRounding {
    /// The option's name.
    pub fn name(self) -> &'static str {
        match self {
            WeightRounding::Nearest => "nearest",
            WeightRounding::Gptq => "gptq",
            WeightRounding::GptqSequential => "gptq-sequential",
        }
    }
}

/// The size of `--arena-budget`: bytes, or a multiple of the all-int8 arena of the
/// schedule it bounds (`2x`, `1.5x`), which suits every network at once.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BudgetSize {
    /// This many bytes.
    Bytes(usize),
    /// This many hundredths of the schedule's all-int8 arena (`2x`: 200).
    Hundredths(usize),
}

/// The largest multiple `--arena-budget` takes (`100x`).
const MAX_BUDGET_HUNDREDTHS: usize = 10_000;

impl std::str::FromStr for BudgetSize {
    type Err = String;

    /// `BYTES` (decimal digits) or `Nx` with at most two decimals (`2x`, `1.25x`), from
    /// `1x` to `100x`.
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let bad = || {
            format!("`{s}` is neither a number of bytes nor a multiple of the all-int8 arena such as 2x or 1.5x (1x to 100x)")
        };
        let Some(f) = s.strip_suffix(['x', 'X']) else {
            return s.parse().map(BudgetSize::Bytes).map_err(|_| bad());
        };
        let (whole, frac) = match f.split_once('.') {
            Some((_, "")) => return Err(bad()),
            Some(p) => p,
            None => (f, ""),
        };
        let digits =
            |t: &str| !t.is_empty() && t.len() <= 5 && t.bytes().all(|b| b.is_ascii_digit());
        if !digits(whole) || !(frac.is_empty() || (frac.len() <= 2 && digits(frac))) {
            return Err(bad());
        }
        let frac_h = match frac.len() {
            0 => 0,
            1 => frac.parse::<usize>().map_err(|_| bad())? * 10,
            _ => frac.parse::<usize>().map_err(|_| bad())?,
        };
        let h = whole.parse::<usize>().map_err(|_| bad())? * 100 + frac_h;
        if !(100..=MAX_BUDGET_HUNDREDTHS).contains(&h) {
            return Err(bad());
        }
        Ok(BudgetSize::Hundredths(h))
    }
}

impl std::fmt::Display for BudgetSize {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            BudgetSize::Bytes(b) => write!(f, "{b}"),
            BudgetSize::Hundredths(h) if h % 100 == 0 => write!(f, "{}x", h / 100),
            BudgetSize::Hundredths(h) => {
                let s = format!("{}.{:02}", h / 100, h % 100);
                write!(f, "{}x", s.trim_end_matches('0'))
            }
        }
    }
}

/// The arena budget of `--precision auto`: bytes of one schedule's arena.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AutoBudget {
    /// The schedule whose arena is bounded: the tensor schedule's ([`eca_grasp::plan`]) or
    /// the smallest streamed plan's ([`eca_grasp::stream::stream_plan_mixed`]).
    pub schedule: crate::schedule::Schedule,
    /// The bound; `None`: the schedule's default ([`AutoBudget::bytes_for`]).
    pub bytes: Option<BudgetSize>,
}

impl AutoBudget {
    /// The bound for `graph`: the given bytes, the given multiple of the schedule's
    /// all-int8 arena, or by default 1.5 x the all-int8 tensor arena for the tensor schedule
    /// and the all-int8 streamed arena itself for the streamed one (the budget issue 23
    /// names: int16 where it costs no RAM a board running the int8 model does not already
    /// have).
    pub fn bytes_for(&self, graph: &eca_grasp::graph::Graph) -> Result<usize> {
        use crate::schedule::Schedule;
        let hundredths = match self.bytes {
            Some(BudgetSize::Bytes(b)) => return Ok(b),
            Some(BudgetSize::Hundredths(h)) => h,
            None if self.schedule == Schedule::Tensors => return Ok(plan(graph).bytes() / 2 * 3),
            None => 100,
        };
        let base = crate::precision::schedule_arena_bytes(self.schedule, graph, &[])?;
        base.checked_mul(hundredths)
            .map(|b| b / 100)
            .ok_or_else(|| {
                anyhow::anyhow!("--arena-budget {hundredths}/100 x {base} bytes overflows")
            })
    }
}

impl From<Option<usize>> for AutoBudget {
    /// A budget of the tensor schedule's arena.
    fn from(bytes: Option<usize>) -> Self {
        AutoBudget {
            schedule: crate::schedule::Schedule::Tensors,
            bytes: bytes.map(BudgetSize::Bytes),
        }
    }
}

/// One line of the per-layer report.
#[derive(Clone, Debug, Serialize)]
pub struct LayerReport {
    /// Node index.
    pub node: usize,
    /// Tensor label (`bn1`, `res2`, `eca4`, `pos_output`, ...).
    pub label: String,
    /// Op.
    pub op: String,
    /// Activation scale of the node's output.
    pub scale: f32,
    /// Its zero point.
    pub zero_point: i32,
    /// SQNR (dB) of the int8 runtime's tensor against the float tensor over the calibration set.
    pub sqnr_db: f64,
    /// The output's precision (`int8` or `int16`).
    pub precision: String,
    /// For an int16 output: its SQNR (dB) in the all-int8 blob, before promotion.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sqnr_int8_db: Option<f64>,
    /// Weight bytes (int8 weights + int32 bias/multiplier/shift).
    pub weight_bytes: usize,
    /// Multiply-accumulates.
    pub macs: u64,
}

/// The report written beside the blob.
#[derive(Clone, Debug, Serialize)]
pub struct QuantizeReport {
    /// Source weights.
    pub weights: String,
    /// Architecture, C, input channels, size.
    pub spec: String,
    /// Calibration method.
    pub method: String,
    /// Calibration images.
    pub calibration_images: usize,
    /// Per layer.
    pub layers: Vec<LayerReport>,
    /// Blob (flash) bytes.
    pub blob_bytes: usize,
    /// The target the weights are packed for (`portable` or `m55`).
    pub packing: String,
    /// Layers whose weights are packed in a layout other than OHWI.
    pub packed_layers: usize,
    /// `--precision`.
    pub precision: String,
    /// `--weight-rounding` (`nearest` or `gptq`).
    pub weight_rounding: String,
    /// Tensors stored as int16.
    pub int16_tensors: usize,
    /// What `--precision auto` chose (the promoted groups, their output error and arena cost).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub auto: Option<AutoChoice>,
    /// Planned arena bytes of the tensor schedule (for the chosen precisions).
    pub arena_bytes: usize,
    /// Planned arena bytes of the streamed schedule (the input frame apart); `None` when the
    /// graph has no streamed plan.
    pub streamed_arena_bytes: Option<usize>,
    /// Arena bytes if every tensor were kept.
    pub keep_all_bytes: usize,
    /// MACs per frame.
    pub macs: u64,
    /// Output blob path.
    pub out: String,
}

/// Loads every sample of a Cornell folder as a network input.
pub fn load_inputs(dir: &Path, channels: usize, size: usize) -> Result<Vec<Tensor>> {
    let samples = cornell::discover(dir)?;
    let pb = progress::bar(samples.len() as u64, "load");
    let mut v = Vec::with_capacity(samples.len());
    for s in &samples {
        v.push(cornell::load_input(s, channels, size)?.input);
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok(v)
}

/// Quantizes `model` calibrated on `inputs`, every tensor int8: the blob and its report.
pub fn quantize_model(
    model: &FloatModel,
    inputs: &[Tensor],
    method: Method,
    metadata: &str,
) -> Result<(Vec<u8>, Vec<LayerReport>)> {
    let q = quantize_model_with(model, inputs, method, PrecisionMode::Int8, None, metadata)?;
    Ok((q.blob, q.layers))
}

/// What [`quantize_model_with`] gives.
pub struct Quantized {
    /// The blob.
    pub blob: Vec<u8>,
    /// Per layer.
    pub layers: Vec<LayerReport>,
    /// Per tensor.
    pub precisions: Vec<eca_grasp::kernels::Precision>,
    /// What `auto` chose.
    pub auto: Option<AutoChoice>,
}

/// [`quantize_model`] with an activation precision ([`PrecisionMode`]; `budget` for
/// `auto`: an [`AutoBudget`], or an `Option<usize>` of tensor-schedule bytes, default
/// 1.5 x the all-int8 tensor arena).
pub fn quantize_model_with(
    model: &FloatModel,
    inputs: &[Tensor],
    method: Method,
    mode: PrecisionMode,
    budget: impl Into<AutoBudget>,
    metadata: &str,
) -> Result<Quantized> {
    quantize_model_rounded(
        model,
        inputs,
        method,
        mode,
        budget,
        WeightRounding::Nearest,
        metadata,
    )
}

/// [`quantize_model_with`] with the weights' codes chosen by `rounding`.
pub fn quantize_model_rounded(
    model: &FloatModel,
    inputs: &[Tensor],
    method: Method,
    mode: PrecisionMode,
    budget: impl Into<AutoBudget>,
    rounding: WeightRounding,
    metadata: &str,
) -> Result<Quantized> {
    let budget: AutoBudget = budget.into();
    use eca_grasp::kernels::Precision;
    let graph = *model.graph();
    let mut obs = calibrate(model, inputs)?;
    match rounding {
        WeightRounding::Nearest => {}
        WeightRounding::Gptq => obs = obs.with_weight_codes(crate::gptq::codes(model, inputs)?),
        WeightRounding::GptqSequential => {
            obs = obs.with_weight_codes(crate::gptq::codes_sequential(model, inputs)?)
        }
    }
    let (precisions, auto) = match mode {
        PrecisionMode::Int8 => (vec![Precision::Int8; graph.tensor_count()], None),
        PrecisionMode::Int16 => (crate::precision::all_int16(&graph), None),
        PrecisionMode::Auto => {
            let bytes = budget.bytes_for(&graph)?;
            let (p, c) = crate::precision::choose_auto(
                model,
                &obs,
                method,
                inputs,
                (budget.schedule, bytes),
                crate::precision::AUTO_INPUTS,
            )?;
            (p, Some(c))
        }
    };
    let qp8 = tensor_qparams(&obs, &graph, method);
    let codes = obs.weight_codes();
    let (blob, int8_blob) = if precisions.contains(&Precision::Int16) {
        (
            crate::precision::blob_for(model, &obs, method, &precisions, metadata)?,
            Some(build_blob_mixed(model, &qp8, &[], codes, metadata)?),
        )
    } else {
        (build_blob_mixed(model, &qp8, &[], codes, metadata)?, None)
    };
    let layers = layer_reports(model, &blob, int8_blob.as_deref(), inputs)?;
    Ok(Quantized {
        blob,
        layers,
        precisions,
        auto,
    })
}

/// Quantizes `model` with the given tensor parameters `qp` (one per tensor, e.g. from a
/// ranges file, [`crate::ranges`]), every tensor int8: the blob and its report, whose SQNR is
/// measured on `inputs` (NaN for every tensor when there are none).
pub fn quantize_with_qparams(
    model: &FloatModel,
    qp: &[QuantParams],
    inputs: &[Tensor],
    metadata: &str,
) -> Result<(Vec<u8>, Vec<LayerReport>)> {
    let blob = build_blob(model, qp, metadata)?;
    let layers = layer_reports(model, &blob, None, inputs)?;
    Ok((blob, layers))
}

/// The per-layer report of `blob` (its quantization and precision per tensor, the SQNR on
/// `inputs`), with each int16 tensor's SQNR in `int8_blob` (the all-int8 blob) beside it.
fn layer_reports(
    model: &FloatModel,
    blob: &[u8],
    int8_blob: Option<&[u8]>,
    inputs: &[Tensor],
) -> Result<Vec<LayerReport>> {
    use eca_grasp::kernels::Precision;
    let graph = *model.graph();
    let m = eca_grasp::blob::Model::from_bytes(blob)?;
    let sqnr = measure_sqnr(model, blob, inputs)?;
    let sqnr_int8 = match int8_blob {
        Some(b) => Some(measure_sqnr(model, b, inputs)?),
        None => None,
    };
    Ok(graph
        .nodes()
        .iter()
        .enumerate()
        .map(|(i, n)| {
            let (op, weight_bytes) = match n.op {
                Op::Conv { spec, .. } => (
                    if spec.transposed { "convT" } else { "conv" },
                    spec.weight_len() + 12 * spec.out_c,
                ),
                Op::Eca { k, .. } => ("eca", k + 512),
                Op::Add => ("add", 0),
                Op::MaxPool { .. } => ("maxpool", 0),
                Op::Upsample { .. } => ("upsample", 0),
            };
            let q = m
                .tensor_quant(i + 1)
                .map_or((1.0, 0), |q| (q.scale, q.zero_point));
            let precision = m.precision(i + 1);
            LayerReport {
                node: i,
                label: n.label.to_string(),
                op: op.to_string(),
                scale: q.0,
                zero_point: q.1,
                sqnr_db: sqnr.db(i + 1),
                precision: precision.to_string(),
                sqnr_int8_db: match (&sqnr_int8, precision) {
                    (Some(s), Precision::Int16) => Some(s.db(i + 1)),
                    _ => None,
                },
                weight_bytes,
                macs: graph.node_macs(i),
            }
        })
        .collect())
}

/// Runs the quantize command: refuses an output that would overwrite an input (the weights,
/// a calibration file), computes everything, then writes the blob and its report all or
/// nothing ([`fsutil::write_all_atomic`]: a failure keeps the files that were there).
pub fn run(cfg: &QuantizeConfig) -> Result<QuantizeReport> {
    let report_path = report_path(&cfg.out);
    let mut inputs = vec![cfg.weights.clone()];
    match &cfg.calib {
        CalibSource::Dir(dir) => {
            let samples = cornell::discover(dir)
                .with_context(|| format!("calibration folder {}", dir.display()))?;
            inputs.extend(samples.iter().flat_map(cornell::Sample::files));
        }
        CalibSource::Ranges(file) => inputs.push(file.clone()),
        CalibSource::Synthetic { .. } => {}
    }
    fsutil::refuse_overwrite(&[&cfg.out, &report_path], &inputs)?;
    let model = load_float_model(&cfg.weights, cfg.arch, cfg.size)?;
    let (blob, report) = quantize_loaded(cfg, &model)?;
    let json = serde_json::to_string_pretty(&report)?;
    if fsutil::is_device_or_fifo(&cfg.out) {
        // `--out /dev/null` or a pipe: the blob goes through; no `/dev/null.report.json`.
        fsutil::write_atomic(&cfg.out, &blob)?;
    } else {
        fsutil::write_all_atomic(&[(&cfg.out, &blob), (&report_path, json.as_bytes())])?;
    }
    Ok(report)
}

/// CRC-64/XZ of `bytes`: the content checksum recorded in a blob's metadata.
pub fn crc64(bytes: &[u8]) -> u64 {
    const CRC: crc::Crc<u64> = crc::Crc::<u64>::new(&crc::CRC_64_XZ);
    CRC.checksum(bytes)
}

/// The content checksum of a calibration set: CRC-64/XZ over, sample by sample in
/// [`cornell::discover`]'s order, the stem and then, for `r.png`, `d.tiff` and `cpos.txt`,
/// the file name, its length and its bytes. It depends on the files' names and contents only,
/// not on the folder they are in.
pub fn calib_checksum(samples: &[cornell::Sample]) -> Result<u64> {
    const CRC: crc::Crc<u64> = crc::Crc::<u64>::new(&crc::CRC_64_XZ);
    let mut d = CRC.digest();
    for s in samples {
        d.update(s.stem.as_bytes());
        d.update(&[0]);
        for f in [&s.rgb, &s.depth, &s.cpos] {
            let bytes = fsutil::read_bounded(f, cornell::MAX_IMAGE_FILE)?;
            d.update(f.file_name().unwrap_or_default().as_encoded_bytes());
            d.update(&[0]);
            d.update(&(bytes.len() as u64).to_le_bytes());
            d.update(&bytes);
        }
    }
    Ok(d.finalize())
}

/// The quantize command's work on an already-loaded `model` (the one `cfg.weights` gives):
/// loads the calibration inputs of `cfg.calib`, quantizes with `cfg.method` and returns the
/// blob and its report (`out` = `cfg.out`). Nothing is written; [`run`] writes the pair, the
/// `demo` command writes it together with its other files.
///
/// The blob's metadata names what it was built from without any folder: the weights' file
/// name and CRC-64, the calibration images' count, first and last stem and checksum
/// ([`calib_checksum`]) or the generated set's count and seed, and the method; so the same
/// weights, data and options give the same blob bytes in every folder and on every machine.
pub fn quantize_loaded(
    cfg: &QuantizeConfig,
    model: &FloatModel,
) -> Result<(Vec<u8>, QuantizeReport)> {
    let graph = *model.graph();
    let spec = graph.spec();
    let (inputs, calib) = match &cfg.calib {
        CalibSource::Dir(dir) => {
            let ctx = || format!("calibration folder {}", dir.display());
            let samples = cornell::discover(dir).with_context(ctx)?;
            let pb = progress::bar(samples.len() as u64, "load");
            let mut v = Vec::with_capacity(samples.len());
            for s in &samples {
                v.push(
                    cornell::load_input(s, spec.in_channels, cfg.size)
                        .with_context(ctx)?
                        .input,
                );
                pb.inc(1);
            }
            pb.finish_and_clear();
            let sum = calib_checksum(&samples).with_context(ctx)?;
            let (first, last) = (&samples[0].stem, &samples[samples.len() - 1].stem);
            let calib = format!(
                "{} images {first}..{last} (crc64 {sum:016x})",
                samples.len()
            );
            (v, calib)
        }
        CalibSource::Synthetic { count, seed } => {
            // One scene at a time: only the network inputs are kept.
            let v = (0..*count)
                .map(|i| {
                    let scene = crate::synth::scene(*seed, i);
                    Ok(crate::synth::scene_input(&scene, spec.in_channels, cfg.size)?.input)
                })
                .collect::<Result<Vec<_>>>()
                .context("synthetic calibration scenes")?;
            (v, format!("{} ({count} images)", cfg.calib))
        }
        CalibSource::Ranges(_) => (Vec::new(), String::new()),
    };
    let weights_bytes = crate::weights::read_weights_file(&cfg.weights)?;
    let weights_name = format!(
        "{} (crc64 {:016x})",
        cfg.weights
            .file_name()
            .unwrap_or_default()
            .to_string_lossy(),
        crc64(&weights_bytes)
    );
    let (blob, layers, method, precisions, auto) = match &cfg.calib {
        CalibSource::Ranges(file) => {
            // Verbatim: no calibration, no --method; int8 (the ranges are int8 ranges).
            if cfg.precision != PrecisionMode::Int8 {
                anyhow::bail!(
                    "--ranges quantizes to int8; --precision {} needs --calib",
                    cfg.precision
                );
            }
            if cfg.weight_rounding != WeightRounding::Nearest {
                anyhow::bail!(
                    "--weight-rounding {} chooses the codes on calibration images: it needs --calib or --calib-synthetic, not --ranges",
                    cfg.weight_rounding.name()
                );
            }
            let qp = crate::ranges::read_ranges(file, &graph)?;
            let ranges_bytes = fsutil::read_bounded(file, crate::ranges::MAX_FILE)?;
            let metadata = format!(
                "weights={weights_name}; ranges={} (crc64 {:016x})",
                file.file_name().unwrap_or_default().to_string_lossy(),
                crc64(&ranges_bytes)
            );
            let (blob, layers) = quantize_with_qparams(model, &qp, &inputs, &metadata)?;
            let precisions = vec![eca_grasp::kernels::Precision::Int8; graph.tensor_count()];
            (
                blob,
                layers,
                "ranges file (verbatim)".to_string(),
                precisions,
                None,
            )
        }
        _ => {
            let mut metadata = format!(
                "weights={weights_name}; calib={calib}; method={}",
                cfg.method
            );
            if cfg.precision != PrecisionMode::Int8 {
                metadata.push_str(&format!("; precision={}", cfg.precision));
            }
            if cfg.weight_rounding != WeightRounding::Nearest {
                metadata.push_str(&format!("; weight-rounding={}", cfg.weight_rounding.name()));
            }
            let q = quantize_model_rounded(
                model,
                &inputs,
                cfg.method,
                cfg.precision,
                AutoBudget {
                    schedule: cfg.arena_schedule,
                    bytes: cfg.arena_budget,
                },
                cfg.weight_rounding,
                &metadata,
            )?;
            (
                q.blob,
                q.layers,
                cfg.method.to_string(),
                q.precisions,
                q.auto,
            )
        }
    };
    let arena_bytes = crate::precision::arena_bytes(&graph, &precisions);
    // The same values, the weights reordered for the target's kernels.
    let (blob, packed_layers) = eca_grasp::blob::pack(&blob, cfg.pack)?;
    let report = QuantizeReport {
        weights: cfg.weights.display().to_string(),
        spec: format!(
            "{} C={} in={} {}x{}",
            spec.arch, spec.channels, spec.in_channels, spec.height, spec.width
        ),
        method,
        calibration_images: inputs.len(),
        layers,
        blob_bytes: blob.len(),
        packing: cfg.pack.name().to_string(),
        packed_layers,
        precision: cfg.precision.to_string(),
        weight_rounding: cfg.weight_rounding.name().to_string(),
        int16_tensors: precisions
            .iter()
            .filter(|p| **p == eca_grasp::kernels::Precision::Int16)
            .count(),
        auto,
        arena_bytes,
        streamed_arena_bytes: crate::inspect::SchedulePlan::of(
            crate::schedule::Schedule::Streamed,
            &graph,
            crate::precision::wide_mask(&precisions),
        )
        .arena_bytes,
        keep_all_bytes: keep_all_bytes(&graph),
        macs: graph.macs(),
        out: cfg.out.display().to_string(),
    };
    Ok((blob, report))
}

/// `<out>.report.json`.
pub fn report_path(out: &Path) -> PathBuf {
    let mut s = out.as_os_str().to_owned();
    s.push(".report.json");
    PathBuf::from(s)
}

/// Writes the per-layer table and totals (to stdout in the CLI).
pub fn write_report(w: &mut impl std::io::Write, r: &QuantizeReport) -> std::io::Result<()> {
    writeln!(
        w,
        "{}  ({}, {} calibration images)",
        r.spec, r.method, r.calibration_images
    )?;
    writeln!(
        w,
        "{:>3} {:<12} {:<6} {:>10} {:>5} {:>9} {:>9} {:>14}",
        "#", "tensor", "op", "scale", "zp", "SQNR dB", "w bytes", "MACs"
    )?;
    for l in &r.layers {
        // No calibration images (--ranges): no SQNR.
        let sqnr = if l.sqnr_db.is_nan() {
            "-".to_string()
        } else {
            format!("{:.2}", l.sqnr_db)
        };
        writeln!(
            w,
            "{:>3} {:<12} {:<6} {:>10.6} {:>5} {:>9} {:>9} {:>14}",
            l.node, l.label, l.op, l.scale, l.zero_point, sqnr, l.weight_bytes, l.macs
        )?;
    }
    writeln!(
        w,
        "blob {} bytes (flash) | arena {} bytes (keep-all {}) | {:.3} GMAC/frame",
        r.blob_bytes,
        r.arena_bytes,
        r.keep_all_bytes,
        r.macs as f64 / 1e9
    )?;
    if r.packed_layers > 0 {
        writeln!(
            w,
            "weights packed for {}: {} layers in its layout (runs there, on the reference \
             kernels and on the host; other boards refuse it)",
            r.packing, r.packed_layers
        )?;
    }
    if fsutil::is_device_or_fifo(Path::new(&r.out)) {
        writeln!(
            w,
            "wrote {} (a device or pipe: no report file beside it)",
            r.out
        )?;
    } else {
        writeln!(
            w,
            "wrote {} and {}",
            r.out,
            report_path(Path::new(&r.out)).display()
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::BudgetSize;

    /// `--arena-budget` reads bytes and multiples from 1x to 100x with two decimals at most,
    /// prints them back the same way, and refuses anything else with one line.
    #[test]
    fn budget_sizes_parse_and_print() {
        for (s, want) in [
            ("123456", BudgetSize::Bytes(123_456)),
            ("2x", BudgetSize::Hundredths(200)),
            ("1.5x", BudgetSize::Hundredths(150)),
            ("1.25X", BudgetSize::Hundredths(125)),
            ("1x", BudgetSize::Hundredths(100)),
            ("100x", BudgetSize::Hundredths(10_000)),
        ] {
            assert_eq!(s.parse::<BudgetSize>(), Ok(want), "{s}");
        }
        for (v, shown) in [
            (BudgetSize::Bytes(7), "7"),
            (BudgetSize::Hundredths(200), "2x"),
            (BudgetSize::Hundredths(150), "1.5x"),
            (BudgetSize::Hundredths(125), "1.25x"),
        ] {
            assert_eq!(v.to_string(), shown);
            assert_eq!(shown.parse::<BudgetSize>(), Ok(v));
        }
        for bad in [
            "",
            "x",
            "0.5x",
            "0x",
            "101x",
            "1.255x",
            "1.x",
            ".5x",
            "-2x",
            "2xx",
            "1e6",
            "-1",
            "2 x",
            "99999999999999999999999",
        ] {
            let e = bad.parse::<BudgetSize>().unwrap_err();
            assert!(e.contains("2x") && !e.contains('\n'), "{bad}: {e}");
        }
    }
}
