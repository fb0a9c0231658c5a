//! Host side of the project: state-dict loading, Cornell and Jacquard I/O, calibration,
//! quantization, evaluation and detection. `main.rs` is a thin CLI over this library.
#![forbid(unsafe_code)]
#![deny(missing_docs)]

pub mod blob_build;
pub mod bn_calib;
pub mod calibrate;
pub mod cli;
pub mod cornell;
pub mod demo;
pub mod detect;
pub mod engine;
pub mod eval;
pub mod export;
pub mod fsutil;
pub mod gptq;
pub mod inspect;
pub mod jacquard;
pub mod listen;
pub mod naming;
pub mod overlay;
pub mod pipeline;
pub mod precision;
pub mod progress;
pub mod quantize;
pub mod ranges;
pub mod schedule;
pub mod sqnr;
pub mod synth;
pub mod tflite;
pub mod weights;
