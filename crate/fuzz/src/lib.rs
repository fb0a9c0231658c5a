//! What one fuzz input does, shared by the libFuzzer target (`fuzz_targets/blob_from_bytes.rs`)
//! and the plain std driver (`src/bin/blob_mutate.rs`).
//!
//! The first input byte picks the mode:
//! - even: the rest of the input is parsed as is (framing, magic, version, CRC);
//! - odd: bits 1..=3 pick one of eight valid built-in blobs ([`bases`]: the six [`SPECS`], then
//!   two of them with every tensor int16, or, with bit 5 ([`MIXED_BIT`]) set too, with int8
//!   and int16 tensors mixed ([`base_mixed`]);
//!   ECA-GraspNet and GR-ConvNet3 at C = 1 and 2, 4 x 4 and 8 x 8; GG-CNN at 12 x 12 and
//!   GG-CNN2 at 8 x 8, with their pooling, upsampling and dilated records), and the rest is a
//!   list of
//!   `(u16 LE offset, u8 value)` patches applied to it, after which the CRC is recomputed
//!   (a forged blob with a valid CRC), so that the fuzzer reaches the content checks behind the
//!   CRC and the parameters the kernels read.
//!
//! Whatever parses must keep the reader's promises ([`exercise`]) and run: both schedules (the
//! tensor [`Runner`] and the [`StreamRunner`]) on a frame the input picks, with equal output
//! maps, finite dequantized outputs and finite grasps ([`run_both`]). Any error after a
//! successful parse panics, which the fuzzer reports as a crash.

use eca_grasp::arena::align_arena;
use eca_grasp::blob::{
    reseal, write_blob, LayerParams, LayerRecord, Model, TensorQuant, MAX_FRAME_MACS,
    MAX_INPUT_SIDE,
};
use eca_grasp::graph::{Arch, Graph, Head, NetSpec, Op};
use eca_grasp::grasp::DecodeConfig;
use eca_grasp::kernels::{EcaScalars, ADD_LEFT_SHIFT};
use eca_grasp::plan::plan_mixed;
use eca_grasp::quant::{Rescale, MULTIPLIER_MIN, SHIFT_MAX, SHIFT_MIN};
use eca_grasp::runner::Runner;
use eca_grasp::stream::{stream_plan, StreamPlan, StreamRunner};
use std::sync::OnceLock;

/// What one input came to (for statistics).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Outcome {
    /// `Model::from_bytes` returned a typed error.
    Refused,
    /// It parsed, and both schedules ran and decoded.
    Ran,
    /// It parsed (accessors checked) but its resolution exceeds [`MAX_RUN_SIDE`].
    TooLargeToRun,
    /// The input was empty.
    Empty,
}

/// The one-thread rayon pool the runs execute on.
fn pool() -> &'static rayon::ThreadPool {
    static P: OnceLock<rayon::ThreadPool> = OnceLock::new();
    P.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .expect("rayon pool")
    })
}

/// The streamed plan of `spec`'s graph, computed once per spec.
fn cached_stream_plan(g: &Graph) -> Result<StreamPlan, eca_grasp::stream::StreamError> {
    use std::collections::HashMap;
    use std::sync::Mutex;
    static C: OnceLock<
        Mutex<HashMap<NetSpec, Result<StreamPlan, eca_grasp::stream::StreamError>>>,
    > = OnceLock::new();
    let mut c = C
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|e| e.into_inner());
    *c.entry(g.spec()).or_insert_with(|| stream_plan(g))
}

/// Deterministic parameters for the built-in blobs and frames: the workspace's one generator.
use eca_grasp::rng::Rng as Mix;

/// A random valid rescale.
trait RescaleOf {
    fn rescale(&mut self) -> Rescale;
}

impl RescaleOf for Mix {
    fn rescale(&mut self) -> Rescale {
        Rescale::new(
            self.range(i64::from(MULTIPLIER_MIN), i64::from(i32::MAX)) as i32,
            self.range(i64::from(SHIFT_MIN), i64::from(SHIFT_MAX)) as i32,
        )
    }
}

/// The six specs of the built-in blobs, cheap to run (at most about 100,000 MACs); at C = 2
/// the bottleneck has 8 channels, enough for the AVX-512 VNNI kernel
/// (`VNNI_MIN_OUT_C`), and C = 1 gives the one-channel paths.
pub const SPECS: [NetSpec; 6] = [
    NetSpec::new(Arch::EcaGraspNet, 4, 2, 8, 8),
    NetSpec::new(Arch::GrConvNet3, 3, 2, 8, 8),
    NetSpec::new(Arch::EcaGraspNet, 1, 1, 4, 4),
    NetSpec::new(Arch::GrConvNet3, 4, 1, 8, 8),
    NetSpec::new(Arch::GgCnn, 1, 4, 12, 12),
    NetSpec::new(Arch::GgCnn2, 1, 2, 8, 8),
];

/// A valid blob for `spec` with seeded random parameters (every reader rule kept).
pub fn base(spec: NetSpec, seed: u64) -> Vec<u8> {
    let g = Graph::new(spec).expect("spec");
    let mut rng = Mix::new(seed);
    let mut quants: Vec<TensorQuant> = (0..g.tensor_count())
        .map(|_| TensorQuant {
            scale: rng.range(1, 1000) as f32 * 1e-4,
            zero_point: rng.range(-128, 127) as i32,
        })
        .collect();
    // Pooling and upsampling outputs are quantized like their inputs.
    for (i, n) in g.nodes().iter().enumerate() {
        if matches!(n.op, Op::MaxPool { .. } | Op::Upsample { .. }) {
            quants[i + 1] = quants[n.inputs[0]];
        }
    }
    let records: Vec<LayerRecord> = g
        .nodes()
        .iter()
        .enumerate()
        .map(|(i, n)| match n.op {
            Op::Conv { spec: cs, relu, .. } => {
                let w: Vec<i8> = (0..cs.weight_len())
                    .map(|_| rng.range(-127, 127) as i8)
                    .collect();
                let bias: Vec<i32> = (0..cs.out_c)
                    .map(|_| rng.range(-50_000, 50_000) as i32)
                    .collect();
                let r: Vec<Rescale> = (0..cs.out_c)
                    .map(|_| Rescale::new(rng.rescale().multiplier, rng.range(-14, -6) as i32))
                    .collect();
                let zp = quants[i + 1].zero_point;
                let lo = if relu { zp } else { -128 };
                LayerRecord::conv(
                    &cs,
                    &w,
                    &bias,
                    &r.iter().map(|r| r.multiplier).collect::<Vec<_>>(),
                    &r.iter().map(|r| r.shift).collect::<Vec<_>>(),
                    lo as i8,
                    127,
                )
            }
            Op::Eca { k, .. } => {
                let w: Vec<i8> = (0..k).map(|_| rng.range(-127, 127) as i8).collect();
                let table: Vec<u16> = (0..256).map(|j| (j * 256) as u16).collect();
                let s = EcaScalars {
                    input_zero_point: quants[n.inputs[0]].zero_point,
                    output_zero_point: quants[i + 1].zero_point,
                    index: rng.rescale(),
                    output: Rescale::new(rng.rescale().multiplier, -16),
                };
                LayerRecord::eca(&w, &table, &s.to_words())
            }
            Op::Add => {
                let mut s = vec![ADD_LEFT_SHIFT];
                for _ in 0..3 {
                    let r = rng.rescale();
                    s.extend([r.multiplier, r.shift.min(0)]);
                }
                LayerRecord::add(&s)
            }
            Op::MaxPool { .. } | Op::Upsample { .. } => {
                LayerRecord::resample(eca_grasp::blob::LayerOp::of(&n.op))
            }
        })
        .collect();
    write_blob(spec, &quants, &records, "fuzz base").expect("valid base")
}

/// Built-in blobs: one per [`SPECS`] entry, then the first two specs with every tensor int16
/// (format version 4, [`base_int16`]), then the first two with int8 and int16 tensors mixed
/// ([`base_mixed`]).
pub const BASES: usize = SPECS.len() + 4;

/// The built-in blobs ([`BASES`]).
pub fn bases() -> &'static [Vec<u8>; BASES] {
    static B: OnceLock<[Vec<u8>; BASES]> = OnceLock::new();
    B.get_or_init(|| {
        core::array::from_fn(|i| {
            if i < SPECS.len() {
                base(SPECS[i], i as u64 + 1)
            } else if i < SPECS.len() + 2 {
                base_int16(SPECS[i - SPECS.len()], i as u64 + 1)
            } else {
                base_mixed(SPECS[i - SPECS.len() - 2], i as u64 + 1)
            }
        })
    })
}

/// [`base`] with every tensor int16 (zero points 0, int64 biases, shifts at most 7, the
/// additions' left shift 15, the int16 clamps): a valid format-version-3 blob.
pub fn base_int16(spec: NetSpec, seed: u64) -> Vec<u8> {
    use eca_grasp::kernels::Precision;
    let g = Graph::new(spec).expect("spec");
    let mut rng = Mix::new(seed ^ 0x16);
    let mut quants: Vec<TensorQuant> = (0..g.tensor_count())
        .map(|_| TensorQuant {
            scale: rng.range(1, 1000) as f32 * 1e-6,
            zero_point: 0,
        })
        .collect();
    for (i, n) in g.nodes().iter().enumerate() {
        if matches!(n.op, Op::MaxPool { .. } | Op::Upsample { .. }) {
            quants[i + 1] = quants[n.inputs[0]];
        }
    }
    let records: Vec<LayerRecord> = g
        .nodes()
        .iter()
        .map(|n| match n.op {
            Op::Conv { spec: cs, relu, .. } => {
                let w: Vec<i8> = (0..cs.weight_len())
                    .map(|_| rng.range(-127, 127) as i8)
                    .collect();
                let bias: Vec<i64> = (0..cs.out_c)
                    .map(|_| rng.range(-5_000_000, 5_000_000))
                    .collect();
                let r: Vec<Rescale> = (0..cs.out_c)
                    .map(|_| Rescale::new(rng.rescale().multiplier, rng.range(-14, -6) as i32))
                    .collect();
                LayerRecord::conv_wide(
                    &cs,
                    &w,
                    &bias,
                    &r.iter().map(|r| r.multiplier).collect::<Vec<_>>(),
                    &r.iter().map(|r| r.shift).collect::<Vec<_>>(),
                    if relu { 0 } else { -32768 },
                    32767,
                )
            }
            Op::Eca { k, .. } => {
                let w: Vec<i8> = (0..k).map(|_| rng.range(-127, 127) as i8).collect();
                let table: Vec<u16> = (0..256).map(|j| (j * 256) as u16).collect();
                let s = EcaScalars {
                    input_zero_point: 0,
                    output_zero_point: 0,
                    index: rng.rescale(),
                    output: Rescale::new(rng.rescale().multiplier, -16),
                };
                LayerRecord::eca(&w, &table, &s.to_words())
            }
            Op::Add => {
                let mut s = vec![15];
                for _ in 0..3 {
                    let r = rng.rescale();
                    s.extend([r.multiplier, r.shift.min(0)]);
                }
                LayerRecord::add(&s)
            }
            Op::MaxPool { .. } | Op::Upsample { .. } => {
                LayerRecord::resample(eca_grasp::blob::LayerOp::of(&n.op))
            }
        })
        .collect();
    let precisions = vec![Precision::Int16; g.tensor_count()];
    eca_grasp::blob::write_blob_mixed(spec, &quants, &precisions, &records, "fuzz base int16")
        .expect("valid int16 base")
}

/// A valid blob for `spec` whose tensors are int8 or int16 at random (format version 3): each
/// convolution's and addition's output drawn, the input too; an ECA, pooling or upsampling
/// keeps its input's precision, and the four heads take the first head's. Each record follows
/// its tensors: a convolution's bias is int32 for an int8 input and int64 for an int16 one,
/// its clamps its output's range; an addition's left shift is 15 with an int16 input and 20
/// otherwise; int16 zero points are 0.
pub fn base_mixed(spec: NetSpec, seed: u64) -> Vec<u8> {
    use eca_grasp::kernels::Precision;
    let g = Graph::new(spec).expect("spec");
    let mut rng = Mix::new(seed ^ 0x816);
    let n = g.tensor_count();
    let mut p = vec![Precision::Int8; n];
    p[0] = if rng.range(0, 1) == 1 {
        Precision::Int16
    } else {
        Precision::Int8
    };
    for (i, node) in g.nodes().iter().enumerate() {
        p[i + 1] = match node.op {
            Op::Eca { .. } | Op::MaxPool { .. } | Op::Upsample { .. } => p[node.inputs[0]],
            _ => {
                if rng.range(0, 1) == 1 {
                    Precision::Int16
                } else {
                    Precision::Int8
                }
            }
        };
    }
    let heads = g.outputs();
    for &t in &heads[1..] {
        p[t] = p[heads[0]];
    }
    let wide = |t: usize| p[t] == Precision::Int16;
    let mut quants: Vec<TensorQuant> = (0..n)
        .map(|t| TensorQuant {
            scale: rng.range(1, 1000) as f32 * if wide(t) { 1e-6 } else { 1e-4 },
            zero_point: if wide(t) {
                0
            } else {
                rng.range(-128, 127) as i32
            },
        })
        .collect();
    for (i, node) in g.nodes().iter().enumerate() {
        if matches!(node.op, Op::MaxPool { .. } | Op::Upsample { .. }) {
            quants[i + 1] = quants[node.inputs[0]];
        }
    }
    let records: Vec<LayerRecord> = g
        .nodes()
        .iter()
        .enumerate()
        .map(|(i, node)| match node.op {
            Op::Conv { spec: cs, relu, .. } => {
                let w: Vec<i8> = (0..cs.weight_len())
                    .map(|_| rng.range(-127, 127) as i8)
                    .collect();
                let r: Vec<Rescale> = (0..cs.out_c)
                    .map(|_| Rescale::new(rng.rescale().multiplier, rng.range(-14, -6) as i32))
                    .collect();
                let (m, s) = (
                    r.iter().map(|r| r.multiplier).collect::<Vec<_>>(),
                    r.iter().map(|r| r.shift).collect::<Vec<_>>(),
                );
                let out = p[i + 1];
                let zp = quants[i + 1].zero_point;
                let lo = if relu { zp } else { out.min() };
                // TFLite's 16x8 sums (format 4): an int16 input or output.
                if wide(node.inputs[0]) || wide(i + 1) {
                    let bias: Vec<i64> = (0..cs.out_c)
                        .map(|_| rng.range(-5_000_000, 5_000_000))
                        .collect();
                    LayerRecord::conv_wide(&cs, &w, &bias, &m, &s, lo, out.max())
                } else {
                    let bias: Vec<i32> = (0..cs.out_c)
                        .map(|_| rng.range(-50_000, 50_000) as i32)
                        .collect();
                    let mut rec = LayerRecord::conv(&cs, &w, &bias, &m, &s, 0, 0);
                    rec.scalars = vec![lo, out.max()];
                    rec
                }
            }
            Op::Eca { k, .. } => {
                let w: Vec<i8> = (0..k).map(|_| rng.range(-127, 127) as i8).collect();
                let table: Vec<u16> = (0..256).map(|j| (j * 256) as u16).collect();
                let s = EcaScalars {
                    input_zero_point: quants[node.inputs[0]].zero_point,
                    output_zero_point: quants[i + 1].zero_point,
                    index: rng.rescale(),
                    output: Rescale::new(rng.rescale().multiplier, -16),
                };
                LayerRecord::eca(&w, &table, &s.to_words())
            }
            Op::Add => {
                let ls = if wide(node.inputs[0]) || wide(node.inputs[1]) {
                    15
                } else {
                    ADD_LEFT_SHIFT
                };
                let mut s = vec![ls];
                for _ in 0..3 {
                    let r = rng.rescale();
                    s.extend([r.multiplier, r.shift.min(0)]);
                }
                LayerRecord::add(&s)
            }
            Op::MaxPool { .. } | Op::Upsample { .. } => {
                LayerRecord::resample(eca_grasp::blob::LayerOp::of(&node.op))
            }
        })
        .collect();
    eca_grasp::blob::write_blob_mixed(spec, &quants, &p, &records, "fuzz base mixed")
        .expect("valid mixed base")
}

/// Decoding for maps of a few pixels: up to four peaks anywhere, any quality.
pub const TINY_DECODE: DecodeConfig = DecodeConfig {
    num_peaks: 4,
    threshold_abs: f32::MIN,
    min_distance: 1,
    exclude_border: 0,
    ..DecodeConfig::DEFAULT
};

/// Checks every accessor of an accepted model against the reader's promises, the work bounds
/// of one frame included (input sides at most [`MAX_INPUT_SIDE`], at most [`MAX_FRAME_MACS`]
/// multiply-accumulates: a forged header must not ask for minutes of work).
pub fn exercise(m: &Model<'_>) {
    let g = m.graph();
    assert_eq!(Graph::new(m.spec()).unwrap(), *g);
    let s = m.spec();
    assert!(
        s.height <= MAX_INPUT_SIDE && s.width <= MAX_INPUT_SIDE,
        "accepted a blob over the size bound: {s:?}"
    );
    assert!(
        g.macs() <= MAX_FRAME_MACS,
        "accepted a blob over the MAC bound: {s:?}, {} MACs",
        g.macs()
    );
    let _ = m.metadata().len();
    for t in 0..g.tensor_count() {
        let q = m.tensor_quant(t).unwrap();
        assert!(eca_grasp::quant::scale_is_valid(q.scale));
        assert!(eca_grasp::quant::zero_point_is_valid(q.zero_point));
    }
    assert!(m.layer(g.len()).is_none());
    for (i, n) in g.nodes().iter().enumerate() {
        let l = m.layer(i).unwrap();
        match (l.params(), n.op) {
            (LayerParams::Conv(c), Op::Conv { spec, .. }) => {
                assert_eq!(c.weights.len(), spec.weight_len());
                assert_eq!(c.bias.len() + c.bias64.len(), spec.out_c);
                assert!(c
                    .multiplier
                    .iter()
                    .zip(c.shift.iter())
                    .all(|(m, s)| Rescale::new(m, s).is_valid()));
                assert!(c.act_min <= c.act_max);
            }
            (LayerParams::Eca(e), Op::Eca { k, .. }) => {
                assert_eq!(e.weights.len(), k);
                assert_eq!(e.table.len(), 256);
            }
            (LayerParams::Add(_), Op::Add) => {}
            (LayerParams::Resample(_), Op::MaxPool { .. } | Op::Upsample { .. }) => {
                assert_eq!(m.tensor_quant(i + 1), m.tensor_quant(n.inputs[0]));
            }
            _ => panic!("layer {i} does not match its node"),
        }
    }
}

/// An input frame for `model`: `kind` 0 is seeded random, 1 all -128, 2 all 127, 3 the input
/// zero point.
pub fn frame(model: &Model<'_>, kind: u8, seed: u64) -> Vec<i8> {
    // An int16 input frame: its little-endian bytes.
    let n = model.graph().input_shape().len() * model.precision(0).bytes();
    match kind % 4 {
        0 => {
            let mut rng = Mix::new(seed);
            (0..n).map(|_| rng.next_u64() as i8).collect()
        }
        1 => vec![-128; n],
        2 => vec![127; n],
        _ => vec![model.tensor_quant(0).unwrap().zero_point as i8; n],
    }
}

/// Runs both schedules on `frame` and decodes; panics on any error, on differing maps or
/// grasps, and on non-finite dequantized outputs or grasps.
pub fn run_both(model: &Model<'_>, frame: &[i8]) {
    let g = model.graph();
    let spec = model.spec();
    let fail = |what: &str, e: &dyn std::fmt::Display| -> ! {
        panic!("{what} failed on a blob that parsed ({spec:?}): {e}")
    };
    let arena_len = plan_mixed(g, &model.wide_tensors()).bytes() + 16;
    let mut buf = vec![0u8; arena_len];
    let mut runner =
        Runner::new(*model, align_arena(&mut buf)).unwrap_or_else(|e| fail("Runner::new", &e));
    runner.input_mut().copy_from_slice(frame);
    runner.run().unwrap_or_else(|e| fail("Runner::run", &e));
    for head in Head::ALL {
        let q = runner.quant(g.outputs()[head as usize]);
        for v in runner.output_values(head) {
            let real = q.scale * (v - q.zero_point) as f32;
            assert!(
                (real * TINY_DECODE.width_scale).is_finite(),
                "{head:?}: {real}"
            );
        }
    }
    let grasps = runner
        .detect::<4>(&TINY_DECODE)
        .unwrap_or_else(|e| fail("Runner::detect", &e));
    let sp = cached_stream_plan(g).unwrap_or_else(|e| fail("stream_plan", &e));
    let mut sbuf = vec![0u8; sp.bytes() + 16];
    if !model.is_int8() {
        // An int8 streamed plan refuses an int16 model with its typed error ...
        match StreamRunner::new(*model, &sp, align_arena(&mut sbuf)) {
            Err(eca_grasp::runner::RunError::Stream(
                eca_grasp::stream::StreamError::PrecisionMismatch { .. },
            )) => {}
            Err(e) => fail("StreamRunner::new (expected its PrecisionMismatch refusal)", &e),
            Ok(_) => panic!("an int8 streamed plan accepted an int16 model ({spec:?})"),
        }
        // ... and the plan of its int16 tensors runs it to the tensor schedule's maps, on
        // the host's kernels and the boards'.
        let mp = eca_grasp::stream::stream_plan_mixed(g, 0, model.wide_mask())
            .unwrap_or_else(|e| fail("stream_plan_mixed", &e));
        let mut mbuf = vec![0u8; mp.bytes() + 16];
        let mut streamed = StreamRunner::new(*model, &mp, align_arena(&mut mbuf))
            .unwrap_or_else(|e| fail("StreamRunner::new (mixed plan)", &e));
        let det = streamed
            .run_detect::<4>(frame, &TINY_DECODE)
            .unwrap_or_else(|e| fail("StreamRunner::run_detect (mixed plan)", &e));
        assert_eq!(det.maps_crc32, runner.maps_crc32(), "schedules differ (mixed)");
        let det = streamed
            .run_detect_with::<eca_grasp::kernels::optimized::SmladTiles, 4>(frame, &TINY_DECODE)
            .unwrap_or_else(|e| fail("StreamRunner::run_detect_with (mixed plan)", &e));
        assert_eq!(det.maps_crc32, runner.maps_crc32(), "schedules differ (mixed, boards)");
        // The boards' 16x8 kernels (the SMLAD ones, in their portable form) give its bytes.
        use eca_grasp::kernels::optimized::SmladTiles;
        let p = eca_grasp::prepare::Prepared::for_backend::<SmladTiles>(*model)
            .unwrap_or_else(|e| fail("Prepared::for_backend::<SmladTiles>", &e));
        let mut bbuf = vec![0u8; arena_len];
        let mut board = Runner::from_prepared(p, align_arena(&mut bbuf))
            .unwrap_or_else(|e| fail("Runner::from_prepared", &e));
        board.input_mut().copy_from_slice(frame);
        board
            .run_with::<SmladTiles>(|_, _| {})
            .unwrap_or_else(|e| fail("Runner::run_with::<SmladTiles>", &e));
        assert_eq!(
            board.maps_crc32(),
            runner.maps_crc32(),
            "the boards' 16x8 kernels differ"
        );
        for gr in &grasps {
            for v in [gr.row, gr.col, gr.angle, gr.length, gr.width, gr.quality] {
                assert!(v.is_finite(), "non-finite grasp {gr:?}");
            }
        }
        return;
    }
    let mut streamed = StreamRunner::new(*model, &sp, align_arena(&mut sbuf))
        .unwrap_or_else(|e| fail("StreamRunner::new", &e));
    let det = streamed
        .run_detect::<4>(frame, &TINY_DECODE)
        .unwrap_or_else(|e| fail("StreamRunner::run_detect", &e));
    assert_eq!(det.maps_crc32, runner.maps_crc32(), "schedules differ");
    assert_eq!(det.grasps, grasps, "schedules decode differently");
    for gr in &grasps {
        for v in [gr.row, gr.col, gr.angle, gr.length, gr.width, gr.quality] {
            assert!(v.is_finite(), "non-finite grasp {gr:?}");
        }
    }
}

/// The mode bit that turns the int16 bases 6 and 7 into the mixed 8 and 9 (bits 3 and 4 pick
/// the frame; the committed seeds of the other bases leave it clear).
pub const MIXED_BIT: u8 = 0x20;

/// The mode byte of base `b` ([`bases`]).
pub const fn base_mode(b: usize) -> u8 {
    if b >= SPECS.len() + 2 {
        (2 * (b - 2) + 1) as u8 | MIXED_BIT
    } else {
        (2 * b + 1) as u8
    }
}

/// The blob an input describes (see the module docs), and the frame kind and seed it picks.
pub fn forge(data: &[u8]) -> Option<(Vec<u8>, u8, u64)> {
    let (&mode, rest) = data.split_first()?;
    let seed = eca_grasp::blob::crc32(data) as u64;
    let kind = mode >> 3;
    if mode & 1 == 0 {
        return Some((rest.to_vec(), kind, seed));
    }
    let i = (mode as usize >> 1) & 7;
    // The int16 bases, or with bit 5 set the mixed ones after them.
    let i = if i >= SPECS.len() && mode & MIXED_BIT != 0 {
        i + 2
    } else {
        i
    };
    let mut b = bases()[i % BASES].clone();
    for p in rest.chunks_exact(3) {
        let off = u16::from_le_bytes([p[0], p[1]]) as usize;
        if off < b.len() {
            b[off] = p[2];
        }
    }
    reseal(&mut b);
    Some((b, kind, seed))
}

/// Largest input height and width the runners are run at. A patched header can ask for any
/// size (section lengths do not depend on the resolution); the reader refuses one over
/// [`MAX_INPUT_SIDE`] x [`MAX_INPUT_SIDE`] or [`MAX_FRAME_MACS`] ([`exercise`] checks it of
/// every accepted blob), but a frame within those bounds can still take seconds, so such a
/// blob is parsed and its accessors checked, but not run. The kernels' tiling and tails are
/// all reached at these sizes.
pub const MAX_RUN_SIDE: usize = 32;

/// One fuzz input: forge, parse, and run what parses (panics on any broken promise).
pub fn one_input(data: &[u8]) -> Outcome {
    let Some((blob, kind, seed)) = forge(data) else {
        return Outcome::Empty;
    };
    match Model::from_bytes(&blob) {
        Ok(m) => {
            exercise(&m);
            let s = m.spec();
            if s.height > MAX_RUN_SIDE || s.width > MAX_RUN_SIDE {
                return Outcome::TooLargeToRun;
            }
            // On a one-thread pool entered here, the runners' parallel loops run inline
            // (no hand-off to another thread per kernel call).
            pool().install(|| run_both(&m, &frame(&m, kind, seed)));
            Outcome::Ran
        }
        Err(e) => {
            assert!(!e.to_string().is_empty());
            Outcome::Refused
        }
    }
}
