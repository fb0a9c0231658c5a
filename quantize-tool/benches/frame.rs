//! One full frame of ECA-GraspNet C = 32 at 224 x 224: the int8 runtime against the f32
//! reference in the same run, with the ratio printed, and the int8 runtime's two schedules
//! (tensors, streamed, and streamed within the tensor arena: the plan that keeps the tensors
//! the smallest one recomputes; the same blob and frame) side by side, with their ratios. Random
//! (seeded) weights calibrated on two random inputs: the cost of a frame does not depend on
//! the weights' values.
//!
//! `cargo bench -p quantize-tool --bench frame` (set `FRAME_BENCH_C` / `FRAME_BENCH_SIZE` for
//! other variants, `FRAME_BENCH_ARCH=grconvnet3` for GR-ConvNet3 instead of ECA-GraspNet, and
//! `FRAME_BENCH_QUICK=1` for the medians only, without criterion's runs).

use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use eca_grasp::float_ref::{FloatModel, StateDict, Tensor};
use eca_grasp::graph::{Arch, Graph, NetSpec};
use eca_grasp::kernels::{Optimized, Reference};
use quantize_tool::blob_build::build_blob;
use quantize_tool::calibrate::{calibrate, tensor_qparams, Method};
use quantize_tool::engine::Int8Engine;
use quantize_tool::schedule::Schedule;

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn frame(c: &mut Criterion) {
    let channels = env_usize("FRAME_BENCH_C", 32);
    let size = env_usize("FRAME_BENCH_SIZE", 224);
    let arch = match std::env::var("FRAME_BENCH_ARCH").as_deref() {
        Ok("grconvnet3") => Arch::GrConvNet3,
        _ => Arch::EcaGraspNet,
    };
    let quick = std::env::var_os("FRAME_BENCH_QUICK").is_some();
    let graph = Graph::new(NetSpec::new(arch, 4, channels, size, size)).unwrap();
    let model = FloatModel::new(graph, &StateDict::random(&graph, 7)).unwrap();
    let inputs: Vec<Tensor> = (0..2)
        .map(|s| Tensor::random(graph.input_shape(), s, -1.0, 1.0))
        .collect();
    let obs = calibrate(&model, &inputs).unwrap();
    let blob = build_blob(
        &model,
        &tensor_qparams(&obs, &graph, Method::MinMax),
        "bench",
    )
    .unwrap();
    let mut engine = Int8Engine::new(&blob).unwrap();
    let mut streamed = Int8Engine::with_schedule(&blob, Schedule::Streamed).unwrap();
    // The streamed plan within the tensor schedule's arena: it keeps the tensors the
    // smallest plan recomputes (the skips, the ECA inputs).
    let mut kept =
        Int8Engine::with_stream_budget(&blob, Schedule::Streamed, Some(engine.arena_bytes()))
            .unwrap();
    let frame = engine.quantize_frame(&inputs[0]).unwrap();
    // The schedules give the same bytes (checked here too: a bench of a wrong result is no
    // bench).
    let maps = engine.run_raw::<Optimized>(&frame, |_, _| {}).unwrap().maps;
    for other in [&mut streamed, &mut kept] {
        assert_eq!(
            other.run_raw::<Optimized>(&frame, |_, _| {}).unwrap().maps,
            maps
        );
    }

    let name = format!("{arch:?} C={channels} {size}x{size}");
    if !quick {
        let mut group = c.benchmark_group(name.clone());
        group
            .sample_size(10)
            .measurement_time(Duration::from_secs(20));
        group.bench_function("f32 reference", |b| {
            b.iter(|| model.forward(&inputs[0]).unwrap())
        });
        group.bench_function("int8 optimized", |b| {
            b.iter(|| engine.run_raw::<Optimized>(&frame, |_, _| {}).unwrap())
        });
        group.bench_function("int8 optimized, streamed", |b| {
            b.iter(|| streamed.run_raw::<Optimized>(&frame, |_, _| {}).unwrap())
        });
        group.bench_function("int8 optimized, streamed within the tensor arena", |b| {
            b.iter(|| kept.run_raw::<Optimized>(&frame, |_, _| {}).unwrap())
        });
        group.finish();
    }

    // The ratio, from medians of the same run.
    let median = |f: &mut dyn FnMut()| {
        let mut t: Vec<f64> = (0..5)
            .map(|_| {
                let s = Instant::now();
                f();
                s.elapsed().as_secs_f64()
            })
            .collect();
        t.sort_by(f64::total_cmp);
        t[2]
    };
    let f32_s = median(&mut || {
        model.forward(&inputs[0]).unwrap();
    });
    let int8_s = median(&mut || {
        engine.run_raw::<Optimized>(&frame, |_, _| {}).unwrap();
    });
    let ref_s = median(&mut || {
        engine.run_raw::<Reference>(&frame, |_, _| {}).unwrap();
    });
    println!(
        "frame {name} ({:.2} GMAC): f32 reference {:.1} ms | int8 optimized {:.1} ms | int8 reference kernels {:.1} ms | f32/int8 = {:.2}x",
        graph.macs() as f64 / 1e9,
        f32_s * 1e3,
        int8_s * 1e3,
        ref_s * 1e3,
        f32_s / int8_s
    );
    // The schedules side by side: alternating frames, so that all see the same load.
    let (mut t, mut s, mut k) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..7 {
        for (engine, times) in [
            (&mut engine, &mut t),
            (&mut streamed, &mut s),
            (&mut kept, &mut k),
        ] {
            let start = Instant::now();
            engine.run_raw::<Optimized>(&frame, |_, _| {}).unwrap();
            times.push(start.elapsed().as_secs_f64());
        }
    }
    for v in [&mut t, &mut s, &mut k] {
        v.sort_by(f64::total_cmp);
    }
    let ratio = |e: &Int8Engine<'_>| {
        let p = e.stream_plan().unwrap();
        p.executed_macs() as f64 / p.graph_macs() as f64
    };
    println!(
        "schedules {name}, medians of 7 alternating frames: tensors {:.1} ms | streamed {:.1} ms ({:.2}x the MACs, arena {} bytes) | streamed/tensors = {:.2}x | streamed within the tensor arena {:.1} ms ({:.2}x the MACs, arena {} bytes, keep mask {:#x}) | its streamed/tensors = {:.2}x",
        t[3] * 1e3,
        s[3] * 1e3,
        ratio(&streamed),
        streamed.arena_bytes(),
        s[3] / t[3],
        k[3] * 1e3,
        ratio(&kept),
        kept.arena_bytes(),
        kept.stream_plan().unwrap().keep_mask(),
        k[3] / t[3]
    );
}

criterion_group!(benches, frame);
criterion_main!(benches);
