//! Float model + calibration -> int8 blob, and the int8 runtime driven from the host.
//!
//! BatchNorm is already folded by [`FloatModel`]; here every convolution's folded weights are
//! quantized per output channel (symmetric, [-127, 127]; ConvTranspose weights are transposed
//! from PyTorch's `[in][out][k][k]` into the runtime's OHWI layout), biases become int32 at
//! `input_scale * weight_scale[c]`, and the Q31 multiplier and shift of
//! `input_scale * weight_scale[c] / output_scale` are computed by the runtime's own
//! [`Rescale::from_real`], so there is a single definition of requantization.

use anyhow::{bail, Context, Result};
use eca_grasp::arena::align_arena;
use eca_grasp::blob::{write_blob, LayerRecord, Model, TensorQuant};
use eca_grasp::float_ref::{FloatModel, Tensor};
use eca_grasp::graph::{Graph, Head, Op, Shape, TensorId};
use eca_grasp::grasp::{DecodeConfig, Grasp};
use eca_grasp::kernels::{AddParams, Backend, EcaQuant};
use eca_grasp::plan::plan;
use eca_grasp::quant::{QuantParams, Rescale};
use eca_grasp::runner::Runner;

use crate::calibrate::{Method, Observer};

/// Observes every tensor of the float model over `inputs`.
pub fn calibrate<'a>(
    model: &FloatModel,
    inputs: impl IntoIterator<Item = &'a Tensor>,
) -> Result<Observer> {
    let mut obs = Observer::new(model.graph().tensor_count());
    for input in inputs {
        model.forward_with(input, |t, x| obs.observe(t, &x.data))?;
    }
    if obs.inputs() == 0 {
        bail!("no calibration input");
    }
    Ok(obs)
}

/// The int8 parameters of every tensor.
pub fn tensor_qparams(obs: &Observer, graph: &Graph, method: Method) -> Vec<QuantParams> {
    (0..graph.tensor_count())
        .map(|t| obs.qparams(t, method))
        .collect()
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
    let s = t.shape;
    if out.len() != s.len() {
        bail!(
            "input buffer holds {} values, the tensor {}",
            out.len(),
            s.len()
        );
    }
    for c in 0..s.c {
        for y in 0..s.h {
            for x in 0..s.w {
                out[(y * s.w + x) * s.c + c] = q.quantize(t.data[(c * s.h + y) * s.w + x]);
            }
        }
    }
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
        let crc = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);
        let mut d = crc.digest();
        for m in &self.maps {
            d.update(bytemuck::cast_slice(m));
        }
        d.finalize()
    }
}

/// Runs the int8 runtime on the host: a validated blob plus an owned arena.
pub struct Int8Engine<'b> {
    model: Model<'b>,
    arena: Vec<u8>,
}

impl<'b> Int8Engine<'b> {
    /// Parses `blob` and allocates the planned arena.
    pub fn new(blob: &'b [u8]) -> Result<Self> {
        let model = Model::from_bytes(blob)?;
        let bytes = plan(model.graph()).bytes();
        Ok(Int8Engine {
            model,
            arena: vec![0u8; bytes + 16],
        })
    }

    /// The model.
    pub fn model(&self) -> &Model<'b> {
        &self.model
    }

    /// Quantization of tensor `t`.
    pub fn quant(&self, t: TensorId) -> QuantParams {
        let tq = self.model.tensor_quant(t).unwrap_or(TensorQuant {
            scale: 1.0,
            zero_point: 0,
        });
        QuantParams::new(tq.scale, tq.zero_point)
    }

    /// Runs one already-quantized HWC frame with backend `B`, showing every node output to
    /// `observer`, and decodes the grasps.
    pub fn run_raw<B: Backend>(
        &mut self,
        frame: &[i8],
        observer: impl FnMut(TensorId, &[i8]),
    ) -> Result<Int8Frame> {
        let mut runner = Runner::new(self.model, align_arena(&mut self.arena))?;
        let inp = runner.input_mut();
        if inp.len() != frame.len() {
            bail!(
                "frame has {} bytes, the model's input {} ({})",
                frame.len(),
                inp.len(),
                self.model.graph().input_shape()
            );
        }
        inp.copy_from_slice(frame);
        runner.run_with::<B>(observer)?;
        let maps = Head::ALL.map(|h| runner.output(h).to_vec());
        let grasps = runner
            .detect::<{ crate::eval::MAX_GRASPS }>(&DecodeConfig::DEFAULT)?
            .into_iter()
            .collect();
        Ok(Int8Frame { maps, grasps })
    }

    /// Quantizes a float CHW input and runs it with the compile-time backend.
    pub fn run(
        &mut self,
        input: &Tensor,
        observer: impl FnMut(TensorId, &[i8]),
    ) -> Result<Int8Frame> {
        let frame = self.quantize_frame(input)?;
        self.run_raw::<eca_grasp::kernels::Active>(&frame, observer)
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
