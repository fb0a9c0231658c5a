//! The README's blob sizes (the four-network table's "flash: blob" row), made the way the
//! firmware runs make their blobs (`firmware-example/run-qemu.sh`: `quantize synth --count 4
//! --seed 7`, then `quantize --weights W --calib SYNTH --size S --precision int8`, the
//! script's default precision). A blob carries its provenance line as metadata (weights file
//! name and checksum, calibration set, method), so its size is the model's bytes plus that
//! line: the same recipe gives the same size, another calibration another (the demo's blob of
//! the same model, calibrated on 8 generated scenes, is 418,584 bytes with the default
//! precision, `auto`, and 416,008 with `--precision int8`: its README block is checked by
//! quantize-tool's demo test).

use std::path::PathBuf;

use eca_grasp_tests::{shared_dir, workspace_root};
use quantize_tool::calibrate::DEFAULT_METHOD;
use quantize_tool::pipeline::{self, CalibSource, QuantizeConfig};

/// (weights, in the repository or in the shared folder; input size; the README's bytes).
const STATED: [(&str, bool, usize, usize); 4] = [
    ("models/eca-graspnet-c16.safetensors", false, 112, 416_024),
    (
        "models/grconvnet3_cornell_rgbd_ch16.safetensors",
        true,
        224,
        489_096,
    ),
    ("models/ggcnn_cornell_depth.safetensors", true, 300, 64_904),
    ("models/ggcnn2_cornell_depth.safetensors", true, 300, 70_216),
];

#[test]
#[ignore = "heavy: four models quantized (about a minute); CI runs it: cargo test -p eca-grasp-tests --test all -- --ignored readme_blob_sizes::"]
fn blob_sizes_are_the_readme_figures() {
    let Some(shared) = shared_dir("readme_blob_sizes") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let synth = dir.path().join("synth");
    quantize_tool::synth::write_dataset(&synth, 4, 7).expect("generated calibration scenes");
    for (i, (weights, in_shared, size, stated)) in STATED.into_iter().enumerate() {
        let weights: PathBuf = if in_shared {
            shared.join(weights)
        } else {
            workspace_root().join(weights)
        };
        let cfg = QuantizeConfig {
            weights: weights.clone(),
            calib: CalibSource::Dir(synth.clone()),
            out: dir.path().join(format!("m{i}.egq")),
            arch: None,
            size,
            method: DEFAULT_METHOD,
            pack: eca_grasp::blob::Packing::Portable,
            precision: quantize_tool::precision::PrecisionMode::Int8,
            arena_budget: None,
            arena_schedule: quantize_tool::schedule::Schedule::Tensors,
            weight_rounding: quantize_tool::pipeline::WeightRounding::Nearest,
        };
        let report = pipeline::run(&cfg).expect("quantize");
        let on_disk = std::fs::metadata(&cfg.out).unwrap().len() as usize;
        eprintln!("{}: blob {on_disk} bytes", weights.display());
        assert_eq!(report.blob_bytes, on_disk);
        assert_eq!(
            on_disk,
            stated,
            "{}: blob size differs from the README's four-network table",
            weights.display()
        );
    }
}
