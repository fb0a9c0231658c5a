//! The interpreter: a validated [`Model`] plus a caller-owned arena, laid out by the
//! [`plan`](crate::plan), runs the graph node by node through a kernel [`Backend`].
//!
//! No allocation happens here: every tensor, kernel scratch and the grasp-decoding scratch
//! live in the arena at the offsets the const plan fixed, so firmware can declare the arena as
//! a `static` of exactly [`Plan::bytes`] bytes.
//!
//! ```
//! # use eca_grasp::{blob::Model, runner::Runner, grasp::DecodeConfig};
//! # fn demo(blob: &[u8]) -> Result<(), Box<dyn std::error::Error>> {
//! let model = Model::from_bytes(blob)?;
//! let mut arena = vec![0u8; eca_grasp::plan::plan(model.graph()).bytes() + 16];
//! let mut runner = Runner::new(model, eca_grasp::arena::align_arena(&mut arena))?;
//! runner.input_mut().fill(0); // the quantized NHWC frame
//! runner.run()?;
//! let grasps = runner.detect::<4>(&DecodeConfig::DEFAULT)?;
//! # let _ = grasps; Ok(()) }
//! ```

use core::fmt;

use crate::arena::{carve, check_arena_aligned, ArenaError};
use crate::blob::{Model, TensorQuant};
use crate::exec::{run_node, Extent, NodeIo, Src};
use crate::graph::{Head, TensorId};
use crate::grasp::{stream_scratch_len, DecodeConfig, DecodeError, Grasp, GraspStream, RowQuant};
use crate::kernels::{Active, Backend, KernelError, Precision};
use crate::plan::{plan, Plan};
use crate::prepare::Prepared;

/// Why a run failed.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum RunError {
    /// The arena is too small, misaligned, or a planned range does not fit.
    Arena(ArenaError),
    /// A kernel refused its arguments at node `node`.
    Kernel {
        /// Node index.
        node: usize,
        /// What the kernel said.
        error: KernelError,
    },
    /// Grasp decoding failed.
    Decode(DecodeError),
    /// The streaming grasp decoder refused a configuration, its scratch or a row.
    GraspStream(crate::grasp::StreamError),
    /// The model has no record for node `node`, or one of another kind.
    Layer {
        /// Node index.
        node: usize,
    },
    /// The input frame has the wrong length.
    Input {
        /// Values given.
        found: usize,
        /// Values the graph's input has.
        expected: usize,
    },
    /// The graph has no streamed schedule.
    Stream(crate::stream::StreamError),
    /// A tensor index past the graph's last tensor ([`Runner::tensor`]).
    Tensor {
        /// The index given.
        tensor: TensorId,
        /// Tensors the graph has (valid indices are `0..count`).
        count: usize,
    },
    /// The plan was computed for another graph than the model's.
    PlanMismatch {
        /// The model's graph.
        model: crate::graph::NetSpec,
        /// The plan's graph.
        plan: crate::graph::NetSpec,
    },
}

impl fmt::Display for RunError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RunError::Arena(e) => write!(f, "arena: {e}"),
            RunError::Kernel { node, error } => write!(f, "node {node}: {error}"),
            RunError::Decode(e) => write!(f, "grasp decoding: {e}"),
            RunError::GraspStream(e) => write!(f, "grasp decoding: {e}"),
            RunError::Layer { node } => write!(f, "node {node}: no matching layer record"),
            RunError::Input { found, expected } => {
                write!(
                    f,
                    "input frame has {found} values, the graph reads {expected}"
                )
            }
            RunError::Stream(e) => write!(f, "streamed schedule: {e}"),
            RunError::Tensor { tensor, count } => write!(
                f,
                "tensor {tensor} does not exist (the graph has tensors 0..{count})"
            ),
            RunError::PlanMismatch { model, plan } => write!(
                f,
                "the plan is for {} C={} {}x{} ({} inputs), the model is {} C={} {}x{} ({} inputs)",
                plan.arch,
                plan.channels,
                plan.height,
                plan.width,
                plan.in_channels,
                model.arch,
                model.channels,
                model.height,
                model.width,
                model.in_channels
            ),
        }
    }
}

impl core::error::Error for RunError {}

impl From<crate::grasp::StreamError> for RunError {
    fn from(e: crate::grasp::StreamError) -> Self {
        RunError::GraspStream(e)
    }
}

impl From<ArenaError> for RunError {
    fn from(e: ArenaError) -> Self {
        RunError::Arena(e)
    }
}

impl From<DecodeError> for RunError {
    fn from(e: DecodeError) -> Self {
        RunError::Decode(e)
    }
}

/// A prepared model bound to an arena.
pub struct Runner<'m, 'a> {
    prepared: Prepared<'m>,
    plan: Plan,
    arena: &'a mut [u8],
}

impl fmt::Debug for Runner<'_, '_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Runner")
            .field("spec", &self.prepared.model().spec())
            .field("arena_bytes", &self.arena.len())
            .field("planned_bytes", &self.plan.bytes())
            .finish()
    }
}

impl<'m, 'a> Runner<'m, 'a> {
    /// Binds `model` to `arena`, which must be 16-aligned and hold at least the plan's bytes
    /// ([`ArenaError::TooSmall`] otherwise).
    /// The model is prepared for the compile-time [`Active`] backend ([`Prepared::new`]).
    pub fn new(model: Model<'m>, arena: &'a mut [u8]) -> Result<Self, RunError> {
        Self::from_prepared(Prepared::new(model)?, arena)
    }

    /// [`Runner::new`] for a model already prepared (for any backend).
    pub fn from_prepared(prepared: Prepared<'m>, arena: &'a mut [u8]) -> Result<Self, RunError> {
        let model = *prepared.model();
        // A model with int16 tensors plans two bytes a value for them (without feature
        // `int16` it was refused when it was prepared).
        #[cfg(feature = "int16")]
        let plan = if model.is_int8() {
            plan(model.graph())
        } else {
            crate::plan::plan_mixed(model.graph(), &model.wide_tensors())
        };
        #[cfg(not(feature = "int16"))]
        let plan = plan(model.graph());
        check_arena_aligned(&plan, arena)?;
        Ok(Runner {
            prepared,
            plan,
            arena,
        })
    }

    /// The prepared kernels.
    pub fn prepared(&self) -> &Prepared<'m> {
        &self.prepared
    }

    /// The model.
    pub fn model(&self) -> &Model<'m> {
        self.prepared.model()
    }

    /// The memory plan in use.
    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    /// Bytes of the arena the plan uses.
    pub fn arena_used(&self) -> usize {
        self.plan.bytes()
    }

    /// Quantization of tensor `t`.
    pub fn quant(&self, t: TensorId) -> TensorQuant {
        self.prepared.quant(t)
    }

    /// The input buffer (NHWC int8, quantized as [`Runner::quant`]`(0)`), to fill before
    /// [`Runner::run`].
    pub fn input_mut(&mut self) -> &mut [i8] {
        let r = self.plan.tensor_range(0);
        bytemuck::cast_slice_mut(&mut self.arena[r])
    }

    /// Tensor `t` as the last run left it (meaningful for tensors still live at its end:
    /// the four outputs); [`RunError::Tensor`] for an index past the graph's last tensor.
    pub fn tensor(&self, t: TensorId) -> Result<&[i8], RunError> {
        let count = self.plan.tensor_count();
        if t >= count {
            return Err(RunError::Tensor { tensor: t, count });
        }
        Ok(self.tensor_in_range(t))
    }

    /// Tensor `t < tensor_count` (the plan's range lies inside the arena: [`Runner::new`]
    /// checked the arena holds the plan, so the fallback never shows).
    fn tensor_in_range(&self, t: TensorId) -> &[i8] {
        self.arena
            .get(self.plan.tensor_range(t))
            .map(bytemuck::cast_slice)
            .unwrap_or(&[])
    }

    /// The int8 map of output `head` (`1 x H x W`); for a model with int16 heads, the map's
    /// little-endian bytes ([`Runner::output_bytes`], [`Runner::output_values`]).
    pub fn output(&self, head: Head) -> &[i8] {
        let t = self.prepared.model().graph().outputs()[head as usize];
        self.tensor_in_range(t)
    }

    /// Output `head`'s bytes: one a value for int8 heads, two (little-endian) for int16.
    pub fn output_bytes(&self, head: Head) -> &[u8] {
        bytemuck::cast_slice(self.output(head))
    }

    /// Output `head`'s values, whatever the heads' precision.
    pub fn output_values(&self, head: Head) -> impl Iterator<Item = i32> + '_ {
        let t = self.prepared.model().graph().outputs()[head as usize];
        let p = self.prepared.model().precision(t);
        let b = self.output_bytes(head);
        (0..b.len() / p.bytes()).map(move |i| crate::kernels::wide::value(b, p, i))
    }

    /// Precision of tensor `t` (the model's).
    pub fn precision(&self, t: TensorId) -> Precision {
        self.prepared.model().precision(t)
    }

    /// Runs the whole graph with the compile-time [`Active`] backend.
    pub fn run(&mut self) -> Result<(), RunError> {
        self.run_with::<Active>(|_, _| {})
    }

    /// Runs the whole graph with backend `B`, showing each node's output tensor to
    /// `observer` as soon as it is written (for per-layer reports and determinism tests).
    pub fn run_with<B: Backend>(
        &mut self,
        mut observer: impl FnMut(TensorId, &[i8]),
    ) -> Result<(), RunError> {
        let graph = self.prepared.model().graph();
        for (i, node) in graph.nodes().iter().enumerate() {
            let out_t = i + 1;
            let k = self.prepared.kernel(i)?;
            let a = node.inputs[0];
            let io = NodeIo {
                out: self.plan.tensor_range(out_t),
                a: Src::Arena(self.plan.tensor_range(a), graph.shape(a).h),
                b: self.plan.tensor_range(node.inputs[1]),
                gates: 0..0,
            };
            // An in-place node's output range is its input's (the plan groups them), which
            // is what the executor keys on.
            run_node::<B>(k, i, self.arena, &[], &io, Extent::Whole)?;
            observer(out_t, self.tensor_in_range(out_t));
        }
        Ok(())
    }

    /// CRC-32/ISO-HDLC (the zlib / PNG CRC) of the four output maps in [`Head::ALL`] order:
    /// the `maps-crc32` figure the tool and the firmware print.
    /// For int16 heads the CRC is over the maps' little-endian bytes.
    pub fn maps_crc32(&self) -> u32 {
        let graph = self.prepared.model().graph();
        let out = graph.output_shape();
        let row = out.w * self.precision(graph.outputs()[0]).bytes();
        maps_crc32_rows(|head, y| &self.output(head)[y * row..(y + 1) * row], out.h)
    }

    /// Decodes the outputs of the last run into at most `N` grasps (best first): the maps'
    /// rows fed in order to the streaming decoder ([`crate::grasp::GraspStream`], the same
    /// decoder as the streamed schedule's), with the arena's planned decoding scratch (sized
    /// for [`DecodeConfig::DEFAULT`]; a configuration needing more is
    /// [`crate::grasp::StreamError::ScratchTooSmall`]).
    pub fn detect<const N: usize>(
        &mut self,
        config: &DecodeConfig,
    ) -> Result<heapless::Vec<Grasp, N>, RunError> {
        let graph = self.prepared.model().graph();
        let shape = graph.output_shape();
        let outs = graph.outputs();
        let quant = outs.map(|t| RowQuant::from(self.quant(t)));
        let ranges = [
            self.plan.decode_scratch_range(),
            self.plan.tensor_range(outs[0]),
            self.plan.tensor_range(outs[1]),
            self.plan.tensor_range(outs[2]),
            self.plan.tensor_range(outs[3]),
        ];
        let [scratch, p, c, s, w] = carve(self.arena, ranges)?;
        let float_bytes = 4 * stream_scratch_len(shape.h, shape.w, config);
        let (f, raw) = scratch.split_at_mut(float_bytes.min(scratch.len()));
        let address_mod_16 = f.as_ptr() as usize % 16;
        let floats: &mut [f32] = bytemuck::try_cast_slice_mut(f)
            .map_err(|_| RunError::Arena(ArenaError::Misaligned { address_mod_16 }))?;
        let wd = shape.w;
        // int16 heads (feature `int16`).
        #[cfg(feature = "int16")]
        if self.prepared.model().precision(outs[0]) == Precision::Int16 {
            let misaligned = |b: &[u8]| {
                RunError::Arena(ArenaError::Misaligned {
                    address_mod_16: b.as_ptr() as usize % 16,
                })
            };
            let raw16: &mut [i16] = {
                let whole = raw.len() & !1;
                let r = &mut raw[..whole];
                let e = misaligned(r);
                bytemuck::try_cast_slice_mut(r).map_err(|_| e)?
            };
            let mut dec =
                GraspStream::<i16, N>::new_int16(shape.h, shape.w, config, quant, floats, raw16)?;
            let mut maps: [&[i16]; 4] = [&[]; 4];
            for (m, b) in maps.iter_mut().zip([&*p, &*c, &*s, &*w]) {
                *m = bytemuck::try_cast_slice(b).map_err(|_| misaligned(b))?;
            }
            for y in 0..shape.h {
                let row = |m: usize| maps[m].get(y * wd..(y + 1) * wd).unwrap_or(&[]);
                dec.push_row(y, row(0), row(1), row(2), row(3))?;
            }
            return Ok(dec.finish()?);
        }
        let raw: &mut [i8] = bytemuck::cast_slice_mut(raw);
        let mut dec = GraspStream::<i8, N>::new_int8(shape.h, shape.w, config, quant, floats, raw)?;
        let maps = [&*p, &*c, &*s, &*w].map(bytemuck::cast_slice::<u8, i8>);
        for y in 0..shape.h {
            let row = |m: usize| maps[m].get(y * wd..(y + 1) * wd).unwrap_or(&[]);
            dec.push_row(y, row(0), row(1), row(2), row(3))?;
        }
        Ok(dec.finish()?)
    }
}

impl RunError {
    /// A kernel error re-labelled as coming from node `node` (other errors unchanged).
    pub(crate) fn at(self, node: usize) -> RunError {
        match self {
            RunError::Kernel { error, .. } => RunError::Kernel { node, error },
            e => e,
        }
    }
}

/// CRC-32/ISO-HDLC of four `h`-row maps given row by row (`row(head, y)`), heads in
/// [`Head::ALL`] order, each row-major.
pub fn maps_crc32_rows<'x>(row: impl Fn(Head, usize) -> &'x [i8], h: usize) -> u32 {
    let crc = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);
    let mut digest = crc.digest();
    for head in Head::ALL {
        for y in 0..h {
            digest.update(bytemuck::cast_slice::<i8, u8>(row(head, y)));
        }
    }
    digest.finalize()
}
