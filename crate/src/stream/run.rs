//! The streamed runner: executes a [`StreamPlan`]'s steps in the pull order of
//! [`super::cursor`], every row through the same [`Backend`] kernels as the tensor runner.

use core::fmt;
use core::ops::Range;

use super::cursor::Cursor;
use super::plan::StreamPlan;
use super::step::{Step, StepKind};
use crate::arena::{carve, ArenaError};
use crate::blob::{
    add_params, conv_params, eca_params, resample_geometry, LayerParams, Model, TensorQuant,
};
use crate::graph::{Graph, Head, Op, TensorId};
use crate::grasp::{decode_int8_rows, DecodeConfig, Grasp, QuantRows};
use crate::kernels::{Active, Backend, KernelError, Rows};
use crate::plan::ALIGN;
use crate::runner::{add_ranges, RunError};

/// A model bound to a streamed plan and an arena of at least [`StreamPlan::bytes`] bytes.
/// The input frame is not in the arena: [`StreamRunner::run`] reads it from the caller.
pub struct StreamRunner<'m, 'p, 'a> {
    model: Model<'m>,
    plan: &'p StreamPlan,
    arena: &'a mut [u8],
}

impl fmt::Debug for StreamRunner<'_, '_, '_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("StreamRunner")
            .field("spec", &self.model.spec())
            .field("arena_bytes", &self.arena.len())
            .field("planned_bytes", &self.plan.bytes())
            .finish()
    }
}

/// Where the rows of a tensor are read from in one step.
#[derive(Clone)]
enum Src {
    /// The caller's input frame.
    Frame,
    /// Arena bytes holding `slots` rows.
    Arena(Range<usize>, usize),
}

impl<'m, 'p, 'a> StreamRunner<'m, 'p, 'a> {
    /// Binds `model` to `plan` (which must be the plan of the model's graph:
    /// [`RunError::PlanMismatch`] otherwise) and to `arena` (16-aligned, at least
    /// [`StreamPlan::bytes`] long: [`RunError::Arena`] otherwise).
    pub fn new(
        model: Model<'m>,
        plan: &'p StreamPlan,
        arena: &'a mut [u8],
    ) -> Result<Self, RunError> {
        if plan.spec() != model.spec() {
            return Err(RunError::PlanMismatch {
                model: model.spec(),
                plan: plan.spec(),
            });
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
        Ok(StreamRunner { model, plan, arena })
    }

    /// The model.
    pub fn model(&self) -> &Model<'m> {
        &self.model
    }

    /// The plan in use.
    pub fn plan(&self) -> &StreamPlan {
        self.plan
    }

    fn quant(&self, t: TensorId) -> TensorQuant {
        // Validated at parse time: every tensor has an entry.
        self.model.tensor_quant(t).unwrap_or(TensorQuant {
            scale: 1.0,
            zero_point: 0,
        })
    }

    /// Runs the graph on `input` (the quantized NHWC frame, [`Graph::input_shape`]'s length)
    /// with the compile-time [`Active`] backend.
    pub fn run(&mut self, input: &[i8]) -> Result<(), RunError> {
        self.run_with::<Active>(input)
    }

    /// [`StreamRunner::run`] with backend `B`.
    pub fn run_with<B: Backend>(&mut self, input: &[i8]) -> Result<(), RunError> {
        let graph = *self.model.graph();
        let expected = graph.input_shape().len();
        if input.len() != expected {
            return Err(RunError::Input {
                found: input.len(),
                expected,
            });
        }
        let plan = self.plan;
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
                            })?
                            .fill(0);
                    }
                    let mut cursor = Cursor::new(&graph, step);
                    while let Some((n, row)) = cursor.next(&graph, step) {
                        self.row::<B>(&graph, step, n, row, input)?;
                        if let StepKind::Sums { eca } = kind {
                            if graph.node(eca).inputs[0] == n + 1 {
                                self.accumulate(&graph, step, eca, row)?;
                            }
                        }
                    }
                    if let StepKind::Sums { eca } = kind {
                        self.finish_gates(&graph, eca)?;
                    }
                }
            }
        }
        Ok(())
    }

    fn gates_range(&self, graph: &Graph, eca: usize) -> Range<usize> {
        let o = self.plan.gates_offset(eca);
        o..o + 4 * graph.node(eca).out_shape.c
    }

    /// Where tensor `t`'s rows are in `step`.
    fn src(&self, graph: &Graph, step: &Step, t: TensorId) -> Src {
        let s = graph.shape(t);
        let row = s.w * s.c;
        if t == 0 {
            Src::Frame
        } else if let Some((off, slots)) = step.ring(t) {
            Src::Arena(off..off + slots * row, slots)
        } else {
            Src::Arena(self.plan.whole_range(t, s.len()), s.h)
        }
    }

    /// Arena range of row `r` of tensor `t` in `step` (rings, kept tensors, output maps).
    fn row_range(&self, graph: &Graph, step: &Step, t: TensorId, r: usize) -> Range<usize> {
        let s = graph.shape(t);
        let len = s.w * s.c;
        let outs = graph.outputs();
        if step.kind() == StepKind::Outputs && step.ring(t).is_none() {
            if let Some(m) = outs.iter().position(|&o| o == t) {
                let start = self.plan.staging_offset() + (4 * r + m) * s.w;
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

    fn row<B: Backend>(
        &mut self,
        graph: &Graph,
        step: &Step,
        n: usize,
        r: usize,
        input: &[i8],
    ) -> Result<(), RunError> {
        let node = graph.node(n);
        let err = |error| RunError::Kernel { node: n, error };
        let layer = self.model.layer(n).ok_or(RunError::Layer { node: n })?;
        let out_r = self.row_range(graph, step, n + 1, r);
        match (node.op, layer.params()) {
            (Op::Conv { .. }, LayerParams::Conv(c)) => {
                let p = conv_params(&self.model, n, &c).map_err(err)?;
                self.windowed_row(graph, step, n, out_r, input, |rows, out| {
                    B::conv_row(&p, rows, r, out)
                })?;
            }
            (Op::Eca { .. }, LayerParams::Eca(e)) => {
                let p = eca_params(&e);
                let u = node.inputs[0];
                if u == 0 {
                    return Err(RunError::Layer { node: n });
                }
                let in_r = self.row_range(graph, step, u, r);
                let gates_r = self.gates_range(graph, n);
                if in_r == out_r {
                    let [data, gates] = carve(self.arena, [out_r, gates_r])?;
                    let gates = as_i32(gates)?;
                    p.scale_pixels_in_place(gates, bytemuck::cast_slice_mut(data));
                } else {
                    let [out, inp, gates] = carve(self.arena, [out_r, in_r, gates_r])?;
                    let gates = as_i32(gates)?;
                    p.scale_pixels(
                        gates,
                        bytemuck::cast_slice(inp),
                        bytemuck::cast_slice_mut(out),
                    );
                }
            }
            (Op::Add, LayerParams::Add(a)) => {
                let p = add_params(&self.model, n, &a);
                let (ta, tb) = (node.inputs[0], node.inputs[1]);
                if ta == 0 || tb == 0 {
                    return Err(RunError::Layer { node: n });
                }
                let a_r = self.row_range(graph, step, ta, r);
                let b_r = self.row_range(graph, step, tb, r);
                add_ranges::<B>(self.arena, &p, out_r, a_r, b_r).map_err(|e| e.at(n))?;
            }
            (Op::MaxPool { .. } | Op::Upsample { .. }, LayerParams::Resample(_)) => {
                let g = resample_geometry(&self.model, n).map_err(err)?;
                self.windowed_row(graph, step, n, out_r, input, |rows, out| {
                    B::resample_row(&g, rows, r, out)
                })?;
            }
            _ => return Err(RunError::Layer { node: n }),
        }
        Ok(())
    }

    /// Runs `kernel` on the rows node `n` reads (the frame, or its input's ring in the arena)
    /// and the output row `out_r`: what convolutions, pooling and upsampling share.
    fn windowed_row(
        &mut self,
        graph: &Graph,
        step: &Step,
        n: usize,
        out_r: Range<usize>,
        input: &[i8],
        kernel: impl FnOnce(Rows<'_>, &mut [i8]) -> Result<(), KernelError>,
    ) -> Result<(), RunError> {
        let err = |error| RunError::Kernel { node: n, error };
        let u = graph.node(n).inputs[0];
        let su = graph.shape(u);
        match self.src(graph, step, u) {
            Src::Frame => {
                let rows = Rows::whole(input, su.w * su.c, su.h).map_err(err)?;
                let [out] = carve(self.arena, [out_r])?;
                kernel(rows, bytemuck::cast_slice_mut(out)).map_err(err)
            }
            Src::Arena(in_r, slots) => {
                let [out, inp] = carve(self.arena, [out_r, in_r])?;
                let rows =
                    Rows::ring(bytemuck::cast_slice(inp), su.w * su.c, slots).map_err(err)?;
                kernel(rows, bytemuck::cast_slice_mut(out)).map_err(err)
            }
        }
    }

    /// Adds row `r` of ECA node `eca`'s input to its channel sums.
    fn accumulate(
        &mut self,
        graph: &Graph,
        step: &Step,
        eca: usize,
        r: usize,
    ) -> Result<(), RunError> {
        let u = graph.node(eca).inputs[0];
        let row_r = self.row_range(graph, step, u, r);
        let gates_r = self.gates_range(graph, eca);
        let [sums, row] = carve(self.arena, [gates_r, row_r])?;
        let sums = as_i32(sums)?;
        let c = sums.len().max(1);
        for px in bytemuck::cast_slice::<u8, i8>(row).chunks_exact(c) {
            for (s, &q) in sums.iter_mut().zip(px) {
                *s = s.wrapping_add(q as i32);
            }
        }
        Ok(())
    }

    /// Turns ECA node `eca`'s channel sums into its gates.
    fn finish_gates(&mut self, graph: &Graph, eca: usize) -> Result<(), RunError> {
        let layer = self.model.layer(eca).ok_or(RunError::Layer { node: eca })?;
        let LayerParams::Eca(e) = layer.params() else {
            return Err(RunError::Layer { node: eca });
        };
        let p = eca_params(&e);
        let shape = graph.node(eca).out_shape;
        let gates_r = self.gates_range(graph, eca);
        let [buf] = carve(self.arena, [gates_r])?;
        p.sums_to_gates(as_i32(buf)?, shape.h * shape.w)
            .map_err(|error| RunError::Kernel { node: eca, error })
    }

    fn whole_eca<B: Backend>(&mut self, graph: &Graph, n: usize) -> Result<(), RunError> {
        let layer = self.model.layer(n).ok_or(RunError::Layer { node: n })?;
        let LayerParams::Eca(e) = layer.params() else {
            return Err(RunError::Layer { node: n });
        };
        let p = eca_params(&e);
        let err = |error| RunError::Kernel { node: n, error };
        let shape = graph.node(n).out_shape;
        let u = graph.node(n).inputs[0];
        let in_r = self.plan.whole_range(u, shape.len());
        let out_r = self.plan.whole_range(n + 1, shape.len());
        if in_r == out_r {
            let [data] = carve(self.arena, [out_r])?;
            B::eca_in_place(&p, shape, bytemuck::cast_slice_mut(data)).map_err(err)
        } else {
            let [out, inp] = carve(self.arena, [out_r, in_r])?;
            B::eca(
                &p,
                shape,
                bytemuck::cast_slice(inp),
                bytemuck::cast_slice_mut(out),
            )
            .map_err(err)
        }
    }

    /// Row `y` of output map `head` as the last run left it (`w` values).
    pub fn output_row(&self, head: Head, y: usize) -> &[i8] {
        let out = self.model.graph().output_shape();
        let start = self.plan.staging_offset() + (4 * y + head as usize) * out.w;
        self.arena
            .get(start..start + out.w)
            .map(bytemuck::cast_slice)
            .unwrap_or(&[])
    }

    /// Copies output map `head` (`h * w` values, row-major) into `out`, which must hold
    /// exactly `h * w` values ([`RunError::OutputLength`] otherwise; nothing is copied then).
    pub fn copy_output(&self, head: Head, out: &mut [i8]) -> Result<(), RunError> {
        let shape = self.model.graph().output_shape();
        let expected = shape.h * shape.w;
        if out.len() != expected {
            return Err(RunError::OutputLength {
                found: out.len(),
                expected,
            });
        }
        for (y, dst) in out.chunks_exact_mut(shape.w.max(1)).enumerate() {
            let row = self.output_row(head, y);
            // The staging holds every row (StreamRunner::new checked the arena holds the
            // plan), so `row` is `w` values; a short one could only come from a plan bug.
            if row.len() != dst.len() {
                return Err(ArenaError::OutOfBounds {
                    start: self.plan.staging_offset(),
                    end: self.plan.staging_offset() + 4 * expected,
                    len: self.arena.len(),
                }
                .into());
            }
            dst.copy_from_slice(row);
        }
        Ok(())
    }

    /// CRC-32/ISO-HDLC of the four output maps in [`Head::ALL`] order, each row-major: the
    /// same figure as [`crate::runner::Runner::maps_crc32`] for the same outputs.
    pub fn maps_crc32(&self) -> u32 {
        let h = self.model.graph().output_shape().h;
        crate::runner::maps_crc32_rows(|head, y| self.output_row(head, y), h)
    }

    /// Decodes the outputs of the last run into at most `N` grasps (best first), with the
    /// plan's decoding scratch.
    pub fn detect<const N: usize>(
        &mut self,
        config: &DecodeConfig,
    ) -> Result<heapless::Vec<Grasp, N>, RunError> {
        let graph = *self.model.graph();
        let shape = graph.output_shape();
        let outs = graph.outputs();
        let qs = outs.map(|t| self.quant(t));
        let so = self.plan.staging_offset();
        let staging = so..so + 4 * shape.h * shape.w;
        let [scratch, maps] = carve(self.arena, [self.plan.decode_scratch_range(), staging])?;
        let address_mod_16 = scratch.as_ptr() as usize % 16;
        let scratch: &mut [f32] = bytemuck::try_cast_slice_mut(scratch)
            .map_err(|_| RunError::Arena(ArenaError::Misaligned { address_mod_16 }))?;
        let maps: &[i8] = bytemuck::cast_slice(maps);
        let rows = |m: usize| QuantRows {
            data: maps,
            offset: m * shape.w,
            row_stride: 4 * shape.w,
            scale: qs[m].scale,
            zero_point: qs[m].zero_point,
        };
        Ok(decode_int8_rows(
            rows(0),
            rows(1),
            rows(2),
            rows(3),
            shape.h,
            shape.w,
            scratch,
            config,
        )?)
    }
}

fn as_i32(b: &mut [u8]) -> Result<&mut [i32], RunError> {
    let address_mod_16 = b.as_ptr() as usize % 16;
    bytemuck::try_cast_slice_mut(b)
        .map_err(|_| RunError::Arena(ArenaError::Misaligned { address_mod_16 }))
}
