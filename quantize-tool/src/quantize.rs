//! Float model + calibration -> int8 blob, and the int8 runtime driven from the host.
//!
//! BatchNorm is already folded by [`FloatModel`]; here every convolution's folded weights are
//! quantized per output channel (symmetric, [-127, 127]; ConvTranspose weights are transposed
//! from PyTorch's `[in][out][k][k]` into the runtime's OHWI layout), biases become int32 at
//! `input_scale * weight_scale[c]`, and the Q31 multiplier and shift of
//! `input_scale * weight_scale[c] / output_scale` are computed by the runtime's own
//! [`Rescale::from_real`], so there is a single definition of requantization.

use crate::cornell::Prepared;
use anyhow::{bail, Context, Result};
use eca_grasp::arena::align_arena;
use eca_grasp::blob::{write_blob, LayerOp, LayerRecord, Model, TensorQuant};
use eca_grasp::float_ref::{FloatModel, Tensor};
use eca_grasp::graph::{Graph, Head, Op, Shape, TensorId};
use eca_grasp::grasp::{DecodeConfig, Grasp};
use eca_grasp::kernels::{AddParams, Backend, EcaQuant};
use eca_grasp::plan::plan;
use eca_grasp::quant::{QuantParams, Rescale};
use eca_grasp::runner::Runner;
use eca_grasp::stream::{stream_plan, StreamError, StreamPlan, StreamRunner};
use serde::Serialize;

use crate::calibrate::{Method, Observer};

/// How tensor `t` of `graph` is named in errors: `input`, or the node's label with its
/// state-dict prefix where that differs (`bn1 (conv1)`).
pub fn tensor_name(graph: &Graph, t: TensorId) -> String {
    if t == 0 {
        return "input".to_string();
    }
    let node = graph.node(t - 1);
    match node.op {
        Op::Conv { name, .. } | Op::Eca { name, .. } if name != node.label => {
            format!("{} ({name})", node.label)
        }
        _ => node.label.to_string(),
    }
}

/// Observes every tensor of the float model over `inputs`. A non-finite value in any tensor
/// (finite weights whose products overflow, say) is an error naming the tensor and the
/// input, never a silently unusable range.
pub fn calibrate<'a>(
    model: &FloatModel,
    inputs: impl IntoIterator<Item = &'a Tensor>,
) -> Result<Observer> {
    let graph = model.graph();
    let mut obs = Observer::new(graph.tensor_count());
    for (i, input) in inputs.into_iter().enumerate() {
        let mut bad: Option<(TensorId, f32)> = None;
        model.forward_with(input, |t, x| {
            if bad.is_none() {
                if let Some(&v) = x.data.iter().find(|v| !v.is_finite()) {
                    bad = Some((t, v));
                }
            }
            obs.observe(t, &x.data)
        })?;
        if let Some((t, v)) = bad {
            bail!(
                "tensor {}: the float reference gives a non-finite value ({v}) on calibration input {} (weights too large?)",
                tensor_name(graph, t),
                i + 1
            );
        }
    }
    if obs.inputs() == 0 {
        bail!("no calibration input");
    }
    Ok(obs)
}

/// The int8 parameters of every tensor.
///
/// A max-pooling or upsampling output takes its input's parameters (its values lie within its
/// input's range, and the int8 kernels need both equal: `BlobError::QuantMismatch`).
pub fn tensor_qparams(obs: &Observer, graph: &Graph, method: Method) -> Vec<QuantParams> {
    let mut qp: Vec<QuantParams> = (0..graph.tensor_count())
        .map(|t| obs.qparams(t, method))
        .collect();
    for (i, n) in graph.nodes().iter().enumerate() {
        if matches!(n.op, Op::MaxPool { .. } | Op::Upsample { .. }) {
            qp[i + 1] = qp[n.inputs[0]];
        }
    }
    qp
}

/// Per-channel symmetric quantization of one convolution: OHWI int8 weights, their scales.
pub fn quantize_conv_weights(
    graph: &Graph,
    node: usize,
    weight: &[f32],
) -> Result<(Vec<i8>, Vec<f32>)> {
    let Op::Conv { spec, .. } = graph.node(node).op else {
        bail!("node {node} is not a convolution");
    };
    let (o_n, i_n, k) = (spec.out_c, spec.in_c, spec.k);
    if weight.len() != o_n * i_n * k * k {
        bail!(
            "node {node}: {} weights, expected {}",
            weight.len(),
            o_n * i_n * k * k
        );
    }
    // Index of PyTorch's element for (o, ky, kx, i).
    let src = |o: usize, ky: usize, kx: usize, i: usize| {
        if spec.transposed {
            ((i * o_n + o) * k + ky) * k + kx
        } else {
            ((o * i_n + i) * k + ky) * k + kx
        }
    };
    if let Some(v) = weight.iter().find(|v| !v.is_finite()) {
        bail!(
            "{}: a folded weight is not finite ({v})",
            tensor_name(graph, node + 1)
        );
    }
    let mut q = vec![0i8; weight.len()];
    let mut scales = vec![0f32; o_n];
    for o in 0..o_n {
        let mut max = 0f32;
        for ky in 0..k {
            for kx in 0..k {
                for i in 0..i_n {
                    max = max.max(weight[src(o, ky, kx, i)].abs());
                }
            }
        }
        let s = if max > 0.0 { max / 127.0 } else { 1.0 };
        if !(s.is_finite() && s > 0.0) {
            bail!(
                "{}: the weight scale of output channel {o} is not finite ({s})",
                tensor_name(graph, node + 1)
            );
        }
        scales[o] = s;
        for ky in 0..k {
            for kx in 0..k {
                for i in 0..i_n {
                    let v = (weight[src(o, ky, kx, i)] / s).round().clamp(-127.0, 127.0);
                    q[((o * k + ky) * k + kx) * i_n + i] = v as i8;
                }
            }
        }
    }
    Ok((q, scales))
}

/// Builds the blob of `model` with tensor parameters `qp` (one per tensor).
pub fn build_blob(model: &FloatModel, qp: &[QuantParams], metadata: &str) -> Result<Vec<u8>> {
    let graph = model.graph();
    if qp.len() != graph.tensor_count() {
        bail!(
            "{} tensor parameters for {} tensors",
            qp.len(),
            graph.tensor_count()
        );
    }
    for (t, q) in qp.iter().enumerate() {
        if !(q.scale.is_finite() && q.scale > 0.0) {
            bail!(
                "tensor {}: activation scale {} is not finite and positive",
                tensor_name(graph, t),
                q.scale
            );
        }
    }
    let mut records = Vec::with_capacity(graph.len());
    for (i, node) in graph.nodes().iter().enumerate() {
        let q_in = qp[node.inputs[0]];
        let q_out = qp[i + 1];
        let rec = match node.op {
            Op::Conv {
                spec, relu, name, ..
            } => {
                let (w, b) = model
                    .conv_params(i)
                    .with_context(|| format!("{name}: no parameters"))?;
                let (wq, ws) = quantize_conv_weights(graph, i, w)?;
                let mut bias = Vec::with_capacity(spec.out_c);
                let mut mult = Vec::with_capacity(spec.out_c);
                let mut shift = Vec::with_capacity(spec.out_c);
                if let Some(v) = b.iter().find(|v| !v.is_finite()) {
                    bail!(
                        "{}: a folded bias is not finite ({v})",
                        tensor_name(graph, i + 1)
                    );
                }
                for o in 0..spec.out_c {
                    let acc_scale = q_in.scale as f64 * ws[o] as f64;
                    let bq = (b[o] as f64 / acc_scale).round();
                    bias.push(bq.clamp(i32::MIN as f64, i32::MAX as f64) as i32);
                    let r = Rescale::from_real(acc_scale / q_out.scale as f64);
                    mult.push(r.multiplier);
                    shift.push(r.shift);
                }
                let act_min = if relu {
                    q_out.zero_point.max(-128)
                } else {
                    -128
                };
                LayerRecord::conv(&spec, &wq, &bias, &mult, &shift, act_min as i8, 127)
            }
            Op::Eca { name, .. } => {
                let w = model
                    .eca_weight(i)
                    .with_context(|| format!("{name}: no weight"))?;
                let e =
                    EcaQuant::new(q_in, q_out, w).map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
                LayerRecord::eca(&e.weights, &e.table, &e.scalars.to_words())
            }
            Op::MaxPool { .. } | Op::Upsample { .. } => {
                if q_in != q_out {
                    bail!(
                        "{}: a pooling or upsampling output must be quantized like its input",
                        tensor_name(graph, i + 1)
                    );
                }
                LayerRecord::resample(LayerOp::of(&node.op))
            }
            Op::Add => {
                let a = AddParams::from_quant(q_in, qp[node.inputs[1]], q_out);
                LayerRecord::add(&[
                    a.left_shift,
                    a.a.multiplier,
                    a.a.shift,
                    a.b.multiplier,
                    a.b.shift,
                    a.rescale.multiplier,
                    a.rescale.shift,
                ])
            }
        };
        records.push(rec);
    }
    let tq: Vec<TensorQuant> = qp
        .iter()
        .map(|q| TensorQuant {
            scale: q.scale,
            zero_point: q.zero_point,
        })
        .collect();
    Ok(write_blob(graph.spec(), &tq, &records, metadata)?)
}

/// Quantizes a CHW float tensor into the runtime's HWC int8 layout.
pub fn quantize_input(t: &Tensor, q: QuantParams, out: &mut [i8]) -> Result<()> {
    eca_grasp::preprocess::quantize_chw(&t.data, t.shape, q, out)?;
    Ok(())
}

/// Dequantizes an HWC int8 tensor into CHW floats (the float reference's layout).
pub fn dequantize_hwc(data: &[i8], shape: Shape, q: QuantParams) -> Vec<f32> {
    let mut out = vec![0f32; shape.len()];
    for c in 0..shape.c {
        for y in 0..shape.h {
            for x in 0..shape.w {
                out[(c * shape.h + y) * shape.w + x] =
                    q.dequantize(data[(y * shape.w + x) * shape.c + c]);
            }
        }
    }
    out
}

/// What one int8 frame produced.
#[derive(Clone, Debug)]
pub struct Int8Frame {
    /// The four int8 maps in [`Head::ALL`] order (row-major `H x W`).
    pub maps: [Vec<i8>; 4],
    /// Decoded grasps, best first.
    pub grasps: Vec<Grasp>,
}

impl Int8Frame {
    /// CRC-32 (ISO-HDLC) of the four int8 maps concatenated in [`Head::ALL`] order: the
    /// figure the firmware prints as `maps-crc32`.
    pub fn maps_crc32(&self) -> u32 {
        // The runtime's one definition, each map given as a single row.
        eca_grasp::runner::maps_crc32_rows(|head, _| &self.maps[head as usize], 1)
    }
}

/// The execution schedule of the int8 runtime.
///
/// Both compute every output value with the same int8 kernels on the same values, so the
/// four output maps (and the grasps decoded from them) are byte-identical; they differ in
/// the arena they need and the MACs they execute.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Schedule {
    /// One node at a time over whole tensors ([`eca_grasp::plan`], [`Runner`]): the input
    /// frame lives in the arena, and every node output can be observed.
    Tensors,
    /// The whole network a few rows at a time ([`eca_grasp::stream`], [`StreamRunner`]): a
    /// much smaller arena that excludes the input frame, at the cost of recomputation; only
    /// the final maps exist, so nothing per tensor can be observed.
    Streamed,
}

/// What one schedule needs for one graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct ScheduleCost {
    /// Arena bytes (for [`Schedule::Streamed`], excluding the input frame).
    pub arena_bytes: usize,
    /// MACs executed per frame, recomputation included.
    pub executed_macs: u64,
    /// The graph's MACs per frame.
    pub graph_macs: u64,
}

impl ScheduleCost {
    /// `executed_macs / graph_macs` (1 for the tensor schedule).
    pub fn macs_ratio(&self) -> f64 {
        self.executed_macs as f64 / self.graph_macs.max(1) as f64
    }
}

impl Schedule {
    /// Both schedules, tensors first.
    pub const ALL: [Schedule; 2] = [Schedule::Tensors, Schedule::Streamed];

    /// `tensors` or `streamed` (the `--schedule` value).
    pub fn name(self) -> &'static str {
        match self {
            Schedule::Tensors => "tensors",
            Schedule::Streamed => "streamed",
        }
    }

    /// The arena and MACs of this schedule for `graph`; the streamed schedule fails where
    /// the graph has no streamed plan.
    pub fn cost(self, graph: &Graph) -> Result<ScheduleCost, StreamError> {
        Ok(match self {
            Schedule::Tensors => ScheduleCost {
                arena_bytes: plan(graph).bytes(),
                executed_macs: graph.macs(),
                graph_macs: graph.macs(),
            },
            Schedule::Streamed => {
                let sp = stream_plan(graph)?;
                ScheduleCost {
                    arena_bytes: sp.bytes(),
                    executed_macs: sp.executed_macs(),
                    graph_macs: sp.graph_macs(),
                }
            }
        })
    }

    /// The schedule with the smaller arena for `graph`: streamed when its plan exists and
    /// needs fewer bytes than the tensor plan, tensors otherwise.
    pub fn smallest(graph: &Graph) -> Schedule {
        match Schedule::Streamed.cost(graph) {
            Ok(s) if s.arena_bytes < plan(graph).bytes() => Schedule::Streamed,
            _ => Schedule::Tensors,
        }
    }

    /// `requested`, or [`Schedule::smallest`] for `graph` when none was requested.
    pub fn choose(requested: Option<Schedule>, graph: &Graph) -> Schedule {
        requested.unwrap_or_else(|| Schedule::smallest(graph))
    }
}

impl std::fmt::Display for Schedule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The range of tensor scales the tool accepts in a blob: positive and normal, and small
/// enough that every figure derived from `scale * (q - zp)` (`|q - zp| <= 255`: grasp
/// widths, lengths, qualities, sums over a map) stays finite.
pub const TENSOR_SCALE_RANGE: std::ops::RangeInclusive<f32> = f32::MIN_POSITIVE..=1e6;

/// Refuses a blob with a tensor scale outside [`TENSOR_SCALE_RANGE`] (or not finite): such a
/// blob parses, but its results would be infinite or meaningless. The error names the
/// tensor.
pub fn check_tensor_scales(model: &Model<'_>) -> Result<()> {
    let graph = model.graph();
    for t in 0..graph.tensor_count() {
        if let Some(q) = model.tensor_quant(t) {
            if !TENSOR_SCALE_RANGE.contains(&q.scale) {
                bail!(
                    "tensor {}: scale {:e} is outside {:e}..={:e}",
                    tensor_name(graph, t),
                    q.scale,
                    TENSOR_SCALE_RANGE.start(),
                    TENSOR_SCALE_RANGE.end()
                );
            }
        }
    }
    Ok(())
}

/// Runs the int8 runtime on the host: a validated blob, an execution [`Schedule`] and an
/// owned arena sized for it.
pub struct Int8Engine<'b> {
    model: Model<'b>,
    /// The streamed plan: present exactly when the schedule is [`Schedule::Streamed`].
    stream: Option<Box<StreamPlan>>,
    arena: Vec<u8>,
}

impl<'b> Int8Engine<'b> {
    /// Parses `blob` and allocates the arena of the tensor schedule ([`Schedule::Tensors`],
    /// which every observer-based use needs).
    pub fn new(blob: &'b [u8]) -> Result<Self> {
        Self::with_schedule(blob, Schedule::Tensors)
    }

    /// Parses `blob` and allocates the arena of `schedule`. With [`Schedule::Streamed`], fails
    /// where the blob's graph has no streamed plan, and [`Int8Engine::run_raw`] /
    /// [`Int8Engine::run`] never call their observer.
    pub fn with_schedule(blob: &'b [u8], schedule: Schedule) -> Result<Self> {
        let model = Model::from_bytes(blob)?;
        check_tensor_scales(&model)?;
        let (stream, bytes) = match schedule {
            Schedule::Tensors => (None, plan(model.graph()).bytes()),
            Schedule::Streamed => {
                let sp = stream_plan(model.graph()).map_err(|e| {
                    anyhow::anyhow!(
                        "the streamed schedule is unavailable for {:?}: {e}",
                        model.spec()
                    )
                })?;
                let bytes = sp.bytes();
                (Some(Box::new(sp)), bytes)
            }
        };
        Ok(Int8Engine {
            model,
            stream,
            arena: vec![0u8; bytes + 16],
        })
    }

    /// The model.
    pub fn model(&self) -> &Model<'b> {
        &self.model
    }

    /// The execution schedule.
    pub fn schedule(&self) -> Schedule {
        if self.stream.is_some() {
            Schedule::Streamed
        } else {
            Schedule::Tensors
        }
    }

    /// Arena bytes the schedule needs (the owned buffer has 16 more, for alignment).
    pub fn arena_bytes(&self) -> usize {
        self.arena.len() - 16
    }

    /// Quantization of tensor `t`.
    pub fn quant(&self, t: TensorId) -> QuantParams {
        let tq = self.model.tensor_quant(t).unwrap_or(TensorQuant {
            scale: 1.0,
            zero_point: 0,
        });
        QuantParams::new(tq.scale, tq.zero_point)
    }

    /// Runs one already-quantized HWC frame with backend `B` and decodes the grasps.
    ///
    /// With [`Schedule::Tensors`], every node output is shown to `observer` as it is
    /// computed. With [`Schedule::Streamed`], `observer` is **never called**: only the final
    /// maps exist, so calibration, SQNR and per-layer reports must use the tensor schedule.
    pub fn run_raw<B: Backend>(
        &mut self,
        frame: &[i8],
        observer: impl FnMut(TensorId, &[i8]),
    ) -> Result<Int8Frame> {
        let graph = *self.model.graph();
        let in_shape = graph.input_shape();
        if frame.len() != in_shape.len() {
            bail!(
                "frame has {} bytes, the model's input {} ({})",
                frame.len(),
                in_shape.len(),
                in_shape
            );
        }
        let (maps, grasps) = match self.stream.as_deref() {
            None => {
                let mut runner = Runner::new(self.model, align_arena(&mut self.arena))?;
                runner.input_mut().copy_from_slice(frame);
                runner.run_with::<B>(observer)?;
                let maps = Head::ALL.map(|h| runner.output(h).to_vec());
                let grasps = runner
                    .detect::<{ crate::eval::MAX_GRASPS }>(&DecodeConfig::DEFAULT)?
                    .into_iter()
                    .collect();
                (maps, grasps)
            }
            Some(sp) => {
                let mut runner = StreamRunner::new(self.model, sp, align_arena(&mut self.arena))?;
                runner.run_with::<B>(frame)?;
                let out = graph.output_shape();
                let maps = Head::ALL.map(|h| {
                    let mut m = vec![0i8; out.h * out.w];
                    runner.copy_output(h, &mut m);
                    m
                });
                let grasps = runner
                    .detect::<{ crate::eval::MAX_GRASPS }>(&DecodeConfig::DEFAULT)?
                    .into_iter()
                    .collect();
                (maps, grasps)
            }
        };
        Ok(Int8Frame { maps, grasps })
    }

    /// Quantizes a float CHW input and runs it with the compile-time backend (`observer` as
    /// in [`Int8Engine::run_raw`]: never called with [`Schedule::Streamed`]).
    pub fn run(
        &mut self,
        input: &Tensor,
        observer: impl FnMut(TensorId, &[i8]),
    ) -> Result<Int8Frame> {
        let frame = self.quantize_frame(input)?;
        self.run_raw::<eca_grasp::kernels::Active>(&frame, observer)
    }

    /// Pre-processes `prep`'s raw frame straight to int8 ([`Prepared::int8`], the crate's
    /// [`eca_grasp::preprocess::to_int8`], the firmware's code) and runs it with the
    /// compile-time backend.
    pub fn run_prepared(&mut self, prep: &Prepared) -> Result<Int8Frame> {
        if prep.input.shape != self.model.graph().input_shape() {
            bail!(
                "input is {}, the model expects {}",
                prep.input.shape,
                self.model.graph().input_shape()
            );
        }
        let frame = prep.int8(self.quant(0))?;
        self.run_raw::<eca_grasp::kernels::Active>(&frame, |_, _| {})
    }

    /// The quantized HWC frame of a float CHW input.
    pub fn quantize_frame(&self, input: &Tensor) -> Result<Vec<i8>> {
        let mut frame = vec![0i8; input.shape.len()];
        if input.shape != self.model.graph().input_shape() {
            bail!(
                "input is {}, the model expects {}",
                input.shape,
                self.model.graph().input_shape()
            );
        }
        quantize_input(input, self.quant(0), &mut frame)?;
        Ok(frame)
    }
}

/// Signal-to-quantization-noise accumulators per tensor.
#[derive(Clone, Debug)]
pub struct Sqnr {
    signal: Vec<f64>,
    noise: Vec<f64>,
}

impl Sqnr {
    /// Accumulators for `n` tensors.
    pub fn new(n: usize) -> Self {
        Sqnr {
            signal: vec![0.0; n],
            noise: vec![0.0; n],
        }
    }

    /// Adds one float / dequantized-int8 pair of tensor `t` (same layout).
    pub fn add(&mut self, t: TensorId, float: &[f32], int8: &[f32]) {
        for (&f, &q) in float.iter().zip(int8) {
            self.signal[t] += (f as f64) * (f as f64);
            self.noise[t] += ((f - q) as f64) * ((f - q) as f64);
        }
    }

    /// SQNR of tensor `t` in dB (infinite when noiseless).
    pub fn db(&self, t: TensorId) -> f64 {
        10.0 * (self.signal[t] / self.noise[t]).log10()
    }
}

/// Runs float and int8 side by side on `inputs`, accumulating the SQNR of every tensor.
pub fn measure_sqnr<'a>(
    model: &FloatModel,
    blob: &[u8],
    inputs: impl IntoIterator<Item = &'a Tensor>,
) -> Result<Sqnr> {
    let graph = *model.graph();
    let mut engine = Int8Engine::new(blob)?;
    let mut acc = Sqnr::new(graph.tensor_count());
    for input in inputs {
        let float = model.forward_all(input)?;
        let qs: Vec<QuantParams> = (0..graph.tensor_count()).map(|t| engine.quant(t)).collect();
        let mut frame_q = vec![0i8; input.shape.len()];
        quantize_input(input, qs[0], &mut frame_q)?;
        acc.add(
            0,
            &float[0].data,
            &dequantize_hwc(&frame_q, graph.shape(0), qs[0]),
        );
        engine.run_raw::<eca_grasp::kernels::Active>(&frame_q, |t, data| {
            let deq = dequantize_hwc(data, graph.shape(t), qs[t]);
            acc.add(t, &float[t].data, &deq);
        })?;
    }
    Ok(acc)
}

#[cfg(test)]
mod tests {
    use super::*;
    use eca_grasp::float_ref::StateDict;
    use eca_grasp::graph::{Arch, NetSpec};

    #[test]
    fn both_schedules_give_the_same_frame_and_streamed_observes_nothing() {
        let graph = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 4, 32, 32)).unwrap();
        let model = FloatModel::new(graph, &StateDict::random(&graph, 9)).unwrap();
        let shape = graph.input_shape();
        let input = Tensor::new(
            shape,
            (0..shape.len())
                .map(|i| ((i % 23) as f32 / 11.0) - 1.0)
                .collect(),
        )
        .unwrap();
        let method = crate::calibrate::Method::MinMax;
        let (blob, _) =
            crate::pipeline::quantize_model(&model, std::slice::from_ref(&input), method, "t")
                .expect("blob");
        let mut tensors = Int8Engine::new(&blob).unwrap();
        let mut streamed = Int8Engine::with_schedule(&blob, Schedule::Streamed).unwrap();
        assert_eq!(tensors.schedule(), Schedule::Tensors);
        assert_eq!(streamed.schedule(), Schedule::Streamed);
        assert_eq!(
            streamed.arena_bytes(),
            Schedule::Streamed.cost(&graph).unwrap().arena_bytes
        );
        let (mut seen_t, mut seen_s) = (0, 0);
        let a = tensors.run(&input, |_, _| seen_t += 1).unwrap();
        let b = streamed.run(&input, |_, _| seen_s += 1).unwrap();
        assert_eq!(seen_t, graph.len());
        assert_eq!(seen_s, 0);
        assert_eq!(a.maps, b.maps);
        assert_eq!(a.maps_crc32(), b.maps_crc32());
        assert_eq!(a.grasps, b.grasps);
        // A frame of the wrong length is refused by both.
        assert!(streamed
            .run_raw::<eca_grasp::kernels::Active>(&[0; 3], |_, _| {})
            .is_err());
    }
}
