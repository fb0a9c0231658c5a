//! Writes seeded random ECA-GraspNet / GR-ConvNet3 weights whose BatchNorm statistics are
//! measured on generated scenes (so activations are in a trained network's ranges), for the
//! firmware runs of configurations that have no trained model yet (C = 32).
//!
//! `cargo run --release -p eca-grasp-tests --example random_weights -- ARCH C SIZE SEED OUT`

use anyhow::{bail, Context, Result};
use eca_grasp::float_ref::StateDict;
use eca_grasp::graph::{Arch, Graph, Head, NetSpec};
use quantize_tool::synth;
use quantize_tool::weights::save_state_dict;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [arch, c, size, seed, out] = args.as_slice() else {
        bail!("usage: random_weights ARCH C SIZE SEED OUT.safetensors");
    };
    let arch = Arch::from_name(arch).with_context(|| format!("unknown arch {arch}"))?;
    let (c, size, seed): (usize, usize, u64) = (c.parse()?, size.parse()?, seed.parse()?);
    let graph = Graph::new(NetSpec::new(arch, 4, c, size, size))?;
    let mut sd = StateDict::random(&graph, seed);
    let scenes = synth::scene_inputs(&synth::scenes(2, seed), 4, size)?;
    synth::calibrate_batchnorm(&graph, &mut sd, &scenes)?;
    synth::set_head_range(
        &graph,
        &mut sd,
        &scenes,
        Head::Width,
        eca_grasp_tests::WIDTH_MEAN,
        eca_grasp_tests::WIDTH_STD,
    )?;
    save_state_dict(&sd, std::path::Path::new(out))?;
    println!("{out}: {arch} C={c} {size}x{size}, seed {seed}, BatchNorm from 2 generated scenes");
    Ok(())
}
