//! Kernel benchmarks: the optimized backend against the reference and against microflow 0.1
//! on the same layer, plus graph-shaped layers.
//!
//! `cargo bench -p eca-grasp --bench kernels` (criterion). After criterion's report, a short
//! summary prints times and ratios measured with the same inputs, then a whole ECA-GraspNet
//! C = 32 frame, GG-CNN2's dilated layers and its resampling nodes; `-- --summary` /
//! `-- --frame` / `-- --dilated` / `-- --resample` print only those.

#[path = "../tests/all/kernels_common/mod.rs"]
mod kernels_common;

use std::time::{Duration, Instant};

use core::array;
use criterion::{black_box, criterion_group, Criterion, Throughput};
use eca_grasp::graph::{ConvSpec, Shape};
use eca_grasp::kernels::{Backend, Optimized, Reference};
use kernels_common::{ConvProblem, I8s, QuantizedConv, Rng};
use microflow::activation::FusedActivation;
use microflow::buffer::Buffer2D;
use microflow::ops::{conv_2d, Conv2DOptions};
use microflow::tensor::{Tensor4D, TensorViewPadding};

/// The microflow comparison layer: 3x3, 64 -> 64, stride 1, SAME, at 28 x 28.
const H: usize = 28;
const C: usize = 64;

fn layer_3x3() -> QuantizedConv {
    let spec = ConvSpec {
        transposed: false,
        in_c: C,
        out_c: C,
        k: 3,
        stride: 1,
        pad: 1,
        out_pad: 0,
        dilation: 1,
    };
    QuantizedConv::random(spec, Shape::new(C, H, H), 7, true)
}

type MfInput = Tensor4D<i8, 1, H, H, C, 1>;
type MfFilters = Tensor4D<i8, C, 3, 3, C, C>;
type MfConstants = (Buffer2D<f32, C, 1>, Buffer2D<f32, C, 1>);

/// The layer in microflow's types (as its `model!` macro would emit them).
fn microflow_layer(q: &QuantizedConv) -> (MfInput, Box<MfFilters>, MfConstants) {
    let p = &q.problem;
    let input = Tensor4D::new(
        [Buffer2D::from_fn(|i, j| {
            array::from_fn(|c| p.input[(i * H + j) * C + c])
        })],
        [q.in_q.scale],
        [q.in_q.zero_point as i8],
    );
    let filters = Box::new(Tensor4D::new(
        array::from_fn(|o| {
            Buffer2D::from_fn(|ky, kx| {
                array::from_fn(|c| p.weights[((o * 3 + ky) * 3 + kx) * C + c])
            })
        }),
        array::from_fn(|o| q.w_scale[o]),
        [0; C],
    ));
    let constants = (
        Buffer2D::from_fn(|o, _| {
            (q.in_q.scale * q.w_scale[o]) / q.out_q.scale * q.bias_q[o] as f32
        }),
        Buffer2D::from_fn(|o, _| q.in_q.scale * q.w_scale[o] / q.out_q.scale),
    );
    (input, filters, constants)
}

fn run_microflow(q: &QuantizedConv, input: &MfInput, filters: &MfFilters, k: &MfConstants) -> i8 {
    let input = Tensor4D::new(input.buffer, input.scale, input.zero_point);
    let out: Tensor4D<i8, 1, H, H, C, 1> = conv_2d(
        input,
        filters,
        [q.out_q.scale],
        [q.out_q.zero_point as i8],
        Conv2DOptions {
            fused_activation: FusedActivation::Relu,
            view_padding: TensorViewPadding::Same,
            strides: (1, 1),
        },
        (k.0, k.1),
    );
    out.buffer[0][(0, 0)][0]
}

/// The graph's own layers: every distinct convolution (geometry and input shape) of
/// ECA-GraspNet C = 32 at 56 x 56 (the paper's channel counts at a quarter of the resolution,
/// so a bench run stays short), read from the one graph description, not typed by hand.
fn graph_layers() -> Vec<(String, ConvProblem)> {
    use eca_grasp::graph::{Arch, Graph, NetSpec, Op};
    let g = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 32, 56, 56)).unwrap();
    let mut rng = Rng::new(3);
    let mut seen: Vec<(ConvSpec, Shape)> = Vec::new();
    let mut layers = Vec::new();
    for n in g.nodes() {
        if let Op::Conv { spec, .. } = n.op {
            let input = g.shape(n.inputs()[0]);
            if seen.contains(&(spec, input)) {
                continue;
            }
            seen.push((spec, input));
            let name = format!(
                "{} {}{}x{}s{} {}->{} @{}",
                n.label,
                if spec.transposed { "convT " } else { "" },
                spec.k,
                spec.k,
                spec.stride,
                spec.in_c,
                spec.out_c,
                input.h
            );
            let prob = ConvProblem::random(spec, input, &mut rng, 2, true).unwrap();
            layers.push((name, prob));
        }
    }
    layers
}

fn macs(p: &ConvProblem) -> u64 {
    let g = p.geometry;
    g.spec.macs(g.input.h, g.input.w, g.output.h, g.output.w)
}

fn single_thread<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(f)
}

fn benches(c: &mut Criterion) {
    let q = layer_3x3();
    let p = q.problem.params();
    let mut out = q.problem.output_buffer();
    let (mf_in, mf_filters, mf_k) = microflow_layer(&q);
    let mut g = c.benchmark_group("conv3x3_64_28");
    g.throughput(Throughput::Elements(macs(&q.problem)));
    g.bench_function("optimized (2 threads)", |b| {
        b.iter(|| Optimized::conv(&p, black_box(&q.problem.input), &mut out).unwrap())
    });
    g.bench_function("optimized (1 thread)", |b| {
        single_thread(|| {
            b.iter(|| Optimized::conv(&p, black_box(&q.problem.input), &mut out).unwrap())
        })
    });
    g.bench_function("reference", |b| {
        b.iter(|| Reference::conv(&p, black_box(&q.problem.input), &mut out).unwrap())
    });
    g.bench_function("microflow", |b| {
        b.iter(|| run_microflow(&q, black_box(&mf_in), &mf_filters, &mf_k))
    });
    g.finish();
    let mut g = c.benchmark_group("graph_layers");
    for (name, prob) in graph_layers() {
        let p = prob.params();
        let mut out = prob.output_buffer();
        g.throughput(Throughput::Elements(macs(&prob)));
        g.bench_function(name.as_str(), |b| {
            b.iter(|| Optimized::conv(&p, black_box(&prob.input), &mut out).unwrap())
        });
    }
    g.finish();
}

/// Median wall time of `f` over `n` runs after one warm-up.
fn median(n: usize, mut f: impl FnMut()) -> Duration {
    f();
    let mut t: Vec<Duration> = (0..n)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed()
        })
        .collect();
    t.sort();
    t[n / 2]
}

/// On-CPU nanoseconds of the calling thread (Linux `schedstat`), robust against other load
/// on the machine; `None` where unavailable.
fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

/// CPU time per call of `f` on the calling thread (at least 3 calls and 0.3 s), falling back to
/// the median wall time.
fn cpu_per_call(mut f: impl FnMut()) -> Duration {
    f();
    let Some(t0) = thread_cpu_ns() else {
        return median(7, f);
    };
    let mut n = 0u64;
    loop {
        f();
        n += 1;
        let t = thread_cpu_ns().unwrap_or(t0) - t0;
        if n >= 3 && t >= 300_000_000 {
            return Duration::from_nanos(t / n);
        }
    }
}

fn summary() {
    let q = layer_3x3();
    let p = q.problem.params();
    let mut out = q.problem.output_buffer();
    let (mf_in, mf_filters, mf_k) = microflow_layer(&q);
    let opt2 = median(21, || {
        Optimized::conv(&p, &q.problem.input, &mut out).unwrap()
    });
    let opt1 =
        single_thread(|| cpu_per_call(|| Optimized::conv(&p, &q.problem.input, &mut out).unwrap()));
    let reference = cpu_per_call(|| Reference::conv(&p, &q.problem.input, &mut out).unwrap());
    let mf = cpu_per_call(|| {
        black_box(run_microflow(&q, &mf_in, &mf_filters, &mf_k));
    });
    let gmacs = |d: Duration| macs(&q.problem) as f64 / d.as_secs_f64() / 1e9;
    println!(
        "\nsummary, conv 3x3 64->64 @28x28 ({} MMAC); single-thread figures are on-CPU time \
         per call, the 2-thread one is median wall time:",
        macs(&q.problem) / 1_000_000
    );
    for (name, d) in [
        ("optimized, 2 threads", opt2),
        ("optimized, 1 thread", opt1),
        ("reference", reference),
        ("microflow 0.1.3", mf),
    ] {
        println!(
            "  {name:<22} {:>9.3} ms  {:>6.2} GMAC/s",
            d.as_secs_f64() * 1e3,
            gmacs(d)
        );
    }
    println!(
        "  microflow / optimized (1 thread): {:.1}x; reference / optimized (1 thread): {:.1}x",
        mf.as_secs_f64() / opt1.as_secs_f64(),
        reference.as_secs_f64() / opt1.as_secs_f64()
    );
    for (name, prob) in graph_layers() {
        let p = prob.params();
        let mut out = prob.output_buffer();
        let d1 =
            single_thread(|| cpu_per_call(|| Optimized::conv(&p, &prob.input, &mut out).unwrap()));
        println!(
            "  {name:<32} 1 thread {:>8.3} ms ({:.2} GMAC/s)",
            d1.as_secs_f64() * 1e3,
            macs(&prob) as f64 / d1.as_secs_f64() / 1e9
        );
    }
}

/// GG-CNN2's dilated layers (300 x 300 input, so 75 x 75 at those layers; 216 M of its
/// 1.57 G MACs) in every serial configuration, on one thread by on-CPU time per call: the
/// int16 tiles (dot-product and portable-`SMLAD` micro-kernels) against the buffer-free int8
/// rows the dilated layers ran on before the tiles knew dilation.
fn dilated() {
    use eca_grasp::graph::{Arch, Graph, NetSpec, Op};
    use eca_grasp::kernels::optimized::{Int8Rows, SmladTiles, StackTiles};
    let g = Graph::new(NetSpec::new(Arch::GgCnn2, 4, 16, 300, 300)).unwrap();
    let mut rng = Rng::new(5);
    println!("\nGG-CNN2 dilated layers, 1 thread, on-CPU time per call:");
    for n in g.nodes() {
        let Op::Conv { spec, .. } = n.op else {
            continue;
        };
        if spec.dilation == 1 {
            continue;
        }
        let input = g.shape(n.inputs()[0]);
        let prob = ConvProblem::random(spec, input, &mut rng, 2, true).unwrap();
        let p = prob.params();
        let mut out = prob.output_buffer();
        let mut want = prob.output_buffer();
        Reference::conv(&p, &prob.input, &mut want).unwrap();
        let mut time =
            |name: &str, f: fn(&eca_grasp::kernels::ConvParams<'_>, &[i8], &mut [i8])| {
                let d = single_thread(|| cpu_per_call(|| f(&p, &prob.input, &mut out)));
                assert_eq!(out, want, "{name}");
                println!(
                    "  {} k{} d{} {}->{} @{}x{}: {name:<34} {:>8.3} ms ({:.2} GMAC/s)",
                    n.label,
                    spec.k,
                    spec.dilation,
                    spec.in_c,
                    spec.out_c,
                    input.h,
                    input.w,
                    d.as_secs_f64() * 1e3,
                    macs(&prob) as f64 / d.as_secs_f64() / 1e9
                );
                d
            };
        let rows = time("int8 rows (previous dilated path)", |p, x, o| {
            Int8Rows::conv(p, x, o).unwrap()
        });
        let tiles = time("stack tiles (dot micro-kernel)", |p, x, o| {
            StackTiles::conv(p, x, o).unwrap()
        });
        time("smlad tiles (portable smlad)", |p, x, o| {
            SmladTiles::conv(p, x, o).unwrap()
        });
        time("optimized", |p, x, o| Optimized::conv(p, x, o).unwrap());
        println!(
            "    int8 rows / stack tiles: {:.2}x",
            rows.as_secs_f64() / tiles.as_secs_f64()
        );
    }
}

/// GG-CNN2's pooling and upsampling nodes (300 x 300 input), 1 thread, on-CPU time per call:
/// the reference's scalar rows against the optimized ones.
fn resampling() {
    use eca_grasp::graph::{Arch, Graph, NetSpec};
    use eca_grasp::kernels::optimized::StackTiles;
    use eca_grasp::kernels::ResampleGeometry;
    let g = Graph::new(NetSpec::new(Arch::GgCnn2, 4, 16, 300, 300)).unwrap();
    let mut rng = Rng::new(6);
    println!("\nGG-CNN2 pooling / upsampling, 1 thread, on-CPU time per call:");
    for i in 0..g.len() {
        let Some(Ok(r)) = ResampleGeometry::for_node(&g, i) else {
            continue;
        };
        let input = rng.i8s(r.input_len());
        let mut want = vec![0i8; r.output_len()];
        let mut out = vec![0i8; r.output_len()];
        let reference = cpu_per_call(|| Reference::resample(&r, &input, &mut want).unwrap());
        let opt =
            single_thread(|| cpu_per_call(|| StackTiles::resample(&r, &input, &mut out).unwrap()));
        assert_eq!(out, want);
        println!(
            "  {} {} on {}: reference {:>7.3} ms, optimized {:>7.3} ms ({:.1}x)",
            g.node(i).label,
            r.op,
            r.input,
            reference.as_secs_f64() * 1e3,
            opt.as_secs_f64() * 1e3,
            reference.as_secs_f64() / opt.as_secs_f64()
        );
    }
}

/// One ECA-GraspNet C = 32 frame at 224 x 224 through the optimized kernels (random weights
/// and rescales, every node), on one thread, timed by on-CPU time per call (robust to other
/// load on the machine).
fn frame() {
    use eca_grasp::graph::{Arch, Graph, NetSpec, Op};
    use eca_grasp::kernels::{AddParams, EcaQuant, ResampleGeometry};
    use eca_grasp::quant::QuantParams;
    let g = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 32, 224, 224)).unwrap();
    let mut rng = Rng::new(11);
    let (mut conv, mut other) = (Duration::ZERO, Duration::ZERO);
    println!("\nECA-GraspNet C=32 @224, optimized backend, one thread, on-CPU time per node:");
    for (i, n) in g.nodes().iter().enumerate() {
        let shape = g.shape(n.inputs()[0]);
        let t = match n.op {
            Op::Conv { spec, relu, .. } => {
                let prob = ConvProblem::random(spec, shape, &mut rng, 2, relu).unwrap();
                let p = prob.params();
                let mut out = prob.output_buffer();
                let t = single_thread(|| {
                    cpu_per_call(|| Optimized::conv(&p, &prob.input, &mut out).unwrap())
                });
                conv += t;
                t
            }
            Op::Eca { k, .. } => {
                let w: Vec<f32> = (0..k).map(|_| rng.unit() as f32 - 0.5).collect();
                let q = QuantParams::new(0.03, -10);
                let e = EcaQuant::new(q, q, &w).unwrap();
                let bytes = e.table_bytes();
                let mut data = rng.i8s(shape.len());
                let t = cpu_per_call(|| {
                    Optimized::eca_in_place(&e.params(&bytes), shape, &mut data).unwrap()
                });
                other += t;
                t
            }
            Op::Add => {
                let q = QuantParams::new(0.03, -10);
                let p = AddParams::from_quant(q, q, q);
                let (a, b) = (rng.i8s(shape.len()), rng.i8s(shape.len()));
                let mut out = vec![0; a.len()];
                let t = single_thread(|| {
                    cpu_per_call(|| Optimized::add(&p, &a, &b, &mut out).unwrap())
                });
                other += t;
                t
            }
            Op::MaxPool { .. } | Op::Upsample { .. } => {
                let g = ResampleGeometry::for_node(&g, i).unwrap().unwrap();
                let input = rng.i8s(g.input_len());
                let mut out = vec![0; g.output_len()];
                let t = cpu_per_call(|| Optimized::resample(&g, &input, &mut out).unwrap());
                other += t;
                t
            }
        };
        println!(
            "  {i:>2} {:<14} {:>9.2} ms  {:>6.2} GMAC/s",
            n.label,
            t.as_secs_f64() * 1e3,
            g.node_macs(i) as f64 / t.as_secs_f64() / 1e9
        );
    }
    println!(
        "  total {:.1} ms on one core: convolutions {:.1} ms ({:.2} GMAC/s), ECA + additions \
         {:.1} ms",
        (conv + other).as_secs_f64() * 1e3,
        conv.as_secs_f64() * 1e3,
        g.macs() as f64 / conv.as_secs_f64() / 1e9,
        other.as_secs_f64() * 1e3
    );
}

criterion_group! {
    name = group;
    config = Criterion::default()
        .sample_size(20)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2));
    targets = benches
}

fn main() {
    // `cargo bench` passes `--bench`; `cargo test --benches` does not: then only check that
    // the benchmarked kernels agree, quickly.
    if std::env::args().any(|a| a == "--frame") {
        frame();
    } else if std::env::args().any(|a| a == "--dilated") {
        dilated();
    } else if std::env::args().any(|a| a == "--resample") {
        resampling();
    } else if std::env::args().any(|a| a == "--summary") {
        summary();
    } else if std::env::args().any(|a| a == "--bench") {
        group();
        Criterion::default().configure_from_args().final_summary();
        summary();
        dilated();
        resampling();
    } else {
        let q = layer_3x3();
        let (mut a, mut b) = (q.problem.output_buffer(), q.problem.output_buffer());
        Optimized::conv(&q.problem.params(), &q.problem.input, &mut a).unwrap();
        Reference::conv(&q.problem.params(), &q.problem.input, &mut b).unwrap();
        assert_eq!(a, b);
        println!("kernels bench: smoke check passed (run `cargo bench` to measure)");
    }
}
