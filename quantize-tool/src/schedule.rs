//! The two execution schedules of the int8 runtime ([`Schedule`]: tensors and streamed), what
//! each costs for a graph ([`ScheduleCost`]: arena bytes and executed MACs), and which one the
//! host runs by default ([`Schedule::HOST_DEFAULT`]).

use eca_grasp::graph::Graph;
use eca_grasp::graph::MAX_TENSORS;
use eca_grasp::plan::{plan, plan_mixed};
use eca_grasp::stream::{stream_plan_mixed, StreamError};
use serde::Serialize;

/// The execution schedule of the int8 runtime.
///
/// Both compute every output value with the same int8 kernels on the same values, so the
/// four output maps (and the grasps decoded from them) are byte-identical; they differ in
/// the arena they need and the MACs they execute.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Schedule {
    /// One node at a time over whole tensors ([`eca_grasp::plan`],
    /// [`Runner`](eca_grasp::runner::Runner)): the input frame lives in the arena, and every
    /// node output can be observed. The host default ([`Schedule::HOST_DEFAULT`]).
    Tensors,
    /// The whole network a few rows at a time ([`eca_grasp::stream`],
    /// [`StreamRunner`](eca_grasp::stream::StreamRunner)): a much smaller arena that excludes
    /// the input frame, at the cost of recomputation; only the final maps exist, so nothing
    /// per tensor can be observed.
    Streamed,
}

/// What one schedule needs for one graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct ScheduleCost {
    /// Arena bytes (for [`Schedule::Streamed`], excluding the input frame).
    pub arena_bytes: usize,
    /// MACs executed per frame, recomputation included.
    pub executed_macs: u64,
    /// The graph's MACs per frame.
    pub graph_macs: u64,
}

impl ScheduleCost {
    /// `executed_macs / graph_macs` (1 for the tensor schedule).
    pub fn macs_ratio(&self) -> f64 {
        self.executed_macs as f64 / self.graph_macs.max(1) as f64
    }
}

impl Schedule {
    /// Both schedules, tensors first.
    pub const ALL: [Schedule; 2] = [Schedule::Tensors, Schedule::Streamed];

    /// `tensors` or `streamed` (the `--schedule` value).
    pub fn name(self) -> &'static str {
        match self {
            Schedule::Tensors => "tensors",
            Schedule::Streamed => "streamed",
        }
    }

    /// The arena and MACs of this schedule for `graph` with every tensor int8; the
    /// streamed schedule fails where the graph has no streamed plan.
    pub fn cost(self, graph: &Graph) -> Result<ScheduleCost, StreamError> {
        self.cost_mixed(graph, 0)
    }

    /// [`Schedule::cost`] with the tensors of mask `wide` int16 (bit `t`: tensor `t`, as
    /// [`eca_grasp::blob::Model::wide_mask`] gives it): both plans count them at two bytes a
    /// value (the streamed one is its smallest plan, [`stream_plan_mixed`]).
    pub fn cost_mixed(self, graph: &Graph, wide: u64) -> Result<ScheduleCost, StreamError> {
        Ok(match self {
            Schedule::Tensors => ScheduleCost {
                arena_bytes: if wide == 0 {
                    plan(graph).bytes()
                } else {
                    let mut w = [false; MAX_TENSORS];
                    for (t, v) in w.iter_mut().enumerate().take(64) {
                        *v = wide >> t & 1 == 1;
                    }
                    plan_mixed(graph, &w).bytes()
                },
                executed_macs: graph.macs(),
                graph_macs: graph.macs(),
            },
            Schedule::Streamed => {
                let sp = stream_plan_mixed(graph, 0, wide)?;
                ScheduleCost {
                    arena_bytes: sp.bytes(),
                    executed_macs: sp.executed_macs(),
                    graph_macs: sp.graph_macs(),
                }
            }
        })
    }

    /// The schedule `quantize detect` and `quantize eval` run on the host when `--schedule`
    /// is not given: the tensor schedule, the faster one there. The host has memory to spare,
    /// and the streamed schedule's host path is serial (an `eval` of the 50 shared images,
    /// float + int8: 30.7 s streamed, 4.3 s tensors; one `detect`: 556 ms against 53 ms).
    /// Both give the same maps. A board short of RAM wants the smaller arena, usually the
    /// streamed one: `quantize inspect` prints both ([`Schedule::cost`]).
    pub const HOST_DEFAULT: Schedule = Schedule::Tensors;

    /// `requested`, or [`Schedule::HOST_DEFAULT`] when none was requested.
    pub fn choose(requested: Option<Schedule>) -> Schedule {
        requested.unwrap_or(Schedule::HOST_DEFAULT)
    }
}

impl std::fmt::Display for Schedule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_host_default_is_the_tensor_schedule_and_a_request_wins() {
        assert_eq!(Schedule::HOST_DEFAULT, Schedule::Tensors);
        assert_eq!(Schedule::choose(None), Schedule::Tensors);
        for s in Schedule::ALL {
            assert_eq!(Schedule::choose(Some(s)), s);
        }
        assert_eq!(Schedule::Streamed.to_string(), "streamed");
        assert_eq!(
            serde_json::to_value(Schedule::Tensors).unwrap(),
            serde_json::json!("tensors")
        );
    }
}
