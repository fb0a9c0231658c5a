//! The `quantize` binary end to end, in temporary folders, with no external data: a
//! random-weight ECA-GraspNet (C = 4, 32 x 32) saved as safetensors, calibrated on generated
//! scenes. Every bad input must give exit status 2, one line on stderr naming the culprit,
//! and no output file.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use crate::common::{quantize, stderr, stdout};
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

/// Runs the quantize command on `weights` with 2 synthetic calibration scenes, every tensor
/// int8 (`--precision int8`: the int8 blob most tests here read; the default is `auto`).
fn quantize_synthetic(weights: &Path, out: &Path) -> Output {
    let size = SIZE.to_string();
    quantize(&[
        &"--weights",
        &weights,
        &"--precision",
        &"int8",
        &"--calib-synthetic",
        &"2",
        &"--size",
        &size,
        &"--out",
        &out,
    ])
}

/// Runs the quantize command on `weights`, calibrated on the Cornell folder `calib`, every
/// tensor int8.
fn quantize_calib(weights: &Path, calib: &Path, out: &Path) -> Output {
    let size = SIZE.to_string();
    quantize(&[
        &"--weights",
        &weights,
        &"--precision",
        &"int8",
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
    let v5 = edited_blob(&blob, "v5.egq", |b| {
        b[header::VERSION..header::VERSION + 2].copy_from_slice(&5u16.to_le_bytes())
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
        (&v5, "version 5"),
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

/// An all-int16 blob's frames and maps through `detect` (two bytes a value, little-endian,
/// as an int16 TFLite model takes and gives them): `--input-raw` reads an int16 frame,
/// `--save-maps` writes int16 maps, `--compare-maps` and `--maps-raw` read them back; a file
/// of the int8 length is a one-line error naming the int16 length.
#[test]
fn int16_frames_and_maps_go_through_detect() {
    let (dir, w) = with_weights();
    let blob = dir.path().join("m16.egq");
    let size = SIZE.to_string();
    let o = quantize(&[
        &"--weights",
        &w,
        &"--calib-synthetic",
        &"2",
        &"--size",
        &size,
        &"--precision",
        &"int16",
        &"--out",
        &blob,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let values = 4 * SIZE * SIZE;
    let frame = dir.path().join("f16.bin");
    let mut rng = eca_grasp::rng::Rng::new(16);
    let bytes: Vec<u8> = (0..values)
        .flat_map(|_| ((rng.next_u64() % 20001) as i16 - 10000).to_le_bytes())
        .collect();
    std::fs::write(&frame, &bytes).unwrap();
    let maps = dir.path().join("m16.bin");
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--input-raw",
        &frame,
        &"--save-maps",
        &maps,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let ran = stdout(&o);
    let out_len = std::fs::metadata(&maps).unwrap().len() as usize;
    assert_eq!(
        out_len,
        2 * 4 * SIZE * SIZE,
        "int16 maps: two bytes a value"
    );
    // The same maps compared with themselves, then with one value changed by 5.
    let compare = |maps: &Path, name: &str| -> serde_json::Value {
        let json = dir.path().join(name);
        let o = quantize(&[
            &"detect",
            &"--blob",
            &blob,
            &"--input-raw",
            &frame,
            &"--compare-maps",
            &maps,
            &"--json",
            &json,
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(json).unwrap()).unwrap();
        v["compare"].clone()
    };
    let same = compare(&maps, "same.json");
    assert_eq!(same["identical"], true, "{same}");
    assert_eq!(same["agree"], true, "{same}");
    let mut edited = std::fs::read(&maps).unwrap();
    let v = i16::from_le_bytes([edited[10], edited[11]]);
    edited[10..12].copy_from_slice(&v.wrapping_add(5).to_le_bytes());
    let other = dir.path().join("other.bin");
    std::fs::write(&other, &edited).unwrap();
    let diff = compare(&other, "diff.json");
    assert_eq!(diff["identical"], false, "{diff}");
    assert_eq!(diff["maps"][0]["max_abs_diff"], 5, "{diff}");
    assert_eq!(diff["maps"][0]["differing"], 1, "{diff}");
    // --maps-raw reads the saved maps back (the same maps-crc32) and decodes the run's
    // grasps (random weights: maybe none).
    let o = quantize(&[&"detect", &"--blob", &blob, &"--maps-raw", &maps]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(crc_line(&stdout(&o)), crc_line(&ran));
    assert_eq!(grasp_lines(&stdout(&o)), grasp_lines(&ran));
    let o = quantize(&[&"detect", &"--blob", &blob, &"--maps-raw", &other]);
    assert_ne!(crc_line(&stdout(&o)), crc_line(&ran));
    // Files of the int8 lengths.
    let short = dir.path().join("short.bin");
    std::fs::write(&short, vec![0u8; values]).unwrap();
    let o = quantize(&[&"detect", &"--blob", &blob, &"--input-raw", &short]);
    let want = (2 * values).to_string();
    assert_one_line_error(&o, &["short.bin", "int16", &want]);
    std::fs::write(&short, vec![0u8; 4 * SIZE * SIZE]).unwrap();
    let o = quantize(&[&"detect", &"--blob", &blob, &"--maps-raw", &short]);
    assert_one_line_error(
        &o,
        &["short.bin", "int16", &(2 * 4 * SIZE * SIZE).to_string()],
    );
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
    assert!(text.contains("format version 2"), "{text}");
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

/// The shipped weights (`models/eca-graspnet-c16.safetensors`).
fn shipped_weights() -> PathBuf {
    PathBuf::from(quantize_tool::demo::DEFAULT_WEIGHTS)
}

/// The shipped model quantized at `size` (one generated calibration scene, every tensor
/// int8) into `dir`.
fn shipped_blob(dir: &Path, size: usize) -> PathBuf {
    let blob = dir.join(format!("c16-{size}.egq"));
    let size = size.to_string();
    let o = quantize(&[
        &"--weights",
        &shipped_weights(),
        &"--precision",
        &"int8",
        &"--calib-synthetic",
        &"1",
        &"--size",
        &size,
        &"--out",
        &blob,
    ]);
    assert!(o.status.success(), "quantize failed: {}", stderr(&o));
    blob
}

/// One parsed `plan:` line: schedule, arena bytes, executed MACs, ratio.
fn plan_lines(text: &str) -> Vec<(String, usize, u64, f64)> {
    let re = regex::Regex::new(
        r"^plan: schedule (tensors|streamed), arena ([0-9]+) bytes, executed ([0-9]+) MACs \(([0-9]+\.[0-9]{2})x the graph's\)$",
    )
    .unwrap();
    text.lines()
        .filter(|l| l.starts_with("plan: "))
        .map(|l| {
            let c = re
                .captures(l)
                .unwrap_or_else(|| panic!("{l:?} is not a plan line"));
            (
                c[1].to_string(),
                c[2].parse().unwrap(),
                c[3].parse().unwrap(),
                c[4].parse().unwrap(),
            )
        })
        .collect()
}

/// The grasp table rows of `detect`'s output (lines starting with a rank).
fn grasp_lines(out: &str) -> Vec<String> {
    out.lines()
        .filter(|l| {
            l.split_whitespace()
                .next()
                .is_some_and(|w| w.parse::<usize>().is_ok())
        })
        .map(str::to_string)
        .collect()
}

#[test]
fn inspect_prints_one_plan_line_per_schedule() {
    let dir = tempfile::tempdir().unwrap();
    let blob = shipped_blob(dir.path(), 224);
    let o = quantize(&[&"inspect", &blob]);
    assert!(o.status.success(), "inspect failed: {}", stderr(&o));
    let text = stdout(&o);
    let plans = plan_lines(&text);
    assert_eq!(plans.len(), 2, "{text}");
    let graph = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 16, 224, 224)).unwrap();
    // --stream-budget adds the budgeted plan and its keep mask.
    let o = quantize(&[&"inspect", &blob, &"--stream-budget", &"1048576"]);
    assert!(o.status.success(), "inspect failed: {}", stderr(&o));
    let within = eca_grasp::stream::stream_plan_within(&graph, 1 << 20).unwrap();
    let line = format!(
        "plan: schedule streamed within 1048576 bytes, arena {} bytes, executed {} MACs ({:.2}x the graph's), keep mask {:#x} (a firmware's FW_KEEP)",
        within.bytes(),
        within.executed_macs(),
        within.executed_macs() as f64 / graph.macs() as f64,
        within.keep_mask()
    );
    assert!(stdout(&o).lines().any(|l| l == line), "{}", stdout(&o));
    let sp = eca_grasp::stream::stream_plan(&graph).unwrap();
    let (ts, ta, tm, tr) = &plans[0];
    assert_eq!(ts, "tensors");
    assert_eq!(*ta, eca_grasp::plan::plan(&graph).bytes());
    assert_eq!(*tm, graph.macs());
    assert_eq!(*tr, 1.0);
    let (ss, sa, sm, sr) = &plans[1];
    assert_eq!(ss, "streamed");
    assert_eq!(*sa, sp.bytes());
    assert_eq!(*sm, sp.executed_macs());
    let ratio = format!("{:.2}", sp.executed_macs() as f64 / graph.macs() as f64);
    assert_eq!(format!("{sr:.2}"), ratio);
    assert!(
        sa < ta,
        "streamed arena {sa} not below the tensor arena {ta}"
    );
    // The note on the input frame, and the totals line is still there.
    let frame = (4 * 224 * 224).to_string();
    assert!(
        text.lines()
            .any(|l| l.contains("streamed arena excludes the input frame") && l.contains(&frame)),
        "{text}"
    );
    assert!(
        text.contains(&format!("{} MACs/frame", graph.macs())),
        "{text}"
    );
}

#[test]
fn detect_gives_the_same_maps_and_grasps_with_both_schedules() {
    let dir = tempfile::tempdir().unwrap();
    // 224: the centred crop of the generated scene holds the object, so there are grasps.
    let blob = shipped_blob(dir.path(), 224);
    let scenes = dir.path().join("scenes");
    let o = quantize(&[
        &"synth", &"--out", &scenes, &"--count", &"1", &"--seed", &"3",
    ]);
    assert!(o.status.success(), "synth failed: {}", stderr(&o));
    let (rgb, depth) = (scenes.join("pcd0000r.png"), scenes.join("pcd0000d.tiff"));
    let camera = |schedule: Option<&str>, frame: &Path| {
        let mut args: Vec<&dyn AsRef<std::ffi::OsStr>> = vec![
            &"detect",
            &"--blob",
            &blob,
            &"--rgb",
            &rgb,
            &"--depth",
            &depth,
            &"--save-frame",
            &frame,
            &"--grasps",
            &"8",
        ];
        if let Some(s) = &schedule {
            args.push(&"--schedule");
            args.push(s);
        }
        let o = quantize(&args);
        assert!(o.status.success(), "detect failed: {}", stderr(&o));
        stdout(&o)
    };
    let (ft, fs, fd) = (
        dir.path().join("t.bin"),
        dir.path().join("s.bin"),
        dir.path().join("d.bin"),
    );
    let tensors = camera(Some("tensors"), &ft);
    let streamed = camera(Some("streamed"), &fs);
    let default = camera(None, &fd);
    // A chosen schedule is named as such; without --schedule the tensor schedule runs (the
    // faster on the host, although the streamed arena is the smaller one at 224).
    assert!(tensors.contains("schedule tensors (arena "), "{tensors}");
    assert!(streamed.contains("schedule streamed (arena "), "{streamed}");
    assert!(
        default.contains("schedule tensors (default; arena "),
        "{default}"
    );
    let crc = crc_line(&tensors);
    assert_eq!(crc_line(&streamed), crc);
    assert_eq!(crc_line(&default), crc);
    let grasps = grasp_lines(&tensors);
    assert!(!grasps.is_empty(), "no grasp in {tensors}");
    assert_eq!(grasp_lines(&streamed), grasps);
    assert_eq!(grasp_lines(&default), grasps);
    // The streamed plan within a budget (here 1 MiB: it keeps three tensors) gives the same
    // maps and grasps, and says its plan; a budget without the streamed schedule is refused.
    let graph = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 16, 224, 224)).unwrap();
    let within = eca_grasp::stream::stream_plan_within(&graph, 1 << 20).unwrap();
    assert_ne!(within.keep_mask(), 0);
    for budgeted in [
        &[
            &"--schedule" as &dyn AsRef<std::ffi::OsStr>,
            &"streamed",
            &"--stream-budget",
            &"1048576",
        ][..],
        &[
            &"--stream-budget" as &dyn AsRef<std::ffi::OsStr>,
            &"1048576",
        ][..],
    ] {
        let mut args: Vec<&dyn AsRef<std::ffi::OsStr>> = vec![
            &"detect",
            &"--blob",
            &blob,
            &"--rgb",
            &rgb,
            &"--depth",
            &depth,
            &"--grasps",
            &"8",
        ];
        args.extend_from_slice(budgeted);
        let o = quantize(&args);
        if budgeted.len() == 2 {
            assert!(!o.status.success());
            assert_eq!(
                stderr(&o).trim(),
                "error: --stream-budget needs --schedule streamed (it sizes the streamed plan)"
            );
            continue;
        }
        assert!(o.status.success(), "detect failed: {}", stderr(&o));
        let text = stdout(&o);
        assert!(
            text.contains(&format!(
                "schedule streamed (arena {} bytes, {:.2}x the graph's MACs, keep mask {:#x})",
                within.bytes(),
                within.executed_macs() as f64 / graph.macs() as f64,
                within.keep_mask()
            )),
            "{text}"
        );
        assert_eq!(crc_line(&text), crc);
        assert_eq!(grasp_lines(&text), grasps);
    }
    let frame = std::fs::read(&ft).unwrap();
    assert_eq!(frame.len(), 4 * 224 * 224);
    assert_eq!(std::fs::read(&fs).unwrap(), frame);
    assert_eq!(std::fs::read(&fd).unwrap(), frame);

    // A saved frame gives the same run through --input-raw with either schedule.
    for (schedule, saved) in [("tensors", &fs), ("streamed", &ft)] {
        let o = quantize(&[
            &"detect",
            &"--blob",
            &blob,
            &"--input-raw",
            saved,
            &"--schedule",
            &schedule,
            &"--grasps",
            &"8",
        ]);
        assert!(o.status.success(), "detect failed: {}", stderr(&o));
        assert_eq!(
            crc_line(&stdout(&o)),
            crc,
            "--input-raw --schedule {schedule}"
        );
        // The same grasps in crop coordinates (a raw frame has no image coordinates).
        let crop_only = |l: &String| l.split_whitespace().take(7).collect::<Vec<_>>().join(" ");
        assert_eq!(
            grasp_lines(&stdout(&o))
                .iter()
                .map(crop_only)
                .collect::<Vec<_>>(),
            grasps.iter().map(crop_only).collect::<Vec<_>>(),
            "--input-raw --schedule {schedule}"
        );
    }
}

#[test]
fn eval_gives_the_same_int8_figures_with_both_schedules() {
    let dir = tempfile::tempdir().unwrap();
    let size = 112;
    let blob = shipped_blob(dir.path(), size);
    let scenes = dir.path().join("scenes");
    let o = quantize(&[
        &"synth", &"--out", &scenes, &"--count", &"2", &"--seed", &"3",
    ]);
    assert!(o.status.success(), "synth failed: {}", stderr(&o));
    let size = size.to_string();
    let eval = |schedule: &str| {
        let json = dir.path().join(format!("eval-{schedule}.json"));
        let o = quantize(&[
            &"eval",
            &"--weights",
            &shipped_weights(),
            &"--blob",
            &blob,
            &"--data",
            &scenes,
            &"--size",
            &size,
            &"--schedule",
            &schedule,
            &"--json",
            &json,
        ]);
        assert!(o.status.success(), "eval failed: {}", stderr(&o));
        let report: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        (stdout(&o), report)
    };
    let (t_out, mut t_json) = eval("tensors");
    let (s_out, mut s_json) = eval("streamed");
    assert!(t_out.lines().any(|l| l.starts_with("int8 ")), "{t_out}");
    assert_eq!(t_json["int8"]["total"], 2, "{t_json}");
    // Each names the schedule it ran, chosen; everything else is the same.
    assert!(t_out.lines().any(|l| l == "schedule: tensors"), "{t_out}");
    assert!(s_out.lines().any(|l| l == "schedule: streamed"), "{s_out}");
    assert_eq!(t_json["schedule"], "tensors", "{t_json}");
    assert_eq!(s_json["schedule"], "streamed", "{s_json}");
    assert_eq!(t_json["schedule_default"], false, "{t_json}");
    assert_eq!(s_json["schedule_default"], false, "{s_json}");
    fn without_schedule(out: &str) -> Vec<&str> {
        out.lines()
            .filter(|l| !l.starts_with("schedule: "))
            .collect()
    }
    assert_eq!(without_schedule(&s_out), without_schedule(&t_out));
    for j in [&mut t_json, &mut s_json] {
        let o = j.as_object_mut().unwrap();
        o.remove("schedule");
        o.remove("schedule_default");
    }
    assert_eq!(s_json, t_json);
}

/// Issue 21 item 8: without `--schedule`, `eval` and `detect` run the tensor schedule (the
/// faster on the host) and say so, "(default)"; the figures and maps are those of
/// `--schedule tensors`.
#[test]
fn eval_and_detect_default_to_the_tensor_schedule_and_say_so() {
    let dir = tempfile::tempdir().unwrap();
    let size = 112;
    let blob = shipped_blob(dir.path(), size);
    let scenes = dir.path().join("scenes");
    let o = quantize(&[
        &"synth", &"--out", &scenes, &"--count", &"1", &"--seed", &"3",
    ]);
    assert!(o.status.success(), "synth failed: {}", stderr(&o));
    let size = size.to_string();
    let weights = shipped_weights();
    let eval = |schedule: Option<&str>| {
        let json = dir
            .path()
            .join(format!("eval-{}.json", schedule.unwrap_or("default")));
        let mut args: Vec<&dyn AsRef<std::ffi::OsStr>> = vec![
            &"eval",
            &"--weights",
            &weights,
            &"--blob",
            &blob,
            &"--data",
            &scenes,
            &"--size",
            &size,
            &"--json",
            &json,
        ];
        if let Some(s) = &schedule {
            args.push(&"--schedule");
            args.push(s);
        }
        let o = quantize(&args);
        assert!(o.status.success(), "eval failed: {}", stderr(&o));
        let report: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        (stdout(&o), report)
    };
    let (d_out, d_json) = eval(None);
    let (t_out, t_json) = eval(Some("tensors"));
    assert!(
        d_out.lines().any(|l| l == "schedule: tensors (default)"),
        "{d_out}"
    );
    assert_eq!(d_json["schedule"], "tensors", "{d_json}");
    assert_eq!(d_json["schedule_default"], true, "{d_json}");
    assert_eq!(
        d_out.replace("schedule: tensors (default)", "schedule: tensors"),
        t_out
    );
    assert_eq!(d_json["images"], t_json["images"]);
    assert_eq!(d_json["int8"], t_json["int8"]);

    // detect: the same default on its model line, and the same maps as --schedule tensors.
    let (rgb, depth) = (scenes.join("pcd0000r.png"), scenes.join("pcd0000d.tiff"));
    let detect = |schedule: Option<&str>| {
        let mut args: Vec<&dyn AsRef<std::ffi::OsStr>> = vec![
            &"detect", &"--blob", &blob, &"--rgb", &rgb, &"--depth", &depth,
        ];
        if let Some(s) = &schedule {
            args.push(&"--schedule");
            args.push(s);
        }
        let o = quantize(&args);
        assert!(o.status.success(), "detect failed: {}", stderr(&o));
        stdout(&o)
    };
    let d = detect(None);
    let t = detect(Some("tensors"));
    let model_line = |out: &str| {
        out.lines()
            .find(|l| l.starts_with("model: "))
            .unwrap_or_else(|| panic!("no model line in {out}"))
            .to_string()
    };
    assert!(
        model_line(&d).contains(", schedule tensors (default; arena "),
        "{d}"
    );
    assert!(!model_line(&t).contains("default"), "{t}");
    assert_eq!(model_line(&d).replace("default; ", ""), model_line(&t));
    assert_eq!(crc_line(&d), crc_line(&t));
    assert_eq!(grasp_lines(&d), grasp_lines(&t));
}

#[test]
fn unknown_schedule_is_a_one_line_error() {
    let (dir, blob) = with_blob();
    let raw = dir.path().join("frame.bin");
    std::fs::write(&raw, vec![0u8; 4 * SIZE * SIZE]).unwrap();
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--input-raw",
        &raw,
        &"--schedule",
        &"bogus",
    ]);
    assert_one_line_error(&o, &["bogus", "--schedule", "tensors", "streamed"]);
    assert!(stdout(&o).is_empty(), "{}", stdout(&o));
    let o = quantize(&[
        &"eval",
        &"--weights",
        &dir.path().join("w.safetensors"),
        &"--blob",
        &blob,
        &"--data",
        &dir.path(),
        &"--schedule",
        &"bogus",
    ]);
    assert_one_line_error(&o, &["bogus", "--schedule"]);
}

/// A generated scene as files: `(rgb.png, depth.tiff, the depth in metres)`.
fn scene_files(dir: &Path) -> (PathBuf, PathBuf, Vec<f32>, (u32, u32)) {
    let scenes = dir.join("scenes");
    let o = quantize(&[
        &"synth", &"--out", &scenes, &"--count", &"1", &"--seed", &"9",
    ]);
    assert!(o.status.success(), "synth failed: {}", stderr(&o));
    let depth = scenes.join("pcd0000d.tiff");
    let d = quantize_tool::cornell::load_depth(&depth).unwrap();
    (
        scenes.join("pcd0000r.png"),
        depth,
        d.data,
        (d.width as u32, d.height as u32),
    )
}

fn write_tiff(path: &Path, w: u32, h: u32, data: &[f32]) {
    let img = quantize_tool::cornell::DepthImage {
        width: w as usize,
        height: h as usize,
        data: data.to_vec(),
    };
    std::fs::write(path, quantize_tool::synth::depth_tiff(&img).unwrap()).unwrap();
}

fn write_png16(path: &Path, w: u32, h: u32, units: &[u16]) {
    let img =
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, units.to_vec()).unwrap();
    img.save_with_format(path, image::ImageFormat::Png).unwrap();
}

#[test]
fn png16_depth_and_camera_files_run_through_the_same_preprocessing() {
    let (dir, blob) = with_blob();
    let (rgb, _, metres, (w, h)) = scene_files(dir.path());
    // The depth as 16-bit millimetres (every 9th pixel no reading), and as the f32 TIFF of
    // exactly the values those counts stand for (NaN where 0).
    let units: Vec<u16> = metres
        .iter()
        .enumerate()
        .map(|(i, &m)| {
            if i % 9 == 0 {
                0
            } else {
                (m * 1000.0).round() as u16
            }
        })
        .collect();
    let png16 = dir.path().join("d16.png");
    write_png16(&png16, w, h, &units);
    let tiff = dir.path().join("d16.tiff");
    let as_metres: Vec<f32> = units
        .iter()
        .map(|&u| if u == 0 { f32::NAN } else { u as f32 * 0.001 })
        .collect();
    write_tiff(&tiff, w, h, &as_metres);
    let run = |depth: &Path, extra: &[&dyn AsRef<std::ffi::OsStr>]| {
        let mut args: Vec<&dyn AsRef<std::ffi::OsStr>> = vec![
            &"detect", &"--blob", &blob, &"--rgb", &rgb, &"--depth", &depth,
        ];
        args.extend_from_slice(extra);
        let o = quantize(&args);
        assert!(o.status.success(), "detect failed: {}", stderr(&o));
        stdout(&o)
    };
    let cam = dir.path().join("frame.egcf");
    let from_png = run(&png16, &[&"--save-camera", &cam]);
    let from_tiff = run(&tiff, &[]);
    assert_eq!(crc_line(&from_png), crc_line(&from_tiff));
    // Another scale is another frame.
    let scaled = run(&png16, &[&"--depth-scale", &"0.0005"]);
    assert_ne!(crc_line(&scaled), crc_line(&from_png));
    // The saved camera-frame file: header + RGB888 + z16, and the same maps when read back.
    let bytes = std::fs::read(&cam).unwrap();
    assert_eq!(
        bytes.len(),
        32 + (w * h * 3) as usize + (w * h * 2) as usize
    );
    let o = quantize(&[&"detect", &"--blob", &blob, &"--camera", &cam]);
    assert!(o.status.success(), "detect --camera failed: {}", stderr(&o));
    assert_eq!(crc_line(&stdout(&o)), crc_line(&from_png));
}

#[test]
fn bad_camera_frames_are_one_line_errors() {
    let (dir, blob) = with_blob();
    let (rgb, depth, metres, (w, h)) = scene_files(dir.path());
    let png = dir.path().join("o.png");
    let detect = |extra: &[&dyn AsRef<std::ffi::OsStr>]| {
        let mut args: Vec<&dyn AsRef<std::ffi::OsStr>> = vec![&"detect", &"--blob", &blob];
        args.extend_from_slice(extra);
        args.extend_from_slice(&[&"--png", &png]);
        quantize(&args)
    };
    // A depth scale of 0, NaN, negative: typed errors from the crate, one line each.
    let units: Vec<u16> = metres.iter().map(|&m| (m * 1000.0) as u16).collect();
    let png16 = dir.path().join("d16.png");
    write_png16(&png16, w, h, &units);
    for s in ["0", "NaN", "-0.001", "inf"] {
        let o = detect(&[&"--rgb", &rgb, &"--depth", &png16, &"--depth-scale", &s]);
        assert_one_line_error(&o, &["depth scale"]);
    }
    // --depth-scale with a float TIFF is refused.
    let o = detect(&[
        &"--rgb",
        &rgb,
        &"--depth",
        &depth,
        &"--depth-scale",
        &"0.001",
    ]);
    assert_one_line_error(&o, &["--depth-scale"]);
    // No valid depth in the crop.
    let blind = dir.path().join("blind.tiff");
    write_tiff(&blind, w, h, &vec![f32::NAN; (w * h) as usize]);
    let o = detect(&[&"--rgb", &rgb, &"--depth", &blind]);
    assert_one_line_error(&o, &["blind.tiff", "no finite depth"]);
    let zeros = dir.path().join("zeros.png");
    write_png16(&zeros, w, h, &vec![0u16; (w * h) as usize]);
    let small_rgb = dir.path().join("small_r.png");
    image::RgbImage::new(16, 16).save(&small_rgb).unwrap();
    let o = detect(&[&"--rgb", &rgb, &"--depth", &zeros]);
    assert_one_line_error(&o, &["zeros.png", "no finite depth"]);
    // A frame smaller than the crop (the model's input is SIZE x SIZE).
    let small_d = dir.path().join("small_d.tiff");
    write_tiff(&small_d, 16, 16, &[0.5; 256]);
    let o = detect(&[&"--rgb", &small_rgb, &"--depth", &small_d]);
    assert_one_line_error(&o, &["does not fit", "16 x 16"]);
    // A camera-frame file cut short, a forged one, and one from an endless device.
    let cam = dir.path().join("f.egcf");
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--rgb",
        &rgb,
        &"--depth",
        &depth,
        &"--save-camera",
        &cam,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let bytes = std::fs::read(&cam).unwrap();
    let cut = dir.path().join("cut.egcf");
    std::fs::write(&cut, &bytes[..bytes.len() - 1]).unwrap();
    let o = detect(&[&"--camera", &cut]);
    assert_one_line_error(&o, &["cut.egcf", "header describes"]);
    let mut forged = bytes.clone();
    forged[8..12].copy_from_slice(&u32::MAX.to_le_bytes());
    let fpath = dir.path().join("forged.egcf");
    std::fs::write(&fpath, &forged).unwrap();
    let o = detect(&[&"--camera", &fpath]);
    assert_one_line_error(&o, &["forged.egcf"]);
    if Path::new("/dev/zero").exists() {
        let o = detect(&[&"--camera", &"/dev/zero"]);
        assert_one_line_error(&o, &["/dev/zero"]);
    }
    // Two frame sources at once.
    let o = detect(&[&"--camera", &cam, &"--rgb", &rgb]);
    assert_one_line_error(&o, &["one frame"]);
    assert_absent(&[&png]);
}

// ---- issue 14: defects found by feeding the binary bad and forged input ----

/// Runs `quantize args` with its stdout a pipe that is closed before the command prints.
fn quantize_closed_stdout(args: &[&dyn AsRef<std::ffi::OsStr>]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_quantize"));
    for a in args {
        c.arg(a);
    }
    let mut child = c
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("running the quantize binary");
    drop(child.stdout.take());
    child.wait_with_output().expect("waiting for quantize")
}

/// Defect 1: a closed stdout pipe (`| head -1`, `| true`) is not a panic, and the files are
/// written all the same.
#[test]
fn a_closed_stdout_is_not_a_panic() {
    let (dir, w) = with_weights();
    let size = SIZE.to_string();
    let scenes = dir.path().join("scenes");
    let out = dir.path().join("m.egq");
    let json = dir.path().join("eval.json");
    let runs: [(&str, Vec<&dyn AsRef<std::ffi::OsStr>>, &Path); 3] = [
        (
            "synth",
            vec![&"synth", &"--out", &scenes, &"--count", &"1"],
            &scenes,
        ),
        (
            "quantize",
            vec![
                &"--weights",
                &w,
                &"--calib-synthetic",
                &"1",
                &"--size",
                &size,
                &"--out",
                &out,
            ],
            &out,
        ),
        (
            "eval",
            vec![
                &"eval",
                &"--weights",
                &w,
                &"--blob",
                &out,
                &"--data",
                &scenes,
                &"--size",
                &size,
                &"--json",
                &json,
            ],
            &json,
        ),
    ];
    for (what, args, file) in runs {
        let o = quantize_closed_stdout(&args);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(0), "{what}: {err}");
        assert!(
            !err.contains("panicked") && !err.contains("Broken pipe"),
            "{what}: {err}"
        );
        assert!(file.exists(), "{what}: {} not written", file.display());
    }
}

/// Defect 2: links in a data folder that lead back to a folder already walked neither loop
/// nor count a sample twice.
#[cfg(unix)]
#[test]
fn symlink_cycles_in_a_data_folder_are_walked_once() {
    let (dir, w) = with_weights();
    let size = SIZE.to_string();
    let d = dir.path().join("d");
    let o = quantize(&[&"synth", &"--out", &d, &"--count", &"1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    for l in ["a", "b", "loop"] {
        std::os::unix::fs::symlink(".", d.join(l)).unwrap();
    }
    let out = dir.path().join("m.egq");
    let o = quantize_calib(&w, &d, &out);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(report_of(&out)).unwrap()).unwrap();
    assert_eq!(report["calibration_images"], 1);
    let json = dir.path().join("eval.json");
    let o = quantize(&[
        &"eval",
        &"--weights",
        &w,
        &"--data",
        &d,
        &"--size",
        &size,
        &"--json",
        &json,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(report["float"]["total"], 1, "{report}");
}

/// Defect 3: a failed write keeps the files that were there before (all or nothing).
#[test]
fn a_failed_write_keeps_the_previous_files() {
    let (dir, blob) = with_blob();
    let w = dir.path().join("w.safetensors");
    let before = std::fs::read(&blob).unwrap();
    // The report cannot be written: the blob of an earlier run must survive.
    std::fs::remove_file(report_of(&blob)).unwrap();
    std::fs::create_dir(report_of(&blob)).unwrap();
    let size = SIZE.to_string();
    let o = quantize(&[
        &"--weights",
        &w,
        &"--calib-synthetic",
        &"3",
        &"--seed",
        &"9",
        &"--size",
        &size,
        &"--out",
        &blob,
    ]);
    assert_one_line_error(&o, &["m.egq.report.json"]);
    assert_eq!(
        std::fs::read(&blob).unwrap(),
        before,
        "the old blob was lost"
    );

    // detect: the PNG cannot be written, so an existing --save-frame file is kept as it was.
    let raw = dir.path().join("frame.bin");
    std::fs::write(&raw, vec![3u8; 4 * SIZE * SIZE]).unwrap();
    let saved = dir.path().join("saved.bin");
    std::fs::write(&saved, b"an older frame").unwrap();
    let png = dir.path().join("o.png");
    std::fs::create_dir(&png).unwrap();
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--input-raw",
        &raw,
        &"--save-frame",
        &saved,
        &"--png",
        &png,
    ]);
    assert_one_line_error(&o, &["o.png"]);
    assert_eq!(std::fs::read(&saved).unwrap(), b"an older frame");
    // No temporary or backup file is left behind.
    let stray: Vec<_> = entries(dir.path())
        .into_iter()
        .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with('.'))
        .collect();
    assert!(stray.is_empty(), "{stray:?}");
}

/// Defect 4: an output that would overwrite an input of `quantize` or `eval` is refused,
/// and the input is left as it was.
#[test]
fn an_output_never_overwrites_an_input() {
    let (dir, blob) = with_blob();
    let w = dir.path().join("w.safetensors");
    let weights_before = std::fs::read(&w).unwrap();
    let o = quantize_synthetic(&w, &w);
    assert_one_line_error(&o, &["w.safetensors", "overwrite"]);
    assert_eq!(std::fs::read(&w).unwrap(), weights_before);

    let calib = dir.path().join("calib");
    let o = quantize(&[&"synth", &"--out", &calib, &"--count", &"1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let image = calib.join("pcd0000r.png");
    let image_before = std::fs::read(&image).unwrap();
    let o = quantize_calib(&w, &calib, &image);
    assert_one_line_error(&o, &["pcd0000r.png", "overwrite"]);
    assert_eq!(std::fs::read(&image).unwrap(), image_before);
    // The same file by another name (`calib/./x`) is refused too.
    let o = quantize_calib(&w, &calib, &calib.join(".").join("pcd0000cpos.txt"));
    assert_one_line_error(&o, &["pcd0000cpos.txt", "overwrite"]);

    let blob_before = std::fs::read(&blob).unwrap();
    let size = SIZE.to_string();
    let o = quantize(&[
        &"eval",
        &"--weights",
        &w,
        &"--blob",
        &blob,
        &"--data",
        &calib,
        &"--size",
        &size,
        &"--json",
        &blob,
    ]);
    assert_one_line_error(&o, &["m.egq", "overwrite"]);
    assert_eq!(std::fs::read(&blob).unwrap(), blob_before);
    let o = quantize(&[
        &"eval",
        &"--weights",
        &w,
        &"--data",
        &calib,
        &"--size",
        &size,
        &"--json",
        &w,
    ]);
    assert_one_line_error(&o, &["w.safetensors", "overwrite"]);
    assert_eq!(std::fs::read(&w).unwrap(), weights_before);
}

/// `blob` with the scale of every tensor in `tensors` set to `scale` and the CRC fixed.
fn forged_scales(blob: &Path, name: &str, tensors: &[usize], scale: f32) -> PathBuf {
    edited_blob(blob, name, |b| {
        for &t in tensors {
            let at = eca_grasp::blob::HEADER_LEN + eca_grasp::blob::TENSOR_QUANT_LEN * t;
            b[at..at + 4].copy_from_slice(&scale.to_le_bytes());
        }
        let n = b.len() - eca_grasp::blob::CRC_LEN;
        let crc = eca_grasp::blob::crc32(&b[..n]);
        b[n..].copy_from_slice(&crc.to_le_bytes());
    })
}

/// Defect 6: a (valid-CRC) blob whose output scales overflow never reports infinite grasps
/// as a success: `detect` and `eval --json` fail with one line and write nothing.
#[test]
fn infinite_results_are_refused() {
    let (dir, blob) = with_blob();
    let outputs = Graph::new(spec()).unwrap().outputs();
    let forged = forged_scales(&blob, "huge.egq", &outputs, 3.4e38);
    let o = quantize(&[&"inspect", &forged]);
    assert_one_line_error(&o, &["huge.egq", "scale"]);
    let raw = dir.path().join("frame.bin");
    std::fs::write(&raw, vec![3u8; 4 * SIZE * SIZE]).unwrap();
    let png = dir.path().join("o.png");
    let o = quantize(&[
        &"detect",
        &"--blob",
        &forged,
        &"--input-raw",
        &raw,
        &"--png",
        &png,
    ]);
    assert_one_line_error(&o, &["huge.egq"]);
    assert!(!stdout(&o).contains("inf"), "{}", stdout(&o));
    assert_absent(&[&png]);

    let scenes = dir.path().join("scenes");
    let o = quantize(&[&"synth", &"--out", &scenes, &"--count", &"2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let json = dir.path().join("eval.json");
    let size = SIZE.to_string();
    let o = quantize(&[
        &"eval",
        &"--weights",
        &dir.path().join("w.safetensors"),
        &"--blob",
        &forged,
        &"--data",
        &scenes,
        &"--size",
        &size,
        &"--json",
        &json,
    ]);
    assert_one_line_error(&o, &["huge.egq"]);
    assert_absent(&[&json]);
}

/// Tensor scales are the blob reader's to check (`SCALE_MIN..=SCALE_MAX`): a valid-CRC blob
/// with a scale below the minimum or above the maximum is refused by `inspect` and `detect`
/// with the reader's one-line error, which names the tensor and the range.
#[test]
fn out_of_range_tensor_scales_are_refused_by_the_reader() {
    let (dir, blob) = with_blob();
    let raw = dir.path().join("frame.bin");
    std::fs::write(&raw, vec![3u8; 4 * SIZE * SIZE]).unwrap();
    let t = Graph::new(spec()).unwrap().outputs()[0];
    for (name, scale) in [
        ("tiny.egq", eca_grasp::quant::SCALE_MIN / 2.0),
        ("big.egq", eca_grasp::quant::SCALE_MAX * 2.0),
    ] {
        let forged = forged_scales(&blob, name, &[t], scale);
        let range = "is outside [1e-12, 1e6]";
        let tensor = format!("tensor {t}: scale");
        let o = quantize(&[&"inspect", &forged]);
        assert_one_line_error(&o, &[name, &tensor, range]);
        let o = quantize(&[&"detect", &"--blob", &forged, &"--input-raw", &raw]);
        assert_one_line_error(&o, &[name, &tensor, range]);
        assert!(stdout(&o).is_empty(), "{}", stdout(&o));
    }
}

/// Defect 7: finite weights whose products overflow are refused, naming the tensor.
#[test]
fn overflowing_weights_are_refused() {
    assert_bad_weights(
        |sd| {
            for v in &mut sd.get_mut("conv1.weight").expect("key present").data {
                *v = 3e38;
            }
        },
        &["conv1"],
    );
}

/// Defect 8: `inspect` escapes control characters of the blob's metadata, so it cannot
/// forge output lines or terminal effects.
#[test]
fn inspect_escapes_control_characters_in_the_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let graph = Graph::new(spec()).unwrap();
    let model = eca_grasp::float_ref::FloatModel::new(graph, &random_sd(4)).unwrap();
    let inputs =
        quantize_tool::synth::scene_inputs(&quantize_tool::synth::scenes(1, 1), 4, SIZE).unwrap();
    let metadata = "x\nblob fake.egq: 1 bytes, format version 1, crc32 00000000 (ok)\u{1b}[2J\r";
    let (bytes, _) = quantize_tool::pipeline::quantize_model(
        &model,
        &inputs,
        quantize_tool::calibrate::Method::MinMax,
        metadata,
    )
    .unwrap();
    let blob = dir.path().join("m.egq");
    std::fs::write(&blob, bytes).unwrap();
    let o = quantize(&[&"inspect", &blob]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert_eq!(
        text.lines().filter(|l| l.starts_with("blob ")).count(),
        1,
        "{text}"
    );
    assert!(!text.contains('\u{1b}') && !text.contains('\r'), "{text:?}");
    let meta: Vec<&str> = text
        .lines()
        .filter(|l| l.starts_with("metadata: "))
        .collect();
    assert_eq!(
        meta,
        ["metadata: x\\nblob fake.egq: 1 bytes, format version 1, crc32 00000000 (ok)\\u{1b}[2J\\r"]
    );
}

/// Defect 10: endless inputs and absurd counts are refused up front, never an unbounded
/// read or allocation.
#[cfg(unix)]
#[test]
fn unbounded_inputs_are_refused() {
    let (dir, blob) = with_blob();
    let zero = Path::new("/dev/zero");
    let o = quantize(&[&"inspect", &zero]);
    assert_one_line_error(&o, &["/dev/zero"]);
    let o = quantize(&[&"detect", &"--blob", &blob, &"--input-raw", &zero]);
    let expected = format!("more than {} bytes", 4 * SIZE * SIZE);
    assert_one_line_error(&o, &["/dev/zero", &expected]);
    let o = quantize(&[&"detect", &"--blob", &zero, &"--input-raw", &zero]);
    assert_one_line_error(&o, &["/dev/zero"]);
    // A header that declares 4 GiB, and a blob with bytes past its declared length.
    let huge = edited_blob(&blob, "huge.egq", |b| {
        b[header::TOTAL_LEN..header::TOTAL_LEN + 4].copy_from_slice(&u32::MAX.to_le_bytes())
    });
    let o = quantize(&[&"inspect", &huge]);
    assert_one_line_error(&o, &["huge.egq", "4294967295"]);
    let long = edited_blob(&blob, "long.egq", |b| b.extend_from_slice(&[0; 16]));
    let o = quantize(&[&"inspect", &long]);
    assert_one_line_error(&o, &["long.egq", "longer than"]);
    let out = dir.path().join("n.egq");
    let w = dir.path().join("w.safetensors");
    let o = quantize(&[
        &"--weights",
        &w,
        &"--calib-synthetic",
        &"1000000",
        &"--out",
        &out,
    ]);
    assert_one_line_error(&o, &["--calib-synthetic", "1000000"]);
    let o = quantize(&[
        &"--weights",
        &zero,
        &"--calib-synthetic",
        &"1",
        &"--out",
        &out,
    ]);
    assert_one_line_error(&o, &["/dev/zero"]);
    let o = quantize(&[
        &"synth",
        &"--out",
        &dir.path().join("s"),
        &"--count",
        &"1000000",
    ]);
    assert_one_line_error(&o, &["--count", "1000000"]);
    let o = quantize(&[&"demo", &"--scenes", &"1000000", &"--no-data"]);
    assert_one_line_error(&o, &["--scenes", "1000000"]);
    assert_absent(&[&out, &dir.path().join("s")]);
}

/// Issue 14 item 6: the same weights, calibration files and options give the same blob bytes
/// in two different folders, and the blob records no folder.
#[test]
fn blobs_are_the_same_from_any_folder() {
    let (dir, w) = with_weights();
    let a = dir.path().join("a").join("calib");
    let o = quantize(&[&"synth", &"--out", &a, &"--count", &"2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let b = dir
        .path()
        .join("elsewhere")
        .join("deeper")
        .join("other-name");
    std::fs::create_dir_all(&b).unwrap();
    for f in entries(&a) {
        std::fs::copy(&f, b.join(f.file_name().unwrap())).unwrap();
    }
    let (out_a, out_b) = (dir.path().join("a.egq"), b.join("m.egq"));
    let o = quantize_calib(&w, &a, &out_a);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = quantize_calib(&w, &b, &out_b);
    assert!(o.status.success(), "{}", stderr(&o));
    let (x, y) = (
        std::fs::read(&out_a).unwrap(),
        std::fs::read(&out_b).unwrap(),
    );
    assert!(x == y, "the two blobs differ");
    let root = dir.path().to_string_lossy();
    let text = String::from_utf8_lossy(&x);
    for folder in [root.as_ref(), "/a/calib", "other-name"] {
        assert!(!text.contains(folder), "the blob records {folder:?}");
    }
    let o = quantize(&[&"inspect", &out_a]);
    assert!(o.status.success(), "{}", stderr(&o));
    let re = regex::Regex::new(
        r"(?m)^metadata: weights=w\.safetensors \(crc64 [0-9a-f]{16}\); calib=2 images pcd0000\.\.pcd0001 \(crc64 [0-9a-f]{16}\); method=mse$",
    )
    .unwrap();
    assert!(re.is_match(&stdout(&o)), "{}", stdout(&o));
    // Other calibration content gives another checksum.
    let o = quantize(&[&"synth", &"--out", &b, &"--count", &"2", &"--seed", &"7"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = quantize_calib(&w, &b, &out_b);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_ne!(std::fs::read(&out_b).unwrap(), x);
}

#[test]
fn unknown_architecture_is_a_one_line_error() {
    let (dir, w) = with_weights();
    let out = dir.path().join("m.egq");
    let o = quantize(&[
        &"--weights",
        &w,
        &"--calib-synthetic",
        &"2",
        &"--arch",
        &"resnet",
        &"--out",
        &out,
    ]);
    assert_one_line_error(&o, &["resnet", "eca-graspnet", "grconvnet3"]);
    assert_absent(&[&out]);
}

// ---- comparing the runtime with another engine: --save-maps, --maps-raw, --json ----

/// CRC-32/ISO-HDLC of `bytes`: `maps-crc32` of a `--save-maps` file.
fn crc32_of(bytes: &[u8]) -> String {
    format!(
        "{:08x}",
        crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC).checksum(bytes)
    )
}

/// Asserts that the `grasps` of a `--json` file are the grasp table rows `printed` (crop
/// coordinates; the table's angle is in degrees, the JSON's in radians), with `crop` the
/// table's image-coordinate offset when it has those columns.
#[track_caller]
fn assert_json_grasps(json: &serde_json::Value, printed: &[String], crop: Option<(f64, f64)>) {
    let grasps = json["grasps"].as_array().expect("a grasps array");
    assert_eq!(grasps.len(), printed.len(), "{json} vs {printed:?}");
    for (i, (g, line)) in grasps.iter().zip(printed).enumerate() {
        let f: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(f.len(), if crop.is_some() { 9 } else { 7 }, "{line:?}");
        assert_eq!(f[0], (i + 1).to_string(), "{line:?}");
        let num = |k: &str| {
            g[k].as_f64()
                .unwrap_or_else(|| panic!("grasp {i}: no number {k:?} in {g}"))
        };
        assert_eq!(
            g["row"].as_i64().map(|r| r.to_string()).as_deref(),
            Some(f[1])
        );
        assert_eq!(
            g["col"].as_i64().map(|c| c.to_string()).as_deref(),
            Some(f[2])
        );
        let deg: f64 = f[3].parse().unwrap();
        assert!(
            (num("angle").to_degrees() - deg).abs() <= 0.0051,
            "angle {} rad vs {deg} deg",
            num("angle")
        );
        assert_eq!(format!("{:.2}", num("length")), f[4], "{line:?}");
        assert_eq!(format!("{:.2}", num("width")), f[5], "{line:?}");
        assert_eq!(format!("{:.4}", num("quality")), f[6], "{line:?}");
        if let Some((top, left)) = crop {
            assert_eq!(format!("{}", num("row") + top), f[7], "{line:?}");
            assert_eq!(format!("{}", num("col") + left), f[8], "{line:?}");
        }
    }
}

/// `--save-maps` writes the 4 x H x W maps the `maps-crc32` line is computed over, and
/// `--maps-raw` of them prints the same grasps and CRC without running the network; `--json`
/// holds what the text says.
#[test]
fn saved_maps_reproduce_the_run_and_json_matches_the_text() {
    let dir = tempfile::tempdir().unwrap();
    // 224: the centred crop of the generated scene holds the object, so there are grasps.
    let blob = shipped_blob(dir.path(), 224);
    let out = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 16, 224, 224))
        .unwrap()
        .output_shape();
    let scenes = dir.path().join("scenes");
    let o = quantize(&[
        &"synth", &"--out", &scenes, &"--count", &"1", &"--seed", &"3",
    ]);
    assert!(o.status.success(), "synth failed: {}", stderr(&o));
    let (rgb, depth) = (scenes.join("pcd0000r.png"), scenes.join("pcd0000d.tiff"));
    let p = |name: &str| dir.path().join(name);
    let (frame, maps, json) = (p("frame.bin"), p("maps.bin"), p("camera.json"));
    let camera_args: [&dyn AsRef<std::ffi::OsStr>; 9] = [
        &"detect",
        &"--blob",
        &blob,
        &"--rgb",
        &rgb,
        &"--depth",
        &depth,
        &"--grasps",
        &"8",
    ];
    let mut args = camera_args.to_vec();
    args.extend_from_slice(&[
        &"--save-frame",
        &frame,
        &"--save-maps",
        &maps,
        &"--json",
        &json,
    ]);
    let o = quantize(&args);
    assert!(o.status.success(), "detect failed: {}", stderr(&o));
    let camera = stdout(&o);
    // The new outputs leave the text as it was.
    let o = quantize(&camera_args);
    assert!(o.status.success(), "detect failed: {}", stderr(&o));
    assert_eq!(stdout(&o), camera);
    let crc = crc_line(&camera);
    let grasps = grasp_lines(&camera);
    assert!(!grasps.is_empty(), "no grasp in {camera}");

    // (a) 4 x H x W bytes whose CRC is the printed one.
    let bytes = std::fs::read(&maps).unwrap();
    assert_eq!(bytes.len(), 4 * out.h * out.w);
    assert_eq!(crc32_of(&bytes), crc);

    // (d) The JSON says what the text says.
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(j["blob"].as_str(), Some(blob.to_str().unwrap()), "{j}");
    assert_eq!(j["arch"], "eca-graspnet", "{j}");
    assert_eq!(j["channels"], 16, "{j}");
    assert_eq!(j["in_channels"], 4, "{j}");
    assert_eq!(
        (j["height"].as_u64(), j["width"].as_u64()),
        (Some(224), Some(224))
    );
    assert_eq!(j["maps_crc32"].as_str(), Some(crc.as_str()), "{j}");
    let input_line = camera.lines().find(|l| l.starts_with("input: ")).unwrap();
    assert_eq!(
        j["source"].as_str(),
        input_line.strip_prefix("input: "),
        "{j}"
    );
    let crop = j["crop"].as_array().expect("a crop [top, left]");
    let (top, left) = (crop[0].as_f64().unwrap(), crop[1].as_f64().unwrap());
    assert!(
        input_line.contains(&format!("at row {top}, col {left}")),
        "{input_line}"
    );
    assert_json_grasps(&j, &grasps, Some((top, left)));

    // (b) The maps fed back: the same grasps (crop coordinates) and CRC, without a network
    // run, and exactly the text of the same frame run through --input-raw.
    let maps_json = p("maps.json");
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--maps-raw",
        &maps,
        &"--grasps",
        &"8",
        &"--json",
        &maps_json,
    ]);
    assert!(
        o.status.success(),
        "detect --maps-raw failed: {}",
        stderr(&o)
    );
    let from_maps = stdout(&o);
    assert_eq!(crc_line(&from_maps), crc);
    let input_line = from_maps
        .lines()
        .find(|l| l.starts_with("input: "))
        .unwrap();
    assert!(
        input_line.contains("maps.bin") && input_line.contains("network not run"),
        "{from_maps}"
    );
    assert!(!from_maps.contains("schedule"), "{from_maps}");
    let crop_only = |l: &String| l.split_whitespace().take(7).collect::<Vec<_>>().join(" ");
    assert_eq!(
        grasp_lines(&from_maps)
            .iter()
            .map(crop_only)
            .collect::<Vec<_>>(),
        grasps.iter().map(crop_only).collect::<Vec<_>>()
    );
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--input-raw",
        &frame,
        &"--grasps",
        &"8",
        &"--save-maps",
        &p("maps2.bin"),
    ]);
    assert!(
        o.status.success(),
        "detect --input-raw failed: {}",
        stderr(&o)
    );
    let from_frame = stdout(&o);
    assert_eq!(std::fs::read(p("maps2.bin")).unwrap(), bytes);
    let table = |t: &str| {
        t.lines()
            .filter(|l| !l.starts_with("model: ") && !l.starts_with("input: "))
            .map(str::to_string)
            .collect::<Vec<_>>()
    };
    assert_eq!(table(&from_maps), table(&from_frame));
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&maps_json).unwrap()).unwrap();
    assert!(j["crop"].is_null(), "{j}");
    assert_eq!(j["maps_crc32"].as_str(), Some(crc.as_str()), "{j}");
    assert_eq!(
        j["source"].as_str(),
        input_line.strip_prefix("input: "),
        "{j}"
    );
    assert_json_grasps(&j, &grasp_lines(&from_maps), None);
}

/// `--save-maps` of a run on the small random model, and `--maps-raw` of those bytes.
#[test]
fn maps_of_the_small_model_round_trip() {
    let (dir, blob) = with_blob();
    let out = Graph::new(spec()).unwrap().output_shape();
    let raw = dir.path().join("frame.bin");
    std::fs::write(&raw, vec![3u8; 4 * SIZE * SIZE]).unwrap();
    let maps = dir.path().join("maps.bin");
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--input-raw",
        &raw,
        &"--save-maps",
        &maps,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let bytes = std::fs::read(&maps).unwrap();
    assert_eq!(bytes.len(), 4 * out.h * out.w);
    let from_frame = stdout(&o);
    let crc = crc_line(&from_frame);
    assert_eq!(crc32_of(&bytes), crc);
    let o = quantize(&[&"detect", &"--blob", &blob, &"--maps-raw", &maps]);
    assert!(o.status.success(), "{}", stderr(&o));
    let from_maps = stdout(&o);
    assert_eq!(crc_line(&from_maps), crc);
    // Everything after the `model:` and `input:` lines is the same ("no grasp" here: a
    // 32 x 32 map lies within the decoder's 20-pixel border).
    let rest = |t: &str| t.lines().skip(2).map(str::to_string).collect::<Vec<_>>();
    assert_eq!(rest(&from_maps), rest(&from_frame));
    assert!(from_maps.contains("network not run"), "{from_maps}");
}

/// (c) `--maps-raw` of the wrong length, or with a frame source or an option that needs a
/// frame or a run: one line, status 2, nothing written, no input overwritten.
#[test]
fn bad_maps_raw_is_a_one_line_error() {
    let (dir, blob) = with_blob();
    let out = Graph::new(spec()).unwrap().output_shape();
    let n = 4 * out.h * out.w;
    let p = |name: &str| dir.path().join(name);
    let (saved, json) = (p("saved.bin"), p("out.json"));
    let maps_raw = |maps: &Path, extra: &[&dyn AsRef<std::ffi::OsStr>]| {
        let mut args: Vec<&dyn AsRef<std::ffi::OsStr>> = vec![
            &"detect",
            &"--blob",
            &blob,
            &"--maps-raw",
            &maps,
            &"--save-maps",
            &saved,
            &"--json",
            &json,
        ];
        args.extend_from_slice(extra);
        quantize(&args)
    };
    let (short, long) = (p("short.bin"), p("long.bin"));
    std::fs::write(&short, vec![0u8; n - 1]).unwrap();
    std::fs::write(&long, vec![0u8; n + 1]).unwrap();
    let (expected, found) = (format!("{n} bytes"), format!("{} bytes", n - 1));
    let o = maps_raw(&short, &[]);
    assert_one_line_error(&o, &["short.bin", &found, &expected]);
    let o = maps_raw(&long, &[]);
    assert_one_line_error(
        &o,
        &["long.bin", &format!("more than {n} bytes"), &expected],
    );
    if Path::new("/dev/zero").exists() {
        let o = maps_raw(Path::new("/dev/zero"), &[]);
        assert_one_line_error(&o, &["/dev/zero", &format!("more than {n} bytes")]);
    }
    let o = maps_raw(&p("absent.bin"), &[]);
    assert_one_line_error(&o, &["absent.bin"]);
    assert_absent(&[&saved, &json]);

    let maps = p("maps.bin");
    std::fs::write(&maps, vec![0u8; n]).unwrap();
    let frame = p("frame.bin");
    std::fs::write(&frame, vec![0u8; 4 * SIZE * SIZE]).unwrap();
    let png = p("o.png");
    for extra in [
        vec![&"--input-raw" as &dyn AsRef<std::ffi::OsStr>, &frame],
        vec![&"--rgb", &frame],
        vec![&"--depth", &frame],
        vec![&"--camera", &frame],
        vec![&"--save-frame", &p("f.bin")],
        vec![&"--save-camera", &p("f.egcf")],
        vec![&"--png", &png],
        vec![&"--png", &png, &"--heatmap"],
        vec![&"--heatmap"],
        vec![&"--schedule", &"tensors"],
    ] {
        let flag = extra[0].as_ref().to_str().unwrap().to_string();
        let o = maps_raw(&maps, &extra);
        assert_one_line_error(&o, &["--maps-raw", &flag]);
        assert!(stdout(&o).is_empty(), "{}", stdout(&o));
    }
    assert_absent(&[&saved, &json, &png, &p("f.bin"), &p("f.egcf")]);

    // An output that names an input is refused, and the input is left as it was.
    let blob_before = std::fs::read(&blob).unwrap();
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--maps-raw",
        &maps,
        &"--save-maps",
        &maps,
    ]);
    assert_one_line_error(&o, &["maps.bin", "overwrite"]);
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--maps-raw",
        &maps,
        &"--json",
        &blob,
    ]);
    assert_one_line_error(&o, &["m.egq", "overwrite"]);
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--input-raw",
        &frame,
        &"--save-maps",
        &frame,
    ]);
    assert_one_line_error(&o, &["frame.bin", "overwrite"]);
    assert_eq!(std::fs::read(&maps).unwrap(), vec![0u8; n]);
    assert_eq!(std::fs::read(&frame).unwrap(), vec![0u8; 4 * SIZE * SIZE]);
    assert_eq!(std::fs::read(&blob).unwrap(), blob_before);

    // A failed write of the JSON keeps no maps file either (all or nothing).
    std::fs::create_dir(&json).unwrap();
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--input-raw",
        &frame,
        &"--save-maps",
        &saved,
        &"--json",
        &json,
    ]);
    assert_one_line_error(&o, &["out.json"]);
    assert_absent(&[&saved]);
    assert!(!stdout(&o).contains("maps-crc32"), "{}", stdout(&o));
}

#[test]
fn export_writes_a_verified_tflite_file_and_refuses_bad_input() {
    let (dir, blob) = with_blob();
    let out = dir.path().join("m.tflite");
    let o = quantize(&[&"export", &"--blob", &blob, &"--tflite", &out]);
    assert!(o.status.success(), "{}", stderr(&o));
    let bytes = std::fs::read(&out).unwrap();
    assert_eq!(&bytes[4..8], b"TFL3");
    let back = quantize_tool::tflite::model::TfModel::from_bytes(&bytes).unwrap();
    assert_eq!(back.inputs.len(), 1);
    assert_eq!(back.outputs.len(), 4);
    assert!(stdout(&o).contains("CONV_2D"), "{}", stdout(&o));

    // A file already at the target survives every failed export.
    let kept = dir.path().join("kept.tflite");
    std::fs::write(&kept, b"keep me").unwrap();
    let flipped = edited_blob(&blob, "flipped.egq", |b| {
        let i = b.len() / 2;
        b[i] ^= 0x40;
    });
    let truncated = edited_blob(&blob, "short.egq", |b| b.truncate(b.len() - 100));
    // A forged blob: valid CRC, every parameter in range, but a requantization multiplier
    // that no f32 filter scale gives, so TFLite would compute other numbers.
    let forged = edited_blob(&blob, "forged.egq", |b| {
        let model = eca_grasp::blob::Model::from_bytes(b).unwrap();
        let off = model.layer(0).unwrap().section(2).as_ptr() as usize - b.as_ptr() as usize;
        b[off] ^= 1;
        eca_grasp::blob::reseal(b);
    });
    assert!(eca_grasp::blob::Model::from_bytes(&std::fs::read(&forged).unwrap()).is_ok());
    for (bad, what) in [
        (&flipped, "CRC"),
        (&truncated, "truncated"),
        (&forged, "multiplier"),
    ] {
        let name = bad.file_name().unwrap().to_str().unwrap();
        let fresh = dir.path().join(format!("{name}.tflite"));
        let o = quantize(&[&"export", &"--blob", bad, &"--tflite", &fresh]);
        assert_one_line_error(&o, &[name, what]);
        assert_absent(&[&fresh]);
        let o = quantize(&[&"export", &"--blob", bad, &"--tflite", &kept]);
        assert_one_line_error(&o, &[name, what]);
        assert_eq!(std::fs::read(&kept).unwrap(), b"keep me");
    }
    // Onto its own input, onto a folder, from a missing blob.
    let before = std::fs::read(&blob).unwrap();
    let o = quantize(&[&"export", &"--blob", &blob, &"--tflite", &blob]);
    assert_one_line_error(&o, &["m.egq"]);
    assert_eq!(std::fs::read(&blob).unwrap(), before);
    let o = quantize(&[&"export", &"--blob", &blob, &"--tflite", &dir.path()]);
    assert_one_line_error(&o, &["folder"]);
    let missing = dir.path().join("absent.egq");
    let o = quantize(&[&"export", &"--blob", &missing, &"--tflite", &out]);
    assert_one_line_error(&o, &["absent.egq"]);
    let names: Vec<String> = entries(dir.path())
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        [
            "flipped.egq",
            "forged.egq",
            "kept.tflite",
            "m.egq",
            "m.egq.report.json",
            "m.tflite",
            "short.egq",
            "w.safetensors"
        ],
        "a failed export left a file behind"
    );
}

#[test]
fn compare_maps_reports_identical_and_differing_maps_and_refuses_bad_ones() {
    let (dir, blob) = with_blob();
    let frame = dir.path().join("frame.bin");
    std::fs::write(&frame, vec![0u8; 4 * SIZE * SIZE]).unwrap();
    let maps = dir.path().join("maps.bin");
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--input-raw",
        &frame,
        &"--save-maps",
        &maps,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let compare = |other: &Path, json: &Path| {
        quantize(&[
            &"detect",
            &"--blob",
            &blob,
            &"--input-raw",
            &frame,
            &"--compare-maps",
            &other,
            &"--json",
            &json,
        ])
    };
    // The runtime's own maps: identical, agreeing.
    let json = dir.path().join("same.json");
    let o = compare(&maps, &json);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("byte-identical maps"), "{}", stdout(&o));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["compare"]["identical"], true);
    assert_eq!(v["compare"]["agree"], true);
    // One byte of the cos map changed by 3 steps.
    let mut bytes = std::fs::read(&maps).unwrap();
    let i = SIZE * SIZE + 5;
    bytes[i] = (bytes[i] as i8).wrapping_add(3) as u8;
    let other = dir.path().join("other.bin");
    std::fs::write(&other, &bytes).unwrap();
    let json = dir.path().join("other.json");
    let o = compare(&other, &json);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("maps differ"), "{}", stdout(&o));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["compare"]["identical"], false);
    assert_eq!(v["compare"]["maps"][1]["differing"], 1);
    assert_eq!(v["compare"]["maps"][1]["max_abs_diff"], 3);
    assert_eq!(v["compare"]["maps"][0]["differing"], 0);
    // A file of the wrong length: one line, nothing written.
    let short = dir.path().join("short.bin");
    std::fs::write(&short, &bytes[..100]).unwrap();
    let json = dir.path().join("short.json");
    let o = compare(&short, &json);
    assert_one_line_error(&o, &["short.bin", "100 bytes"]);
    assert_absent(&[&json]);
    // With --maps-raw it has nothing to compare with.
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--maps-raw",
        &maps,
        &"--compare-maps",
        &maps,
    ]);
    assert_one_line_error(&o, &["--maps-raw", "--compare-maps"]);
}

// ---- issue 24: device nodes, pipes, image sizes, camera files, modes, messages ----

/// Runs `quantize args` with `input` fed to its stdin through a pipe (by a writer thread, so
/// that a child that stops reading early cannot block the test).
fn quantize_stdin(args: &[&dyn AsRef<std::ffi::OsStr>], input: Vec<u8>) -> Output {
    use std::io::Write;
    let mut c = Command::new(env!("CARGO_BIN_EXE_quantize"));
    for a in args {
        c.arg(a);
    }
    let mut child = c
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("running the quantize binary");
    let mut stdin = child.stdin.take().unwrap();
    let writer = std::thread::spawn(move || {
        // A child that stops reading closes the pipe: not the test's failure.
        let _ = stdin.write_all(&input);
    });
    let o = child.wait_with_output().expect("waiting for quantize");
    writer.join().unwrap();
    o
}

/// Runs `sh -c 'umask UMASK; exec quantize ARGS'`.
fn quantize_with_umask(umask: &str, args: &[&dyn AsRef<std::ffi::OsStr>]) -> Output {
    let mut c = Command::new("sh");
    c.arg("-c")
        .arg(format!("umask {umask}; exec \"$0\" \"$@\""))
        .arg(env!("CARGO_BIN_EXE_quantize"));
    for a in args {
        c.arg(a);
    }
    c.output().expect("running sh")
}

/// The file type of `path` (not following a link).
#[cfg(unix)]
fn kind(path: &Path) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    let ft = std::fs::symlink_metadata(path).unwrap().file_type();
    if ft.is_char_device() {
        "char device"
    } else if ft.is_fifo() {
        "fifo"
    } else if ft.is_symlink() {
        "symlink"
    } else if ft.is_file() {
        "file"
    } else {
        "other"
    }
}

/// `mknod PATH c MAJOR MINOR`; false where this user may not make device nodes.
fn mknod(path: &Path, major: u32, minor: u32) -> bool {
    Command::new("mknod")
        .arg(path)
        .arg("c")
        .arg(major.to_string())
        .arg(minor.to_string())
        .status()
        .is_ok_and(|s| s.success())
}

/// Defect 1: a character device or a FIFO named as an output is written through, never
/// replaced by a regular file; `/dev/full` (made here with mknod, never the real one) is a
/// one-line out-of-space error that replaces no regular file; a link to a regular file has
/// that file written and stays a link.
#[cfg(unix)]
#[test]
fn device_nodes_and_fifos_named_as_outputs_are_written_through() {
    let (dir, blob) = with_blob();
    let frame = dir.path().join("frame.bin");
    std::fs::write(&frame, vec![0u8; 4 * SIZE * SIZE]).unwrap();
    let detect = |extra: &[&dyn AsRef<std::ffi::OsStr>]| {
        let mut args: Vec<&dyn AsRef<std::ffi::OsStr>> =
            vec![&"detect", &"--blob", &blob, &"--input-raw", &frame];
        args.extend_from_slice(extra);
        quantize(&args)
    };
    let nodes = dir.path().join("dev");
    std::fs::create_dir(&nodes).unwrap();
    let (null, full) = (nodes.join("null"), nodes.join("full"));
    if mknod(&null, 1, 3) && mknod(&full, 1, 7) {
        for flag in ["--png", "--json", "--save-frame", "--save-maps"] {
            let o = detect(&[&flag, &null]);
            assert!(o.status.success(), "{flag}: {}", stderr(&o));
            assert_eq!(kind(&null), "char device", "{flag} replaced the node");
        }
        // Two outputs on the same device are both written through.
        let o = detect(&[&"--png", &null, &"--json", &null]);
        assert!(o.status.success(), "{}", stderr(&o));
        assert_eq!(kind(&null), "char device");
        // --out of the quantize command: the blob goes through, and no report file is
        // created beside the device (no `null.report.json` in the nodes' folder).
        let w = dir.path().join("w.safetensors");
        let o = quantize_synthetic(&w, &null);
        assert!(o.status.success(), "{}", stderr(&o));
        assert_eq!(kind(&null), "char device");
        assert!(
            stdout(&o).contains("no report file beside it"),
            "{}",
            stdout(&o)
        );
        assert_absent(&[&nodes.join("null.report.json")]);
        // A full device: out of space, exit 2, and the regular output is not written.
        let saved = dir.path().join("saved.bin");
        let o = detect(&[&"--save-frame", &saved, &"--json", &full]);
        assert_one_line_error(&o, &["full", "No space left"]);
        assert_eq!(kind(&full), "char device");
        assert_absent(&[&saved]);
    } else {
        eprintln!("mknod not permitted here: device nodes checked through a FIFO only");
    }
    // A FIFO (what `>(...)` gives): its reader gets the JSON, the FIFO stays a FIFO.
    let fifo = nodes.join("fifo");
    let made = Command::new("mkfifo").arg(&fifo).status().unwrap();
    assert!(made.success());
    let reader = {
        let fifo = fifo.clone();
        std::thread::spawn(move || std::fs::read(&fifo).unwrap())
    };
    let o = detect(&[&"--json", &fifo]);
    assert!(o.status.success(), "{}", stderr(&o));
    let json: serde_json::Value = serde_json::from_slice(&reader.join().unwrap()).unwrap();
    assert!(json["maps_crc32"].is_string(), "{json}");
    assert_eq!(kind(&fifo), "fifo");
    // A link to a regular file: the file is replaced, the link stays a link.
    let real = dir.path().join("real.json");
    std::fs::write(&real, b"old").unwrap();
    let link = dir.path().join("link.json");
    std::os::unix::fs::symlink(&real, &link).unwrap();
    let o = detect(&[&"--json", &link]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(kind(&link), "symlink");
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&real).unwrap()).unwrap();
    assert!(json["maps_crc32"].is_string(), "{json}");
}

/// Defect 2: every input is opened once and its format told from the bytes read, so a pipe
/// works: a 16-bit PNG and a float TIFF depth, the weights, the blob, a camera-frame file and
/// a raw frame given as `/dev/stdin` give what the files give.
#[test]
fn inputs_given_as_pipes_are_read_once() {
    let (dir, blob) = with_blob();
    let (rgb, tiff, metres, (w, h)) = scene_files(dir.path());
    let units: Vec<u16> = metres
        .iter()
        .map(|&m| (m * 1000.0).round() as u16)
        .collect();
    let png16 = dir.path().join("d16.png");
    write_png16(&png16, w, h, &units);
    let cam = dir.path().join("frame.egcf");
    for depth in [&png16, &tiff] {
        let from_file = quantize(&[
            &"detect",
            &"--blob",
            &blob,
            &"--rgb",
            &rgb,
            &"--depth",
            depth,
            &"--save-camera",
            &cam,
        ]);
        assert!(from_file.status.success(), "{}", stderr(&from_file));
        let piped = quantize_stdin(
            &[
                &"detect",
                &"--blob",
                &blob,
                &"--rgb",
                &rgb,
                &"--depth",
                &"/dev/stdin",
            ],
            std::fs::read(depth).unwrap(),
        );
        assert!(
            piped.status.success(),
            "{}: {}",
            depth.display(),
            stderr(&piped)
        );
        assert_eq!(crc_line(&stdout(&piped)), crc_line(&stdout(&from_file)));
        // The camera-frame file through a pipe.
        let piped = quantize_stdin(
            &[&"detect", &"--blob", &blob, &"--camera", &"/dev/stdin"],
            std::fs::read(&cam).unwrap(),
        );
        assert!(piped.status.success(), "{}", stderr(&piped));
        assert_eq!(crc_line(&stdout(&piped)), crc_line(&stdout(&from_file)));
    }
    // The blob and a raw frame through a pipe.
    let frame = dir.path().join("frame.bin");
    std::fs::write(&frame, vec![3u8; 4 * SIZE * SIZE]).unwrap();
    let from_file = quantize(&[&"detect", &"--blob", &blob, &"--input-raw", &frame]);
    assert!(from_file.status.success(), "{}", stderr(&from_file));
    let piped = quantize_stdin(
        &[&"detect", &"--blob", &"/dev/stdin", &"--input-raw", &frame],
        std::fs::read(&blob).unwrap(),
    );
    assert!(piped.status.success(), "{}", stderr(&piped));
    assert_eq!(crc_line(&stdout(&piped)), crc_line(&stdout(&from_file)));
    let piped = quantize_stdin(
        &[&"detect", &"--blob", &blob, &"--input-raw", &"/dev/stdin"],
        std::fs::read(&frame).unwrap(),
    );
    assert!(piped.status.success(), "{}", stderr(&piped));
    assert_eq!(crc_line(&stdout(&piped)), crc_line(&stdout(&from_file)));
    // The weights through a pipe (read for the model and again for the blob's checksum):
    // the same blob bytes as from the file, but for the weights' name in the metadata.
    let weights = dir.path().join("w.safetensors");
    let size = SIZE.to_string();
    let out = dir.path().join("piped.egq");
    let o = quantize_stdin(
        &[
            &"--weights",
            &"/dev/stdin",
            &"--calib-synthetic",
            &"2",
            &"--size",
            &size,
            &"--out",
            &out,
        ],
        std::fs::read(&weights).unwrap(),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let report = quantize(&[&"inspect", &out]);
    assert!(report.status.success(), "{}", stderr(&report));
    let text = stdout(&report);
    let crc = quantize_tool::pipeline::crc64(&std::fs::read(&weights).unwrap());
    assert!(
        text.contains(&format!("weights=stdin (crc64 {crc:016x})")),
        "{text}"
    );
    // And eval, which reads the weights for its default size as well.
    let o = quantize_stdin(
        &[
            &"eval",
            &"--weights",
            &"/dev/stdin",
            &"--blob",
            &blob,
            &"--data",
            &dir.path().join("scenes"),
        ],
        std::fs::read(&weights).unwrap(),
    );
    assert!(o.status.success(), "{}", stderr(&o));
}

/// A PNG of `w x h` pixels of one value (compresses to a few KB whatever its size).
fn write_flat_png(path: &Path, w: u32, h: u32, grey16: Option<u16>) {
    match grey16 {
        Some(v) => write_png16(path, w, h, &vec![v; (w * h) as usize]),
        None => image::RgbImage::from_pixel(w, h, image::Rgb([90, 120, 150]))
            .save_with_format(path, image::ImageFormat::Png)
            .unwrap(),
    }
}

/// Defect 3: an image larger than 4096 x 4096 is refused from its header, before it is
/// decoded and before anything is written.
#[test]
fn images_over_4096_are_refused_before_decoding() {
    let (dir, blob) = with_blob();
    let (rgb, depth) = (dir.path().join("r.png"), dir.path().join("d.png"));
    write_flat_png(&rgb, 5000, 5000, None);
    write_flat_png(&depth, 5000, 5000, Some(700));
    let cam = dir.path().join("big.egcf");
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--rgb",
        &rgb,
        &"--depth",
        &depth,
        &"--save-camera",
        &cam,
    ]);
    assert_one_line_error(&o, &["5000 x 5000", "4096 x 4096"]);
    assert_absent(&[&cam]);
    // One side over is enough.
    let tall = dir.path().join("tall.png");
    write_flat_png(&tall, 64, 4097, None);
    let o = quantize(&[
        &"detect", &"--blob", &blob, &"--rgb", &tall, &"--depth", &depth,
    ]);
    assert_one_line_error(&o, &["tall.png", "64 x 4097"]);
}

/// Defect 4: one limit for `--camera` and `--save-camera`: a camera-frame file whose header
/// gives a frame over 4096 x 4096 is refused, and a 4096 x 4096 frame (the largest)
/// round-trips through --save-camera and --camera, its file being the byte limit.
#[test]
fn save_camera_and_camera_share_one_limit() {
    let (dir, blob) = with_blob();
    // A camera-frame file of a 4100 x 32 frame (small, valid otherwise) is refused too.
    let (fw, fh) = (4100usize, 32usize);
    let colour = vec![100u8; fw * fh * 3];
    let metres: Vec<u8> = (0..fw * fh).flat_map(|_| 0.7f32.to_le_bytes()).collect();
    use eca_grasp::preprocess::{
        encode_camera_file, ColourFormat, ColourImage, DepthFormat, DepthImage, Frame,
    };
    let bytes = encode_camera_file(&Frame {
        colour: Some(ColourImage::new(&colour, fw, fh, ColourFormat::Rgb888).unwrap()),
        depth: Some(DepthImage::new(&metres, fw, fh, DepthFormat::F32Le).unwrap()),
    })
    .unwrap();
    let wide = dir.path().join("wide.egcf");
    std::fs::write(&wide, &bytes).unwrap();
    let o = quantize(&[&"detect", &"--blob", &blob, &"--camera", &wide]);
    assert_one_line_error(&o, &["wide.egcf", "4100 x 32", "4096 x 4096"]);
    // The largest frame, 4096 x 4096 RGB888 + f32 depth, is saved and read back: the one
    // byte limit of both sides is that file's length.
    let n = 4096u32;
    let (rgb, tiff) = (dir.path().join("r4096.png"), dir.path().join("d4096.tiff"));
    write_flat_png(&rgb, n, n, None);
    write_tiff(&tiff, n, n, &vec![0.7f32; (n * n) as usize]);
    let cam = dir.path().join("max.egcf");
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--rgb",
        &rgb,
        &"--depth",
        &tiff,
        &"--save-camera",
        &cam,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let len = std::fs::metadata(&cam).unwrap().len();
    assert_eq!(len, 32 + 3 * 4096 * 4096 + 4 * 4096 * 4096);
    assert_eq!(len, quantize_tool::detect::MAX_CAMERA_FILE);
    let back = quantize(&[&"detect", &"--blob", &blob, &"--camera", &cam]);
    assert!(back.status.success(), "{}", stderr(&back));
    assert_eq!(crc_line(&stdout(&back)), crc_line(&stdout(&o)));
    // One byte more is refused, naming the limit.
    let mut f = std::fs::OpenOptions::new().append(true).open(&cam).unwrap();
    std::io::Write::write_all(&mut f, &[0]).unwrap();
    drop(f);
    let o = quantize(&[&"detect", &"--blob", &blob, &"--camera", &cam]);
    assert_one_line_error(&o, &["max.egcf", &len.to_string()]);
}

/// Defect 5: a camera-frame file whose section size field is wrong (the file length right)
/// is named by that field, with both values, not as "N bytes, its header describes N".
#[test]
fn a_wrong_camera_section_size_names_the_field() {
    let (dir, blob) = with_blob();
    let (rgb, depth, _, _) = scene_files(dir.path());
    let cam = dir.path().join("f.egcf");
    let o = quantize(&[
        &"detect",
        &"--blob",
        &blob,
        &"--rgb",
        &rgb,
        &"--depth",
        &depth,
        &"--save-camera",
        &cam,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let bytes = std::fs::read(&cam).unwrap();
    let field = |b: &[u8], at: usize| u32::from_le_bytes(b[at..at + 4].try_into().unwrap());
    for (at, name) in [(20, "colour bytes field"), (24, "depth bytes field")] {
        let mut bad = bytes.clone();
        let right = field(&bad, at);
        bad[at..at + 4].copy_from_slice(&(right + 4).to_le_bytes());
        let p = dir.path().join("bad.egcf");
        std::fs::write(&p, &bad).unwrap();
        let o = quantize(&[&"detect", &"--blob", &blob, &"--camera", &p]);
        let (said, want) = ((right + 4).to_string(), right.to_string());
        assert_one_line_error(&o, &["bad.egcf", name, &said, &want]);
        let len = bytes.len();
        assert!(
            !stderr(&o).contains(&format!("{len} bytes, its header describes {len}")),
            "{}",
            stderr(&o)
        );
    }
}

/// `png` with a tRNS chunk (a transparent grey value) inserted after its IHDR chunk.
fn with_trns(png: &[u8], grey: u16) -> Vec<u8> {
    const CRC: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);
    // Signature (8) + IHDR (4 length + 4 type + 13 data + 4 CRC).
    let at = 8 + 25;
    assert_eq!(&png[12..16], b"IHDR");
    let mut chunk = Vec::new();
    chunk.extend_from_slice(&2u32.to_be_bytes());
    let mut body = b"tRNS".to_vec();
    body.extend_from_slice(&grey.to_be_bytes());
    chunk.extend_from_slice(&body);
    chunk.extend_from_slice(&CRC.checksum(&body).to_be_bytes());
    [&png[..at], &chunk, &png[at..]].concat()
}

/// Defect 6: a valid 16-bit greyscale depth PNG with a tRNS chunk is accepted, its
/// transparency ignored: the same maps as without the chunk.
#[test]
fn a_png16_depth_with_a_transparency_chunk_is_accepted() {
    let (dir, blob) = with_blob();
    let (rgb, _, metres, (w, h)) = scene_files(dir.path());
    let units: Vec<u16> = metres
        .iter()
        .map(|&m| (m * 1000.0).round() as u16)
        .collect();
    let plain = dir.path().join("d16.png");
    write_png16(&plain, w, h, &units);
    let trns = dir.path().join("d16t.png");
    std::fs::write(&trns, with_trns(&std::fs::read(&plain).unwrap(), units[0])).unwrap();
    let decoded = image::open(&trns).unwrap();
    assert_eq!(decoded.color(), image::ColorType::La16, "the chunk is read");
    let run = |depth: &Path| {
        let o = quantize(&[
            &"detect", &"--blob", &blob, &"--rgb", &rgb, &"--depth", &depth,
        ]);
        assert!(o.status.success(), "{}: {}", depth.display(), stderr(&o));
        crc_line(&stdout(&o))
    };
    assert_eq!(run(&trns), run(&plain));
}

/// Defect 7: `eval --blob` of another input size says so in words (no `NetSpec { .. }`), and
/// without `--size` the blob's size is taken.
#[test]
fn eval_takes_the_size_from_the_blob_and_names_a_mismatch_in_words() {
    let (dir, blob) = with_blob();
    let w = dir.path().join("w.safetensors");
    let scenes = dir.path().join("scenes");
    let o = quantize(&[&"synth", &"--out", &scenes, &"--count", &"2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let eval = |extra: &[&dyn AsRef<std::ffi::OsStr>]| {
        let mut args: Vec<&dyn AsRef<std::ffi::OsStr>> = vec![
            &"eval",
            &"--weights",
            &w,
            &"--blob",
            &blob,
            &"--data",
            &scenes,
        ];
        args.extend_from_slice(extra);
        quantize(&args)
    };
    let o = eval(&[&"--size", &"64"]);
    assert_one_line_error(
        &o,
        &["m.egq", "32 x 32", "64 x 64", "eca-graspnet C=4", "--size"],
    );
    assert!(!stderr(&o).contains("NetSpec"), "{}", stderr(&o));
    let o = eval(&[]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("int8"), "{}", stdout(&o));
}

/// Defect 8: GG-CNN weights with `--arch eca-graspnet` are named as GG-CNN's.
#[test]
fn weights_of_another_architecture_than_arch_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let g = Graph::new(NetSpec::new(Arch::GgCnn, 1, 8, 24, 24)).unwrap();
    let w = dir.path().join("g.safetensors");
    save_state_dict(&StateDict::random(&g, 1), &w).unwrap();
    let out = dir.path().join("m.egq");
    let o = quantize(&[
        &"--weights",
        &w,
        &"--calib-synthetic",
        &"2",
        &"--arch",
        &"eca-graspnet",
        &"--out",
        &out,
    ]);
    assert_one_line_error(
        &o,
        &["g.safetensors", "ggcnn weights", "--arch eca-graspnet"],
    );
    assert!(!stderr(&o).contains("multiples of 12"), "{}", stderr(&o));
    assert_absent(&[&out]);
    let scenes = dir.path().join("scenes");
    let o = quantize(&[&"synth", &"--out", &scenes, &"--count", &"1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = quantize(&[
        &"eval",
        &"--weights",
        &w,
        &"--arch",
        &"grconvnet3",
        &"--data",
        &scenes,
    ]);
    assert_one_line_error(&o, &["g.safetensors", "ggcnn weights", "--arch grconvnet3"]);
}

/// Defect 9: a new output follows the umask (0666 less it); a replaced file keeps its mode.
#[cfg(unix)]
#[test]
fn outputs_follow_the_umask_and_replaced_files_keep_their_mode() {
    use std::os::unix::fs::PermissionsExt;
    let (dir, blob) = with_blob();
    let frame = dir.path().join("frame.bin");
    std::fs::write(&frame, vec![0u8; 4 * SIZE * SIZE]).unwrap();
    let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o7777;
    for (umask, want) in [("022", 0o644), ("077", 0o600), ("002", 0o664)] {
        let json = dir.path().join(format!("new{umask}.json"));
        let o = quantize_with_umask(
            umask,
            &[
                &"detect",
                &"--blob",
                &blob,
                &"--input-raw",
                &frame,
                &"--json",
                &json,
            ],
        );
        assert!(o.status.success(), "{}", stderr(&o));
        assert_eq!(mode(&json), want, "umask {umask}: {:o}", mode(&json));
    }
    // The quantize command's blob and report, too.
    let w = dir.path().join("w.safetensors");
    let out = dir.path().join("new.egq");
    let size = SIZE.to_string();
    let o = quantize_with_umask(
        "022",
        &[
            &"--weights",
            &w,
            &"--calib-synthetic",
            &"2",
            &"--size",
            &size,
            &"--out",
            &out,
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(mode(&out), 0o644);
    assert_eq!(mode(&report_of(&out)), 0o644);
    // Replacing a 0644 file (umask 077) and a 0640 one (umask 000) keeps each mode.
    for (umask, before) in [("077", 0o644), ("000", 0o640)] {
        let json = dir.path().join(format!("old{umask}.json"));
        std::fs::write(&json, b"old").unwrap();
        std::fs::set_permissions(&json, std::fs::Permissions::from_mode(before)).unwrap();
        let o = quantize_with_umask(
            umask,
            &[
                &"detect",
                &"--blob",
                &blob,
                &"--input-raw",
                &frame,
                &"--json",
                &json,
            ],
        );
        assert!(o.status.success(), "{}", stderr(&o));
        assert_ne!(std::fs::read(&json).unwrap(), b"old");
        assert_eq!(mode(&json), before, "{:o}", mode(&json));
    }
}

/// Defect 10: `eval --schedule` without `--blob` is refused, as `--heatmap` without `--png`.
#[test]
fn eval_schedule_needs_a_blob() {
    let (dir, w) = with_weights();
    let scenes = dir.path().join("scenes");
    let o = quantize(&[&"synth", &"--out", &scenes, &"--count", &"1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let size = SIZE.to_string();
    let o = quantize(&[
        &"eval",
        &"--weights",
        &w,
        &"--data",
        &scenes,
        &"--size",
        &size,
        &"--schedule",
        &"streamed",
    ]);
    assert_one_line_error(&o, &["--schedule", "--blob"]);
}

/// `--pack m55` writes the same model with the dense layers' weights as columns: `inspect`
/// shows them, the report counts them, and `detect` (which unpacks the blob for the host's
/// kernels) prints the portable blob's `maps-crc32`; a bad `--pack` value is a one-line error.
#[test]
fn packed_blob_detects_the_portable_blobs_maps() {
    let (dir, w) = with_weights();
    let portable = dir.path().join("p.egq");
    let packed = dir.path().join("m55.egq");
    assert!(quantize_synthetic(&w, &portable).status.success());
    let size = SIZE.to_string();
    let o = quantize(&[
        &"--weights",
        &w,
        &"--precision",
        &"int8",
        &"--calib-synthetic",
        &"2",
        &"--size",
        &size,
        &"--pack",
        &"m55",
        &"--out",
        &packed,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("weights packed for m55"),
        "{}",
        stdout(&o)
    );
    let a = std::fs::read(&portable).unwrap();
    let b = std::fs::read(&packed).unwrap();
    assert_eq!(a.len(), b.len());
    assert_ne!(a, b, "packing changed no byte");
    let o = quantize(&[&"inspect", &packed]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("w:columns"), "{}", stdout(&o));
    let o = quantize(&[&"inspect", &portable]);
    assert!(!stdout(&o).contains("w:columns"), "{}", stdout(&o));
    let raw = dir.path().join("frame.bin");
    std::fs::write(&raw, vec![7u8; 4 * SIZE * SIZE]).unwrap();
    let crcs: Vec<String> = [&portable, &packed]
        .iter()
        .map(|blob| {
            let o = quantize(&[&"detect", &"--blob", blob, &"--input-raw", &raw]);
            assert!(o.status.success(), "{}", stderr(&o));
            crc_line(&stdout(&o))
        })
        .collect();
    assert_eq!(crcs[0], crcs[1]);
    let o = quantize(&[
        &"--weights",
        &w,
        &"--calib-synthetic",
        &"2",
        &"--pack",
        &"m7",
        &"--out",
        &dir.path().join("x.egq"),
    ]);
    assert_one_line_error(&o, &["--pack"]);
}

#[test]
fn the_default_precision_is_auto_within_the_int8_streamed_arena() {
    let (dir, w) = with_weights();
    let size = SIZE.to_string();
    let run = |name: &str, extra: &[&dyn AsRef<std::ffi::OsStr>]| {
        let out = dir.path().join(name);
        let mut args: Vec<&dyn AsRef<std::ffi::OsStr>> = vec![
            &"--weights",
            &w,
            &"--calib-synthetic",
            &"2",
            &"--size",
            &size,
        ];
        args.extend_from_slice(extra);
        args.push(&"--out");
        args.push(&out);
        let o = quantize(&args);
        assert!(o.status.success(), "quantize failed: {}", stderr(&o));
        let json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(report_of(&out)).unwrap()).unwrap();
        (std::fs::read(&out).unwrap(), json)
    };
    let (default, json) = run("default.egq", &[]);
    let int8_streamed = eca_grasp::stream::stream_plan(&Graph::new(spec()).unwrap())
        .unwrap()
        .bytes() as u64;
    assert_eq!(json["precision"].as_str(), Some("auto"), "{json}");
    assert_eq!(
        json["auto"]["schedule"].as_str(),
        Some("streamed"),
        "{json}"
    );
    assert_eq!(
        json["auto"]["budget"].as_u64(),
        Some(int8_streamed),
        "{json}"
    );
    assert!(
        json["streamed_arena_bytes"].as_u64().unwrap() <= int8_streamed,
        "{json}"
    );
    // Random weights: int16 pays somewhere, so the default blob is not the int8 one.
    assert!(json["int16_tensors"].as_u64().unwrap() > 0, "{json}");
    let (explicit, _) = run(
        "explicit.egq",
        &[
            &"--precision",
            &"auto",
            &"--arena-schedule",
            &"streamed",
            &"--arena-budget",
            &"1x",
        ],
    );
    assert_eq!(
        default, explicit,
        "the default is not auto within 1x the streamed arena"
    );
    let (int8, json8) = run("int8.egq", &[&"--precision", &"int8"]);
    assert_ne!(default, int8);
    assert_eq!(json8["int16_tensors"].as_u64(), Some(0));
}
