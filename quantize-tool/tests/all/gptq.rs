//! `--weight-rounding gptq|gptq-sequential`: GPTQ's int8 weight codes on the blob's grid. Its blobs keep the
//! nearest blobs' scales, biases and multipliers, differ only in convolution codes, run to the same maps on
//! both schedules, and with int16 activations lower the output error on their calibration
//! images; the CLI records
//! the choice in the report and the blob's metadata.

use eca_grasp::blob::Model;
use eca_grasp::float_ref::{FloatModel, StateDict, Tensor};
use eca_grasp::graph::{Arch, Graph, NetSpec, Op};
use quantize_tool::calibrate::Method;
use quantize_tool::engine::Int8Engine;
use quantize_tool::pipeline::{quantize_model_rounded, WeightRounding};
use quantize_tool::precision::{output_error, PrecisionMode};
use quantize_tool::schedule::Schedule;

use crate::common::{model_and_inputs, quantize, stderr};

fn blob(m: &FloatModel, x: &[Tensor], mode: PrecisionMode, r: WeightRounding) -> Vec<u8> {
    quantize_model_rounded(m, x, Method::MinMax, mode, None, r, "t")
        .unwrap()
        .blob
}

/// On all four architectures (random weights, generated scenes), int8 and int16: the GPTQ
/// blob has the nearest blob's tensor parameters and weight scales, other codes in some
/// convolutions, the same maps on both schedules, and, int16, a lower output error on the
/// calibration images.
#[test]
fn gptq_blobs_keep_the_grid_run_on_both_schedules_and_lower_the_error() {
    for (k, spec) in [
        NetSpec::new(Arch::EcaGraspNet, 4, 4, 32, 32),
        NetSpec::new(Arch::GrConvNet3, 4, 4, 32, 32),
        NetSpec::new(Arch::GgCnn, 1, 4, 36, 36),
        NetSpec::new(Arch::GgCnn2, 1, 4, 32, 32),
    ]
    .into_iter()
    .enumerate()
    {
        let (model, inputs) = model_and_inputs(spec, 50 + k as u64);
        let graph = *model.graph();
        let outs = graph.outputs();
        let floats: Vec<[Vec<f32>; 4]> = inputs
            .iter()
            .map(|x| {
                let all = model.forward_all(x).unwrap();
                [0, 1, 2, 3].map(|h| all[outs[h]].data.clone())
            })
            .collect();
        for (mode, rounding) in [
            (PrecisionMode::Int8, WeightRounding::Gptq),
            (PrecisionMode::Int16, WeightRounding::Gptq),
            (PrecisionMode::Int8, WeightRounding::GptqSequential),
            (PrecisionMode::Int16, WeightRounding::GptqSequential),
        ] {
            let near = blob(&model, &inputs, mode, WeightRounding::Nearest);
            let gptq = blob(&model, &inputs, mode, rounding);
            let (a, b) = (
                Model::from_bytes(&near).unwrap(),
                Model::from_bytes(&gptq).unwrap(),
            );
            let mut changed = 0;
            for (i, n) in graph.nodes().iter().enumerate() {
                assert_eq!(a.tensor_quant(i + 1), b.tensor_quant(i + 1), "{spec:?}");
                if let Op::Conv { .. } = n.op {
                    let (la, lb) = (a.layer(i).unwrap(), b.layer(i).unwrap());
                    // Bias, multipliers, shifts and clamps: the same; only the codes move.
                    assert_eq!(la.sections()[1..], lb.sections()[1..], "{spec:?} node {i}");
                    assert_eq!(la.scalars(), lb.scalars(), "{spec:?} node {i}");
                    changed += (la.weights() != lb.weights()) as usize;
                }
            }
            assert!(changed > 0, "{spec:?} {mode} {rounding:?}: no code changed");
            let mut tensors = Int8Engine::with_schedule(&gptq, Schedule::Tensors).unwrap();
            let mut streamed = Int8Engine::with_schedule(&gptq, Schedule::Streamed).unwrap();
            for x in &inputs {
                let want = tensors.run(x, |_, _| {}).unwrap();
                let got = streamed.run(x, |_, _| {}).unwrap();
                assert!(
                    got.maps == want.maps,
                    "{spec:?} {mode} {rounding:?}: other maps"
                );
            }
            let (en, eg) = (
                output_error(&near, &inputs, &floats).unwrap(),
                output_error(&gptq, &inputs, &floats).unwrap(),
            );
            eprintln!("{spec:?} {mode}: output error nearest {en:e}, {rounding:?} {eg:e}");
            // With int16 activations the weights' error is what is left; with int8 ones the
            // activations' rounding can outweigh what GPTQ saves (GG-CNN here: 2.1e-4
            // against 1.6e-4), so only int16 is held to it.
            if mode == PrecisionMode::Int16 {
                assert!(
                    eg < en,
                    "{spec:?} {mode}: {rounding:?} {eg:e} against nearest {en:e}"
                );
            }
        }
    }
}

/// `quantize --weight-rounding gptq` writes its choice into the report and the blob's
/// metadata, and gives other bytes than the default.
#[test]
fn the_cli_records_the_weight_rounding() {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("w.safetensors");
    let graph = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 4, 32, 32)).unwrap();
    quantize_tool::weights::save_state_dict(&StateDict::random(&graph, 3), &w).unwrap();
    let mut blobs = Vec::new();
    for r in ["nearest", "gptq", "gptq-sequential"] {
        let out = dir.path().join(format!("{r}.egq"));
        let o = quantize(&[
            &"--weights",
            &w,
            &"--calib-synthetic",
            &"2",
            &"--size",
            &"32",
            &"--weight-rounding",
            &r,
            &"--out",
            &out,
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let report: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(quantize_tool::pipeline::report_path(&out)).unwrap(),
        )
        .unwrap();
        assert_eq!(report["weight_rounding"], r);
        let bytes = std::fs::read(&out).unwrap();
        let meta = Model::from_bytes(&bytes).unwrap().metadata().to_string();
        let named = meta
            .split("; ")
            .any(|f| f == format!("weight-rounding={r}"));
        assert_eq!(named, r != "nearest", "{meta}");
        blobs.push(bytes);
    }
    assert_ne!(blobs[0], blobs[1]);
    assert_ne!(blobs[1], blobs[2]);
}

/// The GPTQ blobs are the same bytes on one thread and on four (`RAYON_NUM_THREADS`): the
/// blob depends on the weights, the images and the options only.
#[test]
fn gptq_blobs_do_not_depend_on_the_threads() {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("w.safetensors");
    let graph = Graph::new(NetSpec::new(Arch::GgCnn2, 1, 4, 32, 32)).unwrap();
    quantize_tool::weights::save_state_dict(&StateDict::random(&graph, 9), &w).unwrap();
    for r in ["gptq", "gptq-sequential"] {
        let blobs: Vec<Vec<u8>> = ["1", "4"]
            .iter()
            .map(|threads| {
                let out = dir.path().join(format!("{r}-{threads}.egq"));
                let o = std::process::Command::new(env!("CARGO_BIN_EXE_quantize"))
                    .env("RAYON_NUM_THREADS", threads)
                    .args([
                        "--calib-synthetic",
                        "3",
                        "--size",
                        "32",
                        "--precision",
                        "int16",
                    ])
                    .args(["--arch", "ggcnn2", "--weight-rounding", r, "--weights"])
                    .arg(&w)
                    .arg("--out")
                    .arg(&out)
                    .output()
                    .unwrap();
                assert!(o.status.success(), "{}", stderr(&o));
                std::fs::read(&out).unwrap()
            })
            .collect();
        assert!(blobs[0] == blobs[1], "{r}: other bytes on 1 and 4 threads");
    }
}
