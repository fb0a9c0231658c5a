//! The int16-input convolutions of TFLite's 16x8 scheme ([`WideConv`] with an int16 input) on
//! the `SMLAD` micro-kernels of `arm.rs`: what a Cortex-M with the DSP extension runs (M7,
//! M55), and on any other target the same code over their portable model (the host's
//! [`SmladTiles`](super::SmladTiles), which the conformance suite checks byte for byte).
//!
//! An int16 input needs no widening: its values are the int16 lanes `SMLAD` multiplies. The
//! weights of two output channels are widened to int16 once per layer, on the stack, each
//! channel's taps grouped by output phase (one phase for a convolution, `stride^2` for a
//! transposed one) and ordered by the input position they read. An output pixel then reads,
//! in each kernel row, one contiguous run of input values (all the row's taps inside the
//! image, `k * in_c` values for an undilated convolution or a transposed one) against one
//! contiguous run of weights, and two pixels of the same phase share the weight run:
//! [`dot2x2`](super::arm) takes both pixels and both channels, 18 instructions per 16 MACs in
//! its loop; on Helium (Cortex-M55) `mve_asm::dot2x2_s16`, four `VLDRH.16` and four
//! `VMLADAVA.S16` per 32 MACs, tail-predicated.
//!
//! Exactness: a run is summed in int32 over at most [`TAP_BLOCK`] values (`|x * w| <=
//! 2^22`, so a block's sum is within `2^30` and `SMLAD`'s wrapping sum is the exact one),
//! and the blocks are added in int64, so every output value is the exact accumulator the
//! reference ([`WideConv::run_direct`]) computes, requantized the same way.

use super::arm::dot2x1;
#[cfg(not(eca_grasp_mve))]
use super::arm::{align_words, dot2x1_packed4, dot2x2, dot2x2_packed, widen_pair_natural};
/// On Helium, the 2 x 2 dot products take eight int16 lanes a load.
#[cfg(eca_grasp_mve)]
use super::mve_asm::dot2x2_s16 as dot2x2;
use crate::graph::ConvSpec;
use crate::kernels::wide::{store, Rescale64, WideConv, TAP_BLOCK};
use crate::kernels::Precision;

/// Most weights of one output channel (`k * k * in_c`) the kernel widens: two channels'
/// take `2 * 2 * 2304` bytes of stack (every layer of the four networks at C = 32 fits:
/// the largest is ECA-GraspNet's 4 x 4 x 128 transposed convolution, 2,048).
pub(crate) const CHANNEL_WEIGHTS_MAX: usize = 2304;

/// Most output phases on one axis (a transposed convolution's stride).
const MAX_PHASES: usize = 4;

/// Whether [`conv16`] computes `p`: an int16 input, a kernel whose widened weights fit
/// [`CHANNEL_WEIGHTS_MAX`], at most [`MAX_PHASES`] phases an axis.
pub(crate) fn eligible(p: &WideConv<'_>) -> bool {
    let spec = &p.geometry.spec;
    p.input == Precision::Int16
        && fits_plan(p)
        && spec.k * spec.k * spec.in_c <= CHANNEL_WEIGHTS_MAX
        && (!spec.transposed || (spec.stride <= MAX_PHASES && spec.dilation == 1))
}

/// Whether a [`ColPlan`] holds `p`'s columns: input and output widths within `u16`.
fn fits_plan(p: &WideConv<'_>) -> bool {
    let g = &p.geometry;
    g.input.w <= u16::MAX as usize && g.output.w <= u16::MAX as usize
}

/// One axis of a convolution: which taps an output reads, in the order of the input
/// positions they read.
#[derive(Clone, Copy)]
struct AxisTaps {
    k: usize,
    stride: usize,
    pad: isize,
    dilation: usize,
    transposed: bool,
    /// Input positions on the axis.
    n: usize,
}

impl AxisTaps {
    fn new(spec: &ConvSpec, n: usize) -> Self {
        AxisTaps {
            k: spec.k,
            stride: spec.stride,
            pad: spec.pad as isize,
            dilation: spec.dilation,
            transposed: spec.transposed,
            n,
        }
    }

    /// Output phases: a transposed convolution's output `o` reads the taps `kk` with
    /// `o + pad - kk` a multiple of the stride, which depend on `o % stride` alone.
    fn phases(&self) -> usize {
        if self.transposed {
            self.stride
        } else {
            1
        }
    }

    fn phase(&self, o: usize) -> usize {
        o % self.phases()
    }

    /// The first kernel index of phase `f` (a transposed convolution's; 0 otherwise).
    fn first(&self, f: usize) -> usize {
        if self.transposed {
            (f + self.pad as usize) % self.stride
        } else {
            0
        }
    }

    /// Taps of phase `f`.
    fn count(&self, f: usize) -> usize {
        if self.transposed {
            let r = self.first(f);
            if r >= self.k {
                0
            } else {
                (self.k - r).div_ceil(self.stride)
            }
        } else {
            self.k
        }
    }

    /// The kernel index of tap `j` of phase `f` (taps in increasing input position: a
    /// transposed convolution's in decreasing kernel index).
    fn kernel_index(&self, f: usize, j: usize) -> usize {
        if self.transposed {
            self.first(f) + (self.count(f) - 1 - j) * self.stride
        } else {
            j
        }
    }

    /// Input positions between consecutive taps.
    fn step(&self) -> usize {
        if self.transposed {
            1
        } else {
            self.dilation
        }
    }

    /// The input position tap 0 of output `o` reads (before the image when negative).
    fn base(&self, o: usize) -> isize {
        if self.transposed {
            let f = self.phase(o);
            let t = o as isize + self.pad - self.first(f) as isize;
            t / self.stride as isize - (self.count(f) as isize - 1)
        } else {
            (o * self.stride) as isize - self.pad
        }
    }

    /// The taps `j0..j1` of output `o` that read inside the image.
    #[inline(always)]
    fn valid(&self, o: usize) -> (usize, usize) {
        let (b, d, count) = (
            self.base(o),
            self.step() as isize,
            self.count(self.phase(o)),
        );
        let j0 = if b < 0 { (-b + d - 1) / d } else { 0 };
        let last = self.n as isize - 1 - b;
        let j1 = if last < 0 {
            0
        } else {
            ((last / d + 1) as usize).min(count)
        };
        let j0 = j0 as usize;
        (j0, j1.max(j0))
    }
}

/// What every output row of one layer shares: the axes, and where each phase's block of a
/// channel's widened weights starts.
struct Layer {
    ay: AxisTaps,
    ax: AxisTaps,
    offsets: [usize; MAX_PHASES * MAX_PHASES],
    /// Widened weights of one channel.
    per_oc: usize,
}

impl Layer {
    fn new(p: &WideConv<'_>) -> Self {
        let g = p.geometry;
        let (ay, ax) = (
            AxisTaps::new(&g.spec, g.input.h),
            AxisTaps::new(&g.spec, g.input.w),
        );
        let mut offsets = [0usize; MAX_PHASES * MAX_PHASES];
        let mut at = 0;
        for fy in 0..ay.phases() {
            for fx in 0..ax.phases() {
                offsets[fy * ax.phases() + fx] = at;
                at += ay.count(fy) * ax.count(fx) * g.input.c;
            }
        }
        Layer {
            ay,
            ax,
            offsets,
            per_oc: at,
        }
    }
}

/// The whole convolution of `p` ([`eligible`]; validated by the caller) from the int16
/// input `x` into `output` (its precision's bytes): the same bytes as
/// [`WideConv::run_direct`]. Each pair of output channels is widened once for the layer.
pub(crate) fn conv16(p: &WideConv<'_>, x: &[i16], output: &mut [u8]) {
    let row_len = p.geometry.input.w * p.geometry.input.c;
    conv16_rows(
        p,
        x,
        |iy| iy * row_len,
        0..p.geometry.output.h,
        true,
        output,
    );
}

/// Output row `oy` of [`conv16`] into `output` (one row), the input rows in the ring `x`
/// of `slots` rows (row `iy` at `(iy % slots) * in_w * in_c`): the streamed schedule's
/// 16x8 rows. Each pair of channels is widened once per row.
pub(crate) fn conv16_row(p: &WideConv<'_>, x: &[i16], slots: usize, oy: usize, output: &mut [u8]) {
    let row_len = p.geometry.input.w * p.geometry.input.c;
    conv16_rows(p, x, |iy| (iy % slots) * row_len, oy..oy + 1, false, output);
}

/// Row `y` of `output` (the whole output of `p`, or one row at `y = 0`).
#[inline(always)]
fn output_row<'o>(p: &WideConv<'_>, output: &'o mut [u8], y: usize) -> &'o mut [u8] {
    let g = p.geometry;
    let bytes = g.output.w * g.output.c * p.output.precision.bytes();
    &mut output[y * bytes..][..bytes]
}

/// Output rows `oys` of [`conv16`], input row `iy` at `x[row_start(iy)..]`, into `output`:
/// the whole output (`whole`) or the one row `oys` holds. Each pair of output channels is
/// widened once per call (per strip of [`MAX_COLS`] output columns).
#[inline(always)]
fn conv16_rows(
    p: &WideConv<'_>,
    x: &[i16],
    row_start: impl Fn(usize) -> usize + Copy,
    oys: core::ops::Range<usize>,
    whole: bool,
    output: &mut [u8],
) {
    let g = p.geometry;
    let l = Layer::new(p);
    let mut wbuf = [0i16; WEIGHT_BUF];
    for a in (0..g.output.w).step_by(MAX_COLS) {
        let cols = Cols {
            a,
            b: (a + MAX_COLS).min(g.output.w),
            first: 0,
        };
        let plan = ColPlan::new(&l, cols);
        let mut o = 0;
        while o < g.output.c {
            let nc = if o + 1 < g.output.c { 2 } else { 1 };
            let w = widen_pair(p, o, nc, &l, &mut wbuf);
            for oy in oys.clone() {
                let at = |_, iy| row_start(iy);
                let row = output_row(p, output, if whole { oy } else { 0 });
                out_row(p, &l, oy, o, nc, w, x, at, &plan, row);
            }
            o += nc;
        }
    }
}

/// Most int16 values of input [`conv8`] widens at a time (on the stack: 32 KiB; ECA-GraspNet
/// C = 16 at 112 x 112 takes 16,128 for a whole row of its 9 x 9 transposed convolution). A
/// layer whose rows exceed it runs in column strips; one where a single output pixel's window
/// does ([`eligible8`] false), [`WideConv::run_direct`].
pub(crate) const ROWS_MAX: usize = if cfg!(test) {
    // Small in the unit tests, so that their shapes reach the column strips too.
    256
} else {
    16384
};

/// Input rows one output row reads, and input columns one output pixel reads (at most).
fn reach(spec: &ConvSpec) -> (usize, usize) {
    if spec.transposed {
        let n = spec.k.div_ceil(spec.stride);
        (n, n)
    } else {
        let n = (spec.k - 1) * spec.dilation + 1;
        (n, n)
    }
}

/// Whether [`conv8`] computes `p`: an int8 input of which one output pixel's window of input
/// (its kernel rows, the columns it reads) fits [`ROWS_MAX`] widened, weights within
/// [`CHANNEL_WEIGHTS_MAX`].
pub(crate) fn eligible8(p: &WideConv<'_>) -> bool {
    let g = &p.geometry;
    let spec = &g.spec;
    let (rows, cols) = reach(spec);
    p.input == Precision::Int8
        && fits_plan(p)
        && spec.k * spec.k * spec.in_c <= CHANNEL_WEIGHTS_MAX
        && rows * cols * g.input.c <= ROWS_MAX
        && (!spec.transposed || (spec.stride <= MAX_PHASES && spec.dilation == 1))
}

/// The input columns `lo..hi` that output columns `a..b` read inside the image (`lo == hi`:
/// none).
fn columns(ax: &AxisTaps, a: usize, b: usize) -> (usize, usize) {
    let (mut lo, mut hi) = (usize::MAX, 0);
    for o in a..b {
        let (j0, j1) = ax.valid(o);
        if j1 > j0 {
            let first = (ax.base(o) + (j0 * ax.step()) as isize) as usize;
            lo = lo.min(first);
            hi = hi.max(first + (j1 - 1 - j0) * ax.step() + 1);
        }
    }
    if lo == usize::MAX {
        (0, 0)
    } else {
        (lo, hi)
    }
}

/// [`conv16`] for an int8 input (the int8 recipe: int32 accumulator, gemmlowp's rescale;
/// an int16 output): per output row, in strips of output columns whose window of input fits
/// [`ROWS_MAX`] (the whole row where it fits), the input it reads is widened to int16 less
/// the zero point once, and each pair of channels' weights once per strip.
pub(crate) fn conv8(p: &WideConv<'_>, x: &[i8], output: &mut [u8]) {
    let row_len = p.geometry.input.w * p.geometry.input.c;
    conv8_rows(
        p,
        x,
        |iy| iy * row_len,
        0..p.geometry.output.h,
        true,
        output,
    );
}

/// Output row `oy` of [`conv8`] into `output` (one row), the input rows in the ring `x` of
/// `slots` rows: the streamed schedule's int8-to-int16 rows.
pub(crate) fn conv8_row(p: &WideConv<'_>, x: &[i8], slots: usize, oy: usize, output: &mut [u8]) {
    let row_len = p.geometry.input.w * p.geometry.input.c;
    conv8_rows(p, x, |iy| (iy % slots) * row_len, oy..oy + 1, false, output);
}

/// Output rows `oys` of [`conv8`], input row `iy` at `x[row_start(iy)..]`, into `output`:
/// the whole output (`whole`) or the one row `oys` holds.
#[inline(always)]
fn conv8_rows(
    p: &WideConv<'_>,
    x: &[i8],
    row_start: impl Fn(usize) -> usize,
    oys: core::ops::Range<usize>,
    whole: bool,
    output: &mut [u8],
) {
    let g = p.geometry;
    let l = Layer::new(p);
    let (ic, ow) = (g.input.c, g.output.w);
    let zp = p.input_zero_point;
    let (rows_n, _) = reach(&g.spec);
    // Columns of input one strip may widen, and a strip of output columns within them.
    let cap = ROWS_MAX / (rows_n * ic);
    let mut strip = ow;
    while strip > MAX_COLS
        || strip > 1
            && (0..ow).step_by(strip).any(|a| {
                let (lo, hi) = columns(&l.ax, a, (a + strip).min(ow));
                hi - lo > cap
            })
    {
        strip = strip.div_ceil(2);
    }
    let mut rows = [0i16; ROWS_MAX];
    let mut wbuf = [0i16; WEIGHT_BUF];
    for oy in oys {
        let out_y = if whole { oy } else { 0 };
        let (jy0, jy1) = l.ay.valid(oy);
        let by = l.ay.base(oy);
        for a in (0..ow).step_by(strip) {
            let b = (a + strip).min(ow);
            let (lo, hi) = columns(&l.ax, a, b);
            let span = (hi - lo) * ic;
            for jy in jy0..jy1 {
                let iy = (by + (jy * l.ay.step()) as isize) as usize;
                let src = &x[row_start(iy) + lo * ic..][..span];
                let dst = &mut rows[(jy - jy0) * span..][..span];
                for (d, &v) in dst.iter_mut().zip(src) {
                    *d = (i32::from(v) - zp) as i16;
                }
            }
            let plan = ColPlan::new(&l, Cols { a, b, first: lo });
            let mut o = 0;
            while o < g.output.c {
                let nc = if o + 1 < g.output.c { 2 } else { 1 };
                let w = widen_pair(p, o, nc, &l, &mut wbuf);
                // Input column `ix` of kernel row `jy` is at `(jy - jy0) * span + (ix - lo) * ic`.
                let at = |jy: usize, _| (jy - jy0) * span;
                let row = output_row(p, output, out_y);
                out_row(p, &l, oy, o, nc, w, &rows, at, &plan, row);
                o += nc;
            }
        }
    }
}

/// The output columns `a..b` an [`out_row`] call computes, and the input column its rows'
/// offsets start at.
#[derive(Clone, Copy)]
struct Cols {
    a: usize,
    b: usize,
    first: usize,
}

/// Most output columns one [`ColPlan`] holds: a wider output row runs in strips of this
/// many (every layer of the four networks fits: GG-CNN's rows are 300 wide).
const MAX_COLS: usize = if cfg!(test) {
    // Small in the unit tests, so that their shapes run in strips too.
    5
} else {
    304
};

/// Most kernel rows of one output row's phase (a kernel of `k <= 48`: [`eligible`] bounds
/// `k * k * in_c` by [`CHANNEL_WEIGHTS_MAX`]).
const MAX_TAPS: usize = 48;

/// One output pixel, or two of the same phase and taps ([`out_row`] computes them together),
/// of a strip of output columns: what every output row and channel pair of the strip reads
/// the same way.
#[derive(Clone, Copy, Default)]
struct Col {
    /// The (first) pixel's column; the second is `ox + phases`.
    ox: u16,
    /// Where each pixel's first tap inside the image reads: its input column, from the
    /// strip's first.
    first: [u16; 2],
    /// The taps `j0..j1` inside the image.
    j0: u8,
    j1: u8,
    /// The pixels' phase.
    fx: u8,
    /// Pixels: 1 or 2.
    np: u8,
}

/// The [`Col`]s of output columns `cols.a..cols.b` (at most [`MAX_COLS`]), by phase, in
/// [`out_row`]'s order: made once per strip, read by every output row and channel pair.
struct ColPlan {
    cols: [Col; MAX_COLS],
    n: usize,
}

impl ColPlan {
    fn new(l: &Layer, cols: Cols) -> Self {
        let ax = &l.ax;
        let px = ax.phases();
        let mut plan = ColPlan {
            cols: [Col::default(); MAX_COLS],
            n: 0,
        };
        for fx in 0..px {
            // The first column of phase `fx` from `cols.a` on.
            let mut ox = cols.a + (fx + px - cols.a % px) % px;
            while ox < cols.b {
                let ox2 = ox + px;
                let (j0, j1) = ax.valid(ox);
                let np = if ox2 < cols.b && ax.valid(ox2) == (j0, j1) {
                    2
                } else {
                    1
                };
                let pixels = [ox, if np == 2 { ox2 } else { ox }];
                let first = pixels.map(|o| {
                    if j1 > j0 {
                        ((ax.base(o) + (j0 * ax.step()) as isize) as usize - cols.first) as u16
                    } else {
                        0
                    }
                });
                plan.cols[plan.n] = Col {
                    ox: ox as u16,
                    first,
                    j0: j0 as u8,
                    j1: j1 as u8,
                    fx: fx as u8,
                    np: np as u8,
                };
                plan.n += 1;
                ox += np * px;
            }
        }
        plan
    }

    fn cols(&self) -> &[Col] {
        &self.cols[..self.n]
    }
}

/// Output row `oy` of channels `o..o + nc` (their widened weights `w`), the columns of
/// `plan`, the input rows read from `x` at `row_at(jy, iy)` (kernel row `jy` of the row's
/// phase, input row `iy`), input column `ix` at `(ix - first) * in_c` after that (`first`
/// the strip's, [`Cols::first`]);
/// written into `row` (that output row's bytes).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn out_row(
    p: &WideConv<'_>,
    l: &Layer,
    oy: usize,
    o: usize,
    nc: usize,
    w: PairWeights<'_>,
    x: &[i16],
    row_at: impl Fn(usize, usize) -> usize,
    plan: &ColPlan,
    row: &mut [u8],
) {
    let g = p.geometry;
    let ic = g.input.c;
    let (ay, ax) = (&l.ay, &l.ax);
    let px = ax.phases();
    let bias = [p.bias.get(o), p.bias.get(o + nc - 1)];
    let rescale = [p.rescale(o), p.rescale(o + nc - 1)];
    let rescale64 = rescale.map(|r| Rescale64::new(r.multiplier, r.shift));
    let fy = ay.phase(oy);
    let (jy0, jy1) = ay.valid(oy);
    let by = ay.base(oy);
    // Each kernel row's input row offset, once for the output row.
    let mut rows_at = [0usize; MAX_TAPS];
    for jy in jy0..jy1 {
        let iy = (by + (jy * ay.step()) as isize) as usize;
        rows_at[jy - jy0] = row_at(jy, iy);
    }
    let rows_at = &rows_at[..jy1 - jy0];
    for col in plan.cols() {
        let (np, fx) = (col.np as usize, col.fx as usize);
        let (j0, j1) = (col.j0 as usize, col.j1 as usize);
        let ntx = ax.count(fx);
        let woff = l.offsets[fy * px + fx];
        let first = col.first.map(|f| f as usize * ic);
        let mut acc = [[0i64; 2]; 2];
        #[cfg(not(eca_grasp_mve))]
        if j1 > j0 && ax.step() == 1 && rows_at.len() * (j1 - j0) * ic <= CHAIN_VALUES {
            if let PairWeights::Packed(w) = w {
                // All the col's runs in one chain of int32 sums (at most `CHAIN_VALUES`
                // values: exact), widened to int64 once.
                let n = (j1 - j0) * ic;
                let mut a = [[0i32; 2]; 2];
                for (jr, &at) in rows_at.iter().enumerate() {
                    let ws = 2 * (woff + ((jy0 + jr) * ntx + j0) * ic);
                    let x0 = &x[at + first[0]..];
                    if np == 2 {
                        a = dot2x2_packed(n, x0, &x[at + first[1]..], &w[ws..], a);
                    } else {
                        let d = dot2x1_packed4(n, x0, &w[ws..], [a[0][0], a[1][0]]);
                        a[0][0] = d[0];
                        a[1][0] = d[1];
                    }
                }
                acc = a.map(|c| c.map(i64::from));
                store_col(p, col, px, nc, o, &bias, &rescale, &rescale64, acc, row);
                continue;
            }
        }
        if j1 > j0 {
            for (jr, &at) in rows_at.iter().enumerate() {
                let ws = woff + ((jy0 + jr) * ntx + j0) * ic;
                let xs = first.map(|f| at + f);
                if ax.step() == 1 {
                    // One run: every tap of the row inside the image.
                    let n = (j1 - j0) * ic;
                    run(np, nc, n, x, xs, w, ws, &mut acc);
                } else {
                    // Dilated: a run per tap.
                    for j in 0..j1 - j0 {
                        let xj = xs.map(|s| s + j * ax.step() * ic);
                        let wj = ws + j * ic;
                        run(np, nc, ic, x, xj, w, wj, &mut acc);
                    }
                }
            }
        }
        store_col(p, col, px, nc, o, &bias, &rescale, &rescale64, acc, row);
    }
}

/// Most values one chain of runs sums in an int32 ([`out_row`]): `|x * w| <= 2^15 * 2^7`,
/// so 511 products stay within `2^31 - 2^22` and the wrapping `SMLAD` sum is the exact one
/// (`TAP_BLOCK`, half of it, keeps a block's sum within `2^30`).
#[cfg(not(eca_grasp_mve))]
const CHAIN_VALUES: usize = 511;

/// Requantizes and stores the outputs of `col` (its `np` pixels, `px` columns apart) for
/// the `nc` channels from `o` on whose sums without bias are `acc[c][q]`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn store_col(
    p: &WideConv<'_>,
    col: &Col,
    px: usize,
    nc: usize,
    o: usize,
    bias: &[i64; 2],
    rescale: &[crate::quant::Rescale; 2],
    rescale64: &[Rescale64; 2],
    acc: [[i64; 2]; 2],
    row: &mut [u8],
) {
    let oc = p.geometry.output.c;
    let ox = col.ox as usize;
    let pixels = [ox, ox + px];
    for c in 0..nc {
        for (q, &opx) in pixels.iter().enumerate().take(col.np as usize) {
            let a = bias[c] + acc[c][q];
            let v = if p.bias.wide_sums() {
                rescale64[c].finish(&p.output, a)
            } else {
                // The int8 recipe: wrapping int32, gemmlowp's rounding.
                p.output.finish(rescale[c].apply(a as i32))
            };
            let i = opx * oc + o + c;
            store(row, p.output.precision, i, v);
        }
    }
}

/// Adds to `acc[c][q]` the dot products of the `n` input values from `xs[q]` (pixel `q` of
/// `np`) with the `n` weights of channel `c` of `nc` from weight `ws` of `w` on, in int32
/// blocks of at most [`TAP_BLOCK`] values.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn run(
    np: usize,
    nc: usize,
    n: usize,
    x: &[i16],
    xs: [usize; 2],
    w: PairWeights<'_>,
    ws: usize,
    acc: &mut [[i64; 2]; 2],
) {
    #[cfg(not(eca_grasp_mve))]
    if let PairWeights::Packed(w) = w {
        // Two channels, the run a multiple of 4 from an even weight (`in_c % 4 == 0`), and
        // so is every block: `TAP_BLOCK` is a multiple of 4.
        let mut s = 0;
        while s < n {
            let len = (n - s).min(TAP_BLOCK);
            let (x0, x1) = (&x[xs[0] + s..], &x[xs[1] + s..]);
            let v = &w[2 * (ws + s)..];
            if np == 2 {
                let d = dot2x2_packed(len, x0, x1, v, [[0; 2]; 2]);
                for (a, d) in acc.iter_mut().zip(d) {
                    a[0] += i64::from(d[0]);
                    a[1] += i64::from(d[1]);
                }
            } else {
                let d = dot2x1_packed4(len, x0, v, [0; 2]);
                acc[0][0] += i64::from(d[0]);
                acc[1][0] += i64::from(d[1]);
            }
            s += len;
        }
        return;
    }
    let PairWeights::Apart([w0, w1]) = w else {
        return;
    };
    let (w0, w1) = (&w0[ws..], &w1[ws..]);
    let mut s = 0;
    while s < n {
        let len = (n - s).min(TAP_BLOCK);
        let (x0, x1) = (&x[xs[0] + s..], &x[xs[1] + s..]);
        let (v0, v1) = (&w0[s..], &w1[s..]);
        match (np, nc) {
            (2, 2) => {
                let d = dot2x2(len, x0, x1, v0, v1);
                for (a, d) in acc.iter_mut().zip(d) {
                    a[0] += i64::from(d[0]);
                    a[1] += i64::from(d[1]);
                }
            }
            #[cfg(eca_grasp_mve)]
            (1, 2) => {
                let d = dot2x2(len, x0, x0, v0, v1);
                acc[0][0] += i64::from(d[0][0]);
                acc[1][0] += i64::from(d[1][0]);
            }
            #[cfg(not(eca_grasp_mve))]
            (1, 2) => {
                let d = dot2x1(len, x0, v0, v1);
                acc[0][0] += i64::from(d[0]);
                acc[1][0] += i64::from(d[1]);
            }
            // One channel: the weights take the role of the pixel (a dot product is
            // symmetric). Helium: the 2 x 2 lanes, the channel twice.
            #[cfg(eca_grasp_mve)]
            (2, _) => {
                let d = dot2x2(len, x0, x1, v0, v0);
                acc[0][0] += i64::from(d[0][0]);
                acc[0][1] += i64::from(d[0][1]);
            }
            #[cfg(not(eca_grasp_mve))]
            (2, _) => {
                let d = dot2x1(len, v0, x0, x1);
                acc[0][0] += i64::from(d[0]);
                acc[0][1] += i64::from(d[1]);
            }
            _ => {
                let d = dot2x1(len, x0, v0, v0);
                acc[0][0] += i64::from(d[0]);
            }
        }
        s += len;
    }
}

/// Int16 values of the weight buffer: two channels' widened weights, and one more so that
/// the packed form can start 4-aligned.
const WEIGHT_BUF: usize = 2 * CHANNEL_WEIGHTS_MAX + 2;

/// Two output channels' widened weights, as [`out_row`] reads them.
#[derive(Clone, Copy)]
enum PairWeights<'a> {
    /// Each channel's on its own ([`widen`]'s order); the second is the first again when
    /// only one channel is left.
    Apart([&'a [i16]; 2]),
    /// Both channels interleaved by pairs of values, 4-aligned ([`dot2x2_packed`]'s order):
    /// two channels whose input channels are a multiple of 4, except on Helium.
    #[cfg_attr(eca_grasp_mve, allow(dead_code))]
    Packed(&'a [i16]),
}

/// Channels `o..o + nc` of `p` widened into `buf` ([`WEIGHT_BUF`] values): packed where
/// [`PairWeights::Packed`] applies, apart otherwise.
fn widen_pair<'b>(
    p: &WideConv<'_>,
    o: usize,
    nc: usize,
    l: &Layer,
    buf: &'b mut [i16],
) -> PairWeights<'b> {
    let per_oc = l.per_oc;
    #[cfg(not(eca_grasp_mve))]
    if nc == 2 && p.geometry.spec.in_c.is_multiple_of(4) {
        let buf = align_words(buf);
        // Each tap's run of `in_c` values, both channels', in `widen`'s order: value `at` of
        // channel `c` at `4 (at / 2) + 2 c + at % 2`.
        let mut at = 0;
        taps(l, |ky, kx| {
            let ic = p.geometry.spec.in_c;
            let run = |c| &p.weights[p.layout.index(&p.geometry.spec, c, ky, kx, 0)..][..ic];
            widen_pair_natural(run(o), run(o + 1), &mut buf[2 * at..2 * (at + ic)]);
            at += ic;
        });
        return PairWeights::Packed(&buf[..2 * per_oc]);
    }
    let (a, b) = buf.split_at_mut(per_oc);
    widen(p, o, l, a);
    let a: &[i16] = a;
    if nc == 2 {
        widen(p, o + 1, l, b);
        PairWeights::Apart([a, &b[..per_oc]])
    } else {
        PairWeights::Apart([a, a])
    }
}

/// Calls `f(ky, kx)` for each tap of the layer in [`widen`]'s order: per phase `(fy, fx)`
/// (row-major), `[jy][jx]` over its taps in input order.
#[inline(always)]
fn taps(l: &Layer, mut f: impl FnMut(usize, usize)) {
    let (ay, ax) = (&l.ay, &l.ax);
    for fy in 0..ay.phases() {
        for fx in 0..ax.phases() {
            for jy in 0..ay.count(fy) {
                let ky = ay.kernel_index(fy, jy);
                for jx in 0..ax.count(fx) {
                    f(ky, ax.kernel_index(fx, jx));
                }
            }
        }
    }
}

/// Channel `o`'s weights as int16 into `w`: per phase `(fy, fx)` (row-major), `[jy][jx][i]`
/// over its taps in input order.
fn widen(p: &WideConv<'_>, o: usize, l: &Layer, w: &mut [i16]) {
    let spec = &p.geometry.spec;
    let ic = spec.in_c;
    let mut at = 0;
    taps(l, |ky, kx| {
        let src = &p.weights[p.layout.index(spec, o, ky, kx, 0)..][..ic];
        for (d, &v) in w[at..at + ic].iter_mut().zip(src) {
            *d = i16::from(v);
        }
        at += ic;
    });
}
