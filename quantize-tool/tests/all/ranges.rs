//! `quantize --ranges R.json`: activation ranges used verbatim instead of calibration (the
//! form training/qat.py exports), end to end through the binary, in temporary folders with a
//! random-weight ECA-GraspNet (C = 4, 32 x 32). A good file gives a blob whose every tensor
//! has `QuantParams::from_range` of its entry; every bad file is exit status 2, one stderr line
//! naming the file and the culprit, and no output file.

use std::path::{Path, PathBuf};
use std::process::Output;

use crate::common::{quantize, stderr};
use eca_grasp::blob::Model;
use eca_grasp::float_ref::StateDict;
use eca_grasp::graph::{Arch, Graph, NetSpec};
use eca_grasp::quant::QuantParams;
use quantize_tool::ranges::range_name;
use quantize_tool::weights::save_state_dict;
use serde_json::{json, Value};
use tempfile::TempDir;

const SIZE: usize = 32;

fn graph() -> Graph {
    Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 4, SIZE, SIZE)).unwrap()
}

/// A temp dir with random weights `w.safetensors`.
fn setup() -> (TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("w.safetensors");
    save_state_dict(&StateDict::random(&graph(), 5), &w).unwrap();
    (dir, w)
}

/// Ranges for every tensor, each its own (so that a mix-up of two tensors shows): tensor t
/// gets `[-0.25 - t / 64, 1 + t / 8]`, and the ReLU outputs a range that does not start at 0
/// (`from_range` widens it to 0).
fn ranges_doc(g: &Graph) -> Value {
    let mut tensors = serde_json::Map::new();
    for t in 0..g.tensor_count() {
        let (lo, hi) = (-0.25 - t as f64 / 64.0, 1.0 + t as f64 / 8.0);
        tensors.insert(range_name(g, t).into(), json!({"min": lo, "max": hi}));
    }
    json!({"format": "eca-grasp-ranges", "version": 1, "note": "test", "tensors": tensors})
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn quantize_ranges(w: &Path, ranges: &Path, out: &Path) -> Output {
    let size = SIZE.to_string();
    quantize(&[
        &"--weights",
        &w,
        &"--ranges",
        &ranges,
        &"--size",
        &size,
        &"--out",
        &out,
    ])
}

#[test]
fn the_blob_uses_the_ranges_verbatim() {
    let (dir, w) = setup();
    let g = graph();
    let doc = ranges_doc(&g);
    let r = write(
        dir.path(),
        "r.json",
        &serde_json::to_string_pretty(&doc).unwrap(),
    );
    let out = dir.path().join("m.egq");
    let o = quantize_ranges(&w, &r, &out);
    assert!(o.status.success(), "{}", stderr(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("ranges file (verbatim)"), "{stdout}");
    // No images to measure `auto` on: the default precision is int8 with --ranges.
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(quantize_tool::pipeline::report_path(&out)).unwrap())
            .unwrap();
    assert_eq!(report["precision"].as_str(), Some("int8"), "{report}");
    assert_eq!(report["int16_tensors"].as_u64(), Some(0), "{report}");
    let bytes = std::fs::read(&out).unwrap();
    let m = Model::from_bytes(&bytes).unwrap();
    assert!(
        m.metadata().contains("ranges=r.json (crc64 "),
        "{}",
        m.metadata()
    );
    assert!(!m.metadata().contains("calib="), "{}", m.metadata());
    for t in 0..g.tensor_count() {
        let e = &doc["tensors"][range_name(&g, t)];
        let want = QuantParams::from_range(
            e["min"].as_f64().unwrap() as f32,
            e["max"].as_f64().unwrap() as f32,
        );
        let got = m.tensor_quant(t).unwrap();
        assert_eq!(
            (got.scale.to_bits(), got.zero_point),
            (want.scale.to_bits(), want.zero_point),
            "tensor {}",
            range_name(&g, t)
        );
    }
    // No calibration images: no SQNR, in the report file either.
    let report: Value = serde_json::from_str(
        &std::fs::read_to_string(quantize_tool::pipeline::report_path(&out)).unwrap(),
    )
    .unwrap();
    assert_eq!(report["calibration_images"], 0);
    assert!(report["layers"][0]["sqnr_db"].is_null(), "{report}");
    // The same file gives the same bytes; other ranges give another blob.
    let out2 = dir.path().join("m2.egq");
    assert!(quantize_ranges(&w, &r, &out2).status.success());
    assert_eq!(std::fs::read(&out2).unwrap(), bytes);
    let mut doc3 = doc.clone();
    doc3["tensors"]["bn6"]["max"] = json!(9.0);
    let r3 = write(dir.path(), "r3.json", &doc3.to_string());
    let out3 = dir.path().join("m3.egq");
    assert!(quantize_ranges(&w, &r3, &out3).status.success());
    let b3 = std::fs::read(&out3).unwrap();
    let m3 = Model::from_bytes(&b3).unwrap();
    let bn6 = g.tensor_by_label("bn6").unwrap();
    assert_ne!(m3.tensor_quant(bn6), m.tensor_quant(bn6));
    assert_eq!(m3.tensor_quant(bn6 - 1), m.tensor_quant(bn6 - 1));
}

/// Runs `--ranges` on the file `text` and asserts the one-line error naming `culprits`.
#[track_caller]
fn assert_bad(text: &str, culprits: &[&str]) {
    let (dir, w) = setup();
    let r = write(dir.path(), "bad.json", text);
    assert_bad_path(&dir, &w, &r, culprits);
}

#[track_caller]
fn assert_bad_path(dir: &TempDir, w: &Path, r: &Path, culprits: &[&str]) {
    let out = dir.path().join("m.egq");
    let o = quantize_ranges(w, r, &out);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "status {:?}: {err:?}", o.status);
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected one stderr line, got {err:?}");
    assert!(lines[0].starts_with("error: "), "{err:?}");
    assert!(!err.contains("panicked"), "{err:?}");
    for c in culprits {
        assert!(lines[0].contains(c), "{c:?} not named in {err:?}");
    }
    assert!(!out.exists(), "{} was written", out.display());
    assert!(!quantize_tool::pipeline::report_path(&out).exists());
}

fn edited(edit: impl FnOnce(&mut Value)) -> String {
    let mut v = ranges_doc(&graph());
    edit(&mut v);
    serde_json::to_string_pretty(&v).unwrap()
}

#[test]
fn a_missing_tensor_is_named() {
    let text = edited(|v| {
        v["tensors"].as_object_mut().unwrap().remove("res2.bn1");
    });
    assert_bad(&text, &["bad.json", "no range for tensor res2.bn1"]);
}

#[test]
fn an_unknown_tensor_is_named_with_the_graph_s_names() {
    let text = edited(|v| v["tensors"]["res2.bn3"] = json!({"min": 0.0, "max": 1.0}));
    assert_bad(
        &text,
        &["bad.json", "\"res2.bn3\"", "res2.bn1", "eca-graspnet"],
    );
}

#[test]
fn nan_and_infinite_bounds_are_refused() {
    // Python's json.dump writes NaN (not JSON) unless allow_nan=False.
    let text =
        edited(|v| v["tensors"]["eca3"]["min"] = json!(-0.123456)).replacen("-0.123456", "NaN", 1);
    assert!(text.contains("NaN"));
    assert_bad(&text, &["bad.json", "NaN is not a range bound"]);
    let text = edited(|v| v["tensors"]["eca3"]["min"] = json!(-0.123456)).replacen(
        "-0.123456",
        "-Infinity",
        1,
    );
    assert_bad(&text, &["bad.json", "-Infinity is not a range bound"]);
    // finite in JSON, infinite as f32
    let text = edited(|v| v["tensors"]["eca3"]["max"] = json!(1e39));
    assert_bad(
        &text,
        &["bad.json", "tensor eca3: max inf is not a finite f32"],
    );
}

#[test]
fn min_above_max_and_empty_ranges_are_refused() {
    let text = edited(|v| v["tensors"]["skip5"] = json!({"min": 2.5, "max": 1.5}));
    assert_bad(&text, &["tensor skip5: min 2.5 is greater than max 1.5"]);
    let text = edited(|v| v["tensors"]["skip5"] = json!({"min": 0.0, "max": 0.0}));
    assert_bad(&text, &["tensor skip5", "empty"]);
    let text = edited(|v| v["tensors"]["skip5"] = json!({"min": -1e-20, "max": 1e-20}));
    assert_bad(&text, &["tensor skip5", "scale"]);
}

#[test]
fn malformed_entries_and_files_are_refused() {
    let text = edited(|v| v["tensors"]["bn1"] = json!({"min": 0.0, "maxi": 1.0}));
    assert_bad(&text, &["tensor bn1", "maxi"]);
    let text = edited(|v| v["tensors"]["bn1"] = json!([0.0, 1.0]));
    assert_bad(&text, &["tensor bn1"]);
    let text = edited(|v| v["tensors"]["bn1"]["max"] = json!("1.0"));
    assert_bad(&text, &["tensor bn1"]);
    assert_bad(
        "{\"format\": \"eca-grasp-ranges\", \"version\": 1",
        &["bad.json", "not a ranges file"],
    );
    assert_bad("", &["bad.json", "not a ranges file"]);
    // another JSON file: the report written beside a blob
    assert_bad(
        "{\"weights\": \"w\", \"layers\": []}",
        &["bad.json", "format"],
    );
    let text = edited(|v| v["format"] = json!("eca-grasp-report"));
    assert_bad(&text, &["format is \"eca-grasp-report\""]);
    let text = edited(|v| v["version"] = json!(7));
    assert_bad(&text, &["version 7"]);
    let text = edited(|v| {
        v.as_object_mut().unwrap().remove("tensors");
    });
    assert_bad(&text, &["no \"tensors\""]);
}

#[test]
fn unreadable_files_are_one_line_errors() {
    let (dir, w) = setup();
    let missing = dir.path().join("absent.json");
    assert_bad_path(&dir, &w, &missing, &["ranges file", "absent.json"]);
    let folder = dir.path().join("folder.json");
    std::fs::create_dir(&folder).unwrap();
    assert_bad_path(&dir, &w, &folder, &["ranges file", "folder.json"]);
    let big = write(dir.path(), "big.json", &" ".repeat(2 << 20));
    assert_bad_path(&dir, &w, &big, &["ranges file", "big.json", "larger than"]);
}

#[test]
fn ranges_replace_calibration() {
    let (dir, w) = setup();
    let r = write(dir.path(), "r.json", &ranges_doc(&graph()).to_string());
    let out = dir.path().join("m.egq");
    for (other, value) in [("--calib-synthetic", "2"), ("--calib", ".")] {
        let o = quantize(&[
            &"--weights",
            &w,
            &"--ranges",
            &r,
            &other,
            &value,
            &"--out",
            &out,
        ]);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(err.contains(other) && err.contains("--ranges"), "{err}");
        assert!(!out.exists());
    }
    // GPTQ chooses the codes on calibration images, which `--ranges` has none of
    let o = quantize(&[
        &"--weights",
        &w,
        &"--ranges",
        &r,
        &"--weight-rounding",
        &"gptq",
        &"--out",
        &out,
    ]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(
        err.contains("--weight-rounding gptq") && err.contains("--ranges"),
        "{err}"
    );
    assert!(!out.exists());
    // the output must not overwrite the ranges file
    let o = quantize(&[&"--weights", &w, &"--ranges", &r, &"--out", &r]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(std::fs::read_to_string(&r)
        .unwrap()
        .contains("eca-grasp-ranges"));
}
