//! Fallback output-row kernels of the optimized Conv2d and ConvTranspose2d that need no
//! buffers at all (int8 operands widened in registers); used on targets without a heap when a
//! layer is too large for the stack tiles of [`super::conv`].

use super::dot::{dot1, dot4};
use crate::kernels::{ConvParams, Rows};
use crate::quant::Rescale;

/// Output channels computed together (sharing each loaded input value).
const OC_BLOCK: usize = 4;

/// Taps `t` in `lo..hi` with `0 <= base + t * d - pad < n` (for a kernel of `k` taps spaced
/// `d` apart).
#[inline(always)]
fn valid_taps(base: usize, pad: usize, k: usize, d: usize, n: usize) -> (usize, usize) {
    let lo = pad.saturating_sub(base).div_ceil(d).min(k);
    let hi = (n + pad).saturating_sub(base).div_ceil(d).min(k);
    (lo, hi.max(lo))
}

/// Bias and rescale of output channels `ob..ob + OC_BLOCK`.
#[inline(always)]
fn block_params(p: &ConvParams<'_>, ob: usize) -> ([i32; OC_BLOCK], [Rescale; OC_BLOCK]) {
    let mut bias = [0i32; OC_BLOCK];
    let mut rescale = [Rescale::ZERO; OC_BLOCK];
    for j in 0..OC_BLOCK {
        bias[j] = p.bias.get(ob + j);
        rescale[j] = p.rescale(ob + j);
    }
    (bias, rescale)
}

/// What one output row of a Conv2d reads, as runs of contiguous input values, one dot product
/// each: the whole valid part of a kernel row when dense, one tap otherwise.
#[derive(Clone, Copy)]
struct TapRuns {
    k: usize,
    s: usize,
    pad: usize,
    d: usize,
    iw: usize,
    ic: usize,
    per_ky: usize,
    oy: usize,
}

impl TapRuns {
    /// Calls `f(input offset, weight offset within the channel, length)` for every run of
    /// output pixel `ox` in kernel row `ky` (a valid one).
    #[inline(always)]
    fn each(&self, rows: &Rows<'_>, ox: usize, ky: usize, mut f: impl FnMut(usize, usize, usize)) {
        let (k, s, pad, d, ic) = (self.k, self.s, self.pad, self.d, self.ic);
        let (kx0, kx1) = valid_taps(ox * s, pad, k, d, self.iw);
        if kx1 == kx0 {
            return;
        }
        let base = rows.start(self.oy * s + ky * d - pad);
        if d == 1 {
            let ix0 = ox * s + kx0 - pad;
            f(
                base + ix0 * ic,
                ky * self.per_ky + kx0 * ic,
                (kx1 - kx0) * ic,
            );
        } else {
            for kx in kx0..kx1 {
                let ix = ox * s + kx * d - pad;
                f(base + ix * ic, ky * self.per_ky + kx * ic, ic);
            }
        }
    }
}

/// Output row `oy` of a Conv2d (`row` is `out_w * out_c` values). Dense kernels take one dot
/// product per kernel row (`k * in_c` contiguous values), dilated ones one per tap.
pub(super) fn conv2d_row(p: &ConvParams<'_>, rows: &Rows<'_>, oy: usize, row: &mut [i8]) {
    let input = rows.data();
    let g = p.geometry;
    let (k, s, pad, d) = (g.spec.k, g.spec.stride, g.spec.pad, g.spec.dilation);
    let (ih, iw, ic) = (g.input.h, g.input.w, g.input.c);
    let (ow, oc) = (g.output.w, g.output.c);
    let zp = p.input_zero_point as i16;
    let (ky0, ky1) = valid_taps(oy * s, pad, k, d, ih);
    let per_ky = k * ic;
    let per_oc = k * per_ky;
    let w = p.weights;
    let tap_runs = TapRuns {
        k,
        s,
        pad,
        d,
        iw,
        ic,
        per_ky,
        oy,
    };
    let mut ob = 0;
    while ob + OC_BLOCK <= oc {
        let (bias, rescale) = block_params(p, ob);
        for ox in 0..ow {
            let mut acc = bias;
            for ky in ky0..ky1 {
                tap_runs.each(rows, ox, ky, |xo, wk, n| {
                    let wo = ob * per_oc + wk;
                    dot4(
                        &mut acc,
                        &input[xo..xo + n],
                        zp,
                        [
                            &w[wo..],
                            &w[wo + per_oc..],
                            &w[wo + 2 * per_oc..],
                            &w[wo + 3 * per_oc..],
                        ],
                    );
                });
            }
            let out = &mut row[ox * oc + ob..ox * oc + ob + OC_BLOCK];
            for j in 0..OC_BLOCK {
                out[j] = p.output.requantize(acc[j], rescale[j]);
            }
        }
        ob += OC_BLOCK;
    }
    for o in ob..oc {
        let (bias, rescale) = (p.bias.get(o), p.rescale(o));
        for ox in 0..ow {
            let mut acc = bias;
            for ky in ky0..ky1 {
                tap_runs.each(rows, ox, ky, |xo, wk, n| {
                    let wo = o * per_oc + wk;
                    acc = acc.wrapping_add(dot1(&input[xo..xo + n], zp, &w[wo..]));
                });
            }
            row[ox * oc + o] = p.output.requantize(acc, rescale);
        }
    }
}

/// The stride phase of output coordinate `o`: the first tap `t0 = (o + p) mod s` and the
/// input coordinate `(o + p - t0) / s` it reads; tap `t0 + j * s` reads input `i0 - j`.
#[inline(always)]
fn phase(o: usize, pad: usize, s: usize) -> (usize, usize) {
    let t = o + pad;
    (t % s, t / s)
}

/// Output row `oy` of a ConvTranspose2d (`row` is `out_w * out_c` values).
pub(super) fn conv_transpose2d_row(p: &ConvParams<'_>, rows: &Rows<'_>, oy: usize, row: &mut [i8]) {
    let input = rows.data();
    let g = p.geometry;
    let (k, s, pad) = (g.spec.k, g.spec.stride, g.spec.pad);
    let (ih, iw, ic) = (g.input.h, g.input.w, g.input.c);
    let (ow, oc) = (g.output.w, g.output.c);
    let zp = p.input_zero_point as i16;
    let per_oc = k * k * ic;
    let w = p.weights;
    // Taps of this row: ky = ky0 + j * s reads input row iy0 - j (while ky < k and iy >= 0);
    // rows past the input (iy >= ih) are skipped.
    let (ky0, iy0) = phase(oy, pad, s);
    let mut ob = 0;
    while ob + OC_BLOCK <= oc {
        let (bias, rescale) = block_params(p, ob);
        for ox in 0..ow {
            let (kx0, ix0) = phase(ox, pad, s);
            let mut acc = bias;
            let (mut ky, mut iy) = (ky0, iy0 as isize);
            while ky < k && iy >= 0 {
                if (iy as usize) < ih {
                    let (mut kx, mut ix) = (kx0, ix0 as isize);
                    while kx < k && ix >= 0 {
                        if (ix as usize) < iw {
                            let xo = rows.start(iy as usize) + ix as usize * ic;
                            let wo = ob * per_oc + (ky * k + kx) * ic;
                            dot4(
                                &mut acc,
                                &input[xo..xo + ic],
                                zp,
                                [
                                    &w[wo..],
                                    &w[wo + per_oc..],
                                    &w[wo + 2 * per_oc..],
                                    &w[wo + 3 * per_oc..],
                                ],
                            );
                        }
                        kx += s;
                        ix -= 1;
                    }
                }
                ky += s;
                iy -= 1;
            }
            let out = &mut row[ox * oc + ob..ox * oc + ob + OC_BLOCK];
            for j in 0..OC_BLOCK {
                out[j] = p.output.requantize(acc[j], rescale[j]);
            }
        }
        ob += OC_BLOCK;
    }
    for o in ob..oc {
        let (bias, rescale) = (p.bias.get(o), p.rescale(o));
        for ox in 0..ow {
            let (kx0, ix0) = phase(ox, pad, s);
            let mut acc = bias;
            let (mut ky, mut iy) = (ky0, iy0 as isize);
            while ky < k && iy >= 0 {
                if (iy as usize) < ih {
                    let (mut kx, mut ix) = (kx0, ix0 as isize);
                    while kx < k && ix >= 0 {
                        if (ix as usize) < iw {
                            let xo = rows.start(iy as usize) + ix as usize * ic;
                            let wo = o * per_oc + (ky * k + kx) * ic;
                            acc = acc.wrapping_add(dot1(&input[xo..xo + ic], zp, &w[wo..]));
                        }
                        kx += s;
                        ix -= 1;
                    }
                }
                ky += s;
                iy -= 1;
            }
            row[ox * oc + o] = p.output.requantize(acc, rescale);
        }
    }
}
