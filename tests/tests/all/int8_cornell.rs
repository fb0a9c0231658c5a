//! The int8 runtime against the float reference on the 50 real Cornell images of
//! `../shared/cornell`: the published GR-ConvNet3 (RGB-D, C = 16) and, when the repository
//! ships it, the project's own ECA-GraspNet C = 16. Each model is quantized exactly as the
//! `quantize` command does it (`pipeline::quantize_model`, the default MSE calibration on
//! the 50 images; GR-ConvNet3 also with min-max and percentile 99.99), then both engines are
//! scored with the rectangle metric (top-1 grasp). Every count is the README accuracy
//! table's figure.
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

/// The `quantize` command's default calibration (`cli.rs` checks it parses to this).
const METHOD: Method = quantize_tool::calibrate::DEFAULT_METHOD;
/// The published model, in `../shared`.
const GRCONVNET: &str = "models/grconvnet3_cornell_rgbd_ch16.safetensors";
/// The project's own ECA-GraspNet C = 16, in the repository (trained by `training/`).
const ECA_C16: &str = "models/eca-graspnet-c16.safetensors";
/// GR-ConvNet3's float accuracy on the 50 images (`golden/grconvnet3-ch16/golden.json`: the
/// original PyTorch code's result, which the float reference reproduces image by image).
const GRCONVNET_FLOAT_CORRECT: usize = 41;
/// GR-ConvNet3's int8 figure (MSE calibration on the 50 images) as the README's accuracy
/// table states it.
const GRCONVNET_INT8_CORRECT: usize = 41;
/// The shipped ECA-GraspNet C = 16's figures on the 50 images as its model card
/// (`models/README.md`) and the README state them: float 43/50, int8 43/50.
const ECA_C16_FLOAT_CORRECT: usize = 43;
/// See [`ECA_C16_FLOAT_CORRECT`].
const ECA_C16_INT8_CORRECT: usize = 43;
/// Images of 50 whose int8 top-1 grasp matches the float one, as the README's accuracy
/// table states it (96% for both models with the default calibration).
const GRCONVNET_INT8_AGREE: usize = 48;
/// See [`GRCONVNET_INT8_AGREE`].
const ECA_C16_INT8_AGREE: usize = 48;
/// GR-ConvNet3 with the other two calibrations (README: min-max 41/50 and 96%, percentile
/// 99.99 39/50 and 94%): (method, int8 correct, agreeing images).
const GRCONVNET_OTHER_METHODS: [(Method, usize, usize); 2] = [
    (Method::MinMax, 41, 48),
    (Method::Percentile(99.99), 39, 47),
];
/// int8 may lose at most one image against float (the acceptance bound).
const MAX_IMAGES_LOST: usize = 1;
/// Fraction of images whose int8 top-1 grasp matches the float top-1 grasp (rectangle
/// metric: angle within 30 degrees, IoU > 0.25), the bound.
const MIN_AGREEMENT: f64 = 0.90;

/// SQNR floors (dB) of one model over the 50 calibration images: every stored tensor but
/// the heads, and the four output maps (which decoding reads).
struct Floors {
    layer: f64,
    head: f64,
}

/// GR-ConvNet3. Measured with percentile 99.99 when the test was written: lowest layer 10.1 dB
/// (bn4; res4, res5 and bn4 are 10-16 dB: their channels are heavy-tailed, maxima about 50
/// against means about 0.1, and the 99.99th percentile clips them), lowest head 24.3 dB
/// (sin_output). With min-max or MSE calibration the lowest layer is 16-18 dB and the lowest
/// head 22-24 dB. The floors leave 2-4 dB of margin below the lowest measured values.
const GRCONVNET_FLOORS: Floors = Floors {
    layer: 8.0,
    head: 20.0,
};

/// The project's ECA-GraspNet C = 16 as shipped (epoch 97, float 43/50; see
/// `models/README.md`), with the default (MSE) calibration: lowest layer 23.4 dB (res4.bn2;
/// every other stored tensor 24-44 dB), lowest head 16.4 dB (sin_output; width_output 18.4,
/// pos_output 25.8, cos_output 38.5). Early checkpoints measured 24.2 dB and 12.7 dB (with
/// percentile calibration). The floors leave 3.4 dB of margin; retraining changes these
/// figures: re-measure and update the floors with the model.
const ECA_C16_FLOORS: Floors = Floors {
    layer: 20.0,
    head: 13.0,
};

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
    method: Method,
) -> (Vec<LayerReport>, Comparison) {
    let t0 = Instant::now();
    let model = load_float_model(weights, None, 224).expect("load the model");
    let prepared = load_prepared(shared, model.graph().spec().in_channels);
    let inputs: Vec<_> = prepared.iter().map(|p| p.input.clone()).collect();
    let (blob, layers) =
        quantize_model(&model, &inputs, method, "int8_cornell test").expect("quantize");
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

fn check(
    name: &str,
    layers: &[LayerReport],
    cmp: &Comparison,
    float_correct: usize,
    int8_correct: usize,
    int8_agree: usize,
    floors: &Floors,
) {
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
    assert_eq!(
        cmp.int8_correct, int8_correct,
        "{name}: int8 accuracy {} != the stated {int8_correct}",
        cmp.int8_correct
    );
    let a = cmp.agreement();
    assert!(
        a >= MIN_AGREEMENT,
        "{name}: top-1 agreement {a:.3} < {MIN_AGREEMENT}"
    );
    assert_eq!(
        (cmp.agree, cmp.images),
        (int8_agree, 50),
        "{name}: top-1 agreement differs from the README's figure"
    );
    assert_eq!(
        cmp.decoder_checked, 50,
        "{name}: every image's grasps checked against the whole-map decoder"
    );
    let heads: Vec<&str> = Head::ALL.iter().map(|h| h.name()).collect();
    for l in layers {
        let floor = if heads.contains(&l.label.as_str()) {
            floors.head
        } else {
            floors.layer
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
#[ignore = "heavy: the 50 real images through float and int8 (minutes); CI runs it: cargo test -p eca-grasp-tests --test all -- --ignored int8_cornell::"]
fn grconvnet3_cornell_int8_matches_float() {
    let Some(shared) = shared_dir("int8_cornell") else {
        return;
    };
    let (layers, cmp) =
        quantize_and_compare("grconvnet3-ch16", &shared.join(GRCONVNET), &shared, METHOD);
    check(
        "grconvnet3-ch16",
        &layers,
        &cmp,
        GRCONVNET_FLOAT_CORRECT,
        GRCONVNET_INT8_CORRECT,
        GRCONVNET_INT8_AGREE,
        &GRCONVNET_FLOORS,
    );
}

/// The README's min-max and percentile rows for GR-ConvNet3 (accuracy and agreement; the
/// SQNR floors are the default calibration's business).
#[test]
#[ignore = "heavy: the 50 real images through float and int8, twice (minutes); CI runs it: cargo test -p eca-grasp-tests --test all -- --ignored int8_cornell::"]
fn grconvnet3_cornell_other_calibrations_as_stated() {
    let Some(shared) = shared_dir("int8_cornell") else {
        return;
    };
    for (method, int8_correct, agree) in GRCONVNET_OTHER_METHODS {
        let name = format!("grconvnet3-ch16 {method:?}");
        let (_, cmp) = quantize_and_compare(&name, &shared.join(GRCONVNET), &shared, method);
        assert_eq!(cmp.float_correct, GRCONVNET_FLOAT_CORRECT, "{name}");
        assert_eq!(
            (cmp.int8_correct, cmp.agree, cmp.images),
            (int8_correct, agree, 50),
            "{name}: int8 correct and agreeing images differ from the README's row"
        );
    }
}

#[test]
#[ignore = "heavy: the 50 real images through float and int8 (minutes); CI runs it: cargo test -p eca-grasp-tests --test all -- --ignored int8_cornell::"]
fn eca_graspnet_c16_cornell_int8_matches_float() {
    // The weights are committed in models/: their absence is a broken checkout, a failure
    // (only the ../shared data, which is not in the repository, may be absent: NOT RUN).
    let weights = workspace_root().join(ECA_C16);
    assert!(
        weights.is_file(),
        "eca_graspnet_c16_cornell_int8_matches_float: {} is missing; it is committed in the \
         repository (models/README.md), so the checkout is incomplete",
        weights.display()
    );
    let Some(shared) = shared_dir("int8_cornell") else {
        return;
    };
    let (layers, cmp) = quantize_and_compare("eca-graspnet-c16", &weights, &shared, METHOD);
    check(
        "eca-graspnet-c16",
        &layers,
        &cmp,
        ECA_C16_FLOAT_CORRECT,
        ECA_C16_INT8_CORRECT,
        ECA_C16_INT8_AGREE,
        &ECA_C16_FLOORS,
    );
}

/// Generated scenes the published model is scored on (seed, count).
const GENERATED: (u64, usize) = (77, 24);
/// The published GR-ConvNet3, trained on Cornell only, finds correct grasps on generated
/// scenes it has never seen: evidence that they look like Cornell captures to a grasp network
/// (objects, table, depth ranges, annotation sizes). Measured 12 of the first 24 (26 of 50) when
/// the test was written, against 41 of 50 on the real images.
const MIN_GENERATED_CORRECT: usize = 8;

#[test]
fn grconvnet3_finds_grasps_on_generated_scenes() {
    let Some(shared) = shared_dir("int8_cornell") else {
        return;
    };
    let model = load_float_model(&shared.join(GRCONVNET), None, 224).expect("load the model");
    let (seed, count) = GENERATED;
    let mut correct = 0;
    for scene in quantize_tool::synth::scenes(count, seed) {
        let p = quantize_tool::synth::scene_input(&scene, 4, 224).expect("scene input");
        let out = model.forward(&p.input).expect("float forward");
        let grasps = quantize_tool::eval::decode_float(&out).expect("decode");
        correct += quantize_tool::eval::outcome(&grasps, &p.gt).success as usize;
    }
    eprintln!("grconvnet3-ch16 (float) on {count} generated scenes: {correct} correct");
    assert!(
        correct >= MIN_GENERATED_CORRECT,
        "grconvnet3 on generated scenes: {correct} correct < {MIN_GENERATED_CORRECT} of {count}"
    );
}
