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
//! `#[ignore]`d (720 s for the first, 539 s for the last, in release here; CI does not run them): `cargo test
//! --release -p eca-grasp-tests --test all -- --ignored gptq_cornell:: --nocapture`.

use eca_grasp::float_ref::{FloatModel, Tensor};
use eca_grasp::graph::Graph;
use eca_grasp::kernels::Precision;
use eca_grasp_tests::{compare_int8, shared_dir};
use quantize_tool::blob_build::ConvCodes;
use quantize_tool::calibrate::{calibrate, Observer, DEFAULT_METHOD};
use quantize_tool::cornell::Prepared;
use quantize_tool::eval::load_float_model;
use quantize_tool::precision::{
    all_int16, blob_for, choose_within, measure_groups, schedule_arena_bytes, GroupErrors,
};
use quantize_tool::schedule::Schedule;

use crate::int16_cornell::{prepared, Net, NETS};

/// Calibration inputs `auto` measures each group's output error on (the CLI's bound: all 50 here).
const AUTO_INPUTS: usize = quantize_tool::precision::AUTO_INPUTS;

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
        auto: &[(1, 1, 14, 284_928, 44, 50)],
    },
    Stated {
        int8: (41, 49),
        int16: (41, 50),
        auto: &[(1, 1, 15, 284_928, 41, 50)],
    },
    Stated {
        int8: (34, 46),
        int16: (32, 49),
        auto: &[(1, 1, 3, 144_272, 32, 47), (5, 4, 7, 174_528, 32, 49)],
    },
    Stated {
        int8: (23, 48),
        int16: (23, 49),
        auto: &[
            (1, 1, 3, 332_400, 23, 47),
            (5, 4, 11, 384_000, 24, 47),
            (3, 2, 11, 384_000, 24, 47),
            (7, 4, 13, 570_000, 23, 49),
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

/// The networks `GPTQ_NET` (a part of the name; unset: all) selects, with their stated
/// figures.
fn selected<T>(stated: impl IntoIterator<Item = T>) -> impl Iterator<Item = (&'static Net, T)> {
    let only = std::env::var("GPTQ_NET").ok();
    NETS.iter()
        .zip(stated)
        .filter(move |(net, _)| only.as_deref().is_none_or(|o| net.name.contains(o)))
}

/// One network on the 50 images with the weight codes of `rounding` (`what` names it): the
/// float model, the prepared images and the calibration that carries the codes.
struct CodesStudy {
    model: FloatModel,
    prep: Vec<Prepared>,
    inputs: Vec<Tensor>,
    obs: Observer,
    what: &'static str,
}

impl CodesStudy {
    fn new(
        net: &Net,
        shared: &std::path::Path,
        what: &'static str,
        rounding: fn(&FloatModel, &[Tensor]) -> anyhow::Result<ConvCodes>,
    ) -> Self {
        let model =
            load_float_model(&net.weights_in(shared), None, net.size).expect("load the model");
        let prep = prepared(shared, net.channels, net.size);
        let inputs: Vec<_> = prep.iter().map(|p| p.input.clone()).collect();
        let t = std::time::Instant::now();
        let codes = rounding(&model, &inputs).expect("weight codes");
        eprintln!(
            "{}: {what} codes in {:.1} s",
            net.name,
            t.elapsed().as_secs_f64()
        );
        let obs = calibrate(&model, &inputs)
            .expect("calibrate")
            .with_weight_codes(codes);
        CodesStudy {
            model,
            prep,
            inputs,
            obs,
            what,
        }
    }

    fn graph(&self) -> Graph {
        *self.model.graph()
    }

    /// The blob of precisions `p` against the float model: (correct, agreeing) of 50.
    fn score(&self, net: &Net, label: &str, p: &[Precision]) -> (usize, usize) {
        let blob =
            blob_for(&self.model, &self.obs, DEFAULT_METHOD, p, "gptq_cornell").expect("blob");
        let cmp = compare_int8(&self.model, &blob, &self.prep).expect("compare with float");
        assert_eq!(cmp.float_correct, net.float_correct, "{}", net.name);
        eprintln!(
            "{} {} {label}: {}/50 correct (float {}), agreement {}/50",
            net.name, self.what, cmp.int8_correct, cmp.float_correct, cmp.agree
        );
        (cmp.int8_correct, cmp.agree)
    }

    /// `auto` within `budget` bytes of the streamed arena: its precisions, int16 tensors and
    /// arena, from `measured`.
    fn auto_within(&self, measured: &GroupErrors, budget: usize) -> (Vec<Precision>, usize, usize) {
        let (p, c) = choose_within(
            &self.model,
            &self.obs,
            DEFAULT_METHOD,
            measured,
            (Schedule::Streamed, budget),
        )
        .expect("auto");
        assert!(c.arena_bytes <= budget);
        let wide = p.iter().filter(|&&x| x == Precision::Int16).count();
        (p, wide, c.arena_bytes)
    }

    fn measure(&self) -> GroupErrors {
        measure_groups(
            &self.model,
            &self.obs,
            DEFAULT_METHOD,
            &self.inputs,
            AUTO_INPUTS,
        )
        .expect("measure")
    }
}

/// `GPTQ_NET=GG-CNN2` (a part of the name) runs one network.
#[test]
#[ignore]
fn gptq_on_cornell() {
    let Some(shared) = shared_dir("gptq_cornell") else {
        return;
    };
    for (net, stated) in selected(&STATED) {
        let st = CodesStudy::new(net, &shared, "GPTQ", quantize_tool::gptq::codes);
        let graph = st.graph();
        let int8 = st.score(net, "int8", &vec![Precision::Int8; graph.tensor_count()]);
        let int16 = st.score(net, "int16", &all_int16(&graph));
        let base = schedule_arena_bytes(Schedule::Streamed, &graph, &[]).expect("arena");
        let measured = st.measure();
        let mut auto = Vec::new();
        for (num, den) in [(1, 1), (5, 4), (3, 2), (7, 4), (2, 1)] {
            let (p, wide, arena) = st.auto_within(&measured, base * num / den);
            let label =
                format!("auto within {num}/{den} x {base} B: {wide} int16 tensors, arena {arena}");
            let (correct, agree) = st.score(net, &label, &p);
            auto.push((num, den, wide, arena, correct, agree));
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
        // Every network meets the issue's `auto` bounds at the last budget tried (up to 2 x
        // the int8 streamed arena), as the README states.
        let &(.., correct, agree) = auto.last().unwrap();
        assert!(
            agree >= AUTO_MIN_AGREE && correct >= net.float_correct,
            "{}: no budget tried meets the issue's bounds",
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
    for (net, stated) in selected(STATED_SEQUENTIAL) {
        let st = CodesStudy::new(
            net,
            &shared,
            "sequential GPTQ",
            quantize_tool::gptq::codes_sequential,
        );
        let graph = st.graph();
        let int8 = st.score(net, "int8", &vec![Precision::Int8; graph.tensor_count()]);
        let int16 = st.score(net, "int16", &all_int16(&graph));
        assert_eq!((int8, int16), stated, "{}", net.name);
    }
}

/// One setting for the four networks: GPTQ's codes and `auto` within twice the int8 streamed
/// arena (the least budget at which GG-CNN2 met the bounds in format 3): (int16
/// tensors, streamed arena, correct, agreeing) per network in the order of [`NETS`], as the
/// README states them. Every tensor int16 fits the budget on all four, and `auto` takes it;
/// each meets both of the issue's `auto` bounds.
const STATED_TWICE: [(usize, usize, usize, usize); 4] = [
    (29, 523_904, 44, 50),
    (26, 513_408, 41, 50),
    (11, 212_928, 32, 49),
    (17, 589_200, 23, 49),
];

/// `GPTQ_NET` as above.
#[test]
#[ignore]
fn gptq_auto_within_twice_the_streamed_arena() {
    let Some(shared) = shared_dir("gptq_cornell twice") else {
        return;
    };
    for (net, stated) in selected(STATED_TWICE) {
        let st = CodesStudy::new(net, &shared, "GPTQ", quantize_tool::gptq::codes);
        let graph = st.graph();
        let base = schedule_arena_bytes(Schedule::Streamed, &graph, &[]).expect("arena");
        let (p, wide, arena) = st.auto_within(&st.measure(), 2 * base);
        let label = format!("auto within 2 x {base} B: {wide} int16 tensors, arena {arena}");
        let (correct, agree) = st.score(net, &label, &p);
        assert_eq!((wide, arena, correct, agree), stated, "{}", net.name);
        assert_eq!(p, all_int16(&graph), "{}", net.name);
        assert!(
            agree >= AUTO_MIN_AGREE && correct >= net.float_correct,
            "{}: misses the issue's bounds at twice the arena",
            net.name
        );
    }
}
