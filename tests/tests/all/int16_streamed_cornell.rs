//! `quantize --precision auto --arena-schedule streamed` (issue 23's budget: the all-int8
//! smallest streamed arena), `quantize`'s default precision (`cli::tests::
//! precision_defaults_to_auto_within_the_streamed_arena` pins that default), on the 50 real
//! Cornell images of `../shared/cornell`, scored
//! against the float reference as `int16_cornell` does (calibrated on the 50 images, the
//! default MSE method for the int8 tensors, `auto` measuring on all 50). Each network is
//! checked at the budget and, where that misses the bounds (top-1 agreement
//! of at least 0.98 and the float model's accuracy), at the smallest budget tried that meets
//! them (1.25, 1.5, 1.75 or 2 times the int8 streamed arena; all four meet them within the
//! issue's budget now).
//! Every figure is the README's.
//!
//! `#[ignore]`d (minutes). CI runs both tests in its heavy step;
//! `cargo test --release -p eca-grasp-tests --test all -- --ignored int16_streamed_cornell::
//! --nocapture` runs all four networks.

use eca_grasp_tests::{compare_int8, shared_dir, workspace_root};
use quantize_tool::calibrate::{calibrate, DEFAULT_METHOD};
use quantize_tool::cornell;
use quantize_tool::eval::load_float_model;
use quantize_tool::precision::{blob_for, choose_within, measure_groups, schedule_arena_bytes};
use quantize_tool::schedule::Schedule;

/// One budget's stated figures.
struct AtBudget {
    /// The budget, as `num / den` of the all-int8 streamed arena.
    ratio: (usize, usize),
    /// The chosen blob's streamed arena.
    arena: usize,
    /// Its int16 tensors.
    int16: usize,
    /// Correct images of 50 (rectangle metric, top-1 grasp).
    correct: usize,
    /// Images of 50 whose top-1 grasp agrees with the float model's.
    agree: usize,
}

/// One network's stated figures.
struct Net {
    name: &'static str,
    weights: &'static str,
    shared: bool,
    channels: usize,
    size: usize,
    float_correct: usize,
    /// The all-int8 streamed arena (the budget).
    int8_arena: usize,
    budgets: &'static [AtBudget],
}

const ECA_GRASPNET: Net = Net {
    name: "ECA-GraspNet C=16",
    weights: "models/eca-graspnet-c16.safetensors",
    shared: false,
    channels: 4,
    size: 224,
    float_correct: 43,
    int8_arena: 284_928,
    // Meets the bounds within the budget, `auto` measuring on all 50 images (on the
    // first 8, at 6ee0fdd: 12 of 29 tensors, 48/50; only 2 x met the bounds).
    budgets: &[AtBudget {
        ratio: (1, 1),
        arena: 284_928,
        int16: 17,
        correct: 44,
        agree: 49,
    }],
};

const OTHERS: [Net; 3] = [
    Net {
        name: "GR-ConvNet3",
        weights: "models/grconvnet3_cornell_rgbd_ch16.safetensors",
        shared: true,
        channels: 4,
        size: 224,
        float_correct: 41,
        int8_arena: 284_928,
        // Meets the bounds within the budget, `auto` measuring on all 50 images (on
        // the first 8: 5 of 26 tensors, 47/50; only 2 x, every tensor int16, met them).
        budgets: &[AtBudget {
            ratio: (1, 1),
            arena: 284_928,
            int16: 13,
            correct: 41,
            agree: 50,
        }],
    },
    Net {
        name: "GG-CNN",
        weights: "models/ggcnn_cornell_depth.safetensors",
        shared: true,
        channels: 1,
        size: 300,
        float_correct: 32,
        int8_arena: 144_272,
        budgets: &[AtBudget {
            ratio: (1, 1),
            arena: 144_272,
            int16: 3,
            correct: 32,
            agree: 49,
        }],
    },
    Net {
        name: "GG-CNN2",
        weights: "models/ggcnn2_cornell_depth.safetensors",
        shared: true,
        channels: 1,
        size: 300,
        float_correct: 22,
        int8_arena: 332_400,
        // Meets the bounds within the budget in format 4 (no budget did in format 3).
        budgets: &[AtBudget {
            ratio: (1, 1),
            arena: 332_400,
            int16: 4,
            correct: 22,
            agree: 49,
        }],
    },
];

/// The bound for `auto`: at least 0.98 (49 of 50).
const AUTO_MIN_AGREE: usize = 49;
/// Calibration inputs `auto` measures each group's output error on (the CLI's bound: all 50 here).
const AUTO_INPUTS: usize = quantize_tool::precision::AUTO_INPUTS;

fn check(net: &Net) {
    let Some(shared) = shared_dir("int16_streamed_cornell") else {
        return;
    };
    let weights = if net.shared {
        shared.join(net.weights)
    } else {
        workspace_root().join(net.weights)
    };
    let model = load_float_model(&weights, None, net.size).expect("load the model");
    let graph = *model.graph();
    let samples = cornell::discover(&shared.join("cornell")).expect("discover Cornell samples");
    assert_eq!(samples.len(), 50, "../shared/cornell holds the 50 images");
    let prep: Vec<_> = samples
        .iter()
        .map(|s| cornell::load_input(s, net.channels, net.size).expect("load a Cornell sample"))
        .collect();
    let inputs: Vec<_> = prep.iter().map(|p| p.input.clone()).collect();
    let obs = calibrate(&model, &inputs).expect("calibrate");
    let base = schedule_arena_bytes(Schedule::Streamed, &graph, &[]).unwrap();
    assert_eq!(
        base, net.int8_arena,
        "{}: the int8 streamed arena",
        net.name
    );
    let measured =
        measure_groups(&model, &obs, DEFAULT_METHOD, &inputs, AUTO_INPUTS).expect("measure");
    for (k, b) in net.budgets.iter().enumerate() {
        let budget = base * b.ratio.0 / b.ratio.1;
        let (p, c) = choose_within(
            &model,
            &obs,
            DEFAULT_METHOD,
            &measured,
            (Schedule::Streamed, budget),
        )
        .expect("auto");
        let blob =
            blob_for(&model, &obs, DEFAULT_METHOD, &p, "int16_streamed_cornell").expect("quantize");
        let cmp = compare_int8(&model, &blob, &prep).expect("compare with float");
        let int16 = p
            .iter()
            .filter(|&&p| p == eca_grasp::kernels::Precision::Int16)
            .count();
        eprintln!(
            "{} within {budget} B ({}/{} of the int8 streamed arena): arena {}, {int16} of {} tensors int16, correct {}/50 (float {}), agree {}/50",
            net.name,
            b.ratio.0,
            b.ratio.1,
            c.arena_bytes,
            graph.tensor_count(),
            cmp.int8_correct,
            cmp.float_correct,
            cmp.agree
        );
        assert!(c.arena_bytes <= budget);
        assert_eq!(cmp.float_correct, net.float_correct, "{}", net.name);
        assert_eq!(
            (c.arena_bytes, int16, cmp.int8_correct, cmp.agree),
            (b.arena, b.int16, b.correct, b.agree),
            "{} within {}/{}: the figures differ from the README's",
            net.name,
            b.ratio.0,
            b.ratio.1
        );
        let meets = cmp.agree >= AUTO_MIN_AGREE && cmp.int8_correct >= net.float_correct;
        // The last budget listed is the first that meets the bounds.
        if k + 1 < net.budgets.len() {
            assert!(
                !meets,
                "{}: a smaller budget already meets the bounds",
                net.name
            );
        } else {
            assert!(meets, "{}: no budget listed meets the bounds", net.name);
        }
    }
}

#[test]
#[ignore]
fn eca_graspnet_within_the_streamed_arena() {
    check(&ECA_GRASPNET);
}

#[test]
#[ignore]
fn other_networks_within_the_streamed_arena() {
    for net in &OTHERS {
        check(net);
    }
}
