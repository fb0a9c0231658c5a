//! Picks the linker memory map for the board feature and makes sure the embedded assets exist
//! (the `layer-bench` build embeds none).

use std::{env, fs, path::PathBuf};

fn main() {
    let out = PathBuf::from(env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));
    // FW_MEMORY=h743 limits the QEMU link to an STM32H743's region sizes.
    println!("cargo:rerun-if-env-changed=FW_MEMORY");
    let h743 = env::var("FW_MEMORY").is_ok_and(|m| m == "h743");
    // A Cortex-M55 build (thumbv8m.main) runs on QEMU's MPS3 AN547, with the Helium kernels.
    let m55 = env::var("TARGET").is_ok_and(|t| t.starts_with("thumbv8m.main"));
    println!("cargo::rustc-check-cfg=cfg(fw_m55)");
    if m55 {
        println!("cargo::rustc-cfg=fw_m55");
    }
    let board = if env::var_os("CARGO_FEATURE_STM32H7").is_some() {
        "stm32h743"
    } else if m55 {
        "mps3-an547"
    } else if h743 {
        "mps2-an500-h743"
    } else {
        "mps2-an500"
    };
    // The network the firmware is built for: FW_ARCH (eca-graspnet default, grconvnet3,
    // ggcnn, ggcnn2), FW_CHANNELS (C, default 16) and FW_SIZE (input height and width,
    // default 112), as constants in OUT_DIR/spec.rs. The input channels follow the
    // architecture: 1 (depth) for the GG-CNNs, 4 (RGB-D) otherwise.
    let num = |key: &str, default: usize| -> usize {
        println!("cargo:rerun-if-env-changed={key}");
        match env::var(key) {
            Ok(v) => v
                .parse()
                .unwrap_or_else(|_| panic!("{key}={v} is not a number")),
            Err(_) => default,
        }
    };
    println!("cargo:rerun-if-env-changed=FW_ARCH");
    let arch = env::var("FW_ARCH").unwrap_or_else(|_| "eca-graspnet".into());
    let (variant, in_channels) = match arch.as_str() {
        "eca-graspnet" => ("EcaGraspNet", 4),
        "grconvnet3" => ("GrConvNet3", 4),
        "ggcnn" => ("GgCnn", 1),
        "ggcnn2" => ("GgCnn2", 1),
        _ => panic!("FW_ARCH={arch}: eca-graspnet, grconvnet3, ggcnn or ggcnn2"),
    };
    let spec = format!(
        "/// The architecture (FW_ARCH at build time).\npub const ARCH: Arch = Arch::{variant};\n\
         /// Input channels: 1 (depth) for the GG-CNNs, 4 (RGB-D) otherwise.\n\
         pub const IN_CHANNELS: usize = {in_channels};\n\
         /// C of the network (FW_CHANNELS at build time).\npub const CHANNELS: usize = {};\n\
         /// Input height and width (FW_SIZE at build time).\npub const SIZE: usize = {};\n",
        num("FW_CHANNELS", 16),
        num("FW_SIZE", 112)
    );
    // FW_INT16: the int16 tensors of a mixed or int16 blob (`quantize --precision
    // int16|auto`), as `quantize inspect --json` lists them in `int16_tensors`: comma- or
    // space-separated tensor indices (0: the input frame). The tensor plan sizes the arena
    // for them, and the firmware refuses a blob whose int16 tensors are others.
    println!("cargo:rerun-if-env-changed=FW_INT16");
    let int16: Vec<usize> = env::var("FW_INT16")
        .unwrap_or_default()
        .split([',', ' '])
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse()
                .unwrap_or_else(|_| panic!("FW_INT16: {s} is not a tensor index"))
        })
        .collect();
    // FW_KEEP: the streamed plan's keep mask (`quantize inspect --stream-budget BYTES`
    // prints it): the tensors kept whole beyond the bottleneck's, for less recomputation in
    // a larger arena. Hex (0x...) or decimal; default 0, the smallest plan.
    println!("cargo:rerun-if-env-changed=FW_KEEP");
    let keep = env::var("FW_KEEP").unwrap_or_default();
    let keep = keep.trim();
    let keep: u64 = if keep.is_empty() {
        0
    } else if let Some(hex) = keep.strip_prefix("0x") {
        u64::from_str_radix(hex, 16).unwrap_or_else(|_| panic!("FW_KEEP: {keep} is not a mask"))
    } else {
        keep.parse()
            .unwrap_or_else(|_| panic!("FW_KEEP: {keep} is not a mask"))
    };
    let spec = format!(
        "{spec}/// The int16 tensors (FW_INT16 at build time; none: an int8 blob).\n\
         pub const INT16_TENSORS: &[usize] = &{int16:?};\n\
         /// The streamed plan's keep mask (FW_KEEP at build time; 0: the smallest plan).\n\
         pub const STREAM_KEEP: u64 = {keep:#x};\n"
    );
    fs::write(out.join("spec.rs"), spec).expect("writing spec.rs to OUT_DIR");
    // FW_SYSCLK_MHZ: the STM32H743's core clock (src/stm32h7.rs): 64 stays on the HSI (the
    // reset clock); 96..=480 in steps of 4 runs PLL1 (8 MHz reference x N / 2) from the HSE.
    let sysclk = num("FW_SYSCLK_MHZ", 480);
    if !(sysclk == 64 || (96..=480).contains(&sysclk) && sysclk % 4 == 0) {
        panic!("FW_SYSCLK_MHZ={sysclk}: 64 (HSI) or 96..=480 in steps of 4 (PLL1)");
    }
    fs::write(
        out.join("clock.rs"),
        format!("/// FW_SYSCLK_MHZ at build time.\npub const SYSCLK_MHZ: u32 = {sysclk};\n"),
    )
    .expect("writing clock.rs to OUT_DIR");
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
