//! The f32 reference against PyTorch: the published GR-ConvNet3 (RGB-D, C = 16) on three
//! Cornell images, every stored activation and the four raw output maps; plus the
//! state-dict loading and checking error paths.

use eca_grasp::float_ref::{FloatModel, ParamError, StateDict, Tensor};
use eca_grasp::graph::{Arch, Graph, Head, NetSpec, Op, Shape};
use eca_grasp_tests::{max_abs, read_npy_f32, rel_l2, shared_dir};
use quantize_tool::weights::{load_state_dict, save_state_dict, WeightsError};
use std::path::{Path, PathBuf};

/// Largest relative L2 error tolerated against PyTorch. Both sides are f32; ours folds
/// BatchNorm and sums in another order, which moves results by a few ulps per layer
/// (measured ~1e-7 .. 1e-6); 1e-4 still fails on any wrong tap, pad or channel (errors of
/// 1e-2 and more).
const GOLDEN_REL_L2: f64 = 1e-4;

const MODEL: &str = "models/grconvnet3_cornell_rgbd_ch16.safetensors";
const GOLDEN: &str = "golden/grconvnet3-ch16";
const IMAGES: [&str; 3] = ["pcd0100", "pcd0101", "pcd0102"];
/// The activations stored for pcd0100, named as the graph labels its tensors.
const ACTS: [&str; 11] = [
    "bn1", "bn2", "bn3", "res1", "res2", "res3", "res4", "res5", "bn4", "bn5", "conv6",
];

fn head_file(h: Head) -> &'static str {
    match h {
        Head::Pos => "pos",
        Head::Cos => "cos",
        Head::Sin => "sin",
        Head::Width => "width",
    }
}

fn load_model(shared: &Path) -> (Graph, StateDict, FloatModel) {
    let sd = load_state_dict(&shared.join(MODEL)).expect("load the shared model");
    let spec = sd.infer_spec(224, 224).expect("infer spec");
    let g = Graph::new(spec).expect("graph");
    let model = FloatModel::new(g, &sd).expect("model");
    (g, sd, model)
}

fn load_input(dir: &Path, image: &str, g: &Graph) -> Tensor {
    let (shape, data) = read_npy_f32(&dir.join(format!("{image}_input.npy"))).unwrap();
    assert_eq!(shape, vec![4, 224, 224], "{image} input shape");
    Tensor::new(g.input_shape(), data).unwrap()
}

#[test]
fn infer_spec_of_shared_model() {
    let Some(shared) = shared_dir("golden_float") else {
        return;
    };
    let sd = load_state_dict(&shared.join(MODEL)).unwrap();
    assert_eq!(sd.len(), 115);
    let spec = sd.infer_spec(224, 224).unwrap();
    assert_eq!(spec, NetSpec::new(Arch::GrConvNet3, 4, 16, 224, 224));
    sd.check(&Graph::new(spec).unwrap()).unwrap();
    // The ECA-GraspNet graph of the same size rejects it.
    let eca = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 16, 224, 224)).unwrap();
    assert!(sd.check(&eca).is_err());
}

#[test]
fn activations_and_outputs_match_pytorch() {
    let Some(shared) = shared_dir("golden_float") else {
        return;
    };
    let dir = shared.join(GOLDEN);
    let (g, _, model) = load_model(&shared);
    let mut worst = 0f64;
    for image in IMAGES {
        let x = load_input(&dir, image, &g);
        let all = model.forward_all(&x).unwrap();
        if image == "pcd0100" {
            for label in ACTS {
                let t = g
                    .tensor_by_label(label)
                    .unwrap_or_else(|| panic!("label {label}"));
                let (shape, mut want) =
                    read_npy_f32(&dir.join(format!("{image}_act_{label}.npy"))).unwrap();
                let s = g.shape(t);
                assert_eq!(shape, vec![s.c, s.h, s.w], "{label} shape");
                // The golden `bnN` tensors were hooked on the BatchNorm modules, i.e. before
                // the ReLU the graph fuses into the same node; apply it to compare.
                let node = g.producer(t).unwrap();
                if matches!(node.op, Op::Conv { relu: true, .. }) {
                    let negative = want.iter().filter(|v| **v < 0.0).count();
                    println!("{image} act {label:>6}: ReLU applied to the golden tensor ({negative} negative values)");
                    want.iter_mut().for_each(|v| *v = v.max(0.0));
                }
                let e = rel_l2(&all[t].data, &want);
                println!(
                    "{image} act {label:>6} {s}: rel L2 {e:.3e}, max abs {:.3e}",
                    max_abs(&all[t].data, &want)
                );
                assert!(e <= GOLDEN_REL_L2, "{image} {label}: rel L2 {e:.3e}");
                worst = worst.max(e);
            }
        }
        let out = model.forward(&x).unwrap();
        for (i, head) in Head::ALL.into_iter().enumerate() {
            let name = head_file(head);
            let (shape, want) = read_npy_f32(&dir.join(format!("{image}_out_{name}.npy"))).unwrap();
            assert_eq!(shape, vec![224, 224], "{image} {name} shape");
            let got = out.get(head);
            assert_eq!(got.shape, Shape::new(1, 224, 224));
            assert_eq!(got.data, all[g.outputs()[i]].data, "forward == forward_all");
            let e = rel_l2(&got.data, &want);
            println!(
                "{image} out {name:>5}: rel L2 {e:.3e}, max abs {:.3e}",
                max_abs(&got.data, &want)
            );
            assert!(e <= GOLDEN_REL_L2, "{image} {name}: rel L2 {e:.3e}");
            worst = worst.max(e);
        }
    }
    println!("worst rel L2 {worst:.3e} (limit {GOLDEN_REL_L2:.0e})");
}

/// A state dict to corrupt: the shared model when present, else a random one, so these
/// checks always run.
fn some_state_dict() -> (Graph, StateDict) {
    if let Some(shared) = shared_dir("golden_float") {
        let sd = load_state_dict(&shared.join(MODEL)).unwrap();
        let g = Graph::new(sd.infer_spec(224, 224).unwrap()).unwrap();
        return (g, sd);
    }
    let g = Graph::new(NetSpec::new(Arch::GrConvNet3, 4, 16, 224, 224)).unwrap();
    (g, StateDict::random(&g, 42))
}

#[test]
fn check_reports_missing_unexpected_shape_and_nan() {
    let (g, sd) = some_state_dict();
    sd.check(&g).unwrap();

    let mut bad = sd.clone();
    bad.remove("res2.bn1.running_var");
    let e = bad.check(&g).unwrap_err();
    assert_eq!(
        e,
        ParamError::Missing {
            key: "res2.bn1.running_var".into(),
            expected: vec![64]
        }
    );
    let msg = e.to_string();
    assert!(
        msg.contains("res2.bn1.running_var") && msg.contains("[64]"),
        "{msg}"
    );
    assert!(FloatModel::new(g, &bad).is_err());

    let mut bad = sd.clone();
    bad.insert("dropout.weight", vec![3], vec![0.0; 3]).unwrap();
    let e = bad.check(&g).unwrap_err();
    assert_eq!(
        e,
        ParamError::Unexpected {
            key: "dropout.weight".into()
        }
    );
    assert!(e.to_string().contains("dropout.weight"));

    let mut bad = sd.clone();
    bad.insert("conv4.weight", vec![64, 32, 3, 3], vec![0.5; 64 * 32 * 9])
        .unwrap();
    let e = bad.check(&g).unwrap_err();
    assert_eq!(
        e,
        ParamError::Shape {
            key: "conv4.weight".into(),
            expected: vec![64, 32, 4, 4],
            found: vec![64, 32, 3, 3]
        }
    );
    let msg = e.to_string();
    assert!(
        msg.contains("conv4.weight")
            && msg.contains("[64, 32, 4, 4]")
            && msg.contains("[64, 32, 3, 3]"),
        "{msg}"
    );

    let mut bad = sd.clone();
    bad.get_mut("res4.conv2.weight").unwrap().data[17] = f32::NAN;
    let e = bad.check(&g).unwrap_err();
    assert!(
        matches!(&e, ParamError::NonFinite { key, index: 17, .. } if key == "res4.conv2.weight"),
        "{e}"
    );
    assert!(e.to_string().contains("res4.conv2.weight"));
    assert!(FloatModel::new(g, &bad).is_err());

    // All problems at once.
    let mut bad = sd.clone();
    bad.remove("conv1.bias");
    bad.insert("extra", vec![], vec![1.0]).unwrap();
    assert_eq!(bad.problems(&g).len(), 2);
}

fn temp_path(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!(
        "eca-grasp-golden-float-{}-{name}",
        std::process::id()
    ))
}

#[test]
fn load_state_dict_errors() {
    let missing = temp_path("does-not-exist.safetensors");
    let e = load_state_dict(&missing).unwrap_err();
    assert!(matches!(e, WeightsError::Io { .. }), "{e}");
    assert!(e.to_string().contains("does-not-exist.safetensors"), "{e}");

    let garbage = temp_path("garbage.safetensors");
    std::fs::write(&garbage, [0xffu8; 64]).unwrap();
    let e = load_state_dict(&garbage).unwrap_err();
    std::fs::remove_file(&garbage).ok();
    assert!(matches!(e, WeightsError::Format { .. }), "{e}");
    assert!(e.to_string().contains("garbage.safetensors"), "{e}");

    // A written random state dict loads back identical and runs.
    let g = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 8, 32, 32)).unwrap();
    let sd = StateDict::random(&g, 3);
    let path = temp_path("random.safetensors");
    save_state_dict(&sd, &path).unwrap();
    let back = load_state_dict(&path);
    std::fs::remove_file(&path).ok();
    let back = back.unwrap();
    assert_eq!(back, sd);
    assert_eq!(back.infer_spec(32, 32).unwrap(), g.spec());
    FloatModel::new(g, &back).unwrap();
}

/// Process CPU time (user + system) in ms from /proc/self/stat, assuming the usual 100 Hz
/// clock tick; `None` off Linux.
fn cpu_ms() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = &stat[stat.rfind(')')? + 1..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks * 10.0)
}

/// Speed of the float reference at 224 x 224 with random weights (median of 5 frames):
/// `cargo test --release -p eca-grasp-tests --test all golden_float:: -- --ignored --nocapture`.
/// Prints wall time and CPU time per frame (on a shared machine, CPU / threads is the better
/// estimate of the unloaded wall time).
#[test]
#[ignore = "timing; run on demand in --release"]
fn float_speed_224() {
    const FRAMES: usize = 5;
    for (arch, c) in [(Arch::EcaGraspNet, 32), (Arch::GrConvNet3, 16)] {
        let g = Graph::new(NetSpec::new(arch, 4, c, 224, 224)).unwrap();
        let model = FloatModel::new(g, &StateDict::random(&g, 1)).unwrap();
        let x = Tensor::random(g.input_shape(), 2, -1.0, 1.0);
        model.forward(&x).unwrap();
        let (mut wall, mut cpu) = (Vec::new(), Vec::new());
        for _ in 0..FRAMES {
            let c0 = cpu_ms();
            let t0 = std::time::Instant::now();
            model.forward(&x).unwrap();
            wall.push(t0.elapsed().as_secs_f64() * 1e3);
            if let (Some(a), Some(b)) = (c0, cpu_ms()) {
                cpu.push(b - a);
            }
        }
        wall.sort_by(f64::total_cmp);
        cpu.sort_by(f64::total_cmp);
        println!(
            "{arch} C={c} 224x224, {} threads: wall median {:.1} ms (min {:.1}), CPU median {:.0} ms, {:.1} GMAC",
            std::env::var("RAYON_NUM_THREADS")
                .ok()
                .and_then(|s| s.parse().ok())
                .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
            wall[FRAMES / 2],
            wall[0],
            cpu.get(cpu.len() / 2).copied().unwrap_or(f64::NAN),
            g.macs() as f64 / 1e9
        );
    }
}
