//! `quantize synth --format jacquard` and `quantize eval --format jacquard` end to end, in
//! temporary folders, with no external data: the shipped ECA-GraspNet C = 16 for the pinned
//! accuracy, a random-weight C = 4 model at 32 x 32 for the int8 path and the bad inputs
//! (every bad input: exit status 2, one stderr line naming the file and, for `grasps.txt`,
//! the line).

use std::path::{Path, PathBuf};
use std::process::Output;

use crate::common::{quantize, stderr, stdout};
use eca_grasp::float_ref::StateDict;
use eca_grasp::graph::{Arch, Graph, NetSpec};
use quantize_tool::weights::save_state_dict;

/// Input size of the random test model.
const SIZE: usize = 32;
/// The exit status of every error (main.rs).
const ERROR_STATUS: i32 = 2;

#[track_caller]
fn assert_ok(o: &Output) {
    assert!(
        o.status.success(),
        "status {:?}\nstdout {}\nstderr {}",
        o.status,
        stdout(o),
        stderr(o)
    );
}

/// Asserts a failed run: status 2 and exactly one stderr line mentioning every `culprit`.
#[track_caller]
fn assert_one_line_error(o: &Output, culprits: &[&str]) {
    let err = stderr(o);
    assert_eq!(o.status.code(), Some(ERROR_STATUS), "stderr {err:?}");
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected one stderr line, got {err:?}");
    assert!(lines[0].starts_with("error: "), "{err:?}");
    for c in culprits {
        assert!(lines[0].contains(c), "{c:?} not named in {err:?}");
    }
}

/// `synth --format jacquard` of `count` scenes (seed 1) into `dir`.
fn synth_jacquard(dir: &Path, count: usize) {
    let n = count.to_string();
    let o = quantize(&[
        &"synth",
        &"--format",
        &"jacquard",
        &"--out",
        &dir,
        &"--count",
        &n,
    ]);
    assert_ok(&o);
    assert_eq!(
        stdout(&o).trim(),
        format!(
            "wrote {count} Jacquard-format scenes ({} files, seed 1) to {}",
            3 * count,
            dir.display()
        )
    );
}

/// A random-weight ECA-GraspNet (C = 4, RGB-D) at [`SIZE`] in `dir`.
fn random_weights(dir: &Path) -> PathBuf {
    let spec = NetSpec::new(Arch::EcaGraspNet, 4, 4, SIZE, SIZE);
    let w = dir.join("w.safetensors");
    save_state_dict(&StateDict::random(&Graph::new(spec).unwrap(), 3), &w).unwrap();
    w
}

fn eval_jacquard(weights: &Path, data: &Path, extra: &[&dyn AsRef<std::ffi::OsStr>]) -> Output {
    let mut args: Vec<&dyn AsRef<std::ffi::OsStr>> = vec![
        &"eval",
        &"--format",
        &"jacquard",
        &"--weights",
        &weights,
        &"--data",
        &data,
    ];
    args.extend_from_slice(extra);
    quantize(&args)
}

/// The pinned figure: the shipped ECA-GraspNet C = 16 (float, 224 x 224) on the first 4
/// generated scenes of seed 1 written as Jacquard samples gets 3 of 4 right, the same as
/// on those scenes in Cornell format (`synth --count 4` then `eval`: 3/4; the Jacquard
/// sample is the Cornell crop enlarged to 1024 and resized back, so the network sees
/// nearly the same input). Scene 2 fails in both formats.
#[test]
fn eval_jacquard_on_generated_scenes_gives_the_pinned_accuracy() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("jq");
    synth_jacquard(&data, 4);
    for id in ["jq0000", "jq0003"] {
        for suffix in ["_RGB.png", "_perfect_depth.tiff", "_grasps.txt"] {
            assert!(data.join(format!("{id}{suffix}")).is_file(), "{id}{suffix}");
        }
    }
    let weights = PathBuf::from(quantize_tool::demo::DEFAULT_WEIGHTS);
    let json = dir.path().join("e.json");
    let o = eval_jacquard(&weights, &data, &[&"--json", &json]);
    assert_ok(&o);
    let out = stdout(&o);
    let rows: Vec<Vec<&str>> = out
        .lines()
        .map(|l| l.split_whitespace().collect())
        .collect();
    assert_eq!(rows[0], ["engine", "correct", "total", "accuracy"], "{out}");
    assert_eq!(rows[1], ["float", "3", "4", "75.0%"], "{out}");
    assert_eq!(rows.len(), 2, "{out}");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["float"]["correct"], 3);
    assert_eq!(v["float"]["total"], 4);
    let images = v["images"].as_array().unwrap();
    let stems: Vec<&str> = images.iter().map(|i| i["stem"].as_str().unwrap()).collect();
    assert_eq!(stems, ["jq0000", "jq0001", "jq0002", "jq0003"]);
    let success: Vec<bool> = images
        .iter()
        .map(|i| i["float"]["success"].as_bool().unwrap())
        .collect();
    assert_eq!(success, [true, true, false, true]);
    // The same generated scenes in Cornell form (seed 1), scored by the Cornell path: the
    // Jacquard scenes are their crops enlarged, so each image must score the same.
    let cornell = dir.path().join("cornell");
    let o = quantize(&[&"synth", &"--out", &cornell, &"--count", &"4"]);
    assert_ok(&o);
    let cjson = dir.path().join("c.json");
    let o = quantize(&[
        &"eval",
        &"--weights",
        &weights,
        &"--data",
        &cornell,
        &"--json",
        &cjson,
    ]);
    assert_ok(&o);
    let c: serde_json::Value = serde_json::from_slice(&std::fs::read(&cjson).unwrap()).unwrap();
    let cornell_success: Vec<bool> = c["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| i["float"]["success"].as_bool().unwrap())
        .collect();
    assert_eq!(success, cornell_success, "Jacquard form vs Cornell form");
    // The default format is Cornell: this folder holds no Cornell sample.
    let o = quantize(&[&"eval", &"--weights", &weights, &"--data", &data]);
    assert_one_line_error(&o, &["no Cornell samples", "jq"]);
}

#[test]
fn eval_jacquard_with_a_blob_adds_the_int8_row() {
    let dir = tempfile::tempdir().unwrap();
    let w = random_weights(dir.path());
    let blob = dir.path().join("m.egq");
    let size = SIZE.to_string();
    let o = quantize(&[
        &"--weights",
        &w,
        &"--precision",
        &"int8",
        &"--calib-synthetic",
        &"1",
        &"--size",
        &size,
        &"--out",
        &blob,
    ]);
    assert_ok(&o);
    let data = dir.path().join("jq");
    synth_jacquard(&data, 2);
    let json = dir.path().join("e.json");
    let o = eval_jacquard(&w, &data, &[&"--blob", &blob, &"--json", &json]);
    assert_ok(&o);
    let out = stdout(&o);
    let int8 = out
        .lines()
        .find(|l| l.starts_with("int8 "))
        .unwrap_or_else(|| panic!("no int8 row in {out}"));
    assert_eq!(int8.split_whitespace().nth(2), Some("2"), "{out}");
    assert!(out.contains("int8/float top-1 agreement: "), "{out}");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["int8"]["total"], 2);
    assert!(v["images"][0]["int8"]["success"].is_boolean());
}

#[test]
fn bad_jacquard_inputs_give_one_line_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let w = random_weights(dir.path());
    let data = dir.path().join("jq");
    synth_jacquard(&data, 1);
    let size = SIZE.to_string();
    let eval = || eval_jacquard(&w, &data, &[&"--size", &size]);
    assert_ok(&eval());
    let grasps = data.join("jq0000_grasps.txt");
    let good = std::fs::read_to_string(&grasps).unwrap();
    let first = good.lines().next().unwrap().to_string();
    for (text, line, what) in [
        (format!("{first}\n1;2;3;4\n"), 2, "5 fields"),
        (format!("{first}\n{first}\n1,2,3,4,5\n"), 3, "5 fields"),
        (format!("{first}\n1;2;x;4;5\n"), 2, "theta is not a number"),
        ("1;nan;3;4;5\n".to_string(), 1, "y out of range"),
        (format!("{first}\n1;2;3;-inf;5\n"), 2, "w out of range"),
        (
            format!("{first}\n1;2;3;40;-5\n"),
            2,
            "h (jaw size) must be positive",
        ),
        ("1;2;3;0;5\n".to_string(), 1, "w (opening) must be positive"),
    ] {
        std::fs::write(&grasps, &text).unwrap();
        let culprit = format!("jq0000_grasps.txt:{line}: ");
        assert_one_line_error(&eval(), &[&culprit, what]);
    }
    std::fs::write(&grasps, "\n").unwrap();
    assert_one_line_error(&eval(), &["jq0000_grasps.txt", "no grasp"]);
    std::fs::write(&grasps, &good).unwrap();

    // Images: wrong size, wrong channel count, missing.
    let rgb = data.join("jq0000_RGB.png");
    let good_rgb = std::fs::read(&rgb).unwrap();
    image::RgbImage::new(640, 480).save(&rgb).unwrap();
    assert_one_line_error(&eval(), &["jq0000_RGB.png", "640 x 480", "1024 x 1024"]);
    image::GrayImage::new(1024, 1024).save(&rgb).unwrap();
    assert_one_line_error(&eval(), &["jq0000_RGB.png", "8-bit RGB"]);
    std::fs::remove_file(&rgb).unwrap();
    assert_one_line_error(&eval(), &["jq0000_RGB.png", "missing"]);
    std::fs::write(&rgb, &good_rgb).unwrap();

    // Depth: NaN pixels are missing depth (left out of the mean, 0 after centring), as on
    // the Cornell path; a depth image without any finite value is an error.
    let depth = data.join("jq0000_perfect_depth.tiff");
    let mut d = quantize_tool::cornell::load_depth(&depth).unwrap();
    for v in &mut d.data[..512 * 1024] {
        *v = f32::NAN;
    }
    std::fs::write(&depth, quantize_tool::synth::depth_tiff(&d).unwrap()).unwrap();
    assert_ok(&eval());
    d.data.iter_mut().for_each(|v| *v = f32::NAN);
    std::fs::write(&depth, quantize_tool::synth::depth_tiff(&d).unwrap()).unwrap();
    assert_one_line_error(&eval(), &["jq0000_perfect_depth.tiff", "no finite depth"]);
    let small = quantize_tool::cornell::DepthImage {
        width: 512,
        height: 512,
        data: vec![1.0; 512 * 512],
    };
    std::fs::write(&depth, quantize_tool::synth::depth_tiff(&small).unwrap()).unwrap();
    assert_one_line_error(&eval(), &["jq0000_perfect_depth.tiff", "512 x 512"]);
}
