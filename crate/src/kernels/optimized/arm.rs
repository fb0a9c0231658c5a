//! The Cortex-M7 micro-kernels of the int16-tile convolution: 2 output channels x 2 output
//! pixels per inner loop, with `SMLAD` written out (inline assembly).
//!
//! LLVM's parallel-DSP pass only forms `SMLAD` from int16 loads with a single use, so a loop in
//! which every loaded input pair feeds two channels (and every weight pair two pixels) would
//! fall back to `SMLABB` / `SMLABT`, one MAC each. Here two pixels of the same phase and two
//! output channels are read two int16 values (one 32-bit word) at a time, and every word is
//! used by two `SMLAD`s.
//!
//! `SMLAD` computes `Ra + a.lo * b.lo + a.hi * b.hi` modulo 2^32 (on overflow it only sets the
//! sticky Q flag), which is exactly the reference's wrapping int32 accumulation, so the results
//! stay bit-identical; a wrapping sum does not depend on the order of its terms either, which
//! is what lets the packed layouts below permute and interleave them.
//!
//! # Packed quads (every layer whose input channels are a multiple of 4)
//!
//! [`quads_tile`] computes a tile of output pixels for every output channel:
//!
//! * The input tile is widened with `SXTB16` (each int8 quad `[v0, v1, v2, v3]` as the words
//!   `(v0, v2)` and `(v1, v3)`, minus the zero point with `SSUB16`), the weights the same way
//!   ([`quads`]), so the permutation cancels in every dot product.
//! * *Paired columns*: where the tile pairs pixels whose first columns are `delta` apart (every
//!   convolution but the degenerate ones), column `c`'s words are stored interleaved with column
//!   `c + delta`'s. A pixel pair then reads one run of word pairs: one `LDRD` gives both
//!   pixels' words.
//! * The weights of two output channels are interleaved by pairs ([`widen_weights_quads`],
//!   `SXTB16` + `STRD` in assembly): one `LDRD` gives both channels' words. Where every block
//!   of the layer fits the weight buffer, they are widened once and kept across rows
//!   ([`WeightCache`], keyed by the kernel rows a row reads).
//! * [`dot2x2_cols`]: per pair of values two `LDRD`s and four `SMLAD`s, 26 instructions per 32
//!   MACs with the loop's `SUBS` + `BNE`.
//! * The requantization ([`requant`]): [`PreparedRescale`] (TFLite's double rounding as one
//!   64-bit multiply-add, exact for every valid multiplier) in 20 instructions of assembly
//!   (`SMLAL`, the rounding division, `QADD`, `SSAT` where the upper clamp is int8's).
//!
//! Layers of other channel counts (GG-CNN's one-channel depth input) take the plain tile of
//! `conv.rs` and [`block2`] / [`dot2x2`]: the two channels' weights in separate runs, 18
//! instructions per 16 MACs (as in CMSIS-NN's `arm_nn_mat_mult_kernel_s8_s16`).
//!
//! The one-output-channel convolutions without padding (the grasp heads) take a tile-free path
//! instead, [`conv_row_1ch`]: with a single channel every widened input value would feed only
//! `k * k` MACs, so widening the rows into a tile costs more than the dot products. It reads
//! the int8 rows directly, widening in registers with `SXTB16` (the even bytes of a word as
//! two int16 lanes; `SXTB16 .., ROR #8` the odd ones, as in CMSIS-NN), the weights the same
//! way (their lanes then match the inputs'), and folds the input zero point into the bias
//! (every pixel reads every tap): 28 instructions per 16 MACs in the inner loop.
//!
//! # Where it runs
//!
//! The tiling, the layouts, the pairing of pixels and every tail are plain Rust, compiled on
//! every target. Only the instruction level differs. On Cortex-M with the DSP extension
//! (`cfg(eca_grasp_dsp)`, set by `build.rs`: `target_feature = "dsp"`, or an Armv7E-M target
//! on stable rustc, which does not report Arm features; M4, M7) it is inline assembly: the
//! single instructions of module `isa`, the bulk loops of the dot products, the weight
//! widening and the requantization. Everywhere else it is a portable model of each (the same
//! wrapping arithmetic in Rust). The portable form is what the host's conformance suite runs
//! byte for byte against the reference ([`super::SmladTiles`]); the assembly is checked
//! against the reference on the device (`firmware-example/layer-bench.sh`, and every
//! firmware run's `maps-crc32` against the host's). A Cortex-M3 / M0 build (no DSP) does not
//! use these micro-kernels at all: its convolutions run the dot-product one of `conv.rs`.
//!
//! # Safety
//!
//! On DSP targets (only) the module holds `asm!` blocks: single register-only instructions
//! (`smlad`, `sxtb16`, `ssub16`), the bulk loops of the dot products ([`dot2x2`],
//! [`dot2x2_packed`], [`dot2x2_cols`], [`dot_i8_1x2`]) and of [`widen_pair_quads`], which read
//! and write through raw pointers only within slices whose lengths were checked (by slicing)
//! just before, with `LDRD` / `STRD` only on 4-aligned addresses ([`align_words`]), and
//! [`requant`], which reads one `repr(C)` struct. Everything else is safe code. Off DSP targets
//! the instructions are modelled in Rust and the unit tests check the models and the
//! one-channel micro-kernel against plain Rust sums.

#![cfg_attr(eca_grasp_dsp, allow(unsafe_code))]

use super::phase::{Axis, Reach, TileCols};
use crate::kernels::{ConvParams, Rows};
use crate::quant::{PreparedRescale, Rescale};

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

    /// Bytes 0 and 2 of `x`, sign-extended to the low and high int16 halves: one `SXTB16`.
    #[inline(always)]
    pub(super) fn sxtb16(x: u32) -> u32 {
        let r;
        // SAFETY: one register-only instruction; no memory, no stack, no flags.
        unsafe {
            core::arch::asm!(
                "sxtb16 {r}, {x}",
                r = lateout(reg) r,
                x = in(reg) x,
                options(pure, nomem, nostack, preserves_flags),
            );
        }
        r
    }

    /// Bytes 1 and 3 of `x`, sign-extended to the low and high int16 halves: one
    /// `SXTB16 .., ROR #8`.
    #[inline(always)]
    pub(super) fn sxtb16_ror8(x: u32) -> u32 {
        let r;
        // SAFETY: one register-only instruction; no memory, no stack, no flags.
        unsafe {
            core::arch::asm!(
                "sxtb16 {r}, {x}, ror #8",
                r = lateout(reg) r,
                x = in(reg) x,
                options(pure, nomem, nostack, preserves_flags),
            );
        }
        r
    }

    /// `a - b` in each int16 half, wrapping: one `SSUB16` (it sets the GE flags only, which
    /// no Rust code reads).
    #[inline(always)]
    pub(super) fn ssub16(a: u32, b: u32) -> u32 {
        let r;
        // SAFETY: one register-only instruction; no memory, no stack. It writes the APSR.GE
        // bits, which the block does not promise to preserve (not `preserves_flags`).
        unsafe {
            core::arch::asm!(
                "ssub16 {r}, {a}, {b}",
                r = lateout(reg) r,
                a = in(reg) a,
                b = in(reg) b,
                options(pure, nomem, nostack),
            );
        }
        r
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

    /// Bytes 0 and 2 of `x`, sign-extended to the low and high int16 halves, as `SXTB16`
    /// computes them (`SXTB16 x, ROR #8` is `sxtb16(x.rotate_right(8))`: bytes 1 and 3).
    #[inline(always)]
    pub(super) fn sxtb16(x: u32) -> u32 {
        let lo = x as u8 as i8 as i16 as u16 as u32;
        let hi = (x >> 16) as u8 as i8 as i16 as u16 as u32;
        lo | (hi << 16)
    }

    /// Bytes 1 and 3 of `x` as [`sxtb16`] makes them of bytes 0 and 2 (`SXTB16 .., ROR #8`).
    #[inline(always)]
    pub(super) fn sxtb16_ror8(x: u32) -> u32 {
        sxtb16(x.rotate_right(8))
    }

    /// `a - b` in each int16 half, wrapping, as `SSUB16` computes it.
    #[inline(always)]
    pub(super) fn ssub16(a: u32, b: u32) -> u32 {
        let lo = (a as u16).wrapping_sub(b as u16) as u32;
        let hi = ((a >> 16) as u16).wrapping_sub((b >> 16) as u16) as u32;
        lo | (hi << 16)
    }
}

use isa::smlad;
use isa::{ssub16, sxtb16, sxtb16_ror8};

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
pub(super) fn dot2x2(n: usize, x0: &[i16], x1: &[i16], w0: &[i16], w1: &[i16]) -> [[i32; 2]; 2] {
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
pub(super) fn dot2x1(n: usize, x: &[i16], w0: &[i16], w1: &[i16]) -> [i32; 2] {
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

/// Whether the `SMLAD` rows of a layer with `in_c` input channels use the packed quads
/// (`in_c` a multiple of 4): every run of `in_c` values of the input tile and of the weights
/// is then whole quads, which [`widen_quads`] and [`widen_weights_quads`] widen with
/// `SXTB16`, each quad `[v0, v1, v2, v3]` stored as `[v0, v2, v1, v3]` (the even bytes' word,
/// then the odd bytes'). Inputs and weights are permuted alike, and a wrapping int32 sum does
/// not depend on the order of its terms, so the dot products are bit-identical to the
/// reference's.
pub(super) const fn quads(in_c: usize) -> bool {
    in_c.is_multiple_of(4) && in_c > 0
}

/// Widens `src` (whole quads) into `dst` as `x - zp`, each quad permuted as [`quads`] says:
/// per quad one word load, two `SXTB16` and two `SSUB16` on DSP targets.
#[inline(always)]
pub(super) fn widen_quads(src: &[i8], dst: &mut [i16], zp: i16) {
    let z = u32::from(zp as u16) * 0x0001_0001;
    for (s, d) in src.chunks_exact(4).zip(dst.chunks_exact_mut(4)) {
        let w = word(s, 0);
        let (e, o) = (ssub16(sxtb16(w), z), ssub16(sxtb16_ror8(w), z));
        d[0] = e as i16;
        d[1] = (e >> 16) as i16;
        d[2] = o as i16;
        d[3] = (o >> 16) as i16;
    }
}

/// Output channels `ob..ob + nb` (`nb` 1 or 2) of the taps of this row's phase, widened in the
/// quad order of [`quads`], in the order of `conv::widen_weights` (`[phase_x][tap_x][row]
/// [in_c]`). One channel: that run, `per_oc` values. Two channels: interleaved by pairs, the
/// words of channel `ob` and `ob + 1` for each pair of the run side by side (`2 per_oc`
/// values), so that [`dot2x2_packed`] loads both channels' words with one `LDRD`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(super) fn widen_weights_quads(
    p: &ConvParams<'_>,
    ay: &Axis,
    ax: &Axis,
    ry: Reach,
    jy0: usize,
    rows: usize,
    ob: usize,
    nb: usize,
    wbuf: &mut [i16],
) {
    let (k, ic) = (p.geometry.spec.k, p.geometry.input.c);
    let w = p.weights;
    let mut d = 0;
    for fx in 0..ax.phases() {
        let tx = ax.phase_taps(fx);
        for jx in 0..tx {
            let kx = ax.tap(fx, tx, jx);
            for jr in 0..rows {
                let ky = ay.tap(ry.phase, ry.taps, jy0 + jr);
                let s0 = ((ob * k + ky) * k + kx) * ic;
                if nb == 2 {
                    let s1 = s0 + k * k * ic;
                    widen_pair_quads(&w[s0..s0 + ic], &w[s1..s1 + ic], &mut wbuf[d..d + 2 * ic]);
                    d += 2 * ic;
                } else {
                    widen_quads(&w[s0..s0 + ic], &mut wbuf[d..d + ic], 0);
                    d += ic;
                }
            }
        }
    }
}

/// Two channels' runs of int8 weights `a` and `b` (whole quads, equal lengths) widened into
/// `dst` (`2 len` values, 4-aligned) in the quad order of [`quads`], interleaved by pairs:
/// per quad `[a0, a2, b0, b2, a1, a3, b1, b3]`. On DSP targets one assembly loop: per quad two
/// word loads, four `SXTB16` and two `STRD`, 10 instructions per 8 values with `SUBS` + `BNE`.
#[inline(always)]
fn widen_pair_quads(a: &[i8], b: &[i8], dst: &mut [i16]) {
    let quads = a.len() / 4;
    let (a, b, dst) = (&a[..4 * quads], &b[..4 * quads], &mut dst[..8 * quads]);
    #[cfg(eca_grasp_dsp)]
    if quads > 0 {
        debug_assert_eq!(dst.as_ptr() as usize % 4, 0);
        // SAFETY: the loop reads `quads` words from `a` and from `b` (their `4 quads` bytes;
        // `LDR` allows unaligned access) and writes `4 quads` words to `dst` (its `8 quads`
        // int16 values), which is 4-aligned as `STRD` requires (the caller's `align_words`;
        // every run starts a multiple of 4 values in). It writes no stack and clobbers the
        // flags (not marked `preserves_flags`).
        unsafe {
            core::arch::asm!(
                "2:",
                "ldr {x}, [{a}], #4",
                "ldr {y}, [{b}], #4",
                "sxtb16 {xe}, {x}",
                "sxtb16 {ye}, {y}",
                "sxtb16 {x}, {x}, ror #8",
                "sxtb16 {y}, {y}, ror #8",
                "strd {xe}, {ye}, [{d}], #8",
                "strd {x}, {y}, [{d}], #8",
                "subs {k}, {k}, #1",
                "bne 2b",
                a = inout(reg) a.as_ptr() => _,
                b = inout(reg) b.as_ptr() => _,
                d = inout(reg) dst.as_mut_ptr() => _,
                k = inout(reg) quads => _,
                x = out(reg) _,
                y = out(reg) _,
                xe = out(reg) _,
                ye = out(reg) _,
                options(nostack),
            );
        }
    }
    #[cfg(not(eca_grasp_dsp))]
    for ((a, b), d) in a
        .chunks_exact(4)
        .zip(b.chunks_exact(4))
        .zip(dst.chunks_exact_mut(8))
    {
        let (a, b) = (word(a, 0), word(b, 0));
        let (ae, be, ao, bo) = (sxtb16(a), sxtb16(b), sxtb16_ror8(a), sxtb16_ror8(b));
        d[0] = ae as i16;
        d[1] = (ae >> 16) as i16;
        d[2] = be as i16;
        d[3] = (be >> 16) as i16;
        d[4] = ao as i16;
        d[5] = (ao >> 16) as i16;
        d[6] = bo as i16;
        d[7] = (bo >> 16) as i16;
    }
}

/// Two channels' runs of int8 weights `a` and `b` (whole quads, equal lengths) widened into
/// `dst` (`2 len` values, 4-aligned) in their own order, interleaved by pairs as
/// [`dot2x2_packed`] reads them against an int16 input in its own order (the 16x8 kernels,
/// `wide_dsp`): per quad `[a0, a1, b0, b1, a2, a3, b2, b3]`. On DSP targets one assembly
/// loop: per quad two word loads, four `SXTB16`, four `PKHBT` / `PKHTB` and two `STRD`, 14
/// instructions per 8 values with `SUBS` + `BNE`.
// Only the 16x8 kernels (`wide_dsp`, feature `int16`, not on Helium) call it.
#[cfg_attr(any(not(feature = "int16"), eca_grasp_mve), allow(dead_code))]
#[inline(always)]
pub(super) fn widen_pair_natural(a: &[i8], b: &[i8], dst: &mut [i16]) {
    let quads = a.len() / 4;
    let (a, b, dst) = (&a[..4 * quads], &b[..4 * quads], &mut dst[..8 * quads]);
    #[cfg(eca_grasp_dsp)]
    if quads > 0 {
        debug_assert_eq!(dst.as_ptr() as usize % 4, 0);
        // SAFETY: the loop reads `quads` words from `a` and from `b` (their `4 quads` bytes;
        // `LDR` allows unaligned access) and writes `4 quads` words to `dst` (its `8 quads`
        // int16 values), which is 4-aligned as `STRD` requires (checked by the caller,
        // `align_words`; every run starts a multiple of 4 values in). It writes no stack and
        // clobbers the flags (not marked `preserves_flags`).
        unsafe {
            core::arch::asm!(
                "2:",
                "ldr {x}, [{a}], #4",
                "ldr {y}, [{b}], #4",
                "sxtb16 {xe}, {x}",
                "sxtb16 {x}, {x}, ror #8",
                "sxtb16 {ye}, {y}",
                "sxtb16 {y}, {y}, ror #8",
                "pkhbt {t}, {xe}, {x}, lsl #16",
                "pkhtb {xe}, {x}, {xe}, asr #16",
                "pkhbt {u}, {ye}, {y}, lsl #16",
                "pkhtb {ye}, {y}, {ye}, asr #16",
                "strd {t}, {u}, [{d}], #8",
                "strd {xe}, {ye}, [{d}], #8",
                "subs {k}, {k}, #1",
                "bne 2b",
                a = inout(reg) a.as_ptr() => _,
                b = inout(reg) b.as_ptr() => _,
                d = inout(reg) dst.as_mut_ptr() => _,
                k = inout(reg) quads => _,
                x = out(reg) _,
                y = out(reg) _,
                xe = out(reg) _,
                ye = out(reg) _,
                t = out(reg) _,
                u = out(reg) _,
                options(nostack),
            );
        }
    }
    #[cfg(not(eca_grasp_dsp))]
    for ((a, b), d) in a
        .chunks_exact(4)
        .zip(b.chunks_exact(4))
        .zip(dst.chunks_exact_mut(8))
    {
        for (i, &v) in [a[0], a[1], b[0], b[1], a[2], a[3], b[2], b[3]]
            .iter()
            .enumerate()
        {
            d[i] = i16::from(v);
        }
    }
}

/// `init` plus `[[dot(x0, w0), dot(x1, w0)], [dot(x0, w1), dot(x1, w1)]]` over runs of `n`
/// int16 values (`n` a multiple of 4), the weights of the two channels interleaved by pairs
/// (`w` holds `2 n` values, 4-aligned), wrapping: a caller chains runs through `init`.
///
/// The bulk (`n / 8` groups of eight values): on DSP targets one assembly loop, per pair of
/// values one word load of each pixel, one `LDRD` of both channels' words and four `SMLAD`s:
/// 30 instructions per 32 MACs with `SUBS` + `BNE`, after the half group of the rest (4
/// values, if any) in straight-line assembly; elsewhere the same loads and `SMLAD`s in Rust,
/// the half group last. A wrapping sum does not depend on the order of its terms.
#[inline(always)]
pub(super) fn dot2x2_packed(
    n: usize,
    x0: &[i16],
    x1: &[i16],
    w: &[i16],
    init: [[i32; 2]; 2],
) -> [[i32; 2]; 2] {
    let (x0, x1, w) = (&x0[..n], &x1[..n], &w[..2 * n]);
    let [[mut a00, mut a01], [mut a10, mut a11]] = init;
    let groups = n / 8;
    // On DSP targets a half group (4 values: `n` is a multiple of 4) first, in assembly.
    #[cfg(eca_grasp_dsp)]
    let (x0, x1, w) = if n % 8 >= 4 {
        debug_assert_eq!(w.as_ptr() as usize % 4, 0);
        // SAFETY: the block reads 2 words from `x0` and from `x1` (4 of their `n >= 4` int16
        // values) and 4 words from `w` (8 of its `2 n` values): in bounds. `w` is 4-aligned
        // for `LDRD` (`align_words`, checked by the caller). It only reads memory, writes no
        // stack and clobbers no flags.
        unsafe {
            core::arch::asm!(
                "ldr {p0}, [{x0}]",
                "ldr {p1}, [{x1}]",
                "ldrd {c0}, {c1}, [{w}]",
                "smlad {a00}, {p0}, {c0}, {a00}",
                "smlad {a01}, {p1}, {c0}, {a01}",
                "smlad {a10}, {p0}, {c1}, {a10}",
                "smlad {a11}, {p1}, {c1}, {a11}",
                "ldr {p0}, [{x0}, #4]",
                "ldr {p1}, [{x1}, #4]",
                "ldrd {c0}, {c1}, [{w}, #8]",
                "smlad {a00}, {p0}, {c0}, {a00}",
                "smlad {a01}, {p1}, {c0}, {a01}",
                "smlad {a10}, {p0}, {c1}, {a10}",
                "smlad {a11}, {p1}, {c1}, {a11}",
                x0 = in(reg) x0.as_ptr(),
                x1 = in(reg) x1.as_ptr(),
                w = in(reg) w.as_ptr(),
                a00 = inout(reg) a00,
                a01 = inout(reg) a01,
                a10 = inout(reg) a10,
                a11 = inout(reg) a11,
                p0 = out(reg) _,
                p1 = out(reg) _,
                c0 = out(reg) _,
                c1 = out(reg) _,
                options(readonly, nostack, preserves_flags),
            );
        }
        (&x0[4..], &x1[4..], &w[8..])
    } else {
        (x0, x1, w)
    };
    #[cfg(eca_grasp_dsp)]
    if groups > 0 {
        // `LDRD` needs a 4-aligned address (unaligned, it faults whatever CCR.UNALIGN_TRP):
        // the caller aligns `w` (`align_words`), and every load is 8 bytes after the last.
        debug_assert_eq!(w.as_ptr() as usize % 4, 0);
        // SAFETY: the loop reads `4 * groups` words (`8 * groups <= n` int16 values) from `x0`
        // and from `x1`, each a slice of `n` values, and `8 * groups` words (`16 * groups <=
        // 2 n` values) from `w`, a slice of `2 n` values: every load is in bounds. The `LDR`s
        // need no alignment (Armv7-M's LDR allows unaligned access); `w` is 4-aligned (checked
        // by the caller: `align_words`), as `LDRD` requires. The block only reads memory,
        // writes no stack and clobbers the flags (not marked `preserves_flags`).
        unsafe {
            core::arch::asm!(
                "2:",
                "ldr {p0}, [{x0}], #4",
                "ldr {p1}, [{x1}], #4",
                "ldrd {c0}, {c1}, [{w}], #8",
                "smlad {a00}, {p0}, {c0}, {a00}",
                "smlad {a01}, {p1}, {c0}, {a01}",
                "smlad {a10}, {p0}, {c1}, {a10}",
                "smlad {a11}, {p1}, {c1}, {a11}",
                "ldr {p0}, [{x0}], #4",
                "ldr {p1}, [{x1}], #4",
                "ldrd {c0}, {c1}, [{w}], #8",
                "smlad {a00}, {p0}, {c0}, {a00}",
                "smlad {a01}, {p1}, {c0}, {a01}",
                "smlad {a10}, {p0}, {c1}, {a10}",
                "smlad {a11}, {p1}, {c1}, {a11}",
                "ldr {p0}, [{x0}], #4",
                "ldr {p1}, [{x1}], #4",
                "ldrd {c0}, {c1}, [{w}], #8",
                "smlad {a00}, {p0}, {c0}, {a00}",
                "smlad {a01}, {p1}, {c0}, {a01}",
                "smlad {a10}, {p0}, {c1}, {a10}",
                "smlad {a11}, {p1}, {c1}, {a11}",
                "ldr {p0}, [{x0}], #4",
                "ldr {p1}, [{x1}], #4",
                "ldrd {c0}, {c1}, [{w}], #8",
                "smlad {a00}, {p0}, {c0}, {a00}",
                "smlad {a01}, {p1}, {c0}, {a01}",
                "smlad {a10}, {p0}, {c1}, {a10}",
                "smlad {a11}, {p1}, {c1}, {a11}",
                "subs {k}, {k}, #1",
                "bne 2b",
                x0 = inout(reg) x0.as_ptr() => _,
                x1 = inout(reg) x1.as_ptr() => _,
                w = inout(reg) w.as_ptr() => _,
                k = inout(reg) groups => _,
                a00 = inout(reg) a00,
                a01 = inout(reg) a01,
                a10 = inout(reg) a10,
                a11 = inout(reg) a11,
                p0 = out(reg) _,
                p1 = out(reg) _,
                c0 = out(reg) _,
                c1 = out(reg) _,
                options(readonly, nostack),
            );
        }
    }
    // The assembly's loads and `SMLAD`s, in the same order.
    #[cfg(not(eca_grasp_dsp))]
    for k in (0..8 * groups).step_by(2) {
        let (p0, p1) = (pair(x0, k), pair(x1, k));
        let (c0, c1) = (pair(w, 2 * k), pair(w, 2 * k + 2));
        a00 = smlad(a00, p0, c0);
        a01 = smlad(a01, p1, c0);
        a10 = smlad(a10, p0, c1);
        a11 = smlad(a11, p1, c1);
    }
    // Off DSP targets, the rest (a half group) in Rust.
    #[cfg(not(eca_grasp_dsp))]
    let mut k = 8 * groups;
    #[cfg(not(eca_grasp_dsp))]
    while k + 1 < n {
        let (p0, p1) = (pair(x0, k), pair(x1, k));
        let (c0, c1) = (pair(w, 2 * k), pair(w, 2 * k + 2));
        a00 = smlad(a00, p0, c0);
        a01 = smlad(a01, p1, c0);
        a10 = smlad(a10, p0, c1);
        a11 = smlad(a11, p1, c1);
        k += 2;
    }
    [[a00, a01], [a10, a11]]
}

/// `init` plus `[dot(x, w0), dot(x, w1)]` over a run of `n` int16 values (`n` even), the
/// weights interleaved by pairs as in [`dot2x2_packed`], wrapping.
#[inline(always)]
fn dot2x1_packed(n: usize, x: &[i16], w: &[i16], init: [i32; 2]) -> [i32; 2] {
    let (x, w) = (&x[..n], &w[..2 * n]);
    let [mut a0, mut a1] = init;
    for k in (0..n).step_by(2) {
        let p = pair(x, k);
        a0 = smlad(a0, p, pair(w, 2 * k));
        a1 = smlad(a1, p, pair(w, 2 * k + 2));
    }
    [a0, a1]
}

/// [`dot2x1_packed`] for `n` a multiple of 4 and `w` 4-aligned (the 16x8 kernels' runs,
/// `wide_dsp`): on DSP targets one assembly loop, per four values two word loads of `x`, two
/// `LDRD`s of both channels' words and four `SMLAD`s, 10 instructions per 8 MACs with `SUBS`
/// + `BNE` (the Rust loop takes about 22).
// Only the 16x8 kernels (`wide_dsp`, feature `int16`, not on Helium) call it.
#[cfg_attr(any(not(feature = "int16"), eca_grasp_mve), allow(dead_code))]
#[inline(always)]
pub(super) fn dot2x1_packed4(n: usize, x: &[i16], w: &[i16], init: [i32; 2]) -> [i32; 2] {
    let (x, w) = (&x[..n], &w[..2 * n]);
    #[cfg(eca_grasp_dsp)]
    {
        let [mut a0, mut a1] = init;
        let groups = n / 4;
        debug_assert_eq!(n % 4, 0);
        debug_assert_eq!(w.as_ptr() as usize % 4, 0);
        if groups > 0 {
            // SAFETY: the loop reads `2 * groups` words (`4 * groups = n` int16 values) from
            // `x`, a slice of `n` values, and `4 * groups` words (`2 n` values) from `w`, a
            // slice of `2 n` values: every load is in bounds. `LDR` needs no alignment
            // (Armv7-M allows unaligned word loads); `w` is 4-aligned, as `LDRD` requires
            // (checked by the caller, `align_words`). The block only reads memory, writes no
            // stack and clobbers the flags (not marked `preserves_flags`).
            unsafe {
                core::arch::asm!(
                    "2:",
                    "ldr {p}, [{x}], #4",
                    "ldrd {c0}, {c1}, [{w}], #8",
                    "smlad {a0}, {p}, {c0}, {a0}",
                    "smlad {a1}, {p}, {c1}, {a1}",
                    "ldr {p}, [{x}], #4",
                    "ldrd {c0}, {c1}, [{w}], #8",
                    "smlad {a0}, {p}, {c0}, {a0}",
                    "smlad {a1}, {p}, {c1}, {a1}",
                    "subs {k}, {k}, #1",
                    "bne 2b",
                    x = inout(reg) x.as_ptr() => _,
                    w = inout(reg) w.as_ptr() => _,
                    k = inout(reg) groups => _,
                    a0 = inout(reg) a0,
                    a1 = inout(reg) a1,
                    p = out(reg) _,
                    c0 = out(reg) _,
                    c1 = out(reg) _,
                    options(readonly, nostack),
                );
            }
        }
        [a0, a1]
    }
    #[cfg(not(eca_grasp_dsp))]
    dot2x1_packed(n, x, w, init)
}

/// `buf` from its first 4-aligned element on (it skips at most one `i16`), so that the words
/// [`dot2x2_packed`] loads with `LDRD` are aligned.
#[inline(always)]
pub(super) fn align_words(buf: &mut [i16]) -> &mut [i16] {
    let skip = ((buf.as_ptr() as usize / 2) % 2).min(buf.len());
    &mut buf[skip..]
}

/// [`block2`] on the packed quads: the tile and the weights widened by [`widen_quads`] and
/// [`widen_weights_quads`] (two channels interleaved; phase `f` at `2 phase_offset(f)
/// col_len`), `wbuf` 4-aligned.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(super) fn block2_packed(
    p: &ConvParams<'_>,
    ax: &Axis,
    ob: usize,
    t0: usize,
    t1: usize,
    tc: &TileCols,
    col_len: usize,
    xbuf: &[i16],
    wbuf: &[i16],
    row: &mut [i8],
) {
    let oc = p.geometry.output.c;
    let bias = [p.bias.get(ob), p.bias.get(ob + 1)];
    let rq = [Requant::of(p, ob), Requant::of(p, ob + 1)];
    let step = ax.phases();
    let store = store2::<false>;
    let mut base = t0;
    while base < t1 {
        for ox in base..t1.min(base + step) {
            let r = ax.reach(ox);
            let n = r.taps * col_len;
            let xo = if n > 0 { tc.pos(r.start) * col_len } else { 0 };
            let wo = 2 * ax.phase_offset(r.phase) * col_len;
            let oy = ox + step;
            if oy < t1 {
                let mut acc = [bias, bias];
                if n > 0 {
                    let xo2 = tc.pos(ax.reach(oy).start) * col_len;
                    let d = dot2x2_packed(n, &xbuf[xo..], &xbuf[xo2..], &wbuf[wo..], [[0; 2]; 2]);
                    for c in 0..2 {
                        for q in 0..2 {
                            acc[q][c] = acc[q][c].wrapping_add(d[c][q]);
                        }
                    }
                }
                store(row, ox * oc + ob, acc[0], &rq);
                store(row, oy * oc + ob, acc[1], &rq);
            } else {
                let mut acc = bias;
                if n > 0 {
                    let d = dot2x1_packed(n, &xbuf[xo..], &wbuf[wo..], [0; 2]);
                    acc = [acc[0].wrapping_add(d[0]), acc[1].wrapping_add(d[1])];
                }
                store(row, ox * oc + ob, acc, &rq);
            }
        }
        base += 2 * step;
    }
}

/// Which widened weights a weight buffer holds for [`quads_tile`]: `Some` (every block of the
/// layer being computed, for the kernel rows `[phase, taps, first row, rows]`) or `None`
/// (nothing to reuse). Valid for one layer: a buffer that serves another layer starts from
/// [`WeightCache::new`].
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct WeightCache(Option<[usize; 4]>);

impl WeightCache {
    /// Nothing cached.
    pub(super) const fn new() -> Self {
        WeightCache(None)
    }
}

/// Pixels `t0..t1` of output row `oy`, every output channel, of a layer whose input channels
/// are whole quads ([`quads`]), from the int8 input rows.
///
/// Where the tile pairs pixels (`ox`, `ox + phases`, as [`block2`] does) whose first columns
/// are `delta` tile positions apart, the input tile is stored with *paired columns*: column
/// `c`'s words interleaved with column `c + delta`'s, `[c][word][c, c + delta]`, twice the
/// plain tile. A pixel pair then reads one run of word pairs, and [`dot2x2_cols`] loads the
/// two pixels' words with one `LDRD` and the two channels' words with another: 26 instructions
/// per 32 MACs. Otherwise (one pixel per tile, or no such pairs) the plain tile and
/// [`block2_packed`].
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(super) fn quads_tile(
    p: &ConvParams<'_>,
    input: &Rows<'_>,
    ay: &Axis,
    ax: &Axis,
    ry: Reach,
    jy0: usize,
    rows: usize,
    tc: &TileCols,
    t0: usize,
    t1: usize,
    xbuf: &mut [i16],
    wbuf: &mut [i16],
    cache: &mut WeightCache,
    row: &mut [i8],
) {
    let g = p.geometry;
    let (ic, iw, oc) = (g.input.c, g.input.w, g.output.c);
    let col_len = rows * ic;
    let zp = p.input_zero_point as i16;
    let data = input.data();
    let step = ax.phases();
    let xbuf = align_words(xbuf);
    let wbuf = align_words(wbuf);
    // The tile distance of paired pixels' first columns (from the first pair). A dilated
    // convolution's tile groups its columns by residue class (`TileCols`), so that distance
    // changes along the row: it keeps the plain tile.
    let delta = if t0 + step < t1 && ax.dilation() == 1 {
        let (a, b) = (ax.reach(t0), ax.reach(t0 + step));
        if a.taps > 0 && b.taps > 0 {
            let (pa, pb) = (tc.pos(a.start), tc.pos(b.start));
            (pb > pa).then(|| pb - pa)
        } else {
            None
        }
    } else {
        None
    };
    let cl2 = 2 * col_len;
    for (c, ix) in tc.columns().enumerate() {
        let inside = ix >= 0 && (ix as usize) < iw;
        for jr in 0..rows {
            let src = if inside {
                let iy = (ry.start + ((jy0 + jr) * ay.dilation()) as isize) as usize;
                let o = input.start(iy) + ix as usize * ic;
                Some(&data[o..o + ic])
            } else {
                None
            };
            match delta {
                Some(d) => {
                    let at = c * cl2 + 2 * jr * ic;
                    let (lo, hi) = xbuf.split_at_mut(at);
                    let pair = c.checked_sub(d).map(|e| {
                        let at1 = e * cl2 + 2 * jr * ic;
                        &mut lo[at1..at1 + 2 * ic]
                    });
                    widen_quads_paired(src, &mut hi[..2 * ic], pair, zp);
                }
                None => {
                    let at = c * col_len + jr * ic;
                    let dst = &mut xbuf[at..at + ic];
                    match src {
                        Some(src) => widen_quads(src, dst, zp),
                        None => dst.fill(0),
                    }
                }
            }
        }
    }
    // Every block's weights at once where they fit (block `ob` at `ob per_oc`), widened again
    // only when this row reads other kernel rows than the last; else one block at a time.
    let per_oc = rows * g.spec.k * ic;
    let all = oc * per_oc <= wbuf.len();
    let key = [ry.phase, ry.taps, jy0, rows];
    let cached = all && cache.0 == Some(key);
    cache.0 = if all { Some(key) } else { None };
    // The pixels' runs, once per tile (at most `MAX_RUNS` pixels at a time) for every block.
    let mut runs = [PixelRun::default(); MAX_RUNS];
    let mut c0 = t0;
    while c0 < t1 {
        let c1 = t1.min(c0 + MAX_RUNS);
        if let Some(d) = delta {
            for (ox, run) in (c0..c1).zip(runs.iter_mut()) {
                let r = ax.reach(ox);
                let n = r.taps * col_len;
                let pos = if n > 0 { tc.pos(r.start) } else { 0 };
                let oy = ox + step;
                *run = PixelRun {
                    x: pos * cl2,
                    n,
                    w: 2 * ax.phase_offset(r.phase) * col_len,
                    paired: n > 0 && oy < c1 && tc.pos(ax.reach(oy).start) == pos + d,
                };
            }
        }
        // Every block widened for the first part is still there for the next (if `all`).
        let cached = cached || (all && c0 > t0);
        quads_blocks(
            p, ay, ax, ry, jy0, rows, tc, c0, c1, delta, &runs, cached, all, xbuf, wbuf, row,
        );
        c0 = c1;
    }
}

/// What a pixel of [`quads_tile`]'s paired-column tile reads: its run (`n` values, slot 0 at
/// `x`), its phase's weights (`w`, the two-channel interleaved offset), and whether the pixel
/// `phases` to its right starts `delta` columns later (then the two share one
/// [`dot2x2_cols`]).
#[derive(Clone, Copy, Debug, Default)]
struct PixelRun {
    x: usize,
    n: usize,
    w: usize,
    paired: bool,
}

/// Pixels per [`PixelRun`] table of [`quads_tile`] (a wider tile is done in parts).
const MAX_RUNS: usize = 128;

/// The blocks of output channels of [`quads_tile`] for pixels `t0..t1` (`runs[i]`: pixel
/// `t0 + i`, where `delta` is `Some`).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn quads_blocks(
    p: &ConvParams<'_>,
    ay: &Axis,
    ax: &Axis,
    ry: Reach,
    jy0: usize,
    rows: usize,
    tc: &TileCols,
    t0: usize,
    t1: usize,
    delta: Option<usize>,
    runs: &[PixelRun; MAX_RUNS],
    cached: bool,
    all: bool,
    xbuf: &[i16],
    wbuf: &mut [i16],
    row: &mut [i8],
) {
    let g = p.geometry;
    let (ic, oc) = (g.input.c, g.output.c);
    let col_len = rows * ic;
    let cl2 = 2 * col_len;
    let per_oc = rows * g.spec.k * ic;
    let mut ob = 0;
    while ob < oc {
        let nb = 2.min(oc - ob);
        let wbuf = if all {
            &mut wbuf[ob * per_oc..(ob + nb) * per_oc]
        } else {
            &mut wbuf[..]
        };
        if !cached {
            widen_weights_quads(p, ay, ax, ry, jy0, rows, ob, nb, wbuf);
        }
        let wbuf = &*wbuf;
        match (delta, nb) {
            (Some(_), 2) if p.output.max == i8::MAX as i32 => {
                block2_cols::<true>(p, ax, ob, t0, t1, runs, xbuf, wbuf, row)
            }
            (Some(_), 2) => block2_cols::<false>(p, ax, ob, t0, t1, runs, xbuf, wbuf, row),
            (None, 2) => block2_packed(p, ax, ob, t0, t1, tc, col_len, xbuf, wbuf, row),
            // One channel left (an odd number of output channels): plain dot products.
            _ => {
                let (xs, cs) = if delta.is_some() {
                    (4, cl2)
                } else {
                    (2, col_len)
                };
                let rq = Requant::of(p, ob);
                for ox in t0..t1 {
                    let re = ax.reach(ox);
                    let n = re.taps * col_len;
                    let mut acc = p.bias.get(ob);
                    if n > 0 {
                        let xo = tc.pos(re.start) * cs;
                        let wo = ax.phase_offset(re.phase) * col_len;
                        acc = acc.wrapping_add(dot_strided(n, &xbuf[xo..], xs, &wbuf[wo..], 2));
                    }
                    row[ox * oc + ob] = requant::<false>(acc, &rq);
                }
            }
        }
        ob += nb;
    }
}

/// `src` (whole quads; `None`: zeros) widened as `x - zp` in the quad order of [`quads`] into
/// the first word of every word pair of `dst` (`2 len` values) and, if given, the second word
/// of every pair of `pair`: the paired-column layout of [`quads_tile`].
#[inline(always)]
fn widen_quads_paired(src: Option<&[i8]>, dst: &mut [i16], pair: Option<&mut [i16]>, zp: i16) {
    let z = u32::from(zp as u16) * 0x0001_0001;
    let put = |d: &mut [i16], at: usize, e: u32, o: u32| {
        d[at] = e as i16;
        d[at + 1] = (e >> 16) as i16;
        d[at + 4] = o as i16;
        d[at + 5] = (o >> 16) as i16;
    };
    match (src, pair) {
        (Some(src), Some(pair)) => {
            for ((s, d), q) in src
                .chunks_exact(4)
                .zip(dst.chunks_exact_mut(8))
                .zip(pair.chunks_exact_mut(8))
            {
                let w = word(s, 0);
                let (e, o) = (ssub16(sxtb16(w), z), ssub16(sxtb16_ror8(w), z));
                put(d, 0, e, o);
                put(q, 2, e, o);
            }
        }
        (Some(src), None) => {
            for (s, d) in src.chunks_exact(4).zip(dst.chunks_exact_mut(8)) {
                let w = word(s, 0);
                put(d, 0, ssub16(sxtb16(w), z), ssub16(sxtb16_ror8(w), z));
            }
        }
        (None, pair) => {
            for d in dst.chunks_exact_mut(8) {
                put(d, 0, 0, 0);
            }
            if let Some(pair) = pair {
                for q in pair.chunks_exact_mut(8) {
                    put(q, 2, 0, 0);
                }
            }
        }
    }
}

/// One dot product of `n` values (`n` even), the pairs of `x` `xs` and those of `w` `ws` values
/// apart (2: contiguous), wrapping: the rare cases of [`quads_tile`] (an unpaired pixel, one
/// channel left, a pair at another distance).
#[inline(always)]
fn dot_strided(n: usize, x: &[i16], xs: usize, w: &[i16], ws: usize) -> i32 {
    let mut a = 0i32;
    for j in 0..n / 2 {
        a = smlad(a, pair(x, xs * j), pair(w, ws * j));
    }
    a
}

/// [`block2_packed`] on the paired-column tile of [`quads_tile`], from the pixels' runs: a
/// pair of pixels whose first columns are `delta` apart takes [`dot2x2_cols`], any other pixel
/// [`dot_strided`] on the first words of the word pairs.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn block2_cols<const SAT127: bool>(
    p: &ConvParams<'_>,
    ax: &Axis,
    ob: usize,
    t0: usize,
    t1: usize,
    runs: &[PixelRun; MAX_RUNS],
    xbuf: &[i16],
    wbuf: &[i16],
    row: &mut [i8],
) {
    let oc = p.geometry.output.c;
    let bias = [p.bias.get(ob), p.bias.get(ob + 1)];
    let rq = [Requant::of(p, ob), Requant::of(p, ob + 1)];
    let step = ax.phases();
    // One pixel from the first words of the pairs: both channels.
    let single = |x: usize, w: usize, n: usize| -> [i32; 2] {
        [
            dot_strided(n, &xbuf[x..], 4, &wbuf[w..], 4),
            dot_strided(n, &xbuf[x..], 4, &wbuf[w + 2..], 4),
        ]
    };
    let runs = &runs[..t1 - t0];
    let mut base = 0;
    while base < runs.len() {
        for i in base..runs.len().min(base + step) {
            let r = runs[i];
            let ox = t0 + i;
            let mut acc = [bias, bias];
            if r.paired {
                let d = dot2x2_cols(r.n, &xbuf[r.x..], &wbuf[r.w..]);
                for c in 0..2 {
                    for q in 0..2 {
                        acc[q][c] = acc[q][c].wrapping_add(d[c][q]);
                    }
                }
            } else {
                if r.n > 0 {
                    let d = single(r.x, r.w, r.n);
                    acc[0] = [acc[0][0].wrapping_add(d[0]), acc[0][1].wrapping_add(d[1])];
                }
                if let Some(r2) = runs.get(i + step).filter(|r2| r2.n > 0) {
                    let d = single(r2.x, r2.w, r2.n);
                    acc[1] = [acc[1][0].wrapping_add(d[0]), acc[1][1].wrapping_add(d[1])];
                }
            }
            store2::<SAT127>(row, ox * oc + ob, acc[0], &rq);
            if i + step < runs.len() {
                store2::<SAT127>(row, (ox + step) * oc + ob, acc[1], &rq);
            }
        }
        base += 2 * step;
    }
}

/// One output channel's requantization, prepared: [`PreparedRescale::parts`] and the output
/// stage's zero point and clamp, as words in the order the assembly of [`requant`] loads them.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub(super) struct Requant {
    multiplier: i32,
    left: u32,
    right: u32,
    mask: i32,
    half: i32,
    zero_point: i32,
    min: i32,
    max: i32,
    /// The rounding constant of the doubling high multiply, `2^30`, as the low and high words
    /// of the 64-bit accumulator `SMLAL` starts from.
    round: [u32; 2],
}

impl Requant {
    /// Output channel `c` of `p` (validated parameters: every rescale is valid).
    #[inline(always)]
    pub(super) fn of(p: &ConvParams<'_>, c: usize) -> Self {
        let r = PreparedRescale::new(p.rescale(c)).unwrap_or(PreparedRescale::ZERO);
        let (multiplier, left, right, mask, half) = r.parts();
        Requant {
            multiplier,
            left,
            right,
            mask,
            half,
            zero_point: p.output.zero_point,
            min: p.output.min,
            max: p.output.max,
            round: [1 << 30, 0],
        }
    }

    /// Whether the upper clamp is the int8 maximum (`SSAT` then does it).
    #[inline(always)]
    fn max_is_int8(&self) -> bool {
        self.max == i8::MAX as i32
    }
}

/// `clamp(zero_point + rescale(acc), min, max)` as int8: [`OutputStage::requantize`]'s value.
/// On DSP targets 20 (`SAT127`: the upper clamp is 127, checked by the caller) or 23
/// instructions of assembly (the 64-bit multiply-add of `SMLAL`, the rounding division by a
/// power of two, `QADD` and the clamp); elsewhere [`PreparedRescale::apply`], the same steps
/// in Rust.
///
/// [`OutputStage::requantize`]: crate::kernels::OutputStage::requantize
#[inline(always)]
fn requant<const SAT127: bool>(acc: i32, q: &Requant) -> i8 {
    debug_assert!(!SAT127 || q.max_is_int8());
    // The shared steps up to the lower clamp, then the upper clamp (`$clamp`: one `SSAT` when
    // it is 127, else a compare with `max`).
    #[cfg(eca_grasp_dsp)]
    macro_rules! requant_asm {
        ($v:ident, $($clamp:literal),+) => {
            // SAFETY: the block reads the 10 words of `*q` (a live `repr(C)` struct of 10
            // 32-bit fields, 4-aligned as `LDRD` requires) and computes in registers; it
            // writes no memory and no stack and clobbers the flags (not marked
            // `preserves_flags`; `QADD` may set Q).
            unsafe {
                core::arch::asm!(
                    "ldrd {t1}, {t2}, [{q}]",
                    "lsl {v}, {v}, {t2}",
                    "ldrd {lo}, {hi}, [{q}, #32]",
                    "smlal {lo}, {hi}, {v}, {t1}",
                    "lsr {lo}, {lo}, #31",
                    "orr {v}, {lo}, {hi}, lsl #1",
                    "ldrd {t1}, {t2}, [{q}, #8]",
                    "ldr {hi}, [{q}, #16]",
                    "and {lo}, {v}, {t2}",
                    "add {hi}, {hi}, {v}, lsr #31",
                    "asr {v}, {v}, {t1}",
                    "cmp {lo}, {hi}",
                    "it gt",
                    "addgt {v}, {v}, #1",
                    "ldrd {t1}, {t2}, [{q}, #20]",
                    "qadd {v}, {v}, {t1}",
                    "cmp {v}, {t2}",
                    "it lt",
                    "movlt {v}, {t2}",
                    $($clamp,)+
                    q = in(reg) q as *const Requant,
                    v = inout(reg) $v,
                    t1 = out(reg) _,
                    t2 = out(reg) _,
                    lo = out(reg) _,
                    hi = out(reg) _,
                    options(readonly, nostack),
                );
            }
        };
    }
    #[cfg(eca_grasp_dsp)]
    {
        let mut v = acc;
        if SAT127 {
            // The upper clamp is 127: saturating to int8 is the clamp (the lower one is done).
            requant_asm!(v, "ssat {v}, #8, {v}");
        } else {
            requant_asm!(
                v,
                "ldr {t1}, [{q}, #28]",
                "cmp {v}, {t1}",
                "it gt",
                "movgt {v}, {t1}"
            );
        }
        v as i8
    }
    #[cfg(not(eca_grasp_dsp))]
    {
        let r = PreparedRescale::from_parts((q.multiplier, q.left, q.right, q.mask, q.half));
        let stage = crate::kernels::OutputStage {
            zero_point: q.zero_point,
            min: q.min,
            max: q.max,
        };
        stage.requantize_prepared(acc, &r)
    }
}

/// Two output channels of one pixel, requantized (`row[at]`, `row[at + 1]`).
#[inline(always)]
fn store2<const SAT127: bool>(row: &mut [i8], at: usize, acc: [i32; 2], q: &[Requant; 2]) {
    let out = &mut row[at..at + 2];
    out[0] = requant::<SAT127>(acc[0], &q[0]);
    out[1] = requant::<SAT127>(acc[1], &q[1]);
}

/// `[[dot(x0, w0), dot(x1, w0)], [dot(x0, w1), dot(x1, w1)]]` over runs of `n` values (`n` a
/// multiple of 4), the two pixels' words interleaved by pairs in `x` (the paired-column tile,
/// `2 n` values) and the two channels' in `w` (`2 n` values), both 4-aligned, wrapping.
///
/// On DSP targets: a half group (4 values) if `n mod 8 = 4`, then `n / 8` loop passes of four
/// `LDRD`s of pixel words, four `LDRD`s of weight words and 16 `SMLAD`s with `SUBS` + `BNE`:
/// 26 instructions per 32 MACs. Elsewhere the same sums in Rust.
#[inline(always)]
fn dot2x2_cols(n: usize, x: &[i16], w: &[i16]) -> [[i32; 2]; 2] {
    let (x, w) = (&x[..2 * n], &w[..2 * n]);
    let (mut a00, mut a01, mut a10, mut a11) = (0i32, 0i32, 0i32, 0i32);
    let groups = n / 8;
    #[cfg(eca_grasp_dsp)]
    let (x, w) = if n % 8 >= 4 {
        debug_assert_eq!(x.as_ptr() as usize % 4, 0);
        debug_assert_eq!(w.as_ptr() as usize % 4, 0);
        // SAFETY: the block reads 4 words of `x` and 4 of `w` (8 of their `2 n >= 8` int16
        // values): in bounds. Both are 4-aligned, as `LDRD` requires (the caller's
        // `align_words`; every offset is a multiple of 4 values). It only reads memory, writes
        // no stack and clobbers no flags.
        unsafe {
            core::arch::asm!(
                "ldrd {p0}, {p1}, [{x}]",
                "ldrd {c0}, {c1}, [{w}]",
                "smlad {a00}, {p0}, {c0}, {a00}",
                "smlad {a01}, {p1}, {c0}, {a01}",
                "smlad {a10}, {p0}, {c1}, {a10}",
                "smlad {a11}, {p1}, {c1}, {a11}",
                "ldrd {p0}, {p1}, [{x}, #8]",
                "ldrd {c0}, {c1}, [{w}, #8]",
                "smlad {a00}, {p0}, {c0}, {a00}",
                "smlad {a01}, {p1}, {c0}, {a01}",
                "smlad {a10}, {p0}, {c1}, {a10}",
                "smlad {a11}, {p1}, {c1}, {a11}",
                x = in(reg) x.as_ptr(),
                w = in(reg) w.as_ptr(),
                a00 = inout(reg) a00,
                a01 = inout(reg) a01,
                a10 = inout(reg) a10,
                a11 = inout(reg) a11,
                p0 = out(reg) _,
                p1 = out(reg) _,
                c0 = out(reg) _,
                c1 = out(reg) _,
                options(readonly, nostack, preserves_flags),
            );
        }
        (&x[8..], &w[8..])
    } else {
        (x, w)
    };
    #[cfg(eca_grasp_dsp)]
    if groups > 0 {
        // SAFETY: the loop reads `8 * groups` words of `x` and of `w` (`16 * groups <= 2 n`
        // int16 values of what is left of each): in bounds. Both are 4-aligned (as above), as
        // `LDRD` requires. The block only reads memory, writes no stack and clobbers the
        // flags (not marked `preserves_flags`).
        unsafe {
            core::arch::asm!(
                "2:",
                "ldrd {p0}, {p1}, [{x}], #8",
                "ldrd {c0}, {c1}, [{w}], #8",
                "smlad {a00}, {p0}, {c0}, {a00}",
                "smlad {a01}, {p1}, {c0}, {a01}",
                "smlad {a10}, {p0}, {c1}, {a10}",
                "smlad {a11}, {p1}, {c1}, {a11}",
                "ldrd {p0}, {p1}, [{x}], #8",
                "ldrd {c0}, {c1}, [{w}], #8",
                "smlad {a00}, {p0}, {c0}, {a00}",
                "smlad {a01}, {p1}, {c0}, {a01}",
                "smlad {a10}, {p0}, {c1}, {a10}",
                "smlad {a11}, {p1}, {c1}, {a11}",
                "ldrd {p0}, {p1}, [{x}], #8",
                "ldrd {c0}, {c1}, [{w}], #8",
                "smlad {a00}, {p0}, {c0}, {a00}",
                "smlad {a01}, {p1}, {c0}, {a01}",
                "smlad {a10}, {p0}, {c1}, {a10}",
                "smlad {a11}, {p1}, {c1}, {a11}",
                "ldrd {p0}, {p1}, [{x}], #8",
                "ldrd {c0}, {c1}, [{w}], #8",
                "smlad {a00}, {p0}, {c0}, {a00}",
                "smlad {a01}, {p1}, {c0}, {a01}",
                "smlad {a10}, {p0}, {c1}, {a10}",
                "smlad {a11}, {p1}, {c1}, {a11}",
                "subs {k}, {k}, #1",
                "bne 2b",
                x = inout(reg) x.as_ptr() => _,
                w = inout(reg) w.as_ptr() => _,
                k = inout(reg) groups => _,
                a00 = inout(reg) a00,
                a01 = inout(reg) a01,
                a10 = inout(reg) a10,
                a11 = inout(reg) a11,
                p0 = out(reg) _,
                p1 = out(reg) _,
                c0 = out(reg) _,
                c1 = out(reg) _,
                options(readonly, nostack),
            );
        }
    }
    #[cfg(not(eca_grasp_dsp))]
    for j in 0..n / 2 {
        let (p0, p1) = (pair(x, 4 * j), pair(x, 4 * j + 2));
        let (c0, c1) = (pair(w, 4 * j), pair(w, 4 * j + 2));
        a00 = smlad(a00, p0, c0);
        a01 = smlad(a01, p1, c0);
        a10 = smlad(a10, p0, c1);
        a11 = smlad(a11, p1, c1);
    }
    #[cfg(not(eca_grasp_dsp))]
    let _ = groups;
    [[a00, a01], [a10, a11]]
}

/// Whether [`conv_row_1ch`] computes layer `p`: a convolution (not transposed) to one output
/// channel without padding or dilation (the grasp heads: every tap of every output pixel is
/// inside the image).
pub(super) fn one_channel_direct(p: &ConvParams<'_>) -> bool {
    let s = &p.geometry.spec;
    p.geometry.output.c == 1 && !s.transposed && s.pad == 0 && s.dilation == 1
}

/// Four int8 values `s[i..i + 4]` as one little-endian word (one `LDR`).
#[inline(always)]
fn word(s: &[i8], i: usize) -> u32 {
    u32::from_le_bytes([s[i] as u8, s[i + 1] as u8, s[i + 2] as u8, s[i + 3] as u8])
}

/// `[dot(x0, w), dot(x1, w)]` over runs of `n` int8 values, wrapping (one channel, two pixels,
/// the int8 operands widened in registers).
///
/// The bulk (`n / 8` groups of eight values): on DSP targets one assembly loop, per four
/// values one word load of each run, `SXTB16` and `SXTB16 .., ROR #8` (the even and the odd
/// bytes as int16 pairs; the weights' lanes match the inputs', so no reordering is needed) and
/// four `SMLAD`s: 28 instructions per 16 MACs with `SUBS` + `BNE`. Elsewhere the same loads,
/// `sxtb16`s and `SMLAD`s in the same order, in Rust. The rest (at most 7 values) is plain
/// Rust on every target.
#[inline(always)]
fn dot_i8_1x2(n: usize, x0: &[i8], x1: &[i8], w: &[i8]) -> [i32; 2] {
    let (x0, x1, w) = (&x0[..n], &x1[..n], &w[..n]);
    let (mut a0, mut a1) = (0i32, 0i32);
    let groups = n / 8;
    #[cfg(eca_grasp_dsp)]
    if groups > 0 {
        // SAFETY: the loop reads `2 * groups` words (`8 * groups <= n` bytes) from each of the
        // three pointers, and each points to a slice of `n` int8 values, so every load is in
        // bounds. The words need not be 4-aligned: Armv7-M's LDR allows unaligned access (as
        // in `dot2x2`). The block only reads memory, writes no stack and clobbers the flags
        // (not marked `preserves_flags`).
        unsafe {
            core::arch::asm!(
                "2:",
                "ldr {c}, [{w}], #4",
                "ldr {p0}, [{x0}], #4",
                "ldr {p1}, [{x1}], #4",
                "sxtb16 {ce}, {c}",
                "sxtb16 {co}, {c}, ror #8",
                "sxtb16 {t}, {p0}",
                "smlad {a0}, {t}, {ce}, {a0}",
                "sxtb16 {t}, {p0}, ror #8",
                "smlad {a0}, {t}, {co}, {a0}",
                "sxtb16 {t}, {p1}",
                "smlad {a1}, {t}, {ce}, {a1}",
                "sxtb16 {t}, {p1}, ror #8",
                "smlad {a1}, {t}, {co}, {a1}",
                "ldr {c}, [{w}], #4",
                "ldr {p0}, [{x0}], #4",
                "ldr {p1}, [{x1}], #4",
                "sxtb16 {ce}, {c}",
                "sxtb16 {co}, {c}, ror #8",
                "sxtb16 {t}, {p0}",
                "smlad {a0}, {t}, {ce}, {a0}",
                "sxtb16 {t}, {p0}, ror #8",
                "smlad {a0}, {t}, {co}, {a0}",
                "sxtb16 {t}, {p1}",
                "smlad {a1}, {t}, {ce}, {a1}",
                "sxtb16 {t}, {p1}, ror #8",
                "smlad {a1}, {t}, {co}, {a1}",
                "subs {k}, {k}, #1",
                "bne 2b",
                x0 = inout(reg) x0.as_ptr() => _,
                x1 = inout(reg) x1.as_ptr() => _,
                w = inout(reg) w.as_ptr() => _,
                k = inout(reg) groups => _,
                a0 = inout(reg) a0,
                a1 = inout(reg) a1,
                p0 = out(reg) _,
                p1 = out(reg) _,
                c = out(reg) _,
                ce = out(reg) _,
                co = out(reg) _,
                t = out(reg) _,
                options(readonly, nostack),
            );
        }
    }
    // The assembly's loads, `SXTB16`s and `SMLAD`s, in the same order.
    #[cfg(not(eca_grasp_dsp))]
    for k in (0..8 * groups).step_by(4) {
        let (c, p0, p1) = (word(w, k), word(x0, k), word(x1, k));
        let (ce, co) = (sxtb16(c), sxtb16(c.rotate_right(8)));
        a0 = smlad(a0, sxtb16(p0), ce);
        a0 = smlad(a0, sxtb16(p0.rotate_right(8)), co);
        a1 = smlad(a1, sxtb16(p1), ce);
        a1 = smlad(a1, sxtb16(p1.rotate_right(8)), co);
    }
    for k in 8 * groups..n {
        let c = i32::from(w[k]);
        a0 = a0.wrapping_add(i32::from(x0[k]) * c);
        a1 = a1.wrapping_add(i32::from(x1[k]) * c);
    }
    [a0, a1]
}

/// Output row `oy` of a layer [`one_channel_direct`] accepts, straight from the int8 input
/// rows (no tile, no buffer): two pixels at a time, each of the `k` kernel rows one
/// [`dot_i8_1x2`] over the `k * in_c` contiguous input values it reads and the matching
/// contiguous weights. The input zero point is folded into the bias: without padding every
/// pixel reads every tap, so `sum (x - zp) w = sum x w - zp sum w` (modulo 2^32, as the
/// reference's wrapping accumulation), bit-identical. Not inlined, so that it leaves the
/// register allocation of the tile path it branches off from as it was.
#[inline(never)]
#[cfg_attr(feature = "itcm", link_section = ".itcm.conv_row_1ch")]
pub(super) fn conv_row_1ch(p: &ConvParams<'_>, input: &Rows<'_>, oy: usize, row: &mut [i8]) {
    let g = p.geometry;
    let (k, s, ic, ow) = (g.spec.k, g.spec.stride, g.input.c, g.output.w);
    let run = k * ic;
    let data = input.data();
    let weights = &p.weights[..k * run];
    let wsum = weights
        .iter()
        .fold(0i32, |a, &w| a.wrapping_add(i32::from(w)));
    let bias = p
        .bias
        .get(0)
        .wrapping_sub(p.input_zero_point.wrapping_mul(wsum));
    let rescale = p.rescale(0);
    let step = s * ic;
    let mut ox = 0;
    while ox + 1 < ow {
        let mut acc = [bias, bias];
        for (ky, w) in weights.chunks_exact(run).enumerate() {
            let o = input.start(oy * s + ky) + ox * step;
            let d = dot_i8_1x2(run, &data[o..], &data[o + step..], w);
            acc = [acc[0].wrapping_add(d[0]), acc[1].wrapping_add(d[1])];
        }
        row[ox] = p.output.requantize(acc[0], rescale);
        row[ox + 1] = p.output.requantize(acc[1], rescale);
        ox += 2;
    }
    if ox < ow {
        let mut acc = bias;
        for (ky, w) in weights.chunks_exact(run).enumerate() {
            let o = input.start(oy * s + ky) + ox * step;
            for (&x, &w) in data[o..o + run].iter().zip(w) {
                acc = acc.wrapping_add(i32::from(x) * i32::from(w));
            }
        }
        row[ox] = p.output.requantize(acc, rescale);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The one-channel int8 micro-kernel (the portable model of its assembly off DSP targets)
    /// equals plain wrapping dot products, every length and extreme values included.
    #[test]
    fn dot_i8_1x2_matches_plain_sums() {
        let mut rng = crate::rng::Rng::new(0x2545_f491);
        let mut next = || rng.i8();
        for n in 0..70 {
            for round in 0..4 {
                let gen = |next: &mut dyn FnMut() -> i8| -> std::vec::Vec<i8> {
                    (0..n)
                        .map(|i| match round {
                            0 => -128,
                            1 => [127, -128][i % 2],
                            _ => next(),
                        })
                        .collect()
                };
                let (x0, x1, w) = (gen(&mut next), gen(&mut next), gen(&mut next));
                let plain = |x: &[i8]| {
                    x.iter().zip(&w).fold(0i32, |a, (&x, &w)| {
                        a.wrapping_add(i32::from(x) * i32::from(w))
                    })
                };
                assert_eq!(
                    dot_i8_1x2(n, &x0, &x1, &w),
                    [plain(&x0), plain(&x1)],
                    "n {n}"
                );
            }
        }
    }

    /// `sxtb16` (and with the rotation, the odd bytes) against per-byte sign extension.
    #[cfg(not(eca_grasp_dsp))]
    #[test]
    fn sxtb16_extends_the_even_bytes() {
        for x in [
            0u32,
            0x8000_0080,
            0x7f7f_7f7f,
            0x80ff_7f01,
            0x1234_5678,
            u32::MAX,
        ] {
            let b = x.to_le_bytes().map(|b| b as i8 as i16 as u16 as u32);
            assert_eq!(sxtb16(x), b[0] | (b[2] << 16));
            assert_eq!(sxtb16(x.rotate_right(8)), b[1] | (b[3] << 16));
        }
    }
}
