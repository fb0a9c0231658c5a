//! The int8 runtime against the float reference without external data: both architectures
//! at small sizes (C = 8, 64 x 64 and 96 x 96) with seeded random weights whose BatchNorm
//! statistics are set from forward passes over generated scenes (so every layer sees the
//! activation ranges a trained network's would) and whose width head is scaled to a trained
//! model's range. Each model is quantized by the `quantize` command's own code path
//! (`pipeline::quantize_model`, percentile 99.99) calibrated on generated scenes, then
//! compared with the float model on other, held-out generated scenes: the SQNR of every
//! stored tensor and of the four output maps, and the top-1 grasps.
//!
//! Run with `--nocapture` to see the measured figures. Everything is deterministic (seeded
//! weights and scenes).

use std::time::Instant;

use eca_grasp::graph::{Arch, Head};
use eca_grasp_tests::{compare_int8, synthetic_model};
use quantize_tool::calibrate::Method;
use quantize_tool::pipeline::quantize_model;

/// Channel size C of the test models (the smallest).
const C: usize = 8;
/// Weights and scene seed.
const SEED: u64 = 1;
/// Scenes that set the BatchNorm statistics (the first calibration scenes), calibration scenes
/// and held-out evaluation scenes.
const SCENES: (usize, usize, usize) = (4, 32, 32);
/// The `quantize` command's default calibration.
const METHOD: Method = Method::Percentile(99.99);

// Bounds. Measured over seeds 1-3, both architectures, both sizes (12 models, 32 held-out
// scenes each) when the test was written; the test runs seed 1, so the figures it prints
// repeat exactly on one machine, and the margins cover float summation order on other CPUs
// and a different seed.

/// Every stored tensor's SQNR (dB) on the held-out scenes, the first layer and the heads
/// excepted. Random weights have none of a trained network's redundancy, so each layer's
/// rounding adds fully to the next layer's noise: SQNR falls about 1 dB per layer through
/// the residual blocks. Measured lowest 14.2-21.7 dB (at `res4.bn2` / `res5.bn2` / `eca4` /
/// `conv6`).
const MIN_LAYER_SQNR_DB: f64 = 12.0;
/// The first convolution (`bn1`): only the input's and one layer's rounding. Measured
/// 26.7-38.8 dB (26.7 where a held-out scene's input exceeds the calibrated range).
const MIN_FIRST_LAYER_SQNR_DB: f64 = 24.0;
/// The four output maps. Measured lowest 13.6-26.0 dB (13.6: GR-ConvNet3 at 64 x 64, whose
/// 2 x 2 heads follow a 9 x 9 transposed convolution without BatchNorm).
const MIN_HEAD_SQNR_DB: f64 = 11.0;
/// Fraction of held-out scenes whose int8 and float top-1 results agree (both without a
/// grasp above the 0.2 threshold, or the int8 grasp correct against the float grasp's
/// rectangle). A random network's quality map has many local maxima of similar height,
/// unlike a trained one's single peak on the object, so int8 noise sometimes swaps the top
/// two. Measured 0.875-1.0 (28-32 of 32 scenes); 0.80 allows two more misses.
const MIN_AGREEMENT: f64 = 0.80;
/// The same, counted only over scenes where the float model found a grasp, when there are at
/// least [`MIN_FOUND`] of them (at 64 x 64 the decoder's 20-pixel border leaves a 24 x 24 area
/// for peaks, and few scenes have one). Measured 0.78-1.0.
const MIN_AGREEMENT_FOUND: f64 = 0.70;
/// See [`MIN_AGREEMENT_FOUND`].
const MIN_FOUND: usize = 10;

fn check(arch: Arch, size: usize) {
    let name = format!("{arch} C={C} {size}x{size}");
    let t0 = Instant::now();
    let m = synthetic_model(arch, C, size, SEED, SCENES).expect("synthetic model");
    let (blob, layers) =
        quantize_model(&m.model, &m.calib, METHOD, "int8_synthetic test").expect("quantize");
    let cmp = compare_int8(&m.model, &blob, &m.eval).expect("compare int8 with float");
    let g = *m.model.graph();
    eprintln!(
        "{name}: top-1 agreement {:.3} ({}/{}), over scenes with a float grasp {}/{}; \
         {:.1} s",
        cmp.agreement(),
        cmp.agree,
        cmp.images,
        cmp.agree_found,
        cmp.float_found,
        t0.elapsed().as_secs_f64()
    );
    eprintln!("{name}: SQNR (dB), calibration scenes / held-out scenes:");
    for l in &layers {
        eprintln!(
            "  {:>2} {:<12} {:>6.2} {:>6.2}",
            l.node,
            l.label,
            l.sqnr_db,
            cmp.db(l.node + 1)
        );
    }
    let heads = g.outputs();
    for (i, n) in g.nodes().iter().enumerate() {
        let t = i + 1;
        let db = cmp.db(t);
        let floor = if heads.contains(&t) {
            MIN_HEAD_SQNR_DB
        } else if i == 0 {
            MIN_FIRST_LAYER_SQNR_DB
        } else {
            MIN_LAYER_SQNR_DB
        };
        assert!(
            db >= floor,
            "{name}: {} SQNR {db:.2} dB < {floor} dB on held-out scenes",
            n.label
        );
    }
    for h in Head::ALL {
        let db = cmp.db(heads[h as usize]);
        assert!(db.is_finite(), "{name}: {} SQNR {db}", h.name());
    }
    let a = cmp.agreement();
    assert!(
        a >= MIN_AGREEMENT,
        "{name}: top-1 agreement {a:.3} < {MIN_AGREEMENT}"
    );
    if cmp.float_found >= MIN_FOUND {
        let af = cmp.agree_found as f64 / cmp.float_found as f64;
        assert!(
            af >= MIN_AGREEMENT_FOUND,
            "{name}: top-1 agreement over scenes with a grasp {af:.3} < {MIN_AGREEMENT_FOUND}"
        );
    }
}

#[test]
fn eca_graspnet_64_int8_tracks_float() {
    check(Arch::EcaGraspNet, 64);
}

#[test]
fn grconvnet3_64_int8_tracks_float() {
    check(Arch::GrConvNet3, 64);
}

#[test]
fn eca_graspnet_96_int8_tracks_float() {
    check(Arch::EcaGraspNet, 96);
}

#[test]
fn grconvnet3_96_int8_tracks_float() {
    check(Arch::GrConvNet3, 96);
}
