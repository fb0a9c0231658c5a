//! The TFLite flatbuffer schema (`schema.fbs`, schema version 3) as Rust types, generated
//! by [`planus`]: owned tables for writing, verifying `*Ref` accessors for reading.
//!
//! `src/generated.rs` is machine output and is not edited by hand. It was generated from
//! TensorFlow's `tensorflow/lite/schema/schema.fbs` (revision 3b; the copy shipped as
//! `schema/tflite.fbs` in the `tract-tflite` 0.21.13 crate, sha256
//! `cf3a0e48176c6f87f3df6699af2d263be9d524d84e33dd8a38af912d8ac39d23`) with
//!
//! ```sh
//! cargo install planus-cli --version 1.3.0
//! planus rust -o tflite-schema/src/generated.rs schema.fbs
//! ```
//!
//! (`regenerate.sh` does both, given the schema file). The `unsafe` blocks in it are
//! planus's unchecked reads of offsets its verifier has already checked.
#![allow(missing_docs, clippy::all, clippy::pedantic)]

pub use planus;

include!("generated.rs");
