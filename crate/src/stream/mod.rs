//! The streamed schedule: the whole network in an arena a few rows deep, instead of whole
//! tensors (see [`crate::plan`] for the tensor-at-a-time schedule).
//!
//! ```
//! use eca_grasp::graph::{Arch, Graph, NetSpec};
//! use eca_grasp::stream::{stream_plan, StreamPlan};
//!
//! const G: Graph = match Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 32, 224, 224)) {
//!     Ok(g) => g,
//!     Err(_) => panic!("unsupported spec"),
//! };
//! const P: StreamPlan = match stream_plan(&G) {
//!     Ok(p) => p,
//!     Err(_) => panic!("no streamed plan"),
//! };
//! // The paper's network in at most 512 KiB (the tensor schedule needs 4,014,080 bytes),
//! // at most 1.5 times the graph's MACs.
//! assert!(P.bytes() <= 512 * 1024);
//! assert!(P.executed_macs() * 2 <= 3 * P.graph_macs());
//! ```
//!
//! # Design
//!
//! Every node can run one output row at a time from a few input rows: a `k x k` convolution
//! reads `k` rows, a stride-`s` transposed one `ceil(k / s)`, an ECA scaling or an addition
//! one. The planner ([`stream_plan`], a `const fn` over the one graph description) derives:
//!
//! * **Kept tensors.** Only tensors at the graph's lowest resolution (its bottleneck) that
//!   outlive the next node are kept whole: in ECA-GraspNet and GR-ConvNet3 the 4C x H/4 x W/4
//!   trunk through the residual blocks (one buffer: each block's addition writes its output
//!   over its input, which is legal row by row because the block's first convolution has
//!   already read the rows it overwrites; the planner's simulation checks it).
//!   [`stream_plan_keeping`] keeps more tensors (a mask), for less recomputation in more
//!   arena, and [`stream_plan_within`] picks the mask for an arena budget: ECA-GraspNet C = 32
//!   at 224 executes 1.40x its MACs in 523,904 bytes, 1.13x in 1,232,896 and 1.00x in
//!   4,014,080 (the tensor schedule's arena).
//! * **Steps.** In graph order, each kept tensor is produced by a streamed pass over the
//!   nodes it depends on, back to the input frame or an earlier kept tensor, and recomputing
//!   everything else (the skips `e1`, `e2` are recomputed from the frame, not kept). ECA
//!   needs its input's channel means before it can scale the first row, so every ECA whose
//!   input is not kept gets a *sums* pass first (its cone streamed once more, only the sums
//!   kept); an ECA on a kept tensor runs whole. The last pass writes the four output maps.
//!   ECA-GraspNet: sums(eca2), store(bn3), eca3 (whole), res1..res4, sums(eca4),
//!   sums(eca5), outputs; GR-ConvNet3: store(bn3), res1..res5, outputs.
//! * **Rings.** Within a pass, each node's output lives in a ring of rows; an ECA or an
//!   addition writes over the ring of an input that nothing else reads. The pass runs in a
//!   demand-driven pull order ([`cursor`](self)'s): for each sink row, each node computes just
//!   the rows its consumers need next. The planner runs the same order without data and sizes
//!   each ring as the largest distance between the newest row and the lowest row a consumer
//!   still reads.
//! * **Outputs and decoding.** The grasps are decoded by the streaming decoder
//!   ([`crate::grasp::GraspStream`]), in one of two ways; the planner keeps the one of fewer
//!   bytes ([`StreamPlan::rows_decoded`] says which). *Rows decoded*: the final pass stages
//!   one row per head, and as soon as row `y` of all four heads is made it goes into the
//!   decoder, whose scratch (a few dozen rows) is live during the final pass; nothing the
//!   size of a map is kept. *Maps staged*: the four maps are written row-interleaved (row `y`
//!   of each head together) into a staging area, which, where the simulation shows it, lies
//!   in rows of the bottleneck the final pass no longer reads (its rows die twice as fast as
//!   the maps grow at C = 32); the rows go into the decoder after the final pass, with only
//!   the staging live. Either way [`StreamRunner::run_detect`] gives the same grasps and
//!   `maps-crc32`, and [`StreamRunner::run_rows`] hands the rows to a caller's sink.
//!
//! Every output value is computed by the same kernels ([`crate::kernels::Backend`]'s row
//! entry points; for int16 tensors the 16x8 row kernels of [`crate::kernels::wide`]) on the
//! same values, so the four maps are byte-identical to the tensor schedule's; only the order
//! and the storage change. A model with int16 tensors runs on the plan of
//! [`stream_plan_mixed`], which sizes them at two bytes a value.

mod cursor;
mod plan;
mod run;
mod step;

pub use plan::{
    stream_plan, stream_plan_keeping, stream_plan_mixed, stream_plan_mixed_within,
    stream_plan_within, StreamError, StreamPlan, MAX_STEPS,
};
pub use run::{Detection, StreamRunner};
pub use step::{Step, StepKind};
