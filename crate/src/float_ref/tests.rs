//! Unit tests: the fast kernels against direct textbook loops, BatchNorm folding against an
//! unfolded walk of the graph, and the error paths.

use super::*;
use crate::graph::{Arch, NetSpec};
use std::string::ToString;

/// Largest tolerated |fast - naive| on O(1) data with up to a few hundred terms per sum: f32
/// accumulation in a different order differs by a few ulps of the partial sums (~1e-6), so
/// 1e-4 leaves room while catching any wrong tap, offset or channel (errors of O(0.1)).
const KERNEL_TOL: f32 = 1e-4;

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Direct Conv2d (PyTorch definition), weight `[out, in, k, k]`.
fn naive_conv(spec: &ConvSpec, x: &Tensor, w: &[f32], b: &[f32]) -> Tensor {
    let s = x.shape;
    let (oh, ow) = spec.out_hw(s.h, s.w).unwrap();
    let k = spec.k;
    Tensor::from_fn(Shape::new(spec.out_c, oh, ow), |o, y, xx| {
        let mut acc = b[o] as f64;
        for c in 0..spec.in_c {
            for ky in 0..k {
                for kx in 0..k {
                    let d = spec.dilation;
                    let iy = (y * spec.stride + ky * d) as isize - spec.pad as isize;
                    let ix = (xx * spec.stride + kx * d) as isize - spec.pad as isize;
                    if iy >= 0 && ix >= 0 && (iy as usize) < s.h && (ix as usize) < s.w {
                        acc += w[((o * spec.in_c + c) * k + ky) * k + kx] as f64
                            * x.at(c, iy as usize, ix as usize) as f64;
                    }
                }
            }
        }
        acc as f32
    })
}

/// Direct ConvTranspose2d (scatter form), weight `[in, out, k, k]`.
fn naive_conv_t(spec: &ConvSpec, x: &Tensor, w: &[f32], b: &[f32]) -> Tensor {
    let s = x.shape;
    let (oh, ow) = spec.out_hw(s.h, s.w).unwrap();
    let k = spec.k;
    let mut acc = vec![0f64; spec.out_c * oh * ow];
    for c in 0..spec.in_c {
        for iy in 0..s.h {
            for ix in 0..s.w {
                let v = x.at(c, iy, ix) as f64;
                for o in 0..spec.out_c {
                    for ky in 0..k {
                        for kx in 0..k {
                            let oy = (iy * spec.stride + ky) as isize - spec.pad as isize;
                            let ox = (ix * spec.stride + kx) as isize - spec.pad as isize;
                            if oy >= 0 && ox >= 0 && (oy as usize) < oh && (ox as usize) < ow {
                                acc[(o * oh + oy as usize) * ow + ox as usize] +=
                                    v * w[((c * spec.out_c + o) * k + ky) * k + kx] as f64;
                            }
                        }
                    }
                }
            }
        }
    }
    Tensor::from_fn(Shape::new(spec.out_c, oh, ow), |o, y, xx| {
        (acc[(o * oh + y) * ow + xx] + b[o] as f64) as f32
    })
}

fn random_vec(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.uniform(-1.0, 1.0)).collect()
}

#[test]
fn conv_matches_naive_on_random_shapes() {
    let mut rng = Rng::new(11);
    let mut cases = 0;
    for _ in 0..90 {
        let k = 1 + rng.below(5);
        let stride = 1 + rng.below(3);
        let pad = rng.below(k);
        let spec = ConvSpec {
            transposed: false,
            in_c: 1 + rng.below(5),
            out_c: 1 + rng.below(6),
            k,
            stride,
            pad,
            out_pad: 0,
            dilation: 1 + rng.below(3),
        };
        let (h, w) = (1 + rng.below(13), 1 + rng.below(13));
        if spec.out_hw(h, w).is_none() {
            continue;
        }
        let x = Tensor::random(Shape::new(spec.in_c, h, w), rng.next_u64(), -1.0, 1.0);
        let wt = random_vec(&mut rng, spec.weight_len());
        let b = random_vec(&mut rng, spec.out_c);
        let fast = conv2d(&spec, &x, &wt, &b, false).unwrap();
        let slow = naive_conv(&spec, &x, &wt, &b);
        assert_eq!(fast.shape, slow.shape, "{spec:?} on {h}x{w}");
        let err = max_abs(&fast.data, &slow.data);
        assert!(err <= KERNEL_TOL, "{spec:?} on {h}x{w}: max abs {err}");
        // Fused ReLU is max(0, .) of the same values.
        let relu = conv2d(&spec, &x, &wt, &b, true).unwrap();
        let clipped: Vec<f32> = slow.data.iter().map(|v| v.max(0.0)).collect();
        assert!(max_abs(&relu.data, &clipped) <= KERNEL_TOL);
        cases += 1;
    }
    assert!(cases >= 40, "too few valid random cases: {cases}");
}

#[test]
fn conv_transpose_matches_naive_on_random_shapes() {
    let mut rng = Rng::new(12);
    let mut cases = 0;
    let mut strided = 0;
    for i in 0..80 {
        let k = 1 + rng.below(9);
        let stride = 1 + rng.below(3);
        let spec = ConvSpec {
            transposed: true,
            in_c: 1 + rng.below(5),
            out_c: 1 + rng.below(5),
            k,
            stride,
            pad: rng.below(k),
            // PyTorch needs output_padding < stride; exercise both 0 and the maximum.
            out_pad: if i % 2 == 0 { 0 } else { stride - 1 },
            dilation: 1,
        };
        let (h, w) = (1 + rng.below(9), 1 + rng.below(9));
        if spec.out_hw(h, w).is_none() {
            continue;
        }
        let x = Tensor::random(Shape::new(spec.in_c, h, w), rng.next_u64(), -1.0, 1.0);
        let wt = random_vec(&mut rng, spec.weight_len());
        let b = random_vec(&mut rng, spec.out_c);
        let fast = conv2d(&spec, &x, &wt, &b, false).unwrap();
        let slow = naive_conv_t(&spec, &x, &wt, &b);
        assert_eq!(fast.shape, slow.shape, "{spec:?} on {h}x{w}");
        let err = max_abs(&fast.data, &slow.data);
        assert!(err <= KERNEL_TOL, "{spec:?} on {h}x{w}: max abs {err}");
        cases += 1;
        strided += (stride > 1) as usize;
    }
    assert!(
        cases >= 50 && strided >= 20,
        "{cases} cases, {strided} strided"
    );
}

#[test]
fn network_geometries_in_every_gemm_mode() {
    // The exact layer geometries of both networks (stride 2 with output_padding 0 and 1,
    // padding 1 and 2, the 9x9 layers, 2x2 and 1x1 heads), with few input channels (the
    // im2col form) and many (the stacked form, see `STACK_MIN_DEPTH` in ops.rs).
    let mut rng = Rng::new(13);
    let cases = [
        (true, 4, 2, 1, 0),
        (true, 4, 2, 1, 1),
        (true, 4, 2, 2, 1),
        (true, 9, 1, 4, 0),
        (true, 2, 2, 0, 0),
        (false, 9, 1, 4, 0),
        (false, 4, 2, 1, 0),
        (false, 3, 1, 1, 0),
        (false, 2, 1, 0, 0),
        (false, 1, 1, 0, 0),
    ];
    for (transposed, k, stride, pad, out_pad) in cases {
        for in_c in [3, 40] {
            let spec = ConvSpec {
                transposed,
                in_c,
                out_c: 5,
                k,
                stride,
                pad,
                out_pad,
                dilation: 1,
            };
            let (h, w) = (9, 12);
            let x = Tensor::random(Shape::new(in_c, h, w), rng.next_u64(), -1.0, 1.0);
            let wt = random_vec(&mut rng, spec.weight_len());
            let b = random_vec(&mut rng, 5);
            let fast = conv2d(&spec, &x, &wt, &b, false).unwrap();
            let slow = if transposed {
                naive_conv_t(&spec, &x, &wt, &b)
            } else {
                naive_conv(&spec, &x, &wt, &b)
            };
            assert_eq!(fast.shape, slow.shape);
            // Up to 40 * 81 terms of O(1): scale the tolerance with the sum length.
            let tol = KERNEL_TOL * (in_c * k * k) as f32 / 100.0;
            let err = max_abs(&fast.data, &slow.data);
            assert!(err <= tol.max(KERNEL_TOL), "{spec:?}: max abs {err}");
        }
    }
}

#[test]
fn large_conv_is_tiled_and_exact() {
    // Enough rows and columns that the layer is cut into several tiles.
    let spec = ConvSpec {
        transposed: false,
        in_c: 8,
        out_c: 5,
        k: 9,
        stride: 1,
        pad: 4,
        out_pad: 0,
        dilation: 1,
    };
    let mut rng = Rng::new(14);
    let x = Tensor::random(Shape::new(8, 70, 61), 3, -1.0, 1.0);
    let wt = random_vec(&mut rng, spec.weight_len());
    let b = random_vec(&mut rng, 5);
    let fast = conv2d(&spec, &x, &wt, &b, false).unwrap();
    let slow = naive_conv(&spec, &x, &wt, &b);
    // 648 terms per sum: allow a little more than for the small cases.
    assert!(max_abs(&fast.data, &slow.data) <= 4.0 * KERNEL_TOL);
}

#[test]
fn conv2d_rejects_bad_arguments() {
    let spec = ConvSpec {
        transposed: false,
        in_c: 2,
        out_c: 3,
        k: 3,
        stride: 1,
        pad: 1,
        out_pad: 0,
        dilation: 1,
    };
    let x = Tensor::zeros(Shape::new(2, 4, 4));
    let w = vec![0.0; spec.weight_len()];
    let b = vec![0.0; 3];
    assert!(matches!(
        conv2d(&spec, &Tensor::zeros(Shape::new(3, 4, 4)), &w, &b, false),
        Err(ForwardError::InputShape { .. })
    ));
    assert!(matches!(
        conv2d(&spec, &x, &w[1..], &b, false),
        Err(ForwardError::ParamLength { what: "weight", .. })
    ));
    assert!(matches!(
        conv2d(&spec, &x, &w, &b[1..], false),
        Err(ForwardError::ParamLength { what: "bias", .. })
    ));
    let big = ConvSpec {
        k: 9,
        pad: 0,
        ..spec
    };
    assert!(matches!(
        conv2d(&big, &x, &vec![0.0; big.weight_len()], &b, false),
        Err(ForwardError::EmptyOutput { .. })
    ));
    let zero = ConvSpec { stride: 0, ..spec };
    assert!(matches!(
        conv2d(&zero, &x, &w, &b, false),
        Err(ForwardError::Geometry { .. })
    ));
    assert!(Tensor::new(Shape::new(2, 2, 2), vec![0.0; 7]).is_err());
}

/// The graph walked with the naive kernels and BatchNorm applied unfolded.
fn naive_forward(g: &Graph, sd: &StateDict, input: &Tensor) -> Vec<Tensor> {
    let p = |k: std::string::String| &sd.get(&k).unwrap().data[..];
    let mut ts = vec![input.clone()];
    for n in g.nodes() {
        let x = &ts[n.inputs[0]];
        let out = match n.op {
            Op::Conv {
                name,
                bn,
                relu,
                spec,
            } => {
                let w = p(std::format!("{name}.weight"));
                let b = p(std::format!("{name}.bias"));
                let mut y = if spec.transposed {
                    naive_conv_t(&spec, x, w, b)
                } else {
                    naive_conv(&spec, x, w, b)
                };
                let hw = y.shape.h * y.shape.w;
                if let Some(bn) = bn {
                    let gamma = p(std::format!("{bn}.weight"));
                    let beta = p(std::format!("{bn}.bias"));
                    let mean = p(std::format!("{bn}.running_mean"));
                    let var = p(std::format!("{bn}.running_var"));
                    for (i, v) in y.data.iter_mut().enumerate() {
                        let o = i / hw;
                        *v = (*v - mean[o]) / (var[o] + 1e-5).sqrt() * gamma[o] + beta[o];
                    }
                }
                if relu {
                    y.data.iter_mut().for_each(|v| *v = v.max(0.0));
                }
                y
            }
            Op::Eca { name, k } => {
                let w = p(std::format!("{name}.conv.weight"));
                let c = x.shape.c;
                let means: Vec<f32> = (0..c)
                    .map(|i| x.plane(i).iter().sum::<f32>() / x.plane(i).len() as f32)
                    .collect();
                let pad = (k - 1) / 2;
                let gate: Vec<f32> = (0..c)
                    .map(|i| {
                        let mut z = 0.0;
                        for j in 0..k {
                            if i + j >= pad && i + j - pad < c {
                                z += w[j] * means[i + j - pad];
                            }
                        }
                        1.0 / (1.0 + (-z).exp())
                    })
                    .collect();
                Tensor::from_fn(x.shape, |ch, yy, xx| x.at(ch, yy, xx) * gate[ch])
            }
            Op::MaxPool { k } => Tensor::from_fn(n.out_shape, |ch, yy, xx| {
                let mut m = f32::NEG_INFINITY;
                for ky in 0..k {
                    for kx in 0..k {
                        m = m.max(x.at(ch, yy * k + ky, xx * k + kx));
                    }
                }
                m
            }),
            // align_corners: output o samples input o (n - 1) / (m - 1), in f64.
            Op::Upsample { .. } => {
                let coord = |o: usize, n: usize, m: usize| {
                    let src = if m > 1 {
                        o as f64 * (n - 1) as f64 / (m - 1) as f64
                    } else {
                        0.0
                    };
                    let i0 = (src.floor() as usize).min(n - 1);
                    (i0, (i0 + 1).min(n - 1), src - i0 as f64)
                };
                let (s, o) = (x.shape, n.out_shape);
                Tensor::from_fn(o, |ch, yy, xx| {
                    let (y0, y1, fy) = coord(yy, s.h, o.h);
                    let (x0, x1, fx) = coord(xx, s.w, o.w);
                    let v = |a: usize, b: usize| x.at(ch, a, b) as f64;
                    let top = v(y0, x0) * (1.0 - fx) + v(y0, x1) * fx;
                    let bottom = v(y1, x0) * (1.0 - fx) + v(y1, x1) * fx;
                    (top * (1.0 - fy) + bottom * fy) as f32
                })
            }
            Op::Add => {
                let b = &ts[n.inputs[1]];
                Tensor::new(
                    x.shape,
                    x.data.iter().zip(&b.data).map(|(a, b)| a + b).collect(),
                )
                .unwrap()
            }
        };
        ts.push(out);
    }
    ts
}

fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    let num: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
        .sum();
    let den: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
    (num / den.max(1e-30)).sqrt()
}

/// Relative L2 error tolerated between the folded fast model and the unfolded naive walk:
/// both are f32 with sums of up to ~2500 terms, so errors are ~1e-6 relative; 1e-4 still
/// catches a mis-folded channel or a wrong axis (O(1) relative).
const GRAPH_TOL: f64 = 1e-4;

#[test]
fn whole_graphs_match_unfolded_naive_walk() {
    for (arch, c, h, w) in [
        (Arch::EcaGraspNet, 4, 16, 12),
        (Arch::GrConvNet3, 3, 12, 16),
        (Arch::GgCnn, 8, 24, 36),
        (Arch::GgCnn2, 4, 20, 12),
    ] {
        let g = Graph::new(NetSpec::new(arch, 4, c, h, w)).unwrap();
        let sd = StateDict::random(&g, 21);
        let model = FloatModel::new(g, &sd).unwrap();
        let x = Tensor::random(g.input_shape(), 5, -1.0, 1.0);
        let fast = model.forward_all(&x).unwrap();
        let slow = naive_forward(&g, &sd, &x);
        assert_eq!(fast.len(), g.tensor_count());
        for t in 0..g.tensor_count() {
            assert_eq!(fast[t].shape, g.shape(t));
            let e = rel_l2(&fast[t].data, &slow[t].data);
            assert!(e <= GRAPH_TOL, "{arch} tensor {t}: rel L2 {e}");
        }
        let out = model.forward(&x).unwrap();
        for (i, head) in Head::ALL.into_iter().enumerate() {
            assert_eq!(out.get(head).data, fast[g.outputs()[i]].data);
        }
    }
}

#[test]
fn random_models_run_at_32() {
    for arch in [Arch::EcaGraspNet, Arch::GrConvNet3] {
        let g = Graph::new(NetSpec::new(arch, 4, 8, 32, 32)).unwrap();
        let sd = StateDict::random(&g, 3);
        assert_eq!(
            sd,
            StateDict::random(&g, 3),
            "random state dict is deterministic"
        );
        assert_ne!(sd, StateDict::random(&g, 4));
        let model = FloatModel::new(g, &sd).unwrap();
        let x = Tensor::random(g.input_shape(), 9, -1.0, 1.0);
        let mut seen = Vec::new();
        let out = model
            .forward_with(&x, |t, ten| {
                assert_eq!(ten.shape, g.shape(t));
                seen.push(t);
            })
            .unwrap();
        assert_eq!(seen, (0..g.tensor_count()).collect::<Vec<_>>());
        for head in Head::ALL {
            let m = out.get(head);
            assert_eq!(m.shape, Shape::new(1, 32, 32));
            assert!(m.data.iter().all(|v| v.is_finite()));
            // Random weights still give a non-constant map.
            let (lo, hi) = m
                .data
                .iter()
                .fold((f32::MAX, f32::MIN), |(l, h), &v| (l.min(v), h.max(v)));
            assert!(hi > lo, "{arch} {head:?} map is constant");
        }
    }
}

#[test]
fn forward_rejects_wrong_input() {
    let g = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 8, 32, 32)).unwrap();
    let model = FloatModel::new(g, &StateDict::random(&g, 3)).unwrap();
    let bad = Tensor::zeros(Shape::new(3, 32, 32));
    let err = model.forward(&bad).unwrap_err();
    assert_eq!(
        err,
        ForwardError::InputShape {
            expected: Shape::new(4, 32, 32),
            found: Shape::new(3, 32, 32)
        }
    );
    assert!(err.to_string().contains("3 x 32 x 32"));
    let mut short = Tensor::zeros(g.input_shape());
    short.data.pop();
    assert!(matches!(
        model.forward(&short),
        Err(ForwardError::DataLength { .. })
    ));
}

#[test]
fn folded_params_follow_the_formula() {
    let g = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 8, 32, 32)).unwrap();
    let sd = StateDict::random(&g, 8);
    let model = FloatModel::new(g, &sd).unwrap();
    let d = |k: &str| &sd.get(k).unwrap().data[..];
    // conv4 is transposed: output channel on axis 1 of [in, out, k, k].
    for (label, conv, bn) in [("bn2", "conv2", "bn2"), ("bn4", "conv4", "bn4")] {
        let node = g.tensor_by_label(label).unwrap() - 1;
        let Op::Conv { spec, .. } = g.node(node).op else {
            panic!("{label} is a conv")
        };
        let (w, b) = model.conv_params(node).unwrap();
        let (w0, b0) = (
            d(&std::format!("{conv}.weight")),
            d(&std::format!("{conv}.bias")),
        );
        let (gm, bt, mu, var) = (
            d(&std::format!("{bn}.weight")),
            d(&std::format!("{bn}.bias")),
            d(&std::format!("{bn}.running_mean")),
            d(&std::format!("{bn}.running_var")),
        );
        let kk = spec.k * spec.k;
        for (i, (&wf, &wr)) in w.iter().zip(w0).enumerate() {
            let o = if spec.transposed {
                (i / kk) % spec.out_c
            } else {
                i / (kk * spec.in_c)
            };
            let s = gm[o] / (var[o] + 1e-5).sqrt();
            assert!((wf - wr * s).abs() <= 1e-6, "{conv} weight {i}");
        }
        for o in 0..spec.out_c {
            let s = gm[o] / (var[o] + 1e-5).sqrt();
            assert!((b[o] - ((b0[o] - mu[o]) * s + bt[o])).abs() <= 1e-6);
        }
    }
    let eca = g.tensor_by_label("eca2").unwrap() - 1;
    assert_eq!(model.eca_weight(eca).unwrap(), d("eca2.conv.weight"));
    assert!(model.conv_params(eca).is_none());
    assert!(model.eca_weight(0).is_none());
    assert!(model.conv_params(99).is_none());
}

#[test]
fn state_dict_check_and_infer() {
    let g = Graph::new(NetSpec::new(Arch::GrConvNet3, 4, 8, 32, 32)).unwrap();
    let sd = StateDict::random(&g, 1);
    assert_eq!(sd.len(), 115);
    sd.check(&g).unwrap();
    assert_eq!(sd.infer_spec(32, 32).unwrap(), g.spec());
    let eg = Graph::new(NetSpec::new(Arch::EcaGraspNet, 1, 16, 64, 64)).unwrap();
    let esd = StateDict::random(&eg, 1);
    assert_eq!(esd.infer_spec(64, 64).unwrap(), eg.spec());
    // The other architecture's graph rejects it.
    assert!(esd.check(&g).is_err());
    // Bad resolution is a spec error.
    assert!(matches!(esd.infer_spec(30, 64), Err(ParamError::Spec(_))));

    let mut bad = sd.clone();
    bad.remove("res3.bn1.running_mean");
    assert_eq!(
        bad.check(&g),
        Err(ParamError::Missing {
            key: "res3.bn1.running_mean".to_string(),
            expected: vec![32]
        })
    );
    let mut bad = sd.clone();
    bad.get_mut("bn2.bias").unwrap().data[3] = f32::INFINITY;
    assert!(matches!(
        bad.check(&g),
        Err(ParamError::NonFinite { index: 3, .. })
    ));
    let mut bad = sd.clone();
    bad.get_mut("conv1.bias").unwrap().data.push(0.0);
    assert!(matches!(bad.check(&g), Err(ParamError::DataLength { .. })));
    let mut bad = sd.clone();
    bad.get_mut("bn1.running_var").unwrap().data[0] = -1.0;
    assert!(matches!(
        FloatModel::new(g, &bad),
        Err(ParamError::Variance { index: 0, .. })
    ));
    let mut bad = sd.clone();
    bad.insert("eca2.conv.weight", vec![1, 1, 3], vec![0.0; 3])
        .unwrap();
    assert!(matches!(
        bad.infer_spec(32, 32),
        Err(ParamError::UnknownArch { .. })
    ));
    assert!(matches!(bad.check(&g), Err(ParamError::Unexpected { .. })));
    assert!(bad.insert("x", vec![2, 2], vec![0.0; 3]).is_err());
    let mut bad = sd.clone();
    bad.remove("conv1.weight");
    assert!(matches!(
        bad.infer_spec(32, 32),
        Err(ParamError::UnknownArch { .. })
    ));
    assert_eq!(bad.problems(&g).len(), 1);
}

/// `forward_node` on the tensors of a forward pass gives that pass's next tensors exactly,
/// on every node of a graph with every op; wrong calls are refused.
#[test]
fn forward_node_repeats_the_forward_pass() {
    for arch in [Arch::EcaGraspNet, Arch::GrConvNet3, Arch::GgCnn2] {
        let g = Graph::new(NetSpec::new(arch, 4, 8, 32, 32)).unwrap();
        let m = FloatModel::new(g, &StateDict::random(&g, 3)).unwrap();
        let all = m
            .forward_all(&Tensor::random(g.input_shape(), 9, -1.0, 1.0))
            .unwrap();
        for (i, n) in g.nodes().iter().enumerate() {
            let ins: std::vec::Vec<&Tensor> = n.inputs().iter().map(|&t| &all[t]).collect();
            assert_eq!(
                m.forward_node(i, &ins).unwrap(),
                all[i + 1],
                "{arch:?} node {i}"
            );
        }
        let x = &all[0];
        assert_eq!(
            m.forward_node(g.len(), &[x]),
            Err(ForwardError::NoNode {
                node: g.len(),
                nodes: g.len()
            })
        );
        assert_eq!(
            m.forward_node(0, &[x, x]),
            Err(ForwardError::InputCount {
                node: 0,
                expected: 1,
                found: 2
            })
        );
        let small = Tensor::zeros(Shape::new(x.shape.c, 2, 2));
        assert!(matches!(
            m.forward_node(0, &[&small]),
            Err(ForwardError::InputShape { .. })
        ));
    }
}

/// `set_conv_weight` changes what the convolution computes to the given weight (checked
/// against `conv2d` on it), keeps the bias, and refuses other nodes and lengths.
#[test]
fn set_conv_weight_runs_the_new_weight() {
    let g = Graph::new(NetSpec::new(Arch::GgCnn2, 1, 8, 32, 32)).unwrap();
    let mut m = FloatModel::new(g, &StateDict::random(&g, 4)).unwrap();
    let x = Tensor::random(g.input_shape(), 2, -1.0, 1.0);
    let mut rng = Rng::new(11);
    for (i, n) in g.nodes().iter().enumerate() {
        let Op::Conv { spec, relu, .. } = n.op else {
            assert_eq!(
                m.set_conv_weight(i, &[]),
                Err(ForwardError::NotConvolution { node: i })
            );
            continue;
        };
        let (w, b) = m.conv_params(i).unwrap();
        let (len, b) = (w.len(), b.to_vec());
        assert!(matches!(
            m.set_conv_weight(i, &std::vec![0.0; len + 1]),
            Err(ForwardError::ParamLength { .. })
        ));
        let w2 = random_vec(&mut rng, len);
        m.set_conv_weight(i, &w2).unwrap();
        assert_eq!(m.conv_params(i).unwrap(), (&w2[..], &b[..]));
        let input = Tensor::random(g.shape(n.inputs[0]), i as u64, -1.0, 1.0);
        let got = m.forward_node(i, &[&input]).unwrap();
        let want = conv2d(&spec, &input, &w2, &b, relu).unwrap();
        assert!(max_abs(&got.data, &want.data) < KERNEL_TOL, "node {i}");
    }
    // The whole model now runs the new weights.
    assert!(m.forward(&x).is_ok());
}
