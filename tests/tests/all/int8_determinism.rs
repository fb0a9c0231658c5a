//! Determinism of the int8 path: the quantizer gives the same blob for the same model and
//! calibration data, and the same blob and frame give identical bytes, in every intermediate
//! tensor, the four output maps and the decoded grasps, across repeated runs, across fresh
//! engines (new arenas) and across the reference and optimized kernel backends.
//!
//! Small random-weight models of both architectures always run; the published GR-ConvNet3
//! (with `../shared`) and the project's ECA-GraspNet C = 16 (when the repository ships it) run
//! at their real size, 224 x 224, calibrated on generated scenes.

use std::path::Path;
use std::time::Instant;

use eca_grasp::float_ref::{FloatModel, Tensor};
use eca_grasp::graph::{Arch, TensorId};
use eca_grasp::kernels::{Backend, Optimized, Reference};
use eca_grasp_tests::{shared_dir, synthetic_model, workspace_root};
use quantize_tool::calibrate::Method;
use quantize_tool::eval::load_float_model;
use quantize_tool::pipeline::quantize_model;
use quantize_tool::quantize::{Int8Engine, Int8Frame};
use quantize_tool::synth;

/// Every tensor a run wrote (in order) and its result.
struct Trace {
    tensors: Vec<(TensorId, Vec<i8>)>,
    frame: Int8Frame,
}

fn trace<B: Backend>(engine: &mut Int8Engine<'_>, frame: &[i8]) -> Trace {
    let mut tensors = Vec::new();
    let out = engine
        .run_raw::<B>(frame, |t, data| tensors.push((t, data.to_vec())))
        .expect("int8 run");
    Trace {
        tensors,
        frame: out,
    }
}

/// Asserts two traces are byte-identical, naming the first tensor that differs.
fn assert_same(what: &str, engine: &Int8Engine<'_>, a: &Trace, b: &Trace) {
    let g = engine.model().graph();
    assert_eq!(
        a.tensors.len(),
        g.len(),
        "{what}: one observed tensor per node"
    );
    assert_eq!(a.tensors.len(), b.tensors.len(), "{what}: tensor count");
    for ((ta, da), (tb, db)) in a.tensors.iter().zip(&b.tensors) {
        assert_eq!(ta, tb, "{what}: tensor order");
        if da != db {
            let n = da.iter().zip(db).filter(|(x, y)| x != y).count();
            panic!(
                "{what}: tensor {ta} ({}) differs in {n} of {} bytes",
                g.node(ta - 1).label,
                da.len()
            );
        }
    }
    for (i, (ma, mb)) in a.frame.maps.iter().zip(&b.frame.maps).enumerate() {
        assert!(ma == mb, "{what}: output map {i} differs");
    }
    assert_eq!(
        a.frame.maps_crc32(),
        b.frame.maps_crc32(),
        "{what}: maps CRC"
    );
    // Grasps: bit-identical floats (decoded from identical int8 maps by the same code).
    let bits = |f: &Int8Frame| -> Vec<[u32; 6]> {
        f.grasps
            .iter()
            .map(|g| [g.row, g.col, g.angle, g.length, g.width, g.quality].map(|v| v.to_bits()))
            .collect()
    };
    assert_eq!(bits(&a.frame), bits(&b.frame), "{what}: decoded grasps");
}

/// Quantizes `model` twice (same blob expected), then checks runs and backends on the frames
/// of `inputs`.
fn check_model(name: &str, model: &FloatModel, calib: &[Tensor], inputs: &[Tensor]) -> usize {
    let t0 = Instant::now();
    let method = Method::Percentile(99.99);
    let (blob, _) = quantize_model(model, calib, method, name).expect("quantize");
    let (again, _) = quantize_model(model, calib, method, name).expect("quantize again");
    assert!(
        blob == again,
        "{name}: quantizing twice gave different blobs"
    );
    let mut engine = Int8Engine::new(&blob).expect("engine");
    let mut fresh = Int8Engine::new(&blob).expect("second engine");
    let mut grasps = 0;
    for (k, input) in inputs.iter().enumerate() {
        let frame = engine.quantize_frame(input).expect("quantize frame");
        let first = trace::<Optimized>(&mut engine, &frame);
        let second = trace::<Optimized>(&mut engine, &frame);
        assert_same(
            &format!("{name} frame {k}: optimized, run 1 vs 2"),
            &engine,
            &first,
            &second,
        );
        let other = trace::<Optimized>(&mut fresh, &frame);
        assert_same(
            &format!("{name} frame {k}: optimized, fresh engine"),
            &engine,
            &first,
            &other,
        );
        let reference = trace::<Reference>(&mut engine, &frame);
        assert_same(
            &format!("{name} frame {k}: optimized vs reference"),
            &engine,
            &first,
            &reference,
        );
        // Not a trivial agreement: the frame drives the network off its zero points.
        let varied = first
            .tensors
            .iter()
            .filter(|(_, d)| d.iter().any(|&v| v != d[0]))
            .count();
        assert!(
            varied * 2 >= first.tensors.len(),
            "{name}: only {varied} of {} tensors are non-constant",
            first.tensors.len()
        );
        grasps += first.frame.grasps.len();
        eprintln!(
            "{name} frame {k}: maps CRC-32 {:08x}, {} grasps, identical across runs and backends",
            first.frame.maps_crc32(),
            first.frame.grasps.len()
        );
    }
    eprintln!("{name}: {:.1} s", t0.elapsed().as_secs_f64());
    grasps
}

#[test]
fn small_random_models_are_deterministic() {
    let mut grasps = 0;
    for (arch, size) in [
        (Arch::EcaGraspNet, 64),
        (Arch::GrConvNet3, 64),
        (Arch::EcaGraspNet, 96),
        (Arch::GrConvNet3, 96),
    ] {
        let m = synthetic_model(arch, 8, size, 1, (2, 4, 3)).expect("synthetic model");
        let inputs: Vec<Tensor> = m.eval.iter().map(|p| p.input.clone()).collect();
        grasps += check_model(&format!("{arch} C=8 {size}"), &m.model, &m.calib, &inputs);
    }
    // The decoder ran on real peaks, not only on maps without any grasp.
    assert!(grasps > 0, "no frame produced a grasp");
}

/// A real model at 224 x 224, calibrated on generated scenes, on one generated frame.
fn check_real(name: &str, weights: &Path) {
    let model = load_float_model(weights, None, 224).expect("load the model");
    let c = model.graph().spec().in_channels;
    let calib = synth::scene_inputs(&synth::scenes(3, 5), c, 224).expect("scenes");
    let frame = synth::scene_inputs(&synth::scenes(1, 6), c, 224).expect("scene");
    check_model(name, &model, &calib, &frame);
}

#[test]
#[ignore = "heavy: a published or shipped model at 224 x 224, many runs (tens of seconds); CI runs it: cargo test -p eca-grasp-tests --test all -- --ignored int8_determinism::"]
fn grconvnet3_224_is_deterministic() {
    let Some(shared) = shared_dir("int8_determinism") else {
        return;
    };
    check_real(
        "grconvnet3-ch16 224",
        &shared.join("models/grconvnet3_cornell_rgbd_ch16.safetensors"),
    );
}

#[test]
#[ignore = "heavy: a published or shipped model at 224 x 224, many runs (tens of seconds); CI runs it: cargo test -p eca-grasp-tests --test all -- --ignored int8_determinism::"]
fn eca_graspnet_c16_224_is_deterministic() {
    // The weights are committed in models/: their absence is a broken checkout, a failure.
    let weights = workspace_root().join("models/eca-graspnet-c16.safetensors");
    assert!(
        weights.is_file(),
        "eca_graspnet_c16_224_is_deterministic: {} is missing; it is committed in the \
         repository (models/README.md), so the checkout is incomplete",
        weights.display()
    );
    check_real("eca-graspnet-c16 224", &weights);
}
