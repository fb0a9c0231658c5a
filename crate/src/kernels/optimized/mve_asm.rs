//! The Helium (MVE) instructions of the `mve.rs` convolution kernel, as inline assembly:
//! the tail-predicated 2 x 2 dot-product loop, the weight sum and the four-lane
//! requantization. Compiled only for an Armv8.1-M core with MVE (`cfg(eca_grasp_mve)`, set by
//! `build.rs` for `-C target-cpu=cortex-m55` / `cortex-m85` or `+mve`).
//!
//! # Safety
//!
//! Eight `asm!` blocks (the vector addition's in [`add_raw`] and ECA's scaling in
//! [`eca_scale_raw`], `unsafe fn`s whose callers pass checked slices). The four loops read through raw pointers only within slices whose
//! lengths were checked (by slicing) just before; their loads are tail-predicated, so no lane
//! past the `n` values is read (or, for the copy, written). The requantization reads the 64-byte [`LaneParams`] and writes
//! 4 bytes into a local array. None touches the stack; all clobber the vector registers
//! they name and the flags.
#![allow(unsafe_code)]

use super::mve::{LaneParams, Lanes, Stage};

/// The Helium implementation of [`Lanes`].
pub struct Mve;

impl Lanes for Mve {
    #[inline(always)]
    fn dot2x2(acc: &mut [i32; 4], n: usize, x0: &[i8], x1: &[i8], w0: &[i8], w1: &[i8]) {
        if n == 0 {
            return;
        }
        let (x0, x1, w0, w1) = (&x0[..n], &x1[..n], &w0[..n], &w1[..n]);
        let [mut a0, mut a1, mut a2, mut a3] = *acc;
        // SAFETY: DLSTP.8 sets up `ceil(n / 16)` iterations whose last one is predicated to
        // the remaining `n mod 16` lanes, so each of the four post-incrementing VLDRB.8s reads
        // exactly the `n` bytes of its slice (checked above). VMLADAVA needs even registers
        // for its accumulators (r0, r2, r4, r8 here). No stack, no writes to memory.
        unsafe {
            core::arch::asm!(
                "dlstp.8 lr, {n}",
                "2:",
                "vldrb.8 q0, [{x0}], #16",
                "vldrb.8 q1, [{x1}], #16",
                "vldrb.8 q2, [{w0}], #16",
                "vldrb.8 q3, [{w1}], #16",
                "vmladava.s8 r0, q0, q2",
                "vmladava.s8 r2, q0, q3",
                "vmladava.s8 r4, q1, q2",
                "vmladava.s8 r8, q1, q3",
                "letp lr, 2b",
                n = in(reg) n,
                x0 = inout(reg) x0.as_ptr() => _,
                x1 = inout(reg) x1.as_ptr() => _,
                w0 = inout(reg) w0.as_ptr() => _,
                w1 = inout(reg) w1.as_ptr() => _,
                inout("r0") a0,
                inout("r2") a1,
                inout("r4") a2,
                inout("r8") a3,
                out("lr") _,
                out("q0") _,
                out("q1") _,
                out("q2") _,
                out("q3") _,
                options(readonly, nostack),
            );
        }
        *acc = [a0, a1, a2, a3];
    }

    #[inline(always)]
    fn dot2x2_rows(
        acc: &mut [i32; 4],
        rows: usize,
        n: usize,
        x0: &[i8],
        x1: &[i8],
        xs: usize,
        w0: &[i8],
        w1: &[i8],
        ws: usize,
    ) {
        if rows == 0 || n == 0 {
            return;
        }
        // Bounds: row j reads `n` values from `j * stride` on; the last one ends here.
        let (xl, wl) = ((rows - 1) * xs + n, (rows - 1) * ws + n);
        let (x0, x1, w0, w1) = (&x0[..xl], &x1[..xl], &w0[..wl], &w1[..wl]);
        // After a row's loop the pointers have advanced by 16 per iteration, the last one
        // included: the adjustments bring them to the next row.
        let stepped = n.div_ceil(16) * 16;
        let mut block: [i32; 4] = [
            n as i32,
            xs as i32 - stepped as i32,
            ws as i32 - stepped as i32,
            rows as i32,
        ];
        let [mut a0, mut a1, mut a2, mut a3] = *acc;
        // SAFETY: for each of the `rows` rows, DLSTP.8 runs `ceil(n / 16)` iterations whose
        // last one is predicated to the remaining lanes, so each VLDRB.8 reads the `n` bytes
        // from the row's start (`j * xs` or `j * ws` into its slice), all within the lengths
        // checked above; between rows the pointers move to the next row's start. The only
        // write is the row count in `block` (a local). VMLADAVA needs even accumulators.
        unsafe {
            core::arch::asm!(
                "2:",
                "ldr {t}, [{pp}]",
                "dlstp.8 lr, {t}",
                "3:",
                "vldrb.8 q0, [{x0}], #16",
                "vldrb.8 q1, [{x1}], #16",
                "vldrb.8 q2, [{w0}], #16",
                "vldrb.8 q3, [{w1}], #16",
                "vmladava.s8 r0, q0, q2",
                "vmladava.s8 r2, q0, q3",
                "vmladava.s8 r4, q1, q2",
                "vmladava.s8 r8, q1, q3",
                "letp lr, 3b",
                "ldr {t}, [{pp}, #4]",
                "add {x0}, {t}",
                "add {x1}, {t}",
                "ldr {t}, [{pp}, #8]",
                "add {w0}, {t}",
                "add {w1}, {t}",
                "ldr {t}, [{pp}, #12]",
                "subs {t}, #1",
                "str {t}, [{pp}, #12]",
                "bne 2b",
                pp = in(reg) block.as_mut_ptr(),
                t = out(reg) _,
                x0 = inout(reg) x0.as_ptr() => _,
                x1 = inout(reg) x1.as_ptr() => _,
                w0 = inout(reg) w0.as_ptr() => _,
                w1 = inout(reg) w1.as_ptr() => _,
                inout("r0") a0,
                inout("r2") a1,
                inout("r4") a2,
                inout("r8") a3,
                out("lr") _,
                out("q0") _,
                out("q1") _,
                out("q2") _,
                out("q3") _,
                options(nostack),
            );
        }
        let _ = &mut block;
        *acc = [a0, a1, a2, a3];
    }

    #[inline(always)]
    fn sum(w: &[i8]) -> i32 {
        if w.is_empty() {
            return 0;
        }
        let mut s = 0i32;
        // SAFETY: as in `dot2x2`: the predicated loop reads exactly the `w.len()` bytes of `w`.
        unsafe {
            core::arch::asm!(
                "dlstp.8 lr, {n}",
                "2:",
                "vldrb.8 q0, [{w}], #16",
                "vaddva.s8 r0, q0",
                "letp lr, 2b",
                n = in(reg) w.len(),
                w = inout(reg) w.as_ptr() => _,
                inout("r0") s,
                out("lr") _,
                out("q0") _,
                options(readonly, nostack),
            );
        }
        s
    }

    #[inline(always)]
    fn copy(dst: &mut [i8], src: &[i8]) {
        let n = dst.len();
        if n == 0 {
            return;
        }
        let src = &src[..n];
        // SAFETY: the predicated loop reads exactly the `n` bytes of `src` and writes exactly
        // the `n` bytes of `dst` (distinct borrows, so they do not overlap).
        unsafe {
            core::arch::asm!(
                "dlstp.8 lr, {n}",
                "2:",
                "vldrb.u8 q0, [{s}], #16",
                "vstrb.8 q0, [{d}], #16",
                "letp lr, 2b",
                n = in(reg) n,
                s = inout(reg) src.as_ptr() => _,
                d = inout(reg) dst.as_mut_ptr() => _,
                out("lr") _,
                out("q0") _,
                options(nostack),
            );
        }
    }

    #[inline(always)]
    fn requantize(acc: [i32; 4], p: &LaneParams, s: Stage) -> [i8; 4] {
        let mut out = [0i8; 4];
        // SAFETY: reads the four 16-byte vectors of `p` (16-aligned by its type) and writes the
        // four bytes of `out`; registers only otherwise.
        unsafe {
            core::arch::asm!(
                "vmov q0[2], q0[0], {a0}, {a2}",
                "vmov q0[3], q0[1], {a1}, {a3}",
                "vldrw.u32 q1, [{p}]",
                "vadd.i32 q0, q0, q1",
                "vldrw.u32 q1, [{p}, #16]",
                "vshl.s32 q0, q0, q1",
                "vldrw.u32 q1, [{p}, #32]",
                "vqrdmulh.s32 q0, q0, q1",
                "vldrw.u32 q1, [{p}, #48]",
                "vand q2, q0, q1",
                "vshr.s32 q2, q2, #31",
                "vqadd.s32 q0, q0, q2",
                "vrshl.s32 q0, q0, q1",
                "vdup.32 q1, {zp}",
                "vqadd.s32 q0, q0, q1",
                "vdup.32 q1, {min}",
                "vmax.s32 q0, q0, q1",
                "vdup.32 q1, {max}",
                "vmin.s32 q0, q0, q1",
                "vstrb.32 q0, [r1]",
                a0 = in(reg) acc[0],
                a1 = in(reg) acc[1],
                a2 = in(reg) acc[2],
                a3 = in(reg) acc[3],
                p = in(reg) p as *const LaneParams,
                zp = in(reg) s.zero_point,
                min = in(reg) s.min,
                max = in(reg) s.max,
                in("r1") out.as_mut_ptr(),
                out("q0") _,
                out("q1") _,
                out("q2") _,
                options(nostack),
            );
        }
        out
    }
}

/// `out[i] = stage(requantize(ta[a[i] as u8] + tb[b[i] as u8]))` for `n` elements, 4 per
/// iteration: two widening byte loads, two gathers from the 256-entry term tables, the
/// requantization of [`super::mve::requantize_model`] (bias 0) and a narrowing store.
///
/// # Safety
///
/// `a`, `b` and `out` must be valid for `n` bytes (reads, reads, writes); `out` may equal `a`
/// or `b` (each element is read before it is written) but must not overlap them otherwise.
#[allow(clippy::too_many_arguments)]
unsafe fn add_raw(
    ta: &[i32; 256],
    tb: &[i32; 256],
    a: *const i8,
    b: *const i8,
    out: *mut i8,
    n: usize,
    p: &LaneParams,
    s: Stage,
) {
    if n == 0 {
        return;
    }
    // SAFETY: the caller guarantees the three buffers of `n` bytes; DLSTP.32 predicates the
    // last iteration to the remaining `n mod 4` lanes, so no byte past `n` is read or
    // written. The gathers index the 256-entry tables with zero-extended bytes (0..=255).
    // `p`'s left shift, multiplier and right shift vectors are read before the loop.
    unsafe {
        core::arch::asm!(
            "vldrw.u32 q4, [r5, #16]",
            "vldrw.u32 q5, [r5, #32]",
            "vldrw.u32 q6, [r5, #48]",
            "vdup.32 q7, {zp}",
            "dlstp.32 lr, {n}",
            "2:",
            "vldrb.u32 q0, [r0], #4",
            "vldrb.u32 q1, [r1], #4",
            "vldrw.u32 q2, [r3, q0, uxtw #2]",
            "vldrw.u32 q3, [r4, q1, uxtw #2]",
            "vadd.i32 q2, q2, q3",
            "vshl.s32 q2, q2, q4",
            "vqrdmulh.s32 q2, q2, q5",
            "vand q1, q2, q6",
            "vshr.s32 q1, q1, #31",
            "vqadd.s32 q2, q2, q1",
            "vrshl.s32 q2, q2, q6",
            "vqadd.s32 q2, q2, q7",
            "vdup.32 q1, {min}",
            "vmax.s32 q2, q2, q1",
            "vdup.32 q1, {max}",
            "vmin.s32 q2, q2, q1",
            "vstrb.32 q2, [r2], #4",
            "letp lr, 2b",
            zp = in(reg) s.zero_point,
            min = in(reg) s.min,
            max = in(reg) s.max,
            n = in(reg) n,
            // The widening loads and stores and the gathers take low base registers.
            inout("r0") a => _,
            inout("r1") b => _,
            inout("r2") out => _,
            in("r3") ta.as_ptr(),
            in("r4") tb.as_ptr(),
            in("r5") p as *const LaneParams,
            out("lr") _,
            out("q0") _, out("q1") _, out("q2") _, out("q3") _,
            out("q4") _, out("q5") _, out("q6") _, out("q7") _,
            options(nostack),
        );
    }
}

/// The lane parameters of one rescale for every lane (bias 0).
fn broadcast(r: crate::quant::Rescale) -> LaneParams {
    LaneParams {
        bias: [0; 4],
        left: [r.shift.max(0); 4],
        multiplier: [r.multiplier; 4],
        right: [r.shift.min(0); 4],
    }
}

impl Mve {
    /// [`add`] (for the on-device checks).
    pub fn add_elements(
        p: &crate::kernels::AddParams,
        ta: &[i32; 256],
        tb: &[i32; 256],
        a: &[i8],
        b: &[i8],
        out: &mut [i8],
    ) {
        add(p, ta, tb, a, b, out);
    }

    /// [`add_in_place`] (for the on-device checks).
    pub fn add_elements_in_place(
        p: &crate::kernels::AddParams,
        ta: &[i32; 256],
        tb: &[i32; 256],
        a: &mut [i8],
        b: &[i8],
    ) {
        add_in_place(p, ta, tb, a, b);
    }
}

/// `out = finish(ta[a], tb[b])` element-wise with Helium (the lengths are checked).
pub fn add(
    p: &crate::kernels::AddParams,
    ta: &[i32; 256],
    tb: &[i32; 256],
    a: &[i8],
    b: &[i8],
    out: &mut [i8],
) {
    let n = out.len().min(a.len()).min(b.len());
    let stage = Stage {
        zero_point: p.output.zero_point,
        min: p.output.min,
        max: p.output.max,
    };
    // SAFETY: the three slices hold at least `n` bytes, and `out` is a distinct `&mut`.
    unsafe {
        add_raw(
            ta,
            tb,
            a.as_ptr(),
            b.as_ptr(),
            out.as_mut_ptr(),
            n,
            &broadcast(p.rescale),
            stage,
        )
    }
}

/// `a = finish(ta[a], tb[b])` in place with Helium.
pub fn add_in_place(
    p: &crate::kernels::AddParams,
    ta: &[i32; 256],
    tb: &[i32; 256],
    a: &mut [i8],
    b: &[i8],
) {
    let n = a.len().min(b.len());
    let stage = Stage {
        zero_point: p.output.zero_point,
        min: p.output.min,
        max: p.output.max,
    };
    let ptr = a.as_mut_ptr();
    // SAFETY: `a` (read and written at the same index, read first) and `b` hold `n` bytes
    // and do not overlap (`a` is a `&mut`).
    unsafe {
        add_raw(
            ta,
            tb,
            ptr,
            b.as_ptr(),
            ptr,
            n,
            &broadcast(p.rescale),
            stage,
        )
    }
}

/// ECA's step 4 over `pixels` HWC pixels of `c` channels with Helium, 4 channels per
/// iteration: `clamp(ozp + apply((q - izp) * gate[c]))` (wrapping product, then the
/// requantization of [`super::mve::requantize_model`] with bias 0).
///
/// # Safety
///
/// `gates` must be valid for `c` reads, `src` and `dst` for `pixels * c` bytes (`dst` may
/// equal `src`: each element is read before it is written, else they must not overlap).
#[allow(clippy::too_many_arguments)]
unsafe fn eca_scale_raw(
    gates: &[i32],
    src: *const i8,
    dst: *mut i8,
    pixels: usize,
    p: &LaneParams,
    input_zero_point: i32,
    output_zero_point: i32,
) {
    let c = gates.len();
    if c == 0 || pixels == 0 {
        return;
    }
    // SAFETY: per pixel, DLSTP.32 runs `ceil(c / 4)` iterations, the last predicated to the
    // remaining channels, so each pixel reads `c` gates from the start of `gates` and `c`
    // bytes of `src`, and writes `c` bytes of `dst`, the pointers moving on by exactly `c`
    // bytes per pixel (`src` / `dst` post-increment by 4 per iteration: the predicated last
    // iteration's excess is taken back). The caller guarantees the lengths.
    unsafe {
        core::arch::asm!(
            "vldrw.u32 q4, [r5, #16]",
            "vldrw.u32 q5, [r5, #32]",
            "vldrw.u32 q6, [r5, #48]",
            "vdup.32 q7, {ozp}",
            "2:",
            "mov r2, {g}",
            "dlstp.32 lr, {c}",
            "3:",
            "vldrb.s32 q0, [r0], #4",
            "vdup.32 q1, {izp}",
            "vsub.i32 q0, q0, q1",
            "vldrw.u32 q1, [r2], #16",
            "vmul.i32 q0, q0, q1",
            "vshl.s32 q0, q0, q4",
            "vqrdmulh.s32 q0, q0, q5",
            "vand q1, q0, q6",
            "vshr.s32 q1, q1, #31",
            "vqadd.s32 q0, q0, q1",
            "vrshl.s32 q0, q0, q6",
            "vqadd.s32 q0, q0, q7",
            "vmov.i32 q1, #127",
            "vmin.s32 q0, q0, q1",
            "vmvn.i32 q1, #127",
            "vmax.s32 q0, q0, q1",
            "vstrb.32 q0, [r1], #4",
            "letp lr, 3b",
            "add r0, {back}",
            "add r1, {back}",
            "subs {px}, #1",
            "bne 2b",
            g = in(reg) gates.as_ptr(),
            c = in(reg) c,
            back = in(reg) c as i32 - (c.div_ceil(4) * 4) as i32,
            izp = in(reg) input_zero_point,
            ozp = in(reg) output_zero_point,
            px = inout(reg) pixels => _,
            inout("r0") src => _,
            inout("r1") dst => _,
            out("r2") _,
            in("r5") p as *const LaneParams,
            out("lr") _,
            out("q0") _, out("q1") _,
            out("q4") _, out("q5") _, out("q6") _, out("q7") _,
            options(nostack),
        );
    }
}

/// ECA's step 4 (`out[px][c] = p.scale(input[px][c], gates[c])`) with Helium; the lengths
/// are those of whole pixels of `gates.len()` channels.
pub fn eca_scale(p: &crate::kernels::EcaParams<'_>, gates: &[i32], input: &[i8], out: &mut [i8]) {
    let c = gates.len().max(1);
    let pixels = input.len().min(out.len()) / c;
    let s = &p.scalars;
    // SAFETY: `gates` has `c` entries and both slices hold `pixels * c` bytes; `out` is a
    // distinct `&mut`.
    unsafe {
        eca_scale_raw(
            gates,
            input.as_ptr(),
            out.as_mut_ptr(),
            pixels,
            &broadcast(s.output),
            s.input_zero_point,
            s.output_zero_point,
        )
    }
}

/// [`eca_scale`] in place.
pub fn eca_scale_in_place(p: &crate::kernels::EcaParams<'_>, gates: &[i32], data: &mut [i8]) {
    let c = gates.len().max(1);
    let pixels = data.len() / c;
    let s = &p.scalars;
    let ptr = data.as_mut_ptr();
    // SAFETY: `data` holds `pixels * c` bytes, each read before it is written.
    unsafe {
        eca_scale_raw(
            gates,
            ptr,
            ptr,
            pixels,
            &broadcast(s.output),
            s.input_zero_point,
            s.output_zero_point,
        )
    }
}

/// ECA's channel sums of 16 channels `c0..c0 + 16` over the `pixels` HWC pixels of `c`
/// channels in `input` (wrapping int32, as the scalar kernel): four vector accumulators.
/// `None` when the block does not have 16 channels inside the pixel or `input` is short.
pub fn eca_sums16(input: &[i8], c: usize, c0: usize, pixels: usize) -> Option<[i32; 16]> {
    if c0 + 16 > c || pixels == 0 || input.len() < pixels * c {
        return None;
    }
    let mut sums = [0i32; 16];
    let base = input[c0..].as_ptr();
    // SAFETY: per pixel the four VLDRB.S32 read bytes `c0..c0 + 16` of the pixel (`c0 + 16 <=
    // c`), and the pointer moves on by `c`, `pixels` times, inside `input` (checked above).
    // The four VSTRW write the 64 bytes of `sums`.
    unsafe {
        core::arch::asm!(
            "vmov.i32 q4, #0",
            "vmov.i32 q5, #0",
            "vmov.i32 q6, #0",
            "vmov.i32 q7, #0",
            "2:",
            "vldrb.s32 q0, [r0]",
            "vadd.i32 q4, q4, q0",
            "vldrb.s32 q0, [r0, #4]",
            "vadd.i32 q5, q5, q0",
            "vldrb.s32 q0, [r0, #8]",
            "vadd.i32 q6, q6, q0",
            "vldrb.s32 q0, [r0, #12]",
            "vadd.i32 q7, q7, q0",
            "add r0, {c}",
            "subs {px}, #1",
            "bne 2b",
            "vstrw.32 q4, [{s}]",
            "vstrw.32 q5, [{s}, #16]",
            "vstrw.32 q6, [{s}, #32]",
            "vstrw.32 q7, [{s}, #48]",
            c = in(reg) c,
            px = inout(reg) pixels => _,
            s = in(reg) sums.as_mut_ptr(),
            inout("r0") base => _,
            out("q0") _,
            out("q4") _, out("q5") _, out("q6") _, out("q7") _,
            options(nostack),
        );
    }
    Some(sums)
}

/// `[[dot(x0, w0), dot(x1, w0)], [dot(x0, w1), dot(x1, w1)]]` over runs of `n` int16 values
/// (two pixels, two channels; wrapping int32 sums, exact for the at most 256 values a caller
/// of the 16x8 convolution passes): the int16 form of [`Mve::dot2x2`], eight lanes a load,
/// for `wide_dsp`'s int16-input convolutions.
#[inline(always)]
pub fn dot2x2_s16(n: usize, x0: &[i16], x1: &[i16], w0: &[i16], w1: &[i16]) -> [[i32; 2]; 2] {
    if n == 0 {
        return [[0; 2]; 2];
    }
    let (x0, x1, w0, w1) = (&x0[..n], &x1[..n], &w0[..n], &w1[..n]);
    let (mut a00, mut a01, mut a10, mut a11) = (0i32, 0i32, 0i32, 0i32);
    // SAFETY: DLSTP.16 sets up `ceil(n / 8)` iterations whose last one is predicated to the
    // remaining `n mod 8` lanes, so each of the four post-incrementing VLDRH.16s reads exactly
    // the `n` int16 values of its slice (checked above; VLDRH needs 2-aligned addresses, which
    // `&[i16]` are). VMLADAVA needs even registers for its accumulators (r0, r2, r4, r8). No
    // stack, no writes to memory.
    unsafe {
        core::arch::asm!(
            "dlstp.16 lr, {n}",
            "2:",
            "vldrh.16 q0, [{x0}], #16",
            "vldrh.16 q1, [{x1}], #16",
            "vldrh.16 q2, [{w0}], #16",
            "vldrh.16 q3, [{w1}], #16",
            "vmladava.s16 r0, q0, q2",
            "vmladava.s16 r2, q1, q2",
            "vmladava.s16 r4, q0, q3",
            "vmladava.s16 r8, q1, q3",
            "letp lr, 2b",
            n = in(reg) n,
            x0 = inout(reg) x0.as_ptr() => _,
            x1 = inout(reg) x1.as_ptr() => _,
            w0 = inout(reg) w0.as_ptr() => _,
            w1 = inout(reg) w1.as_ptr() => _,
            inout("r0") a00,
            inout("r2") a01,
            inout("r4") a10,
            inout("r8") a11,
            out("lr") _,
            out("q0") _,
            out("q1") _,
            out("q2") _,
            out("q3") _,
            options(readonly, nostack),
        );
    }
    [[a00, a01], [a10, a11]]
}
