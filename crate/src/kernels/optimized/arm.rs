//! The Cortex-M7 micro-kernel of the int16-tile convolution: 2 output channels x 2 output
//! pixels per inner loop, with `SMLAD` written out (inline assembly).
//!
//! LLVM's parallel-DSP pass only forms `SMLAD` from int16 loads with a single use, so a loop in
//! which every loaded input pair feeds two channels (and every weight pair two pixels) would
//! fall back to `SMLABB` / `SMLABT`, one MAC each. Here the four runs `x_p`, `x_q` (two pixels of
//! the same phase) and `w_c`, `w_d` (two output channels) are read two int16 values (one 32-bit
//! word) at a time, and every word is used by two `SMLAD`s: 4 loads feed 4 `SMLAD`s, 8 MACs (as
//! in CMSIS-NN's `arm_nn_mat_mult_kernel_s8_s16`).
//!
//! `SMLAD` computes `Ra + a.lo * b.lo + a.hi * b.hi` modulo 2^32 (on overflow it only sets the
//! sticky Q flag), which is exactly the reference's wrapping int32 accumulation, so the results
//! stay bit-identical.
//!
//! # Where it runs
//!
//! The tiling, the pairing of pixels and every tail ([`block2`], [`dot2x1`], the remainder of
//! [`dot2x2`]) are plain Rust, compiled on every target. Only the instruction level differs.
//! On Cortex-M with the DSP extension (`cfg(eca_grasp_dsp)`, set by `build.rs`:
//! `target_feature = "dsp"`, or an Armv7E-M target on stable rustc, which does not report Arm
//! features; M4, M7) it is inline assembly: `smlad` in module `isa` and the unrolled bulk loop
//! of [`dot2x2`]. Everywhere else it is a portable `smlad` (the same wrapping arithmetic in
//! Rust) and a bulk loop of the same word loads and `SMLAD`s in the same order. The portable
//! form is what the host's conformance suite runs byte for byte against the reference
//! ([`super::SmladTiles`]); the assembly is checked against the reference on the device
//! (`firmware-example/layer-bench.sh`). A Cortex-M3 / M0 build (no DSP) does not use this
//! micro-kernel at all: its convolutions run the dot-product one of `conv.rs`.
//!
//! # Safety
//!
//! On DSP targets (only) the module holds two `asm!` blocks: `smlad` (one register-only
//! instruction) and the bulk loop of [`dot2x2`], which reads through raw pointers only within
//! slices whose lengths were checked (by slicing) just before. Everything else is safe code.

#![cfg_attr(eca_grasp_dsp, allow(unsafe_code))]

use super::phase::{Axis, TileCols};
use crate::kernels::ConvParams;
use crate::quant::Rescale;

/// The instruction level on Cortex-M with the DSP extension: inline assembly.
#[cfg(eca_grasp_dsp)]
mod isa {
    /// `acc + a.lo * b.lo + a.hi * b.hi` (signed int16 halves), wrapping: one `SMLAD`.
    #[inline(always)]
    pub(super) fn smlad(acc: i32, a: u32, b: u32) -> i32 {
        let mut acc = acc;
        // SAFETY: SMLAD only reads two general registers and writes one (plus the Q flag,
        // which the block does not promise to preserve); it touches no memory and no stack.
        unsafe {
            core::arch::asm!(
                "smlad {acc}, {a}, {b}, {acc}",
                acc = inout(reg) acc,
                a = in(reg) a,
                b = in(reg) b,
                options(pure, nomem, nostack),
            );
        }
        acc
    }
}

/// The instruction level everywhere else: `SMLAD`'s arithmetic in Rust.
#[cfg(not(eca_grasp_dsp))]
mod isa {
    /// `acc + a.lo * b.lo + a.hi * b.hi` (signed int16 halves), wrapping, as `SMLAD`
    /// computes it.
    #[inline(always)]
    pub(super) fn smlad(acc: i32, a: u32, b: u32) -> i32 {
        let lo = i32::from(a as u16 as i16) * i32::from(b as u16 as i16);
        let hi = i32::from((a >> 16) as u16 as i16) * i32::from((b >> 16) as u16 as i16);
        acc.wrapping_add(lo).wrapping_add(hi)
    }
}

use isa::smlad;

/// The int16 values `s[i]` (low half) and `s[i + 1]` (high half) as one word (LLVM makes this a
/// single `LDR`).
#[inline(always)]
fn pair(s: &[i16], i: usize) -> u32 {
    (s[i] as u16 as u32) | ((s[i + 1] as u16 as u32) << 16)
}

/// `[[dot(x0, w0), dot(x1, w0)], [dot(x0, w1), dot(x1, w1)]]` (channel-major) over runs of
/// `n` int16 values, wrapping.
///
/// The bulk (`n / 4` groups of four values): on DSP targets one assembly loop, unrolled twice:
/// per group 6 post-incrementing word loads (the weight register is reused, so that the loop
/// needs 12 registers, all Thumb has for `asm!` operands) and 8 `SMLAD`s, then `SUBS` + `BNE`:
/// 18 instructions per 16 MACs; elsewhere the same word loads and `SMLAD`s in the same order,
/// in Rust. The rest (at most 3 values) is done in Rust on every target.
#[inline(always)]
fn dot2x2(n: usize, x0: &[i16], x1: &[i16], w0: &[i16], w1: &[i16]) -> [[i32; 2]; 2] {
    let (x0, x1, w0, w1) = (&x0[..n], &x1[..n], &w0[..n], &w1[..n]);
    let (mut a00, mut a01, mut a10, mut a11) = (0i32, 0i32, 0i32, 0i32);
    let groups = n / 4;
    #[cfg(eca_grasp_dsp)]
    if groups > 0 {
        // SAFETY: the loop reads `2 * groups` words (`4 * groups <= n` int16 values) from
        // each of the four pointers, and each points to a slice of `n` int16 values, so every
        // load is in bounds. The words need not be 4-aligned: Armv7-M's LDR allows unaligned
        // access (LLVM itself emits such LDRs for the combined int16 loads elsewhere in this
        // crate). The block only reads memory, writes no stack and clobbers the flags (not
        // marked `preserves_flags`).
        unsafe {
            core::arch::asm!(
                "2:",
                "ldr {p0}, [{x0}], #4",
                "ldr {p1}, [{x1}], #4",
                "ldr {c}, [{w0}], #4",
                "smlad {a00}, {p0}, {c}, {a00}",
                "smlad {a01}, {p1}, {c}, {a01}",
                "ldr {c}, [{w1}], #4",
                "smlad {a10}, {p0}, {c}, {a10}",
                "smlad {a11}, {p1}, {c}, {a11}",
                "ldr {p0}, [{x0}], #4",
                "ldr {p1}, [{x1}], #4",
                "ldr {c}, [{w0}], #4",
                "smlad {a00}, {p0}, {c}, {a00}",
                "smlad {a01}, {p1}, {c}, {a01}",
                "ldr {c}, [{w1}], #4",
                "smlad {a10}, {p0}, {c}, {a10}",
                "smlad {a11}, {p1}, {c}, {a11}",
                "subs {k}, {k}, #1",
                "bne 2b",
                x0 = inout(reg) x0.as_ptr() => _,
                x1 = inout(reg) x1.as_ptr() => _,
                w0 = inout(reg) w0.as_ptr() => _,
                w1 = inout(reg) w1.as_ptr() => _,
                k = inout(reg) groups => _,
                a00 = inout(reg) a00,
                a01 = inout(reg) a01,
                a10 = inout(reg) a10,
                a11 = inout(reg) a11,
                p0 = out(reg) _,
                p1 = out(reg) _,
                c = out(reg) _,
                options(readonly, nostack),
            );
        }
    }
    // The assembly's loads and `SMLAD`s, in the same order.
    #[cfg(not(eca_grasp_dsp))]
    for k in (0..4 * groups).step_by(2) {
        let (p0, p1) = (pair(x0, k), pair(x1, k));
        let c = pair(w0, k);
        a00 = smlad(a00, p0, c);
        a01 = smlad(a01, p1, c);
        let c = pair(w1, k);
        a10 = smlad(a10, p0, c);
        a11 = smlad(a11, p1, c);
    }
    let mut k = 4 * groups;
    while k + 1 < n {
        let (p0, p1) = (pair(x0, k), pair(x1, k));
        let (c0, c1) = (pair(w0, k), pair(w1, k));
        a00 = smlad(a00, p0, c0);
        a01 = smlad(a01, p1, c0);
        a10 = smlad(a10, p0, c1);
        a11 = smlad(a11, p1, c1);
        k += 2;
    }
    if k < n {
        let (p0, p1) = (i32::from(x0[k]), i32::from(x1[k]));
        let (c0, c1) = (i32::from(w0[k]), i32::from(w1[k]));
        a00 = a00.wrapping_add(p0 * c0);
        a01 = a01.wrapping_add(p1 * c0);
        a10 = a10.wrapping_add(p0 * c1);
        a11 = a11.wrapping_add(p1 * c1);
    }
    [[a00, a01], [a10, a11]]
}

/// `[dot(x, w0), dot(x, w1)]` over runs of `n` int16 values, wrapping (one pixel, two
/// channels: 3 loads per 2 `SMLAD`s).
#[inline(always)]
fn dot2x1(n: usize, x: &[i16], w0: &[i16], w1: &[i16]) -> [i32; 2] {
    let (x, w0, w1) = (&x[..n], &w0[..n], &w1[..n]);
    let (mut a0, mut a1) = (0i32, 0i32);
    for i in 0..n / 2 {
        let k = 2 * i;
        let p = pair(x, k);
        a0 = smlad(a0, p, pair(w0, k));
        a1 = smlad(a1, p, pair(w1, k));
    }
    if n % 2 == 1 {
        let k = n - 1;
        let p = i32::from(x[k]);
        a0 = a0.wrapping_add(p * i32::from(w0[k]));
        a1 = a1.wrapping_add(p * i32::from(w1[k]));
    }
    [a0, a1]
}

/// Pixels `t0..t1` of output channels `ob, ob + 1` from the widened tile `xbuf` (input column
/// `x` at `tc.pos(x) * col_len`) and weights `wbuf` (channel
/// `ob` at 0, `ob + 1` at `per_oc`; phase `f` at `phase_offset(f) * col_len`): the same sums
/// as `conv::block::<2>`, two pixels of equal phase (`ox`, `ox + phases`) at a time.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(super) fn block2(
    p: &ConvParams<'_>,
    ax: &Axis,
    ob: usize,
    t0: usize,
    t1: usize,
    tc: &TileCols,
    col_len: usize,
    per_oc: usize,
    xbuf: &[i16],
    wbuf: &[i16],
    row: &mut [i8],
) {
    let oc = p.geometry.output.c;
    let bias = [p.bias.get(ob), p.bias.get(ob + 1)];
    let rescale: [Rescale; 2] = [p.rescale(ob), p.rescale(ob + 1)];
    let (w0, w1) = wbuf.split_at(per_oc);
    // Pixels `ox` and `ox + step` have the same phase, hence the same taps and weights.
    let step = ax.phases();
    let mut store = |ox: usize, acc: [i32; 2]| {
        let out = &mut row[ox * oc + ob..ox * oc + ob + 2];
        out[0] = p.output.requantize(acc[0], rescale[0]);
        out[1] = p.output.requantize(acc[1], rescale[1]);
    };
    let mut base = t0;
    while base < t1 {
        for ox in base..t1.min(base + step) {
            let r = ax.reach(ox);
            let n = r.taps * col_len;
            // A phase without taps (a transposed convolution with k < s) reads no column: its
            // start may lie before the tile's.
            let xo = if n > 0 { tc.pos(r.start) * col_len } else { 0 };
            let wo = ax.phase_offset(r.phase) * col_len;
            let oy = ox + step;
            if oy < t1 {
                let mut acc = [bias, bias];
                if n > 0 {
                    let r2 = ax.reach(oy);
                    let xo2 = tc.pos(r2.start) * col_len;
                    let d = dot2x2(n, &xbuf[xo..], &xbuf[xo2..], &w0[wo..], &w1[wo..]);
                    for c in 0..2 {
                        for q in 0..2 {
                            acc[q][c] = acc[q][c].wrapping_add(d[c][q]);
                        }
                    }
                }
                store(ox, acc[0]);
                store(oy, acc[1]);
            } else {
                let mut acc = bias;
                if n > 0 {
                    let d = dot2x1(n, &xbuf[xo..], &w0[wo..], &w1[wo..]);
                    acc = [acc[0].wrapping_add(d[0]), acc[1].wrapping_add(d[1])];
                }
                store(ox, acc);
            }
        }
        base += 2 * step;
    }
}
