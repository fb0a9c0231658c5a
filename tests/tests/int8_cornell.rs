//! The int8 runtime against the float reference on the 50 real Cornell images of
//! `../shared/cornell`: the published GR-ConvNet3 (RGB-D, C = 16) and, when the repository
//! ships it, the project's own ECA-GraspNet C = 16. Each model is quantized exactly as the
//! `quantize` command does it (`pipeline::quantize_model`, percentile 99.99, calibrated on
//! the 50 images), then both engines are scored with the rectangle metric (top-1 grasp).
//!
//! Run with `--nocapture` to see the measured figures.

use std::path::Path;
use std::time::Instant;

use eca_grasp::graph::Head;
use eca_grasp_tests::{compare_int8, shared_dir, workspace_root, Comparison};
use quantize_tool::calibrate::Method;
use quantize_tool::cornell::{self, Prepared};
use quantize_tool::eval::load_float_model;
use quantize_tool::pipeline::{quantize_model, LayerReport};

/// The `quantize` command's default calibration.
const METHOD: Method = Method::Percentile(99.99);
/// The published model, in `../shared`.
const GRCONVNET: &str = "models/grconvnet3_cornell_rgbd_ch16.safetensors";
/// The project's own ECA-GraspNet C = 16, in the repository (trained by `training/`).
const ECA_C16: &str = "models/eca-graspnet-c16.safetensors";
/// GR-ConvNet3's float accuracy on the 50 images (`golden/grconvnet3-ch16/golden.json`: the
/// original PyTorch code's result, reproduced image by image by `golden_decode`).
const GRCONVNET_FLOAT_CORRECT: usize = 41;
/// int8 may lose at most one image against float (the acceptance bound). Measured
/// with percentile 99.99: see the printed figures.
const MAX_IMAGES_LOST: usize = 1;
/// Fraction of images whose int8 top-1 grasp matches the float top-1 grasp (rectangle
/// metric: angle within 30 degrees, IoU > 0.25). The bound; measured 0.94 when the
/// test was written.
const MIN_AGREEMENT: f64 = 0.90;
/// Every stored tensor's SQNR (int8 dequantized vs float, over the 50 images). Measured on
/// GR-ConvNet3 when the test was written: lowest 25.8 dB (the heads, after nine 3 x 3 / 9 x 9
/// layers of rounding); 20 dB is what per-tensor int8 activations with per-channel weights
/// reliably give on a trained network of this depth and catches a wrong scale, zero point or
/// rounding (which cost 10 dB and more).
const MIN_LAYER_SQNR_DB: f64 = 20.0;
/// The four output maps, which decoding reads (same measurement).
const MIN_HEAD_SQNR_DB: f64 = 20.0;

fn load_prepared(shared: &Path, channels: usize) -> Vec<Prepared> {
    let samples = cornell::discover(&shared.join("cornell")).expect("discover Cornell samples");
    assert_eq!(samples.len(), 50, "../shared/cornell holds the 50 images");
    samples
        .iter()
        .map(|s| cornell::load_input(s, channels, 224).expect("load a Cornell sample"))
        .collect()
}

/// Quantizes and compares; prints and returns the figures.
fn quantize_and_compare(
    name: &str,
    weights: &Path,
    shared: &Path,
) -> (Vec<LayerReport>, Comparison) {
    let t0 = Instant::now();
    let model = load_float_model(weights, None, 224).expect("load the model");
    let prepared = load_prepared(shared, model.graph().spec().in_channels);
    let inputs: Vec<_> = prepared.iter().map(|p| p.input.clone()).collect();
    let (blob, layers) =
        quantize_model(&model, &inputs, METHOD, "int8_cornell test").expect("quantize");
    let t_quant = t0.elapsed();
    let cmp = compare_int8(&model, &blob, &prepared).expect("compare int8 with float");
    eprintln!(
        "{name}: float {}/{} correct, int8 {}/{} correct, top-1 agreement {:.3} ({}/{}); \
         quantize {:.1} s, compare {:.1} s",
        cmp.float_correct,
        cmp.images,
        cmp.int8_correct,
        cmp.images,
        cmp.agreement(),
        cmp.agree,
        cmp.images,
        t_quant.as_secs_f64(),
        (t0.elapsed() - t_quant).as_secs_f64()
    );
    eprintln!("{name}: per-layer SQNR (dB) over the 50 calibration images:");
    for l in &layers {
        eprintln!("  {:>2} {:<12} {:>6.2}", l.node, l.label, l.sqnr_db);
    }
    (layers, cmp)
}

fn check(name: &str, layers: &[LayerReport], cmp: &Comparison, float_correct: usize) {
    assert_eq!(
        cmp.float_correct, float_correct,
        "{name}: float accuracy {} != {float_correct}",
        cmp.float_correct
    );
    let min_int8 = float_correct.saturating_sub(MAX_IMAGES_LOST);
    assert!(
        cmp.int8_correct >= min_int8,
        "{name}: int8 correct {} < {min_int8} (float {float_correct} - {MAX_IMAGES_LOST})",
        cmp.int8_correct
    );
    let a = cmp.agreement();
    assert!(
        a >= MIN_AGREEMENT,
        "{name}: top-1 agreement {a:.3} < {MIN_AGREEMENT}"
    );
    let heads: Vec<&str> = Head::ALL.iter().map(|h| h.name()).collect();
    for l in layers {
        let floor = if heads.contains(&l.label.as_str()) {
            MIN_HEAD_SQNR_DB
        } else {
            MIN_LAYER_SQNR_DB
        };
        assert!(
            l.sqnr_db >= floor,
            "{name}: {} SQNR {:.2} dB < {floor} dB",
            l.label,
            l.sqnr_db
        );
    }
}

#[test]
fn grconvnet3_cornell_int8_matches_float() {
    let Some(shared) = shared_dir("int8_cornell") else {
        return;
    };
    let (layers, cmp) = quantize_and_compare("grconvnet3-ch16", &shared.join(GRCONVNET), &shared);
    check("grconvnet3-ch16", &layers, &cmp, GRCONVNET_FLOAT_CORRECT);
}

#[test]
fn eca_graspnet_c16_cornell_int8_matches_float() {
    let Some(shared) = shared_dir("int8_cornell") else {
        return;
    };
    let weights = workspace_root().join(ECA_C16);
    if !weights.is_file() {
        eprintln!(
            "NOT RUN: eca_graspnet_c16_cornell_int8_matches_float: {} is absent (trained by training/)",
            weights.display()
        );
        return;
    }
    let (layers, cmp) = quantize_and_compare("eca-graspnet-c16", &weights, &shared);
    // The project's model has no published float figure: int8 is held to its float result.
    check("eca-graspnet-c16", &layers, &cmp, cmp.float_correct);
}
