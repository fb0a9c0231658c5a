//! The `quantize` binary end to end, in temporary folders, with no external data: a
//! random-weight ECA-GraspNet (C = 4, 32 x 32) saved as safetensors, calibrated on generated
//! scenes. Every bad input must give exit status 2, one line on stderr naming the culprit,
//! and no output file.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use eca_grasp::blob::header;
use eca_grasp::float_ref::StateDict;
use eca_grasp::graph::{Arch, Graph, NetSpec};
use quantize_tool::weights::save_state_dict;
use tempfile::TempDir;

/// Input size of the test model: small, so that every run takes well under a second.
const SIZE: usize = 32;
/// The exit status of every error (main.rs).
const ERROR_STATUS: i32 = 2;

fn spec() -> NetSpec {
    NetSpec::new(Arch::EcaGraspNet, 4, 4, SIZE, SIZE)
}

fn random_sd(seed: u64) -> StateDict {
    StateDict::random(&Graph::new(spec()).unwrap(), seed)
}

fn quantize(args: &[&dyn AsRef<std::ffi::OsStr>]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_quantize"));
    for a in args {
        c.arg(a);
    }
    c.output().expect("running the quantize binary")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Asserts a failed run: status 2 and exactly one stderr line mentioning every `culprit`.
#[track_caller]
fn assert_one_line_error(o: &Output, culprits: &[&str]) {
    let err = stderr(o);
    assert_eq!(
        o.status.code(),
        Some(ERROR_STATUS),
        "status {:?}, stderr {err:?}",
        o.status
    );
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected one stderr line, got {err:?}");
    assert!(lines[0].starts_with("error: "), "{err:?}");
    for c in culprits {
        assert!(lines[0].contains(c), "{c:?} not named in {err:?}");
    }
}

#[track_caller]
fn assert_absent(paths: &[&Path]) {
    for p in paths {
        assert!(!p.exists(), "{} was written", p.display());
    }
}

/// Every entry of `dir` (to check that a failure left no temporary file either).
fn entries(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    v.sort();
    v
}

fn report_of(out: &Path) -> PathBuf {
    quantize_tool::pipeline::report_path(out)
}

/// A temp dir with `w.safetensors` (random weights).
fn with_weights() -> (TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("w.safetensors");
    save_state_dict(&random_sd(11), &w).unwrap();
    (dir, w)
}

/// Runs the quantize command on `weights` with 2 synthetic calibration scenes.
fn quantize_synthetic(weights: &Path, out: &Path) -> Output {
    let size = SIZE.to_string();
    quantize(&[
        &"--weights",
        &weights,
        &"--calib-synthetic",
        &"2",
        &"--size",
        &size,
        &"--out",
        &out,
    ])
}

/// Runs the quantize command on `weights`, calibrated on the Cornell folder `calib`.
fn quantize_calib(weights: &Path, calib: &Path, out: &Path) -> Output {
    let size = SIZE.to_string();
    quantize(&[
        &"--weights",
        &weights,
        &"--calib",
        &calib,
        &"--size",
        &size,
        &"--out",
        &out,
    ])
}

/// A temp dir with weights and a valid blob `m.egq`.
fn with_blob() -> (TempDir, PathBuf) {
    let (dir, w) = with_weights();
    let blob = dir.path().join("m.egq");
    let o = quantize_synthetic(&w, &blob);
    assert!(o.status.success(), "quantize failed: {}", stderr(&o));
    (dir, blob)
}

/// Quantizing a state dict changed by `edit` must fail naming `culprits`, writing nothing.
#[track_caller]
fn assert_bad_weights(edit: impl FnOnce(&mut StateDict), culprits: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("bad.safetensors");
    let mut sd = random_sd(3);
    edit(&mut sd);
    save_state_dict(&sd, &w).unwrap();
    let out = dir.path().join("m.egq");
    let o = quantize_synthetic(&w, &out);
    assert_one_line_error(&o, culprits);
    assert_absent(&[&out, &report_of(&out)]);
    assert_eq!(entries(dir.path()), vec![w]);
}

#[test]
fn missing_weights_file() {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("absent.safetensors");
    let out = dir.path().join("m.egq");
    let o = quantize_synthetic(&w, &out);
    assert_one_line_error(&o, &["absent.safetensors"]);
    assert!(entries(dir.path()).is_empty());
}

#[test]
fn weights_not_safetensors() {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("garbage.safetensors");
    std::fs::write(&w, b"definitely not a safetensors header").unwrap();
    let out = dir.path().join("m.egq");
    let o = quantize_synthetic(&w, &out);
    assert_one_line_error(&o, &["garbage.safetensors"]);
    assert_absent(&[&out, &report_of(&out)]);
}

#[test]
fn missing_key() {
    assert_bad_weights(
        |sd| {
            sd.remove("res2.conv1.weight").expect("key present");
        },
        &["res2.conv1.weight"],
    );
}

#[test]
fn wrongly_shaped_key() {
    assert_bad_weights(
        |sd| {
            let e = sd.get_mut("conv3.bias").expect("key present");
            let n = e.data.len();
            e.data.push(0.0);
            e.shape = vec![n + 1];
        },
        &["conv3.bias"],
    );
}

#[test]
fn unexpected_key() {
    assert_bad_weights(
        |sd| {
            sd.insert("bogus.weight".to_string(), vec![2], vec![1.0, 2.0])
                .unwrap();
        },
        &["bogus.weight"],
    );
}

#[test]
fn nan_weight() {
    assert_bad_weights(
        |sd| sd.get_mut("res1.conv2.weight").expect("key present").data[5] = f32::NAN,
        &["res1.conv2.weight", "NaN"],
    );
}

#[test]
fn infinite_weight() {
    assert_bad_weights(
        |sd| sd.get_mut("bn2.running_mean").expect("key present").data[1] = f32::INFINITY,
        &["bn2.running_mean", "inf"],
    );
}

#[test]
fn empty_calibration_folder() {
    let (dir, w) = with_weights();
    let calib = dir.path().join("calib");
    std::fs::create_dir(&calib).unwrap();
    let out = dir.path().join("m.egq");
    let o = quantize_calib(&w, &calib, &out);
    assert_one_line_error(&o, &["calib"]);
    assert!(stderr(&o).contains("no Cornell samples"), "{}", stderr(&o));
    assert_absent(&[&out, &report_of(&out)]);
}

#[test]
fn missing_calibration_folder() {
    let (dir, w) = with_weights();
    let calib = dir.path().join("nowhere");
    let out = dir.path().join("m.egq");
    let o = quantize(&[&"--weights", &w, &"--calib", &calib, &"--out", &out]);
    assert_one_line_error(&o, &["nowhere"]);
    assert_absent(&[&out, &report_of(&out)]);
}

#[test]
fn unreadable_calibration_sample() {
    let (dir, w) = with_weights();
    let calib = dir.path().join("calib");
    let o = quantize(&[&"synth", &"--out", &calib, &"--count", &"1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    // Corrupt the image: the sample is found but cannot be read.
    std::fs::write(calib.join("pcd0000r.png"), b"not a png").unwrap();
    let out = dir.path().join("m.egq");
    let o = quantize_calib(&w, &calib, &out);
    assert_one_line_error(&o, &["pcd0000r.png"]);
    assert_absent(&[&out, &report_of(&out)]);
}

#[test]
fn calibration_source_is_required_and_unique() {
    let (dir, w) = with_weights();
    let out = dir.path().join("m.egq");
    let o = quantize(&[&"--weights", &w, &"--out", &out]);
    assert_one_line_error(&o, &["--calib"]);
    let o = quantize(&[
        &"--weights",
        &w,
        &"--calib",
        &dir.path(),
        &"--calib-synthetic",
        &"2",
        &"--out",
        &out,
    ]);
    assert_one_line_error(&o, &["--calib", "--calib-synthetic"]);
    let o = quantize(&[&"--weights", &w, &"--calib-synthetic", &"0", &"--out", &out]);
    assert_one_line_error(&o, &["--calib-synthetic"]);
    assert_absent(&[&out, &report_of(&out)]);
}

/// A copy of `blob` with `edit` applied, in the same folder.
fn edited_blob(blob: &Path, name: &str, edit: impl FnOnce(&mut Vec<u8>)) -> PathBuf {
    let mut bytes = std::fs::read(blob).unwrap();
    edit(&mut bytes);
    let p = blob.with_file_name(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

#[test]
fn blob_of_another_version_or_corrupt() {
    let (dir, blob) = with_blob();
    let v2 = edited_blob(&blob, "v2.egq", |b| {
        b[header::VERSION..header::VERSION + 2].copy_from_slice(&2u16.to_le_bytes())
    });
    let flipped = edited_blob(&blob, "flipped.egq", |b| {
        let i = b.len() / 2;
        b[i] ^= 0x40;
    });
    let truncated = edited_blob(&blob, "short.egq", |b| b.truncate(b.len() - 100));
    let raw = dir.path().join("frame.bin");
    std::fs::write(&raw, vec![0u8; 4 * SIZE * SIZE]).unwrap();
    let png = dir.path().join("o.png");
    let saved = dir.path().join("saved.bin");
    let scenes = dir.path().join("scenes");
    let o = quantize(&[&"synth", &"--out", &scenes, &"--count", &"1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let json = dir.path().join("eval.json");
    let size = SIZE.to_string();
    for (bad, what) in [
        (&v2, "version 2"),
        (&flipped, "CRC"),
        (&truncated, "truncated"),
    ] {
        let name = bad.file_name().unwrap().to_str().unwrap();
        let o = quantize(&[&"inspect", bad]);
        assert_one_line_error(&o, &[name, what]);
        let o = quantize(&[
            &"detect",
            &"--blob",
            bad,
            &"--input-raw",
            &raw,
            &"--png",
            &png,
            &"--save-frame",
            &saved,
        ]);
        assert_one_line_error(&o, &[name, what]);
        assert_absent(&[&png, &saved]);
        let o = quantize(&[
            &"eval",
            &"--weights",
            &dir.path().join("w.safetensors"),
            &"--blob",
            bad,
            &"--data",
            &scenes,
            &"--size",
            &size,
            &"--json",
            &json,
        ]);
        assert_one_line_error(&o, &[name, what]);
        assert_absent(&[&json]);
    }
}

#[test]
fn raw_frame_of_the_wrong_length() {
    let (dir, blob) = with_blob();
    let raw = dir.path().join("frame.bin");
    std::fs::write(&raw, vec![0u8; 4 * SIZE * SIZE - 1]).unwrap();
    let png = dir.path().join("o.png");
    let saved = dir.path().join("saved.bin");
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--input-raw",
        &raw,
        &"--png",
        &png,
        &"--heatmap",
        &"--save-frame",
        &saved,
    ]);
    let expected = (4 * SIZE * SIZE).to_string();
    assert_one_line_error(&o, &["frame.bin", "4095 bytes", &expected]);
    assert_absent(&[&png, &saved]);
}

#[test]
fn missing_camera_images() {
    let (dir, blob) = with_blob();
    let png = dir.path().join("o.png");
    let rgb = dir.path().join("absent_r.png");
    let depth = dir.path().join("absent_d.tiff");
    let o = quantize(&[
        &"detect", &"--blob", &blob, &"--rgb", &rgb, &"--depth", &depth, &"--png", &png,
    ]);
    assert_one_line_error(&o, &["absent_"]);
    // A 4-channel model needs both images.
    let o = quantize(&[
        &"detect", &"--blob", &blob, &"--depth", &depth, &"--png", &png,
    ]);
    assert_one_line_error(&o, &["RGB"]);
    let o = quantize(&[
        &"detect",
        &"--blob",
        &dir.path().join("none.egq"),
        &"--input-raw",
        &rgb,
    ]);
    assert_one_line_error(&o, &["none.egq"]);
    assert_absent(&[&png]);
}

fn crc_line(out: &str) -> String {
    let lines: Vec<&str> = out
        .lines()
        .filter(|l| l.starts_with("maps-crc32:"))
        .collect();
    assert_eq!(lines.len(), 1, "one maps-crc32 line expected in {out:?}");
    let hex = lines[0]
        .strip_prefix("maps-crc32: ")
        .expect("`maps-crc32: ` prefix");
    assert_eq!(hex.len(), 8, "{hex:?}");
    assert!(
        hex.chars()
            .all(|c| c.is_ascii_digit() || ('a'..='f').contains(&c)),
        "{hex:?} is not 8 lowercase hex digits"
    );
    hex.to_string()
}

#[test]
fn quantize_inspect_detect_round_trip() {
    let (dir, w) = with_weights();
    let blob = dir.path().join("m.egq");
    let o = quantize_synthetic(&w, &blob);
    assert!(o.status.success(), "quantize failed: {}", stderr(&o));
    assert!(stdout(&o).contains("blob "), "{}", stdout(&o));
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(report_of(&blob)).unwrap()).unwrap();
    let graph = Graph::new(spec()).unwrap();
    assert_eq!(report["layers"].as_array().unwrap().len(), graph.len());
    assert_eq!(report["calibration_images"], 2);
    let blob_len = std::fs::metadata(&blob).unwrap().len();
    assert_eq!(report["blob_bytes"].as_u64(), Some(blob_len));

    // inspect: header, one line per node, totals.
    let o = quantize(&[&"inspect", &blob]);
    assert!(o.status.success(), "inspect failed: {}", stderr(&o));
    let text = stdout(&o);
    assert!(
        text.contains("arch eca-graspnet") && text.contains("C=4"),
        "{text}"
    );
    assert!(
        text.contains(&format!("input 4 x {SIZE} x {SIZE}")),
        "{text}"
    );
    assert!(text.contains("format version 1"), "{text}");
    assert!(text.contains(&format!("{blob_len} bytes")), "{text}");
    assert!(text.contains("calib=2 synthetic scenes"), "{text}");
    for n in graph.nodes() {
        assert!(
            text.lines()
                .any(|l| l.split_whitespace().nth(1) == Some(n.label)),
            "no line for {} in {text}",
            n.label
        );
    }
    let macs = graph.macs().to_string();
    assert!(text.contains(&format!("{macs} MACs/frame")), "{text}");

    // detect on a generated camera frame, saving the quantized input and a PNG.
    let scenes = dir.path().join("scenes");
    let o = quantize(&[
        &"synth", &"--out", &scenes, &"--count", &"1", &"--seed", &"5",
    ]);
    assert!(o.status.success(), "synth failed: {}", stderr(&o));
    let (rgb, depth) = (scenes.join("pcd0000r.png"), scenes.join("pcd0000d.tiff"));
    let frame = dir.path().join("frame.bin");
    let png = dir.path().join("overlay.png");
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--rgb",
        &rgb,
        &"--depth",
        &depth,
        &"--save-frame",
        &frame,
        &"--png",
        &png,
        &"--heatmap",
    ]);
    assert!(o.status.success(), "detect failed: {}", stderr(&o));
    let crc_camera = crc_line(&stdout(&o));
    assert!(stdout(&o).contains("image centre"), "{}", stdout(&o));
    assert_eq!(
        std::fs::metadata(&frame).unwrap().len() as usize,
        4 * SIZE * SIZE
    );
    let img = image::open(&png).expect("a readable PNG").to_rgb8();
    // Default scale 2, crop plus heat map side by side.
    assert_eq!(img.height() as usize, 2 * SIZE);
    assert!(img.width() as usize > 4 * SIZE);

    // The saved frame reproduces the run, and runs are deterministic.
    let raw_run = || {
        let o = quantize(&[&"detect", &"--blob", &blob, &"--input-raw", &frame]);
        assert!(
            o.status.success(),
            "detect --input-raw failed: {}",
            stderr(&o)
        );
        crc_line(&stdout(&o))
    };
    let (a, b) = (raw_run(), raw_run());
    assert_eq!(a, b, "two runs of the same frame differ");
    assert_eq!(
        a, crc_camera,
        "the saved frame does not reproduce the camera run"
    );

    // A different frame gives different maps (the CRC is not a constant).
    let other = dir.path().join("other.bin");
    let mut bytes = std::fs::read(&frame).unwrap();
    for v in bytes.iter_mut().step_by(3) {
        *v = v.wrapping_add(37);
    }
    std::fs::write(&other, bytes).unwrap();
    let o = quantize(&[&"detect", &"--blob", &blob, &"--input-raw", &other]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_ne!(crc_line(&stdout(&o)), a);
}

#[test]
fn a_failed_second_write_removes_the_first() {
    let (dir, w) = with_weights();
    // The report cannot be written (a folder has its name): the blob must not stay.
    let out = dir.path().join("m.egq");
    std::fs::create_dir(report_of(&out)).unwrap();
    let o = quantize_synthetic(&w, &out);
    assert_one_line_error(&o, &["m.egq.report.json"]);
    assert_absent(&[&out]);
    std::fs::remove_dir(report_of(&out)).unwrap();

    // Same for detect: the PNG cannot be written, so the saved frame is removed.
    let o = quantize_synthetic(&w, &out);
    assert!(o.status.success(), "{}", stderr(&o));
    let raw = dir.path().join("frame.bin");
    std::fs::write(&raw, vec![3u8; 4 * SIZE * SIZE]).unwrap();
    let png = dir.path().join("o.png");
    std::fs::create_dir(&png).unwrap();
    let saved = dir.path().join("saved.bin");
    let o = quantize(&[
        &"detect",
        &"--blob",
        &out,
        &"--input-raw",
        &raw,
        &"--save-frame",
        &saved,
        &"--png",
        &png,
    ]);
    assert_one_line_error(&o, &["o.png"]);
    assert_absent(&[&saved]);
    assert!(
        !stdout(&o).contains("maps-crc32"),
        "printed results of a failed run"
    );
}
