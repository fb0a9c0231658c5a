//! Sets the cfgs of the Arm kernels:
//!
//! * `cfg(eca_grasp_dsp)` on Arm targets with the DSP extension (Cortex-M4, M7, M33, M55, ...),
//!   where the convolutions use the `SMLAD` micro-kernel's inline assembly
//!   (`src/kernels/optimized/arm.rs`); elsewhere (a Cortex-M3 or M0, any host) they use
//!   portable code.
//! * `cfg(eca_grasp_mve)` on Armv8.1-M targets with the M-profile Vector Extension (Helium:
//!   Cortex-M55, M85), where the convolutions use the Helium kernel
//!   (`src/kernels/optimized/mve.rs` and its assembly in `mve_asm.rs`).
//!
//! The rules are `target_feature = "dsp"` and `target_feature = "mve"`. Stable rustc does not
//! report Arm target features as cfgs (they are unstable), so on stable an Armv7E-M target
//! (`thumbv7em-*`, whose ISA always has the DSP extension) counts as having DSP, and an
//! Armv8-M Mainline target built with `-C target-cpu=cortex-m55` or `cortex-m85` (or
//! `-C target-feature=+mve`) as having MVE and DSP; nightly reports the features themselves.

fn main() {
    println!("cargo::rustc-check-cfg=cfg(eca_grasp_dsp)");
    println!("cargo::rustc-check-cfg=cfg(eca_grasp_mve)");
    println!("cargo::rerun-if-env-changed=CARGO_ENCODED_RUSTFLAGS");
    let var = |k: &str| std::env::var(k).unwrap_or_default();
    let arm = var("CARGO_CFG_TARGET_ARCH") == "arm";
    let features = var("CARGO_CFG_TARGET_FEATURE");
    let has = |f: &str| features.split(',').any(|x| x == f);
    let target = var("TARGET");
    // `-C target-cpu=X` / `-C target-feature=+mve` as cargo passes them (0x1f-separated).
    let flags = var("CARGO_ENCODED_RUSTFLAGS");
    let flags: Vec<&str> = flags.split('\x1f').collect();
    let mut cpu = "";
    let mut plus_mve = false;
    for (i, f) in flags.iter().enumerate() {
        let value = |prefix: &str| -> Option<String> {
            if let Some(v) = f.strip_prefix(prefix) {
                Some(v.to_string())
            } else if *f == "-C" {
                flags
                    .get(i + 1)
                    .and_then(|n| n.strip_prefix(&prefix[2..]).map(str::to_string))
            } else {
                None
            }
        };
        if let Some(c) = value("-Ctarget-cpu=") {
            cpu = if c == "cortex-m55" {
                "cortex-m55"
            } else if c == "cortex-m85" {
                "cortex-m85"
            } else {
                ""
            };
        }
        if let Some(feats) = value("-Ctarget-feature=") {
            plus_mve |= feats.split(',').any(|x| x == "+mve" || x == "+mve.fp");
        }
    }
    let v8m_main = target.starts_with("thumbv8m.main-") || target.starts_with("thumbv8.1m.main-");
    let mve = arm && (has("mve") || (v8m_main && (!cpu.is_empty() || plus_mve)));
    let armv7em = target.starts_with("thumbv7em-");
    if arm && (has("dsp") || armv7em || mve) {
        println!("cargo::rustc-cfg=eca_grasp_dsp");
    }
    if mve {
        println!("cargo::rustc-cfg=eca_grasp_mve");
    }
}
