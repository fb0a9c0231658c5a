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

/// The version-3 form of a format-4 mixed blob: each convolution from an int8 to an int16
/// tensor with its bias back to int32 (the int8 recipe's record, as the quantizer wrote
/// format 3), written as version 3.
pub fn as_version_3(blob: &[u8]) -> Vec<u8> {
    use eca_grasp::blob::{write_blob_format, LayerRecord, Model, TensorQuant};
    use eca_grasp::graph::Op;
    use eca_grasp::kernels::Precision;
    let m = Model::from_bytes(blob).unwrap();
    let g = *m.graph();
    let mut records = Vec::new();
    for i in 0..g.len() {
        let v = m.layer(i).unwrap();
        let mut sections: Vec<Vec<u8>> = v.sections().iter().map(|s| s.to_vec()).collect();
        let node = g.node(i);
        if matches!(node.op, Op::Conv { .. })
            && m.precision(node.inputs[0]) == Precision::Int8
            && m.precision(i + 1) == Precision::Int16
        {
            sections[1] = sections[1]
                .chunks_exact(8)
                .flat_map(|b| {
                    let v = i64::from_le_bytes(b.try_into().unwrap());
                    i32::try_from(v).unwrap().to_le_bytes()
                })
                .collect();
        }
        records.push(LayerRecord {
            op: v.op(),
            scalars: v.scalars().to_vec(),
            sections,
        });
    }
    let quants: Vec<TensorQuant> = (0..g.tensor_count())
        .map(|t| m.tensor_quant(t).unwrap())
        .collect();
    let precisions: Vec<Precision> = (0..g.tensor_count()).map(|t| m.precision(t)).collect();
    write_blob_format(3, g.spec(), &quants, &precisions, &records, m.metadata()).unwrap()
}

/// `auto`'s greedy pass of `model` ([`quantize_tool::precision::greedy_within`], as
/// `--precision auto` measures it), calibrated on `inputs` (method `method`), within 1.5
/// times its all-int8 tensor arena: a mixed blob (metadata `t`). The greedy pass alone, since
/// on these small models every tensor int16 fits that budget and `auto` would take it.
pub fn mixed_blob(
    model: &FloatModel,
    inputs: &[Tensor],
    method: quantize_tool::calibrate::Method,
) -> Vec<u8> {
    use quantize_tool::precision::{arena_bytes, blob_for, greedy_within, measure_groups};
    let base = arena_bytes(model.graph(), &[]);
    let obs = quantize_tool::calibrate::calibrate(model, inputs).unwrap();
    let measured = measure_groups(model, &obs, method, inputs, 8).unwrap();
    let budget = (quantize_tool::schedule::Schedule::Tensors, base + base / 2);
    let (p, _) = greedy_within(model, &obs, method, &measured, budget).unwrap();
    blob_for(model, &obs, method, &p, "t").unwrap()
}
