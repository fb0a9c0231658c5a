//! A small in-memory TFLite model (tensors, constant data, operators) and its serialization
//! to and from the flatbuffer (schema version 3) through the code [`planus`] generated from
//! TensorFlow's `schema.fbs` (see `generated.rs`).
//!
//! Only what the exporter writes is modelled: int8 and int32 tensors, per-tensor and
//! per-axis affine quantization, and the dozen builtin operators the grasp networks lower
//! to. [`TfModel::to_bytes`] and [`TfModel::from_bytes`] are inverses on those models;
//! reading goes through planus's verifying accessors, so a file that reads back passed the
//! flatbuffers verifier.

use anyhow::{bail, Context, Result};

use tflite_schema::planus;
use tflite_schema::planus::ReadAsRoot;
use tflite_schema::tflite as fb;

/// Element type of a tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    /// Quantized activations and weights.
    Int8,
    /// Quantized activations of a 16x8 model (int16 activations, int8 weights).
    Int16,
    /// Biases and shape / axis / padding operands.
    Int32,
    /// Biases of a 16x8 convolution.
    Int64,
}

/// Affine quantization: `real = scale * (q - zero_point)`, per tensor (one entry) or per
/// channel along `axis`.
#[derive(Clone, Debug, PartialEq)]
pub struct Quant {
    /// One scale per tensor, or per channel.
    pub scale: Vec<f32>,
    /// The zero points (as many as `scale`).
    pub zero_point: Vec<i64>,
    /// The quantized dimension of a per-channel tensor (0 for per-tensor).
    pub axis: i32,
}

impl Quant {
    /// Per-tensor quantization.
    pub fn tensor(scale: f32, zero_point: i32) -> Quant {
        Quant {
            scale: vec![scale],
            zero_point: vec![i64::from(zero_point)],
            axis: 0,
        }
    }

    /// Symmetric per-channel quantization along `axis` (zero points 0).
    pub fn channels(scale: Vec<f32>, axis: i32) -> Quant {
        let zero_point = vec![0; scale.len()];
        Quant {
            scale,
            zero_point,
            axis,
        }
    }
}

/// One tensor of the subgraph.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// Debug name (the graph's tensor label where there is one).
    pub name: String,
    /// NHWC shape (or the operand's own shape).
    pub shape: Vec<i32>,
    /// Element type.
    pub dtype: DType,
    /// Constant data (little-endian), `None` for activations.
    pub data: Option<Vec<u8>>,
    /// Quantization, `None` for int32 operands that are not biases.
    pub quant: Option<Quant>,
}

/// TFLite padding modes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Padding {
    /// `SAME`.
    Same,
    /// `VALID`.
    Valid,
}

/// Fused activations the exporter uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// None: clamp to the int8 range.
    None,
    /// ReLU: clamp below at the output's zero point.
    Relu,
}

/// The operators the exporter writes, with their options.
#[derive(Clone, Debug, PartialEq)]
pub enum OpKind {
    /// `CONV_2D`: inputs input, filter (OHWI), bias.
    Conv2d {
        /// Padding mode.
        padding: Padding,
        /// Stride (both axes).
        stride: i32,
        /// Dilation (both axes).
        dilation: i32,
        /// Fused activation.
        act: Activation,
    },
    /// `TRANSPOSE_CONV`: inputs output_shape, filter (OHWI), input, bias.
    TransposeConv {
        /// Padding mode.
        padding: Padding,
        /// Stride (both axes).
        stride: i32,
        /// Fused activation.
        act: Activation,
    },
    /// `ADD` (no activation).
    Add,
    /// `MUL` (no activation).
    Mul,
    /// `MEAN` over the axes operand.
    Mean {
        /// Keep the reduced dimensions as 1.
        keep_dims: bool,
    },
    /// `LOGISTIC`.
    Logistic,
    /// `RESHAPE`: inputs input, shape.
    Reshape {
        /// The new shape (also given as the constant second input).
        new_shape: Vec<i32>,
    },
    /// `MAX_POOL_2D`, VALID, window = stride.
    MaxPool {
        /// Window and stride.
        k: i32,
    },
    /// `RESIZE_BILINEAR`: inputs input, size.
    ResizeBilinear {
        /// `align_corners`.
        align_corners: bool,
    },
    /// `PAD`: inputs input, paddings (`[4, 2]` int32).
    Pad,
    /// `STRIDED_SLICE`: inputs input, begin, end, strides.
    StridedSlice,
    /// `CONCATENATION` along `axis`.
    Concat {
        /// The axis.
        axis: i32,
    },
    /// `QUANTIZE` of a quantized tensor to another type (int8 to int16 or back).
    Quantize,
}

impl OpKind {
    /// The builtin operator and the version the exporter declares for int8 operands.
    fn builtin(&self) -> (fb::BuiltinOperator, i32) {
        use fb::BuiltinOperator as B;
        match self {
            // Per-channel int8 (version 3); dilation needs 2.
            OpKind::Conv2d { .. } => (B::Conv2d, 3),
            // Per-channel int8 is version 3; a fused activation needs 4.
            OpKind::TransposeConv { act, .. } => (
                B::TransposeConv,
                if *act == Activation::None { 3 } else { 4 },
            ),
            OpKind::Add => (B::Add, 2),
            OpKind::Mul => (B::Mul, 2),
            OpKind::Mean { .. } => (B::Mean, 2),
            OpKind::Logistic => (B::Logistic, 2),
            OpKind::Reshape { .. } => (B::Reshape, 1),
            OpKind::MaxPool { .. } => (B::MaxPool2d, 2),
            OpKind::ResizeBilinear { .. } => (B::ResizeBilinear, 2),
            OpKind::Pad => (B::Pad, 2),
            OpKind::StridedSlice => (B::StridedSlice, 2),
            OpKind::Concat { .. } => (B::Concatenation, 2),
            OpKind::Quantize => (B::Quantize, 2),
        }
    }

    /// The TFLite operator name (`CONV_2D`), for reports.
    pub fn name(&self) -> &'static str {
        match self {
            OpKind::Conv2d { .. } => "CONV_2D",
            OpKind::TransposeConv { .. } => "TRANSPOSE_CONV",
            OpKind::Add => "ADD",
            OpKind::Mul => "MUL",
            OpKind::Mean { .. } => "MEAN",
            OpKind::Logistic => "LOGISTIC",
            OpKind::Reshape { .. } => "RESHAPE",
            OpKind::MaxPool { .. } => "MAX_POOL_2D",
            OpKind::ResizeBilinear { .. } => "RESIZE_BILINEAR",
            OpKind::Pad => "PAD",
            OpKind::StridedSlice => "STRIDED_SLICE",
            OpKind::Concat { .. } => "CONCATENATION",
            OpKind::Quantize => "QUANTIZE",
        }
    }
}

/// One operator: its kind and its input / output tensor indices.
#[derive(Clone, Debug, PartialEq)]
pub struct Operator {
    /// What it computes.
    pub kind: OpKind,
    /// Input tensors (indices into [`TfModel::tensors`]).
    pub inputs: Vec<i32>,
    /// Output tensors.
    pub outputs: Vec<i32>,
}

/// A single-subgraph TFLite model.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TfModel {
    /// Every tensor, constants included.
    pub tensors: Vec<Tensor>,
    /// Operators in execution order.
    pub operators: Vec<Operator>,
    /// Subgraph inputs.
    pub inputs: Vec<i32>,
    /// Subgraph outputs.
    pub outputs: Vec<i32>,
    /// The model's description string.
    pub description: String,
}

fn padding_fb(p: Padding) -> fb::Padding {
    match p {
        Padding::Same => fb::Padding::Same,
        Padding::Valid => fb::Padding::Valid,
    }
}

fn act_fb(a: Activation) -> fb::ActivationFunctionType {
    match a {
        Activation::None => fb::ActivationFunctionType::None,
        Activation::Relu => fb::ActivationFunctionType::Relu,
    }
}

impl TfModel {
    /// Adds a tensor, returning its index.
    pub fn push(&mut self, t: Tensor) -> i32 {
        self.tensors.push(t);
        (self.tensors.len() - 1) as i32
    }

    /// Adds an operator.
    pub fn op(&mut self, kind: OpKind, inputs: Vec<i32>, outputs: Vec<i32>) {
        self.operators.push(Operator {
            kind,
            inputs,
            outputs,
        });
    }

    /// Serializes the model as a TFLite flatbuffer (file identifier `TFL3`, schema
    /// version 3). Buffer 0 is the empty buffer; every constant tensor has its own.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut buffers = vec![fb::Buffer::default()];
        let mut tensors = Vec::with_capacity(self.tensors.len());
        for t in &self.tensors {
            let buffer = match &t.data {
                Some(d) => {
                    buffers.push(fb::Buffer {
                        data: Some(d.clone()),
                    });
                    (buffers.len() - 1) as u32
                }
                None => 0,
            };
            tensors.push(fb::Tensor {
                shape: Some(t.shape.clone()),
                type_: match t.dtype {
                    DType::Int8 => fb::TensorType::Int8,
                    DType::Int16 => fb::TensorType::Int16,
                    DType::Int32 => fb::TensorType::Int32,
                    DType::Int64 => fb::TensorType::Int64,
                },
                buffer,
                name: Some(t.name.clone()),
                quantization: t.quant.as_ref().map(|q| {
                    Box::new(fb::QuantizationParameters {
                        scale: Some(q.scale.clone()),
                        zero_point: Some(q.zero_point.clone()),
                        quantized_dimension: q.axis,
                        ..Default::default()
                    })
                }),
                ..Default::default()
            });
        }
        let mut codes: Vec<(fb::BuiltinOperator, i32)> = Vec::new();
        let mut operators = Vec::with_capacity(self.operators.len());
        for op in &self.operators {
            let code = op.kind.builtin();
            let index = match codes.iter().position(|c| *c == code) {
                Some(i) => i,
                None => {
                    codes.push(code);
                    codes.len() - 1
                }
            };
            operators.push(fb::Operator {
                opcode_index: index as u32,
                inputs: Some(op.inputs.clone()),
                outputs: Some(op.outputs.clone()),
                builtin_options: builtin_options(&op.kind),
                ..Default::default()
            });
        }
        let operator_codes = codes
            .iter()
            .map(|&(code, version)| fb::OperatorCode {
                // Codes below 127 are also written to the deprecated 8-bit field, as the
                // converter does, for readers older than schema 3a.
                deprecated_builtin_code: (code as i32).min(127) as i8,
                builtin_code: code,
                version,
                custom_code: None,
            })
            .collect();
        let model = fb::Model {
            version: 3,
            operator_codes: Some(operator_codes),
            subgraphs: Some(vec![fb::SubGraph {
                tensors: Some(tensors),
                inputs: Some(self.inputs.clone()),
                outputs: Some(self.outputs.clone()),
                operators: Some(operators),
                name: Some("main".into()),
            }]),
            description: Some(self.description.clone()),
            buffers: Some(buffers),
            ..Default::default()
        };
        let mut builder = planus::Builder::new();
        let mut bytes = builder.finish(&model, Some(*b"TFL3")).to_vec();
        // planus 1.3 writes the identifier at bytes 0..4 and the root offset (relative to
        // byte 4) at 4..8; the FlatBuffers format (and every TFLite reader) has the root
        // offset at 0 and the identifier at 4. Swap them, the offset now counted from 0.
        let rel = u32::from_le_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]);
        bytes[0..4].copy_from_slice(&(rel + 4).to_le_bytes());
        bytes[4..8].copy_from_slice(b"TFL3");
        bytes
    }

    /// Reads a model back (through the verifying accessors): the tensors, operators and
    /// subgraph inputs and outputs, as far as this module models them. Anything else (a
    /// second subgraph, an operator or type the exporter never writes) is an error.
    pub fn from_bytes(bytes: &[u8]) -> Result<TfModel> {
        if bytes.len() < 8 || &bytes[4..8] != b"TFL3" {
            bail!("not a TFLite flatbuffer (no TFL3 identifier)");
        }
        let model = fb::ModelRef::read_as_root(bytes).context("flatbuffer verification")?;
        if model.version()? != 3 {
            bail!("schema version {} (expected 3)", model.version()?);
        }
        let codes: Vec<(fb::BuiltinOperator, i32)> = model
            .operator_codes()?
            .context("no operator codes")?
            .iter()
            .map(|c| -> Result<_> {
                let c = c?;
                Ok((c.builtin_code()?, c.version()?))
            })
            .collect::<Result<_>>()?;
        let buffers = model.buffers()?.context("no buffers")?;
        let subgraphs = model.subgraphs()?.context("no subgraphs")?;
        if subgraphs.len() != 1 {
            bail!("{} subgraphs (expected 1)", subgraphs.len());
        }
        let sg = subgraphs.get(0).context("no subgraph")??;
        let mut out = TfModel {
            description: model.description()?.unwrap_or("").to_string(),
            ..Default::default()
        };
        for t in sg.tensors()?.context("no tensors")?.iter() {
            let t = t?;
            let dtype = match t.type_()? {
                fb::TensorType::Int8 => DType::Int8,
                fb::TensorType::Int16 => DType::Int16,
                fb::TensorType::Int32 => DType::Int32,
                fb::TensorType::Int64 => DType::Int64,
                other => bail!("tensor type {other:?}"),
            };
            let buffer = t.buffer()? as usize;
            let data = if buffer == 0 {
                None
            } else {
                let b = buffers.get(buffer).context("buffer index out of range")??;
                Some(b.data()?.context("constant buffer without data")?.to_vec())
            };
            let quant = match t.quantization()? {
                None => None,
                Some(q) => Some(Quant {
                    scale: q.scale()?.map(|v| v.iter().collect()).unwrap_or_default(),
                    zero_point: q
                        .zero_point()?
                        .map(|v| v.iter().collect())
                        .unwrap_or_default(),
                    axis: q.quantized_dimension()?,
                }),
            };
            out.tensors.push(Tensor {
                name: t.name()?.unwrap_or("").to_string(),
                shape: t.shape()?.map(|v| v.iter().collect()).unwrap_or_default(),
                dtype,
                data,
                quant,
            });
        }
        for op in sg.operators()?.context("no operators")?.iter() {
            let op = op?;
            let (code, _) = *codes
                .get(op.opcode_index()? as usize)
                .context("opcode index out of range")?;
            let inputs: Vec<i32> = op.inputs()?.map(|v| v.iter().collect()).unwrap_or_default();
            let outputs: Vec<i32> = op
                .outputs()?
                .map(|v| v.iter().collect())
                .unwrap_or_default();
            let kind = read_kind(code, op.builtin_options()?, &inputs, &out.tensors)?;
            out.operators.push(Operator {
                kind,
                inputs,
                outputs,
            });
        }
        out.inputs = sg.inputs()?.map(|v| v.iter().collect()).unwrap_or_default();
        out.outputs = sg
            .outputs()?
            .map(|v| v.iter().collect())
            .unwrap_or_default();
        Ok(out)
    }
}

fn builtin_options(kind: &OpKind) -> Option<fb::BuiltinOptions> {
    use fb::BuiltinOptions as O;
    Some(match kind {
        OpKind::Conv2d {
            padding,
            stride,
            dilation,
            act,
        } => O::Conv2DOptions(Box::new(fb::Conv2DOptions {
            padding: padding_fb(*padding),
            stride_w: *stride,
            stride_h: *stride,
            fused_activation_function: act_fb(*act),
            dilation_w_factor: *dilation,
            dilation_h_factor: *dilation,
        })),
        OpKind::TransposeConv {
            padding,
            stride,
            act,
        } => O::TransposeConvOptions(Box::new(fb::TransposeConvOptions {
            padding: padding_fb(*padding),
            stride_w: *stride,
            stride_h: *stride,
            fused_activation_function: act_fb(*act),
        })),
        // TFLite's general int16 ADD (the runtime's recipe), never its power-of-two-scale
        // special case (int8 ignores the flag).
        OpKind::Add => O::AddOptions(Box::new(fb::AddOptions {
            pot_scale_int16: false,
            ..Default::default()
        })),
        OpKind::Mul => O::MulOptions(Box::default()),
        OpKind::Mean { keep_dims } => O::ReducerOptions(Box::new(fb::ReducerOptions {
            keep_dims: *keep_dims,
        })),
        OpKind::Logistic | OpKind::Quantize => return None,
        OpKind::Reshape { new_shape } => O::ReshapeOptions(Box::new(fb::ReshapeOptions {
            new_shape: Some(new_shape.clone()),
        })),
        OpKind::MaxPool { k } => O::Pool2DOptions(Box::new(fb::Pool2DOptions {
            padding: fb::Padding::Valid,
            stride_w: *k,
            stride_h: *k,
            filter_width: *k,
            filter_height: *k,
            fused_activation_function: fb::ActivationFunctionType::None,
        })),
        OpKind::ResizeBilinear { align_corners } => {
            O::ResizeBilinearOptions(Box::new(fb::ResizeBilinearOptions {
                align_corners: *align_corners,
                half_pixel_centers: false,
            }))
        }
        OpKind::Pad => O::PadOptions(Box::default()),
        OpKind::StridedSlice => O::StridedSliceOptions(Box::default()),
        OpKind::Concat { axis } => O::ConcatenationOptions(Box::new(fb::ConcatenationOptions {
            axis: *axis,
            fused_activation_function: fb::ActivationFunctionType::None,
        })),
    })
}

fn padding_of(p: fb::Padding) -> Result<Padding> {
    Ok(match p {
        fb::Padding::Same => Padding::Same,
        fb::Padding::Valid => Padding::Valid,
        #[allow(unreachable_patterns)]
        other => bail!("padding {other:?}"),
    })
}

fn act_of(a: fb::ActivationFunctionType) -> Result<Activation> {
    Ok(match a {
        fb::ActivationFunctionType::None => Activation::None,
        fb::ActivationFunctionType::Relu => Activation::Relu,
        other => bail!("fused activation {other:?}"),
    })
}

fn read_kind(
    code: fb::BuiltinOperator,
    options: Option<fb::BuiltinOptionsRef<'_>>,
    inputs: &[i32],
    tensors: &[Tensor],
) -> Result<OpKind> {
    use fb::BuiltinOperator as B;
    use fb::BuiltinOptionsRef as R;
    Ok(match (code, options) {
        (B::Conv2d, Some(R::Conv2DOptions(o))) => {
            if o.stride_w()? != o.stride_h()? || o.dilation_w_factor()? != o.dilation_h_factor()? {
                bail!("CONV_2D with unequal strides or dilations");
            }
            OpKind::Conv2d {
                padding: padding_of(o.padding()?)?,
                stride: o.stride_w()?,
                dilation: o.dilation_w_factor()?,
                act: act_of(o.fused_activation_function()?)?,
            }
        }
        (B::TransposeConv, Some(R::TransposeConvOptions(o))) => {
            if o.stride_w()? != o.stride_h()? {
                bail!("TRANSPOSE_CONV with unequal strides");
            }
            OpKind::TransposeConv {
                padding: padding_of(o.padding()?)?,
                stride: o.stride_w()?,
                act: act_of(o.fused_activation_function()?)?,
            }
        }
        (B::Add, _) => OpKind::Add,
        (B::Mul, _) => OpKind::Mul,
        (B::Mean, Some(R::ReducerOptions(o))) => OpKind::Mean {
            keep_dims: o.keep_dims()?,
        },
        (B::Logistic, _) => OpKind::Logistic,
        (B::Reshape, _) => {
            let shape = inputs
                .get(1)
                .and_then(|&i| tensors.get(i as usize))
                .and_then(|t| t.data.as_ref())
                .context("RESHAPE without a constant shape")?;
            OpKind::Reshape {
                new_shape: shape
                    .chunks_exact(4)
                    .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
            }
        }
        (B::MaxPool2d, Some(R::Pool2DOptions(o))) => OpKind::MaxPool {
            k: o.filter_width()?,
        },
        (B::ResizeBilinear, Some(R::ResizeBilinearOptions(o))) => OpKind::ResizeBilinear {
            align_corners: o.align_corners()?,
        },
        (B::Pad, _) => OpKind::Pad,
        (B::StridedSlice, _) => OpKind::StridedSlice,
        (B::Concatenation, Some(R::ConcatenationOptions(o))) => OpKind::Concat { axis: o.axis()? },
        (B::Quantize, _) => OpKind::Quantize,
        (code, _) => bail!("operator {code:?} is not one the exporter writes"),
    })
}
