//! Cross-check of the reference int8 Conv2d against an independent engine, microflow 0.1
//! (`microflow::ops::conv_2d`), on every Conv2d geometry of the graphs.
//!
//! microflow requantizes in f32 (`round(out_zp + bias * M + M * acc)`, one rounding) where
//! TFLite / this crate use a Q31 multiplier and two integer roundings, so results may differ by
//! one step. microflow has no transposed convolution, so ConvTranspose2d is not compared (the
//! reference transposed convolution is checked against float arithmetic instead).
//! Its padding modes are TensorFlow's `SAME` (top/left pad `(k - 1) / 2`) and `VALID`: these
//! express k9 s1 p4, k4 s2 p1, k3 s1 p1 (SAME) and the k1 / k2 valid heads exactly.

use core::array;

use crate::kernels_common::{graph_geometries_of, QuantizedConv};
use eca_grasp::graph::{Arch, ConvSpec, Shape};
use eca_grasp::kernels::{Backend, Reference};
use microflow::activation::FusedActivation;
use microflow::buffer::Buffer2D;
use microflow::ops::{conv_2d, Conv2DOptions};
use microflow::tensor::{Tensor4D, TensorViewPadding};

/// microflow's single f32 rounding against TFLite's two integer roundings: one step at most.
const MAX_ABS_DIFF: i32 = 1;

/// Seeds per geometry.
const SEEDS: u64 = 6;

/// microflow's conv_2d on the quantized problem `q`; the const parameters must match its
/// geometry (checked by the caller through the output length).
fn microflow_conv<
    const H: usize,
    const W: usize,
    const IC: usize,
    const OC: usize,
    const K: usize,
    const OH: usize,
    const OW: usize,
>(
    q: &QuantizedConv,
) -> Vec<i8> {
    let p = &q.problem;
    let spec = p.geometry.spec;
    assert_eq!(
        (p.geometry.input, spec.out_c, spec.k),
        (Shape::new(IC, H, W), OC, K)
    );
    assert_eq!((p.geometry.output.h, p.geometry.output.w), (OH, OW));
    let input: Tensor4D<i8, 1, H, W, IC, 1> = Tensor4D::new(
        [Buffer2D::from_fn(|i, j| {
            array::from_fn(|c| p.input[(i * W + j) * IC + c])
        })],
        [q.in_q.scale],
        [q.in_q.zero_point as i8],
    );
    let filters: Tensor4D<i8, OC, K, K, IC, OC> = Tensor4D::new(
        array::from_fn(|o| {
            Buffer2D::from_fn(|ky, kx| {
                array::from_fn(|c| p.weights[((o * K + ky) * K + kx) * IC + c])
            })
        }),
        array::from_fn(|o| q.w_scale[o]),
        [0; OC],
    );
    // microflow-macros' TokenConv2D::preprocess, in f32 as it computes them: the bias tensor's
    // scale is in_scale * w_scale (TFLite's convention).
    let constants = (
        Buffer2D::<f32, OC, 1>::from_fn(|o, _| {
            (q.in_q.scale * q.w_scale[o]) / q.out_q.scale * q.bias_q[o] as f32
        }),
        Buffer2D::<f32, OC, 1>::from_fn(|o, _| q.in_q.scale * q.w_scale[o] / q.out_q.scale),
    );
    let same = spec.pad > 0;
    if same {
        assert_eq!(
            spec.pad,
            (K - 1) / 2,
            "SAME pads (k - 1) / 2 on the top/left"
        );
    }
    let options = Conv2DOptions {
        fused_activation: if q.relu {
            FusedActivation::Relu
        } else {
            FusedActivation::None
        },
        view_padding: if same {
            TensorViewPadding::Same
        } else {
            TensorViewPadding::Valid
        },
        strides: (spec.stride, spec.stride),
    };
    let out: Tensor4D<i8, 1, OH, OW, OC, 1> = conv_2d(
        input,
        &filters,
        [q.out_q.scale],
        [q.out_q.zero_point as i8],
        options,
        constants,
    );
    let mut v = Vec::with_capacity(OH * OW * OC);
    for i in 0..OH {
        for j in 0..OW {
            v.extend_from_slice(&out.buffer[0][(i, j)]);
        }
    }
    v
}

#[test]
fn reference_conv2d_matches_microflow() {
    // GG-CNN's geometries (k9 s3 p3, dilation) are neither SAME nor VALID: microflow cannot
    // express them; the float comparison of the conformance suite covers them.
    let geoms: Vec<_> = graph_geometries_of(&[Arch::EcaGraspNet, Arch::GrConvNet3])
        .into_iter()
        .filter(|g| !g.0)
        .collect();
    let mut hist = [0usize; 2 * MAX_ABS_DIFF as usize + 3];
    let mut total = 0usize;
    let mut covered = Vec::new();
    for (_, k, stride, pad, out_pad, _) in geoms {
        for seed in 0..SEEDS {
            let relu = seed % 2 == 1;
            // (in_c, out_c, h, w) per geometry: graph-like channel ratios at a small size
            let (in_c, out_c, h, w) = match (k, stride) {
                (9, 1) => (4, 8, 12, 10),
                (4, 2) => (8, 16, 12, 10),
                (3, 1) => (16, 16, 10, 9),
                (1, 1) => (8, 1, 12, 10),
                (2, 1) => (8, 1, 12, 10),
                other => panic!("graph geometry {other:?} has no microflow case"),
            };
            let spec = ConvSpec {
                transposed: false,
                in_c,
                out_c,
                k,
                stride,
                pad,
                out_pad,
                dilation: 1,
            };
            let q = QuantizedConv::random(spec, Shape::new(in_c, h, w), 1000 + seed, relu);
            let mut ours = q.problem.output_buffer();
            Reference::conv(&q.problem.params(), &q.problem.input, &mut ours).unwrap();
            let theirs = match (k, stride) {
                (9, 1) => microflow_conv::<12, 10, 4, 8, 9, 12, 10>(&q),
                (4, 2) => microflow_conv::<12, 10, 8, 16, 4, 6, 5>(&q),
                (3, 1) => microflow_conv::<10, 9, 16, 16, 3, 10, 9>(&q),
                (1, 1) => microflow_conv::<12, 10, 8, 1, 1, 12, 10>(&q),
                _ => microflow_conv::<12, 10, 8, 1, 2, 11, 9>(&q),
            };
            assert_eq!(theirs.len(), ours.len());
            for (&a, &b) in ours.iter().zip(&theirs) {
                let d = i32::from(a) - i32::from(b);
                let slot =
                    (d.clamp(-MAX_ABS_DIFF - 1, MAX_ABS_DIFF + 1) + MAX_ABS_DIFF + 1) as usize;
                hist[slot] += 1;
            }
            total += ours.len();
        }
        covered.push((k, stride, pad));
    }
    println!("ours - microflow over {total} outputs of geometries (k, s, p) {covered:?}:");
    for (i, n) in hist.iter().enumerate() {
        let d = i as i32 - MAX_ABS_DIFF - 1;
        let label = if d.abs() > MAX_ABS_DIFF {
            format!("{}{}", if d < 0 { "<=" } else { ">=" }, d)
        } else {
            format!("{d:+}")
        };
        println!("  {label:>4}: {n}");
    }
    assert_eq!(
        hist[0] + hist[hist.len() - 1],
        0,
        "differences beyond {MAX_ABS_DIFF}"
    );
    assert_eq!(covered.len(), 5, "every Conv2d geometry of the graphs");
    // The README's figure: over 18,594 outputs 18,587 equal, 6 one LSB above microflow's f32
    // requantization and 1 one below, none further. The seeds are fixed, so a change in
    // either kernel's rounding moves these counts.
    let zero = MAX_ABS_DIFF as usize + 1;
    assert_eq!(total, README_OUTPUTS, "{hist:?}");
    assert_eq!(
        (hist[zero - 1], hist[zero], hist[zero + 1]),
        README_MINUS_EQUAL_PLUS,
        "-1 / equal / +1 counts differ from the README's: {hist:?}"
    );
}

/// Outputs compared in [`reference_conv2d_matches_microflow`], as the README states it.
const README_OUTPUTS: usize = 18_594;
/// Of those, one LSB below microflow's, equal, and one LSB above (the README's figures).
const README_MINUS_EQUAL_PLUS: (usize, usize, usize) = (1, 18_587, 6);
