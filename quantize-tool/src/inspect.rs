//! `quantize inspect`: what a blob holds, read through the runtime's own validating parser
//! ([`Model::from_bytes`]): the header, one line per layer record, and the sizes that matter
//! on a microcontroller (flash bytes of the blob, arena bytes of the static plan, MACs), and
//! one `plan:` line per execution schedule ([`Schedule`]): its arena and executed MACs.
//!
//! ```no_run
//! let report = quantize_tool::inspect::inspect_file("model.egq".as_ref())?;
//! quantize_tool::inspect::write_report(&mut std::io::stdout(), &report)?;
//! # Ok::<(), anyhow::Error>(())
//! ```

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use eca_grasp::blob::{header, BlobError, LayerOp, Model, TensorQuant};
use eca_grasp::graph::{NetSpec, Op, Shape};
use eca_grasp::kernels::WeightLayout;
use eca_grasp::plan::keep_all_bytes;
use serde::Serialize;

use crate::schedule::Schedule;

/// One layer record.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct LayerInfo {
    /// Node index.
    pub node: usize,
    /// Output tensor label (`bn1`, `res2`, `eca4`, `pos_output`, ...).
    pub label: String,
    /// Record op (`Conv2d`, `ConvTranspose2d`, `Eca`, `Add`).
    pub op: String,
    /// Geometry: channels, kernel, stride, padding (convolutions), kernel (ECA), the labels
    /// of the two summed tensors (Add); `+relu` when a ReLU is fused.
    pub geometry: String,
    /// Output shape, `C x H x W`.
    pub out_shape: String,
    /// Input tensor (the first input of an Add).
    pub input: usize,
    /// Its quantization.
    pub in_scale: f32,
    /// Its zero point.
    pub in_zero_point: i32,
    /// Output quantization scale.
    pub out_scale: f32,
    /// Output zero point.
    pub out_zero_point: i32,
    /// Bytes of the record's sections in the blob (weights, bias, multipliers, shifts,
    /// ECA table).
    pub weight_bytes: usize,
    /// Multiply-accumulates per frame.
    pub macs: u64,
    /// The order of a convolution's weights (`ohwi`, or `columns` in a blob packed for the
    /// Cortex-M55); `None` for the other ops.
    pub weight_layout: Option<String>,
    /// The output tensor's precision (`int8`, or `int16` in a blob of format version 3 or 4).
    pub out_precision: String,
}

/// One execution schedule's figures for the blob's graph.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SchedulePlan {
    /// The schedule.
    pub schedule: Schedule,
    /// Arena bytes (`None` when the schedule is unavailable). The streamed arena excludes
    /// the input frame, which the caller passes separately.
    pub arena_bytes: Option<usize>,
    /// MACs executed per frame, recomputation included (`None` when unavailable).
    pub executed_macs: Option<u64>,
    /// `executed_macs` over the graph's MACs (`None` when unavailable).
    pub macs_ratio: Option<f64>,
    /// Why the schedule is unavailable for this graph (`None` when it is available).
    pub unavailable: Option<String>,
    /// The streamed plan's budget (`--stream-budget`; `None`: the smallest plan, or the
    /// tensor schedule).
    pub budget: Option<usize>,
    /// The tensors the streamed plan keeps whole beyond the bottleneck's, as a mask (bit
    /// `t`: tensor `t`; a firmware's `FW_KEEP`); `None` for the tensor schedule or when
    /// unavailable.
    pub keep_mask: Option<u64>,
}

impl SchedulePlan {
    /// The figures of `schedule` for `graph`, the tensors of mask `wide` int16.
    pub fn of(schedule: Schedule, graph: &eca_grasp::graph::Graph, wide: u64) -> Self {
        let keep_mask = (schedule == Schedule::Streamed).then_some(0);
        match schedule.cost_mixed(graph, wide) {
            Ok(c) => SchedulePlan {
                schedule,
                arena_bytes: Some(c.arena_bytes),
                executed_macs: Some(c.executed_macs),
                macs_ratio: Some(c.macs_ratio()),
                unavailable: None,
                budget: None,
                keep_mask,
            },
            Err(e) => Self::unavailable(schedule, None, e),
        }
    }

    /// The streamed plan of `graph` (the tensors of mask `wide` int16) within `budget` arena
    /// bytes ([`eca_grasp::stream::stream_plan_mixed_within`]).
    pub fn streamed_within(graph: &eca_grasp::graph::Graph, wide: u64, budget: usize) -> Self {
        match eca_grasp::stream::stream_plan_mixed_within(graph, wide, budget) {
            Ok(p) => SchedulePlan {
                schedule: Schedule::Streamed,
                arena_bytes: Some(p.bytes()),
                executed_macs: Some(p.executed_macs()),
                macs_ratio: Some(p.executed_macs() as f64 / p.graph_macs().max(1) as f64),
                unavailable: None,
                budget: Some(budget),
                keep_mask: Some(p.keep_mask()),
            },
            Err(e) => Self::unavailable(Schedule::Streamed, Some(budget), e),
        }
    }

    fn unavailable(schedule: Schedule, budget: Option<usize>, e: impl std::fmt::Display) -> Self {
        SchedulePlan {
            schedule,
            arena_bytes: None,
            executed_macs: None,
            macs_ratio: None,
            unavailable: Some(e.to_string()),
            budget,
            keep_mask: None,
        }
    }
}

/// Everything `inspect` prints.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct InspectReport {
    /// The file (empty when inspected from memory).
    pub path: String,
    /// Blob (flash) bytes.
    pub blob_bytes: usize,
    /// Format version from the header.
    pub format_version: u16,
    /// CRC-32 trailer (verified).
    pub crc32: u32,
    /// The spec from the header.
    #[serde(skip)]
    pub spec: NetSpec,
    /// Architecture name.
    pub arch: String,
    /// Channel size C.
    pub channels: usize,
    /// Input channels.
    pub in_channels: usize,
    /// Input height.
    pub height: usize,
    /// Input width.
    pub width: usize,
    /// Input tensor scale.
    pub input_scale: f32,
    /// Input tensor zero point.
    pub input_zero_point: i32,
    /// The input tensor's precision (`int8`, or `int16` in a blob of format version 3 or 4).
    pub input_precision: String,
    /// The int16 tensors (the input is tensor 0, node `i`'s output tensor `i + 1`): what a
    /// firmware build is told to plan its arena for (`FW_INT16`).
    pub int16_tensors: Vec<usize>,
    /// Free-form metadata.
    pub metadata: String,
    /// One per node.
    pub layers: Vec<LayerInfo>,
    /// Sum of the layers' section bytes.
    pub weight_bytes: usize,
    /// Arena bytes of the static (tensor) plan.
    pub arena_bytes: usize,
    /// Arena bytes if every tensor had its own buffer.
    pub keep_all_bytes: usize,
    /// MACs per frame.
    pub macs: u64,
    /// Bytes of the quantized input frame (in the tensor arena; the streamed schedule reads
    /// it from the caller, outside its arena).
    pub input_frame_bytes: usize,
    /// Per execution schedule, in [`Schedule::ALL`] order (tensors first), then, with
    /// `--stream-budget`, the streamed plan within that budget
    /// ([`InspectReport::with_stream_budget`]).
    pub schedules: Vec<SchedulePlan>,
}

impl InspectReport {
    /// Adds the streamed plan within `budget` arena bytes to [`InspectReport::schedules`]
    /// (unavailable, with the reason, for a spec that has no graph).
    pub fn with_stream_budget(mut self, budget: usize) -> Self {
        self.schedules.push(self.budgeted_plan(budget));
        self
    }

    /// The int16 tensors as a mask (bit `t`: tensor `t`).
    pub fn wide_mask(&self) -> u64 {
        self.int16_tensors
            .iter()
            .filter(|&&t| t < 64)
            .fold(0, |m, &t| m | 1u64 << t)
    }

    /// The streamed plan within `budget` (unavailable, with the reason, for a spec that has
    /// no graph).
    fn budgeted_plan(&self, budget: usize) -> SchedulePlan {
        match eca_grasp::graph::Graph::new(self.spec) {
            Ok(graph) => SchedulePlan::streamed_within(&graph, self.wide_mask(), budget),
            Err(e) => SchedulePlan::unavailable(Schedule::Streamed, Some(budget), e),
        }
    }
}

fn shape_str(s: Shape) -> String {
    format!("{} x {} x {}", s.c, s.h, s.w)
}

/// Inspects blob `bytes` (validated first; any defect is the parser's error).
pub fn inspect(bytes: &[u8]) -> Result<InspectReport, BlobError> {
    let model = Model::from_bytes(bytes)?;
    let graph = *model.graph();
    let spec = graph.spec();
    let tq = |t: usize| {
        model.tensor_quant(t).unwrap_or(TensorQuant {
            scale: 1.0,
            zero_point: 0,
        })
    };
    let label = |t: usize| match t {
        0 => "input",
        _ => graph.node(t - 1).label,
    };
    let layers: Vec<LayerInfo> = graph
        .nodes()
        .iter()
        .enumerate()
        .map(|(i, n)| {
            let weight_bytes = model
                .layer(i)
                .map_or(0, |l| l.sections().iter().map(|s| s.len()).sum());
            let geometry = match n.op {
                Op::Conv { spec: c, relu, .. } => {
                    let mut g =
                        format!("{}->{} k{} s{} p{}", c.in_c, c.out_c, c.k, c.stride, c.pad);
                    if c.out_pad != 0 {
                        g.push_str(&format!(" op{}", c.out_pad));
                    }
                    if c.dilation != 1 {
                        g.push_str(&format!(" d{}", c.dilation));
                    }
                    if relu {
                        g.push_str(" +relu");
                    }
                    if let Some(l) = model.layer(i).filter(|l| l.layout() != WeightLayout::Ohwi) {
                        g.push_str(&format!(" w:{}", l.layout()));
                    }
                    g
                }
                Op::Eca { k, .. } => format!("k{k} over {} ch", n.out_shape.c),
                Op::Add => format!("{} + {}", label(n.inputs[0]), label(n.inputs[1])),
                Op::MaxPool { k } => format!("{k}x{k} max of {}", label(n.inputs[0])),
                Op::Upsample { factor } => {
                    format!("bilinear x{factor} of {}", label(n.inputs[0]))
                }
            };
            let (qi, qo) = (tq(n.inputs[0]), tq(i + 1));
            LayerInfo {
                node: i,
                label: n.label.to_string(),
                op: LayerOp::of(&n.op).to_string(),
                geometry,
                out_shape: shape_str(n.out_shape),
                input: n.inputs[0],
                in_scale: qi.scale,
                in_zero_point: qi.zero_point,
                out_scale: qo.scale,
                out_zero_point: qo.zero_point,
                weight_bytes,
                macs: graph.node_macs(i),
                weight_layout: matches!(n.op, Op::Conv { .. }).then(|| {
                    model
                        .layer(i)
                        .map_or("ohwi", |l| l.layout().name())
                        .to_string()
                }),
                out_precision: model.precision(i + 1).to_string(),
            }
        })
        .collect();
    let trailer = &bytes[bytes.len() - 4..];
    Ok(InspectReport {
        path: String::new(),
        blob_bytes: bytes.len(),
        format_version: u16::from_le_bytes([bytes[header::VERSION], bytes[header::VERSION + 1]]),
        crc32: u32::from_le_bytes([trailer[0], trailer[1], trailer[2], trailer[3]]),
        spec,
        arch: spec.arch.to_string(),
        channels: spec.channels,
        in_channels: spec.in_channels,
        height: spec.height,
        width: spec.width,
        input_scale: tq(0).scale,
        input_zero_point: tq(0).zero_point,
        input_precision: model.precision(0).to_string(),
        int16_tensors: (0..graph.tensor_count())
            .filter(|&t| model.precision(t) == eca_grasp::kernels::Precision::Int16)
            .collect(),
        metadata: model.metadata().to_string(),
        weight_bytes: layers.iter().map(|l| l.weight_bytes).sum(),
        layers,
        arena_bytes: crate::precision::arena_bytes(
            &graph,
            &(0..graph.tensor_count())
                .map(|t| model.precision(t))
                .collect::<Vec<_>>(),
        ),
        keep_all_bytes: keep_all_bytes(&graph),
        macs: graph.macs(),
        input_frame_bytes: graph.input_shape().len() * model.precision(0).bytes(),
        schedules: Schedule::ALL
            .iter()
            .map(|&s| SchedulePlan::of(s, &graph, model.wide_mask()))
            .collect(),
    })
}

/// Reads (bounded, [`crate::fsutil::read_blob_file`]) and inspects a blob file; a blob the
/// reader refuses ([`Model::from_bytes`]: a tensor scale outside
/// [`SCALE_MIN`](eca_grasp::quant::SCALE_MIN)`..=`[`SCALE_MAX`](eca_grasp::quant::SCALE_MAX),
/// say) is an error. Errors name the file.
pub fn inspect_file(path: &Path) -> Result<InspectReport> {
    let bytes = crate::fsutil::read_blob_file(path)?;
    let not_usable = || format!("{} is not a usable model blob", path.display());
    let mut r = inspect(&bytes).with_context(not_usable)?;
    r.path = PathBuf::from(path).display().to_string();
    Ok(r)
}

fn channel_names(c: usize) -> &'static str {
    match c {
        1 => "depth",
        3 => "R, G, B",
        4 => "depth, R, G, B",
        _ => "?",
    }
}

/// `s` with every control character (line breaks, ESC, ...) and every bidirectional
/// formatting character written as a Rust escape (`\n`, `\u{1b}`, `\u{202e}`), so that text
/// from a blob (or a file name) prints as one line and cannot forge other output lines or
/// terminal effects.
pub fn escape_control(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        let bidi = matches!(c, '\u{200e}' | '\u{200f}' | '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}');
        if c.is_control() || bidi {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
    }
    out
}

/// Writes the header, the per-layer table and the totals (to stdout in the CLI). The file
/// name and the blob's metadata are printed through [`escape_control`].
pub fn write_report(w: &mut impl std::io::Write, r: &InspectReport) -> std::io::Result<()> {
    writeln!(
        w,
        "blob {}: {} bytes, format version {}, crc32 {:08x} (ok)",
        escape_control(&r.path),
        r.blob_bytes,
        r.format_version,
        r.crc32
    )?;
    writeln!(
        w,
        "arch {}  C={}  input {} x {} x {} ({}), HWC int8, scale {:.6} zero point {}",
        r.arch,
        r.channels,
        r.in_channels,
        r.height,
        r.width,
        channel_names(r.in_channels),
        r.input_scale,
        r.input_zero_point
    )?;
    writeln!(
        w,
        "metadata: {}",
        if r.metadata.is_empty() {
            "(none)".to_string()
        } else {
            escape_control(&r.metadata)
        }
    )?;
    writeln!(
        w,
        "{:>3} {:<12} {:<15} {:<26} {:<15} {:>10} {:>5} {:>10} {:>5} {:>8} {:>13}",
        "#",
        "label",
        "op",
        "geometry",
        "out shape",
        "in scale",
        "in zp",
        "out scale",
        "zp",
        "w bytes",
        "MACs"
    )?;
    for l in &r.layers {
        writeln!(
            w,
            "{:>3} {:<12} {:<15} {:<26} {:<15} {:>10.6} {:>5} {:>10.6} {:>5} {:>8} {:>13}",
            l.node,
            l.label,
            l.op,
            l.geometry,
            l.out_shape,
            l.in_scale,
            l.in_zero_point,
            l.out_scale,
            l.out_zero_point,
            l.weight_bytes,
            l.macs
        )?;
    }
    let wide: Vec<&str> = r
        .layers
        .iter()
        .filter(|l| l.out_precision == "int16")
        .map(|l| l.label.as_str())
        .collect();
    if !wide.is_empty() {
        writeln!(
            w,
            "precision: {} of {} node outputs int16 (16x8; the input frame {}): {}",
            wide.len(),
            r.layers.len(),
            r.input_precision,
            wide.join(" ")
        )?;
    }
    if !r.int16_tensors.is_empty() {
        let list: Vec<String> = r.int16_tensors.iter().map(|t| t.to_string()).collect();
        writeln!(
            w,
            "int16 tensors (a firmware's FW_INT16; 0 is the input): {}",
            list.join(",")
        )?;
    }
    let saved = 100.0 * (1.0 - r.arena_bytes as f64 / r.keep_all_bytes.max(1) as f64);
    writeln!(
        w,
        "flash: blob {} bytes ({} in layer sections) | arena: {} bytes planned vs {} keep-all ({saved:.1}% less) | {} MACs/frame ({:.3} GMAC)",
        r.blob_bytes,
        r.weight_bytes,
        r.arena_bytes,
        r.keep_all_bytes,
        r.macs,
        r.macs as f64 / 1e9
    )?;
    write_plans(w, r)
}

/// Writes one `plan:` line per schedule, then, when the streamed plan exists, a note that
/// its arena excludes the input frame.
pub fn write_plans(w: &mut impl std::io::Write, r: &InspectReport) -> std::io::Result<()> {
    for p in &r.schedules {
        match (p.arena_bytes, p.executed_macs, &p.unavailable) {
            (Some(bytes), Some(macs), None) => {
                write!(w, "plan: schedule {}", p.schedule)?;
                if let Some(b) = p.budget {
                    write!(w, " within {b} bytes")?;
                }
                write!(
                    w,
                    ", arena {bytes} bytes, executed {macs} MACs ({:.2}x the graph's)",
                    p.macs_ratio.unwrap_or(1.0)
                )?;
                if let (Some(_), Some(keep)) = (p.budget, p.keep_mask) {
                    write!(w, ", keep mask {keep:#x} (a firmware's FW_KEEP)")?;
                }
                writeln!(w)?
            }
            (_, _, why) => {
                write!(w, "plan: schedule {}", p.schedule)?;
                if let Some(b) = p.budget {
                    write!(w, " within {b} bytes")?;
                }
                writeln!(w, ", unavailable: {}", why.as_deref().unwrap_or("no plan"))?
            }
        }
    }
    if r.schedules
        .iter()
        .any(|p| p.schedule == Schedule::Streamed && p.arena_bytes.is_some())
    {
        writeln!(
            w,
            "note: the streamed arena excludes the input frame ({} bytes), which the caller passes separately",
            r.input_frame_bytes
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use eca_grasp::float_ref::{FloatModel, StateDict, Tensor};
    use eca_grasp::graph::{Arch, Graph};

    fn small_blob() -> Vec<u8> {
        let graph = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 4, 32, 32)).unwrap();
        let model = FloatModel::new(graph, &StateDict::random(&graph, 5)).unwrap();
        let shape = graph.input_shape();
        let input = Tensor::new(
            shape,
            (0..shape.len())
                .map(|i| ((i % 17) as f32 / 8.0) - 1.0)
                .collect(),
        )
        .unwrap();
        let method = crate::calibrate::Method::MinMax;
        crate::pipeline::quantize_model(&model, &[input], method, "test")
            .unwrap()
            .0
    }

    fn plans_text(r: &InspectReport) -> String {
        let mut out = Vec::new();
        write_plans(&mut out, r).unwrap();
        String::from_utf8(out).unwrap()
    }

    #[test]
    fn control_characters_are_escaped() {
        assert_eq!(escape_control("calib=a; b"), "calib=a; b");
        assert_eq!(
            escape_control("x\nblob y (ok)\u{1b}[2J\u{202e}\t"),
            "x\\nblob y (ok)\\u{1b}[2J\\u{202e}\\t"
        );
    }

    #[test]
    fn one_plan_line_per_schedule_and_unavailable_streamed() {
        let mut r = inspect(&small_blob()).unwrap();
        let graph = Graph::new(r.spec).unwrap();
        assert_eq!(r.schedules.len(), 2);
        assert_eq!(r.schedules[0].arena_bytes, Some(r.arena_bytes));
        let text = plans_text(&r);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(
            lines[0],
            format!(
                "plan: schedule tensors, arena {} bytes, executed {} MACs (1.00x the graph's)",
                r.arena_bytes,
                graph.macs()
            )
        );
        assert!(
            lines[1].starts_with("plan: schedule streamed, arena "),
            "{text}"
        );
        assert!(
            lines[2].contains(&format!("({} bytes)", 4 * 32 * 32)),
            "{text}"
        );

        r.schedules[1] = SchedulePlan {
            schedule: Schedule::Streamed,
            arena_bytes: None,
            executed_macs: None,
            macs_ratio: None,
            unavailable: Some("more than 24 streamed steps".to_string()),
            budget: None,
            keep_mask: None,
        };
        let text = plans_text(&r);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 2, "{text}");
        assert_eq!(
            lines[1],
            "plan: schedule streamed, unavailable: more than 24 streamed steps"
        );
    }

    /// `--stream-budget`: a third plan line, the budgeted streamed plan and its keep mask,
    /// which replans to the same figures.
    #[test]
    fn a_stream_budget_adds_its_plan_and_keep_mask() {
        let r = inspect(&small_blob()).unwrap();
        let graph = Graph::new(r.spec).unwrap();
        let base = eca_grasp::stream::stream_plan(&graph).unwrap();
        for budget in [0, r.arena_bytes] {
            let rb = r.clone().with_stream_budget(budget);
            assert_eq!(rb.schedules.len(), 3);
            let p = &rb.schedules[2];
            let keep = p.keep_mask.unwrap();
            let replanned = eca_grasp::stream::stream_plan_keeping(&graph, keep).unwrap();
            assert_eq!(p.arena_bytes, Some(replanned.bytes()));
            assert_eq!(p.executed_macs, Some(replanned.executed_macs()));
            if budget == 0 {
                assert_eq!(
                    (keep, replanned),
                    (0, base),
                    "a budget under the smallest plan"
                );
            } else {
                assert!(replanned.bytes() <= budget);
                assert_eq!(
                    replanned.executed_macs(),
                    graph.macs(),
                    "the tensor arena keeps all"
                );
                assert_ne!(keep, 0);
            }
            let text = plans_text(&rb);
            assert!(
                text.lines().any(|l| l.starts_with(&format!(
                    "plan: schedule streamed within {budget} bytes, arena {} bytes",
                    replanned.bytes()
                )) && l
                    .ends_with(&format!(", keep mask {keep:#x} (a firmware's FW_KEEP)"))),
                "{text}"
            );
        }
    }
}
