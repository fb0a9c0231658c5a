//! Conformance of every kernel backend against the reference (byte-identical outputs on random
//! shapes, data and parameters), and of the reference against float arithmetic.

use crate::kernels_common::{graph_geometries, ConvProblem, I8s, QuantizedConv, Rng};
use eca_grasp::graph::{ConvSpec, Shape};
use eca_grasp::kernels::wide::{ConvBias, WideConv, WideStage};
use eca_grasp::kernels::{
    row_span, AddParams, Backend, Buffer, ConvGeometry, EcaQuant, KernelError, Optimized,
    OutputStage, Reference, Resample, ResampleGeometry, RescaleOf, Rows,
};
use eca_grasp::kernels::{Precision, WeightLayout};
use eca_grasp::quant::{I32s, I64s, QuantParams, Rescale};
use proptest::prelude::*;
use proptest::strategy::ValueTree;

/// Cases per property: the shapes are small, so this keeps each property around a second on
/// the 2-core CI machine while covering every geometry dozens of times.
const CASES: u32 = 256;

/// Requantization rounds once per step (Q31 multiply, then power-of-two division), so an int8
/// result can differ from round(real / scale) by one step: the bound for conv / convT vs float.
const FLOAT_LSB_TOLERANCE: i32 = 1;

/// ECA vs float: the gate comes from a 256-entry table with step <= 8 / 128, so it is off by at
/// most sigmoid' * step / 2 <= 1 / 128; times |x| <= 255 steps of the input this is up to 2
/// output steps when the output scale equals the input's, plus the final rounding. With a
/// finer output scale the gate error grows by `in_scale / out_scale` output steps per input
/// step, so the bound of a case is `max(3, 1 + ceil(2 * in_scale / out_scale))`.
const ECA_LSB_TOLERANCE: i32 = 3;

/// The ECA-vs-float bound of one case (see [`ECA_LSB_TOLERANCE`]).
fn eca_tolerance(in_q: QuantParams, out_q: QuantParams) -> i32 {
    let ratio = f64::from(in_q.scale) / f64::from(out_q.scale);
    ECA_LSB_TOLERANCE.max(1 + (2.0 * ratio).ceil() as i32)
}

/// `CASES` cases, no failure files (the seeds are printed on failure).
fn config() -> ProptestConfig {
    ProptestConfig {
        cases: CASES,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// A random convolution: geometry from the graph, small shape, random data and rescales.
fn conv_problem(transposed: bool) -> impl Strategy<Value = ConvProblem> {
    let geoms: Vec<_> = graph_geometries()
        .into_iter()
        .filter(|g| g.0 == transposed)
        .collect();
    assert!(!geoms.is_empty());
    (
        0..geoms.len(),
        1usize..=24,
        1usize..=24,
        1usize..=20,
        1usize..=20,
        any::<u64>(),
        any::<bool>(),
    )
        .prop_filter_map(
            "empty output",
            move |(gi, in_c, out_c, h, w, seed, relu)| {
                let (transposed, k, stride, pad, out_pad, dilation) = geoms[gi];
                let spec = ConvSpec {
                    transposed,
                    in_c,
                    out_c,
                    k,
                    stride,
                    pad,
                    out_pad,
                    dilation,
                };
                let mut rng = Rng::new(seed);
                // shifts scattered by 3 octaves around the typical one: mostly in range, with
                // some saturating and some near-zero cases
                ConvProblem::random(spec, Shape::new(in_c, h, w), &mut rng, 3, relu)
            },
        )
}

fn run_conv<B: Backend>(p: &ConvProblem) -> Result<Vec<i8>, KernelError> {
    let mut out = p.output_buffer();
    B::conv(&p.params(), &p.input, &mut out)?;
    Ok(out)
}

/// What a backend must reproduce, byte for byte, on a random problem: the reference's
/// whole-tensor output, both whole-tensor and row by row through a ring ([`conv_rows`]).
fn conv_conforms<B: Backend>(p: &ConvProblem) -> Result<(), TestCaseError> {
    let want = run_conv::<Reference>(p).unwrap();
    let got = run_conv::<B>(p).unwrap();
    prop_assert_eq!(&got, &want, "{} differs on {:?}", B::NAME, p.geometry);
    conv_rows_equal::<B>(p, &want)?;
    conv_prepared_equal::<B>(p, &want)
}

/// `B`'s prepared kernel ([`Backend::prepare_conv`], what the runners hold) gives `want`
/// whole and row by row, and so does a kernel prepared by another backend (no route, or
/// another configuration's route: `B` chooses again).
fn conv_prepared_equal<B: Backend>(p: &ConvProblem, want: &[i8]) -> Result<(), TestCaseError> {
    let params = p.params();
    let mine = B::prepare_conv(&params).unwrap();
    let kernels = [
        (mine, "its own"),
        (Reference::prepare_conv(&params).unwrap(), "the reference's"),
        (
            eca_grasp::kernels::optimized::SmladTiles::prepare_conv(&params).unwrap(),
            "the Cortex-M tiles'",
        ),
        (Optimized::prepare_conv(&params).unwrap(), "the optimized"),
    ];
    let g = p.geometry;
    let slots = row_span(g.spec).min(g.input.h);
    let (rl, ol) = (g.input.w * g.input.c, g.output.w * g.output.c);
    for (k, whose) in kernels {
        let mut out = p.output_buffer();
        B::conv_prepared(&k, &p.input, &mut out).unwrap();
        prop_assert_eq!(
            &out[..],
            want,
            "{} conv_prepared, {} kernel",
            B::NAME,
            whose
        );
        let mut ring = vec![0i8; slots * rl];
        let mut rng = Rng::new(p.input_zero_point as u64 ^ 0x5eed);
        let mut rows_out = p.output_buffer();
        for oy in 0..g.output.h {
            fill_ring(&mut ring, &p.input, rl, slots, conv_reads(&g, oy), &mut rng);
            let rows = Rows::ring(&ring, rl, slots).unwrap();
            B::conv_row_prepared(&k, rows, oy, &mut rows_out[oy * ol..][..ol]).unwrap();
        }
        prop_assert_eq!(
            &rows_out[..],
            want,
            "{} conv_row_prepared, {} kernel",
            B::NAME,
            whose
        );
    }
    Ok(())
}

/// `B`'s row-by-row convolution through a ring ([`conv_rows`]) equals `want`.
fn conv_rows_equal<B: Backend>(p: &ConvProblem, want: &[i8]) -> Result<(), TestCaseError> {
    let rows = conv_rows::<B>(p, p.input_zero_point as u64);
    prop_assert_eq!(
        &rows[..],
        want,
        "{} conv_row differs on {:?}",
        B::NAME,
        p.geometry
    );
    Ok(())
}

/// Input rows `lo..=hi` (clipped to the input) between the first and the last one output row
/// `oy` of `g` reads; `None` when it reads none (only bias).
fn conv_reads(g: &ConvGeometry, oy: usize) -> Option<(usize, usize)> {
    let s = g.spec;
    let ih = g.input.h as isize;
    let (lo, hi) = if s.transposed {
        // taps ky with oy + p - ky = iy * stride
        let t = oy as isize + s.pad as isize;
        let ys: Vec<isize> = (0..s.k as isize)
            .filter(|ky| (t - ky).rem_euclid(s.stride as isize) == 0)
            .map(|ky| (t - ky).div_euclid(s.stride as isize))
            .filter(|&iy| iy >= 0 && iy < ih)
            .collect();
        (*ys.iter().min()?, *ys.iter().max()?)
    } else {
        let lo = (oy * s.stride) as isize - s.pad as isize;
        let hi = lo + s.span() as isize - 1;
        (lo.max(0), hi.min(ih - 1))
    };
    (lo <= hi).then_some((lo as usize, hi as usize))
}

/// Fills `ring` (`slots` rows of `row_len`) as the streamed runner does for one output row:
/// input rows `lo..=hi` of `input` in slots `y % slots` (checked distinct), random values in
/// every other slot (so a kernel reading a row it was not given shows).
fn fill_ring(
    ring: &mut [i8],
    input: &[i8],
    row_len: usize,
    slots: usize,
    reads: Option<(usize, usize)>,
    rng: &mut Rng,
) {
    for v in ring.iter_mut() {
        *v = rng.i8();
    }
    if let Some((lo, hi)) = reads {
        assert!(hi - lo < slots, "rows {lo}..={hi} do not fit {slots} slots");
        for y in lo..=hi {
            let s = y % slots;
            ring[s * row_len..][..row_len].copy_from_slice(&input[y * row_len..][..row_len]);
        }
    }
}

/// `B::conv_row` for every output row, from a ring of exactly the slots one output row needs
/// (`row_span(spec)`, or the input's height when smaller): what the streamed runner does.
fn conv_rows<B: Backend>(p: &ConvProblem, seed: u64) -> Vec<i8> {
    let g = p.geometry;
    let slots = row_span(g.spec).min(g.input.h);
    let (rl, ol) = (g.input.w * g.input.c, g.output.w * g.output.c);
    let mut ring = vec![0i8; slots * rl];
    let mut out = p.output_buffer();
    let params = p.params();
    let mut rng = Rng::new(seed);
    for oy in 0..g.output.h {
        fill_ring(&mut ring, &p.input, rl, slots, conv_reads(&g, oy), &mut rng);
        let rows = Rows::ring(&ring, rl, slots).unwrap();
        B::conv_row(&params, rows, oy, &mut out[oy * ol..][..ol]).unwrap();
    }
    out
}

/// A random convolution of free geometry: kernel 1..=9, strides and dilations from the given
/// ranges (transposed ones dense), padding 0..=8, output padding 0..=2 below the stride
/// (transposed only), small odd and even sizes and channel counts.
fn free_conv(
    transposed: bool,
    strides: std::ops::RangeInclusive<usize>,
    dilations: std::ops::RangeInclusive<usize>,
) -> impl Strategy<Value = ConvProblem> {
    (
        (1usize..=9, strides, 0usize..=8, 0usize..=2, dilations),
        (1usize..=5, 1usize..=6, 1usize..=17, 1usize..=17),
        any::<u64>(),
        any::<bool>(),
    )
        .prop_filter_map(
            "invalid geometry",
            move |((k, stride, pad, out_pad, dilation), (in_c, out_c, h, w), seed, relu)| {
                let spec = ConvSpec {
                    transposed,
                    in_c,
                    out_c,
                    k,
                    stride,
                    pad,
                    out_pad: if transposed { out_pad % stride } else { 0 },
                    dilation: if transposed { 1 } else { dilation },
                };
                let mut rng = Rng::new(seed);
                ConvProblem::random(spec, Shape::new(in_c, h, w), &mut rng, 3, relu)
            },
        )
}

/// A max-pooling or bilinear upsampling problem.
#[derive(Clone, Debug)]
struct ResampleProblem {
    geometry: ResampleGeometry,
    input: Vec<i8>,
}

/// Pooling with k 2 or 3 (odd sizes floor), upsampling by 2 or 3, on sizes including 1 x N
/// and N x 1 inputs and odd channel counts.
fn resample_problem() -> impl Strategy<Value = ResampleProblem> {
    let sizes = || prop::sample::select(vec![1usize, 1, 2, 3, 4, 5, 6, 7, 9, 11, 13]);
    (
        any::<bool>(),
        2usize..=3,
        1usize..=7,
        sizes(),
        sizes(),
        any::<u64>(),
    )
        .prop_filter_map(
            "input smaller than the window",
            |(pool, n, c, h, w, seed)| {
                let op = if pool {
                    Resample::MaxPool { k: n }
                } else {
                    Resample::Upsample { factor: n }
                };
                let geometry = ResampleGeometry::new(op, Shape::new(c, h, w)).ok()?;
                let mut rng = Rng::new(seed);
                Some(ResampleProblem {
                    geometry,
                    input: rng.i8s(geometry.input_len()),
                })
            },
        )
}

fn run_resample<B: Backend>(p: &ResampleProblem) -> Vec<i8> {
    let mut out = vec![0i8; p.geometry.output_len()];
    B::resample(&p.geometry, &p.input, &mut out).unwrap();
    out
}

/// `B::resample_row` for every output row from a ring of exactly `row_span()` slots.
fn resample_rows<B: Backend>(p: &ResampleProblem, seed: u64) -> Vec<i8> {
    let g = p.geometry;
    let slots = g.row_span();
    let (rl, ol) = (g.input.w * g.input.c, g.output.w * g.output.c);
    let mut ring = vec![0i8; slots * rl];
    let mut out = vec![0i8; g.output_len()];
    let mut rng = Rng::new(seed);
    for oy in 0..g.output.h {
        fill_ring(&mut ring, &p.input, rl, slots, Some(g.reads(oy)), &mut rng);
        let rows = Rows::ring(&ring, rl, slots).unwrap();
        B::resample_row(&g, rows, oy, &mut out[oy * ol..][..ol]).unwrap();
    }
    out
}

/// Whole tensor, row by row through a ring, and (pooling) in place: all equal the reference.
fn resample_conforms<B: Backend>(p: &ResampleProblem) -> Result<(), TestCaseError> {
    let want = run_resample::<Reference>(p);
    let got = run_resample::<B>(p);
    prop_assert_eq!(&got, &want, "{} resample on {:?}", B::NAME, p.geometry);
    resample_paths_equal::<B>(p, &want)
}

/// `B`'s row-by-row resampling and (pooling) its in-place pooling equal `want`.
fn resample_paths_equal<B: Backend>(p: &ResampleProblem, want: &[i8]) -> Result<(), TestCaseError> {
    let rows = resample_rows::<B>(p, want.len() as u64);
    prop_assert_eq!(
        &rows[..],
        want,
        "{} resample_row on {:?}",
        B::NAME,
        p.geometry
    );
    if let Resample::MaxPool { .. } = p.geometry.op {
        let mut data = p.input.clone();
        B::max_pool_in_place(&p.geometry, &mut data).unwrap();
        prop_assert_eq!(
            &data[..want.len()],
            want,
            "{} max_pool_in_place on {:?}",
            B::NAME,
            p.geometry
        );
    }
    Ok(())
}

#[derive(Clone, Debug)]
struct AddProblem {
    params: AddParams,
    a: Vec<i8>,
    b: Vec<i8>,
}

fn add_problem() -> impl Strategy<Value = AddProblem> {
    (1usize..=3000, any::<u64>(), any::<bool>()).prop_map(|(n, seed, tflite)| {
        let mut rng = Rng::new(seed);
        let q = |rng: &mut Rng| {
            QuantParams::new(
                (0.001 + rng.unit() * 0.2) as f32,
                rng.range(-128, 127) as i32,
            )
        };
        let params = if tflite {
            AddParams::from_quant(q(&mut rng), q(&mut rng), q(&mut rng))
        } else {
            // arbitrary rescales, including positive shifts and clamps
            let r = |rng: &mut Rng| {
                Rescale::new(
                    rng.range(1 << 30, i32::MAX as i64) as i32,
                    rng.range(-31, 3) as i32,
                )
            };
            let lo = rng.range(-128, 127) as i32;
            AddParams {
                a_zero_point: rng.range(-128, 127) as i32,
                a: r(&mut rng),
                b_zero_point: rng.range(-128, 127) as i32,
                b: r(&mut rng),
                left_shift: rng.range(0, 20) as i32,
                rescale: r(&mut rng),
                output: OutputStage {
                    zero_point: rng.range(-128, 127) as i32,
                    min: lo,
                    max: rng.range(i64::from(lo), 127) as i32,
                },
            }
        };
        AddProblem {
            params,
            a: rng.i8s(n),
            b: rng.i8s(n),
        }
    })
}

fn add_conforms<B: Backend>(p: &AddProblem) -> Result<(), TestCaseError> {
    let mut want = vec![0; p.a.len()];
    Reference::add(&p.params, &p.a, &p.b, &mut want).unwrap();
    let mut got = vec![0; p.a.len()];
    B::add(&p.params, &p.a, &p.b, &mut got).unwrap();
    prop_assert_eq!(&got, &want, "{} add", B::NAME);
    add_in_place_equals::<B>(p, &want)
}

/// `B`'s in-place addition equals `want`.
fn add_in_place_equals<B: Backend>(p: &AddProblem, want: &[i8]) -> Result<(), TestCaseError> {
    let mut in_place = p.a.clone();
    B::add_in_place(&p.params, &mut in_place, &p.b).unwrap();
    prop_assert_eq!(&in_place[..], want, "{} add_in_place", B::NAME);
    Ok(())
}

#[derive(Clone, Debug)]
struct EcaProblem {
    quant: EcaQuant,
    shape: Shape,
    input: Vec<i8>,
    in_q: QuantParams,
    out_q: QuantParams,
    float_weights: Vec<f32>,
}

fn eca_problem() -> impl Strategy<Value = EcaProblem> {
    (
        1usize..=70,
        1usize..=20,
        1usize..=20,
        prop::sample::select(vec![1usize, 3, 5, 7]),
        any::<u64>(),
    )
        .prop_map(|(c, h, w, k, seed)| {
            let mut rng = Rng::new(seed);
            let in_q = QuantParams::new(
                (0.002 + rng.unit() * 0.1) as f32,
                rng.range(-128, 127) as i32,
            );
            let out_q = QuantParams::new(
                in_q.scale * (0.5 + rng.unit()) as f32,
                rng.range(-128, 127) as i32,
            );
            let float_weights: Vec<f32> = (0..k).map(|_| (rng.unit() * 4.0 - 2.0) as f32).collect();
            let quant = EcaQuant::new(in_q, out_q, &float_weights).unwrap();
            // a per-channel offset makes the means (and so the gates) differ between channels
            let offsets: Vec<i64> = (0..c).map(|_| rng.range(-100, 100)).collect();
            let input = (0..h * w * c)
                .map(|i| (offsets[i % c] + rng.range(-40, 40)).clamp(-128, 127) as i8)
                .collect();
            EcaProblem {
                quant,
                shape: Shape::new(c, h, w),
                input,
                in_q,
                out_q,
                float_weights,
            }
        })
}

fn run_eca<B: Backend>(p: &EcaProblem) -> Vec<i8> {
    let bytes = p.quant.table_bytes();
    let params = p.quant.params(&bytes);
    let mut out = vec![0; p.input.len()];
    B::eca(&params, p.shape, &p.input, &mut out).unwrap();
    out
}

fn eca_conforms<B: Backend>(p: &EcaProblem) -> Result<(), TestCaseError> {
    let want = run_eca::<Reference>(p);
    let got = run_eca::<B>(p);
    prop_assert_eq!(&got, &want, "{} eca", B::NAME);
    eca_in_place_equals::<B>(p, &want)?;
    eca_rows_equal::<B>(p, &want)
}

/// The streamed schedule's row-wise ECA with `B`'s kernels equals `want`: channel sums
/// accumulated row by row ([`Backend::channel_sums`]), the gates
/// ([`eca_grasp::kernels::EcaParams::sums_to_gates`]), then each row scaled
/// ([`Backend::eca_scale`], and in place).
fn eca_rows_equal<B: Backend>(p: &EcaProblem, want: &[i8]) -> Result<(), TestCaseError> {
    let bytes = p.quant.table_bytes();
    let params = p.quant.params(&bytes);
    let (c, row) = (p.shape.c, p.shape.w * p.shape.c);
    let mut gates = vec![0i32; c];
    for r in p.input.chunks(row) {
        B::channel_sums(&mut gates, r);
    }
    params
        .sums_to_gates(&mut gates, p.shape.h * p.shape.w)
        .unwrap();
    let mut out = vec![0; p.input.len()];
    for (src, dst) in p.input.chunks(row).zip(out.chunks_mut(row)) {
        B::eca_scale(&params, &gates, src, dst);
    }
    prop_assert_eq!(&out[..], want, "{} eca rows", B::NAME);
    let mut in_place = p.input.clone();
    for r in in_place.chunks_mut(row) {
        B::eca_scale_in_place(&params, &gates, r);
    }
    prop_assert_eq!(&in_place[..], want, "{} eca rows in place", B::NAME);
    Ok(())
}

/// `B`'s in-place ECA equals `want`.
fn eca_in_place_equals<B: Backend>(p: &EcaProblem, want: &[i8]) -> Result<(), TestCaseError> {
    let bytes = p.quant.table_bytes();
    let params = p.quant.params(&bytes);
    let mut in_place = p.input.clone();
    B::eca_in_place(&params, p.shape, &mut in_place).unwrap();
    prop_assert_eq!(&in_place[..], want, "{} eca_in_place", B::NAME);
    Ok(())
}

/// True when a backend can run here; otherwise prints `NOT RUN: ...` (the run's output then
/// says which backend was not checked) or, under CI (`CI` set), fails: CI must run every
/// backend its machine has instructions for. `.ci/run` reads the CPU's flags and sets
/// `ECA_GRASP_CPU_LACKS` (e.g. `avx512_vnni`) only on a machine that really lacks them, and says
/// so in its log; then the backend is `NOT RUN` there too, never silently passed.
fn available(backend: &str, here: bool, why: &str) -> bool {
    if here {
        return true;
    }
    let msg = format!("conformance of backend {backend:?}: {why}");
    let lacks = std::env::var("ECA_GRASP_CPU_LACKS").unwrap_or_default();
    let excused = backend.contains("vnni") && lacks.split(',').any(|f| f == "avx512_vnni");
    if std::env::var_os("CI").is_some() && !excused {
        panic!("{msg}; CI must run it");
    }
    eprintln!("NOT RUN: {msg}");
    false
}

/// A random 16x8 convolution ([`WideConv`]): plain, strided, dilated or transposed, each pair
/// of input and output precisions, odd and multiple-of-4 channel counts, both weight layouts
/// where allowed, parameters in the ranges the blob reader accepts (it validates), from
/// `seed`. The buffers: the weights, the bias, multiplier and shift bytes, and the input.
struct WideProblem {
    spec: ConvSpec,
    shape: Shape,
    layout: WeightLayout,
    input: Precision,
    /// TFLite's 16x8 sums (an int64 bias: every int16 input, and half the int8 ones, as a
    /// format-4 blob's convolutions from int8 to int16), else the int8 recipe.
    wide_sums: bool,
    input_zero_point: i32,
    output: WideStage,
    weights: Vec<i8>,
    bias: Vec<u8>,
    multiplier: Vec<u8>,
    shift: Vec<u8>,
    x: Vec<i16>,
}

impl WideProblem {
    fn new(seed: u64) -> Option<Self> {
        let mut rng = eca_grasp::rng::Rng::new(seed);
        let transposed = rng.below(3) == 0;
        let k = 1 + rng.below(4);
        let stride = 1 + rng.below(if transposed { 2 } else { 3 });
        let dilation = if transposed { 1 } else { 1 + rng.below(2) };
        let chans = [1, 3, 4, 8, 16, 20];
        let spec = ConvSpec {
            transposed,
            in_c: chans[rng.below(chans.len())],
            out_c: chans[rng.below(chans.len())],
            k,
            stride,
            pad: rng.below(k),
            out_pad: if transposed { rng.below(stride) } else { 0 },
            dilation,
        };
        let shape = Shape::new(spec.in_c, 1 + rng.below(9), 1 + rng.below(9));
        let geometry = ConvGeometry::new(spec, shape).ok()?;
        let layout = if WeightLayout::Columns.allowed_for(&spec) && rng.below(2) == 0 {
            WeightLayout::Columns
        } else {
            WeightLayout::Ohwi
        };
        let (input, out) = (Precision::ALL[rng.below(2)], Precision::ALL[rng.below(2)]);
        let input_zero_point = match input {
            Precision::Int8 => rng.range(-128, 127) as i32,
            Precision::Int16 => 0,
        };
        let out_zp = match out {
            Precision::Int8 => rng.range(-128, 127) as i32,
            Precision::Int16 => 0,
        };
        let x: Vec<i16> = (0..geometry.input_len())
            .map(|_| rng.range(input.min() as i64, input.max() as i64) as i16)
            .collect();
        let weights: Vec<i8> = (0..geometry.weight_len()).map(|_| rng.i8()).collect();
        let taps = (k * k * spec.in_c) as f64 / (stride * stride) as f64;
        let typical = taps.sqrt() * 74.0 * (input.max() as f64 / 2.0 + 1.0);
        let target = (out.max() as f64 + 1.0) / 8.0;
        let wide_sums = input == Precision::Int16 || rng.below(2) == 0;
        let top = if wide_sums { 7 } else { 30 };
        let mut bias = Vec::new();
        let (mut multiplier, mut shift) = (Vec::new(), Vec::new());
        for _ in 0..spec.out_c {
            let b = rng.range(-2 * typical as i64, 2 * typical as i64);
            if wide_sums {
                bias.extend_from_slice(&b.to_le_bytes());
            } else {
                bias.extend_from_slice(&(b as i32).to_le_bytes());
            }
            let sh = ((target / typical).log2().round() as i32 + rng.range(-1, 1) as i32)
                .clamp(-31, top);
            multiplier
                .extend_from_slice(&(rng.range(1 << 30, i32::MAX as i64) as i32).to_le_bytes());
            shift.extend_from_slice(&sh.to_le_bytes());
        }
        Some(WideProblem {
            spec,
            shape,
            layout,
            input,
            wide_sums,
            input_zero_point,
            output: WideStage::with_relu(out, out_zp, rng.below(2) == 0),
            weights,
            bias,
            multiplier,
            shift,
            x,
        })
    }

    fn conv(&self) -> WideConv<'_> {
        WideConv {
            geometry: ConvGeometry::new(self.spec, self.shape).unwrap(),
            weights: &self.weights,
            layout: self.layout,
            bias: if self.wide_sums {
                ConvBias::Int64(I64s::new(&self.bias).unwrap())
            } else {
                ConvBias::Int32(I32s::new(&self.bias).unwrap())
            },
            multiplier: I32s::new(&self.multiplier).unwrap(),
            shift: I32s::new(&self.shift).unwrap(),
            input: self.input,
            input_zero_point: self.input_zero_point,
            output: self.output,
        }
    }

    /// The input in its precision's bytes (int16: the `x` buffer itself, 2-aligned).
    fn input_bytes(&self) -> Vec<u8> {
        match self.input {
            Precision::Int8 => self.x.iter().map(|&v| v as i8 as u8).collect(),
            Precision::Int16 => bytemuck::cast_slice(&self.x).to_vec(),
        }
    }
}

/// `B::wide_conv` gives [`WideConv::run_direct`]'s bytes (the definition the unit tests check
/// against exact sums), from a 2-aligned input.
fn wide_conv_conforms<B: Backend>(seed: u64) -> Result<(), TestCaseError> {
    let Some(p) = WideProblem::new(seed) else {
        return Ok(());
    };
    let conv = p.conv();
    if conv.validate().is_err() {
        return Ok(());
    }
    let bytes = p.input_bytes();
    // 2-aligned: the arena's tensors are 16-aligned.
    let words: Vec<u16> = bytes
        .chunks(2)
        .map(|b| u16::from_le_bytes([b[0], *b.get(1).unwrap_or(&0)]))
        .collect();
    let input = &bytemuck::cast_slice::<u16, u8>(&words)[..bytes.len()];
    let len = conv.geometry.output_len() * conv.output.precision.bytes();
    let mut want = vec![0u8; len];
    conv.run_direct(input, &mut want).unwrap();
    let mut got = vec![0u8; len];
    B::wide_conv(&conv, input, &mut got).unwrap();
    prop_assert_eq!(
        got,
        want,
        "{:?} {} -> {}",
        p.spec,
        p.input,
        conv.output.precision
    );
    Ok(())
}

/// `B::wide_conv` and `B::wide_conv_row` give [`WideConv::run_direct`]'s bytes where the
/// sums leave int32: every input `-32768` and every weight `-128` (each product `2^22`),
/// 508 to 648 products an output, so that a kernel summing a pixel in one int32 wraps, or
/// just does not. The
/// multiplier scales the sums into the int16 range, so that the outputs are not all clamped.
fn wide_conv_extremes<B: Backend>() {
    let cases = [
        (false, 3, 1, 1, 64, 4, 5),
        (true, 4, 2, 1, 144, 2, 4),
        (false, 9, 1, 4, 8, 3, 10),
        (false, 3, 2, 1, 64, 3, 6),
        // One tap: 508 products (an int32 holds their sum, 2^31 - 2^24) and 512 (2^31: it
        // wraps).
        (false, 1, 1, 0, 508, 2, 3),
        (false, 1, 1, 0, 512, 2, 3),
    ];
    for (transposed, k, stride, pad, in_c, out_c, n) in cases {
        let spec = ConvSpec {
            transposed,
            in_c,
            out_c,
            k,
            stride,
            pad,
            out_pad: 0,
            dilation: 1,
        };
        let shape = Shape::new(in_c, n, n);
        let geometry = ConvGeometry::new(spec, shape).unwrap();
        let p = WideProblem {
            spec,
            shape,
            layout: WeightLayout::Ohwi,
            input: Precision::Int16,
            wide_sums: true,
            input_zero_point: 0,
            output: WideStage::none(Precision::Int16, 0),
            weights: vec![-128; geometry.weight_len()],
            bias: (0..out_c)
                .flat_map(|c| (c as i64 * 1000).to_le_bytes())
                .collect(),
            multiplier: (0..out_c)
                .flat_map(|_| (1i32 << 30).to_le_bytes())
                .collect(),
            shift: (0..out_c).flat_map(|_| (-16i32).to_le_bytes()).collect(),
            x: vec![-32768; geometry.input_len()],
        };
        let conv = p.conv();
        conv.validate().unwrap();
        let input = p.input_bytes();
        let len = geometry.output_len() * 2;
        let mut want = vec![0u8; len];
        // (`run_direct` takes any alignment; the backends' whole-tensor entry realigns.)
        conv.run_direct(&input, &mut want).unwrap();
        let values: Vec<i16> = want
            .chunks(2)
            .map(|b| i16::from_le_bytes([b[0], b[1]]))
            .collect();
        assert!(
            // A sum of 2^30 gives 2^30 / 2 / 2^16 = 8192.
            values.iter().any(|&v| v > 8192 && v < i16::MAX),
            "{spec:?}: the sums above 2^31 reach the output unclamped"
        );
        let mut got = vec![0u8; len];
        B::wide_conv(&conv, &input, &mut got).unwrap();
        assert_eq!(got, want, "{} wide_conv {spec:?}", B::NAME);
        let (in_row, out_row) = (n * in_c * 2, geometry.output.w * out_c * 2);
        // 2-aligned, as the arena's rings are (`input_bytes` is a copy: realign it).
        let words: Vec<u16> = input
            .chunks(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
            .collect();
        let aligned: &[u8] = bytemuck::cast_slice(&words);
        for oy in 0..geometry.output.h {
            let view = Rows::whole(bytemuck::cast_slice(aligned), in_row, n).unwrap();
            let mut row = vec![0u8; out_row];
            B::wide_conv_row(&conv, view, oy, &mut row).unwrap();
            assert_eq!(
                row,
                want[oy * out_row..][..out_row],
                "{} row {oy} {spec:?}",
                B::NAME
            );
        }
    }
}

/// Input rows output row `oy` of `spec` reads (`n` input rows).
fn rows_read(spec: &ConvSpec, oy: usize, n: usize) -> Vec<usize> {
    let (s, pad) = (spec.stride as isize, spec.pad as isize);
    let mut rows: Vec<usize> = (0..spec.k as isize)
        .filter_map(|ky| {
            let t = if spec.transposed {
                let t = oy as isize + pad - ky;
                if t % s != 0 {
                    return None;
                }
                t / s
            } else {
                oy as isize * s + ky * spec.dilation as isize - pad
            };
            (t >= 0 && (t as usize) < n).then_some(t as usize)
        })
        .collect();
    rows.sort_unstable();
    rows.dedup();
    rows
}

/// `B::wide_conv_row` gives, row by row, [`WideConv::run_direct`]'s bytes: each output row
/// from a ring of a random number of slots (at least the row span) holding only the rows
/// that output row reads, every other slot garbage.
fn wide_conv_row_conforms<B: Backend>(seed: u64) -> Result<(), TestCaseError> {
    let Some(p) = WideProblem::new(seed) else {
        return Ok(());
    };
    let conv = p.conv();
    if conv.validate().is_err() {
        return Ok(());
    }
    let g = conv.geometry;
    let bytes = p.input_bytes();
    let in_row = g.input.w * g.input.c * p.input.bytes();
    let out_row = g.output.w * g.output.c * conv.output.precision.bytes();
    let mut want = vec![0u8; g.output.h * out_row];
    conv.run_direct(&bytes, &mut want).unwrap();
    let mut rng = Rng::new(seed ^ 0x5eed);
    let span = row_span(p.spec).min(g.input.h);
    let slots = (span + rng.below(3)).min(g.input.h).max(1);
    for oy in 0..g.output.h {
        // 2-aligned, as the arena's rings are.
        let mut ring = vec![0u16; (slots * in_row).div_ceil(2)];
        let ring_bytes = &mut bytemuck::cast_slice_mut::<u16, u8>(&mut ring)[..slots * in_row];
        for b in ring_bytes.iter_mut() {
            *b = rng.below(256) as u8;
        }
        for iy in rows_read(&p.spec, oy, g.input.h) {
            let at = (iy % slots) * in_row;
            ring_bytes[at..at + in_row].copy_from_slice(&bytes[iy * in_row..][..in_row]);
        }
        let view = Rows::ring(bytemuck::cast_slice(ring_bytes), in_row, slots).unwrap();
        let mut got = vec![0u8; out_row];
        B::wide_conv_row(&conv, view, oy, &mut got).unwrap();
        prop_assert_eq!(
            &got[..],
            &want[oy * out_row..][..out_row],
            "{:?} {} -> {}, row {} of {}, {} slots",
            p.spec,
            p.input,
            conv.output.precision,
            oy,
            g.output.h,
            slots
        );
    }
    Ok(())
}

/// Instantiates the whole conformance suite for one backend: every backend must pass it.
/// `$here` says whether the backend runs on this machine (a backend that would silently fall
/// back to another one is skipped: its `runs_here` test reports `NOT RUN`, or fails under CI).
macro_rules! backend_conformance {
    ($name:ident, $backend:ty) => {
        backend_conformance!($name, $backend, true, "");
    };
    ($name:ident, $backend:ty, $here:expr, $why:expr) => {
        mod $name {
            use super::*;
            fn here() -> bool {
                $here
            }
            proptest! {
                #![proptest_config(config())]
                #[test]
                fn conv2d(p in conv_problem(false)) {
                    if here() { conv_conforms::<$backend>(&p)?; }
                }
                #[test]
                fn conv_transpose2d(p in conv_problem(true)) {
                    if here() { conv_conforms::<$backend>(&p)?; }
                }
                #[test]
                fn conv2d_stride3(p in free_conv(false, 3..=3, 1..=4)) {
                    if here() { conv_conforms::<$backend>(&p)?; }
                }
                #[test]
                fn conv_transpose2d_stride3(p in free_conv(true, 3..=3, 1..=1)) {
                    if here() { conv_conforms::<$backend>(&p)?; }
                }
                #[test]
                fn conv2d_dilated(p in free_conv(false, 1..=3, 2..=4)) {
                    if here() { conv_conforms::<$backend>(&p)?; }
                }
                #[test]
                fn conv2d_free(p in free_conv(false, 1..=3, 1..=4)) {
                    if here() { conv_conforms::<$backend>(&p)?; }
                }
                #[test]
                fn conv_transpose2d_free(p in free_conv(true, 1..=3, 1..=1)) {
                    if here() { conv_conforms::<$backend>(&p)?; }
                }
                #[test]
                fn resample(p in resample_problem()) {
                    if here() { resample_conforms::<$backend>(&p)?; }
                }
                #[test]
                fn add(p in add_problem()) {
                    if here() { add_conforms::<$backend>(&p)?; }
                }
                #[test]
                fn eca(p in eca_problem()) {
                    if here() { eca_conforms::<$backend>(&p)?; }
                }
                #[test]
                fn wide_conv(seed in any::<u64>()) {
                    if here() { wide_conv_conforms::<$backend>(seed)?; }
                }
                #[test]
                fn wide_conv_row(seed in any::<u64>()) {
                    if here() { wide_conv_row_conforms::<$backend>(seed)?; }
                }
            }

            #[test]
            fn wide_conv_sums_beyond_int32() {
                if here() {
                    wide_conv_extremes::<$backend>();
                }
            }

            #[test]
            fn bad_sizes_are_errors_not_panics() {
                bad_sizes::<$backend>();
            }

            #[test]
            fn bad_geometries_are_errors_not_panics() {
                if here() {
                    bad_geometries::<$backend>();
                }
            }

            #[test]
            fn runs_here() {
                let _ = available(<$backend as Backend>::NAME, here(), $why);
            }
        }
    };
}

backend_conformance!(optimized, Optimized);
backend_conformance!(
    optimized_stack_tiles,
    eca_grasp::kernels::optimized::StackTiles
);
backend_conformance!(optimized_int8_rows, eca_grasp::kernels::optimized::Int8Rows);
// The Cortex-M kernels: the SMLAD micro-kernel's tiling, pairing and tails with a portable
// `smlad`, and the table-driven addition (never the AVX-512 one).
backend_conformance!(
    optimized_smlad_tiles,
    eca_grasp::kernels::optimized::SmladTiles
);
#[cfg(target_arch = "x86_64")]
backend_conformance!(
    optimized_avx512_vnni,
    eca_grasp::kernels::optimized::Avx512Vnni,
    eca_grasp::kernels::optimized::Avx512Vnni::available(),
    "this CPU has no AVX-512F + AVX-512 VNNI"
);
#[cfg(not(target_arch = "x86_64"))]
#[test]
fn optimized_avx512_vnni_runs_here() {
    let _ = available(
        "optimized (avx512 vnni)",
        false,
        "not an x86_64 host: the AVX-512 VNNI backend is not compiled",
    );
}
// The reference is what every backend above is compared with, so it is not instantiated with
// `backend_conformance!` (`backend_conformance!(reference, Reference)` compared its whole-tensor
// conv, resample, add and ECA with themselves, a check that cannot fail). Its whole-tensor
// results are checked against independent expectations instead: float arithmetic for the
// convolutions (`reference_matches_float_on_every_graph_geometry`; microflow's engine in
// tests/kernels_microflow.rs), ECA with the float weights (`eca_reference_matches_float`) and
// the TFLite addition (`reference::add_matches_float`), and the definitions of max-pooling and
// bilinear upsampling (`max_pool_reference_matches_definition`, `bilinear_reference_is_exact`).
// What `reference` keeps: its row-by-row and in-place paths against its own whole-tensor ones
// (different code), and its error paths.
mod reference {
    use super::*;

    proptest! {
        #![proptest_config(config())]
        #[test]
        fn conv2d_rows_equal_whole_tensor(p in conv_problem(false)) {
            conv_rows_equal::<Reference>(&p, &run_conv::<Reference>(&p).unwrap())?;
        }
        #[test]
        fn conv_transpose2d_rows_equal_whole_tensor(p in conv_problem(true)) {
            conv_rows_equal::<Reference>(&p, &run_conv::<Reference>(&p).unwrap())?;
        }
        #[test]
        fn conv2d_free_rows_equal_whole_tensor(p in free_conv(false, 1..=3, 1..=4)) {
            conv_rows_equal::<Reference>(&p, &run_conv::<Reference>(&p).unwrap())?;
        }
        #[test]
        fn conv_transpose2d_free_rows_equal_whole_tensor(p in free_conv(true, 1..=3, 1..=1)) {
            conv_rows_equal::<Reference>(&p, &run_conv::<Reference>(&p).unwrap())?;
        }
        #[test]
        fn resample_rows_and_in_place_equal_whole_tensor(p in resample_problem()) {
            resample_paths_equal::<Reference>(&p, &run_resample::<Reference>(&p))?;
        }
        #[test]
        fn add_in_place_equals_add(p in add_problem()) {
            let mut want = vec![0; p.a.len()];
            Reference::add(&p.params, &p.a, &p.b, &mut want).unwrap();
            add_in_place_equals::<Reference>(&p, &want)?;
        }
        #[test]
        fn eca_in_place_equals_eca(p in eca_problem()) {
            eca_in_place_equals::<Reference>(&p, &run_eca::<Reference>(&p))?;
        }
        /// The reference's 16x8 rows ([`WideConv::run_row_direct`]) against its whole
        /// tensor, from rings holding only the rows each output row reads.
        #[test]
        fn wide_conv_rows_equal_whole_tensor(seed in any::<u64>()) {
            wide_conv_row_conforms::<Reference>(seed)?;
        }
        /// The TFLite-recipe addition ([`AddParams::from_quant`]) against the float sum of
        /// the dequantized inputs, requantized: within one output step (the recipe rounds
        /// each input term at 2^-20 of the larger scale, then the sum once).
        #[test]
        fn add_matches_float(n in 1usize..=500, seed in any::<u64>()) {
            let mut rng = Rng::new(seed);
            let q = |rng: &mut Rng| {
                QuantParams::new((0.001 + rng.unit() * 0.2) as f32, rng.range(-128, 127) as i32)
            };
            let (qa, qb, qo) = (q(&mut rng), q(&mut rng), q(&mut rng));
            let params = AddParams::from_quant(qa, qb, qo);
            let (a, b) = (rng.i8s(n), rng.i8s(n));
            let mut got = vec![0i8; n];
            Reference::add(&params, &a, &b, &mut got).unwrap();
            let deq = |q: QuantParams, v: i8| f64::from(q.scale) * f64::from(i32::from(v) - q.zero_point);
            for i in 0..n {
                let real = deq(qa, a[i]) + deq(qb, b[i]);
                let want = ((real / f64::from(qo.scale)).round() + f64::from(qo.zero_point))
                    .clamp(-128.0, 127.0) as i32;
                prop_assert!(
                    (i32::from(got[i]) - want).abs() <= 1,
                    "int8 {} vs float {} (real {})", got[i], want, real
                );
            }
        }
    }

    #[test]
    fn bad_sizes_are_errors_not_panics() {
        bad_sizes::<Reference>();
    }

    #[test]
    fn bad_geometries_are_errors_not_panics() {
        bad_geometries::<Reference>();
    }
}

fn bad_sizes<B: Backend>() {
    let spec = ConvSpec {
        transposed: false,
        in_c: 3,
        out_c: 5,
        k: 3,
        stride: 1,
        pad: 1,
        out_pad: 0,
        dilation: 1,
    };
    let p = ConvProblem::random(spec, Shape::new(3, 4, 4), &mut Rng::new(1), 1, false).unwrap();
    let mut out = p.output_buffer();
    let params = p.params();
    assert_eq!(
        B::conv2d(&params, &p.input[1..], &mut out),
        Err(KernelError::Length {
            buffer: Buffer::Input,
            found: 47,
            expected: 48
        })
    );
    assert!(matches!(
        B::conv2d(&params, &p.input, &mut out[1..]),
        Err(KernelError::Length {
            buffer: Buffer::Output,
            ..
        })
    ));
    let short_w = eca_grasp::kernels::ConvParams {
        weights: &p.weights[..10],
        ..params
    };
    assert!(matches!(
        B::conv2d(&short_w, &p.input, &mut out),
        Err(KernelError::Length {
            buffer: Buffer::Weights,
            ..
        })
    ));
    let short_bias = eca_grasp::kernels::ConvParams {
        bias: eca_grasp::quant::I32s::new(&p.bias[..8]).unwrap(),
        ..params
    };
    assert!(matches!(
        B::conv2d(&short_bias, &p.input, &mut out),
        Err(KernelError::Length {
            buffer: Buffer::Bias,
            ..
        })
    ));
    assert!(matches!(
        B::conv_transpose2d(&params, &p.input, &mut out),
        Err(KernelError::Transposed { .. })
    ));
    // a geometry edited after validation is re-checked
    let mut edited = params;
    edited.geometry.output.h += 1;
    assert!(B::conv2d(&edited, &p.input, &mut out).is_err());
    edited = params;
    edited.geometry.input = Shape::new(3, 1000, 1000);
    assert!(B::conv2d(&edited, &p.input, &mut out).is_err());
    // bad shift and zero point
    let bad_shift = eca_grasp::quant::i32_le_bytes(&[0, 0, 40, 0, 0]);
    let mut bs = params;
    bs.shift = eca_grasp::quant::I32s::new(&bad_shift).unwrap();
    assert_eq!(
        B::conv2d(&bs, &p.input, &mut out),
        Err(KernelError::Shift {
            of: RescaleOf::Channel(2),
            found: 40
        })
    );
    let mut bz = params;
    bz.input_zero_point = 200;
    assert!(matches!(
        B::conv2d(&bz, &p.input, &mut out),
        Err(KernelError::ZeroPoint {
            of: Buffer::Input,
            found: 200
        })
    ));
    // add
    let ap = AddParams::from_quant(
        QuantParams::new(0.1, 0),
        QuantParams::new(0.1, 0),
        QuantParams::new(0.2, 0),
    );
    let mut o = vec![0i8; 4];
    assert!(B::add(&ap, &[1, 2, 3, 4], &[1, 2, 3], &mut o).is_err());
    assert!(B::add(&ap, &[1, 2, 3, 4], &[1, 2, 3, 4], &mut o[..3]).is_err());
    assert!(B::add_in_place(&ap, &mut o[..3], &[1, 2, 3, 4]).is_err());
    // eca
    let q = EcaQuant::new(
        QuantParams::new(0.1, 0),
        QuantParams::new(0.1, 0),
        &[0.5; 3],
    )
    .unwrap();
    let bytes = q.table_bytes();
    let ep = q.params(&bytes);
    let mut d = vec![0i8; 2 * 3 * 4];
    assert!(B::eca_in_place(&ep, Shape::new(4, 2, 2), &mut d).is_err());
    assert!(B::eca(&ep, Shape::new(4, 2, 3), &d[1..], &mut [0; 24]).is_err());
    let short_table = eca_grasp::kernels::EcaParams {
        table: eca_grasp::quant::U16s::new(&bytes[..100]).unwrap(),
        ..ep
    };
    assert!(matches!(
        B::eca_in_place(&short_table, Shape::new(4, 2, 3), &mut d),
        Err(KernelError::Length {
            buffer: Buffer::Table,
            ..
        })
    ));
    let even = eca_grasp::kernels::EcaParams {
        weights: &[1, 2],
        ..ep
    };
    assert_eq!(
        B::eca_in_place(&even, Shape::new(4, 2, 3), &mut d),
        Err(KernelError::EcaKernel { found: 2 })
    );
    let mut big = vec![0i8; 2000];
    assert!(matches!(
        B::eca_in_place(&ep, Shape::new(2000, 1, 1), &mut big),
        Err(KernelError::TooManyChannels { .. })
    ));
}

// ---------------------------------------------------------------------------------------------
// Reference vs float arithmetic.

/// Runs the reference kernel on a quantized random problem and compares with the float result
/// quantized; returns how many outputs differ (by at most the tolerance) and how many there are.
fn reference_vs_float(spec: ConvSpec, input: Shape, seed: u64, relu: bool) -> (usize, usize) {
    let qp = QuantizedConv::random(spec, input, seed, relu);
    let mut out = qp.problem.output_buffer();
    Reference::conv(&qp.problem.params(), &qp.problem.input, &mut out).unwrap();
    let mut differ = 0;
    for (&q, &want) in out.iter().zip(&qp.expected()) {
        let d = (i32::from(q) - want).abs();
        assert!(
            d <= FLOAT_LSB_TOLERANCE,
            "{spec:?} on {input}: int8 {q} vs float {want}"
        );
        differ += usize::from(d != 0);
    }
    (differ, out.len())
}

#[test]
fn reference_matches_float_on_every_graph_geometry() {
    let mut total = (0, 0);
    for (gi, &(transposed, k, stride, pad, out_pad, dilation)) in
        graph_geometries().iter().enumerate()
    {
        for (case, (in_c, out_c, h, w)) in [(3, 5, 7, 6), (8, 4, 10, 9), (1, 3, 4, 5)]
            .into_iter()
            .enumerate()
        {
            let spec = ConvSpec {
                transposed,
                in_c,
                out_c,
                k,
                stride,
                pad,
                out_pad,
                dilation,
            };
            let (d, n) = reference_vs_float(
                spec,
                Shape::new(in_c, h, w),
                (gi * 10 + case) as u64,
                case == 1,
            );
            total.0 += d;
            total.1 += n;
        }
    }
    println!(
        "reference vs float: {} of {} outputs differ by 1 LSB, none by more",
        total.0, total.1
    );
    // the double rounding should be rare, not systematic
    assert!(total.0 * 20 < total.1, "{total:?}");
}

/// Float ECA on dequantized values with the *float* Conv1d weights and an exact sigmoid, so
/// that the weight quantization is checked against an independent value. Returns the outputs
/// and, per channel, the bound on the gate error weight quantization can cause: with the
/// symmetric per-tensor scale `max|w| / 127` (computed here from the float weights, not taken
/// from the quantizer), each rounded weight is off by at most half a step, so the Conv1d
/// output `a` by at most `da` = that times the sum of the |means| it reads, and the gate by
/// `da` times the sigmoid's largest slope on `[a - da, a + da]` (mean value theorem; the
/// slope `s (1 - s)` is largest at the point nearest 0).
fn float_eca(p: &EcaProblem) -> (Vec<f64>, Vec<f64>) {
    let Shape { c, h, w } = p.shape;
    let n = h * w;
    let x: Vec<f64> = p
        .input
        .iter()
        .map(|&q| f64::from(p.in_q.dequantize(q)))
        .collect();
    let means: Vec<f64> = (0..c)
        .map(|ch| (0..n).map(|px| x[px * c + ch]).sum::<f64>() / n as f64)
        .collect();
    let wf = &p.float_weights;
    let k = wf.len();
    let r = (k - 1) / 2;
    let max_abs = wf.iter().fold(0f64, |m, &v| m.max(f64::from(v).abs()));
    let half_step = max_abs / 127.0 / 2.0;
    let (mut gates, mut gate_err) = (Vec::with_capacity(c), Vec::with_capacity(c));
    for ch in 0..c {
        let (mut a, mut reach) = (0.0, 0.0);
        for (j, &wj) in wf.iter().enumerate() {
            let src = ch as isize + j as isize - r as isize;
            if src >= 0 && (src as usize) < c {
                a += f64::from(wj) * means[src as usize];
                reach += means[src as usize].abs();
            }
        }
        let sigmoid = |t: f64| 1.0 / (1.0 + (-t).exp());
        let da = half_step * reach;
        let nearest_zero = if a.abs() <= da {
            0.0
        } else {
            a - da * a.signum()
        };
        let slope = sigmoid(nearest_zero) * (1.0 - sigmoid(nearest_zero));
        gates.push(sigmoid(a));
        gate_err.push(slope * da);
    }
    let out = x
        .iter()
        .enumerate()
        .map(|(i, v)| v * gates[i % c])
        .collect();
    (out, gate_err)
}

proptest! {
    #![proptest_config(config())]
    /// The int8 ECA against the float one with float weights: within the table and rounding
    /// bound ([`eca_tolerance`]) plus what the weights' rounding can move an output (|x| times
    /// the gate bound of [`float_eca`], in output steps).
    #[test]
    fn eca_reference_matches_float(p in eca_problem()) {
        let got = run_eca::<Reference>(&p);
        let (real, gate_err) = float_eca(&p);
        let tol = eca_tolerance(p.in_q, p.out_q);
        let c = p.shape.c;
        let out_scale = f64::from(p.out_q.scale);
        for (i, (&q, &r)) in got.iter().zip(&real).enumerate() {
            let x = f64::from(p.in_q.dequantize(p.input[i]));
            let weight_tol = (x.abs() * gate_err[i % c] / out_scale).ceil() as i32;
            let want = ((r / out_scale).round() + f64::from(p.out_q.zero_point))
                .clamp(-128.0, 127.0) as i32;
            prop_assert!(
                (i32::from(q) - want).abs() <= tol + weight_tol,
                "int8 {} vs float {} (real {}), bound {} + {} LSB", q, want, r, tol, weight_tol
            );
        }
    }
}

/// The random problems must exercise the rounding, not just the clamps: most outputs of the
/// random conv problems have to land strictly inside the int8 range.
#[test]
fn random_problems_are_not_mostly_saturated() {
    let mut runner = proptest::test_runner::TestRunner::deterministic();
    let (mut inside, mut total) = (0usize, 0usize);
    for transposed in [false, true] {
        let strat = conv_problem(transposed);
        for _ in 0..64 {
            let p = strat.new_tree(&mut runner).unwrap().current();
            let out = run_conv::<Reference>(&p).unwrap();
            let (lo, hi) = (p.output.min as i8, p.output.max as i8);
            inside += out.iter().filter(|&&q| q > lo && q < hi).count();
            total += out.len();
        }
    }
    println!("random conv outputs strictly inside the clamp range: {inside} of {total}");
    // Half the problems fuse a ReLU (clamping about half of their outputs at the zero point by
    // design) and the output zero point is uniform over int8, so about 45% is expected; a third
    // still fails for a degenerate generator (all clamped or all zero).
    assert!(inside * 3 > total, "{inside} of {total}");
}

/// Every node of both graphs at C = 32 (channel counts up to 128, beyond the random shapes) and
/// a small resolution: all optimized configurations equal the reference byte for byte.
#[test]
fn every_graph_node_conforms() {
    use eca_grasp::graph::{Arch, Graph, NetSpec, Op};
    use eca_grasp::kernels::optimized::{Int8Rows, SmladTiles, StackTiles};
    for (arch, hw) in [
        (Arch::EcaGraspNet, 16),
        (Arch::GrConvNet3, 12),
        (Arch::GgCnn, 24),
        (Arch::GgCnn2, 16),
    ] {
        let g = Graph::new(NetSpec::new(arch, 4, 32, hw, hw)).unwrap();
        for (i, n) in g.nodes().iter().enumerate() {
            let mut rng = Rng::new(i as u64);
            let in_shape = g.shape(n.inputs()[0]);
            match n.op {
                Op::Conv { spec, relu, .. } => {
                    let p = ConvProblem::random(spec, in_shape, &mut rng, 2, relu).unwrap();
                    let want = run_conv::<Reference>(&p).unwrap();
                    assert_eq!(run_conv::<Optimized>(&p).unwrap(), want, "{}", n.label);
                    assert_eq!(run_conv::<StackTiles>(&p).unwrap(), want, "{}", n.label);
                    assert_eq!(run_conv::<Int8Rows>(&p).unwrap(), want, "{}", n.label);
                    assert_eq!(run_conv::<SmladTiles>(&p).unwrap(), want, "{}", n.label);
                }
                Op::Eca { k, .. } => {
                    let in_q = QuantParams::new(0.03, -10);
                    let w: Vec<f32> = (0..k).map(|_| (rng.unit() * 2.0 - 1.0) as f32).collect();
                    let quant = EcaQuant::new(in_q, QuantParams::new(0.025, -20), &w).unwrap();
                    let p = EcaProblem {
                        quant,
                        shape: in_shape,
                        input: rng.i8s(in_shape.len()),
                        in_q,
                        out_q: QuantParams::new(0.025, -20),
                        float_weights: w,
                    };
                    eca_conforms::<Optimized>(&p).unwrap();
                    eca_conforms::<SmladTiles>(&p).unwrap();
                }
                Op::MaxPool { .. } | Op::Upsample { .. } => {
                    let r = eca_grasp::kernels::ResampleGeometry::for_node(&g, i)
                        .unwrap()
                        .unwrap();
                    let input = rng.i8s(r.input_len());
                    let mut want = vec![0i8; r.output_len()];
                    Reference::resample(&r, &input, &mut want).unwrap();
                    let mut got = vec![0i8; r.output_len()];
                    Optimized::resample(&r, &input, &mut got).unwrap();
                    assert_eq!(got, want, "{}", n.label);
                }
                Op::Add => {
                    let p = AddProblem {
                        params: AddParams::from_quant(
                            QuantParams::new(0.02, 5),
                            QuantParams::new(0.07, -3),
                            QuantParams::new(0.08, 0),
                        ),
                        a: rng.i8s(in_shape.len()),
                        b: rng.i8s(in_shape.len()),
                    };
                    add_conforms::<Optimized>(&p).unwrap();
                    add_conforms::<SmladTiles>(&p).unwrap();
                }
            }
        }
    }
}

/// The new geometries' error paths: dilation 0 or a dilated transposed convolution, rings too
/// short, rows out of range, wrong lengths, zero window or factor, an upsampling given to
/// `max_pool_in_place`, edited geometries: all `KernelError`s, never panics.
fn bad_geometries<B: Backend>() {
    let spec = ConvSpec {
        transposed: false,
        in_c: 3,
        out_c: 2,
        k: 3,
        stride: 1,
        pad: 2,
        out_pad: 0,
        dilation: 2,
    };
    let input = Shape::new(3, 6, 5);
    let zero = ConvSpec {
        dilation: 0,
        ..spec
    };
    assert!(matches!(
        ConvGeometry::new(zero, input),
        Err(KernelError::Geometry { .. })
    ));
    let dilated_t = ConvSpec {
        transposed: true,
        ..spec
    };
    assert!(matches!(
        ConvGeometry::new(dilated_t, input),
        Err(KernelError::Geometry { .. })
    ));
    // span (5 - 1) * 4 + 1 = 17 > 6 rows
    let too_wide = ConvSpec {
        k: 5,
        pad: 0,
        dilation: 4,
        ..spec
    };
    assert!(ConvGeometry::new(too_wide, input).is_err());

    let p = ConvProblem::random(spec, input, &mut Rng::new(3), 1, false).unwrap();
    let params = p.params();
    let mut out = p.output_buffer();
    for d in [0, 7] {
        let mut edited = params;
        edited.geometry.spec.dilation = d;
        assert!(
            B::conv2d(&edited, &p.input, &mut out).is_err(),
            "dilation {d}"
        );
    }
    let mut edited = params;
    edited.geometry.spec.transposed = true;
    assert!(B::conv_transpose2d(&edited, &p.input, &mut out).is_err());
    // rows: span 5, so a ring of 4 slots is too short
    let rl = input.w * input.c;
    let ol = p.geometry.output.w * p.geometry.output.c;
    assert_eq!(row_span(spec), 5);
    let ring = vec![0i8; 4 * rl];
    let mut row = vec![0i8; ol];
    assert_eq!(
        B::conv_row(&params, Rows::ring(&ring, rl, 4).unwrap(), 0, &mut row),
        Err(KernelError::RingTooShort { slots: 4, need: 5 })
    );
    let ring = vec![0i8; 5 * rl];
    let rows = Rows::ring(&ring, rl, 5).unwrap();
    let oh = p.geometry.output.h;
    assert_eq!(
        B::conv_row(&params, rows, oh, &mut row),
        Err(KernelError::Row { row: oh, rows: oh })
    );
    assert!(matches!(
        B::conv_row(&params, rows, 0, &mut row[1..]),
        Err(KernelError::Length {
            buffer: Buffer::Output,
            ..
        })
    ));
    let short = vec![0i8; 5 * (rl - 1)];
    assert!(matches!(
        B::conv_row(&params, Rows::ring(&short, rl - 1, 5).unwrap(), 0, &mut row),
        Err(KernelError::Length {
            buffer: Buffer::Input,
            ..
        })
    ));
    assert!(B::conv_row(&params, rows, 0, &mut row).is_ok());
    // a transposed stride-3 convolution: 3 taps per phase, ring of 2 slots too short
    let t = ConvSpec {
        transposed: true,
        in_c: 2,
        out_c: 3,
        k: 9,
        stride: 3,
        pad: 3,
        out_pad: 1,
        dilation: 1,
    };
    let pt = ConvProblem::random(t, Shape::new(2, 4, 4), &mut Rng::new(4), 1, false).unwrap();
    let trl = 4 * 2;
    let tring = vec![0i8; 2 * trl];
    let mut trow = vec![0i8; pt.geometry.output.w * 3];
    assert_eq!(
        B::conv_row(
            &pt.params(),
            Rows::ring(&tring, trl, 2).unwrap(),
            0,
            &mut trow
        ),
        Err(KernelError::RingTooShort { slots: 2, need: 3 })
    );

    // resampling
    let shape = Shape::new(3, 5, 7);
    for op in [Resample::MaxPool { k: 0 }, Resample::Upsample { factor: 0 }] {
        assert_eq!(
            ResampleGeometry::new(op, shape),
            Err(KernelError::ResampleGeometry { op, input: shape })
        );
    }
    assert!(ResampleGeometry::new(Resample::MaxPool { k: 6 }, shape).is_err());
    assert!(ResampleGeometry::new(Resample::MaxPool { k: 2 }, Shape::new(0, 4, 4)).is_err());
    let pool = ResampleGeometry::new(Resample::MaxPool { k: 2 }, shape).unwrap();
    assert_eq!(pool.output, Shape::new(3, 2, 3));
    let up = ResampleGeometry::new(Resample::Upsample { factor: 2 }, shape).unwrap();
    let input = Rng::new(5).i8s(shape.len());
    for g in [pool, up] {
        let mut o = vec![0i8; g.output_len()];
        assert!(matches!(
            B::resample(&g, &input[1..], &mut o),
            Err(KernelError::Length {
                buffer: Buffer::Input,
                ..
            })
        ));
        assert!(matches!(
            B::resample(&g, &input, &mut o[1..]),
            Err(KernelError::Length {
                buffer: Buffer::Output,
                ..
            })
        ));
        let mut edited = g;
        edited.output.w += 1;
        let mut o2 = vec![0i8; edited.output_len()];
        assert!(B::resample(&edited, &input, &mut o2).is_err());
        let rl = shape.w * shape.c;
        let ol = g.output.w * g.output.c;
        let need = g.row_span();
        let ring = vec![0i8; (need - 1) * rl];
        let mut row = vec![0i8; ol];
        assert_eq!(
            B::resample_row(&g, Rows::ring(&ring, rl, need - 1).unwrap(), 0, &mut row),
            Err(KernelError::RingTooShort {
                slots: need - 1,
                need
            })
        );
        let ring = vec![0i8; need * rl];
        let rows = Rows::ring(&ring, rl, need).unwrap();
        assert_eq!(
            B::resample_row(&g, rows, g.output.h, &mut row),
            Err(KernelError::Row {
                row: g.output.h,
                rows: g.output.h
            })
        );
        assert!(matches!(
            B::resample_row(&g, rows, 0, &mut row[1..]),
            Err(KernelError::Length {
                buffer: Buffer::Output,
                ..
            })
        ));
        assert!(B::resample_row(&g, rows, 0, &mut row).is_ok());
    }
    let mut data = input.clone();
    assert!(matches!(
        B::max_pool_in_place(&up, &mut data),
        Err(KernelError::ResampleGeometry { .. })
    ));
    assert_eq!(data, input, "a failed call leaves the data alone");
    assert!(matches!(
        B::max_pool_in_place(&pool, &mut data[1..]),
        Err(KernelError::Length {
            buffer: Buffer::Input,
            ..
        })
    ));
}

/// The graphs' convolutions include GG-CNN's stride-3 layers and GG-CNN2's dilated ones, so the
/// graph-geometry properties cover them.
#[test]
fn graph_geometries_include_gg_cnn() {
    let g = graph_geometries();
    // (transposed, k, stride, pad, out_pad, dilation)
    for want in [
        (false, 9, 3, 3, 0, 1),
        (true, 9, 3, 3, 1, 1),
        (false, 5, 1, 4, 0, 2),
        (false, 5, 1, 8, 0, 4),
    ] {
        assert!(g.contains(&want), "{want:?} missing from {g:?}");
    }
}

/// Reference max-pooling against the definition: the maximum of each `k x k` window.
fn max_pool_definition(g: &ResampleGeometry, x: &[i8]) -> Vec<i8> {
    let Resample::MaxPool { k } = g.op else {
        unreachable!()
    };
    let (c, w) = (g.input.c, g.input.w);
    let mut out = Vec::new();
    for oy in 0..g.output.h {
        for ox in 0..g.output.w {
            for ch in 0..c {
                let window =
                    (0..k * k).map(|t| x[((oy * k + t / k) * w + ox * k + t % k) * c + ch]);
                out.push(window.max().unwrap());
            }
        }
    }
    out
}

fn gcd(a: i128, b: i128) -> i128 {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

/// `align_corners` source coordinate of output `o` on an axis of `n` inputs, `m` outputs, as
/// a reduced fraction `(num, den)`.
fn source_fraction(o: usize, n: usize, m: usize) -> (i128, i128) {
    if m == 1 {
        return (0, 1);
    }
    let (num, den) = ((o * (n - 1)) as i128, (m - 1) as i128);
    let g = gcd(num, den).max(1);
    (num / g, den / g)
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn max_pool_reference_matches_definition(p in resample_problem()) {
        if let Resample::MaxPool { .. } = p.geometry.op {
            let got = run_resample::<Reference>(&p);
            prop_assert_eq!(got, max_pool_definition(&p.geometry, &p.input));
        }
    }

    /// The int8 upsampling against bilinear interpolation (`align_corners = true`) computed
    /// independently: in f64 it is within half a step (plus float noise), and it equals the
    /// exact rational value rounded half up.
    #[test]
    fn bilinear_reference_is_exact(p in resample_problem()) {
        let g = p.geometry;
        if let Resample::Upsample { .. } = g.op {
            let got = run_resample::<Reference>(&p);
            let (c, nh, nw, mh, mw) = (g.input.c, g.input.h, g.input.w, g.output.h, g.output.w);
            let q = |y: usize, x: usize, ch: usize| p.input[(y * nw + x) * c + ch];
            for oy in 0..mh {
                // f64 coordinates
                let sy = if mh > 1 { oy as f64 * (nh - 1) as f64 / (mh - 1) as f64 } else { 0.0 };
                let y0 = sy.floor() as usize;
                let fy = sy - y0 as f64;
                // rational ones
                let (ny, dy) = source_fraction(oy, nh, mh);
                let (ry0, ay) = (ny.div_euclid(dy) as usize, ny.rem_euclid(dy));
                prop_assert_eq!(ry0, y0);
                let y1 = (y0 + 1).min(nh - 1);
                for ox in 0..mw {
                    let sx = if mw > 1 { ox as f64 * (nw - 1) as f64 / (mw - 1) as f64 } else { 0.0 };
                    let x0 = sx.floor() as usize;
                    let fx = sx - x0 as f64;
                    let (nx, dx) = source_fraction(ox, nw, mw);
                    let (rx0, ax) = (nx.div_euclid(dx) as usize, nx.rem_euclid(dx));
                    prop_assert_eq!(rx0, x0);
                    let x1 = (x0 + 1).min(nw - 1);
                    for ch in 0..c {
                        let v = |y, x| f64::from(q(y, x, ch));
                        let real = (1.0 - fy) * ((1.0 - fx) * v(y0, x0) + fx * v(y0, x1))
                            + fy * ((1.0 - fx) * v(y1, x0) + fx * v(y1, x1));
                        let out = got[(oy * mw + ox) * c + ch];
                        prop_assert!(
                            (f64::from(out) - real).abs() <= 0.5 + 1e-9,
                            "{:?} at ({}, {}, {}): {} vs {}", g, oy, ox, ch, out, real
                        );
                        let r = |y, x| i128::from(q(y, x, ch));
                        let num = (dy - ay) * ((dx - ax) * r(y0, x0) + ax * r(y0, x1))
                            + ay * ((dx - ax) * r(y1, x0) + ax * r(y1, x1));
                        let den = dy * dx;
                        // round half up: floor(num / den + 1 / 2)
                        let exact = (2 * num + den).div_euclid(2 * den);
                        prop_assert_eq!(i128::from(out), exact, "{:?} at ({}, {}, {})", g, oy, ox, ch);
                    }
                }
            }
        }
    }
}
