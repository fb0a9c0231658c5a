//! libFuzzer target: forges blobs (raw bytes, or byte patches on a valid built-in blob with the
//! CRC recomputed), parses them with `Model::from_bytes`, and runs both schedules on every
//! blob that parses (see `eca_grasp_fuzz::one_input`). Any panic is a crash.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = eca_grasp_fuzz::one_input(data);
});
