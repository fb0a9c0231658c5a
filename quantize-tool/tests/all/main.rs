//! The `quantize` binary's integration tests, one binary (one link instead of one per file);
//! `cargo test -p quantize-tool --test all MODULE::` runs one file's tests.

mod cli;
mod common;
mod demo;
mod gptq;
mod jacquard;
mod listen;
mod precision;
mod ranges;
mod tflite_export;
