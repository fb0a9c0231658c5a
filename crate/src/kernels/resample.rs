//! Max-pooling and bilinear upsampling (GG-CNN2): the two operations that change a tensor's
//! resolution without weights. Both keep the channels and the quantization (the quantizer
//! gives the output its input's scale and zero point, the blob reader checks it), so they run
//! on the int8 values directly: the maximum commutes with the affine dequantization, and the
//! bilinear weights of one output value sum to 1, so interpolating `q` equals interpolating
//! `scale * (q - zp)` and requantizing, up to the one rounding below.
//!
//! Bilinear with `align_corners = true` and integer factor `f` maps output coordinate `o` of an
//! axis of `n` inputs (`f n` outputs) to input `o (n - 1) / (f n - 1)`. With `D = f n - 1` and
//! `o (n - 1) = i D + r` (`0 <= r < D`), the output reads inputs `i` and `i + 1` (clipped)
//! with weights `(D - r) / D` and `r / D`, exactly, as rationals. A 2-D output value is
//! `round(num / D_y D_x)` with `num = sum of the four q * weight numerators`, computed in
//! `i64` and rounded half up (`floor((num + D_y D_x / 2) / (D_y D_x))`), so it is exact and the
//! same on every machine; the f32 reference differs only in its float rounding.

use core::fmt;

use super::error::{check_len, Buffer, KernelError};
use super::rows::{check_row_view, Rows};
use crate::graph::{Graph, Op, Shape};

/// A resolution-changing operation without weights.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Resample {
    /// `k x k` max-pooling, stride `k`, no padding, floor mode.
    MaxPool {
        /// Window and stride.
        k: usize,
    },
    /// Bilinear upsampling by `factor`, `align_corners = true` (named `Upsample` as in
    /// [`Op::Upsample`](crate::graph::Op::Upsample) and the blob's `LayerOp::Upsample`).
    Upsample {
        /// Scale factor.
        factor: usize,
    },
}

impl fmt::Display for Resample {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Resample::MaxPool { k } => write!(f, "{k} x {k} max-pooling"),
            Resample::Upsample { factor } => write!(f, "bilinear x{factor} upsampling"),
        }
    }
}

/// A [`Resample`] with its validated input and output shapes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ResampleGeometry {
    /// The operation.
    pub op: Resample,
    /// Input shape.
    pub input: Shape,
    /// Output shape (same channels).
    pub output: Shape,
}

/// Largest dimension the kernels accept (keeps `o * (n - 1)` and `D_y * D_x * 255` far from
/// overflow in `i64`, and every length in `usize` on 32-bit targets).
const LIMIT: usize = 1 << 15;

impl ResampleGeometry {
    /// Validates `op` on `input` and derives the output shape.
    pub const fn new(op: Resample, input: Shape) -> Result<Self, KernelError> {
        let bad = Err(KernelError::ResampleGeometry { op, input });
        if input.c == 0 || input.h == 0 || input.w == 0 || input.h > LIMIT || input.w > LIMIT {
            return bad;
        }
        let (h, w) = match op {
            Resample::MaxPool { k } => {
                if k == 0 || input.h < k || input.w < k {
                    return bad;
                }
                (input.h / k, input.w / k)
            }
            Resample::Upsample { factor } => {
                if factor == 0 || factor > LIMIT / input.h || factor > LIMIT / input.w {
                    return bad;
                }
                (input.h * factor, input.w * factor)
            }
        };
        let output = Shape::new(input.c, h, w);
        let (Some(a), Some(b)) = (input.c.checked_mul(h), input.c.checked_mul(input.h)) else {
            return bad;
        };
        if a.checked_mul(w).is_none() || b.checked_mul(input.w).is_none() {
            return bad;
        }
        Ok(ResampleGeometry { op, input, output })
    }

    /// The geometry of node `node` of `graph`; `None` when it is not a pooling or upsampling.
    pub const fn for_node(graph: &Graph, node: usize) -> Option<Result<Self, KernelError>> {
        if node >= graph.len() {
            return None;
        }
        let n = graph.node(node);
        let op = match n.op {
            Op::MaxPool { k } => Resample::MaxPool { k },
            Op::Upsample { factor } => Resample::Upsample { factor },
            _ => return None,
        };
        Some(Self::new(op, graph.shape(n.inputs[0])))
    }

    /// Elements of the input.
    pub const fn input_len(&self) -> usize {
        self.input.c * self.input.h * self.input.w
    }

    /// Elements of the output.
    pub const fn output_len(&self) -> usize {
        self.output.c * self.output.h * self.output.w
    }

    /// Most input rows one output row reads: `k` for pooling, 2 for upsampling (1 when the
    /// input has one row).
    pub const fn row_span(&self) -> usize {
        match self.op {
            Resample::MaxPool { k } => k,
            Resample::Upsample { .. } => {
                if self.input.h > 1 {
                    2
                } else {
                    1
                }
            }
        }
    }

    /// Input rows `(lo, hi)` (inclusive, within the input) that output row `y` reads.
    pub const fn reads(&self, y: usize) -> (usize, usize) {
        match self.op {
            Resample::MaxPool { k } => (y * k, y * k + k - 1),
            Resample::Upsample { .. } => {
                let (i, r) = source(y, self.input.h, self.output.h);
                let hi = if r > 0 { i + 1 } else { i };
                (i, hi)
            }
        }
    }

    /// Checks the geometry (re-derived: the fields are public) and both buffer lengths.
    pub fn validate(&self, input_len: usize, output_len: usize) -> Result<(), KernelError> {
        let checked = Self::new(self.op, self.input)?;
        if checked.output != self.output {
            return Err(KernelError::ResampleGeometry {
                op: self.op,
                input: self.input,
            });
        }
        check_len(Buffer::Input, input_len, self.input_len())?;
        check_len(Buffer::Output, output_len, self.output_len())
    }

    /// Checks everything [`super::Backend::resample_row`] needs for output row `oy`.
    pub fn validate_row(
        &self,
        input: &Rows<'_>,
        oy: usize,
        row_len: usize,
    ) -> Result<(), KernelError> {
        self.validate(self.input_len(), self.output_len())?;
        check_row_view(input, oy, row_len, self.input, self.output, self.row_span())
    }
}

/// Output coordinate `o` of an axis of `n` inputs and `m` outputs, `align_corners = true`:
/// `(i, r)` with `o (n - 1) = i (m - 1) + r`, `0 <= r < m - 1` (`(0, 0)` when `m == 1`).
pub(crate) const fn source(o: usize, n: usize, m: usize) -> (usize, usize) {
    if m <= 1 {
        return (0, 0);
    }
    let t = o * (n - 1);
    (t / (m - 1), t % (m - 1))
}

/// Output row `oy` of `g` from the input rows in `input` (validated by the caller): the
/// scalar definition both backends share.
pub fn resample_row(g: &ResampleGeometry, input: &Rows<'_>, oy: usize, row: &mut [i8]) {
    let c = g.input.c;
    match g.op {
        Resample::MaxPool { k } => {
            for (ox, px) in row.chunks_exact_mut(c).enumerate() {
                px.fill(i8::MIN);
                for ky in 0..k {
                    let r = input.row(oy * k + ky);
                    for kx in 0..k {
                        let src = &r[(ox * k + kx) * c..][..c];
                        for (d, &v) in px.iter_mut().zip(src) {
                            *d = (*d).max(v);
                        }
                    }
                }
            }
        }
        Resample::Upsample { .. } => {
            let (n_y, n_x) = (g.input.h, g.input.w);
            let (dy, dx) = (
                (g.output.h - 1).max(1) as i64,
                (g.output.w - 1).max(1) as i64,
            );
            let (iy, ry) = source(oy, n_y, g.output.h);
            let iy1 = if iy + 1 < n_y { iy + 1 } else { iy };
            let (r0, r1) = (input.row(iy), input.row(iy1));
            let (wy0, wy1) = (dy - ry as i64, ry as i64);
            let den = dy * dx;
            for (ox, px) in row.chunks_exact_mut(c).enumerate() {
                let (ix, rx) = source(ox, n_x, g.output.w);
                let ix1 = if ix + 1 < n_x { ix + 1 } else { ix };
                let (wx0, wx1) = (dx - rx as i64, rx as i64);
                for (ch, d) in px.iter_mut().enumerate() {
                    let v = |r: &[i8], x: usize| i64::from(r[x * c + ch]) + 128;
                    let top = wx0 * v(r0, ix) + wx1 * v(r0, ix1);
                    let bottom = wx0 * v(r1, ix) + wx1 * v(r1, ix1);
                    let num = wy0 * top + wy1 * bottom;
                    // Non-negative, so the division floors: round half up.
                    let q = (num + den / 2) / den - 128;
                    *d = q as i8;
                }
            }
        }
    }
}

/// Max-pooling of `data` in place (validated lengths: `data` holds the input); the output is
/// the first `g.output_len()` values. Fails for an upsampling (its output is larger).
pub fn max_pool_in_place(g: &ResampleGeometry, data: &mut [i8]) -> Result<(), KernelError> {
    let Resample::MaxPool { k } = g.op else {
        return Err(KernelError::ResampleGeometry {
            op: g.op,
            input: g.input,
        });
    };
    let (c, w) = (g.input.c, g.input.w);
    let (oh, ow) = (g.output.h, g.output.w);
    for oy in 0..oh {
        for ox in 0..ow {
            for ch in 0..c {
                let mut m = i8::MIN;
                for ky in 0..k {
                    for kx in 0..k {
                        m = m.max(data[((oy * k + ky) * w + ox * k + kx) * c + ch]);
                    }
                }
                // Written at or before the lowest index any later output reads.
                data[(oy * ow + ox) * c + ch] = m;
            }
        }
    }
    Ok(())
}
