//! The test shim's integration tests, one binary (one link instead of one per file). The
//! heavy ones over the 50 real images are `#[ignore]`d; CI runs them with
//! `cargo test -p eca-grasp-tests --test all -- --ignored int8_cornell:: golden_ggcnn:: int8_determinism:: readme_blob_sizes:: int16_cornell:: int16_streamed_cornell::` (with `--skip`s for the slowest studies: `.ci/run`).

mod cornell_io;
mod eval_cornell;
mod golden_decode;
mod golden_eca;
mod golden_float;
mod golden_ggcnn;
mod gptq_cornell;
mod int16_cornell;
mod int16_streamed_cornell;
mod int8_cornell;
mod int8_determinism;
mod int8_synthetic;
mod preprocess_frames;
mod readme_blob_sizes;
mod stream_schedule;
