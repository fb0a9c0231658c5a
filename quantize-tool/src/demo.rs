//! `quantize demo`: the project's main job end to end with no external data. Quantizes the
//! shipped ECA-GraspNet weights (or `--weights`) with the quantize command's own code
//! ([`pipeline::quantize_loaded`], default method MSE) calibrated on generated scenes,
//! evaluates the float reference and the int8 runtime with the evaluation's own code
//! ([`eval::evaluate_one`], [`eval::evaluate_dir`]) on other generated scenes and, when
//! present, on real Cornell-format images, prints an accuracy / memory / flash table and
//! writes the blob, its report and a PNG overlay of the int8 grasps.
//!
//! The scene set is `synth::scenes(N, seed)`: the first `N / 2` scenes calibrate, the others
//! are evaluated (they are the samples `pcd<i>` that `quantize synth --count N --seed S`
//! writes, so a row can be reproduced with `quantize eval`). Everything is computed before
//! the first file is written; when a write fails, the files already written are removed.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use eca_grasp::graph::Head;
use serde::Serialize;

use crate::calibrate::Method;
use crate::engine::Int8Engine;
use crate::eval::{self, EvalReport, Summary};
use crate::overlay::{self, Overlay};
use crate::pipeline::{self, CalibSource, QuantizeConfig, QuantizeReport};
use crate::{progress, synth};

/// The shipped ECA-GraspNet C = 16 weights (`models/eca-graspnet-c16.safetensors` of the
/// workspace), the default `--weights`.
pub const DEFAULT_WEIGHTS: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../models/eca-graspnet-c16.safetensors"
);

/// The shared Cornell folder beside the workspace (`../shared/cornell`), evaluated when it
/// exists and no `--data` is given.
pub const DEFAULT_DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/cornell");

/// `path` as the demo prints a default path: a relative path as it is, an absolute one
/// relative to the current folder (`models/x.safetensors`, `../shared/cornell`) where the
/// two share a prefix.
pub fn shown(path: &Path) -> String {
    let Ok(cwd) = std::env::current_dir() else {
        return path.display().to_string();
    };
    if !path.is_absolute() {
        return path.display().to_string();
    }
    let (p, c): (Vec<_>, Vec<_>) = (path.components().collect(), cwd.components().collect());
    let common = p.iter().zip(&c).take_while(|(a, b)| a == b).count();
    if common == 0 {
        return path.display().to_string();
    }
    let mut rel = PathBuf::new();
    for _ in common..c.len() {
        rel.push("..");
    }
    rel.extend(&p[common..]);
    if rel.as_os_str().is_empty() {
        rel.push(".");
    }
    rel.display().to_string()
}

/// Enlargement of the overlay picture.
const OVERLAY_SCALE: u32 = 2;

/// Validated configuration of `quantize demo`.
#[derive(Clone, Debug)]
pub struct DemoConfig {
    /// State dict.
    pub weights: PathBuf,
    /// Generated scenes in all (half calibrate, half are evaluated).
    pub scenes: usize,
    /// Scene-set seed.
    pub seed: u64,
    /// Real Cornell-format data to evaluate as well.
    pub data: Option<PathBuf>,
    /// Output folder.
    pub out_dir: PathBuf,
    /// How the output names the weights and the data folder: as given on the command line,
    /// and the defaults relative to the current folder ([`shown`]), so that the printed
    /// table holds no absolute path of one machine.
    pub shown: (String, Option<String>),
    /// Input size (square).
    pub size: usize,
    /// Activation precision (`--precision`; the quantize command's default, `auto` within
    /// the all-int8 streamed arena).
    pub precision: crate::precision::PrecisionMode,
}

/// One evaluated data set.
#[derive(Clone, Debug, Serialize)]
pub struct DataRow {
    /// What the data is (generated scenes with their seed and indices, or the real folder).
    pub data: String,
    /// Float and int8 results.
    pub eval: EvalReport,
}

/// Everything the demo computed.
#[derive(Clone, Debug, Serialize)]
pub struct DemoReport {
    /// The quantization report (also written beside the blob).
    pub quantize: QuantizeReport,
    /// Per data set.
    pub rows: Vec<DataRow>,
    /// Stem of the scene drawn in the overlay.
    pub overlay_scene: String,
    /// Seconds spent loading and quantizing.
    pub quantize_s: f64,
    /// Seconds spent evaluating.
    pub eval_s: f64,
    /// Seconds in all.
    pub total_s: f64,
    /// Files written: blob, report, overlay.
    pub files: Vec<String>,
}

/// Runs the demo and writes its files (see the module documentation).
pub fn run(cfg: &DemoConfig) -> Result<DemoReport> {
    let t0 = Instant::now();
    let model = eval::load_float_model(&cfg.weights, None, cfg.size)?;
    let graph = *model.graph();
    let channels = graph.spec().in_channels;
    let blob_path = cfg.out_dir.join("model.egq");
    let qcfg = QuantizeConfig {
        weights: cfg.weights.clone(),
        calib: CalibSource::Synthetic {
            count: cfg.calib_scenes(),
            seed: cfg.seed,
        },
        out: blob_path.clone(),
        arch: None,
        size: cfg.size,
        method: Method::Mse,
        pack: eca_grasp::blob::Packing::Portable,
        precision: cfg.precision,
        arena_budget: None,
        arena_schedule: crate::schedule::Schedule::Streamed,
        weight_rounding: crate::pipeline::WeightRounding::Nearest,
    };
    let (blob, qreport) = pipeline::quantize_loaded(&qcfg, &model)?;
    let quantize_s = t0.elapsed();

    let t1 = Instant::now();
    let mut engine = Int8Engine::new(&blob).context("the blob just built")?;
    // The evaluation scenes: the rest of the set whose prefix calibrated.
    let scenes = synth::scenes(cfg.scenes, cfg.seed);
    let first = cfg.calib_scenes();
    let pb = progress::bar((cfg.scenes - first) as u64, "scenes");
    let mut images = Vec::with_capacity(cfg.scenes - first);
    let mut picture = None;
    for (i, scene) in scenes.iter().enumerate().skip(first) {
        let stem = format!("pcd{i:04}");
        let prep = synth::scene_input(scene, channels, cfg.size)
            .with_context(|| format!("generated scene {stem}"))?;
        let (report, frame) = eval::evaluate_one(&model, Some(&mut engine), &stem, &prep)?;
        if picture.is_none() {
            let frame = frame.context("the int8 engine gave no frame")?;
            picture = Some((stem, scene, prep, frame));
        }
        images.push(report);
        pb.inc(1);
    }
    pb.finish_and_clear();
    let mut rows = vec![DataRow {
        data: format!(
            "synthetic pcd{first:04}-pcd{:04} (seed {})",
            cfg.scenes - 1,
            cfg.seed
        ),
        eval: eval::summarize(images, true),
    }];
    if let Some(dir) = &cfg.data {
        let report = eval::evaluate_dir(&model, Some(&mut engine), dir, cfg.size)
            .with_context(|| format!("real data {}", dir.display()))?;
        rows.push(DataRow {
            data: format!("real {}", cfg.shown.1.as_deref().unwrap_or("?")),
            eval: report,
        });
    }
    let eval_s = t1.elapsed();

    // The overlay: the first evaluation scene's crop with its int8 grasps, heat map beside.
    let (overlay_scene, scene, prep, frame) =
        picture.context("no evaluation scene (need --scenes >= 2)")?;
    let background = if channels == 1 {
        let q = engine.quantize_frame(&prep.input)?;
        overlay::input_picture_of(
            &q,
            engine.model().precision(0),
            graph.input_shape(),
            engine.quant(0),
        )?
    } else {
        overlay::crop_rgb(&scene.rgb, prep.crop_top, prep.crop_left, cfg.size)?
    };
    let quality = frame.dequantized(Head::Pos, engine.quant(graph.outputs()[Head::Pos as usize]));
    let png = overlay::encode_png(&overlay::render(&Overlay {
        background: &background,
        grasps: &frame.grasps,
        quality: Some(&quality),
        scale: OVERLAY_SCALE,
    }))?;

    let report_path = pipeline::report_path(&blob_path);
    let png_path = cfg.out_dir.join("overlay.png");
    let json = serde_json::to_string_pretty(&qreport)?;
    std::fs::create_dir_all(&cfg.out_dir)
        .with_context(|| format!("creating {}", cfg.out_dir.display()))?;
    crate::fsutil::write_all_atomic(&[
        (blob_path.as_path(), blob.as_slice()),
        (report_path.as_path(), json.as_bytes()),
        (png_path.as_path(), png.as_slice()),
    ])?;
    Ok(DemoReport {
        quantize: qreport,
        rows,
        overlay_scene,
        quantize_s: quantize_s.as_secs_f64(),
        eval_s: eval_s.as_secs_f64(),
        total_s: t0.elapsed().as_secs_f64(),
        files: [&blob_path, &report_path, &png_path]
            .iter()
            .map(|p| p.display().to_string())
            .collect(),
    })
}

fn cell(s: &Summary) -> String {
    format!("{}/{} ({:.1}%)", s.correct, s.total, 100.0 * s.accuracy)
}

fn secs(s: f64) -> String {
    format!("{s:.1} s")
}

/// Writes the accuracy / memory / flash table, the timing and the files written (to stdout
/// in the CLI).
pub fn write(w: &mut impl std::io::Write, r: &DemoReport, weights: &str) -> std::io::Result<()> {
    let q = &r.quantize;
    writeln!(w, "model       {} from {weights}", q.spec)?;
    writeln!(
        w,
        "calibration {} generated scenes, method {}",
        q.calibration_images, q.method
    )?;
    // The tensors: the input and one per node.
    let tensors = q.layers.len() + 1;
    let blob = match q.int16_tensors {
        0 => "int8",
        n if n == tensors => "int16",
        _ => "mixed",
    };
    match &q.auto {
        Some(a) => writeln!(
            w,
            "precision   auto: {} of {tensors} tensors int16 (16x8), the {} schedule's arena within {} bytes",
            q.int16_tensors, a.schedule, a.budget
        )?,
        None => writeln!(
            w,
            "precision   {}: {} of {tensors} tensors int16",
            q.precision, q.int16_tensors
        )?,
    }
    writeln!(w)?;
    let width = r.rows.iter().map(|row| row.data.len()).max().unwrap_or(4);
    writeln!(
        w,
        "{:<width$}  {:>16}  {:>16}  {:>9}",
        "data",
        "float top-1",
        format!("{blob} top-1"),
        "agreement"
    )?;
    for row in &r.rows {
        let e = &row.eval;
        writeln!(
            w,
            "{:<width$}  {:>16}  {:>16}  {:>8.1}%",
            row.data,
            cell(&e.float),
            e.int8.as_ref().map(cell).unwrap_or_default(),
            100.0 * e.agreement.unwrap_or(0.0)
        )?;
    }
    writeln!(w)?;
    writeln!(w, "flash       blob {} bytes", q.blob_bytes)?;
    writeln!(
        w,
        "ram         arena {} bytes planned, tensor schedule (keep-all {} bytes, {:.1}x less)",
        q.arena_bytes,
        q.keep_all_bytes,
        q.keep_all_bytes as f64 / q.arena_bytes.max(1) as f64
    )?;
    match q.streamed_arena_bytes {
        Some(b) => writeln!(
            w,
            "            arena {b} bytes planned, streamed schedule (the input frame apart)"
        )?,
        None => writeln!(w, "            no streamed plan for this graph")?,
    }
    writeln!(w, "compute     {:.3} GMAC per frame", q.macs as f64 / 1e9)?;
    let frames: usize = r.rows.iter().map(|row| row.eval.images.len()).sum();
    writeln!(
        w,
        "time        quantize {} | evaluate {} ({frames} images, float + {blob}) | total {}",
        secs(r.quantize_s),
        secs(r.eval_s),
        secs(r.total_s)
    )?;
    writeln!(w, "overlay     {blob} grasps on {}", r.overlay_scene)?;
    for f in &r.files {
        writeln!(w, "wrote {f}")?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_paths_are_shown_relative_to_the_current_folder() {
        let cwd = std::env::current_dir().unwrap();
        assert_eq!(shown(&cwd.join("models").join("x.st")), "models/x.st");
        let sibling = cwd.parent().unwrap().join("shared").join("cornell");
        assert_eq!(shown(&sibling), "../shared/cornell");
        assert_eq!(shown(Path::new("rel/dir")), "rel/dir");
        assert_eq!(shown(&cwd), ".");
    }

    #[test]
    fn the_default_weights_are_the_shipped_file() {
        let p = Path::new(DEFAULT_WEIGHTS);
        assert!(p.is_file(), "{} missing", p.display());
        assert_eq!(
            p.file_name().and_then(|n| n.to_str()),
            Some("eca-graspnet-c16.safetensors")
        );
    }
}
