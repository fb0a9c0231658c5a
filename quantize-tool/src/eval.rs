//! `quantize eval`: the float reference (and, with a blob, the int8 runtime) over a
//! Cornell-format folder, scored with the rectangle metric (top-1 grasp).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use eca_grasp::float_ref::{FloatModel, Outputs};
use eca_grasp::graph::{Arch, Graph, NetSpec};
use eca_grasp::grasp::{decode, decode_scratch_len, DecodeConfig, Grasp, GraspRect};
use eca_grasp::metric;
use serde::Serialize;

use crate::cornell::{self, Prepared, Sample};
use crate::detect::check_finite;
use crate::quantize::{Int8Engine, Int8Frame, Schedule};
use crate::weights::load_state_dict;
use crate::{fsutil, progress};

/// Most grasps reported per image (the metric scores the first).
pub const MAX_GRASPS: usize = 8;

/// Validated configuration of `quantize eval`.
#[derive(Clone, Debug)]
pub struct EvalConfig {
    /// State-dict file.
    pub weights: PathBuf,
    /// Cornell-format folder.
    pub data: PathBuf,
    /// Where to write the JSON report.
    pub json: Option<PathBuf>,
    /// Int8 blob to evaluate beside the float reference.
    pub blob: Option<PathBuf>,
    /// Architecture, when forced.
    pub arch: Option<Arch>,
    /// Input size (square).
    pub size: usize,
    /// Execution schedule of the int8 runtime; `None`: the one with the smaller arena
    /// ([`Schedule::smallest`]). The figures do not depend on it.
    pub schedule: Option<Schedule>,
}

/// Accuracy of one engine over the data set.
#[derive(Clone, Copy, Debug, Serialize, PartialEq)]
pub struct Summary {
    /// Images whose top-1 grasp is correct.
    pub correct: usize,
    /// Images evaluated.
    pub total: usize,
    /// `correct / total`.
    pub accuracy: f64,
}

impl Summary {
    fn of(flags: impl Iterator<Item = bool>) -> Self {
        let (mut correct, mut total) = (0, 0);
        for f in flags {
            total += 1;
            correct += f as usize;
        }
        Summary {
            correct,
            total,
            accuracy: if total == 0 {
                0.0
            } else {
                correct as f64 / total as f64
            },
        }
    }
}

/// One grasp as written to JSON (crop coordinates).
#[derive(Clone, Copy, Debug, Serialize, PartialEq)]
pub struct GraspJson {
    /// Centre row.
    pub row: i64,
    /// Centre column.
    pub col: i64,
    /// Angle (radians).
    pub angle: f64,
    /// Opening (pixels).
    pub length: f64,
    /// Jaw width (pixels).
    pub width: f64,
}

impl From<&Grasp> for GraspJson {
    fn from(g: &Grasp) -> Self {
        GraspJson {
            row: g.row as i64,
            col: g.col as i64,
            angle: g.angle as f64,
            length: g.length as f64,
            width: g.width as f64,
        }
    }
}

/// What one engine found on one image.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Outcome {
    /// The top-1 grasp is correct.
    pub success: bool,
    /// The grasps found, best first (empty when no peak passed the threshold).
    pub grasps: Vec<GraspJson>,
}

/// Per-image results.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ImageReport {
    /// Sample stem.
    pub stem: String,
    /// Float reference.
    pub float: Outcome,
    /// Int8 runtime (with a blob).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub int8: Option<Outcome>,
    /// Int8 top-1 matches float top-1 under the rectangle metric (with a blob).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub agree: Option<bool>,
}

/// The whole evaluation.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct EvalReport {
    /// Float reference accuracy.
    pub float: Summary,
    /// Int8 runtime accuracy (with a blob).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub int8: Option<Summary>,
    /// Fraction of images whose int8 and float top-1 grasps match under the rectangle
    /// metric (with a blob).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub agreement: Option<f64>,
    /// Per image.
    pub images: Vec<ImageReport>,
}

/// Loads the weights and builds the float model for `size x size` inputs.
pub fn load_float_model(
    weights: &std::path::Path,
    arch: Option<Arch>,
    size: usize,
) -> Result<FloatModel> {
    let sd = load_state_dict(weights)?;
    let mut spec = sd
        .infer_spec(size, size)
        .with_context(|| format!("{}", weights.display()))?;
    if let Some(a) = arch {
        spec = NetSpec { arch: a, ..spec };
    }
    let graph = Graph::new(spec)?;
    FloatModel::new(graph, &sd).with_context(|| format!("{}", weights.display()))
}

/// Decodes float head outputs into grasps.
pub fn decode_float(out: &Outputs) -> Result<Vec<Grasp>> {
    let s = out.pos.shape;
    let mut scratch = vec![0f32; decode_scratch_len(s.h, s.w)];
    let grasps = decode::<MAX_GRASPS>(
        &out.pos.data,
        &out.cos.data,
        &out.sin.data,
        &out.width.data,
        s.h,
        s.w,
        &mut scratch,
        &DecodeConfig::DEFAULT,
    )?;
    Ok(grasps.into_iter().collect())
}

/// Scores the top-1 grasp against the ground truth.
pub fn outcome(grasps: &[Grasp], gt: &[GraspRect]) -> Outcome {
    Outcome {
        success: grasps.first().is_some_and(|g| metric::is_correct(g, gt)),
        grasps: grasps.iter().map(GraspJson::from).collect(),
    }
}

/// True when two top-1 results agree: both empty, or `b`'s grasp is correct against `a`'s
/// rectangle (angle within 30 degrees, IoU > 0.25).
pub fn top1_agree(a: &[Grasp], b: &[Grasp]) -> bool {
    match (a.first(), b.first()) {
        (None, None) => true,
        (Some(x), Some(y)) => metric::is_correct(y, &[x.rect()]),
        _ => false,
    }
}

/// Runs the evaluation.
pub fn run(cfg: &EvalConfig) -> Result<EvalReport> {
    if let Some(json) = &cfg.json {
        let mut inputs = vec![cfg.weights.clone()];
        inputs.extend(cfg.blob.iter().cloned());
        inputs.extend(cornell::discover(&cfg.data)?.iter().flat_map(Sample::files));
        fsutil::refuse_overwrite(&[json], &inputs)?;
    }
    let model = load_float_model(&cfg.weights, cfg.arch, cfg.size)?;
    let blob = match &cfg.blob {
        Some(p) => Some(fsutil::read_blob_file(p)?),
        None => None,
    };
    let mut engine = match &blob {
        Some(b) => {
            let not_usable = || {
                let p = cfg.blob.as_deref().unwrap_or(std::path::Path::new("?"));
                format!("{} is not a usable model blob", p.display())
            };
            let m = eca_grasp::blob::Model::from_bytes(b).with_context(not_usable)?;
            if m.spec() != model.graph().spec() {
                bail!(
                    "the blob is for {:?}, the weights give {:?}",
                    m.spec(),
                    model.graph().spec()
                );
            }
            let schedule = Schedule::choose(cfg.schedule, m.graph());
            Some(Int8Engine::with_schedule(b, schedule).with_context(not_usable)?)
        }
        None => None,
    };
    evaluate_dir(&model, engine.as_mut(), &cfg.data, cfg.size)
}

/// Evaluates every Cornell-format sample under `dir` (searched recursively) with the float
/// reference and, when `engine` is given, the int8 runtime (which must be for `model`'s
/// graph): the body of [`run`], shared with the `demo` command.
pub fn evaluate_dir(
    model: &FloatModel,
    mut engine: Option<&mut Int8Engine<'_>>,
    dir: &Path,
    size: usize,
) -> Result<EvalReport> {
    let with_int8 = engine.is_some();
    let samples = cornell::discover(dir)?;
    let channels = model.graph().spec().in_channels;
    let pb = progress::bar(samples.len() as u64, "eval");
    let mut images = Vec::with_capacity(samples.len());
    for s in &samples {
        let prep = cornell::load_input(s, channels, size)?;
        images.push(evaluate_one(model, engine.as_deref_mut(), &s.stem, &prep)?.0);
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok(summarize(images, with_int8))
}

/// Evaluates one pre-processed input: the float reference's top-1 outcome and, with
/// `engine`, the int8 runtime's outcome and the two engines' agreement ([`top1_agree`]).
/// Also returns the int8 frame (output maps and grasps) for pictures. `stem` names the
/// sample in errors and in the report.
pub fn evaluate_one(
    model: &FloatModel,
    engine: Option<&mut Int8Engine<'_>>,
    stem: &str,
    prep: &Prepared,
) -> Result<(ImageReport, Option<Int8Frame>)> {
    let out = model
        .forward(&prep.input)
        .with_context(|| format!("float forward on {stem}"))?;
    let grasps = decode_float(&out).with_context(|| format!("decoding {stem}"))?;
    check_finite(&grasps, &format!("float reference on {stem}"))?;
    let (int8, agree, frame) = match engine {
        Some(e) => {
            let f = e
                .run_prepared(prep)
                .with_context(|| format!("int8 run on {stem}"))?;
            check_finite(&f.grasps, &format!("int8 run on {stem}"))?;
            (
                Some(outcome(&f.grasps, &prep.gt)),
                Some(top1_agree(&grasps, &f.grasps)),
                Some(f),
            )
        }
        None => (None, None, None),
    };
    let report = ImageReport {
        stem: stem.to_string(),
        float: outcome(&grasps, &prep.gt),
        int8,
        agree,
    };
    Ok((report, frame))
}

/// The accuracy summaries of per-image results; `with_int8` when an int8 engine ran (its
/// summary and the agreement are then present, also for an empty list).
pub fn summarize(images: Vec<ImageReport>, with_int8: bool) -> EvalReport {
    let int8 = with_int8.then(|| {
        Summary::of(
            images
                .iter()
                .filter_map(|i| i.int8.as_ref().map(|o| o.success)),
        )
    });
    let agreement = with_int8.then(|| {
        let n = images.iter().filter(|i| i.agree == Some(true)).count();
        n as f64 / images.len().max(1) as f64
    });
    EvalReport {
        float: Summary::of(images.iter().map(|i| i.float.success)),
        int8,
        agreement,
        images,
    }
}

/// Writes the summary table (to stdout in the CLI).
pub fn write_summary(w: &mut impl std::io::Write, r: &EvalReport) -> std::io::Result<()> {
    writeln!(
        w,
        "{:<8} {:>8} {:>6} {:>9}",
        "engine", "correct", "total", "accuracy"
    )?;
    writeln!(
        w,
        "{:<8} {:>8} {:>6} {:>8.1}%",
        "float",
        r.float.correct,
        r.float.total,
        100.0 * r.float.accuracy
    )?;
    if let Some(q) = &r.int8 {
        writeln!(
            w,
            "{:<8} {:>8} {:>6} {:>8.1}%",
            "int8",
            q.correct,
            q.total,
            100.0 * q.accuracy
        )?;
    }
    if let Some(a) = r.agreement {
        writeln!(w, "int8/float top-1 agreement: {:.1}%", 100.0 * a)?;
    }
    Ok(())
}
