//! The default command: state dict -> calibration -> int8 blob, plus the per-layer report.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use eca_grasp::float_ref::{FloatModel, Tensor};
use eca_grasp::graph::{Arch, Op};
use eca_grasp::plan::{keep_all_bytes, plan};
use serde::Serialize;

use crate::calibrate::Method;
use crate::cli::QuantizeArgs;
use crate::eval::load_float_model;
use crate::quantize::{build_blob, calibrate, measure_sqnr, tensor_qparams};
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
}

impl std::fmt::Display for CalibSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CalibSource::Dir(p) => write!(f, "{}", p.display()),
            CalibSource::Synthetic { count, seed } => {
                write!(f, "{count} synthetic scenes (seed {seed})")
            }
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
}

impl QuantizeConfig {
    /// Validates the parsed arguments.
    pub fn from_args(a: QuantizeArgs) -> Result<Self> {
        let weights = a
            .weights
            .context("--weights is required (see `quantize --help`)")?;
        let calib = match (a.calib, a.calib_synthetic) {
            (Some(_), Some(_)) => bail!("--calib and --calib-synthetic are mutually exclusive"),
            (None, None) => bail!("--calib DIR or --calib-synthetic N is required"),
            (Some(dir), None) => CalibSource::Dir(dir),
            (None, Some(0)) => bail!("--calib-synthetic must be at least 1"),
            (None, Some(count)) => CalibSource::Synthetic {
                count,
                seed: a.seed,
            },
        };
        let out = a.out.context("--out MODEL.egq is required")?;
        let arch = match a.arch.as_deref() {
            None => None,
            Some(s) => Some(Arch::from_name(s).with_context(|| {
                format!("unknown architecture {s:?} (expected eca-graspnet or grconvnet3)")
            })?),
        };
        if a.size == 0 || !a.size.is_multiple_of(4) {
            bail!("--size must be a positive multiple of 4, got {}", a.size);
        }
        Ok(QuantizeConfig {
            weights,
            calib,
            out,
            arch,
            size: a.size,
            method: a.method.method(a.percentile)?,
        })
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
    /// Planned arena bytes.
    pub arena_bytes: usize,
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

/// Quantizes `model` calibrated on `inputs`: the blob and its report.
pub fn quantize_model(
    model: &FloatModel,
    inputs: &[Tensor],
    method: Method,
    metadata: &str,
) -> Result<(Vec<u8>, Vec<LayerReport>)> {
    let graph = *model.graph();
    let obs = calibrate(model, inputs)?;
    let qp = tensor_qparams(&obs, &graph, method);
    let blob = build_blob(model, &qp, metadata)?;
    let sqnr = measure_sqnr(model, &blob, inputs)?;
    let layers = graph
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
            };
            LayerReport {
                node: i,
                label: n.label.to_string(),
                op: op.to_string(),
                scale: qp[i + 1].scale,
                zero_point: qp[i + 1].zero_point,
                sqnr_db: sqnr.db(i + 1),
                weight_bytes,
                macs: graph.node_macs(i),
            }
        })
        .collect();
    Ok((blob, layers))
}

/// Runs the quantize command.
pub fn run(cfg: &QuantizeConfig) -> Result<QuantizeReport> {
    let model = load_float_model(&cfg.weights, cfg.arch, cfg.size)?;
    let (blob, report) = quantize_loaded(cfg, &model)?;
    let report_path = report_path(&cfg.out);
    let json = serde_json::to_string_pretty(&report)?;
    // Everything is computed; write the pair so that a failure leaves neither file.
    fsutil::write_atomic(&cfg.out, &blob)?;
    if let Err(e) = fsutil::write_atomic(&report_path, json.as_bytes()) {
        let _ = std::fs::remove_file(&cfg.out);
        return Err(e);
    }
    Ok(report)
}

/// The quantize command's work on an already-loaded `model` (the one `cfg.weights` gives):
/// loads the calibration inputs of `cfg.calib`, quantizes with `cfg.method` and returns the
/// blob and its report (`out` = `cfg.out`). Nothing is written; [`run`] writes the pair, the
/// `demo` command writes it together with its other files.
pub fn quantize_loaded(
    cfg: &QuantizeConfig,
    model: &FloatModel,
) -> Result<(Vec<u8>, QuantizeReport)> {
    let graph = *model.graph();
    let spec = graph.spec();
    let inputs = match &cfg.calib {
        CalibSource::Dir(dir) => load_inputs(dir, spec.in_channels, cfg.size)
            .with_context(|| format!("calibration folder {}", dir.display()))?,
        CalibSource::Synthetic { count, seed } => {
            let scenes = crate::synth::scenes(*count, *seed);
            crate::synth::scene_inputs(&scenes, spec.in_channels, cfg.size)
                .context("synthetic calibration scenes")?
        }
    };
    let metadata = format!(
        "weights={}; calib={} ({} images); method={}",
        cfg.weights
            .file_name()
            .unwrap_or_default()
            .to_string_lossy(),
        cfg.calib,
        inputs.len(),
        cfg.method
    );
    let (blob, layers) = quantize_model(model, &inputs, cfg.method, &metadata)?;
    let report = QuantizeReport {
        weights: cfg.weights.display().to_string(),
        spec: format!(
            "{} C={} in={} {}x{}",
            spec.arch, spec.channels, spec.in_channels, spec.height, spec.width
        ),
        method: cfg.method.to_string(),
        calibration_images: inputs.len(),
        layers,
        blob_bytes: blob.len(),
        arena_bytes: plan(&graph).bytes(),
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

/// Prints the per-layer table and totals.
pub fn print_report(r: &QuantizeReport) {
    println!(
        "{}  ({}, {} calibration images)",
        r.spec, r.method, r.calibration_images
    );
    println!(
        "{:>3} {:<12} {:<6} {:>10} {:>5} {:>9} {:>9} {:>14}",
        "#", "tensor", "op", "scale", "zp", "SQNR dB", "w bytes", "MACs"
    );
    for l in &r.layers {
        println!(
            "{:>3} {:<12} {:<6} {:>10.6} {:>5} {:>9.2} {:>9} {:>14}",
            l.node, l.label, l.op, l.scale, l.zero_point, l.sqnr_db, l.weight_bytes, l.macs
        );
    }
    println!(
        "blob {} bytes (flash) | arena {} bytes (keep-all {}) | {:.3} GMAC/frame",
        r.blob_bytes,
        r.arena_bytes,
        r.keep_all_bytes,
        r.macs as f64 / 1e9
    );
    println!(
        "wrote {} and {}",
        r.out,
        report_path(Path::new(&r.out)).display()
    );
}
