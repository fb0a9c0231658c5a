//! One step of the streamed schedule ([`Step`], [`StepKind`]): what the planner
//! ([`super::plan`]) produces and what the pull order ([`super::cursor`]) and the runner walk.

use crate::graph::{TensorId, MAX_NODES, MAX_TENSORS};

/// "No tensor" in a step's per-tensor tables (a tensor not held in a ring).
pub(super) const NONE: usize = usize::MAX;

/// What one step of the streamed schedule does.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum StepKind {
    /// A streamed pass that sums the channels of ECA node `eca`'s input, row by row, and
    /// turns the sums into the node's gates (kept until the last step that applies them).
    Sums {
        /// The ECA node.
        eca: usize,
    },
    /// A streamed pass that writes tensor `tensor` whole (a tensor kept across steps).
    Store {
        /// The kept tensor.
        tensor: TensorId,
    },
    /// ECA node `node` over a whole kept tensor, with the whole-tensor kernel.
    WholeEca {
        /// The ECA node.
        node: usize,
    },
    /// The streamed pass that writes the four output maps (row-interleaved staging).
    Outputs,
}

/// One step: its kind, the nodes it computes row by row, and where their rows live.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Step {
    pub(super) kind: StepKind,
    /// Bit `n`: node `n` computes rows in this step.
    pub(super) members: u64,
    /// Per tensor produced by a member: the tensor whose ring holds its rows (`NONE` when it
    /// is written whole or to the staging).
    pub(super) ring_root: [usize; MAX_TENSORS],
    /// Per ring root: rows in the ring.
    pub(super) ring_slots: [usize; MAX_TENSORS],
    /// Per ring root: arena offset.
    pub(super) ring_offset: [usize; MAX_TENSORS],
    /// Per node: rows computed in this step.
    pub(super) rows: [usize; MAX_NODES],
}

/// A step of no nodes (what the planner fills in).
pub(super) const EMPTY_STEP: Step = Step {
    kind: StepKind::Outputs,
    members: 0,
    ring_root: [NONE; MAX_TENSORS],
    ring_slots: [0; MAX_TENSORS],
    ring_offset: [0; MAX_TENSORS],
    rows: [0; MAX_NODES],
};

impl Step {
    /// What the step does.
    pub const fn kind(&self) -> StepKind {
        self.kind
    }
    /// True when node `n` computes rows in this step.
    pub const fn is_member(&self, n: usize) -> bool {
        n < 64 && self.members & (1u64 << n) != 0
    }
    /// The ring holding the rows of tensor `t` in this step: `(offset, slots)` with the ring
    /// of `slots` rows at `offset`, or `None` when `t` is not kept in a ring here.
    pub const fn ring(&self, t: TensorId) -> Option<(usize, usize)> {
        if t >= MAX_TENSORS || self.ring_root[t] == NONE {
            return None;
        }
        let r = self.ring_root[t];
        Some((self.ring_offset[r], self.ring_slots[r]))
    }
    /// Rows node `n` computes in this step.
    pub const fn rows_of(&self, n: usize) -> usize {
        if n < MAX_NODES {
            self.rows[n]
        } else {
            0
        }
    }
}
