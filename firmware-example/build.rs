//! Picks the linker memory map for the board feature and makes sure the embedded assets exist
//! (the `layer-bench` build embeds none).

use std::{env, fs, path::PathBuf};

fn main() {
    let out = PathBuf::from(env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));
    let board = if env::var_os("CARGO_FEATURE_STM32H7").is_some() {
        "stm32h743"
    } else {
        "mps2-an500"
    };
    let src = format!("memory/{board}.x");
    let map = fs::read(&src).unwrap_or_else(|e| panic!("reading {src}: {e}"));
    fs::write(out.join("memory.x"), map).expect("writing memory.x to OUT_DIR");
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed={src}");
    println!("cargo:rerun-if-changed=build.rs");

    if env::var_os("CARGO_FEATURE_LAYER_BENCH").is_some() {
        return;
    }
    for asset in ["assets/model.egq", "assets/frame.bin"] {
        println!("cargo:rerun-if-changed={asset}");
        if fs::metadata(asset).is_err() {
            panic!(
                "{asset} is missing: the firmware embeds a model blob and an input frame made \
                 by the host tool. Run ./run-qemu.sh (it generates both), or see README.md."
            );
        }
    }
}
