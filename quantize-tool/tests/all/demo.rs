//! `quantize demo` end to end in temporary folders with no external data: a random-weight
//! ECA-GraspNet (C = 4) at 64 x 64 passed via `--weights`, 4 generated scenes (2 calibrate,
//! 2 are evaluated). Checks the printed table against the files written.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use crate::common::stdout;
use eca_grasp::float_ref::StateDict;
use eca_grasp::graph::{Arch, Graph, NetSpec};
use quantize_tool::weights::save_state_dict;
use tempfile::TempDir;

/// Input size: small, so that a run takes about a second.
const SIZE: usize = 64;
/// Scenes in all; the demo calibrates on the first half and evaluates the rest.
const SCENES: usize = 4;
/// The overlay's enlargement (demo.rs) and the gap between crop and heat map (overlay.rs),
/// in crop pixels: the PNG must be `2 * (SIZE + 4 + SIZE)` by `2 * SIZE`.
const OVERLAY_SCALE: u32 = 2;
const OVERLAY_GAP: u32 = 4;
/// The exit status of every error (main.rs).
const ERROR_STATUS: i32 = 2;

fn with_weights() -> (TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let spec = NetSpec::new(Arch::EcaGraspNet, 4, 4, SIZE, SIZE);
    let sd = StateDict::random(&Graph::new(spec).unwrap(), 5);
    let w = dir.path().join("w.safetensors");
    save_state_dict(&sd, &w).unwrap();
    (dir, w)
}

fn demo(weights: &Path, out_dir: &Path, extra: &[&dyn AsRef<std::ffi::OsStr>]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_quantize"));
    c.arg("demo")
        .arg("--weights")
        .arg(weights)
        .args(["--scenes", &SCENES.to_string(), "--size", &SIZE.to_string()])
        .arg("--out-dir")
        .arg(out_dir);
    for a in extra {
        c.arg(a);
    }
    c.output().expect("running the quantize binary")
}

#[track_caller]
fn assert_ok(o: &Output) {
    assert!(
        o.status.success(),
        "status {:?}\nstdout {}\nstderr {}",
        o.status,
        stdout(o),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The table row starting with `prefix`: its float and int8 `correct/total` cells.
#[track_caller]
fn row_totals(out: &str, prefix: &str) -> (usize, usize) {
    let line = out
        .lines()
        .find(|l| l.starts_with(prefix))
        .unwrap_or_else(|| panic!("no row {prefix:?} in\n{out}"));
    let fractions: Vec<(usize, usize)> = line
        .split_whitespace()
        .filter_map(|w| {
            let (c, t) = w.split_once('/')?;
            Some((c.parse().ok()?, t.parse().ok()?))
        })
        .collect();
    assert_eq!(fractions.len(), 2, "float and int8 cells in {line:?}");
    for (c, t) in &fractions {
        assert!(c <= t, "{line:?}");
    }
    (fractions[0].1, fractions[1].1)
}

/// The number right after `word` on the line starting with `prefix`.
#[track_caller]
fn number_after(out: &str, prefix: &str, word: &str) -> usize {
    let line = out
        .lines()
        .find(|l| l.starts_with(prefix))
        .unwrap_or_else(|| panic!("no line {prefix:?} in\n{out}"));
    let mut words = line.split_whitespace();
    words.find(|w| *w == word);
    words
        .next()
        .and_then(|w| w.parse().ok())
        .unwrap_or_else(|| panic!("no number after {word:?} in {line:?}"))
}

#[test]
fn demo_prints_the_table_and_writes_blob_report_and_overlay() {
    let (dir, w) = with_weights();
    let out_dir = dir.path().join("out");
    let o = demo(&w, &out_dir, &[&"--no-data"]);
    assert_ok(&o);
    let out = stdout(&o);

    let evaluated = SCENES - SCENES / 2;
    assert_eq!(
        row_totals(&out, "synthetic pcd0002-pcd0003 (seed 1)"),
        (evaluated, evaluated)
    );
    assert!(
        !out.lines().any(|l| l.starts_with("real ")),
        "--no-data printed a real-data row:\n{out}"
    );

    let blob = out_dir.join("model.egq");
    let report = out_dir.join("model.egq.report.json");
    let png = out_dir.join("overlay.png");
    for f in [&blob, &report, &png] {
        assert!(f.is_file(), "{} missing", f.display());
        assert!(
            out.contains(&format!("wrote {}", f.display())),
            "{} not printed in\n{out}",
            f.display()
        );
    }
    // No temporary file left behind.
    assert_eq!(std::fs::read_dir(&out_dir).unwrap().count(), 3);

    let blob_len = std::fs::metadata(&blob).unwrap().len() as usize;
    assert_eq!(number_after(&out, "flash", "blob"), blob_len);
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(json["blob_bytes"].as_u64(), Some(blob_len as u64));
    assert_eq!(json["method"].as_str(), Some("mse"));
    assert_eq!(
        json["calibration_images"].as_u64(),
        Some((SCENES / 2) as u64)
    );
    let arena = number_after(&out, "ram", "arena");
    assert_eq!(json["arena_bytes"].as_u64(), Some(arena as u64));
    // Both schedules' arenas: the streamed one on the line below, from the same report.
    let streamed = out
        .lines()
        .find(|l| l.trim_start().starts_with("arena") && l.contains("streamed schedule"))
        .unwrap_or_else(|| panic!("no streamed arena line in\n{out}"));
    let streamed_bytes: u64 = streamed
        .split_whitespace()
        .nth(1)
        .and_then(|w| w.parse().ok())
        .unwrap_or_else(|| panic!("{streamed:?}"));
    assert_eq!(json["streamed_arena_bytes"].as_u64(), Some(streamed_bytes));
    // The default precision: auto, its streamed arena within the all-int8 one.
    let graph = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 4, SIZE, SIZE)).unwrap();
    let int8_streamed = eca_grasp::stream::stream_plan(&graph).unwrap().bytes() as u64;
    assert_eq!(json["precision"].as_str(), Some("auto"));
    assert_eq!(json["auto"]["schedule"].as_str(), Some("streamed"));
    assert_eq!(json["auto"]["budget"].as_u64(), Some(int8_streamed));
    assert!(streamed_bytes <= int8_streamed, "{out}");
    let int16 = json["int16_tensors"].as_u64().unwrap();
    let precision_line = format!(
        "precision   auto: {int16} of {} tensors int16 (16x8), the streamed schedule's arena within {int8_streamed} bytes",
        graph.tensor_count()
    );
    assert!(
        out.lines().any(|l| l == precision_line),
        "{precision_line:?} not in\n{out}"
    );
    assert!(
        arena <= json["keep_all_bytes"].as_u64().unwrap() as usize,
        "{out}"
    );
    assert!(out
        .lines()
        .any(|l| l.starts_with("compute") && l.contains("GMAC per frame")));
    assert!(out
        .lines()
        .any(|l| l.starts_with("time") && l.contains("total")));

    // The blob is the quantize command's: `inspect` reads it.
    let o = Command::new(env!("CARGO_BIN_EXE_quantize"))
        .arg("inspect")
        .arg(&blob)
        .output()
        .unwrap();
    assert_ok(&o);

    let img = image::open(&png).unwrap();
    let s = SIZE as u32;
    assert_eq!(
        (img.width(), img.height()),
        (OVERLAY_SCALE * (2 * s + OVERLAY_GAP), OVERLAY_SCALE * s)
    );
}

#[test]
fn demo_precision_int8_writes_an_all_int8_blob() {
    let (dir, w) = with_weights();
    let out_dir = dir.path().join("out");
    let o = demo(&w, &out_dir, &[&"--no-data", &"--precision", &"int8"]);
    assert_ok(&o);
    let out = stdout(&o);
    assert!(
        out.lines()
            .any(|l| l.starts_with("precision   int8: 0 of ")),
        "{out}"
    );
    assert!(out.contains("int8 top-1"), "{out}");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.join("model.egq.report.json")).unwrap())
            .unwrap();
    assert_eq!(json["int16_tensors"].as_u64(), Some(0));
    assert!(json.get("auto").is_none(), "{json}");
}

#[test]
fn demo_with_data_adds_a_real_row() {
    let (dir, w) = with_weights();
    let data = dir.path().join("data");
    let count = 2;
    quantize_tool::synth::write_dataset(&data, count, 7).unwrap();
    let o = demo(&w, &dir.path().join("out"), &[&"--data", &data]);
    assert_ok(&o);
    let out = stdout(&o);
    let evaluated = SCENES - SCENES / 2;
    assert_eq!(
        row_totals(&out, "synthetic pcd0002-pcd0003"),
        (evaluated, evaluated)
    );
    assert_eq!(
        row_totals(&out, &format!("real {}", data.display())),
        (count, count)
    );
}

#[test]
fn demo_bad_arguments_fail_with_one_line_and_write_nothing() {
    let (dir, w) = with_weights();
    let out_dir = dir.path().join("out");
    let missing = dir.path().join("nope.safetensors");
    let cases: [(&Path, Vec<&dyn AsRef<std::ffi::OsStr>>, String); 2] = [
        (&missing, vec![], missing.display().to_string()),
        (&w, vec![&"--data", &missing], "--data".to_string()),
    ];
    for (weights, extra, culprit) in cases {
        let o = demo(weights, &out_dir, &extra);
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert_eq!(o.status.code(), Some(ERROR_STATUS), "{err}");
        let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
        assert_eq!(lines.len(), 1, "{err:?}");
        assert!(lines[0].contains(&culprit), "{culprit:?} not in {err:?}");
        assert!(!out_dir.exists(), "{} was created", out_dir.display());
    }
}

/// The README's "demo's output" block, verbatim but for the `time` line (wall-clock figures):
/// `quantize demo` with its defaults (the shipped weights, 8 generated scenes, and the shared
/// Cornell images beside the workspace), run from the workspace root as the README says.
#[test]
#[ignore = "heavy: the shipped model quantized and evaluated on 54 images (about a minute); CI runs it: cargo test -p quantize-tool --test all -- --ignored demo::"]
fn the_readme_demo_block_is_what_demo_prints() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    if !Path::new(quantize_tool::demo::DEFAULT_DATA).is_dir() {
        assert!(
            std::env::var_os("CI").is_none(),
            "{} is absent; CI must have the shared data",
            quantize_tool::demo::DEFAULT_DATA
        );
        eprintln!(
            "NOT RUN: the_readme_demo_block_is_what_demo_prints: {} is absent",
            quantize_tool::demo::DEFAULT_DATA
        );
        return;
    }
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let after = readme
        .split_once("The demo's output")
        .expect("the README's demo section")
        .1;
    let block = after
        .split_once("```text\n")
        .and_then(|(_, b)| b.split_once("```"))
        .expect("a text block after \"The demo's output\"")
        .0;
    let out_dir = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_quantize"))
        .current_dir(&root)
        .arg("demo")
        .arg("--out-dir")
        .arg(out_dir.path())
        .output()
        .unwrap();
    assert_ok(&o);
    let out = stdout(&o);
    let printed: Vec<&str> = out
        .lines()
        .take_while(|l| !l.starts_with("overlay"))
        .collect();
    let stated: Vec<&str> = block.lines().collect();
    assert_eq!(
        printed.len(),
        stated.len(),
        "printed:\n{out}\nREADME:\n{block}"
    );
    for (p, r) in printed.iter().zip(&stated) {
        if r.starts_with("time") {
            assert!(p.starts_with("time"), "{p:?} against {r:?}");
        } else {
            assert_eq!(p, r, "printed:\n{out}\nREADME:\n{block}");
        }
    }
}
