//! GG-CNN and GG-CNN2 (the published depth-only Cornell models, `../shared/models/`) against
//! the original PyTorch code's outputs in `../shared/golden/ggcnn{,2}/`: the pre-processed
//! inputs (depth only, 300 x 300 crop, `clip(d - mean, -1, 1)`), the raw output maps, the
//! smoothed maps, and over all 50 images the decoded top-1 grasps and success flags of
//! `quantize eval` (32/50 and 22/50); then int8, calibrated on the 50 images as the `quantize`
//! command does it, against float (at most one image lost, top-1 agreement at least 90%).
//!
//! Run with `--nocapture` to see the measured figures.

use std::path::Path;

use eca_grasp::float_ref::Tensor;
use eca_grasp::graph::{Arch, Head, NetSpec};
use eca_grasp::grasp::{gaussian_filter, Precision};
use eca_grasp_tests::{compare_int8, max_abs, read_npy_f32, rel_l2, shared_dir};
use quantize_tool::cornell;
use quantize_tool::eval::{self, load_float_model, EvalConfig};
use quantize_tool::pipeline::quantize_model;

/// The bound of GR-ConvNet3's golden test (`golden_float.rs`).
const GOLDEN_REL_L2: f64 = 1e-4;
/// Input size of both published models.
const SIZE: usize = 300;
/// Images with stored maps.
const STEMS: [&str; 2] = ["pcd0100", "pcd0101"];
/// Angle, length and width of a top grasp against `golden.json` (float32 values of order 1
/// and 100; the maps agree to ~1e-6 relative).
const GRASP_TOL: f64 = 1e-3;

/// One of the two networks, with the figures its golden files state.
struct Net {
    name: &'static str,
    arch: Arch,
    channels: usize,
    weights: &'static str,
    golden: &'static str,
    /// Correct images of 50 in `golden.json` (DESIGN 8: 32 and 22).
    float_correct: usize,
    /// The int8 figure the README's table states (default MSE calibration on the 50 images).
    int8_correct: usize,
    /// Images (of 50) whose int8 top-1 grasp matches the float top-1 grasp, as the README's
    /// accuracy table states it (94% and 92%).
    int8_agree: usize,
}

const GGCNN: Net = Net {
    name: "ggcnn",
    arch: Arch::GgCnn,
    channels: 32,
    weights: "models/ggcnn_cornell_depth.safetensors",
    golden: "golden/ggcnn",
    float_correct: 32,
    int8_correct: 33,
    int8_agree: 47,
};

const GGCNN2: Net = Net {
    name: "ggcnn2",
    arch: Arch::GgCnn2,
    channels: 16,
    weights: "models/ggcnn2_cornell_depth.safetensors",
    golden: "golden/ggcnn2",
    float_correct: 22,
    int8_correct: 22,
    int8_agree: 46,
};

/// int8 may lose at most one image against float (the bound).
const MAX_IMAGES_LOST: usize = 1;
/// Least int8 / float top-1 agreement (the bound).
const MIN_AGREEMENT: f64 = 0.90;

fn golden_json(shared: &Path, net: &Net) -> serde_json::Value {
    let text =
        std::fs::read_to_string(shared.join(net.golden).join("golden.json")).expect("golden.json");
    serde_json::from_str(&text).expect("golden.json parses")
}

fn npy(shared: &Path, net: &Net, name: &str, shape: &[usize]) -> Vec<f32> {
    let (s, data) = read_npy_f32(&shared.join(net.golden).join(name)).expect(name);
    assert_eq!(s, shape, "{} {name} shape", net.name);
    data
}

fn head_file(h: Head) -> &'static str {
    match h {
        Head::Pos => "pos",
        Head::Cos => "cos",
        Head::Sin => "sin",
        Head::Width => "width",
    }
}

#[test]
fn architectures_inferred_from_the_published_state_dicts() {
    let Some(shared) = shared_dir("golden_ggcnn") else {
        return;
    };
    for net in [GGCNN, GGCNN2] {
        let model = load_float_model(&shared.join(net.weights), None, SIZE).expect("load");
        let g = model.graph();
        assert_eq!(
            g.spec(),
            NetSpec::new(net.arch, 1, net.channels, SIZE, SIZE),
            "{}",
            net.name
        );
        let v = golden_json(&shared, &net);
        assert_eq!(v["arch"].as_str(), Some(net.name));
        assert_eq!(v["input_size"].as_u64(), Some(SIZE as u64));
    }
}

/// The tool's pre-processing (the crate's `preprocess`, depth channel only, crop centred on
/// the ground truth) gives PyTorch's inputs and the golden crop offsets.
#[test]
fn preprocessed_inputs_match_golden() {
    let Some(shared) = shared_dir("golden_ggcnn") else {
        return;
    };
    let samples = cornell::discover(&shared.join("cornell")).expect("discover");
    for net in [GGCNN, GGCNN2] {
        let v = golden_json(&shared, &net);
        let images = v["images"].as_array().expect("images");
        // Every image's crop offsets.
        assert_eq!(images.len(), samples.len());
        for (img, s) in images.iter().zip(&samples) {
            let p = cornell::load_input(s, 1, SIZE).expect("load");
            assert_eq!(
                (p.crop_top as u64, p.crop_left as u64),
                (
                    img["crop_top"].as_u64().unwrap(),
                    img["crop_left"].as_u64().unwrap()
                ),
                "{} {} crop",
                net.name,
                img["stem"]
            );
        }
        for stem in STEMS {
            let s = samples.iter().find(|s| s.stem == stem).expect("sample");
            let p = cornell::load_input(s, 1, SIZE).expect("load");
            let want = npy(
                &shared,
                &net,
                &format!("{stem}_input.npy"),
                &[1, SIZE, SIZE],
            );
            let e = rel_l2(&p.input.data, &want);
            let d = max_abs(&p.input.data, &want);
            let exact = p
                .input
                .data
                .iter()
                .zip(&want)
                .filter(|(a, b)| a.to_bits() == b.to_bits())
                .count();
            eprintln!(
                "{} {stem} input: rel L2 {e:.3e}, max abs {d:.3e}, bit-equal {exact}/{}",
                net.name,
                want.len()
            );
            assert!(
                e <= GOLDEN_REL_L2,
                "{} {stem} input: rel L2 {e:.3e}",
                net.name
            );
        }
    }
}

/// The three smoothed maps the decoder uses, over the whole map.
fn smoothed(pos: &[f32], cos: &[f32], sin: &[f32], width: &[f32]) -> [Vec<f32>; 3] {
    let ang: Vec<f32> = cos
        .iter()
        .zip(sin)
        .map(|(&c, &s)| (f64::atan2(s as f64, c as f64) as f32) / 2.0)
        .collect();
    let wpx: Vec<f32> = width.iter().map(|&v| v * 150.0).collect();
    let mut tmp = vec![0f32; SIZE * SIZE];
    let mut run = |input: &[f32], sigma: f64| {
        let mut out = vec![0f32; SIZE * SIZE];
        gaussian_filter(
            input,
            SIZE,
            SIZE,
            sigma,
            4.0,
            Precision::F64,
            &mut out,
            &mut tmp,
        )
        .unwrap();
        out
    };
    [run(pos, 2.0), run(&ang, 2.0), run(&wpx, 1.0)]
}

/// The float reference on the golden inputs: raw output maps, and the smoothed maps of our
/// outputs, against PyTorch's.
#[test]
fn outputs_and_filtered_maps_match_golden() {
    let Some(shared) = shared_dir("golden_ggcnn") else {
        return;
    };
    for net in [GGCNN, GGCNN2] {
        let model = load_float_model(&shared.join(net.weights), None, SIZE).expect("load");
        let g = *model.graph();
        let mut worst = 0f64;
        for stem in STEMS {
            let x = npy(
                &shared,
                &net,
                &format!("{stem}_input.npy"),
                &[1, SIZE, SIZE],
            );
            let x = Tensor::new(g.input_shape(), x).unwrap();
            let out = model.forward(&x).expect("forward");
            for head in Head::ALL {
                let name = head_file(head);
                let want = npy(
                    &shared,
                    &net,
                    &format!("{stem}_out_{name}.npy"),
                    &[SIZE, SIZE],
                );
                let got = &out.get(head).data;
                let e = rel_l2(got, &want);
                eprintln!(
                    "{} {stem} out {name:>5}: rel L2 {e:.3e}, max abs {:.3e}",
                    net.name,
                    max_abs(got, &want)
                );
                assert!(
                    e <= GOLDEN_REL_L2,
                    "{} {stem} {name}: rel L2 {e:.3e}",
                    net.name
                );
                worst = worst.max(e);
            }
            let maps = smoothed(&out.pos.data, &out.cos.data, &out.sin.data, &out.width.data);
            for (k, name) in ["q", "angle", "width"].iter().enumerate() {
                let want = npy(
                    &shared,
                    &net,
                    &format!("{stem}_{name}_filtered.npy"),
                    &[SIZE, SIZE],
                );
                let e = rel_l2(&maps[k], &want);
                eprintln!(
                    "{} {stem} {name:>5} filtered: rel L2 {e:.3e}, max abs {:.3e}",
                    net.name,
                    max_abs(&maps[k], &want)
                );
                assert!(
                    e <= GOLDEN_REL_L2,
                    "{} {stem} {name} filtered: rel L2 {e:.3e}",
                    net.name
                );
                worst = worst.max(e);
            }
        }
        eprintln!(
            "{}: worst rel L2 {worst:.3e} (limit {GOLDEN_REL_L2:.0e})",
            net.name
        );
    }
}

/// `quantize eval` (float) over the 50 images: the same success flag, top-1 grasp (centre,
/// angle, length, width) or none, image by image, as `golden.json`, and its total.
#[test]
#[ignore = "heavy: the 50 real images through float and int8 (minutes); CI runs it: cargo test -p eca-grasp-tests --test all -- --ignored golden_ggcnn::"]
fn float_eval_matches_golden_image_by_image() {
    let Some(shared) = shared_dir("golden_ggcnn") else {
        return;
    };
    for net in [GGCNN, GGCNN2] {
        let cfg = EvalConfig {
            weights: shared.join(net.weights),
            blob: None,
            data: shared.join("cornell"),
            json: None,
            arch: None,
            size: SIZE,
            schedule: None,
        };
        let report = eval::run(&cfg).expect("eval runs");
        let v = golden_json(&shared, &net);
        let gimages = v["images"].as_array().expect("images");
        assert_eq!(report.images.len(), gimages.len(), "image count");
        let mut mismatches = Vec::new();
        for (ours, g) in report.images.iter().zip(gimages) {
            assert_eq!(ours.stem, g["stem"].as_str().unwrap(), "image order");
            let g_success = g["success"].as_bool().unwrap();
            let g_top = g["grasps"].as_array().unwrap().first();
            let ours_top = ours.float.grasps.first();
            let same = match (g_top, ours_top) {
                (None, None) => true,
                (Some(a), Some(b)) => {
                    let near = |k: &str, v: f64| (a[k].as_f64().unwrap() - v).abs() < GRASP_TOL;
                    a["row"].as_i64() == Some(b.row)
                        && a["col"].as_i64() == Some(b.col)
                        && near("angle", b.angle)
                        && near("length", b.length)
                        && near("width", b.width)
                }
                _ => false,
            };
            if g_success != ours.float.success || !same {
                mismatches.push(format!(
                    "{}: success {} vs golden {}, grasp {:?} vs golden {:?}",
                    ours.stem, ours.float.success, g_success, ours_top, g_top
                ));
            }
        }
        eprintln!(
            "{} float eval: {}/{}",
            net.name, report.float.correct, report.float.total
        );
        assert!(
            mismatches.is_empty(),
            "{} mismatches:\n{}",
            net.name,
            mismatches.join("\n")
        );
        assert_eq!(report.float.correct, net.float_correct, "{}", net.name);
        assert_eq!(
            v["correct"].as_u64(),
            Some(net.float_correct as u64),
            "{}: golden.json's total",
            net.name
        );
    }
}

/// int8 (the `quantize` command's default calibration on the 50 images) against float.
#[test]
#[ignore = "heavy: the 50 real images through float and int8 (minutes); CI runs it: cargo test -p eca-grasp-tests --test all -- --ignored golden_ggcnn::"]
fn int8_matches_float_on_cornell() {
    let Some(shared) = shared_dir("golden_ggcnn") else {
        return;
    };
    let samples = cornell::discover(&shared.join("cornell")).expect("discover");
    let prepared: Vec<_> = samples
        .iter()
        .map(|s| cornell::load_input(s, 1, SIZE).expect("load"))
        .collect();
    let inputs: Vec<_> = prepared.iter().map(|p| p.input.clone()).collect();
    for net in [GGCNN, GGCNN2] {
        let model = load_float_model(&shared.join(net.weights), None, SIZE).expect("load");
        let method = quantize_tool::calibrate::DEFAULT_METHOD;
        let (blob, layers) = quantize_model(&model, &inputs, method, "golden_ggcnn").unwrap();
        let cmp = compare_int8(&model, &blob, &prepared).expect("compare");
        eprintln!(
            "{}: float {}/{}, int8 {}/{}, top-1 agreement {:.3}; lowest SQNR {:.2} dB",
            net.name,
            cmp.float_correct,
            cmp.images,
            cmp.int8_correct,
            cmp.images,
            cmp.agreement(),
            layers
                .iter()
                .map(|l| l.sqnr_db)
                .fold(f64::INFINITY, f64::min)
        );
        assert_eq!(cmp.float_correct, net.float_correct, "{}", net.name);
        assert!(
            cmp.int8_correct + MAX_IMAGES_LOST >= net.float_correct,
            "{}: int8 {} < float {} - {MAX_IMAGES_LOST}",
            net.name,
            cmp.int8_correct,
            net.float_correct
        );
        assert_eq!(
            cmp.int8_correct, net.int8_correct,
            "{}: int8 accuracy differs from the stated figure",
            net.name
        );
        assert!(
            cmp.agreement() >= MIN_AGREEMENT,
            "{}: agreement {:.3}",
            net.name,
            cmp.agreement()
        );
        assert_eq!(
            (cmp.agree, cmp.images),
            (net.int8_agree, 50),
            "{}: top-1 agreement differs from the README's figure",
            net.name
        );
        assert_eq!(
            cmp.decoder_checked, 50,
            "{}: every image's grasps checked against the whole-map decoder",
            net.name
        );
    }
}
