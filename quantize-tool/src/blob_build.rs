//! Float model + tensor parameters -> int8 blob ([`build_blob`]).
//!
//! BatchNorm is already folded by [`FloatModel`]; here every convolution's folded weights are
//! quantized per output channel ([`quantize_conv_weights`]: symmetric, [-127, 127];
//! ConvTranspose weights are transposed from PyTorch's `[in][out][k][k]` into the runtime's
//! OHWI layout), biases become int32 at `input_scale * weight_scale[c]`, and the Q31
//! multiplier and shift of `input_scale * weight_scale[c] / output_scale` are computed by the
//! runtime's own [`Rescale::from_real`], so there is a single definition of requantization.
//! The tensor parameters come from calibration ([`crate::calibrate::tensor_qparams`]).

use anyhow::{bail, Context, Result};
use eca_grasp::blob::{write_blob, LayerOp, LayerRecord, TensorQuant};
use eca_grasp::float_ref::FloatModel;
use eca_grasp::graph::{Graph, Op};
use eca_grasp::kernels::{AddParams, EcaQuant};
use eca_grasp::quant::{QuantParams, Rescale};

use crate::naming::tensor_name;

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
