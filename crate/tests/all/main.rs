//! The runtime's integration tests, one binary (one link and one set of monomorphised
//! kernels instead of one per file; `cargo test -p eca-grasp --test all MODULE::` runs one
//! file's tests).

mod blob_common;
mod kernels_common;

mod blob_budget;
mod blob_errors;
mod blob_mutation;
mod blob_plan;
mod blob_roundtrip;
mod grasp_stream;
mod kernels_conformance;
mod kernels_microflow;
mod packing;
mod prepare;
mod runner_errors;
mod stream_plan;
mod wire;
