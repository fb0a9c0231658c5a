//! `quantize --weight-rounding gptq` (GPTQ's int8 weight codes on the blob's grid, chosen on
//! the calibration images) on the 50 real Cornell images of `../shared/cornell`: the four
//! networks calibrated on the 50 images as `int16_cornell` does, int8, int16 and `auto`
//! within the int8 streamed arena (issue 23's budget, then larger ones until its bounds
//! hold), scored against the float reference. Every figure is the README's.
//!
//! Then sequential GPTQ's codes (`--weight-rounding gptq-sequential`), int8 and int16, and
//! one setting for the four networks: GPTQ with `auto` within twice the int8 streamed arena
//! (`--arena-budget 2x`).
//!
//! `#[ignore]`d (992 s for the first, 468 s for the last, in release here; CI does not run them): `cargo test
//! --release -p eca-grasp-tests --test all -- --ignored gptq_cornell:: --nocapture`.

use eca_grasp::kernels::Precision;
use eca_grasp_tests::{compare_int8, shared_dir};
use quantize_tool::calibrate::{calibrate, DEFAULT_METHOD};
use quantize_tool::eval::load_float_model;
use quantize_tool::precision::{
    all_int16, blob_for, choose_within, measure_groups, schedule_arena_bytes,
};
use quantize_tool::schedule::Schedule;

use crate::int16_cornell::{prepared, NETS};

/// Calibration inputs `auto` measures each group's output error on (the CLI's figure).
const AUTO_INPUTS: usize = 8;

/// One `auto` budget's figures: the budget as `num / den` of the all-int8 streamed arena, the
/// int16 tensors chosen, their streamed arena, correct and agreeing images of 50.
type AtBudget = (usize, usize, usize, usize, usize, usize);

/// One network's figures with GPTQ's codes, as the README states them: (correct, agreeing)
/// of int8 and of int16, and `auto` at each budget tried, the first, then larger ones
/// until both of the bounds hold.
struct Stated {
    int8: (usize, usize),
    int16: (usize, usize),
    auto: &'static [AtBudget],
}

/// In the order of [`NETS`].
const STATED: [Stated; 4] = [
    Stated {
        int8: (42, 49),
        int16: (44, 50),
        auto: &[(1, 1, 11, 284_928, 44, 50)],
    },
    Stated {
        int8: (41, 49),
        int16: (41, 50),
        auto: &[(1, 1, 9, 284_928, 41, 49)],
    },
    Stated {
        int8: (34, 46),
        int16: (32, 49),
        auto: &[(1, 1, 3, 144_272, 32, 47), (5, 4, 6, 169_536, 32, 49)],
    },
    Stated {
        int8: (23, 48),
        int16: (23, 49),
        auto: &[
            (1, 1, 3, 332_400, 23, 47),
            (5, 4, 12, 408_000, 23, 48),
            (3, 2, 12, 408_000, 23, 48),
            (7, 4, 12, 408_000, 23, 48),
            (2, 1, 14, 588_000, 23, 49),
        ],
    },
];

/// With sequential GPTQ's codes (`--weight-rounding gptq-sequential`), in the order of
/// [`NETS`]: (correct, agreeing) of int8 and of int16, as the README states them.
const STATED_SEQUENTIAL: [((usize, usize), (usize, usize)); 4] = [
    ((44, 49), (44, 50)),
    ((41, 49), (41, 50)),
    ((34, 46), (32, 49)),
    ((24, 48), (23, 49)),
];

/// The bound for `auto`: at least 0.98 (49 of 50) and the float model's accuracy.
const AUTO_MIN_AGREE: usize = 49;

/// `GPTQ_NET=GG-CNN2` (a part of the name) runs one network.
#[test]
#[ignore]
fn gptq_on_cornell() {
    let Some(shared) = shared_dir("gptq_cornell") else {
        return;
    };
    let only = std::env::var("GPTQ_NET").ok();
    for (net, stated) in NETS.iter().zip(&STATED) {
        if only.as_deref().is_some_and(|o| !net.name.contains(o)) {
            continue;
        }
        let weights = net.weights_in(&shared);
        let model = load_float_model(&weights, None, net.size).expect("load the model");
        let graph = *model.graph();
        let prep = prepared(&shared, net.channels, net.size);
        let inputs: Vec<_> = prep.iter().map(|p| p.input.clone()).collect();
        let t = std::time::Instant::now();
        let codes = quantize_tool::gptq::codes(&model, &inputs).expect("gptq");
        eprintln!(
            "{}: GPTQ codes in {:.1} s",
            net.name,
            t.elapsed().as_secs_f64()
        );
        let obs = calibrate(&model, &inputs)
            .expect("calibrate")
            .with_weight_codes(codes);
        let run = |what: &str, p: &[Precision]| {
            let blob = blob_for(&model, &obs, DEFAULT_METHOD, p, "gptq_cornell").expect("blob");
            let cmp = compare_int8(&model, &blob, &prep).expect("compare with float");
            assert_eq!(cmp.float_correct, net.float_correct, "{}", net.name);
            eprintln!(
                "{} GPTQ {what}: {}/50 correct (float {}), agreement {}/50",
                net.name, cmp.int8_correct, cmp.float_correct, cmp.agree
            );
            (cmp.int8_correct, cmp.agree)
        };
        let int8 = run("int8", &vec![Precision::Int8; graph.tensor_count()]);
        let int16 = run("int16", &all_int16(&graph));
        let base = schedule_arena_bytes(Schedule::Streamed, &graph, &[]).expect("arena");
        let measured =
            measure_groups(&model, &obs, DEFAULT_METHOD, &inputs, AUTO_INPUTS).expect("measure");
        let mut auto = Vec::new();
        for (num, den) in [(1, 1), (5, 4), (3, 2), (7, 4), (2, 1)] {
            let budget = base * num / den;
            let (p, c) = choose_within(
                &model,
                &obs,
                DEFAULT_METHOD,
                &measured,
                (Schedule::Streamed, budget),
            )
            .expect("auto");
            assert!(c.arena_bytes <= budget);
            let wide = p.iter().filter(|&&x| x == Precision::Int16).count();
            let (correct, agree) = run(
                &format!(
                    "auto within {num}/{den} x {base} B: {wide} int16 tensors, arena {}",
                    c.arena_bytes
                ),
                &p,
            );
            auto.push((num, den, wide, c.arena_bytes, correct, agree));
            if agree >= AUTO_MIN_AGREE && correct >= net.float_correct {
                break;
            }
        }
        assert_eq!(
            (int8, int16, &auto[..]),
            (stated.int8, stated.int16, stated.auto),
            "{}: the figures differ from the README's",
            net.name
        );
        // Every network meets the issue's `auto` bounds at the last budget tried.
        let &(.., correct, agree) = auto.last().unwrap();
        assert!(
            agree >= AUTO_MIN_AGREE && correct >= net.float_correct,
            "{}",
            net.name
        );
    }
}

/// Sequential GPTQ's codes on the four networks, int8 and int16 (`auto` not tried): the
/// README's figures. `GPTQ_NET` as above.
#[test]
#[ignore]
fn sequential_gptq_on_cornell() {
    let Some(shared) = shared_dir("gptq_cornell sequential") else {
        return;
    };
    let only = std::env::var("GPTQ_NET").ok();
    for (net, stated) in NETS.iter().zip(STATED_SEQUENTIAL) {
        if only.as_deref().is_some_and(|o| !net.name.contains(o)) {
            continue;
        }
        let weights = net.weights_in(&shared);
        let model = load_float_model(&weights, None, net.size).expect("load the model");
        let graph = *model.graph();
        let prep = prepared(&shared, net.channels, net.size);
        let inputs: Vec<_> = prep.iter().map(|p| p.input.clone()).collect();
        let t = std::time::Instant::now();
        let codes = quantize_tool::gptq::codes_sequential(&model, &inputs).expect("gptq");
        eprintln!(
            "{}: sequential GPTQ codes in {:.1} s",
            net.name,
            t.elapsed().as_secs_f64()
        );
        let obs = calibrate(&model, &inputs)
            .expect("calibrate")
            .with_weight_codes(codes);
        let run = |what: &str, p: &[Precision]| {
            let blob = blob_for(&model, &obs, DEFAULT_METHOD, p, "gptq_cornell").expect("blob");
            let cmp = compare_int8(&model, &blob, &prep).expect("compare with float");
            assert_eq!(cmp.float_correct, net.float_correct, "{}", net.name);
            eprintln!(
                "{} sequential GPTQ {what}: {}/50 correct (float {}), agreement {}/50",
                net.name, cmp.int8_correct, cmp.float_correct, cmp.agree
            );
            (cmp.int8_correct, cmp.agree)
        };
        let int8 = run("int8", &vec![Precision::Int8; graph.tensor_count()]);
        let int16 = run("int16", &all_int16(&graph));
        assert_eq!((int8, int16), stated, "{}", net.name);
    }
}

/// One setting for the four networks: GPTQ's codes and `auto` within twice the int8 streamed
/// arena (the least budget at which GG-CNN2 meets the bounds, above): (int16
/// tensors, streamed arena, correct, agreeing) per network in the order of [`NETS`], as the
/// README states them, and each meets both of the issue's `auto` bounds.
const STATED_TWICE: [(usize, usize, usize, usize); 4] = [
    (17, 436_992, 44, 50),
    (14, 408_160, 41, 49),
    (10, 207_936, 32, 49),
    (14, 588_000, 23, 49),
];

/// `GPTQ_NET` as above.
#[test]
#[ignore]
fn gptq_auto_within_twice_the_streamed_arena() {
    let Some(shared) = shared_dir("gptq_cornell twice") else {
        return;
    };
    let only = std::env::var("GPTQ_NET").ok();
    let mut all_meet = true;
    for (net, stated) in NETS.iter().zip(STATED_TWICE) {
        if only.as_deref().is_some_and(|o| !net.name.contains(o)) {
            continue;
        }
        let weights = net.weights_in(&shared);
        let model = load_float_model(&weights, None, net.size).expect("load the model");
        let graph = *model.graph();
        let prep = prepared(&shared, net.channels, net.size);
        let inputs: Vec<_> = prep.iter().map(|p| p.input.clone()).collect();
        let codes = quantize_tool::gptq::codes(&model, &inputs).expect("gptq");
        let obs = calibrate(&model, &inputs)
            .expect("calibrate")
            .with_weight_codes(codes);
        let base = schedule_arena_bytes(Schedule::Streamed, &graph, &[]).expect("arena");
        let measured =
            measure_groups(&model, &obs, DEFAULT_METHOD, &inputs, AUTO_INPUTS).expect("measure");
        let (p, c) = choose_within(
            &model,
            &obs,
            DEFAULT_METHOD,
            &measured,
            (Schedule::Streamed, 2 * base),
        )
        .expect("auto");
        assert!(c.arena_bytes <= 2 * base);
        let wide = p.iter().filter(|&&x| x == Precision::Int16).count();
        let blob = blob_for(&model, &obs, DEFAULT_METHOD, &p, "gptq_cornell").expect("blob");
        let cmp = compare_int8(&model, &blob, &prep).expect("compare with float");
        assert_eq!(cmp.float_correct, net.float_correct, "{}", net.name);
        eprintln!(
            "{} GPTQ auto within 2 x {base} B: {wide} int16 tensors, arena {}: {}/50 correct (float {}), agreement {}/50",
            net.name, c.arena_bytes, cmp.int8_correct, cmp.float_correct, cmp.agree
        );
        all_meet &= cmp.agree >= AUTO_MIN_AGREE && cmp.int8_correct >= net.float_correct;
        assert_eq!(
            (wide, c.arena_bytes, cmp.int8_correct, cmp.agree),
            stated,
            "{}",
            net.name
        );
    }
    assert!(
        all_meet,
        "a network misses the issue's bounds at twice the arena"
    );
}
