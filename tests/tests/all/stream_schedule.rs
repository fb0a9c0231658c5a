//! The streamed schedule (`eca_grasp::stream`) against the tensor schedule: the same four
//! output maps, byte for byte, on random graphs of both architectures, and figures.

use eca_grasp::arena::align_arena;
use eca_grasp::blob::Model;
use eca_grasp::float_ref::{FloatModel, StateDict, Tensor};
use eca_grasp::graph::{Arch, Graph, Head, NetSpec};
use eca_grasp::kernels::optimized::StackTiles;
use eca_grasp::kernels::{Backend, Optimized, Reference};
use eca_grasp::plan::plan;
use eca_grasp::runner::{RunError, Runner};
use eca_grasp::stream::{stream_plan, StreamRunner};
use quantize_tool::calibrate::Method;
use quantize_tool::pipeline::quantize_model;

/// The workspace's one deterministic generator (reproducible cases).
use eca_grasp::rng::Rng;

/// Uniform in `[-1, 1)`.
fn signed_unit(rng: &mut Rng) -> f32 {
    rng.uniform(-1.0, 1.0)
}

fn random_input(spec: NetSpec, rng: &mut Rng) -> Tensor {
    let g = Graph::new(spec).unwrap();
    let shape = g.input_shape();
    // Smooth-ish fields (so activations vary spatially) plus noise.
    let (fy, fx) = (signed_unit(rng) * 0.5, signed_unit(rng) * 0.5);
    let data = (0..shape.len())
        .map(|i| {
            let (c, y, x) = (
                i / (shape.h * shape.w),
                (i / shape.w) % shape.h,
                i % shape.w,
            );
            ((y as f32 * fy + x as f32 * fx + c as f32).sin() * 0.8 + 0.2 * signed_unit(rng))
                .clamp(-1.0, 1.0)
        })
        .collect();
    Tensor::new(shape, data).unwrap()
}

/// A quantized random model of `spec` (random weights, calibrated on random inputs) and two
/// quantized frames.
fn case(spec: NetSpec, seed: u64) -> (Vec<u8>, Vec<Vec<i8>>) {
    let graph = Graph::new(spec).unwrap();
    let sd = StateDict::random(&graph, seed);
    let model = FloatModel::new(graph, &sd).unwrap();
    let mut rng = Rng::new(seed ^ 0x5eed);
    let calib: Vec<Tensor> = (0..2).map(|_| random_input(spec, &mut rng)).collect();
    let (blob, _) = quantize_model(&model, &calib, Method::MinMax, "stream test").unwrap();
    let m = Model::from_bytes(&blob).unwrap();
    let frames = (0..2)
        .map(|_| {
            let t = random_input(spec, &mut rng);
            let q = m.tensor_quant(0).unwrap();
            let mut out = vec![0i8; t.shape.len()];
            quantize_tool::quantize::quantize_input(
                &t,
                eca_grasp::quant::QuantParams::new(q.scale, q.zero_point),
                &mut out,
            )
            .unwrap();
            out
        })
        .collect();
    (blob, frames)
}

/// The four maps of the tensor schedule.
fn tensors_maps<B: Backend>(blob: &[u8], frame: &[i8]) -> [Vec<i8>; 4] {
    let model = Model::from_bytes(blob).unwrap();
    let mut arena = vec![0u8; plan(model.graph()).bytes() + 16];
    let mut r = Runner::new(model, align_arena(&mut arena)).unwrap();
    r.input_mut().copy_from_slice(frame);
    r.run_with::<B>(|_, _| {}).unwrap();
    Head::ALL.map(|h| r.output(h).to_vec())
}

/// The four maps of the streamed schedule, the arena pre-filled with `fill`.
fn streamed_maps<B: Backend>(blob: &[u8], frame: &[i8], fill: u8) -> [Vec<i8>; 4] {
    let model = Model::from_bytes(blob).unwrap();
    let sp = stream_plan(model.graph()).unwrap();
    let mut arena = vec![fill; sp.bytes() + 16];
    let mut r = StreamRunner::new(model, &sp, align_arena(&mut arena)).unwrap();
    let mut maps = [vec![], vec![], vec![], vec![]];
    r.run_rows_with::<B, RunError>(frame, |_, rows| {
        for (m, row) in maps.iter_mut().zip(rows) {
            m.extend_from_slice(row);
        }
        Ok(())
    })
    .unwrap();
    maps
}

fn assert_maps(what: &str, a: &[Vec<i8>; 4], b: &[Vec<i8>; 4]) {
    for (m, (x, y)) in a.iter().zip(b).enumerate() {
        let diff = x.iter().zip(y).filter(|(p, q)| p != q).count();
        assert!(
            diff == 0,
            "{what}: map {m} differs in {diff} of {} values",
            x.len()
        );
    }
    // Not a trivial agreement: the maps vary.
    assert!(
        a.iter().any(|m| m.iter().any(|&v| v != m[0])),
        "{what}: constant output maps"
    );
}

#[test]
fn streamed_equals_tensors_on_random_graphs() {
    let mut rng = Rng::new(2026);
    let mut cases = 0;
    for k in 0..12 {
        let arch = if k % 2 == 0 {
            Arch::EcaGraspNet
        } else {
            Arch::GrConvNet3
        };
        let c = [1usize, 2, 3, 4, 8][rng.below(5)];
        let h = 4 * (1 + rng.below(12));
        let w = 4 * (1 + rng.below(12));
        let inc = [1usize, 3, 4][rng.below(3)];
        let spec = NetSpec::new(arch, inc, c, h, w);
        let (blob, frames) = case(spec, 100 + k);
        for (f, frame) in frames.iter().enumerate() {
            let what = format!("{arch} in={inc} C={c} {h}x{w} frame {f}");
            let want = tensors_maps::<Reference>(&blob, frame);
            assert_maps(&what, &want, &streamed_maps::<Reference>(&blob, frame, 0));
            assert_maps(
                &what,
                &want,
                &streamed_maps::<Optimized>(&blob, frame, 0x5a),
            );
            assert_maps(
                &what,
                &want,
                &streamed_maps::<StackTiles>(&blob, frame, 0xff),
            );
            cases += 1;
        }
    }
    assert_eq!(cases, 24);
}

#[test]
fn streamed_reads_no_stale_memory() {
    for arch in [Arch::EcaGraspNet, Arch::GrConvNet3] {
        let spec = NetSpec::new(arch, 4, 8, 64, 48);
        let (blob, frames) = case(spec, 7);
        let a = streamed_maps::<Optimized>(&blob, &frames[0], 0x00);
        let b = streamed_maps::<Optimized>(&blob, &frames[0], 0xa5);
        assert_maps(&format!("{arch}: fill 0x00 vs 0xa5"), &a, &b);
        let t = tensors_maps::<Optimized>(&blob, &frames[0]);
        assert_maps(&format!("{arch}: streamed vs tensors"), &a, &t);
    }
}

/// Graphs wide enough that the host's row kernel splits its longer rows across rayon's
/// threads (on a host with more than one): the streamed maps still equal the reference's
/// tensor maps.
#[test]
fn streamed_equals_tensors_with_rows_split_across_threads() {
    for (arch, c) in [(Arch::EcaGraspNet, 16), (Arch::GrConvNet3, 8)] {
        let spec = NetSpec::new(arch, 4, c, 96, 96);
        let (blob, frames) = case(spec, 11);
        let want = tensors_maps::<Reference>(&blob, &frames[0]);
        let got = streamed_maps::<Optimized>(&blob, &frames[0], 0x33);
        assert_maps(&format!("{arch} C={c} 96x96"), &want, &got);
    }
}
