//! Int16 activations (issue 23): `--precision int8|int16|auto` on random-weight models of all
//! four architectures calibrated on generated scenes; the version-3 blob's precision rules
//! refused with their typed errors; forged mixed blobs that parse run, on both schedules;
//! the streamed schedule gives the tensor schedule's maps for int16 and mixed blobs, and an
//! int8 streamed plan refuses them with its typed error.

use eca_grasp::blob::{reseal, BlobError, Model, HEADER_LEN, TENSOR_QUANT_LEN};
use eca_grasp::float_ref::{FloatModel, Tensor};
use eca_grasp::graph::{Arch, Graph, NetSpec, Op};
use eca_grasp::kernels::{KernelError, Precision};
use eca_grasp::rng::Rng;
use eca_grasp::runner::{RunError, Runner};
use eca_grasp::stream::{stream_plan, stream_plan_mixed, StreamError, StreamRunner};
use quantize_tool::calibrate::Method;
use quantize_tool::engine::Int8Engine;
use quantize_tool::pipeline::quantize_model_with;
use quantize_tool::precision::{all_int16, groups, output_error, PrecisionMode};
use quantize_tool::schedule::Schedule;

use crate::common::model_and_inputs;

fn specs() -> [NetSpec; 4] {
    [
        NetSpec::new(Arch::EcaGraspNet, 4, 4, 32, 32),
        NetSpec::new(Arch::GrConvNet3, 4, 4, 32, 32),
        NetSpec::new(Arch::GgCnn, 1, 4, 36, 36),
        NetSpec::new(Arch::GgCnn2, 1, 4, 32, 32),
    ]
}

fn blob(model: &FloatModel, inputs: &[Tensor], mode: PrecisionMode) -> Vec<u8> {
    quantize_model_with(model, inputs, Method::MinMax, mode, None, "t")
        .unwrap()
        .blob
}

fn float_heads(model: &FloatModel, inputs: &[Tensor]) -> Vec<[Vec<f32>; 4]> {
    let outs = model.graph().outputs();
    inputs
        .iter()
        .map(|x| {
            let all = model.forward_all(x).unwrap();
            [0, 1, 2, 3].map(|h| all[outs[h]].data.clone())
        })
        .collect()
}

/// The int16 blob is format version 4 with every tensor int16, runs on the
/// tensor schedule, and its output maps are closer to the float model's than the int8
/// blob's, on all four architectures; the int8 blob is version 2 as before.
#[test]
fn int16_blobs_run_and_beat_int8_on_every_architecture() {
    for (k, spec) in specs().into_iter().enumerate() {
        let (model, inputs) = model_and_inputs(spec, 40 + k as u64);
        let b8 = blob(&model, &inputs, PrecisionMode::Int8);
        let b16 = blob(&model, &inputs, PrecisionMode::Int16);
        assert_eq!(u16::from_le_bytes([b8[8], b8[9]]), 2, "{spec:?}");
        assert_eq!(u16::from_le_bytes([b16[8], b16[9]]), 4, "{spec:?}");
        let m = Model::from_bytes(&b16).unwrap();
        let n = m.graph().tensor_count();
        assert!(
            (0..n).all(|t| m.precision(t) == Precision::Int16),
            "{spec:?}"
        );
        let floats = float_heads(&model, &inputs);
        let (e8, e16) = (
            output_error(&b8, &inputs, &floats).unwrap(),
            output_error(&b16, &inputs, &floats).unwrap(),
        );
        assert!(
            e16 < e8,
            "{spec:?}: int16 output error {e16:e} vs int8 {e8:e}"
        );
        // The same frame twice gives the same bytes.
        let mut e = Int8Engine::new(&b16).unwrap();
        let (a, b) = (
            e.run(&inputs[0], |_, _| {}).unwrap(),
            e.run(&inputs[0], |_, _| {}).unwrap(),
        );
        assert_eq!(a.maps_crc32(), b.maps_crc32());
        assert_eq!(a.precision, Precision::Int16);
        let out = m.graph().output_shape();
        assert_eq!(a.maps[0].len(), 2 * out.h * out.w);
    }
}

/// The groups that must share a precision: an ECA, pooling or upsampling with its input,
/// the four heads together; `int16` makes every tensor int16.
#[test]
fn precision_groups_follow_the_graph() {
    for spec in specs() {
        let g = Graph::new(spec).unwrap();
        let gr = groups(&g);
        for (i, node) in g.nodes().iter().enumerate() {
            if matches!(
                node.op,
                Op::Eca { .. } | Op::MaxPool { .. } | Op::Upsample { .. }
            ) {
                assert_eq!(gr[i + 1], gr[node.inputs[0]], "{spec:?} node {i}");
            }
        }
        let heads = g.outputs();
        assert!(heads.iter().all(|&h| gr[h] == gr[heads[0]]));
        assert!(all_int16(&g).iter().all(|&p| p == Precision::Int16));
    }
}

/// `auto` never exceeds its budget, promotes only groups that lower the output error, and a
/// budget below the all-int8 arena is a clear error.
#[test]
fn auto_keeps_to_its_budget() {
    let spec = specs()[0];
    let (model, inputs) = model_and_inputs(spec, 7);
    let graph = *model.graph();
    let base = quantize_tool::precision::arena_bytes(&graph, &[]);
    for budget in [base, base + base / 4, 3 * base] {
        let q = quantize_model_with(
            &model,
            &inputs,
            Method::MinMax,
            PrecisionMode::Auto,
            Some(budget),
            "t",
        )
        .unwrap();
        let c = q.auto.expect("auto's report");
        assert!(c.arena_bytes <= budget, "{} > {budget}", c.arena_bytes);
        assert_eq!(
            c.arena_bytes,
            quantize_tool::precision::arena_bytes(&graph, &q.precisions)
        );
        for p in &c.promoted {
            assert!(p.output_error < c.int8_output_error);
        }
        if budget == 3 * base {
            assert!(!c.promoted.is_empty());
            assert!(c.output_error < c.int8_output_error);
        }
        let m = Model::from_bytes(&q.blob).unwrap();
        let int16 = (0..graph.tensor_count())
            .filter(|&t| m.precision(t) == Precision::Int16)
            .count();
        assert_eq!(
            int16,
            c.promoted.iter().map(|p| p.tensors.len()).sum::<usize>()
        );
        // `inspect` lists the same int16 tensors (what a firmware build plans for), and the
        // input frame's precision and bytes.
        let r = quantize_tool::inspect::inspect(&q.blob).unwrap();
        let want: Vec<usize> = (0..graph.tensor_count())
            .filter(|&t| m.precision(t) == Precision::Int16)
            .collect();
        assert_eq!(r.int16_tensors, want);
        assert_eq!(r.input_precision, m.precision(0).to_string());
        assert_eq!(
            r.input_frame_bytes,
            graph.input_shape().len() * m.precision(0).bytes()
        );
        let mut text = Vec::new();
        quantize_tool::inspect::write_report(&mut text, &r).unwrap();
        let text = String::from_utf8(text).unwrap();
        let line = text.lines().find_map(|l| {
            l.strip_prefix("int16 tensors (a firmware's FW_INT16; 0 is the input): ")
        });
        let listed: Vec<usize> = line
            .map(|l| l.split(',').map(|t| t.parse().unwrap()).collect())
            .unwrap_or_default();
        assert_eq!(listed, want, "{text}");
    }
    let e = quantize_model_with(
        &model,
        &inputs,
        Method::MinMax,
        PrecisionMode::Auto,
        Some(base - 1),
        "t",
    )
    .err()
    .map(|e| e.to_string())
    .unwrap_or_default();
    assert!(e.contains("below the all-int8 arena"), "{e}");
}

/// Where every tensor int16 fits the budget, `auto` measures it and takes it when its output
/// error is below the greedy pass's: on this model the greedy pass stops at a mixed blob
/// within 1.5 x the tensor arena, and every tensor int16, which fits there, removes more
/// error. The report's promotions then cover every tensor, the last one the tensors the
/// greedy pass left int8. One byte below the all-int16 arena `auto` is the greedy pass.
#[test]
fn auto_takes_every_tensor_int16_where_it_fits_and_removes_more() {
    use quantize_tool::calibrate::calibrate;
    use quantize_tool::precision::{choose_within, greedy_within, measure_groups};
    let spec = NetSpec::new(Arch::EcaGraspNet, 4, 2, 16, 16);
    let (model, inputs) = model_and_inputs(spec, 3);
    let graph = *model.graph();
    let n = graph.tensor_count();
    let obs = calibrate(&model, &inputs).unwrap();
    let measured = measure_groups(&model, &obs, Method::MinMax, &inputs, 8).unwrap();
    let base = quantize_tool::precision::arena_bytes(&graph, &[]);
    let all_bytes = quantize_tool::precision::arena_bytes(&graph, &all_int16(&graph));
    let budget = (Schedule::Tensors, base + base / 2);
    assert!(all_bytes <= budget.1, "{all_bytes} > {}", budget.1);
    let (gp, gc) = greedy_within(&model, &obs, Method::MinMax, &measured, budget).unwrap();
    let greedy16 = gp.iter().filter(|&&p| p == Precision::Int16).count();
    assert!(greedy16 > 0 && greedy16 < n, "{greedy16} of {n}");
    assert_eq!(gc.all_int16_output_error, None);
    let (p, c) = choose_within(&model, &obs, Method::MinMax, &measured, budget).unwrap();
    assert_eq!(p, all_int16(&graph));
    let e = c
        .all_int16_output_error
        .expect("every tensor int16 measured");
    assert!(e < gc.output_error && e < c.int8_output_error);
    assert_eq!((c.output_error, c.arena_bytes), (e, all_bytes));
    assert_eq!(c.promoted.len(), gc.promoted.len() + 1);
    assert_eq!(
        c.promoted.iter().map(|p| p.tensors.len()).sum::<usize>(),
        n,
        "the promotions name every tensor once"
    );
    let last = c.promoted.last().unwrap();
    assert_eq!(last.tensors.len(), n - greedy16);
    assert_eq!(last.arena_cost, all_bytes - gc.arena_bytes);
    // The same error as the blob `quantize --precision int16` writes, measured apart.
    let b16 = quantize_model_with(
        &model,
        &inputs,
        Method::MinMax,
        PrecisionMode::Int16,
        None,
        "t",
    )
    .unwrap()
    .blob;
    let outs = graph.outputs();
    let floats: Vec<[Vec<f32>; 4]> = inputs
        .iter()
        .take(8)
        .map(|x| {
            let all = model.forward_all(x).unwrap();
            eca_grasp::graph::Head::ALL.map(|h| all[outs[h as usize]].data.clone())
        })
        .collect();
    assert_eq!(
        output_error(&b16, &inputs[..floats.len()], &floats).unwrap(),
        e
    );
    // Below the all-int16 arena: the greedy pass's choice.
    let tight = (Schedule::Tensors, all_bytes - 1);
    let (tp, tc) = choose_within(&model, &obs, Method::MinMax, &measured, tight).unwrap();
    let (gp2, _) = greedy_within(&model, &obs, Method::MinMax, &measured, tight).unwrap();
    assert_eq!(tp, gp2);
    assert_eq!(tc.all_int16_output_error, None);
}

/// `auto` with its budget on the streamed arena (`--arena-schedule streamed`): the chosen
/// blob's smallest streamed plan stays within the budget, the default budget is the all-int8
/// streamed arena itself, `inspect` reports the mixed blob's streamed arena, and a budget
/// below the int8 streamed arena is refused naming the schedule.
#[test]
fn auto_keeps_to_a_streamed_budget() {
    use eca_grasp::stream::stream_plan_mixed;
    use quantize_tool::pipeline::{AutoBudget, BudgetSize};
    let spec = specs()[0];
    let (model, inputs) = model_and_inputs(spec, 8);
    let graph = *model.graph();
    let base = stream_plan(&graph).unwrap().bytes();
    let all16 = quantize_tool::precision::schedule_arena_bytes(
        Schedule::Streamed,
        &graph,
        &all_int16(&graph),
    )
    .unwrap();
    assert!(all16 > base);
    // Bytes, and multiples of the int8 streamed arena (`--arena-budget 1.25x`, `2x`).
    for (size, bytes) in [
        (None, base),
        (Some(BudgetSize::Bytes(base + base / 4)), base + base / 4),
        (Some(BudgetSize::Bytes(all16)), all16),
        (Some(BudgetSize::Hundredths(125)), base * 125 / 100),
        (Some(BudgetSize::Hundredths(200)), 2 * base),
    ] {
        let budget = AutoBudget {
            schedule: Schedule::Streamed,
            bytes: size,
        };
        assert_eq!(budget.bytes_for(&graph).unwrap(), bytes);
        let q = quantize_model_with(
            &model,
            &inputs,
            Method::MinMax,
            PrecisionMode::Auto,
            budget,
            "t",
        )
        .unwrap();
        let c = q.auto.expect("auto's report");
        assert_eq!(c.schedule, Schedule::Streamed);
        let m = Model::from_bytes(&q.blob).unwrap();
        let streamed = stream_plan_mixed(&graph, 0, m.wide_mask()).unwrap().bytes();
        assert_eq!(c.arena_bytes, streamed);
        assert!(streamed <= bytes, "{streamed}");
        let r = quantize_tool::inspect::inspect(&q.blob).unwrap();
        let plan = r
            .schedules
            .iter()
            .find(|p| p.schedule == Schedule::Streamed)
            .unwrap();
        assert_eq!(plan.arena_bytes, Some(streamed), "inspect's streamed arena");
    }
    let e = quantize_model_with(
        &model,
        &inputs,
        Method::MinMax,
        PrecisionMode::Auto,
        AutoBudget {
            schedule: Schedule::Streamed,
            bytes: Some(BudgetSize::Bytes(base - 1)),
        },
        "t",
    )
    .err()
    .map(|e| e.to_string())
    .unwrap_or_default();
    assert!(e.contains("(streamed schedule)"), "{e}");
}

/// Entry `t`'s byte `b` of the tensor table.
fn entry(t: usize, b: usize) -> usize {
    HEADER_LEN + TENSOR_QUANT_LEN * t + b
}

/// Every precision rule of format versions 3 and 4 has its typed error: an unknown code,
/// heads of two precisions, an ECA (or pooling) that changes precision, an int16
/// zero point other than 0, a wide addition's left shift above 15, and a convolution whose
/// bias width no longer matches its tensors' precisions (in version 3; the same forgery is a
/// valid format-4 blob, which runs).
#[test]
fn forged_precisions_are_refused_with_typed_errors() {
    let spec = specs()[0];
    let (model, inputs) = model_and_inputs(spec, 11);
    let b16 = blob(&model, &inputs, PrecisionMode::Int16);
    let graph = Graph::new(spec).unwrap();
    let forge = |edit: &dyn Fn(&mut Vec<u8>)| {
        let mut b = b16.clone();
        edit(&mut b);
        reseal(&mut b);
        Model::from_bytes(&b).expect_err("refused")
    };
    assert_eq!(
        forge(&|b| b[entry(3, 6)] = 2),
        BlobError::BadPrecision { tensor: 3, code: 2 }
    );
    let heads = graph.outputs();
    assert!(matches!(
        forge(&|b| b[entry(heads[2], 6)] = 0),
        BlobError::PrecisionMismatch { tensor, .. } if tensor == heads[2]
    ));
    // The last ECA, read by an addition only (a convolution reading it would first see its
    // bias of the wrong width).
    let eca = graph
        .nodes()
        .iter()
        .rposition(|n| matches!(n.op, Op::Eca { .. }))
        .unwrap();
    assert_eq!(
        forge(&|b| b[entry(eca + 1, 6)] = 0),
        BlobError::PrecisionMismatch {
            tensor: eca + 1,
            found: Precision::Int8,
            expected: Precision::Int16
        }
    );
    assert_eq!(
        forge(&|b| b[entry(5, 4)] = 1),
        BlobError::BadZeroPoint {
            tensor: 5,
            found: 1
        }
    );
    assert!(matches!(
        forge(&|b| b[entry(5, 7)] = 1),
        BlobError::ReservedNonZero { .. }
    ));
    let mut m = b16.clone();
    let add = graph
        .nodes()
        .iter()
        .position(|n| matches!(n.op, Op::Add))
        .unwrap();
    let rec = eca_grasp::blob::layer_table_offset(graph.len())
        + eca_grasp::blob::RECORD_LEN * add
        + eca_grasp::blob::record::SCALARS;
    m[rec..rec + 4].copy_from_slice(&16i32.to_le_bytes());
    reseal(&mut m);
    assert_eq!(
        Model::from_bytes(&m).err(),
        Some(BlobError::Parameter {
            node: add,
            error: KernelError::LeftShift { found: 16 }
        })
    );
    // Node 1 reads tensor 1 (int16, int64 bias) and writes tensor 2 (int16). Declared int8
    // (zero point 0; node 0's clamp made int8's), tensor 1 makes node 1 a convolution from int8 to int16: in format 4
    // that keeps TFLite's 16x8 sums, its int64 bias, and the forged blob parses and runs; in
    // version 3 it takes the int8 recipe, and its bias section is twice the length an int32
    // bias would be.
    // Node 0, which writes tensor 1, clamps in int8 then.
    let clamp_max =
        eca_grasp::blob::layer_table_offset(graph.len()) + eca_grasp::blob::record::SCALARS + 4;
    let narrow = |b: &mut Vec<u8>| {
        b[entry(1, 6)] = 0;
        b[clamp_max..clamp_max + 4].copy_from_slice(&127i32.to_le_bytes());
    };
    let mut m = b16.clone();
    narrow(&mut m);
    reseal(&mut m);
    let parsed = Model::from_bytes(&m).expect("a format-4 convolution from int8 to int16");
    assert!(parsed.conv_sums_wide(1));
    let mut arena = vec![0u8; 1 << 22];
    let mut r = Runner::new(parsed, eca_grasp::arena::align_arena(&mut arena)).unwrap();
    r.run().expect("the forged blob that parses runs");
    let e = forge(&|b| {
        narrow(b);
        b[8..10].copy_from_slice(&3u16.to_le_bytes());
    });
    assert!(
        matches!(
            e,
            BlobError::SectionLength {
                node: 1,
                section: 1,
                ..
            }
        ),
        "{e}"
    );
}

/// What parses runs: byte mutations of an int16 blob and of a mixed one either are refused by
/// the reader or run on the tensor schedule (never a panic), with the same bytes on the
/// boards' kernels (`SmladTiles`: the Cortex-M 16x8 convolutions in their portable form) as
/// on the host's, and the same on the streamed schedule planned for their int16 tensors
/// (host and boards' kernels); an int8 streamed plan refuses them with its typed error.
#[test]
fn mutated_int16_blobs_that_parse_run() {
    use eca_grasp::kernels::optimized::SmladTiles;
    let spec = NetSpec::new(Arch::EcaGraspNet, 4, 2, 16, 16);
    let (model, inputs) = model_and_inputs(spec, 3);
    let b16 = blob(&model, &inputs, PrecisionMode::Int16);
    let graph = *model.graph();
    let mixed = crate::common::mixed_blob(&model, &inputs, Method::MinMax);
    let m = Model::from_bytes(&mixed).unwrap();
    let int16 = (0..graph.tensor_count())
        .filter(|&t| m.precision(t) == Precision::Int16)
        .count();
    assert!(
        int16 > 0 && int16 < graph.tensor_count(),
        "the auto blob is not mixed: {int16} int16 tensors"
    );
    let mut rng = Rng::new(0x1616);
    let (mut parsed, mut ran, mut streamed) = (0, 0, 0);
    for i in 0..600 {
        let mut b = if i % 2 == 0 {
            b16.clone()
        } else {
            mixed.clone()
        };
        for _ in 0..rng.range(1, 3) {
            let at = rng.range(0, b.len() as i64 - 5) as usize;
            b[at] = rng.next_u64() as u8;
        }
        reseal(&mut b);
        let Ok(m) = Model::from_bytes(&b) else {
            continue;
        };
        parsed += 1;
        let mut arena = vec![0u8; 1 << 22];
        let arena = eca_grasp::arena::align_arena(&mut arena);
        let mut r = Runner::new(m, arena).expect("a parsed blob prepares");
        let frame_len = r.input_mut().len();
        r.input_mut().copy_from_slice(&vec![3i8; frame_len]);
        if r.run().is_ok() {
            ran += 1;
            let _ = r.detect::<4>(&eca_grasp::grasp::DecodeConfig::DEFAULT);
            let crc = r.maps_crc32();
            let mut arena = vec![0u8; 1 << 22];
            let arena = eca_grasp::arena::align_arena(&mut arena);
            let p = eca_grasp::prepare::Prepared::for_backend::<SmladTiles>(m)
                .expect("a parsed blob prepares for the boards' kernels");
            let mut board = Runner::from_prepared(p, arena).unwrap();
            board.input_mut().copy_from_slice(&vec![3i8; frame_len]);
            board.run_with::<SmladTiles>(|_, _| {}).unwrap();
            assert_eq!(
                board.maps_crc32(),
                crc,
                "the boards' kernels gave other maps"
            );
            let frame = vec![3i8; frame_len];
            let sp = stream_plan_mixed(m.graph(), 0, m.wide_mask()).expect("a streamed plan");
            let mut sbuf = vec![0u8; sp.bytes() + 16];
            let mut s = StreamRunner::new(m, &sp, eca_grasp::arena::align_arena(&mut sbuf))
                .expect("the mixed plan binds");
            let cfg = eca_grasp::grasp::DecodeConfig::DEFAULT;
            let host = s.run_detect::<4>(&frame, &cfg).expect("streamed run");
            assert_eq!(
                host.maps_crc32, crc,
                "the streamed schedule gave other maps"
            );
            let boards = s
                .run_detect_with::<SmladTiles, 4>(&frame, &cfg)
                .expect("streamed run, boards' kernels");
            assert_eq!(boards.maps_crc32, crc, "streamed, boards' kernels");
            streamed += 1;
        }
    }
    assert!(parsed > 50, "only {parsed} mutated blobs parsed");
    assert_eq!(ran, parsed, "a parsed int16 blob failed to run");
    assert_eq!(streamed, ran, "every blob that ran ran streamed");
    let m = Model::from_bytes(&b16).unwrap();
    let sp = stream_plan(m.graph()).unwrap();
    let mut arena = vec![0u8; sp.bytes() + 16];
    let arena = eca_grasp::arena::align_arena(&mut arena);
    assert!(matches!(
        StreamRunner::new(m, &sp, arena).err(),
        Some(RunError::Stream(StreamError::PrecisionMismatch {
            tensor: 0
        }))
    ));
}

/// The streamed schedule on int16 and `auto` blobs of the four networks (random float
/// weights calibrated on generated scenes, so every ECA gate and addition carries signal):
/// the smallest streamed plan and one within twice its arena give the tensor schedule's maps
/// and grasps, and the smallest plan of an all-int16 blob is larger than the int8 one.
#[test]
fn streamed_int16_and_auto_blobs_give_the_tensor_schedules_maps() {
    for (k, spec) in specs().into_iter().enumerate() {
        let (model, inputs) = model_and_inputs(spec, 30 + k as u64);
        let graph = *model.graph();
        let int8_streamed = stream_plan(&graph).unwrap().bytes();
        for mode in [PrecisionMode::Int16, PrecisionMode::Auto] {
            let b = blob(&model, &inputs, mode);
            let mut tensors = Int8Engine::with_schedule(&b, Schedule::Tensors).unwrap();
            let mut smallest = Int8Engine::with_schedule(&b, Schedule::Streamed).unwrap();
            let budget = 2 * smallest.arena_bytes();
            let mut within =
                Int8Engine::with_stream_budget(&b, Schedule::Streamed, Some(budget)).unwrap();
            assert!(within.arena_bytes() <= budget);
            if mode == PrecisionMode::Int16 {
                assert!(
                    smallest.arena_bytes() > int8_streamed,
                    "{spec:?}: int16 arena {} vs int8 {int8_streamed}",
                    smallest.arena_bytes()
                );
            }
            for x in &inputs {
                let want = tensors.run(x, |_, _| {}).unwrap();
                for e in [&mut smallest, &mut within] {
                    let got = e.run(x, |_, _| {}).unwrap();
                    assert!(got.maps == want.maps, "{spec:?} {mode}: other maps");
                    assert_eq!(got.grasps, want.grasps, "{spec:?} {mode}");
                }
            }
        }
    }
}

/// `--arena-budget 2x --arena-schedule streamed` gives the blob of `--arena-budget` at twice
/// the int8 streamed arena in bytes; a multiple below 1x is refused with one line.
#[test]
fn the_cli_takes_a_budget_as_a_multiple() {
    use eca_grasp::float_ref::StateDict;
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("w.safetensors");
    let graph = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 4, 32, 32)).unwrap();
    quantize_tool::weights::save_state_dict(&StateDict::random(&graph, 3), &w).unwrap();
    let base = stream_plan(&graph).unwrap().bytes();
    let mut blobs = Vec::new();
    for budget in ["2x".to_string(), (2 * base).to_string()] {
        let out = dir.path().join(format!("{budget}.egq"));
        let o = crate::common::quantize(&[
            &"--weights",
            &w,
            &"--calib-synthetic",
            &"2",
            &"--size",
            &"32",
            &"--precision",
            &"auto",
            &"--arena-schedule",
            &"streamed",
            &"--arena-budget",
            &budget,
            &"--out",
            &out,
        ]);
        assert!(o.status.success(), "{}", crate::common::stderr(&o));
        blobs.push(std::fs::read(&out).unwrap());
    }
    assert_eq!(blobs[0], blobs[1]);
    let o = crate::common::quantize(&[
        &"--weights",
        &w,
        &"--calib-synthetic",
        &"2",
        &"--precision",
        &"auto",
        &"--arena-budget",
        &"0.5x",
        &"--out",
        &dir.path().join("half.egq"),
    ]);
    let err = crate::common::stderr(&o);
    assert!(!o.status.success() && err.contains("0.5x"), "{err}");
    assert!(!dir.path().join("half.egq").exists());
}

/// A version-3 mixed blob reads as it did: the format-4 blob of a mixed model rebuilt as
/// version 3 (`as_version_3`) is, byte for byte, the blob the quantizer wrote at 4681c33
/// (before format 4; its CRC-32 pinned from there), and gives the maps it gave there (their
/// CRC pinned from there), on all three inputs; its convolutions from int8 to int16 keep the
/// int8 recipe. The format-4 blob computes TFLite's 16x8 sums there instead, and its maps
/// differ on at least one input.
#[test]
fn version_3_mixed_blobs_keep_the_int8_recipe() {
    let spec = NetSpec::new(Arch::EcaGraspNet, 4, 2, 16, 16);
    let (model, inputs) = model_and_inputs(spec, 3);
    let graph = *model.graph();
    let v4 = crate::common::mixed_blob(&model, &inputs, Method::MinMax);
    assert_eq!(u16::from_le_bytes([v4[8], v4[9]]), 4);
    let m = Model::from_bytes(&v4).unwrap();
    let boundaries = (0..graph.len())
        .filter(|&i| {
            matches!(graph.node(i).op, Op::Conv { .. })
                && m.precision(graph.node(i).inputs[0]) == Precision::Int8
                && m.precision(i + 1) == Precision::Int16
        })
        .count();
    assert!(boundaries > 0, "no convolution from int8 to int16");
    let v3 = crate::common::as_version_3(&v4);
    assert_eq!(
        (v3.len(), eca_grasp::blob::crc32(&v3)),
        (V3_BLOB.0, V3_BLOB.1),
        "not the version-3 blob of 4681c33"
    );
    let mut e3 = Int8Engine::with_schedule(&v3, Schedule::Tensors).unwrap();
    let mut e4 = Int8Engine::with_schedule(&v4, Schedule::Tensors).unwrap();
    let mut differ = 0;
    for (x, &want) in inputs.iter().zip(&V3_MAPS) {
        let a = e3.run(x, |_, _| {}).unwrap().maps_crc32();
        assert_eq!(
            a, want,
            "the version-3 blob's maps are not those of 4681c33"
        );
        let b = e4.run(x, |_, _| {}).unwrap().maps_crc32();
        differ += usize::from(a != b);
    }
    assert!(
        differ > 0,
        "the format-4 blob gave the version-3 maps on every input"
    );
}

/// The blob `version_3_mixed_blobs_keep_the_int8_recipe` rebuilds, as the quantizer wrote it
/// at 4681c33 (format 3): length and CRC-32 of its bytes.
const V3_BLOB: (usize, u32) = (13160, 0x2144_df1c);

/// That blob's maps at 4681c33 (`Int8Frame::maps_crc32`), on the three inputs.
const V3_MAPS: [u32; 3] = [0x39d1_b76b, 0xcfe1_245d, 0x7211_51e9];

/// `auto`'s measurements run one blob per thread: on one thread and on three they give the
/// same errors, bit for bit, and only the first `max_inputs` inputs count (the report says
/// how many).
#[test]
fn auto_measures_the_same_on_any_number_of_threads() {
    use quantize_tool::calibrate::calibrate;
    use quantize_tool::precision::{greedy_within, measure_groups};
    let spec = NetSpec::new(Arch::GgCnn2, 1, 4, 32, 32);
    let (model, inputs) = model_and_inputs(spec, 3);
    let obs = calibrate(&model, &inputs).unwrap();
    let on = |threads: usize, max_inputs: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| measure_groups(&model, &obs, Method::MinMax, &inputs, max_inputs))
            .unwrap()
    };
    let bits = |m: &quantize_tool::precision::GroupErrors| {
        std::iter::once(m.int8)
            .chain(m.alone.iter().map(|&(_, e)| e))
            .map(f64::to_bits)
            .collect::<Vec<_>>()
    };
    let (one, three) = (on(1, 3), on(3, 3));
    assert!(one.alone.len() > 1);
    assert_eq!(bits(&one), bits(&three));
    let first_two = on(3, 2);
    assert_ne!(bits(&first_two), bits(&three), "the third input counts");
    let budget = (
        Schedule::Tensors,
        quantize_tool::precision::arena_bytes(model.graph(), &[]) * 2,
    );
    let (_, c) = greedy_within(&model, &obs, Method::MinMax, &first_two, budget).unwrap();
    assert_eq!(c.inputs, 2);
}
