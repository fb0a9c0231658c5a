//! `quantize export`: the TFLite file read back (through planus's verifying reader, which
//! is independent of the writer's code path) holds the blob's numbers, for all four
//! architectures, on random weights and on the shipped weights; forged blobs are refused.
//!
//! The numerical check against TFLite's own kernels (LiteRT) is `tools/npu/litert_check.py`,
//! run by `.ci/litert.sh`; it needs Python, which `cargo test` does not.

use eca_grasp::blob::{reseal, LayerParams, Model};
use eca_grasp::float_ref::{FloatModel, StateDict, Tensor};
use eca_grasp::graph::{Arch, Graph, NetSpec, Op};
use eca_grasp::quant::{quantize_multiplier, Rescale};
use quantize_tool::calibrate::DEFAULT_METHOD;
use quantize_tool::export::export_bytes;
use quantize_tool::pipeline::quantize_model;
use quantize_tool::tflite::model::{DType, OpKind, TfModel};

/// A random-weight model of `spec` and three random calibration inputs.
fn model_and_inputs(spec: NetSpec, seed: u64) -> (FloatModel, Vec<Tensor>) {
    let graph = Graph::new(spec).unwrap();
    let sd = StateDict::random(&graph, seed);
    let model = FloatModel::new(graph, &sd).unwrap();
    let inputs: Vec<Tensor> = (0..3)
        .map(|i| Tensor::random(graph.input_shape(), seed * 10 + i, -1.0, 1.0))
        .collect();
    (model, inputs)
}

fn blob_for(spec: NetSpec, seed: u64) -> Vec<u8> {
    let (model, inputs) = model_and_inputs(spec, seed);
    quantize_model(&model, &inputs, DEFAULT_METHOD, "export test")
        .unwrap()
        .0
}

fn tensor<'a>(m: &'a TfModel, name: &str) -> &'a quantize_tool::tflite::model::Tensor {
    let hits: Vec<_> = m.tensors.iter().filter(|t| t.name == name).collect();
    assert_eq!(hits.len(), 1, "tensor {name}: {} matches", hits.len());
    hits[0]
}

/// The blob's weights of output channel `o` at `(ky, kx, i)` (OHWI).
fn w(c: &eca_grasp::blob::ConvLayer<'_>, o: usize, ky: usize, kx: usize, i: usize) -> i8 {
    let (k, n) = (c.spec.k, c.spec.in_c);
    c.weights[((o * k + ky) * k + kx) * n + i]
}

/// Checks the read-back file against the blob, with code of its own (not the exporter's).
fn check(blob: &[u8]) -> TfModel {
    let model = Model::from_bytes(blob).unwrap();
    let graph = *model.graph();
    let (bytes, _) = export_bytes(blob).unwrap();
    assert_eq!(&bytes[4..8], b"TFL3");
    let back = TfModel::from_bytes(&bytes).unwrap();
    // Input and outputs.
    let s = graph.input_shape();
    let input = &back.tensors[back.inputs[0] as usize];
    assert_eq!(back.inputs.len(), 1);
    assert_eq!(input.shape, [1, s.h as i32, s.w as i32, s.c as i32]);
    let q0 = model.tensor_quant(0).unwrap();
    let iq = input.quant.as_ref().unwrap();
    assert_eq!(
        (iq.scale.as_slice(), iq.zero_point.as_slice()),
        (&[q0.scale][..], &[i64::from(q0.zero_point)][..])
    );
    let outs: Vec<&str> = back
        .outputs
        .iter()
        .map(|&t| back.tensors[t as usize].name.as_str())
        .collect();
    assert_eq!(
        outs,
        ["pos_output", "cos_output", "sin_output", "width_output"]
    );
    // Every graph tensor by its label: shape, scale, zero point.
    for (i, node) in graph.nodes().iter().enumerate() {
        let t = tensor(&back, node.label);
        let s = node.out_shape;
        assert_eq!(
            t.shape,
            [1, s.h as i32, s.w as i32, s.c as i32],
            "{}",
            node.label
        );
        assert_eq!(t.dtype, DType::Int8);
        let q = model.tensor_quant(i + 1).unwrap();
        let tq = t.quant.as_ref().unwrap();
        assert_eq!(tq.scale, [q.scale], "{}", node.label);
        assert_eq!(tq.zero_point, [i64::from(q.zero_point)], "{}", node.label);
        // Weights, biases and the multipliers TFLite derives from the scales.
        let (Op::Conv { spec, .. }, LayerParams::Conv(c)) =
            (node.op, model.layer(i).unwrap().params())
        else {
            continue;
        };
        let in_q = model.tensor_quant(node.inputs[0]).unwrap();
        let bias: Vec<u8> = c.bias.iter().flat_map(|b| b.to_le_bytes()).collect();
        let filters: Vec<_> = back
            .tensors
            .iter()
            .filter(|t| {
                t.name.starts_with(&format!("{}/", node.label)) && t.name.ends_with("/filter")
            })
            .collect();
        for f in &filters {
            let fq = f.quant.as_ref().unwrap();
            assert_eq!(fq.axis, 0);
            assert_eq!(fq.scale.len(), spec.out_c);
            for o in 0..spec.out_c {
                let m = quantize_multiplier(
                    f64::from(in_q.scale) * f64::from(fq.scale[o]) / f64::from(q.scale),
                );
                assert_eq!(
                    Rescale::new(m.0, m.1),
                    Rescale::new(c.multiplier.get(o), c.shift.get(o)),
                    "{} channel {o}",
                    f.name
                );
            }
            let b = tensor(&back, &f.name.replace("/filter", "/bias"));
            assert_eq!(b.data.as_deref(), Some(bias.as_slice()), "{}", b.name);
            assert_eq!(b.dtype, DType::Int32);
        }
        let data = |name: &str| -> Vec<i8> {
            tensor(&back, name)
                .data
                .as_ref()
                .unwrap()
                .iter()
                .map(|&b| b as i8)
                .collect()
        };
        let (k, o_n, i_n) = (spec.k, spec.out_c, spec.in_c);
        if !spec.transposed || spec.stride == 2 {
            assert_eq!(filters.len(), 1, "{}", node.label);
            assert_eq!(
                data(&format!("{}/filter", node.label)),
                c.weights,
                "{}",
                node.label
            );
        } else if spec.stride == 1 {
            // Flipped kernel.
            let f = data(&format!("{}/filter", node.label));
            for o in 0..o_n {
                for ky in 0..k {
                    for kx in 0..k {
                        for i in 0..i_n {
                            assert_eq!(
                                f[((o * k + ky) * k + kx) * i_n + i],
                                w(&c, o, k - 1 - ky, k - 1 - kx, i)
                            );
                        }
                    }
                }
            }
        } else {
            // Stride phases: every blob tap appears in exactly one phase's sub-kernel.
            let st = spec.stride;
            let kp = k.div_ceil(st);
            assert_eq!(filters.len(), st * st, "{}", node.label);
            for ry in 0..st {
                for rx in 0..st {
                    let f = data(&format!("{}/phase{ry}{rx}/filter", node.label));
                    for o in 0..o_n {
                        for ty in 0..kp {
                            for tx in 0..kp {
                                for i in 0..i_n {
                                    let (ky, kx) =
                                        (ry + st * (kp - 1 - ty), rx + st * (kp - 1 - tx));
                                    let want = if ky < k && kx < k {
                                        w(&c, o, ky, kx, i)
                                    } else {
                                        0
                                    };
                                    assert_eq!(f[((o * kp + ty) * kp + tx) * i_n + i], want);
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    back
}

fn op_count(m: &TfModel, name: &str) -> usize {
    m.operators.iter().filter(|o| o.kind.name() == name).count()
}

#[test]
fn random_weights_of_every_architecture_round_trip() {
    for (arch, n, c, size) in [
        (Arch::EcaGraspNet, 4, 8, 32),
        (Arch::GrConvNet3, 4, 8, 32),
        (Arch::GgCnn, 1, 8, 48),
        (Arch::GgCnn2, 1, 4, 32),
    ] {
        let back = check(&blob_for(NetSpec::new(arch, n, c, size, size), 3));
        let convs = op_count(&back, "CONV_2D");
        match arch {
            Arch::EcaGraspNet => {
                // 16 convolutions (conv6 as a flipped CONV_2D) + 4 ECA Conv1ds, 2
                // TRANSPOSE_CONVs, 4 ECAs of MEAN / LOGISTIC / MUL, 6 additions.
                assert_eq!(convs, 20);
                assert_eq!(op_count(&back, "TRANSPOSE_CONV"), 2);
                for op in ["MEAN", "LOGISTIC", "MUL"] {
                    assert_eq!(op_count(&back, op), 4, "{op}");
                }
                assert_eq!(op_count(&back, "ADD"), 6);
            }
            Arch::GrConvNet3 => {
                // conv4 (113) and conv5 (225) crop PyTorch's way: VALID + STRIDED_SLICE.
                assert_eq!(op_count(&back, "TRANSPOSE_CONV"), 2);
                assert_eq!(op_count(&back, "STRIDED_SLICE"), 2);
                assert_eq!(op_count(&back, "ADD"), 5);
                assert_eq!(convs, 3 + 10 + 1 + 4);
            }
            Arch::GgCnn => {
                // The stride-3 ConvTranspose2d as 9 phase CONV_2Ds.
                assert_eq!(op_count(&back, "TRANSPOSE_CONV"), 2);
                assert_eq!(convs, 3 + 9 + 4);
                assert_eq!(op_count(&back, "CONCATENATION"), 4);
            }
            Arch::GgCnn2 => {
                assert_eq!(op_count(&back, "MAX_POOL_2D"), 2);
                assert_eq!(op_count(&back, "RESIZE_BILINEAR"), 2);
                assert!(back
                    .operators
                    .iter()
                    .any(|o| matches!(o.kind, OpKind::Conv2d { dilation: 4, .. })));
            }
        }
    }
}

#[test]
fn the_shipped_weights_round_trip() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../models/eca-graspnet-c16.safetensors"
    );
    let sd = quantize_tool::weights::load_state_dict(std::path::Path::new(path)).unwrap();
    let model = FloatModel::from_state_dict(&sd, 64, 64).unwrap();
    let inputs: Vec<Tensor> = (0..2)
        .map(|i| Tensor::random(model.graph().input_shape(), 40 + i, -1.0, 1.0))
        .collect();
    let blob = quantize_model(&model, &inputs, DEFAULT_METHOD, "shipped")
        .unwrap()
        .0;
    let back = check(&blob);
    assert_eq!(back.tensors[back.inputs[0] as usize].shape, [1, 64, 64, 4]);
}

#[test]
fn forged_blobs_are_refused() {
    let blob = blob_for(NetSpec::new(Arch::GrConvNet3, 4, 4, 32, 32), 5);
    let model = Model::from_bytes(&blob).unwrap();
    // A multiplier no f32 filter scale gives: the exporter cannot express it.
    let layer = model.layer(0).unwrap();
    let mult = layer.section(2);
    let off = mult.as_ptr() as usize - blob.as_ptr() as usize;
    let mut forged = blob.clone();
    let m = i32::from_le_bytes(forged[off..off + 4].try_into().unwrap());
    forged[off..off + 4].copy_from_slice(&(m ^ 1).to_le_bytes());
    reseal(&mut forged);
    assert!(
        Model::from_bytes(&forged).is_ok(),
        "the forged blob must parse"
    );
    let e = export_bytes(&forged).unwrap_err();
    let msg = format!("{e:#}");
    assert!(msg.contains("multiplier") && !msg.contains('\n'), "{msg}");
    // A corrupt blob.
    let mut bad = blob.clone();
    bad[40] ^= 0x55;
    assert!(export_bytes(&bad).is_err());
}

#[test]
fn every_small_geometry_the_graph_accepts_exports() {
    let mut exported = 0;
    for arch in Arch::ALL {
        let n = if matches!(arch, Arch::GgCnn | Arch::GgCnn2) {
            1
        } else {
            4
        };
        for size in [8, 12, 16, 20, 24, 28, 36, 44] {
            for (h, w) in [(size, size), (size, size + 4)] {
                let spec = NetSpec::new(arch, n, 4, h, w);
                if Graph::new(spec).is_err() {
                    continue;
                }
                let blob = blob_for(spec, 7);
                let (bytes, _) =
                    export_bytes(&blob).unwrap_or_else(|e| panic!("{arch} {h}x{w}: {e:#}"));
                assert!(TfModel::from_bytes(&bytes).is_ok());
                exported += 1;
            }
        }
    }
    assert!(exported >= 40, "only {exported} geometries");
}

/// A blob of `spec` with random weights, calibrated on three random inputs, every tensor of
/// precision `precisions(graph)` (`quantize --precision int16` when all are int16).
fn blob_with_precisions(
    spec: NetSpec,
    seed: u64,
    precisions: impl Fn(&Graph) -> Vec<eca_grasp::kernels::Precision>,
) -> Vec<u8> {
    let (model, inputs) = model_and_inputs(spec, seed);
    let obs = quantize_tool::calibrate::calibrate(&model, &inputs).unwrap();
    let precisions = precisions(model.graph());
    quantize_tool::precision::blob_for(&model, &obs, DEFAULT_METHOD, &precisions, "16x8").unwrap()
}

/// A blob whose every tensor is int16 exports as TFLite's 16x8 model: every graph tensor
/// int16 with zero point 0 and the blob's scale, every convolution's filter the blob's int8
/// weights and its bias the blob's int64 biases (TFLite's 16x8 bias type), ECA through
/// int16 MEAN / CONV_2D / LOGISTIC / MUL; checked here with code of its own on the
/// read-back file. (That LiteRT's reference kernels compute the
/// runtime's maps byte for byte on such a file is .ci/litert.sh's check.)
#[test]
fn all_int16_blobs_export_as_16x8_models() {
    use quantize_tool::precision::all_int16;
    for (arch, n, c, size) in [
        (Arch::EcaGraspNet, 4, 8, 32),
        (Arch::GrConvNet3, 4, 8, 32),
        (Arch::GgCnn, 1, 8, 48),
        (Arch::GgCnn2, 1, 4, 32),
    ] {
        let blob = blob_with_precisions(NetSpec::new(arch, n, c, size, size), 9, all_int16);
        let model = Model::from_bytes(&blob).unwrap();
        let graph = *model.graph();
        let (bytes, _) = export_bytes(&blob).unwrap();
        let back = TfModel::from_bytes(&bytes).unwrap();
        let input = &back.tensors[back.inputs[0] as usize];
        assert_eq!(input.dtype, DType::Int16, "{arch:?}");
        // Every activation (no data) is int16 with zero point 0; no int8 or int32 one.
        for t in back.tensors.iter().filter(|t| t.data.is_none()) {
            let q = t.quant.as_ref().unwrap();
            assert_eq!(
                (t.dtype, q.zero_point.as_slice()),
                (DType::Int16, &[0i64][..]),
                "{}",
                t.name
            );
        }
        for t in 0..graph.tensor_count() {
            let q = model.tensor_quant(t).unwrap();
            assert_eq!(q.zero_point, 0);
        }
        let mut convs = 0;
        for (i, node) in graph.nodes().iter().enumerate() {
            let Some(LayerParams::Conv(c)) = model.layer(i).map(|l| l.params()) else {
                continue;
            };
            assert!(c.bias.is_empty() && c.bias64.len() == node.out_shape.c);
            let want: Vec<u8> = c.bias64.iter().flat_map(|b| b.to_le_bytes()).collect();
            let biases: Vec<_> = back
                .tensors
                .iter()
                .filter(|t| {
                    t.name == format!("{}/bias", node.label)
                        || (t.name.starts_with(&format!("{}/phase", node.label))
                            && t.name.ends_with("/bias"))
                })
                .collect();
            assert!(!biases.is_empty(), "{}", node.label);
            for b in biases {
                assert_eq!(b.dtype, DType::Int64, "{}", b.name);
                assert_eq!(b.data.as_deref(), Some(want.as_slice()), "{}", b.name);
            }
            convs += 1;
        }
        assert!(convs >= 8, "{arch:?}: {convs}");
        match arch {
            Arch::GrConvNet3 => assert_eq!(op_count(&back, "ADD"), 5),
            Arch::GgCnn2 => assert_eq!(op_count(&back, "RESIZE_BILINEAR"), 2),
            Arch::EcaGraspNet => {
                for op in ["MEAN", "LOGISTIC", "MUL"] {
                    assert_eq!(op_count(&back, op), 4, "{op}");
                }
                // Each ECA's Conv1d has an int64 bias, and LOGISTIC gives TFLite's int16
                // output quantization (1/32768, zero point 0).
                let ecas = graph
                    .nodes()
                    .iter()
                    .filter(|n| matches!(n.op, Op::Eca { .. }));
                for node in ecas {
                    let b = tensor(&back, &format!("{}/conv1d/bias", node.label));
                    assert_eq!(b.dtype, DType::Int64);
                    let g = tensor(&back, &format!("{}/gate", node.label));
                    let q = g.quant.as_ref().unwrap();
                    assert_eq!(g.dtype, DType::Int16);
                    assert_eq!((q.scale[0], q.zero_point[0]), (1.0 / 32768.0, 0));
                }
            }
            Arch::GgCnn => {}
        }
    }
}

/// A mixed blob of each architecture (`--precision auto` within 1.5 times the int8 tensor
/// arena, random weights, generated scenes) exports node by node, checked here with code of
/// its own on the read-back file: every graph tensor keeps its precision, scale and zero
/// point; every operator but `QUANTIZE` takes and gives one activation type (TFLite's 16x8
/// operators int16 only), int16 at zero point 0; each int8 tensor that a node on int16
/// reads has one int16 copy `<label>/as_int16` at its scale (zero point 0) made by a `QUANTIZE`
/// of it, and each int8 output of such a node is a `QUANTIZE` of `<label>/int16` at its scale
/// (zero point 0); a convolution on int16 has the blob's int64 biases, one from int8 to int16
/// among them. (That LiteRT computes the runtime's maps on such files is .ci/litert.sh's.)
#[test]
fn mixed_blobs_export_with_a_quantize_at_each_boundary() {
    use eca_grasp::kernels::Precision;
    for (arch, n, c, size) in [
        (Arch::EcaGraspNet, 4, 8, 32),
        (Arch::GrConvNet3, 4, 8, 32),
        (Arch::GgCnn, 1, 8, 48),
        (Arch::GgCnn2, 1, 4, 32),
    ] {
        let spec = NetSpec::new(arch, n, c, size, size);
        let (model, inputs) = crate::common::model_and_inputs(spec, 5);
        let graph = *model.graph();
        let blob = crate::common::mixed_blob(&model, &inputs, DEFAULT_METHOD);
        let m = Model::from_bytes(&blob).unwrap();
        let prec = |t: usize| m.precision(t);
        let int16 = (0..graph.tensor_count())
            .filter(|&t| prec(t) == Precision::Int16)
            .count();
        assert!(
            int16 > 0 && int16 < graph.tensor_count(),
            "{arch:?}: not mixed ({int16} int16 tensors)"
        );
        let (bytes, _) = export_bytes(&blob).unwrap();
        let back = TfModel::from_bytes(&bytes).unwrap();
        let dtype = |p: Precision| match p {
            Precision::Int8 => DType::Int8,
            Precision::Int16 => DType::Int16,
        };
        let label = |t: usize| {
            if t == 0 {
                "input"
            } else {
                graph.node(t - 1).label
            }
        };
        let index_of = |name: &str| {
            back.tensors
                .iter()
                .position(|t| t.name == name)
                .unwrap_or_else(|| panic!("{arch:?}: no tensor {name}")) as i32
        };
        // Every graph tensor: its precision, scale and zero point.
        for t in 0..graph.tensor_count() {
            let tt = tensor(&back, label(t));
            let q = m.tensor_quant(t).unwrap();
            let tq = tt.quant.as_ref().unwrap();
            assert_eq!(tt.dtype, dtype(prec(t)), "{arch:?} {}", label(t));
            assert_eq!(
                (tq.scale.as_slice(), tq.zero_point.as_slice()),
                (&[q.scale][..], &[i64::from(q.zero_point)][..]),
                "{arch:?} {}",
                label(t)
            );
        }
        // One activation type per operator but QUANTIZE; int16 at zero point 0.
        for op in &back.operators {
            let acts: Vec<_> = op
                .inputs
                .iter()
                .chain(&op.outputs)
                .filter(|&&i| i >= 0 && back.tensors[i as usize].data.is_none())
                .map(|&i| &back.tensors[i as usize])
                .collect();
            for t in &acts {
                if t.dtype == DType::Int16 {
                    assert_eq!(t.quant.as_ref().unwrap().zero_point, [0], "{}", t.name);
                }
            }
            if op.kind != OpKind::Quantize {
                assert!(
                    acts.iter().all(|t| t.dtype == acts[0].dtype),
                    "{arch:?}: {} mixes types",
                    op.kind.name()
                );
            }
        }
        // The conversions: exactly one per int8 tensor a node on int16 reads, and one per
        // int8 output of such a node.
        let mut want = 0;
        let quantize_of = |from: i32, to: i32| {
            back.operators
                .iter()
                .filter(|o| o.kind == OpKind::Quantize && o.inputs == [from] && o.outputs == [to])
                .count()
        };
        let mut read_wide = vec![false; graph.tensor_count()];
        let mut boundary_convs = 0;
        for (i, node) in graph.nodes().iter().enumerate() {
            if !m.node_is_wide(i) {
                continue;
            }
            for &t in node.inputs() {
                read_wide[t] |= prec(t) == Precision::Int8;
            }
            if prec(i + 1) == Precision::Int8 {
                let wide = tensor(&back, &format!("{}/int16", node.label));
                let q = m.tensor_quant(i + 1).unwrap();
                let wq = wide.quant.as_ref().unwrap();
                assert_eq!(wide.dtype, DType::Int16);
                assert_eq!(
                    (wq.scale.as_slice(), wq.zero_point.as_slice()),
                    (&[q.scale][..], &[0i64][..])
                );
                let from = index_of(&format!("{}/int16", node.label));
                assert_eq!(quantize_of(from, index_of(node.label)), 1, "{}", node.label);
                want += 1;
            }
            if let Some(LayerParams::Conv(c)) = m.layer(i).map(|l| l.params()) {
                assert!(c.bias.is_empty() && c.bias64.len() == node.out_shape.c);
                let b: Vec<u8> = c.bias64.iter().flat_map(|b| b.to_le_bytes()).collect();
                for t in back.tensors.iter().filter(|t| {
                    t.name == format!("{}/bias", node.label)
                        || (t.name.starts_with(&format!("{}/phase", node.label))
                            && t.name.ends_with("/bias"))
                }) {
                    assert_eq!(t.dtype, DType::Int64, "{}", t.name);
                    assert_eq!(t.data.as_deref(), Some(b.as_slice()), "{}", t.name);
                }
                boundary_convs += usize::from(prec(node.inputs[0]) == Precision::Int8);
            }
        }
        for (t, _) in read_wide.iter().enumerate().filter(|(_, &r)| r) {
            let copy = tensor(&back, &format!("{}/as_int16", label(t)));
            let q = m.tensor_quant(t).unwrap();
            let cq = copy.quant.as_ref().unwrap();
            assert_eq!(copy.dtype, DType::Int16);
            assert_eq!(
                (cq.scale.as_slice(), cq.zero_point.as_slice()),
                (&[q.scale][..], &[0i64][..])
            );
            let to = index_of(&format!("{}/as_int16", label(t)));
            assert_eq!(quantize_of(index_of(label(t)), to), 1, "{}", label(t));
            want += 1;
        }
        assert!(want > 0, "{arch:?}: no boundary");
        assert_eq!(op_count(&back, "QUANTIZE"), want, "{arch:?}");
        assert!(
            boundary_convs > 0,
            "{arch:?}: no convolution from int8 to int16"
        );
    }
}

/// A version-3 mixed blob (its convolutions from int8 to int16 on the int8 recipe, which no
/// TFLite operator computes) is refused with a one-line error that says to quantize again.
#[test]
fn version_3_mixed_blobs_are_refused() {
    let spec = NetSpec::new(Arch::GrConvNet3, 4, 4, 32, 32);
    let (model, inputs) = crate::common::model_and_inputs(spec, 4);
    let v4 = crate::common::mixed_blob(&model, &inputs, DEFAULT_METHOD);
    assert!(export_bytes(&v4).is_ok());
    let v3 = crate::common::as_version_3(&v4);
    let msg = format!("{:#}", export_bytes(&v3).unwrap_err());
    assert!(
        msg.contains("int8 recipe") && msg.contains("quantize it again") && !msg.contains('\n'),
        "{msg}"
    );
}
