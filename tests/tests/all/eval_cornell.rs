//! `quantize eval` (float only) over the 50 shared Cornell images reproduces the published
//! GR-ConvNet results image by image: 41/50, and for every image the same success flag and
//! the same top-1 grasp centre as PyTorch's `golden.json`.

use eca_grasp_tests::shared_dir;
use quantize_tool::eval::{self, EvalConfig};

/// Published figure on these 50 images (golden.json).
const EXPECTED_CORRECT: usize = 41;

#[test]
fn float_eval_matches_golden_image_by_image() {
    let Some(shared) = shared_dir("float_eval_matches_golden_image_by_image") else {
        return;
    };
    let cfg = EvalConfig {
        weights: shared.join("models/grconvnet3_cornell_rgbd_ch16.safetensors"),
        blob: None,
        data: shared.join("cornell"),
        json: None,
        arch: None,
        size: 224,
        schedule: None,
    };
    let started = std::time::Instant::now();
    let report = eval::run(&cfg).expect("eval runs");
    eprintln!(
        "float eval: {}/{} in {:.1} s",
        report.float.correct,
        report.float.total,
        started.elapsed().as_secs_f64()
    );
    let golden: serde_json::Value = serde_json::from_slice(
        &std::fs::read(shared.join("golden/grconvnet3-ch16/golden.json")).expect("golden.json"),
    )
    .expect("golden.json parses");
    let gimages = golden["images"].as_array().expect("images");
    assert_eq!(report.images.len(), gimages.len(), "image count");
    let mut mismatches = Vec::new();
    for (ours, g) in report.images.iter().zip(gimages) {
        assert_eq!(ours.stem, g["stem"].as_str().unwrap(), "image order");
        let g_success = g["success"].as_bool().unwrap();
        let g_top = g["grasps"].as_array().unwrap().first();
        let ours_top = ours.float.grasps.first();
        let same_centre = match (g_top, ours_top) {
            (None, None) => true,
            (Some(a), Some(b)) => {
                a["row"].as_i64() == Some(b.row) && a["col"].as_i64() == Some(b.col)
            }
            _ => false,
        };
        if g_success != ours.float.success || !same_centre {
            mismatches.push(format!(
                "{}: success {} vs golden {}, centre {:?} vs golden {:?}",
                ours.stem,
                ours.float.success,
                g_success,
                ours_top.map(|b| (b.row, b.col)),
                g_top.map(|a| (a["row"].clone(), a["col"].clone()))
            ));
        }
    }
    assert!(
        mismatches.is_empty(),
        "mismatches:\n{}",
        mismatches.join("\n")
    );
    assert_eq!(
        report.float.correct, EXPECTED_CORRECT,
        "float accuracy {}/{} vs published {EXPECTED_CORRECT}",
        report.float.correct, report.float.total
    );
}
