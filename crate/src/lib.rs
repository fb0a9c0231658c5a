//! `eca-grasp`: a `no_std`, heap-free int8 runtime for ECA-GraspNet, GR-ConvNet, GG-CNN and
//! GG-CNN2 grasp detection on microcontrollers, with an f32 reference of the same graph on
//! the host.
//!
//! ```
//! use eca_grasp::graph::{Arch, Graph, NetSpec};
//! let g = Graph::new(NetSpec::new(Arch::GrConvNet3, 4, 16, 224, 224))?;
//! assert_eq!(g.output_shape().h, 224);
//! # Ok::<(), eca_grasp::graph::SpecError>(())
//! ```
//!
//! Unsafe code is denied crate-wide, with three exceptions, each one module whose every
//! `unsafe` block carries a `// SAFETY:` note: `kernels::optimized::x86` (host only: feature
//! `std` on x86_64), whose AVX-512 VNNI intrinsics are called after run-time feature detection;
//! the instruction level of `kernels::optimized::arm` (only on Cortex-M with the DSP
//! extension, `cfg(eca_grasp_dsp)` from `build.rs`), whose `SMLAD` micro-kernel is inline
//! assembly reading only inside bounds-checked slices; and `kernels::optimized::mve_asm` (only
//! with Helium, `cfg(eca_grasp_mve)`), the MVE inline assembly. All are checked byte for byte
//! against the reference kernels: the first by the host conformance tests, the others on the
//! device under QEMU (`firmware-example/layer-bench.sh`, which also checks every Helium lane
//! operation against its portable model, and the whole-network CRC of `run-qemu.sh`).
//! Everything of the `SMLAD` micro-kernel but the assembly (tiling, pairing, tails) also runs
//! in the host conformance tests, with a portable `smlad` (`kernels::optimized::SmladTiles`),
//! and the Helium driver on a lane-by-lane model of its instructions.
#![cfg_attr(not(any(test, feature = "std")), no_std)]
#![deny(missing_docs)]
#![deny(unsafe_code)]

pub mod arena;
pub mod blob;
mod exec;
#[cfg(feature = "std")]
pub mod float_ref;
pub mod graph;
pub mod grasp;
pub mod kernels;
pub mod metric;
pub mod pairwise;
pub mod plan;
pub mod prepare;
pub mod preprocess;
pub mod quant;
pub mod rng;
pub mod runner;
pub mod stream;
pub mod timing;
#[cfg(feature = "wire")]
pub mod wire;
