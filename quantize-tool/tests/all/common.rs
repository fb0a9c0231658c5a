//! Helpers the test files share: running the `quantize` binary and reading its output; a
//! random-weight model with generated calibration scenes.

use std::process::{Command, Output};

use eca_grasp::float_ref::{FloatModel, StateDict, Tensor};
use eca_grasp::graph::{Graph, NetSpec};

/// Runs the `quantize` binary with `args` and waits for it.
pub fn quantize(args: &[&dyn AsRef<std::ffi::OsStr>]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_quantize"));
    for a in args {
        c.arg(a);
    }
    c.output().expect("running the quantize binary")
}

/// Its standard error, as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Its standard output, as text.
pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// A random-weight model of `spec` (seed `seed`) and three generated scenes of the set `seed`
/// as its calibration inputs.
pub fn model_and_inputs(spec: NetSpec, seed: u64) -> (FloatModel, Vec<Tensor>) {
    let graph = Graph::new(spec).unwrap();
    let model = FloatModel::new(graph, &StateDict::random(&graph, seed)).unwrap();
    let inputs = (0..3)
        .map(|i| {
            let scene = quantize_tool::synth::scene(seed, i);
            quantize_tool::synth::scene_input(&scene, spec.in_channels, spec.height)
                .unwrap()
                .input
        })
        .collect();
    (model, inputs)
}
