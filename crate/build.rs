//! Sets `cfg(eca_grasp_dsp)` on Arm targets with the DSP extension (Cortex-M4, M7, ...), where
//! the convolutions use the `SMLAD` micro-kernel's inline assembly
//! (`src/kernels/optimized/arm.rs`); elsewhere (a Cortex-M3 or M0, any host) they use portable
//! code.
//!
//! The rule is `target_feature = "dsp"`. Stable rustc does not report Arm target features as
//! cfgs (they are unstable), so on stable an Armv7E-M target (`thumbv7em-*`, whose ISA always
//! has the DSP extension) counts as having it too; nightly (or `-C target-feature=+dsp`)
//! reports the feature itself.

fn main() {
    println!("cargo::rustc-check-cfg=cfg(eca_grasp_dsp)");
    let var = |k: &str| std::env::var(k).unwrap_or_default();
    let arm = var("CARGO_CFG_TARGET_ARCH") == "arm";
    let features = var("CARGO_CFG_TARGET_FEATURE");
    let dsp_feature = features.split(',').any(|f| f == "dsp");
    let armv7em = var("TARGET").starts_with("thumbv7em-");
    if arm && (dsp_feature || armv7em) {
        println!("cargo::rustc-cfg=eca_grasp_dsp");
    }
}
