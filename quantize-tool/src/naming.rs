//! How the tool names a graph's tensors in its messages ([`tensor_name`]): `input`, or the
//! node's label, with its state-dict prefix where that differs.

use eca_grasp::graph::{Graph, Op, TensorId};

/// How tensor `t` of `graph` is named in errors: `input`, or the node's label with its
/// state-dict prefix where that differs (`bn1 (conv1)`).
pub fn tensor_name(graph: &Graph, t: TensorId) -> String {
    if t == 0 {
        return "input".to_string();
    }
    let node = graph.node(t - 1);
    match node.op {
        Op::Conv { name, .. } | Op::Eca { name, .. } if name != node.label => {
            format!("{} ({name})", node.label)
        }
        _ => node.label.to_string(),
    }
}
