//! The streamed runner: executes a [`StreamPlan`]'s steps in the pull order of
//! [`super::cursor`], every row through the same [`Backend`] kernels as the tensor runner.

use core::fmt;
use core::ops::Range;

use super::cursor::Cursor;
use super::plan::{StreamError, StreamPlan};
use super::step::{Step, StepKind};
use crate::arena::{carve, ArenaError};
use crate::blob::{Model, TensorQuant};
use crate::exec::{finish_gates, run_node, sum_row, Extent, NodeIo, Src};
use crate::graph::{Graph, Op, TensorId};
use crate::grasp::{stream_scratch_len, DecodeConfig, Grasp, GraspStream, RowQuant};
use crate::kernels::{Active, Backend};
use crate::plan::ALIGN;
use crate::prepare::Prepared;
use crate::runner::RunError;

/// A model bound to a streamed plan and an arena of at least [`StreamPlan::bytes`] bytes.
/// The input frame is not in the arena: [`StreamRunner::run_rows`] and
/// [`StreamRunner::run_detect`] read it from the caller.
pub struct StreamRunner<'m, 'p, 'a> {
    prepared: Prepared<'m>,
    plan: &'p StreamPlan,
    arena: &'a mut [u8],
}

impl fmt::Debug for StreamRunner<'_, '_, '_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("StreamRunner")
            .field("spec", &self.prepared.model().spec())
            .field("arena_bytes", &self.arena.len())
            .field("planned_bytes", &self.plan.bytes())
            .finish()
    }
}

/// What the executor hands each output row to: the arena, the row, and the arena ranges of
/// that row of the four heads.
type RowSink<'s, E> = dyn FnMut(&mut [u8], usize, [Range<usize>; 4]) -> Result<(), E> + 's;

impl<'m, 'p, 'a> StreamRunner<'m, 'p, 'a> {
    /// Binds `model` to `plan` (which must be the plan of the model's graph:
    /// [`RunError::PlanMismatch`] otherwise) and to `arena` (16-aligned, at least
    /// [`StreamPlan::bytes`] long: [`RunError::Arena`] otherwise). The model is prepared for
    /// the compile-time [`Active`] backend ([`Prepared::new`]).
    pub fn new(
        model: Model<'m>,
        plan: &'p StreamPlan,
        arena: &'a mut [u8],
    ) -> Result<Self, RunError> {
        Self::from_prepared(Prepared::new(model)?, plan, arena)
    }

    /// [`StreamRunner::new`] for a model already prepared (for any backend).
    pub fn from_prepared(
        prepared: Prepared<'m>,
        plan: &'p StreamPlan,
        arena: &'a mut [u8],
    ) -> Result<Self, RunError> {
        let model = *prepared.model();
        if plan.spec() != model.spec() {
            return Err(RunError::PlanMismatch {
                model: model.spec(),
                plan: plan.spec(),
            });
        }
        let diff = model.wide_mask() ^ plan.wide_mask();
        if diff != 0 {
            return Err(RunError::Stream(StreamError::PrecisionMismatch {
                tensor: diff.trailing_zeros() as usize,
            }));
        }
        let address_mod_16 = arena.as_ptr() as usize % ALIGN;
        if address_mod_16 != 0 {
            return Err(ArenaError::Misaligned { address_mod_16 }.into());
        }
        if arena.len() < plan.bytes() {
            return Err(ArenaError::TooSmall {
                need: plan.bytes(),
                have: arena.len(),
            }
            .into());
        }
        Ok(StreamRunner {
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

    /// The plan in use.
    pub fn plan(&self) -> &StreamPlan {
        self.plan
    }

    fn quant(&self, t: TensorId) -> TensorQuant {
        self.prepared.quant(t)
    }

    /// Runs the graph on `input` (the quantized NHWC frame, [`Graph::input_shape`]'s length;
    /// for an int16 input its little-endian bytes, twice that) with the compile-time
    /// [`Active`] backend, handing `sink` each output row as `(y, [quality, cos 2θ, sin 2θ,
    /// width])` (int8, `w` values each, with the output tensors' quantization; for int16
    /// heads the rows' little-endian bytes, `2 w`), `y = 0, 1, .., h - 1` in order. The rows are not kept: a caller that
    /// wants the maps copies them. An error of the sink ends the run and is returned.
    ///
    /// ```
    /// # use eca_grasp::{blob::Model, stream::{stream_plan, StreamRunner}, runner::RunError};
    /// # fn f(model: Model<'_>, frame: &[i8]) -> Result<(), RunError> {
    /// let plan = stream_plan(model.graph()).map_err(RunError::Stream)?;
    /// let mut arena = vec![0u8; plan.bytes() + 16];
    /// let mut runner = StreamRunner::new(model, &plan, eca_grasp::arena::align_arena(&mut arena))?;
    /// let w = model.graph().output_shape().w;
    /// let mut quality = Vec::new();
    /// runner.run_rows(frame, |_y, [q, _cos, _sin, _width]| {
    ///     quality.extend_from_slice(q);
    ///     Ok::<(), RunError>(())
    /// })?;
    /// assert_eq!(quality.len(), model.graph().output_shape().h * w);
    /// # Ok(()) }
    /// ```
    pub fn run_rows<E: From<RunError>>(
        &mut self,
        input: &[i8],
        mut sink: impl FnMut(usize, [&[i8]; 4]) -> Result<(), E>,
    ) -> Result<(), E> {
        self.run_rows_with::<Active, E>(input, &mut sink)
    }

    /// [`StreamRunner::run_rows`] with backend `B`.
    pub fn run_rows_with<B: Backend, E: From<RunError>>(
        &mut self,
        input: &[i8],
        mut sink: impl FnMut(usize, [&[i8]; 4]) -> Result<(), E>,
    ) -> Result<(), E> {
        self.execute::<B, E>(input, &mut |arena, y, ranges| {
            let [q, c, s, w] = carve(arena, ranges).map_err(RunError::from)?;
            let rows = [&*q, &*c, &*s, &*w].map(bytemuck::cast_slice::<u8, i8>);
            sink(y, rows)
        })
    }

    /// Runs the graph on `input` and decodes its grasps as the output rows come
    /// ([`crate::grasp::GraspStream`], scratch in the plan's decoding range), with the
    /// compile-time [`Active`] backend: at most `N` grasps (best first) and the maps' CRC.
    /// A `config` whose smoothing or `min_distance` needs more scratch than
    /// [`DecodeConfig::DEFAULT`] (what the plan budgets) is
    /// [`crate::grasp::StreamError::ScratchTooSmall`].
    pub fn run_detect<const N: usize>(
        &mut self,
        input: &[i8],
        config: &DecodeConfig,
    ) -> Result<Detection<N>, RunError> {
        self.run_detect_with::<Active, N>(input, config)
    }

    /// [`StreamRunner::run_detect`] with backend `B`.
    pub fn run_detect_with<B: Backend, const N: usize>(
        &mut self,
        input: &[i8],
        config: &DecodeConfig,
    ) -> Result<Detection<N>, RunError> {
        self.run_detect_tapped::<B, N>(input, config, |_, _| {})
    }

    /// [`StreamRunner::run_detect_with`] that also shows `tap` each output row as it goes
    /// into the decoder (as [`StreamRunner::run_rows`]'s sink sees it): for a host that keeps
    /// the maps of the same run, e.g. to compare them with the float model's.
    pub fn run_detect_tapped<B: Backend, const N: usize>(
        &mut self,
        input: &[i8],
        config: &DecodeConfig,
        tap: impl FnMut(usize, [&[i8]; 4]),
    ) -> Result<Detection<N>, RunError> {
        #[cfg(feature = "int16")]
        if self.plan.head_bytes() == 2 {
            return self.detect_as::<i16, B, N>(input, config, tap);
        }
        self.detect_as::<i8, B, N>(input, config, tap)
    }

    /// [`StreamRunner::run_detect_tapped`] for heads of sample type `T` (int8, or int16).
    fn detect_as<T: HeadSample, B: Backend, const N: usize>(
        &mut self,
        input: &[i8],
        config: &DecodeConfig,
        mut tap: impl FnMut(usize, [&[i8]; 4]),
    ) -> Result<Detection<N>, RunError> {
        let graph = *self.prepared.model().graph();
        let shape = graph.output_shape();
        let outs = graph.outputs();
        let quant = outs.map(|t| RowQuant::from(self.quant(t)));
        let dr = self.plan.decode_scratch_range();
        let float_bytes = 4 * stream_scratch_len(shape.h, shape.w, config);
        let state = {
            let [dec] = carve(self.arena, [dr.clone()])?;
            let (floats, raw) = decoder_scratch::<T>(dec, float_bytes)?;
            T::decoder::<N>(shape.h, shape.w, config, quant, floats, raw)?.suspend()
        };
        let mut state = Some(state);
        let mut crcs: [crc32fast::Hasher; 4] = core::array::from_fn(|_| crc32fast::Hasher::new());
        self.execute::<B, RunError>(input, &mut |arena, y, ranges| {
            let [dec, q, c, s, w] = carve(
                arena,
                [
                    dr.clone(),
                    ranges[0].clone(),
                    ranges[1].clone(),
                    ranges[2].clone(),
                    ranges[3].clone(),
                ],
            )?;
            for (h, r) in crcs.iter_mut().zip([&*q, &*c, &*s, &*w]) {
                h.update(r);
            }
            let (floats, raw) = decoder_scratch::<T>(dec, float_bytes)?;
            let st = state.take().ok_or(RunError::Layer { node: graph.len() })?;
            let mut gs = GraspStream::resume(st, floats, raw)?;
            tap(y, [&*q, &*c, &*s, &*w].map(bytemuck::cast_slice::<u8, i8>));
            let [q, c, s, w] = [&*q, &*c, &*s, &*w].map(T::row);
            gs.push_row(y, q?, c?, s?, w?)?;
            state = Some(gs.suspend());
            Ok(())
        })?;
        let st = state.ok_or(RunError::Layer { node: graph.len() })?;
        let [dec] = carve(self.arena, [dr])?;
        let (floats, raw) = decoder_scratch::<T>(dec, float_bytes)?;
        let grasps = GraspStream::resume(st, floats, raw)?.finish()?;
        let [mut all, c, s, w] = crcs;
        for h in [c, s, w] {
            all.combine(&h);
        }
        Ok(Detection {
            grasps,
            maps_crc32: all.finalize(),
        })
    }

    /// Executes the plan's steps; `sink(arena, y, ranges)` gets the arena ranges of output
    /// row `y` of the four heads as soon as all four are made (rows decoded) or after the
    /// final step (maps staged whole).
    fn execute<B: Backend, E: From<RunError>>(
        &mut self,
        input: &[i8],
        sink: &mut RowSink<'_, E>,
    ) -> Result<(), E> {
        let graph = *self.prepared.model().graph();
        let expected = graph.input_shape().len() * self.plan.value_bytes(0);
        if input.len() != expected {
            return Err(RunError::Input {
                found: input.len(),
                expected,
            }
            .into());
        }
        let plan = self.plan;
        let outs = graph.outputs();
        let out_h = graph.output_shape().h;
        let heads = |y: usize, me: &Self, step: &Step| {
            [0, 1, 2, 3].map(|m| me.row_range(&graph, step, outs[m], y))
        };
        for step in plan.steps() {
            match step.kind() {
                StepKind::WholeEca { node } => self.whole_eca::<B>(&graph, node)?,
                kind => {
                    if let StepKind::Sums { eca } = kind {
                        let r = self.gates_range(&graph, eca);
                        self.arena
                            .get_mut(r.clone())
                            .ok_or(ArenaError::OutOfBounds {
                                start: r.start,
                                end: r.end,
                                len: plan.bytes(),
                            })
                            .map_err(RunError::from)?
                            .fill(0);
                    }
                    let rows_now = kind == StepKind::Outputs && plan.rows_decoded();
                    let mut next_y = 0;
                    let mut cursor = Cursor::new(&graph, step);
                    while let Some((n, row)) = cursor.next(&graph, step) {
                        self.row::<B>(&graph, step, n, row, input)?;
                        if let StepKind::Sums { eca } = kind {
                            if graph.node(eca).inputs[0] == n + 1 {
                                let row_r = self.row_range(&graph, step, n + 1, row);
                                let c = graph.node(eca).out_shape.c;
                                let sums = self.gates_range(&graph, eca);
                                if self.plan.value_bytes(n + 1) == 2 {
                                    crate::exec::sum_row16(self.arena, sums, row_r, c)
                                        .map_err(|e| e.at(eca))?;
                                } else {
                                    sum_row::<B>(self.arena, sums, row_r, c)?;
                                }
                            }
                        }
                        while rows_now
                            && next_y < out_h
                            && outs.iter().all(|&o| cursor.done(o) > next_y)
                        {
                            sink(self.arena, next_y, heads(next_y, self, step))?;
                            next_y += 1;
                        }
                    }
                    if let StepKind::Sums { eca } = kind {
                        let gates = self.gates_range(&graph, eca);
                        finish_gates(self.prepared.kernel(eca)?, eca, self.arena, gates)?;
                    }
                    if kind == StepKind::Outputs && !plan.rows_decoded() {
                        for y in 0..out_h {
                            sink(self.arena, y, heads(y, self, step))?;
                        }
                    }
                }
            }
        }
        Ok(())
    }

    /// ECA node `eca`'s sums and gates: int32 a channel, int64 sums for an int16 input.
    fn gates_range(&self, graph: &Graph, eca: usize) -> Range<usize> {
        let o = self.plan.gates_offset(eca);
        let b = self.plan.value_bytes(graph.node(eca).inputs[0]);
        o..o + 4 * b * graph.node(eca).out_shape.c
    }

    /// Where tensor `t`'s rows are in `step`.
    fn src(&self, graph: &Graph, step: &Step, t: TensorId) -> Src {
        let s = graph.shape(t);
        let b = self.plan.value_bytes(t);
        let row = s.w * s.c * b;
        if t == 0 {
            Src::Frame
        } else if let Some((off, slots)) = step.ring(t) {
            Src::Arena(off..off + slots * row, slots)
        } else {
            Src::Arena(self.plan.whole_range(t, s.len() * b), s.h)
        }
    }

    /// Arena range of row `r` of tensor `t` in `step` (rings, kept tensors, output maps).
    fn row_range(&self, graph: &Graph, step: &Step, t: TensorId, r: usize) -> Range<usize> {
        let s = graph.shape(t);
        let b = self.plan.value_bytes(t);
        let len = s.w * s.c * b;
        let outs = graph.outputs();
        if step.kind() == StepKind::Outputs && step.ring(t).is_none() {
            if let Some(m) = outs.iter().position(|&o| o == t) {
                let slot = if self.plan.rows_decoded() {
                    m
                } else {
                    4 * r + m
                };
                let start = self.plan.staging_offset() + slot * s.w * b;
                return start..start + len;
            }
        }
        match self.src(graph, step, t) {
            Src::Arena(range, slots) => {
                let start = range.start + (r % slots) * len;
                start..start + len
            }
            Src::Frame => 0..0,
        }
    }

    /// Row `r` of node `n` in `step`, through the node executor.
    fn row<B: Backend>(
        &mut self,
        graph: &Graph,
        step: &Step,
        n: usize,
        r: usize,
        input: &[i8],
    ) -> Result<(), RunError> {
        let node = graph.node(n);
        let (a, b) = (node.inputs[0], node.inputs[1]);
        // Convolutions and resampling read a window of input rows (the ring, or the frame);
        // ECA and additions read the same row of their inputs, which are never the frame.
        let windowed = matches!(
            node.op,
            Op::Conv { .. } | Op::MaxPool { .. } | Op::Upsample { .. }
        );
        let operand = |t: TensorId| {
            if t == 0 {
                Err(RunError::Layer { node: n })
            } else {
                Ok(self.row_range(graph, step, t, r))
            }
        };
        let io = NodeIo {
            out: self.row_range(graph, step, n + 1, r),
            a: if windowed {
                self.src(graph, step, a)
            } else {
                Src::Arena(operand(a)?, 1)
            },
            b: if node.op == Op::Add {
                operand(b)?
            } else {
                0..0
            },
            gates: if matches!(node.op, Op::Eca { .. }) {
                self.gates_range(graph, n)
            } else {
                0..0
            },
        };
        run_node::<B>(
            self.prepared.kernel(n)?,
            n,
            self.arena,
            input,
            &io,
            Extent::Row(r),
        )
    }

    /// A whole-tensor ECA step (its input kept whole in the arena).
    fn whole_eca<B: Backend>(&mut self, graph: &Graph, n: usize) -> Result<(), RunError> {
        let shape = graph.node(n).out_shape;
        let u = graph.node(n).inputs[0];
        let (bo, bu) = (self.plan.value_bytes(n + 1), self.plan.value_bytes(u));
        let io = NodeIo::unary(
            self.plan.whole_range(n + 1, shape.len() * bo),
            Src::Arena(self.plan.whole_range(u, shape.len() * bu), shape.h),
        );
        run_node::<B>(
            self.prepared.kernel(n)?,
            n,
            self.arena,
            &[],
            &io,
            Extent::Whole,
        )
    }
}

/// What [`StreamRunner::run_detect`] gives for a frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Detection<const N: usize> {
    /// The grasps, best first (at most `min(N, num_peaks)`).
    pub grasps: heapless::Vec<Grasp, N>,
    /// CRC-32/ISO-HDLC of the four output maps' bytes (int8, or int16 little-endian) in
    /// [`crate::graph::Head::ALL`] order, each row-major: the same figure as [`crate::runner::Runner::maps_crc32`] for the
    /// same outputs, computed as the rows pass (the maps are not kept).
    pub maps_crc32: u32,
}

/// The streaming decoder's scratch in the plan's decoding range: `float_bytes` of f32, then
/// the rings of `T` (the heads' samples).
fn decoder_scratch<T: HeadSample>(
    dec: &mut [u8],
    float_bytes: usize,
) -> Result<(&mut [f32], &mut [T]), RunError> {
    let at = float_bytes.min(dec.len());
    let (f, raw) = dec.split_at_mut(at);
    let misaligned = |b: &[u8]| {
        RunError::Arena(ArenaError::Misaligned {
            address_mod_16: b.as_ptr() as usize % 16,
        })
    };
    let e = misaligned(f);
    let floats: &mut [f32] = bytemuck::try_cast_slice_mut(f).map_err(|_| e)?;
    let whole = raw.len() - raw.len() % core::mem::size_of::<T>();
    let raw = &mut raw[..whole];
    let e = misaligned(raw);
    Ok((floats, bytemuck::try_cast_slice_mut(raw).map_err(|_| e)?))
}

/// A head sample the streamed schedule decodes: int8, or int16 (feature `int16`).
trait HeadSample: crate::grasp::StreamSample + bytemuck::Pod {
    /// A decoder of this sample type.
    fn decoder<'a, const N: usize>(
        h: usize,
        w: usize,
        config: &DecodeConfig,
        quant: [RowQuant; 4],
        floats: &'a mut [f32],
        raw: &'a mut [Self],
    ) -> Result<GraspStream<'a, Self, N>, crate::grasp::StreamError>;

    /// A staged row's bytes as samples.
    fn row(bytes: &[u8]) -> Result<&[Self], RunError> {
        bytemuck::try_cast_slice(bytes).map_err(|_| {
            RunError::Arena(ArenaError::Misaligned {
                address_mod_16: bytes.as_ptr() as usize % 16,
            })
        })
    }
}

impl HeadSample for i8 {
    fn decoder<'a, const N: usize>(
        h: usize,
        w: usize,
        config: &DecodeConfig,
        quant: [RowQuant; 4],
        floats: &'a mut [f32],
        raw: &'a mut [i8],
    ) -> Result<GraspStream<'a, i8, N>, crate::grasp::StreamError> {
        GraspStream::new_int8(h, w, config, quant, floats, raw)
    }
}

#[cfg(feature = "int16")]
impl HeadSample for i16 {
    fn decoder<'a, const N: usize>(
        h: usize,
        w: usize,
        config: &DecodeConfig,
        quant: [RowQuant; 4],
        floats: &'a mut [f32],
        raw: &'a mut [i16],
    ) -> Result<GraspStream<'a, i16, N>, crate::grasp::StreamError> {
        GraspStream::new_int16(h, w, config, quant, floats, raw)
    }
}
