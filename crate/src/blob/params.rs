//! The kernel parameters of a model's records, built in one place: the runners
//! ([`crate::runner`], [`crate::stream`]) hand these to the kernels, and
//! [`Model::from_bytes`] runs each kernel's own validation on exactly these values
//! ([`validate_params`]). So "the blob parses" implies "no kernel refuses a parameter": the
//! parse-time check and the run-time check are the same function on the same values.

use super::{BlobError, ConvLayer, EcaLayer, LayerParams, Model, TensorQuant};
use crate::graph::Op;
use crate::kernels::wide::{
    CheckedWideConv, ConvBias, WideAdd, WideConv, WideEca, WideKernel, WideStage,
};
use crate::kernels::{
    AddParams, Buffer, ConvGeometry, ConvParams, EcaParams, EcaScalars, KernelError, OutputStage,
    ResampleGeometry,
};
use crate::quant::Rescale;

/// Tensor `t`'s quantization (every tensor has one in a validated model).
fn quant(model: &Model<'_>, t: usize) -> TensorQuant {
    model.tensor_quant(t).unwrap_or(TensorQuant {
        scale: 1.0,
        zero_point: 0,
    })
}

/// The kernel parameters of convolution node `i` (record `c`): geometry from the graph,
/// zero points from the tensor table, everything else from the record.
pub(crate) fn conv_params<'m>(
    model: &Model<'m>,
    i: usize,
    c: &ConvLayer<'m>,
) -> Result<ConvParams<'m>, KernelError> {
    let graph = model.graph();
    let node = graph.node(i);
    let spec = match node.op {
        Op::Conv { spec, .. } => spec,
        _ => c.spec,
    };
    Ok(ConvParams {
        geometry: ConvGeometry::new(spec, graph.shape(node.inputs[0]))?,
        weights: c.weights,
        layout: c.layout,
        bias: c.bias,
        multiplier: c.multiplier,
        shift: c.shift,
        input_zero_point: quant(model, node.inputs[0]).zero_point,
        output: OutputStage {
            zero_point: quant(model, i + 1).zero_point,
            min: c.act_min as i32,
            max: c.act_max as i32,
        },
    })
}

/// The kernel parameters of an ECA record (its scalars are [`EcaScalars::to_words`]).
pub(crate) fn eca_params<'m>(e: &EcaLayer<'m>) -> EcaParams<'m> {
    let mut words = [0i32; EcaScalars::WORDS];
    for (w, s) in words.iter_mut().zip(e.scalars.as_slice()) {
        *w = *s;
    }
    EcaParams {
        scalars: EcaScalars::from_words(words),
        weights: e.weights,
        table: e.table,
    }
}

/// The kernel parameters of addition node `i` (record `a`): rescales and left shift from the
/// record, zero points from the tensor table.
pub(crate) fn add_params(model: &Model<'_>, i: usize, a: &super::AddLayer) -> AddParams {
    let node = model.graph().node(i);
    let zp = |t| quant(model, t).zero_point;
    let mut words = [0i32; AddParams::WORDS];
    for (w, s) in words.iter_mut().zip(a.scalars.as_slice()) {
        *w = *s;
    }
    AddParams::from_words(words, [zp(node.inputs[0]), zp(node.inputs[1]), zp(i + 1)])
}

/// The geometry of pooling or upsampling node `i`, from the graph.
pub(crate) fn resample_geometry(
    model: &Model<'_>,
    i: usize,
) -> Result<ResampleGeometry, KernelError> {
    let graph = model.graph();
    match ResampleGeometry::for_node(graph, i) {
        Some(g) => g,
        None => Err(KernelError::Row {
            row: i,
            rows: graph.len(),
        }),
    }
}

/// The int16 kernel of node `i` (one of whose tensors is int16), built from the record, the
/// graph and the tensor table as for [`conv_params`]; an ECA, pooling or upsampling whose
/// output precision is not its input's is [`KernelError::Precision`].
pub(crate) fn wide_kernel<'m>(model: &Model<'m>, i: usize) -> Result<WideKernel<'m>, KernelError> {
    let graph = model.graph();
    let node = graph.node(i);
    let missing = KernelError::Row {
        row: i,
        rows: graph.len(),
    };
    let layer = model.layer(i).ok_or(missing)?;
    let (a, out) = (node.inputs[0], i + 1);
    let (pa, po) = (model.precision(a), model.precision(out));
    // An ECA, pooling or upsampling keeps its input's precision (so both are int16 here).
    let same = || {
        if po == pa {
            Ok(())
        } else {
            Err(KernelError::Precision {
                of: Buffer::Output,
                found: po,
                expected: pa,
            })
        }
    };
    match (node.op, layer.params()) {
        (Op::Conv { spec, .. }, LayerParams::Conv(c)) => {
            Ok(WideKernel::Conv(CheckedWideConv::new(WideConv {
                geometry: ConvGeometry::new(spec, graph.shape(a))?,
                weights: c.weights,
                layout: c.layout,
                bias: if model.conv_sums_wide(i) {
                    ConvBias::Int64(c.bias64)
                } else {
                    ConvBias::Int32(c.bias)
                },
                multiplier: c.multiplier,
                shift: c.shift,
                input: pa,
                input_zero_point: quant(model, a).zero_point,
                output: WideStage {
                    precision: po,
                    zero_point: quant(model, out).zero_point,
                    min: c.scalars.get_or_zero(0),
                    max: c.scalars.get_or_zero(1),
                },
            })?))
        }
        (Op::Eca { .. }, LayerParams::Eca(e)) => {
            same()?;
            let p = eca_params(&e);
            Ok(WideKernel::Eca {
                params: WideEca {
                    scalars: p.scalars,
                    weights: p.weights,
                    table: p.table,
                },
                shape: node.out_shape,
            })
        }
        (Op::Add, LayerParams::Add(r)) => {
            let b = node.inputs[1];
            Ok(WideKernel::Add {
                params: WideAdd {
                    a_precision: pa,
                    a_zero_point: quant(model, a).zero_point,
                    a: Rescale::new(r.in1_multiplier, r.in1_shift),
                    b_precision: model.precision(b),
                    b_zero_point: quant(model, b).zero_point,
                    b: Rescale::new(r.in2_multiplier, r.in2_shift),
                    left_shift: r.left_shift,
                    rescale: Rescale::new(r.out_multiplier, r.out_shift),
                    output: WideStage::none(po, quant(model, out).zero_point),
                },
                len: node.out_shape.len(),
            })
        }
        (Op::MaxPool { .. } | Op::Upsample { .. }, LayerParams::Resample(_)) => {
            same()?;
            Ok(WideKernel::Resample(resample_geometry(model, i)?))
        }
        _ => Err(missing),
    }
}

/// Checks node `i`'s int16 kernel as the runners will run it.
fn validate_wide(model: &Model<'_>, i: usize) -> Result<(), KernelError> {
    match wide_kernel(model, i)? {
        // Checked when it was built.
        WideKernel::Conv(_) => Ok(()),
        WideKernel::Eca { params, shape } => params.validate(shape),
        WideKernel::Add { params, .. } => params.validate(),
        WideKernel::Resample(g) => g.validate(g.input_len(), g.output_len()),
    }
}

/// The parse-time half of the invariant: every record's kernel parameters, built as the
/// runners build them, pass the kernel's own validation for the node's graph shapes; ECA
/// zero points (stored in the record and in the tensor table) agree; a ReLU conv does not
/// clamp below its output zero point. Runs after the structural checks (op, counts, section
/// lengths), so every view it reads is complete.
pub(super) fn validate_params(model: &Model<'_>) -> Result<(), BlobError> {
    let graph = model.graph();
    for (i, node) in graph.nodes().iter().enumerate() {
        let err = |error| BlobError::Parameter { node: i, error };
        let layer = model.layer(i).ok_or(BlobError::NodeCount {
            found: i,
            expected: graph.len(),
        })?;
        if model.node_is_wide(i) {
            validate_wide(model, i).map_err(|error| match error {
                // An ECA, pooling or upsampling that changes precision: a tensor-table fault.
                KernelError::Precision {
                    of,
                    found,
                    expected,
                } if !matches!(node.op, Op::Conv { .. } | Op::Add) => {
                    BlobError::PrecisionMismatch {
                        tensor: if of == Buffer::Input {
                            node.inputs[0]
                        } else {
                            i + 1
                        },
                        found,
                        expected,
                    }
                }
                error => err(error),
            })?;
        }
        match (node.op, layer.params()) {
            (Op::Conv { relu, .. }, LayerParams::Conv(c)) if model.node_is_wide(i) => {
                let (min, zero_point) = (c.scalars.get_or_zero(0), quant(model, i + 1).zero_point);
                if relu && min < zero_point {
                    return Err(BlobError::ReluFloor {
                        node: i,
                        act_min: min,
                        zero_point,
                    });
                }
            }
            (Op::Conv { spec, relu, .. }, LayerParams::Conv(c)) => {
                // The raw clamp scalars (the view saturates them to i8).
                let (min, max) = (c.scalars.get_or_zero(0), c.scalars.get_or_zero(1));
                let zero_point = quant(model, i + 1).zero_point;
                OutputStage {
                    zero_point,
                    min,
                    max,
                }
                .validate()
                .map_err(err)?;
                if relu && min < zero_point {
                    return Err(BlobError::ReluFloor {
                        node: i,
                        act_min: min,
                        zero_point,
                    });
                }
                let p = conv_params(model, i, &c).map_err(err)?;
                let g = p.geometry;
                p.validate(spec.transposed, g.input_len(), g.output_len())
                    .map_err(err)?;
            }
            (Op::Eca { .. }, LayerParams::Eca(e)) => {
                let p = eca_params(&e);
                let shape = node.out_shape;
                let len = shape.c.saturating_mul(shape.h).saturating_mul(shape.w);
                if !model.node_is_wide(i) {
                    p.validate(shape, len, len).map_err(err)?;
                }
                let s = p.scalars;
                for (scalar, found, tensor) in [
                    (0, s.input_zero_point, node.inputs[0]),
                    (1, s.output_zero_point, i + 1),
                ] {
                    let expected = quant(model, tensor).zero_point;
                    if found != expected {
                        return Err(BlobError::ZeroPointMismatch {
                            node: i,
                            scalar,
                            tensor,
                            found,
                            expected,
                        });
                    }
                }
            }
            (Op::Add, LayerParams::Add(_)) if model.node_is_wide(i) => {}
            (Op::Add, LayerParams::Add(a)) => {
                add_params(model, i, &a).validate().map_err(err)?;
            }
            (Op::MaxPool { .. } | Op::Upsample { .. }, LayerParams::Resample(_)) => {
                let g = resample_geometry(model, i).map_err(err)?;
                g.validate(g.input_len(), g.output_len()).map_err(err)?;
                let (input, output) = (quant(model, node.inputs[0]), quant(model, i + 1));
                if input != output {
                    return Err(BlobError::QuantMismatch {
                        node: i,
                        input: node.inputs[0],
                        output: i + 1,
                    });
                }
            }
            // The structural checks made every record's op its node's.
            (op, _) => {
                let expected = super::LayerOp::of(&op);
                return Err(BlobError::OpMismatch {
                    node: i,
                    found: layer.op(),
                    expected,
                });
            }
        }
    }
    Ok(())
}
