//! `eca-grasp`: a `no_std`, heap-free int8 runtime for ECA-GraspNet and GR-ConvNet grasp
//! detection on microcontrollers, with an f32 reference of the same graph on the host.
//!
//! ```
//! use eca_grasp::graph::{Arch, Graph, NetSpec};
//! let g = Graph::new(NetSpec::new(Arch::GrConvNet3, 4, 16, 224, 224))?;
//! assert_eq!(g.output_shape().h, 224);
//! # Ok::<(), eca_grasp::graph::SpecError>(())
//! ```
//!
//! Unsafe code is denied crate-wide. The one exception is `kernels::optimized::x86` (host
//! only: feature `std` on x86_64), whose AVX-512 VNNI intrinsics are called after run-time
//! feature detection; every `unsafe` block there carries a `// SAFETY:` note. The `no_std`
//! build for Cortex-M contains no unsafe code of this crate.
#![cfg_attr(not(any(test, feature = "std")), no_std)]
#![deny(missing_docs)]
#![deny(unsafe_code)]

pub mod arena;
pub mod blob;
#[cfg(feature = "std")]
pub mod float_ref;
pub mod graph;
pub mod grasp;
pub mod kernels;
pub mod metric;
pub mod plan;
pub mod quant;
pub mod runner;
