//! AVX-512 VNNI Conv2d / ConvTranspose2d for the host (`std` on x86_64 only), bit-identical to
//! the reference.
//!
//! # Arithmetic
//!
//! `vpdpbusd` multiplies groups of four unsigned bytes by four signed bytes and adds the four
//! products to an int32 lane, without saturation (wrapping, like the reference). The input is
//! offset to unsigned, `u = q + 128` (`q ^ 0x80`), and the offset folded into the bias:
//!
//! `sum (q - zp) * w = sum u * w - (zp + 128) * sum w`
//!
//! so each output channel starts from `bias - (zp + 128) * sum w` and the inner loop is
//! `vpdpbusd` alone. Padding is the real value 0, i.e. `q = zp`: the input is copied once per
//! call into a padded buffer whose border holds `zp + 128`, where it contributes
//! `(zp + 128) * w - (zp + 128) * w = 0`, so every output pixel uses the full tap set of its
//! phase and the correction is the same for all of them. Input channels are padded to a
//! multiple of 4 (any value: their weights are 0), output channels to a multiple of 16 (zero
//! weights, lanes not stored). All int32 sums are wrapping, so the result equals the reference
//! accumulator modulo 2^32, i.e. exactly; the shared [`OutputStage`](crate::kernels::OutputStage)
//! requantizes it.
//!
//! # Layout
//!
//! Both convolutions use the phase decomposition of [`super::conv`]: an output pixel of phase
//! `(fy, fx)` reads `Jy x Jx` consecutive input pixels through a fixed set of taps (Conv2d: one
//! phase, all `k x k` taps; ConvTranspose2d with stride `s`: `s x s` phases, the stride-1 case
//! being a convolution with flipped taps). The weights of each phase are packed once per call as
//! `[oc / 16][jy][jx][ic / 4][16][4]` bytes, so that for one input row of the window the `Jx *
//! ic / 4` groups of four bytes are contiguous both in the padded input (HWC) and in the packed
//! weights. A register tile is [`PIXELS`] output pixels of one output row and phase times 32
//! output channels (16 zmm accumulators): per group, two weight vectors are loaded and each
//! pixel's four input bytes broadcast once. A whole tensor is padded once and its rows split
//! across threads with rayon; a streamed row ([`conv_rows`]) pads only the input rows it reads
//! (a window of `Jy` rows, kept per thread) and runs the same tiles on them.
//!
//! # Safety
//!
//! The crate root denies `unsafe`; this module is one of the three that allow it, and the only
//! one compiled on x86_64 (the others are Cortex-M only: `arm`, the `SMLAD` inline assembly, under
//! `cfg(eca_grasp_dsp)`, and `mve_asm`, the Helium assembly, under `cfg(eca_grasp_mve)`). The
//! `#[target_feature]` functions are only called after [`available`] detected AVX-512F and
//! AVX-512 VNNI at run time, and the micro-kernel checks, once per tile, that every offset it
//! reads through raw pointers lies inside the slices it was given.
#![allow(unsafe_code)]

use core::arch::x86_64::{
    __m512i, _mm512_add_epi32, _mm512_add_epi64, _mm512_and_si512, _mm512_cmpeq_epi32_mask,
    _mm512_cmpgt_epi32_mask, _mm512_cmplt_epi32_mask, _mm512_cvtepi32_epi8, _mm512_dpbusd_epi32,
    _mm512_loadu_si512, _mm512_mask_add_epi32, _mm512_mask_blend_epi32, _mm512_mask_mov_epi32,
    _mm512_max_epi32, _mm512_min_epi32, _mm512_mul_epi32, _mm512_set1_epi32, _mm512_set1_epi64,
    _mm512_slli_epi64, _mm512_sllv_epi32, _mm512_srai_epi32, _mm512_srai_epi64, _mm512_srav_epi32,
    _mm512_srli_epi64, _mm512_sub_epi32, _mm_storeu_si128,
};

use core::arch::x86_64::{_mm512_cvtepi8_epi32, _mm_loadu_si128};

use core::ops::Range;

use super::conv::{conv_row_pixels, Widened};
use super::phase::{axes, Axis};
use crate::kernels::{AddParams, ConvParams, Rows};
use crate::quant::Rescale;

/// Output channels per zmm register.
const LANES: usize = 16;
/// Output pixels per register tile.
const PIXELS: usize = 8;
/// Output-channel vectors per register tile.
const VECTORS: usize = 2;

/// True when the CPU has the instructions this module needs (AVX-512F and AVX-512 VNNI).
pub(super) fn available() -> bool {
    std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512vnni")
}

/// One phase `(fy, fx)`: its window and where its packed weights and biases start.
struct Phase {
    /// Window rows.
    jy: usize,
    /// Window columns.
    jx: usize,
    /// Offset of the phase's packed weights.
    w_off: usize,
    /// Bytes of packed weights per block of 16 output channels.
    block: usize,
}

/// The weights of one layer packed for `vpdpbusd`, with the corrected biases and the output
/// stage's vectors: built once when the layer is prepared ([`pack`]; held by its
/// [`ConvKernel`](crate::kernels::ConvKernel)), never per call.
pub(crate) struct Packed {
    /// Phases, `fy * phases_x + fx`.
    phases: Vec<Phase>,
    /// Packed weights of all phases.
    w: Vec<i8>,
    /// Corrected bias per phase and (padded) output channel: `bias - (zp + 128) * sum w`.
    bias: Vec<i32>,
    /// Output channels rounded up to 16.
    ocp: usize,
    /// Rescale per output channel.
    rescale: Vec<Rescale>,
    /// Per (padded) output channel: Q31 multiplier, left shift, right shift.
    mult: Vec<i32>,
    left: Vec<i32>,
    right: Vec<i32>,
}

impl Packed {
    /// Bytes it holds.
    pub(crate) fn bytes(&self) -> usize {
        self.w.len()
            + 4 * (self.bias.len() + self.mult.len() + self.left.len() + self.right.len())
            + core::mem::size_of::<Rescale>() * self.rescale.len()
            + core::mem::size_of::<Phase>() * self.phases.len()
    }
}

/// One call's state: the padded input (of the whole tensor, or of the window of one output
/// row) and the layer's packed weights.
struct Prepared<'a> {
    p: &'a ConvParams<'a>,
    ay: Axis,
    ax: Axis,
    /// Padded input, `u = q + 128`, border `zp + 128`.
    x: &'a [u8],
    /// Bytes per padded pixel (`in_c` rounded up to 4).
    c4: usize,
    /// Bytes per padded row.
    rs: usize,
    /// Row of `x` that holds input row 0 (may lie outside `x`: a window of one output row
    /// holds that row's inputs only) / padding before the first input column.
    pad_y: isize,
    pad_x: isize,
    /// The layer's packed weights.
    k: &'a Packed,
}

/// The padded input's layout for layer `p`: both axes, bytes per padded pixel and row, the
/// padding before the first input row and column, and the padded rows of the whole tensor.
struct Padding {
    ay: Axis,
    ax: Axis,
    c4: usize,
    rs: usize,
    pad_y: isize,
    pad_x: isize,
    rows: usize,
}

impl Padding {
    fn of(p: &ConvParams<'_>) -> Self {
        let g = p.geometry;
        let (ay, ax) = axes(p);
        let (ylo, yhi) = extent(&ay, g.output.h);
        let (xlo, xhi) = extent(&ax, g.output.w);
        let pw = (xhi.max(g.input.w as isize) - xlo) as usize;
        let c4 = g.input.c.div_ceil(4) * 4;
        Padding {
            ay,
            ax,
            c4,
            rs: pw * c4,
            pad_y: -ylo,
            pad_x: -xlo,
            rows: (yhi.max(g.input.h as isize) - ylo) as usize,
        }
    }

    /// The state of one call over the padded input `x`, whose row 0 holds input row `first`
    /// (the tensor's padding rows are before it: `-pad_y`).
    fn prepared<'a>(
        &self,
        p: &'a ConvParams<'a>,
        x: &'a [u8],
        first: isize,
        k: &'a Packed,
    ) -> Prepared<'a> {
        Prepared {
            p,
            ay: self.ay,
            ax: self.ax,
            x,
            c4: self.c4,
            rs: self.rs,
            pad_y: -first,
            pad_x: self.pad_x,
            k,
        }
    }

    /// Writes input row `src` (`None`: a padding row) as one padded row `dst` (`rs` bytes).
    fn fill_row(&self, p: &ConvParams<'_>, src: Option<&[i8]>, dst: &mut [u8]) {
        let border = (p.input_zero_point + 128) as u8;
        dst.fill(border);
        let Some(src) = src else { return };
        let ic = p.geometry.input.c;
        for (ix, q) in src.chunks_exact(ic).enumerate() {
            let d = (ix + self.pad_x as usize) * self.c4;
            for (d, &q) in dst[d..d + ic].iter_mut().zip(q) {
                *d = (q as u8) ^ 0x80;
            }
        }
    }
}

/// Input coordinates an axis reads: `(lo, hi)` over all outputs with taps (`lo..hi`).
fn extent(a: &Axis, n_out: usize) -> (isize, isize) {
    let (mut lo, mut hi) = (0isize, 0isize);
    for o in 0..n_out {
        let r = a.reach(o);
        if r.taps > 0 {
            lo = lo.min(r.start);
            hi = hi.max(r.start + r.taps as isize);
        }
    }
    (lo, hi)
}

/// Packs the weights of validated dense layer `p` (see [`Packed`]).
pub(crate) fn pack(p: &ConvParams<'_>) -> Packed {
    let g = p.geometry;
    let (ay, ax) = axes(p);
    let (k, ic, oc) = (g.spec.k, g.input.c, g.output.c);
    let ic4 = ic.div_ceil(4);
    let zp = p.input_zero_point;
    let nb = oc.div_ceil(LANES);
    let ocp = nb * LANES;
    let (npy, npx) = (ay.phases(), ax.phases());
    let mut phases = Vec::with_capacity(npy * npx);
    let mut w = Vec::new();
    let mut bias = vec![0i32; npy * npx * ocp];
    for fy in 0..npy {
        for fx in 0..npx {
            let (jy, jx) = (ay.phase_taps(fy), ax.phase_taps(fx));
            let block = jy * jx * ic4 * 4 * LANES;
            let w_off = w.len();
            w.resize(w_off + nb * block, 0i8);
            let bias = &mut bias[(fy * npx + fx) * ocp..][..ocp];
            for (o, bias) in bias.iter_mut().enumerate().take(oc) {
                let (b, lane) = (o / LANES, o % LANES);
                let mut sum = 0i32;
                for ty in 0..jy {
                    let ky = ay.tap(fy, jy, ty);
                    for tx in 0..jx {
                        let kx = ax.tap(fx, jx, tx);
                        let src = &p.weights[((o * k + ky) * k + kx) * ic..][..ic];
                        let dst = w_off + b * block + (ty * jx + tx) * ic4 * 4 * LANES;
                        for (i, &v) in src.iter().enumerate() {
                            w[dst + (i / 4) * 4 * LANES + lane * 4 + i % 4] = v;
                            sum = sum.wrapping_add(i32::from(v));
                        }
                    }
                }
                *bias = p.bias.get(o).wrapping_sub((zp + 128).wrapping_mul(sum));
            }
            phases.push(Phase {
                jy,
                jx,
                w_off,
                block,
            });
        }
    }
    Packed {
        phases,
        w,
        bias,
        ocp,
        rescale: (0..oc).map(|o| p.rescale(o)).collect(),
        mult: (0..ocp)
            .map(|o| if o < oc { p.rescale(o).multiplier } else { 0 })
            .collect(),
        left: (0..ocp)
            .map(|o| {
                if o < oc {
                    p.rescale(o).shift.clamp(0, 31)
                } else {
                    0
                }
            })
            .collect(),
        right: (0..ocp)
            .map(|o| {
                if o < oc {
                    (-p.rescale(o).shift).clamp(0, 31)
                } else {
                    0
                }
            })
            .collect(),
    }
}

/// The padded input of a whole tensor (`input`, validated for `p`).
fn pad_tensor(p: &ConvParams<'_>, pad: &Padding, input: &[i8]) -> Vec<u8> {
    let g = p.geometry;
    let row = g.input.w * g.input.c;
    let mut x = vec![0u8; pad.rows * pad.rs];
    for (y, dst) in x.chunks_exact_mut(pad.rs).enumerate() {
        let iy = y as isize - pad.pad_y;
        let src = (0..g.input.h as isize)
            .contains(&iy)
            .then(|| &input[iy as usize * row..][..row]);
        pad.fill_row(p, src, dst);
    }
    x
}

/// Runs a validated dense (transposed) convolution; the caller checked [`available`] (and
/// routes dilated convolutions to the int16 tiles: this kernel's padded rows assume
/// consecutive taps). `packed`: the layer's weights as [`pack`] packed them when it was
/// prepared; `None` (a kernel another backend prepared) packs them for this call.
pub(super) fn conv(
    p: &ConvParams<'_>,
    packed: Option<&Packed>,
    input: &[i8],
    output: &mut [i8],
    parallel: bool,
) {
    let g = p.geometry;
    debug_assert_eq!(g.spec.dilation, 1, "the VNNI kernel is dense-only");
    let row_len = g.output.w * g.output.c;
    if row_len == 0 {
        return;
    }
    assert!(
        available(),
        "AVX-512 VNNI kernel called on a CPU without it"
    );
    let own;
    let packed = match packed {
        Some(k) => k,
        None => {
            own = pack(p);
            &own
        }
    };
    let pad = Padding::of(p);
    let x = pad_tensor(p, &pad, input);
    let pr = pad.prepared(p, &x, -pad.pad_y, packed);
    let run = |(oy, row): (usize, &mut [i8])| {
        // SAFETY: `available()` was checked above, so the CPU supports the target features
        // `conv_row` is compiled for.
        unsafe { conv_row(&pr, oy, row) }
    };
    if parallel {
        use rayon::prelude::*;
        output.par_chunks_mut(row_len).enumerate().for_each(run);
    } else {
        output.chunks_mut(row_len).enumerate().for_each(run);
    }
}

std::thread_local! {
    /// The padded window of one output row ([`conv_rows`]), kept per thread.
    static WINDOW: core::cell::RefCell<Vec<u8>> = const { core::cell::RefCell::new(Vec::new()) };
}

/// Output row `oy` of validated dense layer `p` from the input rows of ring `rows` (the
/// streamed schedule's row), with the weights `k` packed when the layer was prepared: the
/// rows the output row reads are padded into a window (kept per thread, so no row allocates
/// once it has grown), then the tensor kernel's tiles run on it, on the calling thread (a
/// row split across two threads was slower: see the README's host speed section). The
/// caller checked [`available`] and the ring (`check_row`).
pub(super) fn conv_rows(
    p: &ConvParams<'_>,
    k: &Packed,
    rows: &Rows<'_>,
    oy: usize,
    row: &mut [i8],
) {
    let g = p.geometry;
    debug_assert_eq!(g.spec.dilation, 1, "the VNNI kernel is dense-only");
    let (ow, oc) = (g.output.w, g.output.c);
    if ow == 0 || oc == 0 {
        return;
    }
    assert!(
        available(),
        "AVX-512 VNNI kernel called on a CPU without it"
    );
    let pad = Padding::of(p);
    let ry = pad.ay.reach(oy);
    // Taken out of the thread's slot while in use (a caller's rayon thread waiting for other
    // work may run another row's call meanwhile, which then grows a window of its own).
    let mut x = WINDOW.with(|w| core::mem::take(&mut *w.borrow_mut()));
    x.clear();
    x.resize(ry.taps * pad.rs, 0);
    for (r, dst) in x.chunks_exact_mut(pad.rs).enumerate() {
        let iy = ry.start + r as isize;
        let src = (0..g.input.h as isize)
            .contains(&iy)
            .then(|| rows.row(iy as usize));
        pad.fill_row(p, src, dst);
    }
    // The window's row 0 is input row `ry.start`.
    let pr = pad.prepared(p, &x, ry.start, k);
    // SAFETY: `available()` was checked above, so the CPU supports the target features
    // `conv_row` is compiled for.
    unsafe { conv_row(&pr, oy, row) }
    WINDOW.with(|w| *w.borrow_mut() = x);
}

/// Output row `oy` (`out_w * out_c` values).
#[target_feature(enable = "avx512f,avx512vnni")]
unsafe fn conv_row(pr: &Prepared<'_>, oy: usize, row: &mut [i8]) {
    let g = pr.p.geometry;
    let spec = g.spec;
    let (ow, oc) = (g.output.w, g.output.c);
    let ry = pr.ay.reach(oy);
    let npx = pr.ax.phases();
    let nb = pr.k.ocp / LANES;
    for fx in 0..npx {
        let phase = &pr.k.phases[ry.phase * npx + fx];
        let bias = &pr.k.bias[(ry.phase * npx + fx) * pr.k.ocp..][..pr.k.ocp];
        // The outputs of this column phase: ox = ox0 + m * ostep, reading input columns
        // start(ox0) + m * istep onwards.
        let (ox0, ostep, istep) = if spec.transposed {
            let s = spec.stride;
            ((fx + s - spec.pad % s) % s, s, 1)
        } else {
            (0, 1, spec.stride)
        };
        if ox0 >= ow {
            continue;
        }
        let count = (ow - ox0).div_ceil(ostep);
        if phase.jy == 0 || phase.jx == 0 {
            // No taps: bias only.
            for m in 0..count {
                let ox = ox0 + m * ostep;
                for o in 0..oc {
                    row[ox * oc + o] = pr.p.output.requantize(pr.p.bias.get(o), pr.k.rescale[o]);
                }
            }
            continue;
        }
        let sy = (ry.start + pr.pad_y) as usize;
        let sx = (pr.ax.reach(ox0).start + pr.pad_x) as usize;
        let base = sy * pr.rs + sx * pr.c4;
        let xs = istep * pr.c4;
        let l = phase.jx * pr.c4 / 4;
        let mut b = 0;
        while b < nb {
            let nv = VECTORS.min(nb - b);
            let w = &pr.k.w[phase.w_off + b * phase.block..];
            let bias = &bias[b * LANES..];
            let mut m = 0;
            while m < count {
                let np = PIXELS.min(count - m);
                let x = &pr.x[base + m * xs..];
                let t = Tile {
                    xs,
                    rs: pr.rs,
                    jy: phase.jy,
                    l,
                    block: phase.block,
                    out_step: ostep * oc,
                    lanes: oc - b * LANES,
                };
                let out = &mut row[(ox0 + m * ostep) * oc + b * LANES..];
                let o0 = b * LANES;
                let rq = Requant {
                    mult: &pr.k.mult[o0..],
                    left: &pr.k.left[o0..],
                    right: &pr.k.right[o0..],
                    stage: pr.p.output,
                };
                macro_rules! go {
                    ($($n:literal)*) => {
                        match (np, nv) {
                            $(($n, 2) => tile::<$n, 2>(&t, x, w, bias, &rq, out),
                              ($n, _) => tile::<$n, 1>(&t, x, w, bias, &rq, out),)*
                            _ => unreachable!(),
                        }
                    };
                }
                go!(1 2 3 4 5 6 7 8);
                m += np;
            }
            b += nv;
        }
    }
}

/// Geometry of one register tile.
struct Tile {
    /// Bytes between consecutive output pixels' windows.
    xs: usize,
    /// Bytes per padded input row.
    rs: usize,
    /// Window rows.
    jy: usize,
    /// Four-byte groups per window row (`jx * in_c / 4`).
    l: usize,
    /// Bytes of packed weights per 16 output channels.
    block: usize,
    /// Output elements between consecutive pixels.
    out_step: usize,
    /// Output channels from the tile's first one to the last of the layer.
    lanes: usize,
}

/// The output stage of 16 channels: rescale parameters (from the tile's first channel) and
/// the clamp.
struct Requant<'a> {
    mult: &'a [i32],
    left: &'a [i32],
    right: &'a [i32],
    stage: crate::kernels::OutputStage,
}

/// `acc[i][v][lane] = bias + sum u * w` for pixel `i` (window at `x[i * xs..]`) and output
/// channel `16 v + lane` (weights at `w[v * block..]`).
#[target_feature(enable = "avx512f,avx512vnni")]
#[inline]
unsafe fn tile<const P: usize, const NV: usize>(
    t: &Tile,
    x: &[u8],
    w: &[i8],
    bias: &[i32],
    rq: &Requant<'_>,
    out: &mut [i8],
) {
    // Every read below is at most these offsets (exclusive).
    let x_end = (P - 1) * t.xs + (t.jy - 1) * t.rs + t.l * 4;
    let w_end = (NV - 1) * t.block + t.jy * t.l * 4 * LANES;
    assert!(x.len() >= x_end && w.len() >= w_end && bias.len() >= NV * LANES);
    assert!(rq.mult.len() >= NV * LANES && rq.left.len() >= NV * LANES);
    assert!(rq.right.len() >= NV * LANES);
    assert!(P <= PIXELS && NV <= VECTORS);
    let (xp, wp) = (x.as_ptr(), w.as_ptr());
    // SAFETY: `bias` holds at least NV * 16 values (checked above); unaligned loads.
    let bv: [__m512i; NV] = core::array::from_fn(|v| unsafe {
        _mm512_loadu_si512(bias.as_ptr().add(v * LANES).cast())
    });
    let mut acc = [bv; P];
    for ty in 0..t.jy {
        for q in 0..t.l {
            let wo = ty * t.l * 4 * LANES + q * 4 * LANES;
            // SAFETY: wo + (NV - 1) * block + 64 <= w_end <= w.len().
            let wv: [__m512i; NV] = core::array::from_fn(|v| unsafe {
                _mm512_loadu_si512(wp.add(v * t.block + wo).cast())
            });
            let xo = ty * t.rs + q * 4;
            for (i, acc) in acc.iter_mut().enumerate() {
                // SAFETY: i * xs + xo + 4 <= x_end <= x.len(); unaligned 4-byte read.
                let u = unsafe { core::ptr::read_unaligned(xp.add(i * t.xs + xo).cast::<i32>()) };
                let u = _mm512_set1_epi32(u);
                for v in 0..NV {
                    acc[v] = _mm512_dpbusd_epi32(acc[v], u, wv[v]);
                }
            }
        }
    }
    // SAFETY (all loads): each of the three slices holds at least NV * 16 values (checked).
    let mult: [__m512i; NV] = core::array::from_fn(|v| unsafe {
        _mm512_loadu_si512(rq.mult.as_ptr().add(v * LANES).cast())
    });
    let left: [__m512i; NV] = core::array::from_fn(|v| unsafe {
        _mm512_loadu_si512(rq.left.as_ptr().add(v * LANES).cast())
    });
    let right: [__m512i; NV] = core::array::from_fn(|v| unsafe {
        _mm512_loadu_si512(rq.right.as_ptr().add(v * LANES).cast())
    });
    for (i, acc) in acc.iter().enumerate() {
        for v in 0..NV {
            let q = requantize(acc[v], mult[v], left[v], right[v], rq.stage);
            let mut bytes = [0i8; LANES];
            // SAFETY: `bytes` is 16 bytes; unaligned store.
            unsafe { _mm_storeu_si128(bytes.as_mut_ptr().cast(), q) };
            let n = t.lanes.saturating_sub(v * LANES);
            let o = i * t.out_step + v * LANES;
            if n >= LANES {
                out[o..o + LANES].copy_from_slice(&bytes);
            } else {
                out[o..o + n].copy_from_slice(&bytes[..n]);
            }
        }
    }
}

/// [`OutputStage::requantize`](crate::kernels::OutputStage::requantize) of 16 accumulators
/// (`left = clamp(shift, 0, 31)`, `right = clamp(-shift, 0, 31)`), lane for lane the same
/// integer steps as [`crate::quant::multiply_by_quantized_multiplier`]; the int8 results in
/// the low 16 bytes.
#[target_feature(enable = "avx512f")]
#[inline]
fn requantize(
    acc: __m512i,
    mult: __m512i,
    left: __m512i,
    right: __m512i,
    stage: crate::kernels::OutputStage,
) -> core::arch::x86_64::__m128i {
    clamp_stage(
        multiply_by_quantized_multiplier(acc, mult, left, right),
        stage,
    )
}

/// [`crate::quant::multiply_by_quantized_multiplier`] of 16 lanes (`left = clamp(shift, 0,
/// 31)`, `right = clamp(-shift, 0, 31)`), the same integer steps lane for lane.
#[target_feature(enable = "avx512f")]
#[inline]
fn multiply_by_quantized_multiplier(
    acc: __m512i,
    mult: __m512i,
    left: __m512i,
    right: __m512i,
) -> __m512i {
    // x << left, wrapping
    let x = _mm512_sllv_epi32(acc, left);
    // SaturatingRoundingDoublingHighMul: trunc((ab + nudge) / 2^31) = (ab + 2^30) >> 31 for
    // both signs of ab (the nudge is 2^30 for ab >= 0 and 1 - 2^30 for ab < 0, and truncating
    // a negative value is flooring it after adding 2^31 - 1), except MIN * MIN -> MAX.
    let half = _mm512_set1_epi64(1 << 30);
    let even = _mm512_srai_epi64::<31>(_mm512_add_epi64(_mm512_mul_epi32(x, mult), half));
    let odd = _mm512_mul_epi32(_mm512_srli_epi64::<32>(x), _mm512_srli_epi64::<32>(mult));
    let odd = _mm512_srai_epi64::<31>(_mm512_add_epi64(odd, half));
    let high = _mm512_mask_blend_epi32(0xAAAA, even, _mm512_slli_epi64::<32>(odd));
    let min = _mm512_set1_epi32(i32::MIN);
    let both_min = _mm512_cmpeq_epi32_mask(x, min) & _mm512_cmpeq_epi32_mask(mult, min);
    let high = _mm512_mask_mov_epi32(high, both_min, _mm512_set1_epi32(i32::MAX));
    // RoundingDivideByPOT(high, right)
    let one = _mm512_set1_epi32(1);
    let mask = _mm512_sub_epi32(_mm512_sllv_epi32(one, right), one);
    let remainder = _mm512_and_si512(high, mask);
    let negative = _mm512_cmplt_epi32_mask(high, _mm512_set1_epi32(0));
    let threshold = _mm512_mask_add_epi32(
        _mm512_srai_epi32::<1>(mask),
        negative,
        _mm512_srai_epi32::<1>(mask),
        one,
    );
    let up = _mm512_cmpgt_epi32_mask(remainder, threshold);
    let shifted = _mm512_srav_epi32(high, right);
    _mm512_mask_add_epi32(shifted, up, shifted, one)
}

/// `clamp(zero_point.saturating_add(r), min, max)` of 16 lanes, as int8 in the low 16 bytes.
#[target_feature(enable = "avx512f")]
#[inline]
fn clamp_stage(r: __m512i, stage: crate::kernels::OutputStage) -> core::arch::x86_64::__m128i {
    // zero_point.saturating_add(r), then the clamp: |zero_point| <= 128 and the clamp is
    // inside -128..=127, so clamping r to +-2^20 first gives the same result without overflow.
    let bound = 1 << 20;
    let r = _mm512_max_epi32(
        _mm512_min_epi32(r, _mm512_set1_epi32(bound)),
        _mm512_set1_epi32(-bound),
    );
    let v = _mm512_add_epi32(r, _mm512_set1_epi32(stage.zero_point));
    let v = _mm512_max_epi32(
        _mm512_min_epi32(v, _mm512_set1_epi32(stage.max)),
        _mm512_set1_epi32(stage.min),
    );
    _mm512_cvtepi32_epi8(v)
}

/// The element-wise addition ([`AddParams`], validated) `out[i] = a[i] + b[i]`, 16 elements
/// per step; the caller checked [`available`].
pub(super) fn add(p: &AddParams, a: &[i8], b: &[i8], out: &mut [i8]) {
    assert!(available(), "AVX-512 kernel called on a CPU without it");
    let n = out.len().min(a.len()).min(b.len());
    let mut i = 0;
    while i + LANES <= n {
        let (x, y) = (&a[i..i + LANES], &b[i..i + LANES]);
        // SAFETY: `available()` was checked above; both slices hold 16 values.
        let z = unsafe { add16(p, x, y) };
        out[i..i + LANES].copy_from_slice(&z);
        i += LANES;
    }
    for j in i..n {
        out[j] = p.finish(p.term_a(a[j]), p.term_b(b[j]));
    }
}

/// [`add`] in place (`a = a + b`).
pub(super) fn add_in_place(p: &AddParams, a: &mut [i8], b: &[i8]) {
    assert!(available(), "AVX-512 kernel called on a CPU without it");
    let n = a.len().min(b.len());
    let mut i = 0;
    while i + LANES <= n {
        // SAFETY: `available()` was checked above; both slices hold 16 values.
        let z = unsafe { add16(p, &a[i..i + LANES], &b[i..i + LANES]) };
        a[i..i + LANES].copy_from_slice(&z);
        i += LANES;
    }
    for j in i..n {
        a[j] = p.finish(p.term_a(a[j]), p.term_b(b[j]));
    }
}

/// 16 outputs of the addition from 16 values of each input.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn add16(p: &AddParams, a: &[i8], b: &[i8]) -> [i8; LANES] {
    assert!(a.len() >= LANES && b.len() >= LANES);
    let term = |x: &[i8], zp: i32, r: Rescale| {
        // SAFETY: `x` holds at least 16 bytes (checked above); unaligned load.
        let q = _mm512_cvtepi8_epi32(unsafe { _mm_loadu_si128(x.as_ptr().cast()) });
        let d = _mm512_sub_epi32(q, _mm512_set1_epi32(zp));
        let d = _mm512_sllv_epi32(d, _mm512_set1_epi32(p.left_shift));
        multiply_by_quantized_multiplier(
            d,
            _mm512_set1_epi32(r.multiplier),
            _mm512_set1_epi32(r.shift.clamp(0, 31)),
            _mm512_set1_epi32((-r.shift).clamp(0, 31)),
        )
    };
    let sum = _mm512_add_epi32(term(a, p.a_zero_point, p.a), term(b, p.b_zero_point, p.b));
    let r = p.rescale;
    let q = requantize(
        sum,
        _mm512_set1_epi32(r.multiplier),
        _mm512_set1_epi32(r.shift.clamp(0, 31)),
        _mm512_set1_epi32((-r.shift).clamp(0, 31)),
        p.output,
    );
    let mut out = [0i8; LANES];
    // SAFETY: `out` is 16 bytes; unaligned store.
    unsafe { _mm_storeu_si128(out.as_mut_ptr().cast(), q) };
    out
}

/// True when the CPU has AVX2: the int16 tiles' dot products ([`tiles_row`]) then run as
/// 256-bit `vpmaddwd`.
pub(super) fn avx2() -> bool {
    std::is_x86_feature_detected!("avx2")
}

/// Output pixels `pixels` of row `oy` on the int16 tiles with the dot-product micro-kernel
/// ([`super::conv::conv_row_pixels`]; `row` is the whole output row), compiled for AVX2 where
/// the CPU has it ([`avx2`]), else for the baseline: the same Rust code either way, hence the
/// same bytes.
#[allow(clippy::too_many_arguments)]
pub(super) fn tiles_row(
    p: &ConvParams<'_>,
    input: &Rows<'_>,
    oy: usize,
    row: &mut [i8],
    pixels: Range<usize>,
    tile: usize,
    xbuf: &mut [i16],
    wbuf: &mut [i16],
    packed: Option<&Widened>,
) {
    if avx2() {
        // SAFETY: the CPU has AVX2 (detected at run time just above), the only target feature
        // `tiles_row_avx2` is compiled for; it is otherwise safe Rust.
        unsafe { tiles_row_avx2(p, input, oy, row, pixels, tile, xbuf, wbuf, packed) }
    } else {
        conv_row_pixels::<false>(p, input, oy, row, pixels, tile, xbuf, wbuf, packed);
    }
}

/// [`tiles_row`]'s AVX2 copy (the kernel inlined, then compiled with AVX2 enabled).
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2")]
fn tiles_row_avx2(
    p: &ConvParams<'_>,
    input: &Rows<'_>,
    oy: usize,
    row: &mut [i8],
    pixels: Range<usize>,
    tile: usize,
    xbuf: &mut [i16],
    wbuf: &mut [i16],
    packed: Option<&Widened>,
) {
    conv_row_pixels::<false>(p, input, oy, row, pixels, tile, xbuf, wbuf, packed);
}

#[cfg(test)]
mod tests {
    use super::super::test_layer::TestLayer;
    use super::*;
    use crate::graph::{ConvSpec, Shape};
    use crate::kernels::{Backend, OutputStage, Reference};

    /// [`conv_rows`] through a ring of the rows one output row reads (the other slots hold
    /// other rows' values) against the reference's whole tensor: plain, strided and
    /// transposed convolutions (stride 2 and 3, whose first and last rows read fewer input
    /// rows than the window holds), with output channels not a multiple of 16 and input
    /// channels not of 4.
    #[test]
    fn window_rows_equal_the_reference() {
        if !available() {
            return;
        }
        let specs = [
            (false, 3, 1, 1, 0, 13, 20),
            (false, 4, 2, 1, 0, 16, 33),
            (false, 9, 1, 4, 0, 3, 16),
            (true, 4, 2, 1, 1, 24, 20),
            (true, 9, 3, 3, 2, 8, 17),
        ];
        let mut rng = crate::rng::Rng::new(0x5EED_0F01);
        for (transposed, k, stride, pad, out_pad, in_c, out_c) in specs {
            let spec = ConvSpec {
                transposed,
                in_c,
                out_c,
                k,
                stride,
                pad,
                out_pad,
                dilation: 1,
            };
            let layer = TestLayer::new(spec, Shape::new(in_c, 9, 37), &mut rng, 20000, -7, 4);
            let (g, input, p) = (layer.geometry, &layer.input, layer.params());
            let mut want = vec![0i8; g.output_len()];
            Reference::conv(&p, input, &mut want).unwrap();
            let packed = pack(&p);
            let (ay, _) = axes(&p);
            let rl = g.input.w * in_c;
            let slots = ay.max_taps() + 1;
            let ol = g.output.w * out_c;
            let mut got = vec![0x55i8; g.output_len()];
            let mut ring = vec![0i8; slots * rl];
            for (oy, row) in got.chunks_mut(ol).enumerate() {
                // Other rows' values everywhere, then the rows this output row reads.
                for v in ring.iter_mut() {
                    *v = rng.i8();
                }
                let r = ay.reach(oy);
                for iy in r.start.max(0)..(r.start + r.taps as isize).min(g.input.h as isize) {
                    let iy = iy as usize;
                    let at = (iy % slots) * rl;
                    ring[at..at + rl].copy_from_slice(&input[iy * rl..][..rl]);
                }
                let rows = Rows::ring(&ring, rl, slots).unwrap();
                conv_rows(&p, &packed, &rows, oy, row);
            }
            assert_eq!(got, want, "{spec:?}");
        }
    }

    /// The vector output stage against the scalar one on edge and pseudo-random accumulators,
    /// multipliers (incl. negative and `i32::MIN`), every accepted shift and random stages.
    #[test]
    fn vector_requantize_matches_scalar() {
        if !available() {
            return;
        }
        let mut rng = crate::rng::Rng::new(0x9E37_79B9_7F4A_7C15);
        let mut next = move || rng.next_u64() as i32;
        let edges = [
            i32::MIN,
            i32::MIN + 1,
            -1,
            0,
            1,
            i32::MAX - 1,
            i32::MAX,
            1 << 30,
        ];
        let mut checked = 0usize;
        for shift in crate::quant::SHIFT_MIN..=crate::quant::SHIFT_MAX {
            for round in 0..64 {
                let pick = |r: i32, i: usize| match (round + i) % 3 {
                    0 => edges[(r as u32 as usize + i) % edges.len()],
                    _ => r >> (r as u32 % 24),
                };
                let acc: [i32; LANES] = core::array::from_fn(|i| pick(next(), i));
                let mult: [i32; LANES] = core::array::from_fn(|i| pick(next(), i));
                let zp = next().rem_euclid(256) - 128;
                let lo = next().rem_euclid(256) - 128;
                let hi = lo + next().rem_euclid(128 - lo);
                let stage = OutputStage {
                    zero_point: zp,
                    min: lo,
                    max: hi,
                };
                let load = |a: &[i32; LANES]| {
                    // SAFETY: `a` is 16 int32; unaligned load.
                    unsafe { _mm512_loadu_si512(a.as_ptr().cast()) }
                };
                let (l, r) = ([shift.clamp(0, 31); LANES], [(-shift).clamp(0, 31); LANES]);
                // SAFETY: `available()` returned true, so AVX-512F is present.
                let q = unsafe { requantize(load(&acc), load(&mult), load(&l), load(&r), stage) };
                let mut got = [0i8; LANES];
                // SAFETY: `got` is 16 bytes; unaligned store.
                unsafe { _mm_storeu_si128(got.as_mut_ptr().cast(), q) };
                for j in 0..LANES {
                    let want = stage.requantize(acc[j], Rescale::new(mult[j], shift));
                    assert_eq!(
                        got[j], want,
                        "acc {} mult {} shift {shift}",
                        acc[j], mult[j]
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked > 0);
    }
}
