//! The f32 reference forward pass of the [`Graph`], the ground truth the int8 path is checked
//! against (itself checked against PyTorch golden outputs).
//!
//! BatchNorm (eps `1e-5`) is folded into the convolution it follows when the model is built;
//! [`FloatModel::conv_params`] exposes exactly the folded weights the quantizer quantizes.
//! Convolutions run as tiled im2col + sgemm (`matrixmultiply` through `ndarray`'s safe API),
//! transposed convolutions as `stride^2` sub-pixel phases of the same kind, all parallel with
//! rayon over row tiles (each tile's buffers are bounded, about 8 MiB per thread). At
//! 224 x 224 with 2 threads, ECA-GraspNet C = 32 (10 GMAC) costs about 250 ms of CPU time per
//! frame.
//!
//! ```
//! use eca_grasp::float_ref::{FloatModel, StateDict, Tensor};
//! use eca_grasp::graph::{Arch, Graph, NetSpec};
//! let g = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 8, 32, 32))?;
//! let model = FloatModel::new(g, &StateDict::random(&g, 7))?;
//! let out = model.forward(&Tensor::random(g.input_shape(), 1, -1.0, 1.0))?;
//! assert_eq!(out.pos.shape, g.output_shape());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod ops;
mod state_dict;
#[cfg(test)]
mod tests;

use std::fmt;
use std::vec;
use std::vec::Vec;

use crate::graph::{ConvSpec, Graph, Head, Op, Shape, TensorId};

pub use state_dict::{Entry, ParamError, Rng, StateDict};

/// BatchNorm epsilon (PyTorch's default, used by every model of the family).
pub const BN_EPS: f64 = 1e-5;

/// A `c x h x w` f32 tensor (batch 1, NCHW order: `data[(c * h + y) * w + x]`).
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// Its shape.
    pub shape: Shape,
    /// `shape.len()` elements, channel-major.
    pub data: Vec<f32>,
}

impl Tensor {
    /// A tensor of `shape` holding `data`; fails when the element count differs.
    pub fn new(shape: Shape, data: Vec<f32>) -> Result<Tensor, ForwardError> {
        if data.len() != shape.len() {
            return Err(ForwardError::DataLength {
                shape,
                len: data.len(),
            });
        }
        Ok(Tensor { shape, data })
    }

    /// A tensor of zeros.
    pub fn zeros(shape: Shape) -> Tensor {
        Tensor {
            shape,
            data: vec![0.0; shape.len()],
        }
    }

    /// A tensor whose element `(c, y, x)` is `f(c, y, x)`.
    pub fn from_fn(shape: Shape, mut f: impl FnMut(usize, usize, usize) -> f32) -> Tensor {
        let mut data = Vec::with_capacity(shape.len());
        for c in 0..shape.c {
            for y in 0..shape.h {
                for x in 0..shape.w {
                    data.push(f(c, y, x));
                }
            }
        }
        Tensor { shape, data }
    }

    /// Deterministic uniform noise in `[lo, hi)` (see [`Rng`]).
    pub fn random(shape: Shape, seed: u64, lo: f32, hi: f32) -> Tensor {
        let mut rng = Rng::new(seed);
        Tensor {
            shape,
            data: (0..shape.len()).map(|_| rng.uniform(lo, hi)).collect(),
        }
    }

    /// Element `(c, y, x)` (panics when out of range, like indexing).
    pub fn at(&self, c: usize, y: usize, x: usize) -> f32 {
        self.data[(c * self.shape.h + y) * self.shape.w + x]
    }

    /// Channel `c` as an `h * w` row-major slice.
    pub fn plane(&self, c: usize) -> &[f32] {
        let hw = self.shape.h * self.shape.w;
        &self.data[c * hw..(c + 1) * hw]
    }
}

/// Why a forward pass (or a tensor) was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum ForwardError {
    /// The input's shape is not the graph's input shape.
    InputShape {
        /// What the graph takes.
        expected: Shape,
        /// What was given.
        found: Shape,
    },
    /// A tensor's data does not hold its shape's element count.
    DataLength {
        /// The tensor's shape.
        shape: Shape,
        /// Its number of elements.
        len: usize,
    },
    /// [`conv2d`]'s weight or bias has the wrong number of elements.
    ParamLength {
        /// `"weight"` or `"bias"`.
        what: &'static str,
        /// Elements expected.
        expected: usize,
        /// Elements given.
        found: usize,
    },
    /// [`conv2d`]'s stride or kernel size is zero.
    Geometry {
        /// The kernel size given.
        k: usize,
        /// The stride given.
        stride: usize,
    },
    /// [`conv2d`]'s geometry gives an empty output for this input.
    EmptyOutput {
        /// The input shape.
        input: Shape,
    },
    /// The graph has no node of this index.
    NoNode {
        /// The index asked for.
        node: usize,
        /// The graph's number of nodes.
        nodes: usize,
    },
    /// [`FloatModel::forward_node`] was given another number of tensors than the node's
    /// inputs.
    InputCount {
        /// The node.
        node: usize,
        /// Its inputs.
        expected: usize,
        /// Tensors given.
        found: usize,
    },
    /// [`FloatModel::set_conv_weight`] on a node that is not a convolution.
    NotConvolution {
        /// The node.
        node: usize,
    },
}

impl fmt::Display for ForwardError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ForwardError::InputShape { expected, found } => {
                write!(f, "input has shape {found}, the graph takes {expected}")
            }
            ForwardError::DataLength { shape, len } => write!(
                f,
                "tensor of shape {shape} needs {} elements, has {len}",
                shape.len()
            ),
            ForwardError::ParamLength {
                what,
                expected,
                found,
            } => write!(f, "{what} needs {expected} elements, has {found}"),
            ForwardError::Geometry { k, stride } => write!(
                f,
                "kernel size and stride must be positive, found k = {k}, stride = {stride}"
            ),
            ForwardError::EmptyOutput { input } => {
                write!(f, "convolution of a {input} input has an empty output")
            }
            ForwardError::NoNode { node, nodes } => {
                write!(f, "node {node} is past the graph's {nodes} nodes")
            }
            ForwardError::InputCount {
                node,
                expected,
                found,
            } => write!(f, "node {node} takes {expected} inputs, given {found}"),
            ForwardError::NotConvolution { node } => {
                write!(f, "node {node} is not a convolution")
            }
        }
    }
}

impl std::error::Error for ForwardError {}

/// The four output maps (each `1 x H x W`), as the heads produce them (no activation).
#[derive(Clone, Debug, PartialEq)]
pub struct Outputs {
    /// Grasp quality.
    pub pos: Tensor,
    /// cos(2 theta).
    pub cos: Tensor,
    /// sin(2 theta).
    pub sin: Tensor,
    /// Gripper width / 150.
    pub width: Tensor,
}

impl Outputs {
    /// The map of `head`.
    pub fn get(&self, head: Head) -> &Tensor {
        match head {
            Head::Pos => &self.pos,
            Head::Cos => &self.cos,
            Head::Sin => &self.sin,
            Head::Width => &self.width,
        }
    }
}

/// Parameters of one node, BatchNorm folded.
#[derive(Clone, Debug)]
enum NodeParams {
    Conv {
        /// Folded weight, PyTorch layout.
        weight: Vec<f32>,
        /// Folded bias.
        bias: Vec<f32>,
        plan: ops::ConvPlan,
    },
    Eca {
        weight: Vec<f32>,
    },
    Add,
    MaxPool {
        k: usize,
    },
    Upsample,
}

/// The f32 model: a [`Graph`] with its parameters, BatchNorm folded into the convolutions.
#[derive(Clone, Debug)]
pub struct FloatModel {
    graph: Graph,
    params: Vec<NodeParams>,
}

/// Per-output-channel BatchNorm scale `gamma / sqrt(var + eps)` and shift
/// `beta - mean * scale`, in f64; the caller has checked the entries.
fn bn_affine(sd: &StateDict, bn: &str, n: usize) -> Result<(Vec<f64>, Vec<f64>), ParamError> {
    let field = |f: &str| -> &[f32] {
        sd.get(&std::format!("{bn}.{f}"))
            .map(|e| &e.data[..])
            .unwrap_or(&[])
    };
    let (gamma, beta, mean, var) = (
        field("weight"),
        field("bias"),
        field("running_mean"),
        field("running_var"),
    );
    let mut scale = Vec::with_capacity(n);
    let mut shift = Vec::with_capacity(n);
    for o in 0..n {
        let v = var[o] as f64 + BN_EPS;
        if v <= 0.0 {
            return Err(ParamError::Variance {
                key: std::format!("{bn}.running_var"),
                index: o,
                value: var[o],
            });
        }
        let s = gamma[o] as f64 / v.sqrt();
        scale.push(s);
        shift.push(beta[o] as f64 - mean[o] as f64 * s);
    }
    Ok((scale, shift))
}

/// Folds per-output-channel `scale` into a PyTorch-layout weight (output channel on axis 0, or
/// axis 1 when transposed).
fn fold_weight(spec: &ConvSpec, w: &[f32], scale: &[f64]) -> Vec<f32> {
    let kk = spec.k * spec.k;
    w.iter()
        .enumerate()
        .map(|(i, &v)| {
            let o = if spec.transposed {
                (i / kk) % spec.out_c
            } else {
                i / (kk * spec.in_c)
            };
            (v as f64 * scale[o]) as f32
        })
        .collect()
}

impl FloatModel {
    /// Builds the model of `graph` from `sd`, which must pass [`StateDict::check`]; BatchNorm
    /// is folded: `w' = w * gamma / sqrt(var + eps)` per output channel,
    /// `b' = (b - mean) * gamma / sqrt(var + eps) + beta`.
    pub fn new(graph: Graph, sd: &StateDict) -> Result<FloatModel, ParamError> {
        sd.check(&graph)?;
        let get = |prefix: &str, field: &str| -> &[f32] {
            sd.get(&std::format!("{prefix}.{field}"))
                .map(|e| &e.data[..])
                .unwrap_or(&[])
        };
        let mut params = Vec::with_capacity(graph.len());
        for n in graph.nodes() {
            let p = match n.op {
                Op::Conv {
                    name,
                    bn,
                    relu,
                    spec,
                } => {
                    let w = get(name, "weight");
                    let b = get(name, "bias");
                    let (weight, bias) = match bn {
                        Some(bn) => {
                            let (scale, shift) = bn_affine(sd, bn, spec.out_c)?;
                            let weight = fold_weight(&spec, w, &scale);
                            let bias = (0..spec.out_c)
                                .map(|o| (b[o] as f64 * scale[o] + shift[o]) as f32)
                                .collect();
                            (weight, bias)
                        }
                        None => (w.to_vec(), b.to_vec()),
                    };
                    let in_shape = graph.shape(n.inputs[0]);
                    // A dilated convolution runs as the dense one of its spread-out kernel
                    // (zeros between the taps): the same products, plus exact zeros.
                    let (dense, spread) = ops::undilate(&spec, &weight);
                    let plan =
                        ops::ConvPlan::new(&dense, in_shape, n.out_shape, &spread, &bias, relu);
                    NodeParams::Conv { weight, bias, plan }
                }
                Op::Eca { name, .. } => NodeParams::Eca {
                    weight: get(name, "conv.weight").to_vec(),
                },
                Op::Add => NodeParams::Add,
                Op::MaxPool { k } => NodeParams::MaxPool { k },
                Op::Upsample { .. } => NodeParams::Upsample,
            };
            params.push(p);
        }
        Ok(FloatModel { graph, params })
    }

    /// Infers the network from `sd`'s keys ([`StateDict::infer_spec`]) for a
    /// `height x width` input, checks it and builds the model.
    pub fn from_state_dict(
        sd: &StateDict,
        height: usize,
        width: usize,
    ) -> Result<FloatModel, ParamError> {
        let spec = sd.infer_spec(height, width)?;
        let graph = Graph::new(spec).map_err(ParamError::Spec)?;
        FloatModel::new(graph, sd)
    }

    /// The graph the model runs.
    pub fn graph(&self) -> &Graph {
        &self.graph
    }

    /// The folded weight and bias of convolution node `node` (an index into
    /// [`Graph::nodes`]), `None` for other nodes or out of range. The weight is in PyTorch
    /// layout, `[out, in, k, k]` for `Conv2d` and `[in, out, k, k]` for `ConvTranspose2d`,
    /// with the BatchNorm that follows folded in; the bias has `out` entries. These are the
    /// exact values the forward pass uses (and the quantizer quantizes).
    pub fn conv_params(&self, node: usize) -> Option<(&[f32], &[f32])> {
        match self.params.get(node)? {
            NodeParams::Conv { weight, bias, .. } => Some((weight, bias)),
            _ => None,
        }
    }

    /// The Conv1d weight (`k` values) of ECA node `node`, `None` for other nodes.
    pub fn eca_weight(&self, node: usize) -> Option<&[f32]> {
        match self.params.get(node)? {
            NodeParams::Eca { weight } => Some(weight),
            _ => None,
        }
    }

    /// Runs the network on `input` (the graph's input shape) and returns the four heads.
    pub fn forward(&self, input: &Tensor) -> Result<Outputs, ForwardError> {
        self.forward_with(input, |_, _| {})
    }

    /// Runs the network, showing every tensor to `observer` as soon as it exists: tensor 0
    /// (the input) first, then tensor `i + 1` after node `i`. Tensors are freed after their
    /// last use, so memory stays at the live set.
    pub fn forward_with(
        &self,
        input: &Tensor,
        mut observer: impl FnMut(TensorId, &Tensor),
    ) -> Result<Outputs, ForwardError> {
        let g = &self.graph;
        if input.shape != g.input_shape() {
            return Err(ForwardError::InputShape {
                expected: g.input_shape(),
                found: input.shape,
            });
        }
        if input.data.len() != input.shape.len() {
            return Err(ForwardError::DataLength {
                shape: input.shape,
                len: input.data.len(),
            });
        }
        observer(0, input);
        let outputs = g.outputs();
        let mut slots: Vec<Option<Tensor>> = vec![None; g.tensor_count()];
        for (i, node) in g.nodes().iter().enumerate() {
            let data = {
                let get = |t: TensorId| -> &[f32] {
                    if t == 0 {
                        &input.data
                    } else {
                        &slots[t]
                            .as_ref()
                            .expect("graph is topologically ordered")
                            .data
                    }
                };
                self.run_node(i, get)
            };
            let t = Tensor {
                shape: node.out_shape,
                data,
            };
            observer(i + 1, &t);
            slots[i + 1] = Some(t);
            for &t in node.inputs() {
                if t != 0 && g.last_use(t) == Some(i) && !outputs.contains(&t) {
                    slots[t] = None;
                }
            }
        }
        let mut take = |h: usize| slots[outputs[h]].take().expect("head computed");
        Ok(Outputs {
            pos: take(0),
            cos: take(1),
            sin: take(2),
            width: take(3),
        })
    }

    /// Node `i`'s output values from its inputs' values (`get` of each input tensor).
    fn run_node<'a>(&self, i: usize, get: impl Fn(TensorId) -> &'a [f32]) -> Vec<f32> {
        let (g, node) = (&self.graph, self.graph.node(i));
        match &self.params[i] {
            NodeParams::Conv { plan, .. } => plan.run(get(node.inputs[0])),
            NodeParams::Eca { weight } => ops::eca(get(node.inputs[0]), node.out_shape, weight),
            NodeParams::Add => ops::add(get(node.inputs[0]), get(node.inputs[1])),
            NodeParams::MaxPool { k } => {
                ops::max_pool(get(node.inputs[0]), g.shape(node.inputs[0]), *k)
            }
            NodeParams::Upsample => {
                ops::upsample_bilinear(get(node.inputs[0]), g.shape(node.inputs[0]), node.out_shape)
            }
        }
    }

    /// Runs node `node` (an index into [`Graph::nodes`]) alone on `inputs`, one tensor per
    /// input of the node, each of the shape the graph gives it: the same values as the
    /// node's output in [`FloatModel::forward`].
    pub fn forward_node(&self, node: usize, inputs: &[&Tensor]) -> Result<Tensor, ForwardError> {
        let n = self.graph.nodes().get(node).ok_or(ForwardError::NoNode {
            node,
            nodes: self.graph.len(),
        })?;
        if inputs.len() != n.inputs().len() {
            return Err(ForwardError::InputCount {
                node,
                expected: n.inputs().len(),
                found: inputs.len(),
            });
        }
        for (&t, x) in n.inputs().iter().zip(inputs) {
            if x.shape != self.graph.shape(t) {
                return Err(ForwardError::InputShape {
                    expected: self.graph.shape(t),
                    found: x.shape,
                });
            }
            if x.data.len() != x.shape.len() {
                return Err(ForwardError::DataLength {
                    shape: x.shape,
                    len: x.data.len(),
                });
            }
        }
        let data = self.run_node(node, |t| {
            let k = n.inputs().iter().position(|&u| u == t).expect("an input");
            &inputs[k].data[..]
        });
        Ok(Tensor {
            shape: n.out_shape,
            data,
        })
    }

    /// Replaces convolution `node`'s folded weight (PyTorch layout, as
    /// [`FloatModel::conv_params`] gives it, the same number of elements) by `weight`; its
    /// bias stays. For studies of other weights on the same model, such as quantized ones.
    pub fn set_conv_weight(&mut self, node: usize, weight: &[f32]) -> Result<(), ForwardError> {
        let nodes = self.graph.len();
        let Some(n) = self.graph.nodes().get(node) else {
            return Err(ForwardError::NoNode { node, nodes });
        };
        let (
            Op::Conv { spec, relu, .. },
            NodeParams::Conv {
                weight: w,
                bias,
                plan,
            },
        ) = (n.op, &mut self.params[node])
        else {
            return Err(ForwardError::NotConvolution { node });
        };
        if weight.len() != w.len() {
            return Err(ForwardError::ParamLength {
                what: "weight",
                expected: w.len(),
                found: weight.len(),
            });
        }
        w.copy_from_slice(weight);
        let (dense, spread) = ops::undilate(&spec, w);
        *plan = ops::ConvPlan::new(
            &dense,
            self.graph.shape(n.inputs[0]),
            n.out_shape,
            &spread,
            bias,
            relu,
        );
        Ok(())
    }

    /// Runs the network and returns every tensor, indexed by [`TensorId`] (0 is a copy of
    /// the input).
    pub fn forward_all(&self, input: &Tensor) -> Result<Vec<Tensor>, ForwardError> {
        let mut all = Vec::with_capacity(self.graph.tensor_count());
        self.forward_with(input, |_, t| all.push(t.clone()))?;
        Ok(all)
    }
}

/// One convolution on its own (no graph): `spec` applied to `input` with a PyTorch-layout
/// `weight` and `bias`, optionally followed by ReLU. The same code as the model's layers; a
/// float reference for kernel tests.
pub fn conv2d(
    spec: &ConvSpec,
    input: &Tensor,
    weight: &[f32],
    bias: &[f32],
    relu: bool,
) -> Result<Tensor, ForwardError> {
    let s = input.shape;
    if spec.k == 0 || spec.stride == 0 {
        return Err(ForwardError::Geometry {
            k: spec.k,
            stride: spec.stride,
        });
    }
    if s.c != spec.in_c {
        return Err(ForwardError::InputShape {
            expected: Shape::new(spec.in_c, s.h, s.w),
            found: s,
        });
    }
    if input.data.len() != s.len() {
        return Err(ForwardError::DataLength {
            shape: s,
            len: input.data.len(),
        });
    }
    if weight.len() != spec.weight_len() {
        return Err(ForwardError::ParamLength {
            what: "weight",
            expected: spec.weight_len(),
            found: weight.len(),
        });
    }
    if bias.len() != spec.out_c {
        return Err(ForwardError::ParamLength {
            what: "bias",
            expected: spec.out_c,
            found: bias.len(),
        });
    }
    let (oh, ow) = spec
        .out_hw(s.h, s.w)
        .ok_or(ForwardError::EmptyOutput { input: s })?;
    let out_shape = Shape::new(spec.out_c, oh, ow);
    // A dilated kernel runs as the dense one with zeros between its taps, as in the model.
    let (dense, spread) = ops::undilate(spec, weight);
    let plan = ops::ConvPlan::new(&dense, s, out_shape, &spread, bias, relu);
    Ok(Tensor {
        shape: out_shape,
        data: plan.run(&input.data),
    })
}
