//! Lowering of a validated int8 blob to a TFLite model with the same quantization.
//!
//! A blob whose every tensor is int16 (`quantize --precision int16`) lowers to TFLite's 16x8
//! form the same way: int16 activations (zero point 0), the same int8 filters, int64 biases,
//! the fused activations clamping at the int16 range, `ADD` with TFLite's general int16
//! recipe (`pot_scale_int16` off), ECA with int16 `MEAN` / `CONV_2D` / `LOGISTIC` (output
//! 1/32768) / `MUL`. Its convolutions, transposed convolutions, additions and poolings
//! compute the runtime's 16x8 kernels' numbers; ECA and the upsampling their own, as in
//! int8.
//!
//! A mixed blob (`quantize --precision auto`, format 4) lowers node by node: a node touching
//! an int16 tensor becomes TFLite's 16x8 operator (which takes and gives int16 only), each
//! int8 tensor it reads is first converted by a `QUANTIZE` to int16 at the same scale (zero
//! point 0: `q - zp`, exact), and an int8 output is written by the 16x8 operator as int16 at
//! the output's scale (zero point 0) and converted by a `QUANTIZE` to the int8 tensor (scale
//! ratio 1: `clamp(r + zp)`, exact). These are the runtime's numbers: a format-4 convolution
//! from int8 to int16 computes TFLite's 16x8 sums on `q - zp`
//! ([`conv_sums_wide`](eca_grasp::blob::conv_sums_wide)), and an addition touching an int16
//! tensor TFLite's 16-bit ADD; a fused RELU clamps the int16 result at 0 and the int8 one at
//! `zp`, the same values. A version-3 mixed blob, whose convolutions from int8 to int16 keep
//! the int8 recipe, has no such form and is refused.
//!
//! Every stored number of the blob reappears in the file: the int8 weights (OHWI, the
//! blob's own layout), the int32 biases, every activation tensor's scale and zero point.
//! TFLite derives each requantization multiplier from the scales (`input_scale *
//! filter_scale[c] / output_scale`, in double precision, then `QuantizeMultiplier`), and the
//! blob stores the multipliers. The exporter therefore recovers, for each output channel,
//! the f32 filter scale whose TFLite multiplier is bit-for-bit the blob's, and refuses a
//! blob for which none exists (a forged one: the quantizer derives the multipliers from f32
//! scales exactly this way). Additions are checked the same way against TFLite's ADD recipe,
//! and each convolution's clamp against the fused activation it becomes.
//!
//! | graph op | TFLite |
//! |---|---|
//! | Conv2d | `CONV_2D` (`SAME` where TFLite's padding equals PyTorch's and the kernel spans at most 8, else `PAD` + `VALID`), dilation as the op's factor |
//! | ConvTranspose2d, stride 1 | `CONV_2D` with the flipped kernel |
//! | ConvTranspose2d, stride 2 | `TRANSPOSE_CONV` (`SAME` when it crops as PyTorch does, else `VALID` and a `STRIDED_SLICE` crop) |
//! | ConvTranspose2d, stride 3 and up | one `CONV_2D` per stride phase on a shared `PAD`, interleaved by `RESHAPE` + `CONCATENATION`, then `STRIDED_SLICE` |
//! | Add | `ADD` |
//! | ECA | `MEAN` (axes 1, 2), `RESHAPE`, `CONV_2D` across the channels (1 x k), `RESHAPE`, `LOGISTIC`, `MUL` |
//! | MaxPool2d | `MAX_POOL_2D` |
//! | Upsample (bilinear, align_corners) | `RESIZE_BILINEAR` (`align_corners = true`) |
//! | an int8 tensor into, or out of, a node on int16 | `QUANTIZE` (scale ratio 1) |
//!
//! ECA is the one op whose TFLite form computes other numbers than the blob's kernel: the
//! runtime keeps the channel means with 4 fraction bits and a Q16 gate table, TFLite has an
//! int8 mean (the input's quantization), an int8 Conv1d output (the gate table's index
//! step, recovered from the table) and LOGISTIC's fixed 1/256 output. The upsampling's
//! integer interpolation also differs from the runtime's in its rounding.

use anyhow::{anyhow, bail, Result};

use eca_grasp::blob::{LayerParams, Model, TensorQuant};
use eca_grasp::graph::{ConvSpec, Op, TensorId};
use eca_grasp::kernels::{
    eca_sigmoid_table, AddParams, Precision, ECA_MEAN_FRAC_BITS, ECA_TABLE_LEN,
};
use eca_grasp::quant::{quantize_multiplier, QuantParams, Rescale, U16s};

use super::model::{Activation, DType, OpKind, Padding, Quant, Tensor, TfModel};

/// Largest kernel span Vela takes with `SAME` padding (its filter range is 1 to 8); wider
/// kernels get an explicit `PAD` and `VALID`, which computes the same numbers.
const SAME_MAX_SPAN: usize = 8;

/// The lowered model and what the lowering noted.
#[derive(Debug)]
pub struct Lowered {
    /// The TFLite model.
    pub model: TfModel,
    /// For each graph tensor, the TFLite tensor holding it.
    pub tensor_of: Vec<i32>,
    /// For each convolution node, the recovered per-channel filter scales.
    pub filter_scales: Vec<Option<Vec<f32>>>,
}

/// The f32 filter scale whose TFLite multiplier (`in_scale * scale / out_scale` in double,
/// then `QuantizeMultiplier`) is exactly `(multiplier, shift)`, or `None`.
pub fn recover_filter_scale(r: Rescale, in_scale: f32, out_scale: f32) -> Option<f32> {
    let guess = (r.to_real() * f64::from(out_scale) / f64::from(in_scale)) as f32;
    if !(guess.is_finite() && guess > 0.0) {
        return None;
    }
    let bits = i64::from(guess.to_bits());
    for d in 0..=16i64 {
        for b in [bits + d, bits - d] {
            let Ok(b) = u32::try_from(b) else { continue };
            let s = f32::from_bits(b);
            if s.is_finite()
                && s > 0.0
                && quantize_multiplier(f64::from(in_scale) * f64::from(s) / f64::from(out_scale))
                    == (r.multiplier, r.shift)
            {
                return Some(s);
            }
        }
    }
    None
}

/// The index step of an ECA gate table (`table[i] = round(65536 sigmoid((i - 128) step))`),
/// fitted to its unsaturated entries and checked against a table regenerated from it (every
/// entry within 2), or `None` for a table that is not such a sigmoid.
pub fn recover_eca_step(table: U16s<'_>) -> Option<f64> {
    if table.len() != ECA_TABLE_LEN {
        return None;
    }
    let (mut num, mut den) = (0f64, 0f64);
    for i in 0..ECA_TABLE_LEN {
        let t = f64::from(table.get(i));
        if (256.0..=65280.0).contains(&t) {
            let p = t / 65536.0;
            let x = (p / (1.0 - p)).ln();
            let n = i as f64 - 128.0;
            num += x * n;
            den += n * n;
        }
    }
    if den == 0.0 {
        return None;
    }
    let step = num / den;
    if !(step.is_finite() && step > 0.0) {
        return None;
    }
    let regen = eca_sigmoid_table(step);
    let close =
        (0..ECA_TABLE_LEN).all(|i| (i32::from(regen[i]) - i32::from(table.get(i))).abs() <= 2);
    close.then_some(step)
}

fn i32_bytes(v: &[i32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

struct Lowering<'m> {
    model: &'m Model<'m>,
    tf: TfModel,
    /// The activations' type of the node being lowered: int16 for a node touching an int16
    /// tensor (TFLite's 16x8 operators), else int8.
    dtype: DType,
    /// For each graph tensor, the TFLite tensor holding it.
    tensor_of: Vec<i32>,
    /// For each int8 graph tensor that a 16x8 operator reads, its int16 copy (`QUANTIZE`).
    wide_copy: Vec<Option<i32>>,
}

/// A convolution's biases: int32 (int8 input) or int64 (int16 input, 16x8).
#[derive(Clone, Copy)]
enum Bias<'a> {
    I32(&'a [i32]),
    I64(&'a [i64]),
}

impl Bias<'_> {
    fn len(&self) -> usize {
        match self {
            Bias::I32(b) => b.len(),
            Bias::I64(b) => b.len(),
        }
    }

    fn dtype(&self) -> DType {
        match self {
            Bias::I32(_) => DType::Int32,
            Bias::I64(_) => DType::Int64,
        }
    }

    fn bytes(&self) -> Vec<u8> {
        match self {
            Bias::I32(b) => i32_bytes(b),
            Bias::I64(b) => b.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }
}

/// How a convolution's padding is written.
enum Pad {
    Same,
    Valid,
    Explicit(usize),
}

impl Lowering<'_> {
    fn quant(&self, t: TensorId) -> TensorQuant {
        // Every tensor of a validated model has an entry.
        self.model.tensor_quant(t).unwrap_or(TensorQuant {
            scale: 1.0,
            zero_point: 0,
        })
    }

    /// Graph tensor `t`'s TFLite type.
    fn dtype_of(&self, t: TensorId) -> DType {
        match self.model.precision(t) {
            Precision::Int8 => DType::Int8,
            Precision::Int16 => DType::Int16,
        }
    }

    /// Tensor `t`'s quantization as the current node's operators see it: an int8 tensor
    /// read or written by a 16x8 operator is int16 there, at its scale with zero point 0.
    fn op_quant(&self, t: TensorId) -> TensorQuant {
        let q = self.quant(t);
        if self.dtype == DType::Int16 && self.dtype_of(t) == DType::Int8 {
            TensorQuant {
                scale: q.scale,
                zero_point: 0,
            }
        } else {
            q
        }
    }

    /// The TFLite tensor the current node reads for graph tensor `t`: itself, or for an int8
    /// tensor read by a 16x8 operator its int16 copy `<name>/as_int16` (one `QUANTIZE` per
    /// tensor, made on first use).
    fn operand(&mut self, t: TensorId, shape: [usize; 3]) -> i32 {
        if self.dtype != DType::Int16 || self.dtype_of(t) == DType::Int16 {
            return self.tensor_of[t];
        }
        if let Some(w) = self.wide_copy[t] {
            return w;
        }
        let name = format!(
            "{}/as_int16",
            self.tf.tensors[self.tensor_of[t] as usize].name
        );
        let q = self.op_quant(t);
        let w = self.act(name, shape, q);
        self.tf
            .op(OpKind::Quantize, vec![self.tensor_of[t]], vec![w]);
        self.wide_copy[t] = Some(w);
        w
    }

    /// The TFLite tensor of graph tensor `t`, written by the current node's last operator as
    /// `out`: `out` itself, or for an int8 tensor written by a 16x8 operator the int8 tensor
    /// a `QUANTIZE` of `out` gives (`out` renamed `<name>/int16`).
    fn result(&mut self, t: TensorId, out: i32) -> i32 {
        if self.dtype != DType::Int16 || self.dtype_of(t) == DType::Int16 {
            return out;
        }
        let wide = &mut self.tf.tensors[out as usize];
        let name = std::mem::take(&mut wide.name);
        wide.name = format!("{name}/int16");
        let shape = wide.shape.clone();
        let q = self.quant(t);
        let narrow = self.tf.push(Tensor {
            name,
            shape,
            dtype: DType::Int8,
            data: None,
            quant: Some(Quant::tensor(q.scale, q.zero_point)),
        });
        self.tf.op(OpKind::Quantize, vec![out], vec![narrow]);
        narrow
    }

    fn act(&mut self, name: String, shape: [usize; 3], q: TensorQuant) -> i32 {
        self.tf.push(Tensor {
            name,
            shape: vec![1, shape[0] as i32, shape[1] as i32, shape[2] as i32],
            dtype: self.dtype,
            data: None,
            quant: Some(Quant::tensor(q.scale, q.zero_point)),
        })
    }

    fn act_shape(&mut self, name: String, shape: Vec<i32>, q: TensorQuant) -> i32 {
        self.tf.push(Tensor {
            name,
            shape,
            dtype: self.dtype,
            data: None,
            quant: Some(Quant::tensor(q.scale, q.zero_point)),
        })
    }

    fn const_i32(&mut self, name: String, values: &[i32], shape: Vec<i32>) -> i32 {
        self.tf.push(Tensor {
            name,
            shape,
            dtype: DType::Int32,
            data: Some(i32_bytes(values)),
            quant: None,
        })
    }

    /// Filter (OHWI int8, per output channel) and bias (int32, or int64 for an int16 input;
    /// scale `in_scale * s[c]`).
    fn filter_bias(
        &mut self,
        name: &str,
        weights: Vec<u8>,
        shape: [usize; 4],
        bias: Bias<'_>,
        scales: &[f32],
        in_scale: f32,
    ) -> (i32, i32) {
        let f = self.tf.push(Tensor {
            name: format!("{name}/filter"),
            shape: shape.iter().map(|&d| d as i32).collect(),
            dtype: DType::Int8,
            data: Some(weights),
            quant: Some(Quant::channels(scales.to_vec(), 0)),
        });
        let b = self.tf.push(Tensor {
            name: format!("{name}/bias"),
            shape: vec![bias.len() as i32],
            dtype: bias.dtype(),
            data: Some(bias.bytes()),
            quant: Some(Quant::channels(
                scales.iter().map(|s| in_scale * s).collect(),
                0,
            )),
        });
        (f, b)
    }

    /// `PAD` of `input` (`[1, h, w, c]`) by `p` on every side of H and W; the padding is
    /// the input's zero point (real 0).
    fn pad(&mut self, name: &str, input: i32, hwc: [usize; 3], p: usize, q: TensorQuant) -> i32 {
        let pads = [0, 0, p as i32, p as i32, p as i32, p as i32, 0, 0];
        let paddings = self.const_i32(format!("{name}/paddings"), &pads, vec![4, 2]);
        let out = self.act(
            format!("{name}/padded"),
            [hwc[0] + 2 * p, hwc[1] + 2 * p, hwc[2]],
            q,
        );
        self.tf.op(OpKind::Pad, vec![input, paddings], vec![out]);
        out
    }

    fn reshape(&mut self, name: String, input: i32, shape: Vec<i32>, q: TensorQuant) -> i32 {
        let s = self.const_i32(format!("{name}/shape"), &shape, vec![shape.len() as i32]);
        let out = self.act_shape(name, shape.clone(), q);
        self.tf.op(
            OpKind::Reshape { new_shape: shape },
            vec![input, s],
            vec![out],
        );
        out
    }

    /// `STRIDED_SLICE` rows and columns `[p, p + oh)`, `[p, p + ow)` of `[1, h, w, c]`.
    fn crop(
        &mut self,
        name: &str,
        input: i32,
        p: usize,
        ohw: (usize, usize),
        c: usize,
        q: TensorQuant,
    ) -> i32 {
        let (p, oh, ow, c) = (p as i32, ohw.0 as i32, ohw.1 as i32, c as i32);
        let begin = self.const_i32(format!("{name}/begin"), &[0, p, p, 0], vec![4]);
        let end = self.const_i32(format!("{name}/end"), &[1, p + oh, p + ow, c], vec![4]);
        let strides = self.const_i32(format!("{name}/strides"), &[1, 1, 1, 1], vec![4]);
        let out = self.act_shape(name.to_string(), vec![1, oh, ow, c], q);
        self.tf.op(
            OpKind::StridedSlice,
            vec![input, begin, end, strides],
            vec![out],
        );
        out
    }
}

/// How TFLite's `SAME` pads a forward convolution of `n` inputs: output length and the
/// padding before.
fn same_padding(n: usize, stride: usize, span: usize) -> (usize, usize) {
    let out = n.div_ceil(stride);
    let total = ((out - 1) * stride + span).saturating_sub(n);
    (out, total / 2)
}

/// The padding mode that computes PyTorch's convolution (`pad` on each side) of an
/// `h x w` input into `oh x ow`.
fn conv_padding(spec: &ConvSpec, h: usize, w: usize, oh: usize, ow: usize) -> Pad {
    let span = spec.span();
    let (sh, ph) = same_padding(h, spec.stride, span);
    let (sw, pw) = same_padding(w, spec.stride, span);
    if spec.pad == 0 {
        Pad::Valid
    } else if span <= SAME_MAX_SPAN && sh == oh && sw == ow && ph == spec.pad && pw == spec.pad {
        Pad::Same
    } else {
        Pad::Explicit(spec.pad)
    }
}

/// The fused activation whose clamp is `[act_min, act_max]` for an output of type `dtype`
/// with zero point `zp` (TFLite: RELU clamps at `max(min, zp)`, NONE at the type's range).
fn activation(act_min: i32, act_max: i32, zp: i32, dtype: DType, node: &str) -> Result<Activation> {
    let (min, max) = if dtype == DType::Int16 {
        (-32768, 32767)
    } else {
        (-128, 127)
    };
    match (act_min, act_max) {
        (lo, hi) if lo == min && hi == max => Ok(Activation::None),
        (lo, hi) if hi == max && lo == zp.max(min) => Ok(Activation::Relu),
        (lo, hi) => bail!(
            "{node}: the clamp [{lo}, {hi}] is neither TFLite's RELU nor its NONE for zero point {zp}"
        ),
    }
}

/// Lowers a validated blob to TFLite.
pub fn lower(model: &Model<'_>, description: &str) -> Result<Lowered> {
    let graph = *model.graph();
    let n_tensors = graph.tensor_count();
    let mut l = Lowering {
        model,
        tf: TfModel {
            description: description.to_string(),
            ..Default::default()
        },
        dtype: DType::Int8,
        tensor_of: Vec::with_capacity(n_tensors),
        wide_copy: vec![None; n_tensors],
    };
    let in_shape = graph.input_shape();
    let q0 = l.quant(0);
    l.dtype = l.dtype_of(0);
    let input = l.act("input".into(), [in_shape.h, in_shape.w, in_shape.c], q0);
    l.tf.inputs = vec![input];
    l.tensor_of.push(input);
    let mut filter_scales = Vec::with_capacity(graph.len());
    for (i, node) in graph.nodes().iter().enumerate() {
        let layer = model
            .layer(i)
            .ok_or_else(|| anyhow!("node {i}: no layer record"))?;
        let wide = model.node_is_wide(i);
        l.dtype = if wide { DType::Int16 } else { DType::Int8 };
        let src = node.inputs[0];
        let s_in = graph.shape(src);
        let s_out = node.out_shape;
        let x = l.operand(src, [s_in.h, s_in.w, s_in.c]);
        // The scales are the tensors'; an int8 tensor that a 16x8 operator reads or writes
        // has zero point 0 there.
        let (qi, qo) = (l.op_quant(src), l.op_quant(i + 1));
        let out_dtype = l.dtype_of(i + 1);
        let name = node.label.to_string();
        let mut scales_here = None;
        let out = match (node.op, layer.params()) {
            (Op::Conv { spec, .. }, LayerParams::Conv(c)) => {
                let (lo, hi) = if wide {
                    (c.scalars.get_or_zero(0), c.scalars.get_or_zero(1))
                } else {
                    (i32::from(c.act_min), i32::from(c.act_max))
                };
                // The clamp in the output's own type and zero point; the same activation on
                // the 16x8 operator's int16 result gives the same values after the QUANTIZE.
                let act = activation(lo, hi, l.quant(i + 1).zero_point, out_dtype, &name)?;
                let mut scales = Vec::with_capacity(spec.out_c);
                for o in 0..spec.out_c {
                    let r = Rescale::new(c.multiplier.get(o), c.shift.get(o));
                    let s = recover_filter_scale(r, qi.scale, qo.scale).ok_or_else(|| {
                        anyhow!(
                            "{name}: output channel {o}'s multiplier ({}, shift {}) is not the one TFLite derives from any f32 filter scale (not a blob the quantizer wrote)",
                            r.multiplier,
                            r.shift
                        )
                    })?;
                    scales.push(s);
                }
                if wide && !model.conv_sums_wide(i) {
                    bail!(
                        "{name}: a format-{} blob's convolution from int8 to int16 keeps the int8 recipe, which no TFLite operator computes; quantize it again (format {} computes TFLite's 16x8 sums there)",
                        model.format_version(),
                        eca_grasp::blob::FORMAT_VERSION
                    );
                }
                let bias32: Vec<i32> = c.bias.iter().collect();
                let bias64: Vec<i64> = c.bias64.iter().collect();
                let bias = if wide {
                    Bias::I64(&bias64)
                } else {
                    Bias::I32(&bias32)
                };
                let weights: Vec<u8> = bytemuck::cast_slice(c.weights).to_vec();
                scales_here = Some(scales.clone());
                let args = ConvArgs {
                    name: &name,
                    spec,
                    x,
                    hwc: [s_in.h, s_in.w, s_in.c],
                    ohw: (s_out.h, s_out.w),
                    weights,
                    bias,
                    scales: &scales,
                    qi,
                    qo,
                    act,
                };
                if spec.transposed && spec.stride == 1 && spec.pad >= spec.k {
                    bail!("{name}: a stride-1 transposed convolution with padding {} >= kernel {} has no TFLite form here", spec.pad, spec.k);
                }
                if !spec.transposed {
                    conv2d(&mut l, args)
                } else if spec.stride == 1 {
                    flipped_conv(&mut l, args)
                } else if spec.stride == 2 {
                    transpose_conv(&mut l, args)
                } else {
                    phased_transpose_conv(&mut l, args)
                }
            }
            (Op::Add, LayerParams::Add(a)) => {
                let b_src = node.inputs[1];
                let s_b = graph.shape(b_src);
                let xb = l.operand(b_src, [s_b.h, s_b.w, s_b.c]);
                let (qa, qb, qz) = (l.quant(src), l.quant(b_src), l.quant(i + 1));
                // The record's scalars against TFLite's ADD recipe (its 16-bit one for a node
                // touching int16, with the tensors' own scales and zero points).
                let expect = if wide {
                    let p = |t| model.precision(t);
                    eca_grasp::kernels::wide::WideAdd::from_quant(
                        (qparams(qa), p(src)),
                        (qparams(qb), p(b_src)),
                        (qparams(qz), p(i + 1)),
                    )
                    .to_words()
                } else {
                    AddParams::from_quant(qparams(qa), qparams(qb), qparams(qz)).to_words()
                };
                let have = [
                    a.left_shift,
                    a.in1_multiplier,
                    a.in1_shift,
                    a.in2_multiplier,
                    a.in2_shift,
                    a.out_multiplier,
                    a.out_shift,
                ];
                if have != expect {
                    bail!("{name}: the addition's parameters are not TFLite's ADD recipe for its tensors' scales");
                }
                let out = l.act(name, [s_out.h, s_out.w, s_out.c], qo);
                l.tf.op(OpKind::Add, vec![x, xb], vec![out]);
                out
            }
            (Op::Eca { .. }, LayerParams::Eca(e)) => eca(
                &mut l,
                &name,
                x,
                [s_in.h, s_in.w, s_in.c],
                qi,
                qo,
                e.weights,
                e.table,
                &e.scalars,
            )?,
            (Op::MaxPool { k }, LayerParams::Resample(_)) => {
                let out = l.act(name, [s_out.h, s_out.w, s_out.c], qo);
                l.tf.op(OpKind::MaxPool { k: k as i32 }, vec![x], vec![out]);
                out
            }
            (Op::Upsample { .. }, LayerParams::Resample(_)) => {
                let size = l.const_i32(
                    format!("{name}/size"),
                    &[s_out.h as i32, s_out.w as i32],
                    vec![2],
                );
                let out = l.act(name, [s_out.h, s_out.w, s_out.c], qo);
                l.tf.op(
                    OpKind::ResizeBilinear {
                        align_corners: true,
                    },
                    vec![x, size],
                    vec![out],
                );
                out
            }
            _ => bail!("node {i} ({name}): record does not match the graph"),
        };
        let out = l.result(i + 1, out);
        filter_scales.push(scales_here);
        l.tensor_of.push(out);
    }
    l.tf.outputs = graph.outputs().iter().map(|&t| l.tensor_of[t]).collect();
    Ok(Lowered {
        model: l.tf,
        tensor_of: l.tensor_of,
        filter_scales,
    })
}

fn qparams(q: TensorQuant) -> QuantParams {
    QuantParams {
        scale: q.scale,
        zero_point: q.zero_point,
    }
}

struct ConvArgs<'a> {
    name: &'a str,
    spec: ConvSpec,
    x: i32,
    hwc: [usize; 3],
    ohw: (usize, usize),
    /// OHWI int8 weights as bytes.
    weights: Vec<u8>,
    bias: Bias<'a>,
    scales: &'a [f32],
    qi: TensorQuant,
    qo: TensorQuant,
    act: Activation,
}

/// The node's whole kernel as one filter (OHWI) and its bias.
fn whole_kernel(l: &mut Lowering<'_>, a: &mut ConvArgs<'_>) -> (i32, i32) {
    let s = a.spec;
    let weights = std::mem::take(&mut a.weights);
    l.filter_bias(
        a.name,
        weights,
        [s.out_c, s.k, s.k, s.in_c],
        a.bias,
        a.scales,
        a.qi.scale,
    )
}

fn conv2d(l: &mut Lowering<'_>, mut a: ConvArgs<'_>) -> i32 {
    let s = a.spec;
    let (f, b) = whole_kernel(l, &mut a);
    let (input, padding) = match conv_padding(&s, a.hwc[0], a.hwc[1], a.ohw.0, a.ohw.1) {
        Pad::Same => (a.x, Padding::Same),
        Pad::Valid => (a.x, Padding::Valid),
        Pad::Explicit(p) => (l.pad(a.name, a.x, a.hwc, p, a.qi), Padding::Valid),
    };
    let out = l.act(a.name.to_string(), [a.ohw.0, a.ohw.1, s.out_c], a.qo);
    l.tf.op(
        OpKind::Conv2d {
            padding,
            stride: s.stride as i32,
            dilation: s.dilation as i32,
            act: a.act,
        },
        vec![input, f, b],
        vec![out],
    );
    out
}

/// Flips a `[o][ky][kx][i]` kernel in both spatial axes.
fn flip(w: &[u8], o_n: usize, k: usize, i_n: usize) -> Vec<u8> {
    let mut out = vec![0u8; w.len()];
    for o in 0..o_n {
        for ky in 0..k {
            for kx in 0..k {
                let d = ((o * k + ky) * k + kx) * i_n;
                let s = ((o * k + (k - 1 - ky)) * k + (k - 1 - kx)) * i_n;
                out[d..d + i_n].copy_from_slice(&w[s..s + i_n]);
            }
        }
    }
    out
}

/// A stride-1 transposed convolution is the convolution with the flipped kernel and
/// padding `k - 1 - pad`.
fn flipped_conv(l: &mut Lowering<'_>, a: ConvArgs<'_>) -> i32 {
    let s = a.spec;
    let weights = flip(&a.weights, s.out_c, s.k, s.in_c);
    let spec = ConvSpec {
        transposed: false,
        pad: s.k - 1 - s.pad,
        out_pad: 0,
        ..s
    };
    conv2d(l, ConvArgs { spec, weights, ..a })
}

/// `TRANSPOSE_CONV`; `SAME` when TFLite's crop is PyTorch's (and the output is `stride x`
/// the input, as Vela needs), else the full `VALID` output and a crop.
fn transpose_conv(l: &mut Lowering<'_>, mut a: ConvArgs<'_>) -> i32 {
    let s = a.spec;
    let (h, w) = (a.hwc[0], a.hwc[1]);
    let (oh, ow) = a.ohw;
    let (f, b) = whole_kernel(l, &mut a);
    let same = oh == h * s.stride
        && ow == w * s.stride
        && same_padding(oh, s.stride, s.k).1 == s.pad
        && same_padding(ow, s.stride, s.k).1 == s.pad;
    let act = a.act;
    let stride = s.stride as i32;
    if same {
        let shape = l.const_i32(
            format!("{}/output_shape", a.name),
            &[1, oh as i32, ow as i32, s.out_c as i32],
            vec![4],
        );
        let out = l.act(a.name.to_string(), [oh, ow, s.out_c], a.qo);
        l.tf.op(
            OpKind::TransposeConv {
                padding: Padding::Same,
                stride,
                act,
            },
            vec![shape, f, a.x, b],
            vec![out],
        );
        return out;
    }
    // The full output, (n - 1) s + k, or longer where PyTorch's output padding reaches past
    // it (those positions hold the bias alone, in both).
    let fh = ((h - 1) * s.stride + s.k).max(s.pad + oh);
    let fw = ((w - 1) * s.stride + s.k).max(s.pad + ow);
    let shape = l.const_i32(
        format!("{}/output_shape", a.name),
        &[1, fh as i32, fw as i32, s.out_c as i32],
        vec![4],
    );
    let full = l.act(format!("{}/full", a.name), [fh, fw, s.out_c], a.qo);
    l.tf.op(
        OpKind::TransposeConv {
            padding: Padding::Valid,
            stride,
            act,
        },
        vec![shape, f, a.x, b],
        vec![full],
    );
    l.crop(a.name, full, s.pad, (oh, ow), s.out_c, a.qo)
}

/// A transposed convolution of stride `s >= 3` (which Vela's `TRANSPOSE_CONV` does not
/// take) as its `s x s` stride phases: phase `(ry, rx)` of the full output is the
/// convolution of the input, padded by `K - 1` (`K = ceil(k / s)`), with the flipped
/// sub-kernel `w[ry + s j][rx + s i]`. The phases are interleaved with `RESHAPE` and
/// `CONCATENATION` and PyTorch's crop taken with `STRIDED_SLICE`. Every phase sums the
/// taps the transposed convolution sums, so the int8 results are the same.
fn phased_transpose_conv(l: &mut Lowering<'_>, a: ConvArgs<'_>) -> i32 {
    let s = a.spec;
    let st = s.stride;
    let kp = s.k.div_ceil(st);
    let (h, w, c_in) = (a.hwc[0], a.hwc[1], a.hwc[2]);
    let (mh, mw) = (h + kp - 1, w + kp - 1);
    let c = s.out_c;
    let padded = if kp > 1 {
        l.pad(a.name, a.x, a.hwc, kp - 1, a.qi)
    } else {
        a.x
    };
    let mut rows = Vec::with_capacity(st);
    for ry in 0..st {
        let mut phases = Vec::with_capacity(st);
        for rx in 0..st {
            // Sub-kernel [o][ty][tx][i] = w[o][ry + s (K-1-ty)][rx + s (K-1-tx)][i], zero
            // past the kernel.
            let mut sub = vec![0u8; c * kp * kp * c_in];
            for o in 0..c {
                for ty in 0..kp {
                    let ky = ry + st * (kp - 1 - ty);
                    if ky >= s.k {
                        continue;
                    }
                    for tx in 0..kp {
                        let kx = rx + st * (kp - 1 - tx);
                        if kx >= s.k {
                            continue;
                        }
                        let d = ((o * kp + ty) * kp + tx) * c_in;
                        let src = ((o * s.k + ky) * s.k + kx) * c_in;
                        sub[d..d + c_in].copy_from_slice(&a.weights[src..src + c_in]);
                    }
                }
            }
            let pname = format!("{}/phase{ry}{rx}", a.name);
            let (f, b) =
                l.filter_bias(&pname, sub, [c, kp, kp, c_in], a.bias, a.scales, a.qi.scale);
            let out = l.act(pname.clone(), [mh, mw, c], a.qo);
            l.tf.op(
                OpKind::Conv2d {
                    padding: Padding::Valid,
                    stride: 1,
                    dilation: 1,
                    act: a.act,
                },
                vec![padded, f, b],
                vec![out],
            );
            let flat = l.reshape(
                format!("{pname}/flat"),
                out,
                vec![1, (mh * mw) as i32, 1, c as i32],
                a.qo,
            );
            phases.push(flat);
        }
        // [1, mh*mw, s, c] is [1, mh, s*mw, c]: columns interleaved.
        let cat = l.act_shape(
            format!("{}/row{ry}/cat", a.name),
            vec![1, (mh * mw) as i32, st as i32, c as i32],
            a.qo,
        );
        l.tf.op(OpKind::Concat { axis: 2 }, phases, vec![cat]);
        let row = l.reshape(
            format!("{}/row{ry}", a.name),
            cat,
            vec![1, mh as i32, 1, (st * mw * c) as i32],
            a.qo,
        );
        rows.push(row);
    }
    // [1, mh, s, s*mw*c] is [1, s*mh, s*mw, c]: rows interleaved.
    let cat = l.act_shape(
        format!("{}/cat", a.name),
        vec![1, mh as i32, st as i32, (st * mw * c) as i32],
        a.qo,
    );
    l.tf.op(OpKind::Concat { axis: 2 }, rows, vec![cat]);
    let full = l.reshape(
        format!("{}/full", a.name),
        cat,
        vec![1, (st * mh) as i32, (st * mw) as i32, c as i32],
        a.qo,
    );
    l.crop(a.name, full, s.pad, a.ohw, c, a.qo)
}

#[allow(clippy::too_many_arguments)]
fn eca(
    l: &mut Lowering<'_>,
    name: &str,
    x: i32,
    hwc: [usize; 3],
    qi: TensorQuant,
    qo: TensorQuant,
    weights: &[i8],
    table: U16s<'_>,
    scalars: &eca_grasp::blob::Scalars,
) -> Result<i32> {
    let c = hwc[2];
    let k = weights.len();
    let step = recover_eca_step(table).ok_or_else(|| {
        anyhow!(
            "{name}: the gate table is not a sigmoid table (TFLite's LOGISTIC cannot express it)"
        )
    })?;
    let words = scalars.as_slice();
    if words.len() < 4 {
        bail!("{name}: ECA record without its index rescale");
    }
    let index = Rescale::new(words[2], words[3]).to_real();
    let wide = l.dtype == DType::Int16;
    // TFLite's Conv1d multiplier is mean_scale * w_scale / logit_scale with the mean in the
    // input's quantization. The blob's index multiplier is in_scale * w_scale / (2^F step)
    // for int8 (the means with F fraction bits, the index in table steps), and
    // in_scale * w_scale * 2^8 / step for int16 (integer means, the index in 1/256 steps).
    let (w_scale, logit_scale) = if wide {
        let frac = f64::from(1u32 << eca_grasp::kernels::wide::WIDE_ECA_INDEX_BITS);
        // int16 logits covering the table's reach, +-128 steps.
        (
            (index * step / (frac * f64::from(qi.scale))) as f32,
            (128.0 * step / 32767.0) as f32,
        )
    } else {
        let frac = f64::from(1u32 << ECA_MEAN_FRAC_BITS);
        (
            (frac * index * step / f64::from(qi.scale)) as f32,
            step as f32,
        )
    };
    if !(w_scale.is_finite() && w_scale > 0.0 && logit_scale.is_finite() && logit_scale > 0.0) {
        bail!("{name}: ECA scales out of range");
    }
    let axes = l.const_i32(format!("{name}/axes"), &[1, 2], vec![2]);
    let mean = l.act(format!("{name}/mean"), [1, 1, c], qi);
    l.tf.op(OpKind::Mean { keep_dims: true }, vec![x, axes], vec![mean]);
    let row = l.reshape(format!("{name}/means"), mean, vec![1, 1, c as i32, 1], qi);
    let (f, b) = l.filter_bias(
        &format!("{name}/conv1d"),
        bytemuck::cast_slice(weights).to_vec(),
        [1, 1, k, 1],
        if wide {
            Bias::I64(&[0])
        } else {
            Bias::I32(&[0])
        },
        &[w_scale],
        qi.scale,
    );
    let logit_q = TensorQuant {
        scale: logit_scale,
        zero_point: 0,
    };
    let logits = l.act_shape(format!("{name}/conv1d"), vec![1, 1, c as i32, 1], logit_q);
    l.tf.op(
        OpKind::Conv2d {
            padding: Padding::Same,
            stride: 1,
            dilation: 1,
            act: Activation::None,
        },
        vec![row, f, b],
        vec![logits],
    );
    let logits = l.reshape(
        format!("{name}/logits"),
        logits,
        vec![1, 1, 1, c as i32],
        logit_q,
    );
    // LOGISTIC's fixed output quantization: 1/256 at zero point -128 (int8), 1/32768 at 0
    // (int16).
    let gate_q = if wide {
        TensorQuant {
            scale: 1.0 / 32768.0,
            zero_point: 0,
        }
    } else {
        TensorQuant {
            scale: 1.0 / 256.0,
            zero_point: -128,
        }
    };
    let gates = l.act(format!("{name}/gate"), [1, 1, c], gate_q);
    l.tf.op(OpKind::Logistic, vec![logits], vec![gates]);
    let out = l.act(name.to_string(), hwc, qo);
    l.tf.op(OpKind::Mul, vec![x, gates], vec![out]);
    Ok(out)
}
