//! The Helium (M-profile Vector Extension, Cortex-M55 / M85) convolution row kernel: int8
//! operands straight from the input rows, 16 MACs per `VMLADAVA.S8`, and the requantization
//! four lanes at a time.
//!
//! # Scheme
//!
//! For output row `oy`, the `J_y` input rows it reads (in tap order; a row outside the image
//! is all zero point) are copied into a *strip*, each padded left and right with the input
//! zero point to cover every column the row's pixels read. A padded value is then the real 0,
//! so with `sum_w` the sum of the taps used,
//!
//! `acc = bias + sum (x - zp) * w = (bias - zp * sum_w) + sum x * w`
//!
//! over all taps, padding included: every output pixel is `J_y` dot products, one per strip
//! row, of a contiguous int8 run of the strip (the `J_x` adjacent columns the pixel reads:
//! `J_x * in_c` values) with a contiguous int8 run of weights. For a convolution those are the
//! weights of tap row `ky` as stored (OHWI: `k * in_c` values, the rows one after another);
//! for a transposed one (stride phases, as in `conv.rs`) the taps of the pixel's row and phase
//! are first copied in input order into a small buffer per pair of output channels. The
//! assembly runs all `J_y` rows of a pixel pair in one block.
//!
//! The micro-kernel computes 2 output pixels (of the same phase) x 2 output channels: per 16
//! int8 values, 4 vector loads and 4 `VMLADAVA.S8` (64 MACs), in a tail-predicated loop
//! (`DLSTP.8` / `LETP`), so a run of any length needs no scalar tail. An odd pixel or channel
//! is computed as a pair with itself (its duplicate lanes write the same bytes).
//!
//! The four accumulators of a block are requantized together: lanes `[p0 c0, p0 c1, p1 c0,
//! p1 c1]` with per-lane bias, shifts and multipliers laid out once per row. `VQRDMULH` is
//! exactly gemmlowp's `SaturatingRoundingDoublingHighMul`, and `VRSHL` by `-e` after adding
//! `-1` to negative values (saturating) is exactly its `RoundingDivideByPOT` (round half away
//! from zero); [`requantize_model`] writes the lane arithmetic out in portable Rust, and the
//! host tests prove it equal to [`crate::quant`] on edge and random values.
//!
//! The driver here is safe, portable code, generic over [`Lanes`]: on the device the
//! assembly of `mve_asm.rs`, on the host [`Model`], a lane-by-lane Rust model of the same
//! instructions (16-lane predicated chunks included), so that the tiling, pairing, padding and
//! tails are tested against the reference kernels on the host.

use core::ops::Range;

use super::phase::Axis;
use crate::kernels::{ConvParams, Rows, WeightLayout};

/// Bytes of the strip (`J_y` padded input rows) the kernel keeps on the stack.
pub const STRIP_CAPACITY: usize = 48 * 1024;
/// int8 weights per output channel of the taps of one row and phase of a transposed
/// convolution, reordered into the strip's order (two channels are kept).
pub const PHASE_WEIGHTS_CAPACITY: usize = 4096;

/// The per-block lane parameters: lanes `[p0 c0, p0 c1, p1 c0, p1 c1]`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[repr(C, align(16))]
pub struct LaneParams {
    /// `bias - zp_in * sum_w` per lane.
    pub bias: [i32; 4],
    /// Left shift (`max(shift, 0)`).
    pub left: [i32; 4],
    /// Q31 multiplier.
    pub multiplier: [i32; 4],
    /// Minus the right shift (`min(shift, 0)`), as `VRSHL` takes it.
    pub right: [i32; 4],
}

/// The output stage broadcast to every lane.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Stage {
    /// Output zero point.
    pub zero_point: i32,
    /// Lower clamp.
    pub min: i32,
    /// Upper clamp.
    pub max: i32,
}

/// The vector operations the driver needs: the assembly on a Helium core, a Rust model
/// elsewhere.
pub trait Lanes {
    /// `acc += [x0 . w0, x0 . w1, x1 . w0, x1 . w1]` (wrapping; the lane order of
    /// [`LaneParams`]: pixel-major) over the first `n` values of each run (all at least `n`
    /// long).
    fn dot2x2(acc: &mut [i32; 4], n: usize, x0: &[i8], x1: &[i8], w0: &[i8], w1: &[i8]);
    /// [`Lanes::dot2x2`] summed over `rows` runs of `n` values: run `j` of the pixels at
    /// `x0[j * xs..]`, `x1[j * xs..]`, of the channels at `w0[j * ws..]`, `w1[j * ws..]` (the
    /// slices hold at least `(rows - 1) * stride + n` values).
    #[allow(clippy::too_many_arguments)]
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
        for j in 0..rows {
            Self::dot2x2(
                acc,
                n,
                &x0[j * xs..],
                &x1[j * xs..],
                &w0[j * ws..],
                &w1[j * ws..],
            );
        }
    }
    /// The wrapping sum of `w`.
    fn sum(w: &[i8]) -> i32;
    /// `dst.copy_from_slice(src)` (equal lengths; a vector loop on the device, where the
    /// library `memcpy` copies bytes one at a time for unaligned buffers).
    fn copy(dst: &mut [i8], src: &[i8]);
    /// The four lanes `acc` requantized with `p` and `s`.
    fn requantize(acc: [i32; 4], p: &LaneParams, s: Stage) -> [i8; 4];
}

/// The portable model of the Helium lanes.
pub struct Model;

/// `VQRDMULH.S32` on one lane: `sat((2 a b + 2^31) >> 32)`, computed as
/// `(a b + 2^30) >> 31` (the same value; no overflow in i64).
pub const fn vqrdmulh(a: i32, b: i32) -> i32 {
    let r = ((a as i64) * (b as i64) + (1i64 << 30)) >> 31;
    if r > i32::MAX as i64 {
        i32::MAX
    } else {
        r as i32
    }
}

/// `VRSHL.S32` on one lane by a non-positive `shift`: `(x + 2^(e-1)) >> e` with `e = -shift`
/// (exact, no overflow), `x` for 0.
pub const fn vrshl_right(x: i32, shift: i32) -> i32 {
    if shift >= 0 {
        return x;
    }
    let e = -shift as u32;
    ((x as i64 + (1i64 << (e - 1))) >> e) as i32
}

/// The lane arithmetic of the Helium requantization, in the instructions' order: `VADD` the
/// bias, `VSHL` left (wrapping), `VQRDMULH`, the fix-up `VAND` / `VSHR #31` / `VQADD` (minus 1
/// for negative values when shifting right), `VRSHL` right, `VQADD` the zero point, `VMAX` /
/// `VMIN` the clamp.
pub const fn requantize_model(
    acc: i32,
    bias: i32,
    left: i32,
    multiplier: i32,
    right: i32,
    s: Stage,
) -> i8 {
    let x = acc.wrapping_add(bias).wrapping_shl(left as u32);
    let x = vqrdmulh(x, multiplier);
    let fix = (x & right) >> 31;
    let x = vrshl_right(x.saturating_add(fix), right);
    let v = x.saturating_add(s.zero_point);
    let v = if v < s.min { s.min } else { v };
    let v = if v > s.max { s.max } else { v };
    v as i8
}

impl Lanes for Model {
    fn dot2x2(acc: &mut [i32; 4], n: usize, x0: &[i8], x1: &[i8], w0: &[i8], w1: &[i8]) {
        // As DLSTP.8 / LETP run it: chunks of 16 lanes, the last one predicated.
        let mut k = 0;
        while k < n {
            let lanes = (n - k).min(16);
            for i in k..k + lanes {
                let (a, b) = (i32::from(x0[i]), i32::from(x1[i]));
                let (c, d) = (i32::from(w0[i]), i32::from(w1[i]));
                acc[0] = acc[0].wrapping_add(a * c);
                acc[1] = acc[1].wrapping_add(a * d);
                acc[2] = acc[2].wrapping_add(b * c);
                acc[3] = acc[3].wrapping_add(b * d);
            }
            k += lanes;
        }
    }

    fn sum(w: &[i8]) -> i32 {
        w.iter().fold(0i32, |s, &v| s.wrapping_add(i32::from(v)))
    }

    fn copy(dst: &mut [i8], src: &[i8]) {
        dst.copy_from_slice(src);
    }

    fn requantize(acc: [i32; 4], p: &LaneParams, s: Stage) -> [i8; 4] {
        core::array::from_fn(|i| {
            requantize_model(acc[i], p.bias[i], p.left[i], p.multiplier[i], p.right[i], s)
        })
    }
}

/// What output row `oy` reads: its `J_y` input rows (first input row `y0`, tap order) and the
/// strip's columns `lo..hi`.
#[derive(Clone, Copy, Debug)]
struct RowPlan {
    y_phase: usize,
    y0: isize,
    taps_y: usize,
    lo: isize,
    cols: usize,
}

fn row_plan(p: &ConvParams<'_>, oy: usize, px: Range<usize>) -> RowPlan {
    let (ay, ax) = axes(p);
    let ry = ay.reach(oy);
    let mut lo = isize::MAX;
    let mut hi = isize::MIN;
    // `reach(ox + s)` is `reach(ox)` one input column on (the same phase, the same taps), so
    // the first column pixels `px` read is read by one of their first `s` (of those with
    // taps) and the last one by one of their last `s`: O(s) per row, not O(width).
    let (a, b, s) = (px.start, px.end, ax.phases());
    let head = a..b.min(a + s);
    for ox in head.clone().chain(b.saturating_sub(s).max(head.end)..b) {
        let r = ax.reach(ox);
        if r.taps > 0 {
            lo = lo.min(r.start);
            hi = hi.max(r.start + r.taps as isize);
        }
    }
    let cols = if hi > lo { (hi - lo) as usize } else { 0 };
    RowPlan {
        y_phase: ry.phase,
        y0: ry.start,
        taps_y: ry.taps,
        lo: if cols > 0 { lo } else { 0 },
        cols,
    }
}

fn axes(p: &ConvParams<'_>) -> (Axis, Axis) {
    let s = p.geometry.spec;
    (
        Axis::new(s.k, s.stride, s.pad, s.transposed),
        Axis::new(s.k, s.stride, s.pad, s.transposed),
    )
}

/// Whether [`conv_row`] can run layer `p`: a dense one (the strips hold consecutive columns
/// and rows, so a dilated convolution is declined and runs the int16 tiles) whose strip and
/// phase weights fit the stack buffers.
pub fn fits(p: &ConvParams<'_>) -> bool {
    let g = p.geometry;
    if g.spec.dilation != 1 {
        return false;
    }
    phase_weights_fit(p) && strip_pixels(p).0 > 0
}

/// Whether a transposed convolution's phase weights fit their buffer (true otherwise).
fn phase_weights_fit(p: &ConvParams<'_>) -> bool {
    let g = p.geometry;
    let (ay, ax) = axes(p);
    !g.spec.transposed || ay.max_taps() * ax.max_taps() * g.input.c <= PHASE_WEIGHTS_CAPACITY
}

/// Bytes of the strip of layer `p` for output pixels `px` of a row (`cols * J_y * in_c`).
fn strip_len(p: &ConvParams<'_>, px: Range<usize>) -> usize {
    let (ay, _) = axes(p);
    row_plan(p, 0, px).cols * ay.max_taps() * p.geometry.input.c
}

/// Whether the pixels of a row of `p` read consecutive input columns in order, so that a
/// run of them can have a strip of its own (a *column strip*): a convolution, or a stride-1
/// transposed one packed as columns (the convolution with flipped taps it equals). A strided
/// transposed convolution's phases interleave, so its strip is the whole row's.
fn splits_columns(p: &ConvParams<'_>) -> bool {
    let s = p.geometry.spec;
    !s.transposed || (p.layout == WeightLayout::Columns && s.stride == 1)
}

/// Output pixels per strip: the whole row where its strip fits [`STRIP_CAPACITY`]; else,
/// where [`splits_columns`], the most consecutive pixels whose strip fits (the row is then
/// computed in column strips: ECA-GraspNet's 9 x 9 layer at C = 32, 224 x 224, reads 66,816
/// bytes a row); 0 where not one pixel's fits. With the bytes of such a strip.
fn strip_pixels(p: &ConvParams<'_>) -> (usize, usize) {
    let ow = p.geometry.output.w;
    let whole = strip_len(p, 0..ow);
    if whole <= STRIP_CAPACITY {
        return (ow, whole);
    }
    if !splits_columns(p) {
        return (0, 0);
    }
    // The strip grows with the pixels it holds: the largest count that fits.
    let (mut lo, mut hi) = (0, ow);
    while lo < hi {
        let mid = (lo + hi).div_ceil(2);
        if strip_len(p, 0..mid) <= STRIP_CAPACITY {
            lo = mid;
        } else {
            hi = mid - 1;
        }
    }
    (lo, strip_len(p, 0..lo))
}

/// The column strips of a row of `ow` pixels: consecutive pixel ranges of at most `n`
/// ([`strip_pixels`]; one range, the whole row, where its strip fits).
fn strips(ow: usize, n: usize) -> impl Iterator<Item = Range<usize>> {
    let n = n.max(1);
    (0..ow.div_ceil(n)).map(move |i| i * n..(i * n + n).min(ow))
}

/// Output row `oy` of the validated (transposed) convolution `p` from input rows `input`,
/// with the vector operations of `L`; `false` (nothing written) when the layer does not fit
/// the stack buffers ([`fits`]).
///
/// A row call keeps no state, so its strip is a fresh (zeroed) stack array: of the smallest of
/// a few sizes that holds the layer's strip, since zeroing the whole [`STRIP_CAPACITY`] for
/// every row cost 6 % of the 224 x 224 streamed network.
#[inline(never)]
pub fn conv_row<L: Lanes>(p: &ConvParams<'_>, input: &Rows<'_>, oy: usize, row: &mut [i8]) -> bool {
    if p.geometry.spec.dilation != 1 || !phase_weights_fit(p) {
        return false;
    }
    let (n, len) = strip_pixels(p);
    if n == 0 {
        return false;
    }
    match len {
        b if b <= 4 * 1024 => conv_row_sized::<L, { 4 * 1024 }>(p, input, oy, row, n),
        b if b <= 16 * 1024 => conv_row_sized::<L, { 16 * 1024 }>(p, input, oy, row, n),
        b if b <= 36 * 1024 => conv_row_sized::<L, { 36 * 1024 }>(p, input, oy, row, n),
        _ => conv_row_sized::<L, STRIP_CAPACITY>(p, input, oy, row, n),
    }
    true
}

/// [`conv_row`] with a strip of `N` bytes (at least [`strip_len`]); the transposed
/// convolutions of OHWI weights also get the phase-weight buffer.
#[inline(never)]
fn conv_row_sized<L: Lanes, const N: usize>(
    p: &ConvParams<'_>,
    input: &Rows<'_>,
    oy: usize,
    row: &mut [i8],
    n: usize,
) {
    let mut strip = [0i8; N];
    // Weights packed as columns: one dot product per pixel.
    if p.layout == WeightLayout::Columns {
        row_columns::<L>(p, p.weights, input, oy, row, &mut strip, n);
    } else if p.geometry.spec.transposed {
        let mut phase_w = [0i8; 2 * PHASE_WEIGHTS_CAPACITY];
        conv_row_with::<L>(p, input, oy, row, &mut strip, &mut phase_w, n);
    } else {
        conv_row_with::<L>(p, input, oy, row, &mut strip, &mut [], n);
    }
}

/// [`conv_row`] with caller-provided buffers (`strip` and `phase_w` at least as large as
/// [`fits`] requires), in column strips of `n` pixels ([`strip_pixels`]).
fn conv_row_with<L: Lanes>(
    p: &ConvParams<'_>,
    input: &Rows<'_>,
    oy: usize,
    row: &mut [i8],
    strip: &mut [i8],
    phase_w: &mut [i8],
    n: usize,
) {
    for px in strips(p.geometry.output.w, n) {
        strip_with::<L>(p, input, oy, row, strip, phase_w, px);
    }
}

/// Pixels `px` of output row `oy` (a column strip of [`strips`]; the whole row for a strided
/// transposed convolution) into `row`.
fn strip_with<L: Lanes>(
    p: &ConvParams<'_>,
    input: &Rows<'_>,
    oy: usize,
    row: &mut [i8],
    strip: &mut [i8],
    phase_w: &mut [i8],
    px: Range<usize>,
) {
    let g = p.geometry;
    let (k, ic, iw, ih) = (g.spec.k, g.input.c, g.input.w, g.input.h);
    let oc = g.output.c;
    let (ay, ax) = axes(p);
    let zp = p.input_zero_point as i8;
    let plan = row_plan(p, oy, px.clone());
    let stage = Stage {
        zero_point: p.output.zero_point,
        min: p.output.min,
        max: p.output.max,
    };
    // The strip: the J_y rows of the row's taps (`[j][col][in_c]`, `cols` columns from
    // `lo`), zero point outside the image. A pixel's J_x columns of strip row `j` are one
    // contiguous run of `J_x * in_c` values.
    let row_bytes = plan.cols * ic;
    let data = input.data();
    let left = ((-plan.lo).max(0) as usize).min(plan.cols);
    let first = plan.lo.max(0) as usize;
    let inside = iw.saturating_sub(first).min(plan.cols - left);
    for j in 0..plan.taps_y {
        let dst = &mut strip[j * row_bytes..(j + 1) * row_bytes];
        let iy = plan.y0 + j as isize;
        if iy < 0 || iy >= ih as isize {
            dst.fill(zp);
            continue;
        }
        let src = &data[input.start(iy as usize)..][..iw * ic];
        dst[..left * ic].fill(zp);
        L::copy(
            &mut dst[left * ic..(left + inside) * ic],
            &src[first * ic..(first + inside) * ic],
        );
        dst[(left + inside) * ic..].fill(zp);
    }

    for fx in 0..ax.phases() {
        let taps_x = ax.phase_taps(fx);
        let run = taps_x * ic;
        // The output pixels of this phase: fx, fx + s, ... (every pixel for a convolution).
        let (first_px, step) = if g.spec.transposed {
            (
                (fx + g.spec.stride - g.spec.pad % g.spec.stride) % g.spec.stride,
                g.spec.stride,
            )
        } else {
            (0, 1)
        };
        let mut ob = 0;
        while ob < oc {
            let pair = oc - ob >= 2;
            let chans = [ob, if pair { ob + 1 } else { ob }];
            // The weight rows of the two channels, `ws` apart: a convolution's as stored (OHWI:
            // tap row `ky` = strip row `j`, `k * in_c` values); a transposed convolution's taps
            // of this row and phase copied in the strip's order (`[j][tap_x][in_c]`).
            let mut sum_w = [0i32; 2];
            if g.spec.transposed {
                for (c, &o) in chans.iter().enumerate() {
                    let dst = &mut phase_w[c * PHASE_WEIGHTS_CAPACITY..][..plan.taps_y * run];
                    for j in 0..plan.taps_y {
                        let ky = ay.tap(plan.y_phase, plan.taps_y, j);
                        for jx in 0..taps_x {
                            let kx = ax.tap(fx, taps_x, jx);
                            let src = ((o * k + ky) * k + kx) * ic;
                            L::copy(
                                &mut dst[(j * taps_x + jx) * ic..][..ic],
                                &p.weights[src..src + ic],
                            );
                        }
                    }
                    sum_w[c] = L::sum(dst);
                }
            } else {
                for (c, &o) in chans.iter().enumerate() {
                    sum_w[c] = L::sum(&p.weights[o * k * k * ic..(o + 1) * k * k * ic]);
                }
            }
            let params = lane_params(p, chans, sum_w);
            let (w0, w1, ws): (&[i8], &[i8], usize) = if g.spec.transposed {
                let (a, b) = phase_w.split_at(PHASE_WEIGHTS_CAPACITY);
                let len = plan.taps_y * run;
                (&a[..len], &b[..len], run)
            } else {
                let kk = k * k * ic;
                (
                    &p.weights[chans[0] * kk..][..kk],
                    &p.weights[chans[1] * kk..][..kk],
                    k * ic,
                )
            };
            // (A strided transposed convolution's strip is the whole row: `px` starts at 0.)
            let mut ox = px.start + first_px;
            while ox < px.end {
                let ox2 = if ox + step < px.end { ox + step } else { ox };
                let mut acc = [0i32; 4];
                if run > 0 && plan.taps_y > 0 {
                    let s0 = (ax.reach(ox).start - plan.lo) as usize * ic;
                    let s1 = (ax.reach(ox2).start - plan.lo) as usize * ic;
                    L::dot2x2_rows(
                        &mut acc,
                        plan.taps_y,
                        run,
                        &strip[s0..],
                        &strip[s1..],
                        row_bytes,
                        w0,
                        w1,
                        ws,
                    );
                }
                store(
                    row,
                    oc,
                    ob,
                    [ox, ox2],
                    pair,
                    L::requantize(acc, &params, stage),
                );
                ox = ox2 + step;
            }
            ob += if pair { 2 } else { 1 };
        }
    }
}

/// The lane parameters of output channels `chans` (lanes `[c0, c1, c0, c1]`) whose weights
/// used sum to `sum_w`: the bias with the input zero point folded in, the shifts and
/// multipliers.
fn lane_params(p: &ConvParams<'_>, chans: [usize; 2], sum_w: [i32; 2]) -> LaneParams {
    let zp = p.input_zero_point;
    let mut params = LaneParams::default();
    for (c, &o) in chans.iter().enumerate() {
        let r = p.rescale(o);
        let b = p.bias.get(o).wrapping_sub(zp.wrapping_mul(sum_w[c]));
        for lane in [c, c + 2] {
            params.bias[lane] = b;
            params.left[lane] = r.shift.max(0);
            params.multiplier[lane] = r.multiplier;
            params.right[lane] = r.shift.min(0);
        }
    }
    params
}

/// Writes a block's four lanes `[p0 c0, p0 c1, p1 c0, p1 c1]` into output row `row` (`oc`
/// channels per pixel) at channel `ob` of pixels `px`; `pair` false: channel `ob` only (the
/// duplicate lanes hold the same values).
#[inline(always)]
fn store(row: &mut [i8], oc: usize, ob: usize, px: [usize; 2], pair: bool, q: [i8; 4]) {
    row[px[0] * oc + ob] = q[0];
    row[px[1] * oc + ob] = q[2];
    if pair {
        row[px[0] * oc + ob + 1] = q[1];
        row[px[1] * oc + ob + 1] = q[3];
    }
}

/// int8 weights of a whole convolution, reordered once per call for [`conv_tensor`] (OHWI
/// weights only: weights packed as columns are read where they are).
pub const WEIGHT_CACHE_CAPACITY: usize = 40 * 1024;

/// The whole output of the validated, non-transposed convolution `p` (every row), every
/// output pixel **one** dot product: the strip of each row is stored column-major
/// (`[col][ky][in_c]`) and the weights as `[o][kx][ky][in_c]`
/// ([`WeightLayout::Columns`]), so a pixel's `k` columns are one contiguous run of
/// `k * k * in_c` values. Weights packed that way (by `quantize --pack m55`) are read in
/// place; OHWI weights are reordered once per call into a stack cache of
/// [`WEIGHT_CACHE_CAPACITY`]. `false` (nothing written) for a transposed convolution or when
/// the OHWI weights or a strip do not fit ([`WEIGHT_CACHE_CAPACITY`], [`STRIP_CAPACITY`]);
/// the caller then runs the rows one by one ([`conv_row`]).
pub fn conv_tensor<L: Lanes>(p: &ConvParams<'_>, input: &Rows<'_>, output: &mut [i8]) -> bool {
    let g = p.geometry;
    if !fits(p) {
        return false;
    }
    // Packed as columns (a convolution, or a stride-1 transposed one as the convolution with
    // flipped taps it equals): read in place.
    if p.layout == WeightLayout::Columns {
        tensor_columns::<L>(p, p.weights, input, output);
        return true;
    }
    if g.spec.transposed {
        return false;
    }
    let (k, ic, oc) = (g.spec.k, g.input.c, g.output.c);
    if oc * k * k * ic > WEIGHT_CACHE_CAPACITY {
        return false;
    }
    tensor_reordered::<L>(p, input, output);
    true
}

/// [`conv_tensor`] of OHWI weights: reordered into columns in a stack cache first (its own
/// frame, so that packed weights never reserve the cache's stack).
#[inline(never)]
fn tensor_reordered<L: Lanes>(p: &ConvParams<'_>, input: &Rows<'_>, output: &mut [i8]) {
    let g = p.geometry;
    let (k, ic, oc) = (g.spec.k, g.input.c, g.output.c);
    let kk = k * k * ic;
    let mut wcache = [0i8; WEIGHT_CACHE_CAPACITY];
    for o in 0..oc {
        for kx in 0..k {
            for ky in 0..k {
                let src = WeightLayout::Ohwi.index(&g.spec, o, ky, kx, 0);
                let dst = WeightLayout::Columns.index(&g.spec, o, ky, kx, 0);
                L::copy(&mut wcache[dst..][..ic], &p.weights[src..src + ic]);
            }
        }
    }
    tensor_columns::<L>(p, &wcache[..oc * kk], input, output);
}

/// Every output row of `p` with column-major weights `w`, one strip on the stack.
#[inline(never)]
fn tensor_columns<L: Lanes>(p: &ConvParams<'_>, w: &[i8], input: &Rows<'_>, output: &mut [i8]) {
    let g = p.geometry;
    let row_len = g.output.w * g.output.c;
    let mut strip = [0i8; STRIP_CAPACITY];
    let (n, _) = strip_pixels(p);
    for (oy, row) in output.chunks_mut(row_len).enumerate() {
        row_columns::<L>(p, w, input, oy, row, &mut strip, n);
    }
}

/// Output row `oy` of the undilated convolution `p` (or stride-1 transposed one: the
/// convolution with flipped taps it equals) with column-major weights `w`
/// ([`WeightLayout::Columns`]): the row's column-major strip (`[col][row][in_c]`, the `k`
/// input rows and every column the row's pixels read, in input order, zero point outside the
/// image), then one dot product of `k * k * in_c` values per output pixel; in column strips of
/// `n` pixels ([`strip_pixels`]) where the whole row's strip exceeds [`STRIP_CAPACITY`].
fn row_columns<L: Lanes>(
    p: &ConvParams<'_>,
    w: &[i8],
    input: &Rows<'_>,
    oy: usize,
    row: &mut [i8],
    strip: &mut [i8],
    n: usize,
) {
    for px in strips(p.geometry.output.w, n) {
        strip_columns::<L>(p, w, input, oy, row, strip, px);
    }
}

/// Pixels `px` of output row `oy` (a column strip of [`strips`]) with column-major weights.
fn strip_columns<L: Lanes>(
    p: &ConvParams<'_>,
    w: &[i8],
    input: &Rows<'_>,
    oy: usize,
    row: &mut [i8],
    strip: &mut [i8],
    px: Range<usize>,
) {
    let g = p.geometry;
    let (k, ic, oc) = (g.spec.k, g.input.c, g.output.c);
    let kk = k * k * ic;
    let zp = p.input_zero_point as i8;
    let stage = Stage {
        zero_point: p.output.zero_point,
        min: p.output.min,
        max: p.output.max,
    };
    let (iw, ih) = (g.input.w, g.input.h);
    let col_bytes = k * ic;
    let data = input.data();
    let (_, ax) = axes(p);
    let plan = row_plan(p, oy, px.clone());
    // The column-major strip of this row: [col][ky][in_c].
    for j in 0..k {
        let iy = plan.y0 + j as isize;
        let src =
            (iy >= 0 && iy < ih as isize).then(|| &data[input.start(iy as usize)..][..iw * ic]);
        for c in 0..plan.cols {
            let dst = &mut strip[c * col_bytes + j * ic..][..ic];
            let ix = plan.lo + c as isize;
            match src {
                Some(src) if ix >= 0 && (ix as usize) < iw => {
                    L::copy(dst, &src[ix as usize * ic..][..ic]);
                }
                _ => dst.fill(zp),
            }
        }
    }
    let mut ob = 0;
    while ob < oc {
        let pair = oc - ob >= 2;
        let chans = [ob, if pair { ob + 1 } else { ob }];
        let sum_w = chans.map(|o| L::sum(&w[o * kk..(o + 1) * kk]));
        let lp = lane_params(p, chans, sum_w);
        let w0 = &w[chans[0] * kk..][..kk];
        let w1 = &w[chans[1] * kk..][..kk];
        // Output pixel ox starts at strip column reach(ox).start - lo (ox * s - pad for a
        // convolution).
        let base = |ox: usize| (ax.reach(ox).start - plan.lo) as usize * col_bytes;
        let mut ox = px.start;
        while ox < px.end {
            let ox2 = if ox + 1 < px.end { ox + 1 } else { ox };
            let (s0, s1) = (base(ox), base(ox2));
            let mut acc = [0i32; 4];
            L::dot2x2(
                &mut acc,
                kk,
                &strip[s0..s0 + kk],
                &strip[s1..s1 + kk],
                w0,
                w1,
            );
            store(row, oc, ob, [ox, ox2], pair, L::requantize(acc, &lp, stage));
            ox = ox2 + 1;
        }
        ob += if pair { 2 } else { 1 };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::{ConvSpec, Shape};
    use crate::kernels::{Backend, ConvGeometry, OutputStage, Reference};
    use crate::quant::{multiply_by_quantized_multiplier, I32s};
    use proptest::prelude::*;

    /// The Helium lane arithmetic is gemmlowp's requantization, value for value.
    #[test]
    fn requantization_identity_on_edges() {
        let xs = [
            i32::MIN,
            i32::MIN + 1,
            -(1 << 30) - 1,
            -(1 << 30),
            -3,
            -2,
            -1,
            0,
            1,
            2,
            3,
            1 << 30,
            i32::MAX - 1,
            i32::MAX,
        ];
        let ms = [0, 1 << 30, (1 << 30) + 1, 1518500250, i32::MAX, i32::MIN];
        let stage = Stage {
            zero_point: 0,
            min: i32::MIN,
            max: i32::MAX,
        };
        for &x in &xs {
            for &m in &ms {
                for shift in -31..=30 {
                    let want = multiply_by_quantized_multiplier(x, m, shift);
                    let x2 = x.wrapping_shl(shift.max(0) as u32);
                    let got = {
                        let y = vqrdmulh(x2, m);
                        let fix = (y & shift.min(0)) >> 31;
                        vrshl_right(y.saturating_add(fix), shift.min(0))
                    };
                    assert_eq!(got, want, "x {x} m {m} shift {shift}");
                    let _ = stage;
                }
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(20000))]
        #[test]
        fn requantization_identity_random(acc in any::<i32>(), bias in -100_000i32..100_000, m in (1i32 << 30)..i32::MAX, shift in -31i32..=30, zp in -128i32..=127) {
            let stage = Stage { zero_point: zp, min: -128, max: 127 };
            let r = crate::quant::Rescale::new(m, shift);
            let out = OutputStage { zero_point: zp, min: -128, max: 127 };
            let want = out.requantize(acc.wrapping_add(bias), r);
            let got = requantize_model(acc, bias, shift.max(0), m, shift.min(0), stage);
            prop_assert_eq!(got, want);
        }
    }

    fn le(v: &[i32]) -> std::vec::Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    /// A layer with random weights and parameters; runs the driver with the model lanes on
    /// every output row and compares with the reference backend.
    fn check(spec: ConvSpec, h: usize, w: usize, seed: u64) {
        let mut rng = crate::rng::Rng::new(seed);
        let mut next = || rng.next_u64();
        let input_shape = Shape::new(spec.in_c, h, w);
        let geometry = ConvGeometry::new(spec, input_shape).unwrap();
        let out = geometry.output;
        let weights: std::vec::Vec<i8> = (0..spec.out_c * spec.k * spec.k * spec.in_c)
            .map(|_| next() as i8)
            .collect();
        let input: std::vec::Vec<i8> = (0..input_shape.len()).map(|_| next() as i8).collect();
        let bias = le(&(0..spec.out_c)
            .map(|_| (next() % 20001) as i32 - 10000)
            .collect::<std::vec::Vec<_>>());
        let mult = le(&(0..spec.out_c)
            .map(|_| (1 << 30) + (next() % (1 << 30)) as i32)
            .collect::<std::vec::Vec<_>>());
        let shift = le(&(0..spec.out_c)
            .map(|_| -((next() % 14) as i32) - 4)
            .collect::<std::vec::Vec<_>>());
        let zp_in = (next() % 256) as i32 - 128;
        let zp_out = (next() % 256) as i32 - 128;
        let relu = next() % 2 == 0;
        let p = ConvParams {
            geometry,
            weights: &weights,
            layout: crate::kernels::WeightLayout::Ohwi,
            bias: I32s::new(&bias).unwrap(),
            multiplier: I32s::new(&mult).unwrap(),
            shift: I32s::new(&shift).unwrap(),
            input_zero_point: zp_in,
            output: OutputStage {
                zero_point: zp_out,
                min: if relu { zp_out } else { -128 },
                max: 127,
            },
        };
        let mut want = std::vec![0i8; out.len()];
        Reference::conv(&p, &input, &mut want).unwrap();
        let rows = Rows::whole(&input, w * spec.in_c, h).unwrap();
        let mut got = std::vec![0x55i8; out.len()];
        let row_len = out.w * out.c;
        for (oy, r) in got.chunks_mut(row_len).enumerate() {
            assert!(conv_row::<Model>(&p, &rows, oy, r), "{spec:?} does not fit");
        }
        assert_eq!(got, want, "{spec:?} on {h} x {w}, row by row");
        let mut whole = std::vec![0x55i8; out.len()];
        if conv_tensor::<Model>(&p, &rows, &mut whole) {
            assert_eq!(whole, want, "{spec:?} on {h} x {w}, whole tensor");
        } else {
            assert!(
                spec.transposed || spec.out_c * spec.k * spec.k * spec.in_c > WEIGHT_CACHE_CAPACITY,
                "{spec:?}: the whole-tensor path refused a convolution"
            );
        }
        if !WeightLayout::Columns.allowed_for(&spec) {
            return;
        }
        // The same weights packed as columns: the reference, the rows and the whole tensor
        // read them in place and give the same bytes.
        let (k, ic) = (spec.k, spec.in_c);
        let mut packed = weights.clone();
        for o in 0..spec.out_c {
            for ky in 0..k {
                for kx in 0..k {
                    for i in 0..ic {
                        packed[WeightLayout::Columns.index(&spec, o, ky, kx, i)] =
                            weights[WeightLayout::Ohwi.index(&spec, o, ky, kx, i)];
                    }
                }
            }
        }
        let pc = ConvParams {
            weights: &packed,
            layout: WeightLayout::Columns,
            ..p
        };
        let mut reference = std::vec![0x55i8; out.len()];
        Reference::conv(&pc, &input, &mut reference).unwrap();
        assert_eq!(reference, want, "{spec:?}: the reference on columns");
        let mut rows_c = std::vec![0x55i8; out.len()];
        for (oy, r) in rows_c.chunks_mut(row_len).enumerate() {
            assert!(
                conv_row::<Model>(&pc, &rows, oy, r),
                "{spec:?} does not fit"
            );
        }
        assert_eq!(rows_c, want, "{spec:?} on {h} x {w}, columns, row by row");
        let mut whole_c = std::vec![0x55i8; out.len()];
        assert!(conv_tensor::<Model>(&pc, &rows, &mut whole_c));
        assert_eq!(
            whole_c, want,
            "{spec:?} on {h} x {w}, columns, whole tensor"
        );
    }

    fn spec(
        in_c: usize,
        out_c: usize,
        k: usize,
        stride: usize,
        pad: usize,
        transposed: bool,
        out_pad: usize,
    ) -> ConvSpec {
        ConvSpec::dense(transposed, in_c, out_c, k, stride, pad, out_pad)
    }

    fn conv(
        in_c: usize,
        out_c: usize,
        k: usize,
        stride: usize,
        pad: usize,
        transposed: bool,
    ) -> ConvSpec {
        spec(in_c, out_c, k, stride, pad, transposed, 0)
    }

    /// The strip's columns, found from the first and last `s` pixels only, are those of a scan
    /// over every pixel of the row, for every (transposed) geometry of small size.
    #[test]
    fn row_plan_columns_equal_a_full_scan() {
        for transposed in [false, true] {
            for k in 1..6 {
                for stride in 1..4 {
                    for pad in 0..k.min(3) {
                        for w in 1..12 {
                            let op = if transposed { stride - 1 } else { 0 };
                            let spec = spec(3, 2, k, stride, pad, transposed, op);
                            let Ok(geometry) = ConvGeometry::new(spec, Shape::new(3, 4, w)) else {
                                continue;
                            };
                            let p = ConvParams {
                                geometry,
                                weights: &[],
                                layout: WeightLayout::Ohwi,
                                bias: I32s::new(&[]).unwrap(),
                                multiplier: I32s::new(&[]).unwrap(),
                                shift: I32s::new(&[]).unwrap(),
                                input_zero_point: 0,
                                output: OutputStage::none(0),
                            };
                            let (_, ax) = axes(&p);
                            let (mut lo, mut hi) = (isize::MAX, isize::MIN);
                            for ox in 0..geometry.output.w {
                                let r = ax.reach(ox);
                                if r.taps > 0 {
                                    lo = lo.min(r.start);
                                    hi = hi.max(r.start + r.taps as isize);
                                }
                            }
                            let plan = row_plan(&p, 0, 0..p.geometry.output.w);
                            let cols = if hi > lo { (hi - lo) as usize } else { 0 };
                            assert_eq!(plan.cols, cols, "{spec:?} w {w}");
                            if cols > 0 {
                                assert_eq!(plan.lo, lo, "{spec:?} w {w}");
                            }
                        }
                    }
                }
            }
        }
    }

    /// GG-CNN2's dilated layers: the Helium driver declines them (writing nothing), both row
    /// by row and whole-tensor, so the optimized backend runs them on its int16 tiles instead.
    #[test]
    fn dilated_layers_are_declined() {
        for (k, pad, dilation) in [(5, 4, 2), (5, 8, 4), (3, 1, 2)] {
            let spec = ConvSpec {
                dilation,
                ..conv(16, 8, k, 1, pad, false)
            };
            let geometry = ConvGeometry::new(spec, Shape::new(16, 9, 9)).unwrap();
            let weights = std::vec![1i8; geometry.weight_len()];
            let words = le(&[0; 8]);
            let mult = le(&[1 << 30; 8]);
            let p = plain_params(geometry, &weights, &words, &mult);
            assert!(!fits(&p));
            let input = std::vec![3i8; geometry.input_len()];
            let rows = Rows::whole(&input, 9 * 16, 9).unwrap();
            let mut out = std::vec![0x55i8; geometry.output_len()];
            assert!(!conv_row::<Model>(&p, &rows, 0, &mut out[..9 * 8]));
            assert!(!conv_tensor::<Model>(&p, &rows, &mut out));
            assert!(out.iter().all(|&v| v == 0x55), "nothing written");
        }
    }

    /// OHWI parameters of `geometry` with the bias and shifts of `words` and the multipliers of
    /// `mult` (little-endian int32s), zero points 0, no clamp.
    fn plain_params<'a>(
        geometry: ConvGeometry,
        weights: &'a [i8],
        words: &'a [u8],
        mult: &'a [u8],
    ) -> ConvParams<'a> {
        ConvParams {
            geometry,
            weights,
            layout: crate::kernels::WeightLayout::Ohwi,
            bias: I32s::new(words).unwrap(),
            multiplier: I32s::new(mult).unwrap(),
            shift: I32s::new(words).unwrap(),
            input_zero_point: 0,
            output: OutputStage::none(0),
        }
    }

    #[test]
    fn the_networks_layer_shapes_match_the_reference() {
        check(conv(64, 64, 3, 1, 1, false), 6, 7, 1);
        check(conv(32, 64, 4, 2, 1, false), 8, 10, 2);
        check(conv(4, 16, 9, 1, 4, false), 10, 9, 3);
        check(conv(64, 32, 4, 2, 1, true), 5, 6, 4);
        check(conv(16, 1, 2, 1, 0, false), 5, 5, 5);
    }

    /// Rows whose strip exceeds [`STRIP_CAPACITY`] run in column strips (ECA-GraspNet's 9 x 9
    /// layer at C = 32 and 224 x 224 reads 66,816 bytes a row): the same bytes as the
    /// reference, OHWI and packed as columns, row by row and whole-tensor; a strided
    /// transposed convolution's phases do not split, so it declines such a row.
    #[test]
    fn rows_wider_than_the_strip_run_in_column_strips() {
        for (spec, h, w, seed) in [
            (conv(32, 32, 9, 1, 4, false), 10, 224, 7),
            (conv(64, 48, 4, 2, 1, false), 6, 420, 8),
            (conv(24, 8, 3, 1, 1, false), 4, 1000, 9),
        ] {
            let geometry = ConvGeometry::new(spec, Shape::new(spec.in_c, h, w)).unwrap();
            let weights = std::vec![1i8; geometry.weight_len()];
            let words = le(&std::vec![0; spec.out_c]);
            let p = plain_params(geometry, &weights, &words, &words);
            let ow = geometry.output.w;
            assert!(
                strip_len(&p, 0..ow) > STRIP_CAPACITY,
                "{spec:?}: the row's strip fits"
            );
            let (n, len) = strip_pixels(&p);
            assert!(n > 1 && n < ow, "{spec:?}: {n} pixels a strip");
            assert_eq!(strip_len(&p, 0..n), len);
            assert!(len <= STRIP_CAPACITY);
            assert!(
                strip_len(&p, 0..n + 1) > STRIP_CAPACITY,
                "the largest strip that fits"
            );
            let covered: std::vec::Vec<usize> = strips(ow, n).flatten().collect();
            assert_eq!(covered, (0..ow).collect::<std::vec::Vec<_>>());
            check(spec, h, w, seed);
        }
        let spec = conv(32, 16, 4, 2, 1, true);
        let geometry = ConvGeometry::new(spec, Shape::new(32, 3, 1000)).unwrap();
        let weights = std::vec![1i8; geometry.weight_len()];
        let words = le(&[0; 16]);
        let p = plain_params(geometry, &weights, &words, &words);
        assert!(strip_len(&p, 0..geometry.output.w) > STRIP_CAPACITY);
        assert!(
            !fits(&p),
            "a strided transposed row that does not fit is declined"
        );
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        /// Every geometry both graphs use and odd ones: channel counts that are not multiples
        /// of 16 or 2, odd widths, strides 1 to 3, both convolutions, output padding.
        #[test]
        fn random_geometries_match_the_reference(
            in_c in 1usize..40, out_c in 1usize..7, k in 1usize..6, stride in 1usize..4,
            pad in 0usize..3, h in 1usize..9, w in 1usize..11, transposed in any::<bool>(),
            op in 0usize..2, seed in any::<u64>(),
        ) {
            let pad = pad.min(k - 1);
            let op = if transposed { op.min(stride - 1) } else { 0 };
            let spec = spec(in_c, out_c, k, stride, pad, transposed, op);
            let input = Shape::new(in_c, h, w);
            if ConvGeometry::new(spec, input).is_err() {
                return Ok(());
            }
            check(spec, h, w, seed);
        }
    }
}
