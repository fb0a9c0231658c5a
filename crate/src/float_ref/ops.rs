//! The f32 kernels: convolution and transposed convolution as tiled im2col + sgemm, ECA and
//! addition, parallel with rayon.
//!
//! Both convolution kinds reduce to one primitive, a *phase*: a stride-`stride` correlation
//!
//! `out[o][oy0 + os*qy][ox0 + os*qx] = sum_{c,jy,jx} w[o][c][jy][jx] * in[c][qy*stride + off_y + jy][qx*stride + off_x + jx]`
//!
//! with zeros outside the input. A `Conv2d` is one phase (`off = -pad`, `os = 1`). A
//! `ConvTranspose2d` of stride `s` is `s * s` stride-1 phases, one per output residue
//! `(oy + pad) mod s`: output `o` receives kernel taps `kk = ph + s*j` from input
//! `i = (o + pad) div s - j`, so each phase is a small ordinary correlation with its own
//! sub-kernel (taps reversed). Every product of the PyTorch definition is computed exactly
//! once; nothing is multiplied by inserted zeros.
//!
//! A phase runs in one of two GEMM forms, chosen by its depth:
//!
//! - **im2col** (shallow layers, e.g. conv1 with 4 input channels): columns over
//!   `(c, jy, jx)`, one GEMM `[out_c, in_c*kh*kw] x [in_c*kh*kw, pixels]`.
//! - **stacked** (deep layers): columns over `(c, jy)` only, on a row `Wq = qw + taps - 1`
//!   wide, and the horizontal taps stacked into the GEMM's M dimension:
//!   `P[(a, o)] = W_a[o] . R` with M = `taps * out_c`; then
//!   `out[o][y][x] = sum_a P[(a, o)][y][x + a]`. The input is expanded `kh` times instead of
//!   `kh * kw` times and sgemm's packing is amortised over a large M, which is what limits
//!   a `[32 x K] x [K x N]` product.

use ndarray::linalg::general_mat_mul;
use ndarray::{ArrayView2, ArrayViewMut2, ShapeBuilder};
use rayon::prelude::*;
use std::vec;
use std::vec::Vec;

use crate::graph::{ConvSpec, Shape};

/// Most elements of one tile's buffers (column matrix plus stacked GEMM result; 8 MiB of
/// f32): with one tile in flight per thread, the buffers stay far below 64 MB whatever the
/// layer.
pub(crate) const TILE_BUDGET: usize = 2 << 20;

/// Fewest tiles a phase is cut into when it has enough rows, so both cores get work.
const MIN_TILES: usize = 8;

/// Smallest column depth `in_c * kh` for the stacked form; shallower phases use im2col.
const STACK_MIN_DEPTH: usize = 32;

/// One strided correlation writing a sub-grid of the output (see the module docs).
#[derive(Clone, Debug)]
pub(crate) struct Phase {
    kh: usize,
    kw: usize,
    stride: usize,
    off_y: isize,
    off_x: isize,
    /// Output grid of the phase.
    qh: usize,
    qw: usize,
    /// Where the grid lands in the output.
    oy0: usize,
    ox0: usize,
    os: usize,
    form: Form,
}

/// How a phase is computed.
#[derive(Clone, Debug)]
enum Form {
    /// Weights `[out_c, in_c * kh * kw]`.
    Im2col(Vec<f32>),
    /// One entry per horizontal residue `bx` (`jx = stride * a + bx`).
    Stacked(Vec<XResidue>),
}

/// The horizontal taps `jx = stride * a + bx`, `a < taps`, of a stacked phase.
#[derive(Clone, Debug)]
struct XResidue {
    bx: usize,
    taps: usize,
    /// Weights `[(a, o), (c, jy)]`: `[taps * out_c, in_c * kh]`.
    w: Vec<f32>,
}

impl Phase {
    /// Chooses the form and lays out the phase's weight `w` (`[out_c, in_c, kh, kw]`).
    fn with_weights(mut self, w: &[f32], ic: usize, oc: usize) -> Phase {
        let (kh, kw, st) = (self.kh, self.kw, self.stride.max(1));
        self.form = if ic * kh >= STACK_MIN_DEPTH && kw > 1 {
            Form::Stacked(
                (0..st.min(kw))
                    .map(|bx| {
                        let taps = (kw - 1 - bx) / st + 1;
                        let mut v = Vec::with_capacity(taps * oc * ic * kh);
                        for a in 0..taps {
                            for o in 0..oc {
                                for c in 0..ic {
                                    for jy in 0..kh {
                                        v.push(w[((o * ic + c) * kh + jy) * kw + st * a + bx]);
                                    }
                                }
                            }
                        }
                        XResidue { bx, taps, w: v }
                    })
                    .collect(),
            )
        } else {
            Form::Im2col(w.to_vec())
        };
        self
    }

    /// Output rows per tile so that the tile's buffers stay within [`TILE_BUDGET`].
    fn rows_per_tile(&self, ic: usize, oc: usize) -> usize {
        let per_row = match &self.form {
            Form::Im2col(_) => ic * self.kh * self.kw * self.qw + oc * self.qw,
            Form::Stacked(res) => res
                .iter()
                .map(|r| (ic * self.kh + r.taps * oc) * (self.qw + r.taps - 1))
                .max()
                .unwrap_or(0),
        };
        let by_budget = TILE_BUDGET / per_row.max(1);
        by_budget.min(self.qh.div_ceil(MIN_TILES)).max(1)
    }
}

/// A convolution (plain or transposed) ready to run on a fixed input shape.
#[derive(Clone, Debug)]
pub(crate) struct ConvPlan {
    phases: Vec<Phase>,
    in_shape: Shape,
    out_shape: Shape,
    bias: Vec<f32>,
    relu: bool,
}

/// One axis of a transposed-convolution phase.
struct AxisPhase {
    /// First output index of the phase.
    o0: usize,
    /// Number of outputs of the phase.
    nq: usize,
    /// Input offset: output `q` reads inputs `q + off + j`.
    off: isize,
    /// Kernel index for each tap `j`.
    taps: Vec<usize>,
}

fn axis_phase(ph: usize, k: usize, s: usize, p: usize, n_out: usize) -> AxisPhase {
    let o0 = (ph + s - p % s) % s;
    let nq = if o0 < n_out {
        (n_out - o0).div_ceil(s)
    } else {
        0
    };
    let kph = if ph < k { (k - ph).div_ceil(s) } else { 0 };
    let b0 = (o0 + p) / s;
    let off = b0 as isize - (kph as isize - 1);
    let taps = (0..kph).map(|j| ph + s * (kph - 1 - j)).collect();
    AxisPhase { o0, nq, off, taps }
}

impl ConvPlan {
    /// Plans `spec` on an input of `in_shape` producing `out_shape`. `weight` is in PyTorch
    /// layout (`[out, in, k, k]`, or `[in, out, k, k]` when transposed) and `bias` has
    /// `out_c` entries; the caller has checked both lengths and the shapes.
    pub(crate) fn new(
        spec: &ConvSpec,
        in_shape: Shape,
        out_shape: Shape,
        weight: &[f32],
        bias: &[f32],
        relu: bool,
    ) -> ConvPlan {
        let (ic, oc, k, s) = (spec.in_c, spec.out_c, spec.k, spec.stride.max(1));
        let phases = if !spec.transposed {
            vec![Phase {
                kh: k,
                kw: k,
                stride: s,
                off_y: -(spec.pad as isize),
                off_x: -(spec.pad as isize),
                qh: out_shape.h,
                qw: out_shape.w,
                oy0: 0,
                ox0: 0,
                os: 1,
                form: Form::Im2col(Vec::new()),
            }
            .with_weights(weight, ic, oc)]
        } else {
            let mut phases = Vec::with_capacity(s * s);
            for py in 0..s {
                let ay = axis_phase(py, k, s, spec.pad, out_shape.h);
                for px in 0..s {
                    let ax = axis_phase(px, k, s, spec.pad, out_shape.w);
                    let (kh, kw) = (ay.taps.len(), ax.taps.len());
                    let mut w = Vec::with_capacity(oc * ic * kh * kw);
                    for o in 0..oc {
                        for c in 0..ic {
                            for &ty in &ay.taps {
                                for &tx in &ax.taps {
                                    w.push(weight[((c * oc + o) * k + ty) * k + tx]);
                                }
                            }
                        }
                    }
                    let phase = Phase {
                        kh,
                        kw,
                        stride: 1,
                        off_y: ay.off,
                        off_x: ax.off,
                        qh: ay.nq,
                        qw: ax.nq,
                        oy0: ay.o0,
                        ox0: ax.o0,
                        os: s,
                        form: Form::Im2col(Vec::new()),
                    };
                    phases.push(phase.with_weights(&w, ic, oc));
                }
            }
            phases
        };
        ConvPlan {
            phases,
            in_shape,
            out_shape,
            bias: bias.to_vec(),
            relu,
        }
    }

    /// Runs the convolution on `input` (`in_shape.len()` elements), returning the output.
    pub(crate) fn run(&self, input: &[f32]) -> Vec<f32> {
        let mut jobs = Vec::new();
        for (pi, ph) in self.phases.iter().enumerate() {
            if ph.qh == 0 || ph.qw == 0 {
                continue;
            }
            let rows = ph.rows_per_tile(self.in_shape.c, self.out_shape.c);
            let mut r0 = 0;
            while r0 < ph.qh {
                let r1 = (r0 + rows).min(ph.qh);
                jobs.push((pi, r0, r1));
                r0 = r1;
            }
        }
        let tiles: Vec<Vec<f32>> = jobs
            .par_iter()
            .map(|&(pi, r0, r1)| self.tile(input, &self.phases[pi], r0, r1))
            .collect();
        let (oh, ow) = (self.out_shape.h, self.out_shape.w);
        let mut out = vec![0f32; self.out_shape.len()];
        if oh * ow == 0 {
            return out;
        }
        out.par_chunks_mut(oh * ow)
            .enumerate()
            .for_each(|(o, plane)| {
                for (&(pi, r0, r1), buf) in jobs.iter().zip(&tiles) {
                    let ph = &self.phases[pi];
                    let n = (r1 - r0) * ph.qw;
                    let src = &buf[o * n..(o + 1) * n];
                    if ph.os == 1 && ph.oy0 == 0 && ph.ox0 == 0 && ph.qw == ow {
                        plane[r0 * ow..r0 * ow + n].copy_from_slice(src);
                    } else {
                        for (r, row) in src.chunks_exact(ph.qw).enumerate() {
                            let oy = ph.oy0 + ph.os * (r0 + r);
                            let line = &mut plane[oy * ow..(oy + 1) * ow];
                            for (qx, &v) in row.iter().enumerate() {
                                line[ph.ox0 + ph.os * qx] = v;
                            }
                        }
                    }
                }
            });
        out
    }

    /// Output rows `r0..r1` of phase `ph`, all output channels: `[out_c, (r1 - r0) * qw]`,
    /// bias and ReLU applied.
    fn tile(&self, input: &[f32], ph: &Phase, r0: usize, r1: usize) -> Vec<f32> {
        let Shape { c: ic, h, w } = self.in_shape;
        let oc = self.out_shape.c;
        let rows = r1 - r0;
        let n = rows * ph.qw;
        let mut out = vec![0f32; oc * n];
        match &ph.form {
            Form::Im2col(wt) if ic * ph.kh * ph.kw > 0 => {
                let kdim = ic * ph.kh * ph.kw;
                let a = ArrayView2::from_shape((oc, kdim), &wt[..]).expect("weight shape");
                let mut c = ArrayViewMut2::from_shape((oc, n), &mut out[..]).expect("tile");
                let direct = ph.kh == 1
                    && ph.kw == 1
                    && ph.stride == 1
                    && ph.off_y == 0
                    && ph.off_x == 0
                    && ph.qw == w
                    && ph.qh == h;
                if direct {
                    // A 1x1 convolution reads the input planes as they are.
                    let b = ArrayView2::from_shape((ic, n).strides((h * w, 1)), &input[r0 * w..])
                        .expect("input view");
                    general_mat_mul(1.0, &a, &b, 0.0, &mut c);
                } else {
                    let mut cols_buf = scratch(&COLS, kdim * n);
                    let cols = &mut cols_buf[..kdim * n];
                    let win = Window {
                        jy: 0..ph.kh,
                        jx: 0..ph.kw,
                        off_x: ph.off_x,
                        width: ph.qw,
                    };
                    im2col(input, self.in_shape, ph, &win, r0, rows, cols);
                    let b = ArrayView2::from_shape((kdim, n), &cols[..]).expect("im2col shape");
                    general_mat_mul(1.0, &a, &b, 0.0, &mut c);
                    give_back(&COLS, cols_buf);
                }
            }
            Form::Im2col(_) => {}
            Form::Stacked(residues) => {
                let kdim = ic * ph.kh;
                for res in residues {
                    let wq = ph.qw + res.taps - 1;
                    let m = res.taps * oc;
                    let nn = rows * wq;
                    let mut cols_buf = scratch(&COLS, kdim * nn);
                    let cols = &mut cols_buf[..kdim * nn];
                    let win = Window {
                        jy: 0..ph.kh,
                        jx: 0..1,
                        off_x: ph.off_x + res.bx as isize,
                        width: wq,
                    };
                    im2col(input, self.in_shape, ph, &win, r0, rows, cols);
                    let mut p_buf = scratch(&STACK, m * nn);
                    let p = &mut p_buf[..m * nn];
                    let a = ArrayView2::from_shape((m, kdim), &res.w[..]).expect("stack weight");
                    let b = ArrayView2::from_shape((kdim, nn), &cols[..]).expect("stack cols");
                    let mut c = ArrayViewMut2::from_shape((m, nn), &mut p[..]).expect("stack");
                    // beta = 0: sgemm overwrites `p` without reading it.
                    general_mat_mul(1.0, &a, &b, 0.0, &mut c);
                    // out[o][u][x] += sum_a P[(a, o)][u][x + a]
                    for (o, plane) in out.chunks_exact_mut(n).enumerate() {
                        for a in 0..res.taps {
                            let prow = &p[(a * oc + o) * nn..(a * oc + o + 1) * nn];
                            for (dst, src) in
                                plane.chunks_exact_mut(ph.qw).zip(prow.chunks_exact(wq))
                            {
                                for (d, s) in dst.iter_mut().zip(&src[a..a + ph.qw]) {
                                    *d += s;
                                }
                            }
                        }
                    }
                    give_back(&COLS, cols_buf);
                    give_back(&STACK, p_buf);
                }
            }
        }
        for (row, &b) in out.chunks_exact_mut(n.max(1)).zip(&self.bias) {
            if self.relu {
                row.iter_mut().for_each(|v| *v = (*v + b).max(0.0));
            } else {
                row.iter_mut().for_each(|v| *v += b);
            }
        }
        out
    }
}

std::thread_local! {
    /// Per-thread column matrix, reused across tiles (no allocation or zeroing per tile).
    static COLS: core::cell::RefCell<Vec<f32>> = const { core::cell::RefCell::new(Vec::new()) };
    /// Per-thread stacked GEMM result.
    static STACK: core::cell::RefCell<Vec<f32>> = const { core::cell::RefCell::new(Vec::new()) };
}

type Scratch = std::thread::LocalKey<core::cell::RefCell<Vec<f32>>>;

/// Takes this thread's buffer `key`, grown to at least `len` elements. Its contents are
/// stale: callers overwrite every element they read.
fn scratch(key: &'static Scratch, len: usize) -> Vec<f32> {
    let mut v = key.with(|b| core::mem::take(&mut *b.borrow_mut()));
    if v.len() < len {
        v.resize(len, 0.0);
    }
    v
}

/// Returns a buffer taken with [`scratch`] for the next tile on this thread.
fn give_back(key: &'static Scratch, v: Vec<f32>) {
    key.with(|b| *b.borrow_mut() = v);
}

/// Which kernel taps a column matrix covers and how wide its rows are.
struct Window {
    jy: core::ops::Range<usize>,
    jx: core::ops::Range<usize>,
    /// Input column of output column 0 at `jx = 0`.
    off_x: isize,
    /// Columns per output row.
    width: usize,
}

/// Fills `cols` (`[in_c * |jy| * |jx|, nrows * width]`, rows ordered `(c, jy, jx)`) with
/// `cols[(c, jy, jx)][u * width + x] = in[c][(r0 + u) * stride + off_y + jy][x * stride + off_x + jx]`,
/// zero where that lies outside the input.
fn im2col(
    input: &[f32],
    s: Shape,
    ph: &Phase,
    win: &Window,
    r0: usize,
    nrows: usize,
    cols: &mut [f32],
) {
    let (h, w) = (s.h as isize, s.w as isize);
    let (qw, st) = (win.width, ph.stride as isize);
    let n = nrows * qw;
    let mut rows = cols.chunks_exact_mut(n);
    for c in 0..s.c {
        let plane = &input[c * s.h * s.w..(c + 1) * s.h * s.w];
        for jy in win.jy.clone() {
            for jx in win.jx.clone() {
                let dst = rows.next().expect("im2col rows");
                let ox = win.off_x + jx as isize;
                // Output columns x whose input column x * st + ox lies in 0..w.
                let lo = if ox >= 0 {
                    0
                } else {
                    ((-ox) as usize).div_ceil(st as usize)
                }
                .min(qw);
                let hi = if ox >= w {
                    0
                } else {
                    (((w - 1 - ox) / st) as usize + 1).min(qw)
                }
                .max(lo);
                for (r, d) in dst.chunks_exact_mut(qw).enumerate() {
                    let iy = ((r0 + r) as isize) * st + ph.off_y + jy as isize;
                    if iy < 0 || iy >= h {
                        d.fill(0.0);
                        continue;
                    }
                    let src = &plane[iy as usize * s.w..(iy as usize + 1) * s.w];
                    d[..lo].fill(0.0);
                    d[hi..].fill(0.0);
                    if lo < hi {
                        let start = (lo as isize * st + ox) as usize;
                        if st == 1 {
                            d[lo..hi].copy_from_slice(&src[start..start + (hi - lo)]);
                        } else {
                            for (dv, &sv) in d[lo..hi]
                                .iter_mut()
                                .zip(src[start..].iter().step_by(st as usize))
                            {
                                *dv = sv;
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Efficient Channel Attention on a `shape` tensor: channel means, Conv1d over the channel
/// axis (zero padding `(k - 1) / 2`, no bias), sigmoid, per-channel scaling.
pub(crate) fn eca(input: &[f32], shape: Shape, weight: &[f32]) -> Vec<f32> {
    let hw = shape.h * shape.w;
    let means: Vec<f64> = input
        .par_chunks(hw.max(1))
        .map(|p| p.iter().map(|&v| v as f64).sum::<f64>() / hw.max(1) as f64)
        .collect();
    let k = weight.len();
    let pad = (k.saturating_sub(1) / 2) as isize;
    let gates: Vec<f32> = (0..shape.c)
        .map(|c| {
            let mut z = 0f64;
            for (j, &wj) in weight.iter().enumerate() {
                let src = c as isize - pad + j as isize;
                if src >= 0 && (src as usize) < shape.c {
                    z += wj as f64 * means[src as usize];
                }
            }
            (1.0 / (1.0 + (-z).exp())) as f32
        })
        .collect();
    let mut out = vec![0f32; input.len()];
    if hw == 0 {
        return out;
    }
    out.par_chunks_mut(hw)
        .zip(input.par_chunks(hw))
        .zip(gates.par_iter())
        .for_each(|((o, i), &g)| {
            o.iter_mut().zip(i).for_each(|(o, &i)| *o = i * g);
        });
    out
}

/// Element-wise `a + b`.
pub(crate) fn add(a: &[f32], b: &[f32]) -> Vec<f32> {
    let mut out = vec![0f32; a.len()];
    out.par_chunks_mut(1 << 16)
        .zip(a.par_chunks(1 << 16).zip(b.par_chunks(1 << 16)))
        .for_each(|(o, (a, b))| {
            for ((o, &x), &y) in o.iter_mut().zip(a).zip(b) {
                *o = x + y;
            }
        });
    out
}

/// A dilated convolution as a dense one: the spec with kernel `(k - 1) d + 1` and dilation 1,
/// and the PyTorch-layout weight spread out with zeros between the taps (dense specs are
/// returned unchanged). Every product of the dilated definition appears once; the others are
/// products with exact zeros, which leave an f32 sum unchanged.
pub(crate) fn undilate(spec: &ConvSpec, weight: &[f32]) -> (ConvSpec, Vec<f32>) {
    if spec.dilation <= 1 || spec.transposed {
        return (*spec, weight.to_vec());
    }
    let (k, d) = (spec.k, spec.dilation);
    let kk = spec.span();
    let mut spread = vec![0f32; spec.out_c * spec.in_c * kk * kk];
    for oc in 0..spec.out_c {
        for ic in 0..spec.in_c {
            for ky in 0..k {
                for kx in 0..k {
                    let src = ((oc * spec.in_c + ic) * k + ky) * k + kx;
                    let dst = ((oc * spec.in_c + ic) * kk + ky * d) * kk + kx * d;
                    spread[dst] = weight[src];
                }
            }
        }
    }
    let dense = ConvSpec {
        k: kk,
        dilation: 1,
        ..*spec
    };
    (dense, spread)
}

/// `k x k` max-pooling, stride `k`, no padding, floor mode (PyTorch `MaxPool2d(k)`).
pub(crate) fn max_pool(input: &[f32], s: Shape, k: usize) -> Vec<f32> {
    let (oh, ow) = (s.h / k, s.w / k);
    let mut out = Vec::with_capacity(s.c * oh * ow);
    for c in 0..s.c {
        let plane = &input[c * s.h * s.w..(c + 1) * s.h * s.w];
        for oy in 0..oh {
            for ox in 0..ow {
                let mut m = f32::NEG_INFINITY;
                for ky in 0..k {
                    for kx in 0..k {
                        m = m.max(plane[(oy * k + ky) * s.w + ox * k + kx]);
                    }
                }
                out.push(m);
            }
        }
    }
    out
}

/// Bilinear resize to `out` with `align_corners = true`, as PyTorch's CPU kernel computes it:
/// `src = o * ((n - 1) / (m - 1))` in f32, `i0 = floor(src)`, `i1 = min(i0 + 1, n - 1)`,
/// `l1 = src - i0`, `l0 = 1 - l1`, and
/// `out = l0y * (l0x * a + l1x * b) + l1y * (l0x * c + l1x * d)`.
pub(crate) fn upsample_bilinear(input: &[f32], s: Shape, out: Shape) -> Vec<f32> {
    let axis = |n: usize, m: usize| -> Vec<(usize, usize, f32, f32)> {
        let scale = if m > 1 {
            (n as f32 - 1.0) / (m as f32 - 1.0)
        } else {
            0.0
        };
        (0..m)
            .map(|o| {
                let src = scale * o as f32;
                let i0 = (src as usize).min(n - 1);
                let i1 = if i0 + 1 < n { i0 + 1 } else { i0 };
                let l1 = src - i0 as f32;
                (i0, i1, 1.0 - l1, l1)
            })
            .collect()
    };
    let (ys, xs) = (axis(s.h, out.h), axis(s.w, out.w));
    let mut data = Vec::with_capacity(out.len());
    for c in 0..s.c {
        let plane = &input[c * s.h * s.w..(c + 1) * s.h * s.w];
        for &(y0, y1, ly0, ly1) in &ys {
            let (r0, r1) = (&plane[y0 * s.w..][..s.w], &plane[y1 * s.w..][..s.w]);
            for &(x0, x1, lx0, lx1) in &xs {
                data.push(
                    ly0 * (lx0 * r0[x0] + lx1 * r0[x1]) + ly1 * (lx0 * r1[x0] + lx1 * r1[x1]),
                );
            }
        }
    }
    data
}
