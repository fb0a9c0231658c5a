//! The f32 reference on the project's own ECA-GraspNet weights (`models/`) against the
//! PyTorch golden files `training/export.py` wrote beside them (generated inputs, no Cornell
//! data, so this always runs).

use std::path::Path;

use eca_grasp::float_ref::{FloatModel, Tensor};
use eca_grasp::graph::{Graph, Shape};
use eca_grasp_tests::{read_npy_f32, rel_l2, workspace_root};
use quantize_tool::weights::load_state_dict;

/// float32 summation order differs between PyTorch and our GEMM tiling; 1e-4 relative L2 is
/// the bound the issue sets for that.
const MAX_REL_L2: f64 = 1e-4;

fn check_case(sd: &eca_grasp::float_ref::StateDict, dir: &Path) {
    let (shape, data) = read_npy_f32(&dir.join("input.npy")).expect("input.npy");
    let (c, h, w) = (shape[0], shape[1], shape[2]);
    let spec = sd.infer_spec(h, w).expect("spec from keys");
    assert_eq!(spec.in_channels, c);
    let graph = Graph::new(spec).expect("graph");
    let model = FloatModel::new(graph, sd).expect("model");
    let input = Tensor::new(Shape::new(c, h, w), data).expect("input tensor");
    let all = model.forward_all(&input).expect("forward");
    let mut checked = 0;
    for entry in std::fs::read_dir(dir).expect("case dir") {
        let path = entry.expect("entry").path();
        let name = path.file_stem().unwrap().to_string_lossy().to_string();
        let (label, channels) = if let Some(head) = name.strip_prefix("out_") {
            (format!("{head}_output"), None)
        } else if let Some(act) = name.strip_prefix("act_") {
            match act.split_once("_c") {
                Some((l, range)) => {
                    let (a, b) = range.split_once('-').expect("channel range a-b");
                    (
                        l.to_string(),
                        Some((a.parse::<usize>().unwrap(), b.parse::<usize>().unwrap())),
                    )
                }
                None => (act.to_string(), None),
            }
        } else {
            continue;
        };
        let t = graph
            .tensor_by_label(&label)
            .unwrap_or_else(|| panic!("{}: no tensor labelled {label}", path.display()));
        let ours = &all[t];
        let plane = ours.shape.h * ours.shape.w;
        let ours = match channels {
            Some((a, b)) => &ours.data[a * plane..(b + 1) * plane],
            None => &ours.data[..],
        };
        let (_, golden) = read_npy_f32(&path).expect("golden npy");
        let e = rel_l2(ours, &golden);
        eprintln!(
            "{} {name}: rel L2 {e:.2e}",
            dir.file_name().unwrap().to_string_lossy()
        );
        assert!(
            e <= MAX_REL_L2,
            "{}: rel L2 {e:.2e} > {MAX_REL_L2:e}",
            path.display()
        );
        checked += 1;
    }
    assert!(
        checked >= 4,
        "{}: only {checked} golden tensors found",
        dir.display()
    );
}

#[test]
fn float_reference_matches_pytorch_on_shipped_eca_weights() {
    let models = workspace_root().join("models");
    let sd =
        load_state_dict(&models.join("eca-graspnet-c16.safetensors")).expect("shipped weights");
    for case in ["small", "case0", "case1"] {
        check_case(&sd, &models.join("golden-eca-c16").join(case));
    }
}
