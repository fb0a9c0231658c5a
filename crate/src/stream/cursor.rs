//! The pull order of a streamed step, shared by the planner (which simulates it to size the
//! rings) and the runner (which executes it), so that both see the same sequence of rows.
//!
//! A step drives its sink tensors (the kept tensor it stores, the ECA input it sums, or the
//! four output maps) one row at a time. Demand is pulled depth first: to compute row `r` of a
//! node, each input (in order) must first have the rows `..= hi` it reads ([`reads`]); a
//! missing input row is computed the same way, recursively (an explicit stack). Every row is
//! computed exactly once per step and as late as possible, so a ring only holds the rows
//! between the lowest one a consumer still reads and the newest.

use super::step::{Step, StepKind};
use crate::graph::{Graph, Op, MAX_TENSORS};
use crate::kernels::ResampleGeometry;

/// Input rows `(lo, hi)` (inclusive, not clipped to the input) that output row `y` of node
/// `n` reads; `lo > hi` when it reads none.
pub(crate) const fn reads(g: &Graph, n: usize, y: usize) -> (isize, isize) {
    let node = g.node(n);
    match node.op {
        Op::Conv { spec, .. } => crate::kernels::input_rows(spec, y),
        Op::Eca { .. } | Op::Add => (y as isize, y as isize),
        Op::MaxPool { .. } | Op::Upsample { .. } => match ResampleGeometry::for_node(g, n) {
            Some(Ok(r)) => {
                let (lo, hi) = r.reads(y);
                (lo as isize, hi as isize)
            }
            _ => (0, -1),
        },
    }
}

/// Where a step is in its pull order.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Cursor {
    /// Next sink row to drive.
    y: usize,
    /// Sink rows.
    h: usize,
    /// Rows computed so far, per tensor.
    done: [usize; MAX_TENSORS],
    /// Pending demands `(tensor, rows wanted)`, the innermost on top.
    stack: [(usize, usize); STACK],
    sp: usize,
}

/// Depth of the demand stack: one entry per tensor on a chain, plus the four sinks.
const STACK: usize = MAX_TENSORS + 4;

/// The tensor a step drives row by row (all its sinks have this many rows).
const fn driver(g: &Graph, s: &Step) -> usize {
    match s.kind() {
        StepKind::Sums { eca } => g.node(eca).inputs[0],
        StepKind::Store { tensor } => tensor,
        StepKind::Outputs => g.outputs()[0],
        StepKind::WholeEca { .. } => 0,
    }
}

impl Cursor {
    /// The start of step `s` (a step without members yields nothing).
    pub(crate) const fn new(g: &Graph, s: &Step) -> Cursor {
        let h = match s.kind() {
            StepKind::WholeEca { .. } => 0,
            _ => g.shape(driver(g, s)).h,
        };
        Cursor {
            y: 0,
            h,
            done: [0; MAX_TENSORS],
            stack: [(0, 0); STACK],
            sp: 0,
        }
    }

    /// Rows of tensor `t` computed so far in this step.
    pub(crate) const fn done(&self, t: usize) -> usize {
        self.done[t]
    }

    const fn push(&mut self, t: usize, want: usize) {
        self.stack[self.sp] = (t, want);
        self.sp += 1;
    }

    /// The next `(node, row)` to compute, or `None` at the end of the step; counts it as
    /// computed. Depth first: a row is computed as soon as its inputs are, and an input row
    /// only when a consumer's next row needs it.
    pub(crate) const fn next(&mut self, g: &Graph, s: &Step) -> Option<(usize, usize)> {
        loop {
            if self.sp == 0 {
                if self.y >= self.h {
                    return None;
                }
                match s.kind() {
                    StepKind::Outputs => {
                        let o = g.outputs();
                        let mut m = 4;
                        while m > 0 {
                            m -= 1;
                            self.push(o[m], self.y + 1);
                        }
                    }
                    _ => self.push(driver(g, s), self.y + 1),
                }
                self.y += 1;
            }
            let (t, want) = self.stack[self.sp - 1];
            if self.done[t] >= want {
                self.sp -= 1;
                continue;
            }
            let n = t - 1;
            let row = self.done[t];
            let (_, hi) = reads(g, n, row);
            let node = g.node(n);
            let mut pending = false;
            let mut j = 0;
            while j < node.n_inputs {
                let u = node.inputs[j];
                if u > 0 && s.is_member(u - 1) && hi >= 0 {
                    let h_u = g.shape(u).h;
                    let need = if hi as usize >= h_u {
                        h_u
                    } else {
                        hi as usize + 1
                    };
                    if self.done[u] < need {
                        self.push(u, need);
                        pending = true;
                        break;
                    }
                }
                j += 1;
            }
            if !pending {
                self.done[t] += 1;
                return Some((n, row));
            }
        }
    }
}
