//! Host side of the project: state-dict loading, Cornell I/O, calibration, quantization,
//! evaluation and detection. `main.rs` is a thin CLI over this library.
#![forbid(unsafe_code)]
#![deny(missing_docs)]

pub mod calibrate;
pub mod cli;
pub mod cornell;
pub mod demo;
pub mod detect;
pub mod eval;
pub mod export;
pub mod fsutil;
pub mod inspect;
pub mod overlay;
pub mod pipeline;
pub mod progress;
pub mod quantize;
pub mod synth;
pub mod tflite;
pub mod weights;
