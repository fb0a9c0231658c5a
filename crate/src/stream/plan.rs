//! The const planner of the streamed schedule: steps, ring sizes (by simulating the pull
//! order of [`super::cursor`]), buffer placement and the executed-MAC count.

use super::cursor::{reads, Cursor};
use super::step::{Step, StepKind, EMPTY_STEP, NONE};
use crate::graph::{Graph, NetSpec, Op, TensorId, MAX_NODES, MAX_TENSORS};
use crate::plan::{align_up, place_best, Buf, EMPTY};
use core::fmt;
use core::ops::Range;

/// Most steps a streamed plan may have (ECA-GraspNet: 11, GR-ConvNet3: 7).
pub const MAX_STEPS: usize = 24;
/// Buffers the placer sees: rings of every step, whole tensors, gates, staging, decoding.
const MAX_BUFS: usize = MAX_STEPS * MAX_TENSORS + 2 * MAX_TENSORS + 4;

/// Why a graph has no streamed plan (the tensor schedule still runs it).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum StreamError {
    /// More steps than [`MAX_STEPS`].
    TooManySteps,
    /// Node `node` reads input rows that move backwards as its output row grows.
    NotMonotone {
        /// The node.
        node: usize,
    },
    /// The four output maps differ in shape.
    Outputs,
    /// Tensor `tensor` has another precision in the model than in the plan (a plan for an
    /// int16 tensor is [`stream_plan_mixed`]'s with the model's
    /// [`crate::blob::Model::wide_mask`]).
    PrecisionMismatch {
        /// The first tensor whose precisions differ.
        tensor: usize,
    },
}

impl fmt::Display for StreamError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StreamError::TooManySteps => write!(f, "more than {MAX_STEPS} streamed steps"),
            StreamError::NotMonotone { node } => {
                write!(f, "node {node} reads rows out of order")
            }
            StreamError::Outputs => write!(f, "the output maps differ in shape"),
            StreamError::PrecisionMismatch { tensor } => write!(
                f,
                "tensor {tensor} has another precision in the model than in the streamed plan (plan with the model's int16 tensors)"
            ),
        }
    }
}

impl core::error::Error for StreamError {}

/// The streamed schedule of a graph (see the [module docs](super)).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StreamPlan {
    spec: NetSpec,
    nodes: usize,
    steps: [Step; MAX_STEPS],
    n_steps: usize,
    /// Per tensor: kept whole across steps.
    kept: [bool; MAX_TENSORS],
    /// The tensors kept beyond the bottleneck's ([`stream_plan_keeping`]'s mask, the bits
    /// that took effect).
    keep: u64,
    /// The int16 tensors (bit `t`: tensor `t`).
    wide: u64,
    /// Per kept tensor: arena offset (aliased tensors share their root's).
    whole_offset: [usize; MAX_TENSORS],
    /// Per kept tensor: the tensor whose buffer holds it.
    whole_root: [usize; MAX_TENSORS],
    /// Per ECA node: arena offset of its int32 sums / gates.
    gates_offset: [usize; MAX_NODES],
    staging_offset: usize,
    staging_pinned: bool,
    /// The final step hands each output row to the decoder as it is made (one staged row
    /// per head); else the maps are staged whole and decoded after the final step.
    rows_decoded: bool,
    out_h: usize,
    out_w: usize,
    /// Bytes a value of the output maps.
    head_bytes: usize,
    decode_offset: usize,
    decode_bytes: usize,
    bytes: usize,
    graph_macs: u64,
    executed_macs: u64,
    /// Per node: output rows.
    node_h: [usize; MAX_NODES],
}

/// Pixels of tensor `t`.
const fn pixels(g: &Graph, t: TensorId) -> usize {
    let s = g.shape(t);
    s.h * s.w
}

/// Bytes a value of tensor `t` takes: 2 where bit `t` of `wide` is set (int16), else 1.
const fn value_bytes(wide: u64, t: TensorId) -> usize {
    if t < 64 && wide & (1u64 << t) != 0 {
        2
    } else {
        1
    }
}

/// Bytes of one row of tensor `t`.
const fn row_bytes(g: &Graph, wide: u64, t: TensorId) -> usize {
    let s = g.shape(t);
    s.w * s.c * value_bytes(wide, t)
}

/// Bytes of the whole tensor `t`.
const fn tensor_bytes(g: &Graph, wide: u64, t: TensorId) -> usize {
    g.shape(t).len() * value_bytes(wide, t)
}

/// Bytes of ECA node `e`'s sums and gates: int32 per channel, int64 sums for an int16
/// input (whose row sums of a large tensor overflow an int32).
const fn gates_bytes(g: &Graph, wide: u64, e: usize) -> usize {
    4 * value_bytes(wide, g.node(e).inputs[0]) * g.node(e).out_shape.c
}

const fn is_output(g: &Graph, t: TensorId) -> bool {
    let o = g.outputs();
    o[0] == t || o[1] == t || o[2] == t || o[3] == t
}

const fn head_index(g: &Graph, t: TensorId) -> usize {
    let o = g.outputs();
    let mut m = 0;
    while m < 4 {
        if o[m] == t {
            return m;
        }
        m += 1;
    }
    NONE
}

const fn reads_tensor(g: &Graph, n: usize, t: TensorId) -> bool {
    let node = g.node(n);
    let mut j = 0;
    while j < node.n_inputs {
        if node.inputs[j] == t {
            return true;
        }
        j += 1;
    }
    false
}

const fn is_elementwise(g: &Graph, n: usize) -> bool {
    matches!(g.node(n).op, Op::Eca { .. } | Op::Add)
}

const fn is_eca(g: &Graph, n: usize) -> bool {
    matches!(g.node(n).op, Op::Eca { .. })
}

/// The tensors kept whole across steps: those at the graph's lowest resolution (its
/// bottleneck) that outlive the next node: read by a later node too, read by an ECA (which
/// needs the whole tensor), written by an ECA, or read at another resolution; and those of
/// mask `extra` ([`extra_mask`]).
const fn kept_tensors(g: &Graph, extra: u64) -> [bool; MAX_TENSORS] {
    let mut kept = [false; MAX_TENSORS];
    let mut p_min = usize::MAX;
    let mut t = 1;
    while t <= g.len() {
        if pixels(g, t) < p_min {
            p_min = pixels(g, t);
        }
        t += 1;
    }
    t = 1;
    while t <= g.len() {
        if pixels(g, t) == p_min && !is_output(g, t) {
            let mut keep = is_eca(g, t - 1);
            let mut c = 0;
            while c < g.len() {
                if reads_tensor(g, c, t) && (c != t || is_eca(g, c) || pixels(g, c + 1) != p_min) {
                    keep = true;
                }
                c += 1;
            }
            kept[t] = keep;
        }
        if extra_mask(g, extra) & (1u64 << t) != 0 {
            kept[t] = true;
        }
        t += 1;
    }
    // An ECA whose input is kept runs whole, so its output is kept too (in place where the
    // input dies there: the planner aliases it). Rows of a kept tensor are never recomputed,
    // and a sums pass only sums rows it computes.
    let mut n = 0;
    while n < g.len() {
        if is_eca(g, n) && kept[g.node(n).inputs[0]] {
            kept[n + 1] = true;
        }
        n += 1;
    }
    kept
}

/// Nodes needed to compute tensor `t` from the tensors marked available.
const fn cone(g: &Graph, t: TensorId, avail: &[bool; MAX_TENSORS]) -> u64 {
    let mut members = 0u64;
    let mut stack = [0usize; MAX_TENSORS * 2];
    let mut sp = 0;
    stack[sp] = t;
    sp += 1;
    while sp > 0 {
        sp -= 1;
        let x = stack[sp];
        if x == 0 || avail[x] || members & (1u64 << (x - 1)) != 0 {
            continue;
        }
        members |= 1u64 << (x - 1);
        let node = g.node(x - 1);
        let mut j = 0;
        while j < node.n_inputs {
            stack[sp] = node.inputs[j];
            sp += 1;
            j += 1;
        }
    }
    members
}

struct Steps {
    steps: [Step; MAX_STEPS],
    n: usize,
    overflow: bool,
}

impl Steps {
    const fn push(&mut self, kind: StepKind, members: u64) {
        if self.n == MAX_STEPS {
            self.overflow = true;
            return;
        }
        self.steps[self.n] = Step {
            kind,
            members,
            ..EMPTY_STEP
        };
        self.n += 1;
    }
}

/// Sums steps for every ECA node in `members` whose gates are not known yet, in order.
const fn ensure_gates(
    g: &Graph,
    members: u64,
    avail: &[bool; MAX_TENSORS],
    known: &mut [bool; MAX_NODES],
    steps: &mut Steps,
) {
    let mut e = 0;
    while e < g.len() {
        if members & (1u64 << e) != 0 && is_eca(g, e) && !known[e] {
            let input = g.node(e).inputs[0];
            steps.push(StepKind::Sums { eca: e }, cone(g, input, avail));
            known[e] = true;
        }
        e += 1;
    }
}

/// The step list: stores of the kept tensors in order (after the sums steps their cones
/// need), whole-tensor ECA where an ECA reads a kept tensor, then the outputs.
const fn build_steps(g: &Graph, kept: &[bool; MAX_TENSORS]) -> Steps {
    let mut steps = Steps {
        steps: [EMPTY_STEP; MAX_STEPS],
        n: 0,
        overflow: false,
    };
    let mut avail = [false; MAX_TENSORS];
    avail[0] = true;
    let mut known = [false; MAX_NODES];
    let mut n = 0;
    while n < g.len() {
        let t = n + 1;
        if kept[t] {
            let input = g.node(n).inputs[0];
            if is_eca(g, n) && kept[input] {
                steps.push(StepKind::WholeEca { node: n }, 0);
                known[n] = true;
            } else {
                let members = cone(g, t, &avail);
                ensure_gates(g, members, &avail, &mut known, &mut steps);
                steps.push(StepKind::Store { tensor: t }, members);
            }
            avail[t] = true;
        }
        n += 1;
    }
    let o = g.outputs();
    let mut members = 0u64;
    let mut m = 0;
    while m < 4 {
        members |= cone(g, o[m], &avail);
        m += 1;
    }
    ensure_gates(g, members, &avail, &mut known, &mut steps);
    steps.push(StepKind::Outputs, members);
    steps
}

/// Whether tensor `t` is written straight into its final place in step `s` (a stored kept
/// tensor or an output map), not into a ring.
const fn is_sink_write(g: &Graph, s: &Step, t: TensorId) -> bool {
    match s.kind {
        StepKind::Store { tensor } => tensor == t,
        StepKind::Outputs => is_output(g, t),
        _ => false,
    }
}

/// Ring groups of step `s`: every member output has its own ring, except that an ECA or
/// addition writes over the ring of an input that nothing else in the step reads.
const fn assign_rings(g: &Graph, wide: u64, s: &mut Step) {
    let mut n = 0;
    while n < g.len() {
        let t = n + 1;
        if s.is_member(n) && !is_sink_write(g, s, t) {
            s.ring_root[t] = t;
            if is_elementwise(g, n) {
                let node = g.node(n);
                let mut j = 0;
                while j < node.n_inputs {
                    let u = node.inputs[j];
                    let same = value_bytes(wide, u) == value_bytes(wide, t);
                    if u > 0 && same && s.is_member(u - 1) && s.ring_root[u] != NONE {
                        let mut readers = 0;
                        let mut c = 0;
                        while c < g.len() {
                            if s.is_member(c) && reads_tensor(g, c, u) {
                                readers += 1;
                            }
                            c += 1;
                        }
                        if readers == 1 {
                            s.ring_root[t] = s.ring_root[u];
                            break;
                        }
                    }
                    j += 1;
                }
            }
        }
        n += 1;
    }
}

/// The lowest row of `x` that member consumers of `x` still need, given how many rows each
/// has computed (`usize::MAX` when none needs any more).
const fn tail(g: &Graph, s: &Step, c: &Cursor, x: TensorId, except: usize) -> usize {
    let mut tail = usize::MAX;
    let h_x = g.shape(x).h;
    let mut k = 0;
    while k < g.len() {
        if k != except && s.is_member(k) && reads_tensor(g, k, x) {
            let y = c.done(k + 1);
            if y < g.shape(k + 1).h {
                let (lo, hi) = reads(g, k, y);
                let row = if hi < 0 {
                    0
                } else if lo >= h_x as isize {
                    usize::MAX
                } else if lo < 0 {
                    0
                } else {
                    lo as usize
                };
                if row < tail {
                    tail = row;
                }
            }
        }
        k += 1;
    }
    tail
}

/// What simulating one step found.
struct Sim {
    alias_ok: bool,
    pin_ok: bool,
    /// No output row `r` is made before every head has its row `r - 1` (so one staged row
    /// per head suffices when rows are decoded as they come).
    rows_ok: bool,
}

/// Runs step `s`'s pull order without data: sizes its rings, counts rows, and checks that an
/// in-place store (into `alias_src`) and the staging pinned over `host` overwrite only rows
/// nobody reads any more.
const fn simulate(g: &Graph, wide: u64, s: &mut Step, alias_src: usize, host: usize) -> Sim {
    let mut sim = Sim {
        alias_ok: true,
        pin_ok: true,
        rows_ok: true,
    };
    let mut c = Cursor::new(g, s);
    while let Some((n, r)) = c.next(g, s) {
        let t = n + 1;
        s.rows[n] += 1;
        if s.ring_root[t] != NONE {
            let root = s.ring_root[t];
            let mut low = r;
            let mut x = 1;
            while x <= g.len() {
                if s.ring_root[x] == root {
                    let tl = tail(g, s, &c, x, NONE);
                    if tl < low {
                        low = tl;
                    }
                }
                x += 1;
            }
            let need = r - low + 1;
            if need > s.ring_slots[root] {
                s.ring_slots[root] = need;
            }
        } else if let StepKind::Store { tensor } = s.kind {
            if tensor == t && alias_src != NONE {
                let tl = tail(g, s, &c, alias_src, n);
                if tl != usize::MAX && tl <= r {
                    sim.alias_ok = false;
                }
            }
        } else if is_output(g, t) {
            let o = g.outputs();
            let mut m = 0;
            while m < 4 {
                if c.done(o[m]) < r {
                    sim.rows_ok = false;
                }
                let mut k = 0;
                while k < g.len() {
                    if s.is_member(k) && reads_tensor(g, k, o[m]) {
                        sim.rows_ok = false;
                    }
                    k += 1;
                }
                m += 1;
            }
            if host != NONE {
                // This output row lands on host rows `..= last / row_bytes`: they must be
                // dead.
                let w = g.shape(t).w * value_bytes(wide, t);
                let last = (4 * r + head_index(g, t)) * w + w - 1;
                let tl = tail(g, s, &c, host, NONE);
                if tl != usize::MAX && tl <= last / row_bytes(g, wide, host) {
                    sim.pin_ok = false;
                }
            }
        }
    }
    // The row kernels want a ring at least as deep as one output row reads.
    let mut n = 0;
    while n < g.len() {
        if s.is_member(n) {
            // Convolutions, pooling and upsampling read a window of rows (ECA and additions
            // one row).
            let span = match g.node(n).op {
                Op::Conv { spec, .. } => crate::kernels::row_span(spec),
                Op::MaxPool { .. } | Op::Upsample { .. } => {
                    match crate::kernels::ResampleGeometry::for_node(g, n) {
                        Some(Ok(r)) => r.row_span(),
                        _ => 0,
                    }
                }
                Op::Eca { .. } | Op::Add => 0,
            };
            if span > 0 {
                let u = g.node(n).inputs[0];
                if u > 0 && s.ring_root[u] != NONE {
                    let h = g.shape(u).h;
                    let need = if span < h { span } else { h };
                    let root = s.ring_root[u];
                    if s.ring_slots[root] < need {
                        s.ring_slots[root] = need;
                    }
                }
            }
        }
        n += 1;
    }
    sim
}

const fn check_monotone(g: &Graph) -> Result<(), StreamError> {
    let mut n = 0;
    while n < g.len() {
        let h = g.node(n).out_shape.h;
        let mut y = 1;
        while y < h {
            let (a0, b0) = reads(g, n, y - 1);
            let (a1, b1) = reads(g, n, y);
            if a1 < a0 || b1 < b0 {
                return Err(StreamError::NotMonotone { node: n });
            }
            y += 1;
        }
        n += 1;
    }
    let o = g.outputs();
    let s0 = g.shape(o[0]);
    let mut m = 1;
    while m < 4 {
        let s = g.shape(o[m]);
        if s.h != s0.h || s.w != s0.w || s.c != 1 {
            return Err(StreamError::Outputs);
        }
        m += 1;
    }
    Ok(())
}

/// The kept tensor whose buffer kept tensor `t` shares (in-place ECA or addition into an
/// input that dies there), or `t` itself.
const fn alias_input(g: &Graph, wide: u64, kept: &[bool; MAX_TENSORS], t: TensorId) -> usize {
    let n = t - 1;
    if !is_elementwise(g, n) {
        return NONE;
    }
    let node = g.node(n);
    let mut j = 0;
    while j < node.n_inputs {
        let u = node.inputs[j];
        if u > 0 && kept[u] {
            let su = g.shape(u);
            let st = g.shape(t);
            let same = value_bytes(wide, u) == value_bytes(wide, t);
            if same && su.c == st.c && su.h == st.h && su.w == st.w {
                if let Some(last) = g.last_use(u) {
                    if last == n {
                        return u;
                    }
                }
            }
        }
        j += 1;
    }
    NONE
}

/// Computes the streamed plan of `graph`; const-evaluable, so firmware sizes its arena at
/// compile time with [`StreamPlan::bytes`]. The smallest arena: only the bottleneck's tensors
/// are kept whole, everything else is recomputed ([`stream_plan_keeping`] and
/// [`stream_plan_within`] trade arena bytes for less recomputation).
pub const fn stream_plan(graph: &Graph) -> Result<StreamPlan, StreamError> {
    stream_plan_keeping(graph, 0)
}

/// Bit `t` for every tensor `t` of the graph (the input frame included).
const fn tensor_mask(g: &Graph) -> u64 {
    let n = g.len() + 1;
    if n >= 64 {
        u64::MAX
    } else {
        (1u64 << n) - 1
    }
}

/// The bits of `keep` that name a tensor [`stream_plan_keeping`] can keep: a node's output
/// that is not an output map.
const fn extra_mask(g: &Graph, keep: u64) -> u64 {
    let mut m = 0u64;
    let mut t = 1;
    while t <= g.len() && t < 64 {
        if keep & (1u64 << t) != 0 && !is_output(g, t) {
            m |= 1u64 << t;
        }
        t += 1;
    }
    m
}

/// [`stream_plan`], also keeping whole every tensor of mask `keep` (bit `t`: tensor `t`, a
/// node's output; bits of the input frame, of the output maps and past the graph are
/// ignored): a kept tensor is computed once, in a step of its own, and read whole by the
/// later steps instead of being recomputed, and an ECA whose input is kept runs whole
/// instead of needing a sums pass. More arena, fewer executed MACs; keeping every tensor
/// that outlives the next node executes exactly the graph's MACs. Const-evaluable: the
/// firmware plans with the mask the host chose ([`stream_plan_within`], `quantize inspect
/// --stream-budget`). The four maps are the same bytes whatever the mask.
pub const fn stream_plan_keeping(graph: &Graph, keep: u64) -> Result<StreamPlan, StreamError> {
    stream_plan_mixed(graph, keep, 0)
}

/// [`stream_plan_keeping`] for a model whose tensors of mask `wide` are int16 (bit `t`:
/// tensor `t`, as [`crate::blob::Model::wide_mask`] gives it): their rings, kept buffers,
/// staging and ECA sums take two bytes a value (int64 sums), a tensor is written in place
/// only over one of its own precision, and the four output maps must share one precision
/// ([`StreamError::Outputs`] otherwise). Bits past the graph are ignored. With `wide = 0`
/// it is [`stream_plan_keeping`].
pub const fn stream_plan_mixed(
    graph: &Graph,
    keep: u64,
    wide: u64,
) -> Result<StreamPlan, StreamError> {
    let g = graph;
    if let Err(e) = check_monotone(g) {
        return Err(e);
    }
    let wide = wide & tensor_mask(g);
    let heads = g.outputs();
    let head_bytes = value_bytes(wide, heads[0]);
    let mut m = 1;
    while m < 4 {
        if value_bytes(wide, heads[m]) != head_bytes {
            return Err(StreamError::Outputs);
        }
        m += 1;
    }
    let kept = kept_tensors(g, keep);
    let built = build_steps(g, &kept);
    if built.overflow {
        return Err(StreamError::TooManySteps);
    }
    let mut steps = built.steps;
    let n_steps = built.n;

    // Whole buffers: aliasing decided by simulation (an alias that would overwrite a row
    // still read falls back to a buffer of its own).
    let mut whole_root = [NONE; MAX_TENSORS];
    let mut t = 0;
    while t <= g.len() {
        if kept[t] {
            whole_root[t] = t;
        }
        t += 1;
    }
    let final_step = n_steps - 1;
    // Host of the staging: the largest kept buffer the final step reads.
    let mut host = NONE;
    t = 1;
    while t <= g.len() {
        if kept[t] {
            let mut c = 0;
            while c < g.len() {
                if steps[final_step].is_member(c) && reads_tensor(g, c, t) {
                    let better =
                        host == NONE || tensor_bytes(g, wide, t) > tensor_bytes(g, wide, host);
                    if better {
                        host = t;
                    }
                }
                c += 1;
            }
        }
        t += 1;
    }
    let out = g.output_shape();
    let staging_bytes = 4 * out.h * out.w * head_bytes;
    if host != NONE && tensor_bytes(g, wide, host) < staging_bytes {
        host = NONE;
    }
    let mut pin = host != NONE;
    let mut rows_ok = false;

    let mut s = 0;
    while s < n_steps {
        let st = &mut steps[s];
        match st.kind {
            StepKind::WholeEca { node } => {
                let t = node + 1;
                let u = alias_input(g, wide, &kept, t);
                if u != NONE {
                    whole_root[t] = whole_root[u];
                }
            }
            _ => {
                assign_rings(g, wide, st);
                let alias = match st.kind {
                    StepKind::Store { tensor } => alias_input(g, wide, &kept, tensor),
                    _ => NONE,
                };
                let h = if s == final_step && pin { host } else { NONE };
                let sim = simulate(g, wide, st, alias, h);
                if let StepKind::Store { tensor } = st.kind {
                    if alias != NONE && sim.alias_ok {
                        whole_root[tensor] = whole_root[alias];
                    }
                }
                if s == final_step {
                    pin &= sim.pin_ok;
                    rows_ok = sim.rows_ok;
                }
            }
        }
        s += 1;
    }

    // Lifetimes of the whole buffers and the gates, in steps.
    let mut bufs = [EMPTY; MAX_BUFS];
    let mut count = 0;
    let mut first = [NONE; MAX_TENSORS];
    let mut last = [0usize; MAX_TENSORS];
    s = 0;
    while s < n_steps {
        let st = &steps[s];
        t = 1;
        while t <= g.len() {
            if kept[t] {
                let r = whole_root[t];
                let mut used = false;
                match st.kind {
                    StepKind::Store { tensor } => used = tensor == t,
                    StepKind::WholeEca { node } => {
                        used = node + 1 == t || g.node(node).inputs[0] == t
                    }
                    _ => {}
                }
                let mut c = 0;
                while c < g.len() {
                    if st.is_member(c) && reads_tensor(g, c, t) {
                        used = true;
                    }
                    c += 1;
                }
                if used {
                    if first[r] == NONE {
                        first[r] = s;
                    }
                    last[r] = s;
                }
            }
            t += 1;
        }
        s += 1;
    }
    let mut whole_buf = [NONE; MAX_TENSORS];
    t = 1;
    while t <= g.len() {
        if kept[t] && whole_root[t] == t && first[t] != NONE {
            let mut size = tensor_bytes(g, wide, t);
            let mut tt = t + 1;
            while tt <= g.len() {
                if kept[tt] && whole_root[tt] == t && tensor_bytes(g, wide, tt) > size {
                    size = tensor_bytes(g, wide, tt);
                }
                tt += 1;
            }
            bufs[count] = Buf {
                size,
                first: first[t],
                last: last[t],
                offset: 0,
            };
            whole_buf[t] = count;
            count += 1;
        }
        t += 1;
    }
    // Gates: from the sums step to the last step applying them.
    let mut gates_buf = [NONE; MAX_NODES];
    let mut e = 0;
    while e < g.len() {
        if is_eca(g, e) {
            let mut f = NONE;
            let mut l = 0;
            s = 0;
            while s < n_steps {
                let st = &steps[s];
                let here = match st.kind {
                    StepKind::Sums { eca } => eca == e,
                    _ => false,
                } || st.is_member(e);
                if here {
                    if f == NONE {
                        f = s;
                    }
                    l = s;
                }
                s += 1;
            }
            if f != NONE {
                bufs[count] = Buf {
                    size: gates_bytes(g, wide, e),
                    first: f,
                    last: l,
                    offset: 0,
                };
                gates_buf[e] = count;
                count += 1;
            }
        }
        e += 1;
    }
    // Rings: live during their step.
    let mut ring_buf = [[NONE; MAX_TENSORS]; MAX_STEPS];
    s = 0;
    while s < n_steps {
        t = 1;
        while t <= g.len() {
            if steps[s].ring_root[t] == t {
                bufs[count] = Buf {
                    size: steps[s].ring_slots[t] * row_bytes(g, wide, t),
                    first: s,
                    last: s,
                    offset: 0,
                };
                ring_buf[s][t] = count;
                count += 1;
            }
            t += 1;
        }
        s += 1;
    }
    // Two ways to end the frame; the planner keeps the one of fewer bytes.
    // Rows decoded: one staged row per head and the streaming decoder's scratch, both live
    // during the final step.
    let dec_bytes = if head_bytes == 2 {
        crate::grasp::stream_scratch_bytes::<i16>(
            out.h,
            out.w,
            &crate::grasp::DecodeConfig::DEFAULT,
        )
    } else {
        crate::grasp::stream_scratch_bytes::<i8>(out.h, out.w, &crate::grasp::DecodeConfig::DEFAULT)
    };
    let row_base = count;
    let mut row_bufs = bufs;
    row_bufs[count] = Buf {
        size: 4 * out.w * head_bytes,
        first: final_step,
        last: final_step,
        offset: 0,
    };
    row_bufs[count + 1] = Buf {
        size: dec_bytes,
        first: final_step,
        last: final_step,
        offset: 0,
    };
    let (row_bufs, row_bytes_total) = place_best(&row_bufs, count + 2);
    // Maps staged whole: inside their host when the simulation allowed it, else a buffer of
    // their own from the final step to decoding; the decoder's scratch after the final step.
    let decode_step = n_steps;
    let staging_buf = if pin {
        NONE
    } else {
        bufs[count] = Buf {
            size: staging_bytes,
            first: final_step,
            last: decode_step,
            offset: 0,
        };
        count += 1;
        count - 1
    };
    let (staged_bufs, mut staged_total) = place_best(&bufs, count);
    let staging_offset = if pin {
        staged_bufs[whole_buf[whole_root[host]]].offset
    } else {
        staged_bufs[staging_buf].offset
    };
    // Decoding runs with only the staging live: below it if it fits, else above it.
    let staged_decode = if dec_bytes <= staging_offset {
        0
    } else {
        align_up(staging_offset + staging_bytes)
    };
    if staged_decode + dec_bytes > staged_total {
        staged_total = staged_decode + dec_bytes;
    }
    if staging_offset + staging_bytes > staged_total {
        staged_total = staging_offset + staging_bytes;
    }
    let rows_decoded = rows_ok && row_bytes_total <= staged_total;
    let (bufs, best_bytes) = if rows_decoded {
        (row_bufs, row_bytes_total)
    } else {
        (staged_bufs, staged_total)
    };

    let mut plan = StreamPlan {
        spec: g.spec(),
        nodes: g.len(),
        steps,
        n_steps,
        kept,
        keep: extra_mask(g, keep),
        wide,
        whole_offset: [0; MAX_TENSORS],
        whole_root,
        gates_offset: [0; MAX_NODES],
        staging_offset: 0,
        staging_pinned: pin && !rows_decoded,
        rows_decoded,
        out_h: out.h,
        out_w: out.w,
        head_bytes,
        decode_offset: 0,
        decode_bytes: dec_bytes,
        bytes: best_bytes,
        graph_macs: g.macs(),
        executed_macs: 0,
        node_h: [0; MAX_NODES],
    };
    let mut n = 0;
    while n < g.len() {
        plan.node_h[n] = g.node(n).out_shape.h;
        n += 1;
    }
    t = 1;
    while t <= g.len() {
        if kept[t] {
            let r = whole_root[t];
            if whole_buf[r] != NONE {
                plan.whole_offset[t] = bufs[whole_buf[r]].offset;
            }
        }
        t += 1;
    }
    e = 0;
    while e < g.len() {
        if gates_buf[e] != NONE {
            plan.gates_offset[e] = bufs[gates_buf[e]].offset;
        }
        e += 1;
    }
    s = 0;
    while s < n_steps {
        t = 1;
        while t <= g.len() {
            if ring_buf[s][t] != NONE {
                plan.steps[s].ring_offset[t] = bufs[ring_buf[s][t]].offset;
            }
            t += 1;
        }
        s += 1;
    }
    if rows_decoded {
        plan.staging_offset = bufs[row_base].offset;
        plan.decode_offset = bufs[row_base + 1].offset;
    } else {
        plan.staging_offset = staging_offset;
        plan.decode_offset = staged_decode;
    }
    // Executed MACs: each node's MACs times the fraction of its rows each step computes.
    let mut macs = 0u64;
    n = 0;
    while n < g.len() {
        let h = g.node(n).out_shape.h as u64;
        let mut rows = 0u64;
        s = 0;
        while s < n_steps {
            rows += plan.steps[s].rows[n] as u64;
            s += 1;
        }
        if let Some(m) = (g.node_macs(n) * rows).checked_div(h) {
            macs += m;
        }
        n += 1;
    }
    plan.executed_macs = macs;
    Ok(plan)
}

impl StreamPlan {
    /// The spec of the graph the plan was computed for.
    pub const fn spec(&self) -> NetSpec {
        self.spec
    }
    /// Arena bytes (the input frame is not in the arena: the caller passes it to the run).
    pub const fn bytes(&self) -> usize {
        self.bytes
    }
    /// Number of steps.
    pub const fn step_count(&self) -> usize {
        self.n_steps
    }
    /// Step `i` (panics when out of range, like indexing).
    pub const fn step(&self, i: usize) -> &Step {
        assert!(i < self.n_steps);
        &self.steps[i]
    }
    /// The steps in order.
    pub fn steps(&self) -> &[Step] {
        &self.steps[..self.n_steps]
    }
    /// The tensors this plan keeps whole beyond the bottleneck's: the mask given to
    /// [`stream_plan_keeping`], less the bits it ignores (0 for [`stream_plan`]).
    pub const fn keep_mask(&self) -> u64 {
        self.keep
    }
    /// The int16 tensors the plan was sized for (bit `t`: tensor `t`; 0 for an int8 model).
    pub const fn wide_mask(&self) -> u64 {
        self.wide
    }
    /// Bytes a value of tensor `t` takes in this plan (2 for an int16 tensor, else 1).
    pub const fn value_bytes(&self, t: TensorId) -> usize {
        value_bytes(self.wide, t)
    }
    /// True when tensor `t` is kept whole across steps.
    pub const fn is_kept(&self, t: TensorId) -> bool {
        t < MAX_TENSORS && self.kept[t]
    }
    /// Arena range of kept tensor `t` (empty for other tensors).
    pub const fn whole_range(&self, t: TensorId, len: usize) -> Range<usize> {
        if !self.is_kept(t) {
            return 0..0;
        }
        self.whole_offset[t]..self.whole_offset[t] + len
    }
    /// The kept tensor whose buffer holds kept tensor `t` (itself unless written in place).
    pub const fn whole_root(&self, t: TensorId) -> Option<TensorId> {
        if self.is_kept(t) {
            Some(self.whole_root[t])
        } else {
            None
        }
    }
    /// Arena offset of ECA node `n`'s channel sums, then gates (one int32 per channel; the
    /// sums of an int16 input are int64).
    pub const fn gates_offset(&self, n: usize) -> usize {
        if n < MAX_NODES {
            self.gates_offset[n]
        } else {
            0
        }
    }
    /// Arena offset of the output staging: row `y` of head `m` at `offset + (4 y + m) * w`
    /// values ([`StreamPlan::head_bytes`] each).
    pub const fn staging_offset(&self) -> usize {
        self.staging_offset
    }
    /// True when the staging lies in rows of the bottleneck that the final step no longer
    /// reads (proved by the planner's simulation).
    pub const fn staging_pinned(&self) -> bool {
        self.staging_pinned
    }
    /// True when the final step hands each output row to the grasp decoder as it makes it
    /// (the staging then holds one row per head: row `y` of head `m` at `offset + m w`);
    /// false when the maps are staged whole (row `y` of head `m` at `offset + (4 y + m) w`)
    /// and decoded after the final step. The planner picks whichever needs fewer bytes.
    pub const fn rows_decoded(&self) -> bool {
        self.rows_decoded
    }
    /// Arena bytes of the output staging (`4 w` values when [`StreamPlan::rows_decoded`],
    /// else `4 h w`).
    pub const fn staging_bytes(&self) -> usize {
        let (h, w) = (self.out_h, self.out_w * self.head_bytes());
        if self.rows_decoded {
            4 * w
        } else {
            4 * h * w
        }
    }
    /// Bytes a value of the output maps takes (2 for int16 heads).
    pub const fn head_bytes(&self) -> usize {
        self.head_bytes
    }
    /// Arena range of the grasp-decoding scratch: the streaming decoder's
    /// ([`crate::grasp::GraspStream`]) with [`crate::grasp::DecodeConfig::DEFAULT`], its f32
    /// scratch first, then its int8 rings.
    pub const fn decode_scratch_range(&self) -> Range<usize> {
        self.decode_offset..self.decode_offset + self.decode_bytes
    }
    /// The graph's MACs per frame.
    pub const fn graph_macs(&self) -> u64 {
        self.graph_macs
    }
    /// MACs the schedule executes per frame, recomputation included.
    pub const fn executed_macs(&self) -> u64 {
        self.executed_macs
    }
    /// How many times node `n`'s rows are computed per frame, in hundredths (100: once).
    pub const fn node_runs_percent(&self, n: usize) -> usize {
        if n >= self.nodes {
            return 0;
        }
        let mut rows = 0;
        let mut s = 0;
        while s < self.n_steps {
            rows += self.steps[s].rows[n];
            s += 1;
        }
        let h = self.node_h[n];
        match (rows * 100).checked_div(h) {
            Some(v) => v,
            None => 0,
        }
    }
}

/// The streamed plan of `graph` that executes the fewest MACs in at most `budget` arena
/// bytes, found greedily: starting from [`stream_plan`]'s, it keeps one more tensor at a
/// time ([`stream_plan_keeping`]), the one that saves the most executed MACs per arena byte
/// added while the plan stays within `budget`, until no tensor saves any. A budget below
/// [`stream_plan`]'s bytes gives [`stream_plan`]'s plan (the smallest there is); a budget of
/// the tensor schedule's arena typically ends at the graph's MACs. Not `const` (it plans up
/// to a few hundred times; about three plans' worth of stack): the host runs it and a
/// firmware plans with its [`StreamPlan::keep_mask`].
pub fn stream_plan_within(graph: &Graph, budget: usize) -> Result<StreamPlan, StreamError> {
    stream_plan_mixed_within(graph, 0, budget)
}

/// [`stream_plan_within`] for a model whose tensors of mask `wide` are int16
/// ([`stream_plan_mixed`]).
pub fn stream_plan_mixed_within(
    graph: &Graph,
    wide: u64,
    budget: usize,
) -> Result<StreamPlan, StreamError> {
    let mut cur = stream_plan_mixed(graph, 0, wide)?;
    loop {
        let mut best: Option<(f64, StreamPlan)> = None;
        let mut t = 1;
        while t <= graph.len() && t < 64 {
            let bit = 1u64 << t;
            if cur.keep & bit == 0 && extra_mask(graph, bit) != 0 {
                if let Ok(p) = stream_plan_mixed(graph, cur.keep | bit, wide) {
                    if p.bytes <= budget && p.executed_macs < cur.executed_macs {
                        let saved = (cur.executed_macs - p.executed_macs) as f64;
                        let added = p.bytes.saturating_sub(cur.bytes).max(1) as f64;
                        let score = saved / added;
                        if best.as_ref().is_none_or(|(b, _)| score > *b) {
                            best = Some((score, p));
                        }
                    }
                }
            }
            t += 1;
        }
        match best {
            Some((_, p)) => cur = p,
            None => return Ok(cur),
        }
    }
}
