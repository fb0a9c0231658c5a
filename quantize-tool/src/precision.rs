//! Per-tensor activation precision (`quantize --precision int8|int16|auto`): which tensors are
//! int16 (TFLite's 16x8 scheme), their quantization, and the greedy choice of `auto`.
//!
//! Some tensors must share a precision ([`groups`]): an ECA, pooling or upsampling output has
//! its input's, and the four heads one precision (the decoder reads them alike). `auto`
//! promotes whole groups; the input frame is one of them (an int16 frame is quantized on the
//! host from the pre-processed floats; the board pre-processes to int8).
//!
//! # `auto`
//!
//! Every group is tried alone: the blob with only that group int16 runs on the calibration
//! inputs (the first [`AUTO_INPUTS`] of them), and its *output error* (the mean over the four
//! heads of the squared error of the dequantized map against the float map, over the float
//! map's mean square) is compared with the all-int8 blob's. Groups are then promoted in order
//! of the error each removes per arena byte it adds, while the arena of the budget's schedule
//! stays within the budget: the tensor schedule's ([`plan_mixed`]) or the smallest streamed
//! plan's ([`stream_plan_mixed`]), both counting int16 tensors at two bytes a value. Where every tensor int16 fits the budget too,
//! that blob is measured as well and taken when its output error is the lower: the greedy
//! pass skips a group whose promotion alone removes no error, though with the others int16
//! it may (measured on 8 of the 50 Cornell images, GR-ConvNet3's greedy pass within twice its
//! int8 streamed arena stopped at 10 of 26 tensors, and only every tensor int16 agreed with
//! the float model on the 50), so a budget that admits every tensor int16 never gets a worse
//! measured error.
//!
//! The measurements run one blob per thread ([`rayon`]); each error is summed in the inputs'
//! order, so the choice does not depend on the threads.

use anyhow::{bail, Result};
use eca_grasp::float_ref::{FloatModel, Tensor};
use eca_grasp::graph::{Graph, Head, Op, MAX_TENSORS};
use eca_grasp::kernels::Precision;
use eca_grasp::plan::{plan, plan_mixed};
use eca_grasp::quant::QuantParams;
use serde::Serialize;

use crate::blob_build::build_blob_mixed;
use crate::calibrate::{Method, Observer};
use crate::engine::Int8Engine;
use crate::naming::tensor_name;
use crate::schedule::Schedule;
use eca_grasp::stream::stream_plan_mixed;
use rayon::prelude::*;

/// The most calibration inputs `auto` measures on (the first ones; all of a smaller set).
///
/// Each input runs once per precision group, so this bounds `auto`'s time on large
/// calibration sets. On the 50 Cornell images, measuring on all of them rather than the first
/// 8 turns GR-ConvNet3's choice within its int8 streamed arena from 47 agreeing images into 50
/// (README, "Int16").
pub const AUTO_INPUTS: usize = 64;

/// `--precision`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PrecisionMode {
    /// Every tensor int8 (the library's default; the CLI's is [`PrecisionMode::Auto`]).
    #[default]
    Int8,
    /// Every tensor int16, the input frame included.
    Int16,
    /// Greedy promotion under an arena budget (module docs).
    Auto,
}

impl PrecisionMode {
    /// `int8`, `int16` or `auto`.
    pub fn name(self) -> &'static str {
        match self {
            PrecisionMode::Int8 => "int8",
            PrecisionMode::Int16 => "int16",
            PrecisionMode::Auto => "auto",
        }
    }
}

impl std::fmt::Display for PrecisionMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The group of every tensor (a representative tensor id): tensors of one group must share a
/// precision.
pub fn groups(graph: &Graph) -> Vec<usize> {
    let n = graph.tensor_count();
    let mut parent: Vec<usize> = (0..n).collect();
    fn root(p: &mut [usize], mut t: usize) -> usize {
        while p[t] != t {
            p[t] = p[p[t]];
            t = p[t];
        }
        t
    }
    let join = |p: &mut Vec<usize>, a: usize, b: usize| {
        let (ra, rb) = (root(p, a), root(p, b));
        if ra != rb {
            p[ra.max(rb)] = ra.min(rb);
        }
    };
    for (i, node) in graph.nodes().iter().enumerate() {
        if matches!(
            node.op,
            Op::Eca { .. } | Op::MaxPool { .. } | Op::Upsample { .. }
        ) {
            join(&mut parent, node.inputs[0], i + 1);
        }
    }
    let heads = graph.outputs();
    for &h in &heads[1..] {
        join(&mut parent, heads[0], h);
    }
    (0..n).map(|t| root(&mut parent, t)).collect()
}

/// Every tensor int16, the input frame included.
pub fn all_int16(graph: &Graph) -> Vec<Precision> {
    vec![Precision::Int16; graph.tensor_count()]
}

/// The quantization of every tensor for `precisions`: int8 tensors from `method`, int16 ones
/// symmetric over the observed min / max (16 bits need no clipping); a pooling or upsampling
/// output takes its input's.
pub fn qparams_for(
    obs: &Observer,
    graph: &Graph,
    method: Method,
    precisions: &[Precision],
) -> Vec<QuantParams> {
    let mut qp: Vec<QuantParams> = (0..graph.tensor_count())
        .map(|t| match precisions.get(t) {
            Some(Precision::Int16) => {
                let (lo, hi) = obs.min_max(t);
                QuantParams::symmetric_int16(lo, hi)
            }
            _ => obs.qparams(t, method),
        })
        .collect();
    for (i, n) in graph.nodes().iter().enumerate() {
        if matches!(n.op, Op::MaxPool { .. } | Op::Upsample { .. }) {
            qp[i + 1] = qp[n.inputs[0]];
        }
    }
    qp
}

/// The int16 tensors of `precisions` as a mask (bit `t`: tensor `t`).
pub fn wide_mask(precisions: &[Precision]) -> u64 {
    precisions
        .iter()
        .enumerate()
        .take(64)
        .filter(|(_, p)| **p == Precision::Int16)
        .fold(0, |m, (t, _)| m | 1u64 << t)
}

/// The arena of `schedule` for `precisions` (empty: all int8): the tensor schedule's
/// ([`arena_bytes`]) or the smallest streamed plan's ([`stream_plan_mixed`]; a graph without
/// one is an error).
pub fn schedule_arena_bytes(
    schedule: Schedule,
    graph: &Graph,
    precisions: &[Precision],
) -> Result<usize> {
    match schedule {
        Schedule::Tensors => Ok(arena_bytes(graph, precisions)),
        Schedule::Streamed => Ok(stream_plan_mixed(graph, 0, wide_mask(precisions))
            .map_err(|e| anyhow::anyhow!("no streamed plan for this graph: {e}"))?
            .bytes()),
    }
}

/// The tensor schedule's arena for `precisions` (empty: all int8).
pub fn arena_bytes(graph: &Graph, precisions: &[Precision]) -> usize {
    if !precisions.contains(&Precision::Int16) {
        return plan(graph).bytes();
    }
    let mut wide = [false; MAX_TENSORS];
    for (w, p) in wide.iter_mut().zip(precisions) {
        *w = *p == Precision::Int16;
    }
    plan_mixed(graph, &wide).bytes()
}

/// The blob of `model` for `precisions` (calibration `obs`, with its weight codes if it
/// carries any, [`Observer::weight_codes`]; `method`).
pub fn blob_for(
    model: &FloatModel,
    obs: &Observer,
    method: Method,
    precisions: &[Precision],
    metadata: &str,
) -> Result<Vec<u8>> {
    let qp = qparams_for(obs, model.graph(), method, precisions);
    build_blob_mixed(model, &qp, precisions, obs.weight_codes(), metadata)
}

/// The output error of `blob` on `inputs` against `floats` (their float head maps, CHW):
/// the mean over heads of `sum (q - f)^2 / sum f^2`.
pub fn output_error(blob: &[u8], inputs: &[Tensor], floats: &[[Vec<f32>; 4]]) -> Result<f64> {
    let mut engine = Int8Engine::new(blob)?;
    let graph = *engine.model().graph();
    let outs = graph.outputs();
    let (mut noise, mut signal) = ([0f64; 4], [0f64; 4]);
    for (input, f) in inputs.iter().zip(floats) {
        let frame = engine.run(input, |_, _| {})?;
        for h in Head::ALL {
            let q = engine.quant(outs[h as usize]);
            let vals = frame.values(h);
            for (v, &fv) in vals.iter().zip(&f[h as usize]) {
                let d = q.scale as f64 * (*v - q.zero_point) as f64 - fv as f64;
                noise[h as usize] += d * d;
                signal[h as usize] += fv as f64 * fv as f64;
            }
        }
    }
    Ok((0..4)
        .map(|h| noise[h] / signal[h].max(f64::MIN_POSITIVE))
        .sum::<f64>()
        / 4.0)
}

/// One group `auto` promoted, for the report (or, last, every tensor the greedy pass left
/// int8, where `auto` took every tensor int16).
#[derive(Clone, Debug, Serialize)]
pub struct Promotion {
    /// The group's tensors, by name.
    pub tensors: Vec<String>,
    /// Output error with only this group int16 (every tensor, for the last promotion of
    /// every tensor int16), against the all-int8 error.
    pub output_error: f64,
    /// Arena bytes the promotion added (the budget's schedule), in the order promoted.
    pub arena_cost: usize,
}

/// What `auto` chose.
#[derive(Clone, Debug, Serialize)]
pub struct AutoChoice {
    /// The arena budget.
    pub budget: usize,
    /// The schedule whose arena the budget bounds (`--arena-schedule`).
    pub schedule: Schedule,
    /// The calibration inputs every output error was measured on ([`AUTO_INPUTS`] at most).
    pub inputs: usize,
    /// The all-int8 output error.
    pub int8_output_error: f64,
    /// The promoted groups, in order.
    pub promoted: Vec<Promotion>,
    /// The output error with every tensor int16, where that fits the budget and the greedy
    /// pass stopped short of it (measured, and chosen when lower than the greedy pass's).
    pub all_int16_output_error: Option<f64>,
    /// The chosen precisions' output error.
    pub output_error: f64,
    /// Its arena.
    pub arena_bytes: usize,
}

/// What `auto` measures once per model, whatever the budget: the all-int8 blob's output
/// error and each precision group's alone ([`measure_groups`]); [`choose_within`] then picks
/// the groups for one budget.
#[derive(Clone, Debug)]
pub struct GroupErrors {
    /// The all-int8 output error.
    pub int8: f64,
    /// Per group (its representative tensor, [`groups`]): the output error with only that
    /// group int16.
    pub alone: Vec<(usize, f64)>,
    /// The float head maps of the measured inputs, for the final blob's error.
    floats: Vec<[Vec<f32>; 4]>,
    /// The measured inputs.
    inputs: Vec<Tensor>,
}

/// `auto`'s measurements (module docs) on `inputs` (at most `max_inputs` of them): the
/// blob of every group alone, run on each input against the float model.
pub fn measure_groups(
    model: &FloatModel,
    obs: &Observer,
    method: Method,
    inputs: &[Tensor],
    max_inputs: usize,
) -> Result<GroupErrors> {
    let graph = *model.graph();
    let n = graph.tensor_count();
    let inputs = &inputs[..inputs.len().min(max_inputs.max(1))];
    let outs = graph.outputs();
    let floats: Vec<[Vec<f32>; 4]> = inputs
        .par_iter()
        .map(|x| {
            let all = model.forward_all(x)?;
            Ok(Head::ALL.map(|h| all[outs[h as usize]].data.clone()))
        })
        .collect::<Result<_>>()?;
    let g = groups(&graph);
    let mut roots: Vec<usize> = g.clone();
    roots.sort_unstable();
    roots.dedup();
    // The all-int8 blob (`None`) and each group alone, one blob per task: each error is summed
    // in the inputs' order, so the figures do not depend on the threads.
    let candidates: Vec<Option<usize>> = std::iter::once(None)
        .chain(roots.iter().map(|&r| Some(r)))
        .collect();
    let errors: Vec<f64> = candidates
        .par_iter()
        .map(|c| {
            let p = match c {
                None => vec![Precision::Int8; n],
                Some(r) => promote(&g, &[*r]),
            };
            output_error(&blob_for(model, obs, method, &p, "")?, inputs, &floats)
        })
        .collect::<Result<_>>()?;
    Ok(GroupErrors {
        int8: errors[0],
        alone: roots
            .iter()
            .copied()
            .zip(errors[1..].iter().copied())
            .collect(),
        floats,
        inputs: inputs.to_vec(),
    })
}

/// Every tensor of the groups `set` (representatives) int16, the others int8.
fn promote(g: &[usize], set: &[usize]) -> Vec<Precision> {
    g.iter()
        .map(|r| {
            if set.contains(r) {
                Precision::Int16
            } else {
                Precision::Int8
            }
        })
        .collect()
}

/// `auto`: the precisions of the greedy promotion under `budget` arena bytes of `schedule`,
/// or every tensor int16 where that fits and removes more error ([`choose_within`], module
/// docs), measured on `inputs` (at most `max_inputs` of them).
pub fn choose_auto(
    model: &FloatModel,
    obs: &Observer,
    method: Method,
    inputs: &[Tensor],
    (schedule, budget): (Schedule, usize),
    max_inputs: usize,
) -> Result<(Vec<Precision>, AutoChoice)> {
    let graph = *model.graph();
    // The budget is checked before the (long) measurements.
    let base_bytes = schedule_arena_bytes(schedule, &graph, &[])?;
    check_budget(schedule, budget, base_bytes)?;
    let measured = measure_groups(model, obs, method, inputs, max_inputs)?;
    choose_within(model, obs, method, &measured, (schedule, budget))
}

fn check_budget(schedule: Schedule, budget: usize, base_bytes: usize) -> Result<()> {
    if budget < base_bytes {
        bail!(
            "--arena-budget {budget} is below the all-int8 arena of {base_bytes} bytes ({schedule} schedule)"
        );
    }
    Ok(())
}

/// The greedy pass of [`choose_within`] alone (every tensor int16 not tried), from
/// measurements already taken ([`measure_groups`]): groups in order of the output error each
/// removes alone per arena byte it adds (a free promotion first), each kept if the arena of
/// `schedule` stays within `budget`; groups that remove no error are left int8.
pub fn greedy_within(
    model: &FloatModel,
    obs: &Observer,
    method: Method,
    measured: &GroupErrors,
    (schedule, budget): (Schedule, usize),
) -> Result<(Vec<Precision>, AutoChoice)> {
    let graph = *model.graph();
    let n = graph.tensor_count();
    let arena = |p: &[Precision]| schedule_arena_bytes(schedule, &graph, p);
    let base_bytes = arena(&[])?;
    check_budget(schedule, budget, base_bytes)?;
    let g = groups(&graph);
    let e0 = measured.int8;
    let mut tried = Vec::new();
    for &(r, e) in &measured.alone {
        let cost = arena(&promote(&g, &[r]))?.saturating_sub(base_bytes);
        tried.push((r, e, cost));
    }
    // Most error removed per byte first (a free promotion first of all).
    tried.sort_by(|a, b| {
        let gain = |x: &(usize, f64, usize)| (e0 - x.1) / (x.2 as f64 + 1.0);
        gain(b).total_cmp(&gain(a)).then(a.0.cmp(&b.0))
    });
    let mut chosen: Vec<usize> = Vec::new();
    let mut promoted = Vec::new();
    let mut bytes = base_bytes;
    for &(r, e, _) in &tried {
        if e >= e0 {
            continue;
        }
        let mut next = chosen.clone();
        next.push(r);
        let b = arena(&promote(&g, &next))?;
        if b <= budget {
            promoted.push(Promotion {
                tensors: (0..n)
                    .filter(|&t| g[t] == r)
                    .map(|t| tensor_name(&graph, t))
                    .collect(),
                output_error: e,
                arena_cost: b.saturating_sub(bytes),
            });
            chosen = next;
            bytes = b;
        }
    }
    let precisions = promote(&g, &chosen);
    let error = measure(model, obs, method, measured, &precisions)?;
    Ok((
        precisions,
        AutoChoice {
            budget,
            schedule,
            inputs: measured.inputs.len(),
            int8_output_error: e0,
            promoted,
            all_int16_output_error: None,
            output_error: error,
            arena_bytes: bytes,
        },
    ))
}

/// The output error of the blob for `precisions` on `measured`'s inputs.
fn measure(
    model: &FloatModel,
    obs: &Observer,
    method: Method,
    measured: &GroupErrors,
    precisions: &[Precision],
) -> Result<f64> {
    output_error(
        &blob_for(model, obs, method, precisions, "")?,
        &measured.inputs,
        &measured.floats,
    )
}

/// The choice of [`choose_auto`] under `budget` arena bytes of `schedule`, from measurements
/// already taken ([`measure_groups`]): the greedy pass ([`greedy_within`]), then every tensor
/// int16 where that fits the budget and its measured output error is lower than the greedy
/// choice's and the all-int8 one's (module docs).
pub fn choose_within(
    model: &FloatModel,
    obs: &Observer,
    method: Method,
    measured: &GroupErrors,
    (schedule, budget): (Schedule, usize),
) -> Result<(Vec<Precision>, AutoChoice)> {
    let (precisions, mut choice) = greedy_within(model, obs, method, measured, (schedule, budget))?;
    let graph = *model.graph();
    let all = all_int16(&graph);
    if precisions == all {
        return Ok((precisions, choice));
    }
    let all_bytes = schedule_arena_bytes(schedule, &graph, &all)?;
    if all_bytes > budget {
        return Ok((precisions, choice));
    }
    let e = measure(model, obs, method, measured, &all)?;
    choice.all_int16_output_error = Some(e);
    if e >= choice.output_error || e >= choice.int8_output_error {
        return Ok((precisions, choice));
    }
    // The tensors the greedy pass left int8, promoted at once.
    choice.promoted.push(Promotion {
        tensors: (0..graph.tensor_count())
            .filter(|&t| precisions[t] == Precision::Int8)
            .map(|t| tensor_name(&graph, t))
            .collect(),
        output_error: e,
        arena_cost: all_bytes.saturating_sub(choice.arena_bytes),
    });
    choice.output_error = e;
    choice.arena_bytes = all_bytes;
    Ok((all, choice))
}
