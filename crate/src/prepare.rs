//! Prepare once, then only execute: every node's kernel parameters built and checked once per
//! model and backend, as TFLite Micro's `Prepare` computes an op's data before any `Eval`.
//!
//! [`Model::from_bytes`] validates the blob zero-copy; [`Prepared::new`] then builds each
//! node's [`NodeKernel`] from the records and the graph (geometry, multipliers, shifts,
//! clamps, zero points, the ECA and addition scalars) and lets the backend choose how each
//! convolution's rows run ([`Backend::prepare_conv`], a [`crate::kernels::Route`]). Both
//! runners ([`crate::runner::Runner`], [`crate::stream::StreamRunner`]) hold one and hand its
//! kernels to the one node executor, so a row call checks only its row view, never the
//! parameters again.
//!
//! The prepared state has no heap: a fixed array of [`MAX_NODES`] kernels (each a few words
//! and slices into the blob), held by the runner, so it lives wherever the runner does (a
//! firmware's stack or a `static`). [`Prepared::BYTES`] is its size.
//!
//! ```
//! # use eca_grasp::{blob::Model, prepare::{NodeKernel, Prepared}};
//! # fn demo(blob: &[u8]) -> Result<(), Box<dyn std::error::Error>> {
//! let model = Model::from_bytes(blob)?;
//! let prepared = Prepared::new(model)?; // the compile-time `Active` backend
//! for node in 0..model.graph().len() {
//!     if let NodeKernel::Conv(k) = prepared.kernel(node)? {
//!         println!("node {node}: {:?}", k.route());
//!     }
//! }
//! # Ok(()) }
//! ```

use crate::blob::{
    add_params, conv_params, eca_params, resample_geometry, LayerParams, Model, TensorQuant,
};
use crate::graph::{Op, Shape, TensorId, MAX_NODES};
use crate::kernels::{
    Active, AddParams, Backend, ConvKernel, EcaParams, KernelError, ResampleGeometry,
};
use crate::runner::RunError;

/// One node's kernel, prepared: what the node executor runs (`Copy` without `std`; with it a
/// convolution may hold weights packed on the heap, see [`ConvKernel`]).
#[derive(Clone, Debug)]
#[cfg_attr(not(feature = "std"), derive(Copy))]
pub enum NodeKernel<'m> {
    /// A (transposed) convolution, its parameters checked and its route chosen.
    Conv(ConvKernel<'m>),
    /// Efficient Channel Attention over a tensor of `shape`.
    Eca {
        /// The recipe's scalars, Conv1d weights and sigmoid table.
        params: EcaParams<'m>,
        /// The input's (and output's) shape.
        shape: Shape,
    },
    /// An element-wise addition.
    Add(AddParams),
    /// A max-pooling or bilinear upsampling.
    Resample(ResampleGeometry),
    /// A node with an int16 tensor, on the int16 kernels ([`crate::kernels::wide`]; feature
    /// `int16`).
    #[cfg(feature = "int16")]
    Wide(crate::kernels::wide::WideKernel<'m>),
}

/// Every node's [`NodeKernel`] for one model and one backend (see the module docs).
#[derive(Clone, Debug)]
pub struct Prepared<'m> {
    model: Model<'m>,
    kernels: heapless::Vec<NodeKernel<'m>, MAX_NODES>,
    backend: &'static str,
}

impl<'m> Prepared<'m> {
    /// Bytes of a `Prepared` on this target (a fixed size, whatever the model).
    pub const BYTES: usize = core::mem::size_of::<Self>();

    /// Prepares `model` for the compile-time [`Active`] backend.
    pub fn new(model: Model<'m>) -> Result<Self, RunError> {
        Self::for_backend::<Active>(model)
    }

    /// Prepares `model` for backend `B`. A kernel refusing a record is
    /// [`RunError::Kernel`] (a model that [`Model::from_bytes`] accepted passes: the parser
    /// runs the same checks on the same values; except where its weights are packed for
    /// another target, [`KernelError::WeightLayout`]: a board build that does not read the
    /// layout refuses it here, before any frame), a missing or mismatched record
    /// [`RunError::Layer`].
    pub fn for_backend<B: Backend>(model: Model<'m>) -> Result<Self, RunError> {
        let graph = *model.graph();
        let mut kernels = heapless::Vec::new();
        for (i, node) in graph.nodes().iter().enumerate() {
            let err = |error: KernelError| RunError::Kernel { node: i, error };
            let layer = model.layer(i).ok_or(RunError::Layer { node: i })?;
            if model.node_is_wide(i) {
                // The int16 kernels (the backend's 16x8 convolution, the shared others).
                #[cfg(feature = "int16")]
                {
                    let k = crate::blob::wide_kernel(&model, i).map_err(err)?;
                    kernels
                        .push(NodeKernel::Wide(k))
                        .map_err(|_| RunError::Layer { node: i })?;
                    continue;
                }
                #[cfg(not(feature = "int16"))]
                return Err(err(KernelError::Int16Unsupported { backend: B::NAME }));
            }
            let kernel = match (node.op, layer.params()) {
                (Op::Conv { .. }, LayerParams::Conv(c)) => {
                    let p = conv_params(&model, i, &c).map_err(err)?;
                    NodeKernel::Conv(B::prepare_conv(&p).map_err(err)?)
                }
                (Op::Eca { .. }, LayerParams::Eca(e)) => {
                    let params = eca_params(&e);
                    let shape = node.out_shape;
                    params
                        .validate(shape, shape.len(), shape.len())
                        .map_err(err)?;
                    NodeKernel::Eca { params, shape }
                }
                (Op::Add, LayerParams::Add(a)) => {
                    let p = add_params(&model, i, &a);
                    p.validate().map_err(err)?;
                    NodeKernel::Add(p)
                }
                (Op::MaxPool { .. } | Op::Upsample { .. }, LayerParams::Resample(_)) => {
                    let g = resample_geometry(&model, i).map_err(err)?;
                    g.validate(g.input_len(), g.output_len()).map_err(err)?;
                    NodeKernel::Resample(g)
                }
                // Parse-time validation makes every record's op match its node.
                _ => return Err(RunError::Layer { node: i }),
            };
            kernels
                .push(kernel)
                .map_err(|_| RunError::Layer { node: i })?;
        }
        Ok(Prepared {
            model,
            kernels,
            backend: B::NAME,
        })
    }

    /// The model.
    pub fn model(&self) -> &Model<'m> {
        &self.model
    }

    /// Quantization of tensor `t` (what both runners report).
    pub(crate) fn quant(&self, t: TensorId) -> TensorQuant {
        // Validated at parse time: every tensor has an entry.
        self.model.tensor_quant(t).unwrap_or(TensorQuant {
            scale: 1.0,
            zero_point: 0,
        })
    }

    /// The name of the backend it was prepared for ([`Backend::NAME`]).
    pub fn backend(&self) -> &'static str {
        self.backend
    }

    /// Node `node`'s kernel; [`RunError::Layer`] past the graph's last node.
    pub fn kernel(&self, node: usize) -> Result<&NodeKernel<'m>, RunError> {
        self.kernels.get(node).ok_or(RunError::Layer { node })
    }

    /// Every node's kernel, in node order.
    pub fn kernels(&self) -> &[NodeKernel<'m>] {
        &self.kernels
    }
}
