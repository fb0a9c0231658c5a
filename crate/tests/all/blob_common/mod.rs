//! Shared by the blob tests: random but valid models for a graph, and byte-patching helpers.
#![allow(dead_code)]

use eca_grasp::arena::align_arena;
use eca_grasp::blob::{
    layer_table_offset, metadata_offset, record, write_blob, LayerOp, LayerParams, LayerRecord,
    Model, TensorQuant, RECORD_LEN,
};
use eca_grasp::graph::{Arch, Graph, Head, NetSpec, Op};
use eca_grasp::grasp::{decode_int8, decode_scratch_len_for, DecodeConfig, QuantMap};
use eca_grasp::kernels::{EcaScalars, ResampleGeometry, ADD_LEFT_SHIFT};
use eca_grasp::plan::{plan, plan_mixed};
use eca_grasp::quant::{Rescale, MULTIPLIER_MIN, SHIFT_MAX, SHIFT_MIN};
use eca_grasp::runner::Runner;
use eca_grasp::stream::{stream_plan, stream_plan_mixed, StreamRunner};

/// The workspace's one deterministic generator (reproducible blobs).
pub use eca_grasp::rng::Rng;

/// The two small graphs the brief names.
pub fn small_specs() -> [NetSpec; 4] {
    [
        NetSpec::new(Arch::EcaGraspNet, 4, 4, 16, 16),
        NetSpec::new(Arch::GrConvNet3, 4, 4, 16, 16),
        NetSpec::new(Arch::GgCnn, 1, 4, 24, 24),
        NetSpec::new(Arch::GgCnn2, 1, 4, 16, 16),
    ]
}

/// A random valid rescale: a normalized multiplier (0 one time in 16) and any valid shift.
pub fn rescale(rng: &mut Rng) -> Rescale {
    let multiplier = if rng.range(0, 15) == 0 {
        0
    } else {
        rng.range(i64::from(MULTIPLIER_MIN), i64::from(i32::MAX)) as i32
    };
    Rescale::new(
        multiplier,
        rng.range(i64::from(SHIFT_MIN), i64::from(SHIFT_MAX)) as i32,
    )
}

/// Tiny graphs, cheap to run (a few tens of thousands of MACs): what the mutation tests run
/// the runners on.
pub fn tiny_specs() -> [NetSpec; 2] {
    [
        NetSpec::new(Arch::EcaGraspNet, 4, 2, 8, 8),
        NetSpec::new(Arch::GrConvNet3, 3, 2, 8, 8),
    ]
}

/// An input frame for `model`: `kind` 0 is random (from `seed`), 1 all -128, 2 all 127, 3 the
/// input zero point.
pub fn frame(model: &Model<'_>, kind: u8, seed: u64) -> Vec<i8> {
    // An int16 input frame: its little-endian bytes (zero point 0: kind 3 is all zeros).
    let n = model.graph().input_shape().len() * model.precision(0).bytes();
    match kind % 4 {
        0 => {
            let mut rng = Rng::new(seed);
            (0..n).map(|_| rng.next_u64() as i8).collect()
        }
        1 => vec![-128; n],
        2 => vec![127; n],
        _ => vec![model.tensor_quant(0).unwrap().zero_point as i8; n],
    }
}

/// Decoding for maps of a few pixels: up to four peaks anywhere, any quality (the default's
/// 20-pixel border would leave no peak in an 8 x 8 map).
pub const TINY_DECODE: DecodeConfig = DecodeConfig {
    num_peaks: 4,
    threshold_abs: f32::MIN,
    min_distance: 1,
    exclude_border: 0,
    ..DecodeConfig::DEFAULT
};

/// Runs `model` on `frame` with both schedules (the tensor [`Runner`] and the
/// [`StreamRunner`]) and decodes the grasps of each ([`TINY_DECODE`]): a model
/// `Model::from_bytes` accepted must run on any frame, so every error here panics (fails the
/// test) with the model's spec. Both schedules must give the same output maps (CRC) and the
/// same grasps; every dequantized output value (times the width scale) and every grasp field
/// must be finite. Returns the maps' CRC.
pub fn run_both(model: &Model<'_>, frame: &[i8]) -> u32 {
    let g = model.graph();
    let spec = model.spec();
    let fail = |what: &str, e: &dyn std::fmt::Display| -> ! {
        panic!("{what} failed on a blob that parsed ({spec:?}): {e}")
    };
    if !model.is_int8() {
        return run_int16(model, frame);
    }
    let mut buf = vec![0u8; plan(g).bytes() + 16];
    let mut runner =
        Runner::new(*model, align_arena(&mut buf)).unwrap_or_else(|e| fail("Runner::new", &e));
    runner.input_mut().copy_from_slice(frame);
    runner.run().unwrap_or_else(|e| fail("Runner::run", &e));
    let crc = runner.maps_crc32();
    for head in Head::ALL {
        let q = runner.quant(g.outputs()[head as usize]);
        for &v in runner.output(head) {
            let real = q.scale * (i32::from(v) - q.zero_point) as f32;
            assert!(
                (real * TINY_DECODE.width_scale).is_finite(),
                "{head:?} value {v} dequantizes to {real} (scale {}, {spec:?})",
                q.scale
            );
        }
    }
    let grasps = runner
        .detect::<4>(&TINY_DECODE)
        .unwrap_or_else(|e| fail("Runner::detect", &e));
    let sp = stream_plan(g).unwrap_or_else(|e| fail("stream_plan", &e));
    let mut sbuf = vec![0u8; sp.bytes() + 16];
    let mut streamed = StreamRunner::new(*model, &sp, align_arena(&mut sbuf))
        .unwrap_or_else(|e| fail("StreamRunner::new", &e));
    let det = streamed
        .run_detect::<4>(frame, &TINY_DECODE)
        .unwrap_or_else(|e| fail("StreamRunner::run_detect", &e));
    assert_eq!(det.maps_crc32, crc, "schedules differ ({spec:?})");
    assert_eq!(
        det.grasps, grasps,
        "schedules decode differently ({spec:?})"
    );
    // The whole-map decoder (the reference the streaming one replaced) on the same maps.
    let out = g.output_shape();
    let maps = Head::ALL.map(|h| {
        let q = runner.quant(g.outputs()[h as usize]);
        (runner.output(h).to_vec(), q)
    });
    let qm = |m: usize| QuantMap {
        data: &maps[m].0,
        scale: maps[m].1.scale,
        zero_point: maps[m].1.zero_point,
    };
    let mut scratch = vec![0f32; decode_scratch_len_for(out.h, out.w, &TINY_DECODE)];
    let old = decode_int8::<4>(
        qm(0),
        qm(1),
        qm(2),
        qm(3),
        out.h,
        out.w,
        &mut scratch,
        &TINY_DECODE,
    )
    .unwrap_or_else(|e| fail("decode_int8", &e));
    assert_eq!(
        grasp_bits(&grasps),
        grasp_bits(&old),
        "the streaming decoder differs from the whole-map one ({spec:?})"
    );
    for gr in &grasps {
        for v in [gr.row, gr.col, gr.angle, gr.length, gr.width, gr.quality] {
            assert!(v.is_finite(), "non-finite grasp {gr:?} ({spec:?})");
        }
    }
    crc
}

/// [`run_both`] for a model with an int16 tensor: the tensor schedule runs it (its arena
/// from [`plan_mixed`]), every dequantized output is finite and the grasps decode; the
/// streamed schedule planned for its int16 tensors (`stream_plan_mixed`, the smallest plan
/// and the one keeping every tensor it can) gives the same maps and grasps, and an int8
/// plan is refused with [`StreamError::PrecisionMismatch`].
pub fn run_int16(model: &Model<'_>, frame: &[i8]) -> u32 {
    let g = model.graph();
    let spec = model.spec();
    let fail = |what: &str, e: &dyn std::fmt::Display| -> ! {
        panic!("{what} failed on an int16 blob that parsed ({spec:?}): {e}")
    };
    let mut buf = vec![0u8; plan_mixed(g, &model.wide_tensors()).bytes() + 16];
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
    for gr in &grasps {
        for v in [gr.row, gr.col, gr.angle, gr.length, gr.width, gr.quality] {
            assert!(v.is_finite(), "non-finite grasp {gr:?} ({spec:?})");
        }
    }
    let crc = runner.maps_crc32();
    let sp = stream_plan(g).unwrap_or_else(|e| fail("stream_plan", &e));
    let mut sbuf = vec![0u8; sp.bytes() + 16];
    match StreamRunner::new(*model, &sp, align_arena(&mut sbuf)) {
        Err(eca_grasp::runner::RunError::Stream(
            eca_grasp::stream::StreamError::PrecisionMismatch { tensor },
        )) => assert_eq!(
            tensor,
            model.wide_mask().trailing_zeros() as usize,
            "the first int16 tensor"
        ),
        Err(e) => fail(
            "StreamRunner::new (expected its PrecisionMismatch refusal)",
            &e,
        ),
        Ok(_) => panic!("an int8 streamed plan accepted an int16 model ({spec:?})"),
    }
    for keep in [0, u64::MAX] {
        let sp = match stream_plan_mixed(g, keep, model.wide_mask()) {
            Ok(p) => p,
            // Keeping every tensor may need more steps than the table holds.
            Err(eca_grasp::stream::StreamError::TooManySteps) if keep != 0 => continue,
            Err(e) => fail("stream_plan_mixed", &e),
        };
        let mut sbuf = vec![0u8; sp.bytes() + 16];
        let mut streamed = StreamRunner::new(*model, &sp, align_arena(&mut sbuf))
            .unwrap_or_else(|e| fail("StreamRunner::new (mixed plan)", &e));
        let det = streamed
            .run_detect::<4>(frame, &TINY_DECODE)
            .unwrap_or_else(|e| fail("StreamRunner::run_detect (mixed plan)", &e));
        assert_eq!(
            det.maps_crc32, crc,
            "schedules differ on a mixed model ({spec:?}, keep {keep:#x})"
        );
        assert_eq!(
            grasp_bits(&det.grasps),
            grasp_bits(&grasps),
            "schedules decode a mixed model differently ({spec:?})"
        );
    }
    crc
}

/// Every field of every grasp, as bits (equal bits: the same grasps, -0.0 and NaN included).
pub fn grasp_bits(g: &[eca_grasp::grasp::Grasp]) -> Vec<[u32; 6]> {
    g.iter()
        .map(|g| [g.row, g.col, g.angle, g.length, g.width, g.quality].map(f32::to_bits))
        .collect()
}

/// A random model that satisfies every reader rule: what the writer is given.
pub struct RandomModel {
    pub spec: NetSpec,
    pub quants: Vec<TensorQuant>,
    pub records: Vec<LayerRecord>,
    pub metadata: String,
}

pub fn random_model(spec: NetSpec, seed: u64) -> RandomModel {
    let g = Graph::new(spec).expect("spec");
    let mut rng = Rng::new(seed);
    let mut quants: Vec<TensorQuant> = (0..g.tensor_count())
        .map(|_| TensorQuant {
            scale: (rng.range(1, 1000) as f32) * 1e-4,
            zero_point: rng.range(-128, 127) as i32,
        })
        .collect();
    // Pooling and upsampling outputs share their input's quantization.
    for (i, n) in g.nodes().iter().enumerate() {
        if matches!(n.op, Op::MaxPool { .. } | Op::Upsample { .. }) {
            quants[i + 1] = quants[n.inputs[0]];
        }
    }
    let records = g
        .nodes()
        .iter()
        .enumerate()
        .map(|(i, n)| match n.op {
            Op::MaxPool { .. } | Op::Upsample { .. } => LayerRecord::resample(LayerOp::of(&n.op)),
            Op::Conv { spec: cs, relu, .. } => {
                let w: Vec<i8> = (0..cs.weight_len())
                    .map(|_| rng.range(-127, 127) as i8)
                    .collect();
                let bias: Vec<i32> = (0..cs.out_c)
                    .map(|_| rng.range(-100_000, 100_000) as i32)
                    .collect();
                let mult: Vec<i32> = (0..cs.out_c)
                    .map(|_| {
                        if rng.range(0, 15) == 0 {
                            0
                        } else {
                            rng.range(1 << 30, i32::MAX as i64) as i32
                        }
                    })
                    .collect();
                let shift: Vec<i32> = (0..cs.out_c).map(|_| rng.range(-31, 30) as i32).collect();
                let zp = quants[i + 1].zero_point;
                let lo = if relu { zp } else { rng.range(-128, 0) as i32 };
                let hi = rng.range(lo.max(0) as i64, 127) as i32;
                let mut r = LayerRecord::conv(&cs, &w, &bias, &mult, &shift, lo as i8, hi as i8);
                for _ in 0..rng.range(0, 6) {
                    r.scalars.push(rng.next_u64() as i32);
                }
                r
            }
            Op::Eca { k, .. } => {
                let w: Vec<i8> = (0..k).map(|_| rng.range(-128, 127) as i8).collect();
                let table: Vec<u16> = (0..256).map(|_| rng.next_u64() as u16).collect();
                // The six words the kernel reads (zero points as the tensor table has them),
                // then up to two kernel-defined ones.
                let mut scalars = EcaScalars {
                    input_zero_point: quants[n.inputs[0]].zero_point,
                    output_zero_point: quants[i + 1].zero_point,
                    index: rescale(&mut rng),
                    output: rescale(&mut rng),
                }
                .to_words()
                .to_vec();
                for _ in 0..rng.range(0, 2) {
                    scalars.push(rng.next_u64() as i32);
                }
                LayerRecord::eca(&w, &table, &scalars)
            }
            Op::Add => {
                let mut s = vec![rng.range(0, i64::from(ADD_LEFT_SHIFT)) as i32];
                for _ in 0..3 {
                    let r = rescale(&mut rng);
                    s.extend([r.multiplier, r.shift]);
                }
                if rng.range(0, 1) == 1 {
                    s.push(rng.next_u64() as i32);
                }
                LayerRecord::add(&s)
            }
        })
        .collect();
    let metadata = format!("random test model, seed {seed}, calibration: none, µ-check");
    RandomModel {
        spec,
        quants,
        records,
        metadata,
    }
}

/// A random model of format version 4: the tensors of `int16` (a tensor mask, bit `t`)
/// int16 with zero point 0, widened where the graph needs one precision (an ECA, pooling or
/// upsampling output as its input; the heads as head 0); a convolution reading or writing an
/// int16 tensor gets an int64 bias and a shift of at most 7, an addition touching one a left shift of at
/// most 15, every int16 output the int16 clamp.
pub fn random_blob_mixed(spec: NetSpec, seed: u64, int16: u64) -> Vec<u8> {
    use eca_grasp::kernels::Precision;
    let g = Graph::new(spec).expect("spec");
    let mut m = random_model(spec, seed);
    let mut wide: Vec<bool> = (0..g.tensor_count()).map(|t| int16 >> t & 1 == 1).collect();
    let heads = g.outputs();
    for _ in 0..g.tensor_count() {
        for (i, n) in g.nodes().iter().enumerate() {
            if matches!(
                n.op,
                Op::Eca { .. } | Op::MaxPool { .. } | Op::Upsample { .. }
            ) {
                let w = wide[n.inputs[0]] || wide[i + 1];
                wide[n.inputs[0]] = w;
                wide[i + 1] = w;
            }
        }
        let h = heads.iter().any(|&t| wide[t]);
        for &t in &heads {
            wide[t] = h;
        }
    }
    for (t, q) in m.quants.iter_mut().enumerate() {
        if wide[t] {
            q.zero_point = 0;
        }
    }
    let mut rng = Rng::new(seed ^ 0x16);
    for (i, n) in g.nodes().iter().enumerate() {
        let (wa, wo) = (wide[n.inputs[0]], wide[i + 1]);
        let r = &mut m.records[i];
        match n.op {
            Op::Conv { spec: cs, relu, .. } => {
                let zp = m.quants[i + 1].zero_point;
                if wo {
                    let lo = if relu { 0 } else { rng.range(-32768, 0) as i32 };
                    r.scalars[0] = lo;
                    r.scalars[1] = rng.range(lo.max(0) as i64, 32767) as i32;
                } else if relu {
                    r.scalars[0] = zp;
                }
                // TFLite's 16x8 sums (format 4): an int16 input or output.
                if wa || wo {
                    let bias: Vec<u8> = (0..cs.out_c)
                        .flat_map(|_| rng.range(-1 << 40, 1 << 40).to_le_bytes())
                        .collect();
                    r.sections[1] = bias;
                    let shifts: Vec<u8> = (0..cs.out_c)
                        .flat_map(|_| (rng.range(-31, 7) as i32).to_le_bytes())
                        .collect();
                    r.sections[3] = shifts;
                }
            }
            Op::Eca { .. } => {
                r.scalars[0] = m.quants[n.inputs[0]].zero_point;
                r.scalars[1] = m.quants[i + 1].zero_point;
            }
            Op::Add => {
                if wa || wo || wide[n.inputs[1]] {
                    r.scalars[0] = rng.range(0, 15) as i32;
                }
            }
            Op::MaxPool { .. } | Op::Upsample { .. } => {}
        }
    }
    let precisions: Vec<Precision> = wide
        .iter()
        .map(|&w| if w { Precision::Int16 } else { Precision::Int8 })
        .collect();
    eca_grasp::blob::write_blob_mixed(m.spec, &m.quants, &precisions, &m.records, &m.metadata)
        .expect("valid random mixed model")
}

pub fn random_blob(spec: NetSpec, seed: u64) -> Vec<u8> {
    let m = random_model(spec, seed);
    write_blob(m.spec, &m.quants, &m.records, &m.metadata).expect("valid random model")
}

/// Offset of node `i`'s record.
pub fn rec(g: &Graph, i: usize) -> usize {
    layer_table_offset(g.len()) + RECORD_LEN * i
}

/// Offset and length of section `j` of node `i`.
pub fn section(b: &[u8], g: &Graph, i: usize, j: usize) -> (usize, usize) {
    let at = rec(g, i) + record::SECTIONS + 8 * j;
    (get_u32(b, at) as usize, get_u32(b, at + 4) as usize)
}

pub fn get_u32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}
pub fn set_u16(b: &mut [u8], at: usize, v: u16) {
    b[at..at + 2].copy_from_slice(&v.to_le_bytes());
}
pub fn set_u32(b: &mut [u8], at: usize, v: u32) {
    b[at..at + 4].copy_from_slice(&v.to_le_bytes());
}
pub fn set_i32(b: &mut [u8], at: usize, v: i32) {
    b[at..at + 4].copy_from_slice(&v.to_le_bytes());
}

/// Start of the data region of a blob.
pub fn data_start(b: &[u8], g: &Graph) -> usize {
    let m = get_u32(b, eca_grasp::blob::header::METADATA_LEN) as usize;
    eca_grasp::blob::align16(metadata_offset(g.len()) + m)
}

/// Exercises every accessor of a model and checks what the reader promises; returns a
/// checksum of everything read so the work is not optimised away.
pub fn exercise(model: &Model<'_>) -> u64 {
    let g = model.graph();
    assert_eq!(Graph::new(model.spec()).unwrap(), *g);
    let mut acc = model.metadata().len() as u64;
    for t in 0..g.tensor_count() {
        let q = model.tensor_quant(t).expect("tensor in range");
        assert!(q.scale.is_finite() && q.scale > 0.0);
        assert!((-128..=127).contains(&q.zero_point));
        acc = acc.wrapping_add(q.zero_point as u64);
    }
    assert!(model.tensor_quant(g.tensor_count()).is_none());
    assert!(model.layer(g.len()).is_none());
    assert_eq!(model.layers().count(), g.len());
    for (i, n) in g.nodes().iter().enumerate() {
        let l = model.layer(i).expect("layer in range");
        assert_eq!(l.index(), i);
        assert_eq!(l.op(), LayerOp::of(&n.op));
        assert_eq!(l.sections().len(), l.op().section_count());
        assert!(l.scalars().len() <= 8);
        match l.params() {
            LayerParams::Conv(c) => {
                let Op::Conv { spec, relu, .. } = n.op else {
                    panic!("node {i} is not a conv")
                };
                assert_eq!(c.spec, spec);
                assert_eq!(c.relu, relu);
                assert_eq!(c.weights.len(), spec.weight_len());
                assert!(c.weights.iter().all(|&w| w != -128));
                assert_eq!(c.bias.len() + c.bias64.len(), spec.out_c);
                assert_eq!(c.multiplier.len(), spec.out_c);
                assert_eq!(c.shift.len(), spec.out_c);
                assert!(c.multiplier.iter().all(|m| m == 0 || m >= 1 << 30));
                assert!(c.shift.iter().all(|s| (-31..=30).contains(&s)));
                assert!(c.act_min <= c.act_max);
                assert!(c.multiplier.try_get(spec.out_c).is_none());
                acc = acc
                    .wrapping_add(
                        c.weights
                            .iter()
                            .fold(0u64, |a, &w| a.wrapping_add(w as u64)),
                    )
                    .wrapping_add(c.bias.iter().fold(0u64, |a, b| a.wrapping_add(b as u64)));
            }
            LayerParams::Eca(e) => {
                let Op::Eca { k, .. } = n.op else {
                    panic!("node {i} is not ECA")
                };
                assert_eq!(e.k, k);
                assert_eq!(e.weights.len(), k);
                assert_eq!(e.table.len(), 256);
                // The scalars the kernel reads are present, valid, and agree with the table.
                let w = e.scalars.as_slice();
                assert!(w.len() >= EcaScalars::WORDS);
                let s = EcaScalars::from_words(w[..EcaScalars::WORDS].try_into().unwrap());
                assert_eq!(s.validate(), Ok(()));
                let zp = |t| model.tensor_quant(t).unwrap().zero_point;
                assert_eq!(s.input_zero_point, zp(n.inputs()[0]));
                assert_eq!(s.output_zero_point, zp(i + 1));
                acc = acc.wrapping_add(e.table.iter().fold(0u64, |a, v| a.wrapping_add(v as u64)));
            }
            LayerParams::Add(a) => {
                assert!(matches!(n.op, Op::Add));
                assert!((0..=ADD_LEFT_SHIFT).contains(&a.left_shift));
                for (m, sh) in [
                    (a.in1_multiplier, a.in1_shift),
                    (a.in2_multiplier, a.in2_shift),
                    (a.out_multiplier, a.out_shift),
                ] {
                    assert!(Rescale::new(m, sh).is_valid(), "{m} {sh}");
                }
                acc = acc.wrapping_add(a.left_shift as u64);
            }
            LayerParams::Resample(r) => {
                assert_eq!(r.op, ResampleGeometry::for_node(g, i).unwrap().unwrap().op);
                assert_eq!(
                    model.tensor_quant(i + 1).unwrap(),
                    model.tensor_quant(n.inputs()[0]).unwrap()
                );
            }
        }
    }
    acc
}
