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
use eca_grasp::blob::{write_blob_mixed, LayerOp, LayerRecord, TensorQuant};
use eca_grasp::float_ref::FloatModel;
use eca_grasp::graph::{Graph, Op};
use eca_grasp::kernels::wide::WideAdd;
use eca_grasp::kernels::{AddParams, EcaQuant, Precision};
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

/// Int8 weight codes chosen other than by [`quantize_conv_weights`]'s nearest rounding (e.g.
/// [`crate::gptq::codes`]): per node, a convolution's OHWI codes and per-channel scales.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ConvCodes {
    nodes: Vec<Option<(Vec<i8>, Vec<f32>)>>,
}

impl ConvCodes {
    /// Codes per node (`None`: the nearest codes).
    pub fn new(nodes: Vec<Option<(Vec<i8>, Vec<f32>)>>) -> Self {
        ConvCodes { nodes }
    }

    /// The codes and scales of node `node`, if chosen.
    pub fn get(&self, node: usize) -> Option<(&[i8], &[f32])> {
        self.nodes
            .get(node)?
            .as_ref()
            .map(|(q, s)| (&q[..], &s[..]))
    }
}

/// Builds the blob of `model` with tensor parameters `qp` (one per tensor), every tensor int8.
pub fn build_blob(model: &FloatModel, qp: &[QuantParams], metadata: &str) -> Result<Vec<u8>> {
    build_blob_mixed(model, qp, &[], None, metadata)
}

/// [`build_blob`] with a precision per tensor (`precisions` empty: all int8) and, where
/// `codes` gives them, the convolutions' int8 codes (else the nearest). A convolution
/// reading an int16 tensor gets an int64 bias; an addition touching one TFLite's 16-bit
/// recipe ([`WideAdd::from_quant`]); an int16 ECA [`EcaQuant::new_int16`]; an int16 output
/// the int16 clamp.
pub fn build_blob_mixed(
    model: &FloatModel,
    qp: &[QuantParams],
    precisions: &[Precision],
    codes: Option<&ConvCodes>,
    metadata: &str,
) -> Result<Vec<u8>> {
    let graph = model.graph();
    let prec = |t: usize| precisions.get(t).copied().unwrap_or(Precision::Int8);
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
                let (wq, ws) = match codes.and_then(|c| c.get(i)) {
                    Some((q, s)) if q.len() == w.len() && s.len() == spec.out_c => {
                        (q.to_vec(), s.to_vec())
                    }
                    Some(_) => bail!("{name}: the given weight codes do not fit the layer"),
                    None => quantize_conv_weights(graph, i, w)?,
                };
                let mut bias = Vec::with_capacity(spec.out_c);
                let mut mult = Vec::with_capacity(spec.out_c);
                let mut shift = Vec::with_capacity(spec.out_c);
                if let Some(v) = b.iter().find(|v| !v.is_finite()) {
                    bail!(
                        "{}: a folded bias is not finite ({v})",
                        tensor_name(graph, i + 1)
                    );
                }
                let (p_in, p_out) = (prec(node.inputs[0]), prec(i + 1));
                // TFLite's 16x8 sums for every convolution with an int16 tensor (the blob's
                // format: a convolution from int8 to int16 as a TFLite QUANTIZE + CONV_2D).
                let wide_sums =
                    eca_grasp::blob::conv_sums_wide(eca_grasp::blob::FORMAT_VERSION, p_in, p_out);
                let mut bias64 = Vec::with_capacity(spec.out_c);
                for o in 0..spec.out_c {
                    let acc_scale = q_in.scale as f64 * ws[o] as f64;
                    let bq = (b[o] as f64 / acc_scale).round();
                    bias.push(bq.clamp(i32::MIN as f64, i32::MAX as f64) as i32);
                    // Far inside the reader's 2^47 accumulator bound.
                    let lim = (1i64 << 40) as f64;
                    bias64.push(bq.clamp(-lim, lim) as i64);
                    let r = Rescale::from_real(acc_scale / q_out.scale as f64);
                    if wide_sums && r.shift > eca_grasp::kernels::wide::WIDE_SHIFT_MAX {
                        bail!(
                            "{}: its requantization factor {:e} is too large for the 16x8 kernels (shift {} > 7)",
                            tensor_name(graph, i + 1),
                            acc_scale / q_out.scale as f64,
                            r.shift
                        );
                    }
                    mult.push(r.multiplier);
                    shift.push(r.shift);
                }
                let act_min = if relu {
                    q_out.zero_point.max(p_out.min())
                } else {
                    p_out.min()
                };
                if wide_sums {
                    LayerRecord::conv_wide(&spec, &wq, &bias64, &mult, &shift, act_min, p_out.max())
                } else {
                    // int8 in and out.
                    LayerRecord::conv(&spec, &wq, &bias, &mult, &shift, act_min as i8, 127)
                }
            }
            Op::Eca { name, .. } => {
                let w = model
                    .eca_weight(i)
                    .with_context(|| format!("{name}: no weight"))?;
                let e = if prec(node.inputs[0]) == Precision::Int16 {
                    EcaQuant::new_int16(q_in, q_out, w)
                } else {
                    EcaQuant::new(q_in, q_out, w)
                }
                .map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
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
            Op::Add
                if [node.inputs[0], node.inputs[1], i + 1]
                    .iter()
                    .any(|&t| prec(t) == Precision::Int16) =>
            {
                let (ta, tb) = (node.inputs[0], node.inputs[1]);
                let a =
                    WideAdd::from_quant((q_in, prec(ta)), (qp[tb], prec(tb)), (q_out, prec(i + 1)));
                LayerRecord::add(&a.to_words())
            }
            Op::Add => {
                let a = AddParams::from_quant(q_in, qp[node.inputs[1]], q_out);
                LayerRecord::add(&a.to_words())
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
    Ok(write_blob_mixed(
        graph.spec(),
        &tq,
        precisions,
        &records,
        metadata,
    )?)
}
