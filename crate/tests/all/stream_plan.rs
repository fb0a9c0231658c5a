//! Figures and start-up errors of the streamed schedule (`eca_grasp::stream`).
//!
//! `cargo test -p eca-grasp --test all stream_plan:: -- --nocapture` prints the memory table.

use crate::blob_common::{frame, random_blob, run_both};
use eca_grasp::blob::Model;
use eca_grasp::graph::{Arch, Graph, NetSpec};
use eca_grasp::plan::plan;
use eca_grasp::stream::{stream_plan, StepKind, StreamPlan};

const PAPER: Graph = match Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 32, 224, 224)) {
    Ok(g) => g,
    Err(_) => panic!("spec"),
};
/// Const-evaluated, as firmware does it.
const PAPER_PLAN: StreamPlan = match stream_plan(&PAPER) {
    Ok(p) => p,
    Err(_) => panic!("no streamed plan"),
};
static PAPER_ARENA: [u8; PAPER_PLAN.bytes()] = [0; PAPER_PLAN.bytes()];

fn ratio(p: &StreamPlan) -> f64 {
    p.executed_macs() as f64 / p.graph_macs() as f64
}

#[test]
fn paper_network_fits_512_kib_at_under_1_5x_macs() {
    let p = &PAPER_PLAN;
    println!(
        "eca-graspnet C=32 224x224 streamed: arena {} bytes, executed {} MACs ({:.2}x the graph's {})",
        p.bytes(),
        p.executed_macs(),
        ratio(p),
        p.graph_macs()
    );
    assert!(p.bytes() <= 524_288, "arena {} > 512 KiB", p.bytes());
    assert_eq!(PAPER_ARENA.len(), p.bytes());
    assert!(
        p.executed_macs() * 2 <= p.graph_macs() * 3,
        "{:.3}x > 1.5x",
        ratio(p)
    );
    assert_eq!(p.graph_macs(), 10_031_988_736);
    // The tensor schedule's figure, from its own planner.
    assert_eq!(plan(&PAPER).bytes(), 4_014_080);
    // Where the extra MACs go: the skips and the ECA sums passes recompute the encoder.
    for (label, runs) in [
        ("bn1", 400),
        ("bn2", 400),
        ("bn3", 100),
        ("res1.bn1", 100),
        ("bn4", 300),
        ("bn5", 200),
        ("bn6", 100),
        ("pos_output", 100),
    ] {
        let n = PAPER.tensor_by_label(label).unwrap() - 1;
        assert_eq!(p.node_runs_percent(n), runs, "{label}");
    }
    assert!(
        p.staging_pinned(),
        "the output maps reuse dead bottleneck rows"
    );
}

#[test]
fn steps_follow_the_graph() {
    let kinds: Vec<StepKind> = PAPER_PLAN.steps().iter().map(|s| s.kind()).collect();
    let t = |l: &str| PAPER.tensor_by_label(l).unwrap();
    let n = |l: &str| t(l) - 1;
    assert_eq!(
        kinds,
        vec![
            StepKind::Sums { eca: n("eca2") },
            StepKind::Store { tensor: t("bn3") },
            StepKind::WholeEca { node: n("eca3") },
            StepKind::Store { tensor: t("res1") },
            StepKind::Store { tensor: t("res2") },
            StepKind::Store { tensor: t("res3") },
            StepKind::Store { tensor: t("res4") },
            StepKind::Sums { eca: n("eca4") },
            StepKind::Sums { eca: n("eca5") },
            StepKind::Outputs,
        ]
    );
    // The trunk through the residual blocks is one buffer, written in place.
    let root = PAPER_PLAN.whole_root(t("bn3")).unwrap();
    for l in ["eca3", "res1", "res2", "res3", "res4"] {
        assert_eq!(PAPER_PLAN.whole_root(t(l)), Some(root), "{l}");
    }
    let gr = Graph::new(NetSpec::new(Arch::GrConvNet3, 4, 16, 224, 224)).unwrap();
    let p = stream_plan(&gr).unwrap();
    assert_eq!(p.step_count(), 7);
    assert_eq!(
        p.executed_macs(),
        p.graph_macs(),
        "no ECA, no skips: no recompute"
    );
}

#[test]
fn memory_table() {
    println!("| arch | C | input | tensors arena | streamed arena | executed MACs |");
    for (arch, c, h) in [
        (Arch::EcaGraspNet, 32, 224),
        (Arch::EcaGraspNet, 32, 112),
        (Arch::EcaGraspNet, 16, 224),
        (Arch::EcaGraspNet, 16, 112),
        (Arch::GrConvNet3, 16, 224),
    ] {
        let g = Graph::new(NetSpec::new(arch, 4, c, h, h)).unwrap();
        let p = stream_plan(&g).unwrap();
        let t = plan(&g).bytes();
        println!(
            "| {arch} | {c} | {h} x {h} | {t} | {} | {} ({:.2}x) |",
            p.bytes(),
            p.executed_macs(),
            ratio(&p)
        );
        assert!(
            p.bytes() < t,
            "{arch} C={c} {h}: streamed {} >= tensors {t}",
            p.bytes()
        );
    }
}

/// The README's memory table ("Memory and flash"), row by row: tensor-schedule arena,
/// streamed arena, executed MACs (to the 0.01 G printed) and keep-every-tensor bytes.
#[test]
fn readme_memory_table() {
    let rows: [(Arch, usize, usize, usize, usize, f64, usize); 7] = [
        (
            Arch::EcaGraspNet,
            32,
            224,
            4_014_080,
            523_904,
            14.06,
            18_063_360,
        ),
        (
            Arch::EcaGraspNet,
            32,
            112,
            1_003_520,
            161_920,
            3.51,
            4_515_840,
        ),
        (
            Arch::EcaGraspNet,
            16,
            224,
            2_007_040,
            284_928,
            4.04,
            9_232_384,
        ),
        (Arch::EcaGraspNet, 16, 112, 501_760, 92_288, 1.01, 2_308_096),
        (
            Arch::GrConvNet3,
            16,
            224,
            1_620_000,
            284_928,
            2.89,
            6_845_504,
        ),
        (Arch::GgCnn, 32, 300, 3_259_232, 144_272, 0.53, 3_894_240),
        (Arch::GgCnn2, 16, 300, 2_880_000, 332_400, 1.57, 8_820_000),
    ];
    for (arch, c, size, tensors, streamed, gmacs, keep_all) in rows {
        let in_c = if matches!(arch, Arch::GgCnn | Arch::GgCnn2) {
            1
        } else {
            4
        };
        let g = Graph::new(NetSpec::new(arch, in_c, c, size, size)).unwrap();
        let s = stream_plan(&g).unwrap();
        let what = format!("{arch} C={c} {size}");
        assert_eq!(plan(&g).bytes(), tensors, "{what}: tensors arena");
        assert_eq!(s.bytes(), streamed, "{what}: streamed arena");
        let executed = (s.executed_macs() as f64 / 1e7).round() / 100.0;
        assert_eq!(executed, gmacs, "{what}: executed GMACs");
        assert_eq!(
            eca_grasp::plan::keep_all_bytes(&g),
            keep_all,
            "{what}: keep-all"
        );
    }
}

/// The published GG-CNN (C = 32) and GG-CNN2 (C = 16), depth only, at their 300 x 300.
const GG_SPECS: [NetSpec; 2] = [
    NetSpec::new(Arch::GgCnn, 1, 32, 300, 300),
    NetSpec::new(Arch::GgCnn2, 1, 16, 300, 300),
];

/// Const-evaluated, as the firmware does it (`FW_ARCH=ggcnn` / `ggcnn2`, `--features streamed`).
static GG_PLANS: [StreamPlan; 2] = [gg_plan(GG_SPECS[0]), gg_plan(GG_SPECS[1])];

const fn gg_plan(spec: NetSpec) -> StreamPlan {
    let g = match Graph::new(spec) {
        Ok(g) => g,
        Err(_) => panic!("spec"),
    };
    match stream_plan(&g) {
        Ok(p) => p,
        Err(_) => panic!("no streamed plan"),
    }
}

#[test]
fn ggcnn_graphs_have_a_streamed_plan_at_300() {
    for (spec, p) in GG_SPECS.iter().zip(&GG_PLANS) {
        let g = Graph::new(*spec).unwrap();
        let t = plan(&g).bytes();
        println!(
            "{} C={} 300x300: tensors arena {t} bytes, streamed arena {} bytes ({} steps), executed {} MACs ({:.2}x the graph's {})",
            spec.arch,
            spec.channels,
            p.bytes(),
            p.step_count(),
            p.executed_macs(),
            ratio(p),
            p.graph_macs()
        );
        assert_eq!(p.graph_macs(), g.macs());
        assert!(p.executed_macs() >= p.graph_macs());
        assert!(
            p.bytes() < t,
            "{}: streamed {} >= tensors {t}",
            spec.arch,
            p.bytes()
        );
    }
}

/// The streamed runner's output maps (and grasps) equal the tensor runner's, on random blobs
/// of both GG-CNN graphs at 300 x 300 and a random, an all -128 and an all 127 frame.
#[test]
fn ggcnn_streamed_maps_equal_tensor_maps_at_300() {
    for (k, spec) in GG_SPECS.iter().enumerate() {
        let blob = random_blob(*spec, 300 + k as u64);
        let model = Model::from_bytes(&blob).unwrap();
        for kind in 0..3 {
            run_both(&model, &frame(&model, kind, 7 + k as u64));
        }
    }
}

/// Decoding that streams (issue 22): the bounds the streamed arenas must meet, and how each
/// network ends its frame (rows into the decoder as they come, or the maps staged whole).
#[test]
fn streamed_arenas_meet_the_decoding_bounds() {
    for (arch, in_c, c, side, bound, rows_decoded) in [
        (Arch::GgCnn, 1, 32, 300, 524_288, true),
        (Arch::GgCnn2, 1, 16, 300, 524_288, true),
        (Arch::EcaGraspNet, 4, 16, 224, 327_680, false),
        (Arch::EcaGraspNet, 4, 32, 224, 524_288, false),
    ] {
        let g = Graph::new(NetSpec::new(arch, in_c, c, side, side)).unwrap();
        let p = stream_plan(&g).unwrap();
        println!(
            "{arch} C={c} {side}: {} bytes (bound {bound}), rows decoded: {}, staging {} bytes, decoder scratch {} bytes",
            p.bytes(),
            p.rows_decoded(),
            p.staging_bytes(),
            p.decode_scratch_range().len()
        );
        assert!(
            p.bytes() <= bound,
            "{arch} C={c} {side}: {} > {bound}",
            p.bytes()
        );
        assert_eq!(p.rows_decoded(), rows_decoded, "{arch} C={c} {side}");
        let out = g.output_shape();
        assert_eq!(
            p.decode_scratch_range().len(),
            eca_grasp::grasp::stream_scratch_bytes::<i8>(
                out.h,
                out.w,
                &eca_grasp::grasp::DecodeConfig::DEFAULT
            )
        );
    }
}

/// Plans that keep more tensors whole (`stream_plan_keeping`, `stream_plan_within`): the same
/// maps and grasps as the tensor schedule, on random blobs of the four networks at small sizes
/// and random keep masks; fewer executed MACs for more arena.
#[test]
fn plans_that_keep_more_tensors_give_the_same_maps() {
    use eca_grasp::rng::Rng;
    use eca_grasp::runner::Runner;
    use eca_grasp::stream::{stream_plan_keeping, stream_plan_within, StreamRunner};
    let mut rng = Rng::new(21);
    for (k, (arch, in_c, c, side)) in [
        (Arch::EcaGraspNet, 4, 8, 32),
        (Arch::GrConvNet3, 4, 8, 32),
        (Arch::GgCnn, 1, 8, 24),
        (Arch::GgCnn2, 1, 8, 16),
    ]
    .into_iter()
    .enumerate()
    {
        let spec = NetSpec::new(arch, in_c, c, side, side);
        let blob = random_blob(spec, 40 + k as u64);
        let model = Model::from_bytes(&blob).unwrap();
        let g = model.graph();
        let input = frame(&model, 0, 9 + k as u64);
        let mut tbuf = vec![0u8; plan(g).bytes() + 16];
        let mut runner = Runner::new(model, eca_grasp::arena::align_arena(&mut tbuf)).unwrap();
        runner.input_mut().copy_from_slice(&input);
        runner.run().unwrap();
        let crc = runner.maps_crc32();
        let base = stream_plan(g).unwrap();
        // Every tensor read by another node than the next, or by an ECA.
        let all = (1..=g.len())
            .filter(|&t| {
                (0..g.len()).any(|n| {
                    g.node(n).inputs().contains(&t)
                        && (n != t || matches!(g.node(n).op, eca_grasp::graph::Op::Eca { .. }))
                })
            })
            .fold(0u64, |m, t| m | 1 << t);
        let mut masks = vec![0, all];
        masks.extend((0..6).map(|_| rng.next_u64() & all));
        let mut plans: Vec<StreamPlan> = masks
            .iter()
            .map(|&m| stream_plan_keeping(g, m).unwrap())
            .collect();
        // A mask past the step table is a typed error, not a plan.
        let every = (1..=g.len()).fold(0u64, |m, t| m | 1 << t);
        match stream_plan_keeping(g, every) {
            Ok(p) => plans.push(p),
            Err(e) => assert_eq!(e, eca_grasp::stream::StreamError::TooManySteps, "{arch}"),
        }
        for budget in [
            0,
            base.bytes() * 2,
            base.bytes() * 4,
            plan(g).bytes(),
            usize::MAX,
        ] {
            let p = stream_plan_within(g, budget).unwrap();
            assert!(
                p.bytes() <= budget.max(base.bytes()),
                "{arch}: budget {budget}"
            );
            assert!(p.executed_macs() <= base.executed_macs(), "{arch}");
            assert_eq!(
                stream_plan_keeping(g, p.keep_mask()).unwrap(),
                p,
                "{arch}: its mask replans it"
            );
            plans.push(p);
        }
        assert_eq!(plans[0], base, "{arch}: an empty mask is the default plan");
        assert_eq!(base.keep_mask(), 0);
        // Keeping everything recomputes nothing.
        assert_eq!(plans[1].executed_macs(), g.macs(), "{arch}: keep all");
        for p in &plans {
            let mut sbuf = vec![0u8; p.bytes() + 16];
            let mut s =
                StreamRunner::new(model, p, eca_grasp::arena::align_arena(&mut sbuf)).unwrap();
            let det = s
                .run_detect::<4>(&input, &crate::blob_common::TINY_DECODE)
                .unwrap();
            assert_eq!(
                det.maps_crc32,
                crc,
                "{arch}: keep mask {:#x} gives other maps",
                p.keep_mask()
            );
        }
    }
}

/// What the budgeted planner finds for the paper's network (the figures of the stream
/// module's docs and the README), and that the H743's 512 KiB keeps the default plan.
#[test]
fn paper_network_within_budgets() {
    use eca_grasp::stream::stream_plan_within;
    let c16 = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 16, 224, 224)).unwrap();
    for (g, budget, bytes, macs_permille, keep) in [
        (&PAPER, 524_288, 523_904, 1401, 0),
        (&PAPER, 1_310_720, 1_232_896, 1134, 0x10_0004),
        (&PAPER, 4_014_080, 4_014_080, 1000, 0x34_0006),
        (&c16, 1_310_720, 1_204_224, 1099, 0x34_0004),
    ] {
        let p = stream_plan_within(g, budget).unwrap();
        let permille = (p.executed_macs() * 1000 + p.graph_macs() / 2) / p.graph_macs();
        let c = g.spec().channels;
        println!(
            "C={c} budget {budget}: {} bytes, {permille} per mille of the MACs, keep {:#x}",
            p.bytes(),
            p.keep_mask()
        );
        assert_eq!(
            (p.bytes(), permille, p.keep_mask()),
            (bytes, macs_permille, keep),
            "C={c} budget {budget}"
        );
    }
}

/// The streamed schedule on models with int16 tensors (`stream_plan_mixed`): random mixed and
/// all-int16 blobs of the four networks at small sizes, with random keep masks, give the
/// tensor schedule's maps (`maps-crc32` over the heads' bytes) and grasps; the plan sizes
/// int16 tensors at two bytes a value, so a mixed plan is never smaller than the int8 one
/// and an all-int16 one holds at least twice the int8 plan's tensor rows.
#[test]
fn mixed_precision_plans_give_the_tensor_schedules_maps() {
    use crate::blob_common::{grasp_bits, random_blob_mixed, TINY_DECODE};
    use eca_grasp::plan::plan_mixed;
    use eca_grasp::rng::Rng;
    use eca_grasp::runner::Runner;
    use eca_grasp::stream::{stream_plan_mixed, stream_plan_mixed_within, StreamRunner};
    let mut rng = Rng::new(23);
    for (k, (arch, in_c, c, side)) in [
        (Arch::EcaGraspNet, 4, 8, 32),
        (Arch::GrConvNet3, 4, 8, 32),
        (Arch::GgCnn, 1, 8, 24),
        (Arch::GgCnn2, 1, 8, 16),
    ]
    .into_iter()
    .enumerate()
    {
        let spec = NetSpec::new(arch, in_c, c, side, side);
        for mask in [u64::MAX, rng.next_u64(), rng.next_u64(), 1] {
            let blob = random_blob_mixed(spec, 60 + k as u64, mask);
            let model = Model::from_bytes(&blob).unwrap();
            let g = model.graph();
            let wide = model.wide_mask();
            assert_ne!(wide, 0, "{arch}: a mixed model");
            let input = frame(&model, 0, 3 + k as u64);
            let mut tbuf = vec![0u8; plan_mixed(g, &model.wide_tensors()).bytes() + 16];
            let mut runner = Runner::new(model, eca_grasp::arena::align_arena(&mut tbuf)).unwrap();
            runner.input_mut().copy_from_slice(&input);
            runner.run().unwrap();
            let crc = runner.maps_crc32();
            let grasps = runner.detect::<4>(&TINY_DECODE).unwrap();
            let int8 = stream_plan(g).unwrap();
            let base = stream_plan_mixed(g, 0, wide).unwrap();
            assert_eq!(base.wide_mask(), wide);
            assert!(base.bytes() >= int8.bytes(), "{arch} {wide:#x}");
            let mut plans = vec![base];
            for keep in [rng.next_u64(), rng.next_u64()] {
                match stream_plan_mixed(g, keep, wide) {
                    Ok(p) => plans.push(p),
                    Err(e) => assert_eq!(e, eca_grasp::stream::StreamError::TooManySteps),
                }
            }
            let within = stream_plan_mixed_within(g, wide, base.bytes() * 3).unwrap();
            assert!(within.bytes() <= base.bytes() * 3);
            assert_eq!(
                stream_plan_mixed(g, within.keep_mask(), wide).unwrap(),
                within,
                "{arch}: its mask replans it"
            );
            plans.push(within);
            for p in &plans {
                let mut sbuf = vec![0u8; p.bytes() + 16];
                let mut s =
                    StreamRunner::new(model, p, eca_grasp::arena::align_arena(&mut sbuf)).unwrap();
                let det = s.run_detect::<4>(&input, &TINY_DECODE).unwrap();
                assert_eq!(
                    det.maps_crc32,
                    crc,
                    "{arch}: int16 {wide:#x}, keep {:#x} gives other maps",
                    p.keep_mask()
                );
                assert_eq!(grasp_bits(&det.grasps), grasp_bits(&grasps), "{arch}");
                // The rows a sink sees are the maps' bytes.
                let mut rows = Vec::new();
                s.run_rows(&input, |_, [q, _, _, _]| {
                    rows.extend_from_slice(q);
                    Ok::<(), eca_grasp::runner::RunError>(())
                })
                .unwrap();
                let q = runner.output(eca_grasp::graph::Head::Pos);
                assert_eq!(rows, q, "{arch}: quality rows");
            }
        }
    }
}

/// The streamed arenas of ECA-GraspNet C = 16 with every tensor int16, as the README states
/// them: 161,920 B at 112 x 112 (the firmware's all-int16 run; 92,288 B int8) and 523,904 B
/// at 224 x 224 (284,928 B int8), against 1,003,520 B and 4,014,080 B for the tensor
/// schedule. Two bytes a value double only the rows and the bottleneck, so the streamed
/// all-int16 arena is well under twice the int8 one.
#[test]
fn all_int16_streamed_arenas_are_the_stated_ones() {
    use eca_grasp::plan::plan_mixed;
    use eca_grasp::stream::stream_plan_mixed;
    for (side, int8, int16, tensors16) in [
        (112, 92_288, 161_920, 1_003_520),
        (224, 284_928, 523_904, 4_014_080),
    ] {
        let g = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 16, side, side)).unwrap();
        let all = (0..g.tensor_count()).fold(0u64, |m, t| m | 1 << t);
        assert_eq!(stream_plan(&g).unwrap().bytes(), int8, "{side}: int8");
        let p = stream_plan_mixed(&g, 0, all).unwrap();
        assert_eq!(p.bytes(), int16, "{side}: int16");
        assert_eq!(p.head_bytes(), 2);
        assert_eq!(
            plan_mixed(&g, &[true; eca_grasp::graph::MAX_TENSORS]).bytes(),
            tensors16,
            "{side}: int16 tensors"
        );
        // The executed MACs do not depend on the precision.
        assert_eq!(p.executed_macs(), stream_plan(&g).unwrap().executed_macs());
    }
}

/// A mask that makes the four output maps of two precisions has no streamed plan: the
/// decoder reads the heads alike (`StreamError::Outputs`); one precision for all four plans.
#[test]
fn heads_of_two_precisions_have_no_mixed_plan() {
    use eca_grasp::stream::{stream_plan_mixed, StreamError};
    let g = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 8, 32, 32)).unwrap();
    let heads = g.outputs();
    assert_eq!(
        stream_plan_mixed(&g, 0, 1 << heads[0]),
        Err(StreamError::Outputs)
    );
    let all_heads = heads.iter().fold(0u64, |m, &t| m | 1 << t);
    let p = stream_plan_mixed(&g, 0, all_heads).unwrap();
    assert_eq!(p.head_bytes(), 2);
}
