//! The reference backend: scalar loops written straight from each operation's definition,
//! with no blocking, reordering or tables. It is the ground truth every optimized backend is
//! compared against byte for byte.
//!
//! Accumulation is wrapping int32 (as on the machines TFLite's reference kernels run on); no
//! graph of the supported sizes comes near overflow, and wrapping keeps the sum independent
//! of the order of terms, so an optimized backend can reorder it freely.

use super::{
    AddParams, Backend, ConvKernel, ConvParams, EcaParams, KernelError, Rows, ECA_MAX_CHANNELS,
};
use crate::graph::Shape;

/// The scalar reference backend.
#[derive(Clone, Copy, Debug, Default)]
pub struct Reference;

/// `v - lo` when `lo <= v < lo + n`, as an index into a dimension of length `n`.
fn coord(v: isize, n: usize) -> Option<usize> {
    if v >= 0 && (v as usize) < n {
        Some(v as usize)
    } else {
        None
    }
}

impl Backend for Reference {
    const NAME: &'static str = "reference";

    fn conv_prepared(
        k: &ConvKernel<'_>,
        input: &[i8],
        output: &mut [i8],
    ) -> Result<(), KernelError> {
        k.check_tensor(input.len(), output.len())?;
        let p = k.params();
        if p.geometry.spec.transposed {
            whole_rows(p, input, output, conv_transpose2d_row)
        } else {
            whole_rows(p, input, output, conv2d_row)
        }
    }

    fn conv_row_prepared(
        k: &ConvKernel<'_>,
        input: Rows<'_>,
        oy: usize,
        row: &mut [i8],
    ) -> Result<(), KernelError> {
        k.check_row(&input, oy, row.len())?;
        let p = k.params();
        if p.geometry.spec.transposed {
            conv_transpose2d_row(p, &input, oy, row);
        } else {
            conv2d_row(p, &input, oy, row);
        }
        Ok(())
    }

    fn add(p: &AddParams, a: &[i8], b: &[i8], output: &mut [i8]) -> Result<(), KernelError> {
        check_add(p, a.len(), b.len(), output.len())?;
        for i in 0..output.len() {
            output[i] = p.finish(p.term_a(a[i]), p.term_b(b[i]));
        }
        Ok(())
    }

    fn add_in_place(p: &AddParams, a: &mut [i8], b: &[i8]) -> Result<(), KernelError> {
        check_add(p, a.len(), b.len(), a.len())?;
        for i in 0..a.len() {
            a[i] = p.finish(p.term_a(a[i]), p.term_b(b[i]));
        }
        Ok(())
    }

    fn eca(
        p: &EcaParams<'_>,
        shape: Shape,
        input: &[i8],
        output: &mut [i8],
    ) -> Result<(), KernelError> {
        p.validate(shape, input.len(), output.len())?;
        let mut means = [0i32; ECA_MAX_CHANNELS];
        eca_means(p, shape, input, &mut means);
        for c in 0..shape.c {
            let gate = eca_gate(p, shape.c, &means, c);
            for px in 0..shape.h * shape.w {
                let i = px * shape.c + c;
                output[i] = p.scale(input[i], gate);
            }
        }
        Ok(())
    }

    fn eca_in_place(p: &EcaParams<'_>, shape: Shape, data: &mut [i8]) -> Result<(), KernelError> {
        p.validate(shape, data.len(), data.len())?;
        let mut means = [0i32; ECA_MAX_CHANNELS];
        // All means are taken before anything is overwritten.
        eca_means(p, shape, data, &mut means);
        for c in 0..shape.c {
            let gate = eca_gate(p, shape.c, &means, c);
            for px in 0..shape.h * shape.w {
                let i = px * shape.c + c;
                data[i] = p.scale(data[i], gate);
            }
        }
        Ok(())
    }
}

/// Runs a row kernel over every output row of a validated whole-tensor convolution.
fn whole_rows(
    p: &ConvParams<'_>,
    input: &[i8],
    output: &mut [i8],
    kernel: fn(&ConvParams<'_>, &Rows<'_>, usize, &mut [i8]),
) -> Result<(), KernelError> {
    let g = p.geometry;
    let rows = Rows::whole(input, g.input.w * g.input.c, g.input.h)?;
    let row_len = g.output.w * g.output.c;
    if row_len == 0 {
        return Ok(());
    }
    for (oy, row) in output.chunks_mut(row_len).enumerate() {
        kernel(p, &rows, oy, row);
    }
    Ok(())
}

/// Output row `oy` of a Conv2d with dilation `d`: `out[ox][o] = stage(bias[o] + sum
/// (in[oy*s-p+ky*d][ox*s-p+kx*d][i] - in_zp) * w[o][ky][kx][i])`, padded taps contributing
/// nothing.
fn conv2d_row(p: &ConvParams<'_>, input: &Rows<'_>, oy: usize, row: &mut [i8]) {
    let g = p.geometry;
    let (k, s, pad, d) = (
        g.spec.k,
        g.spec.stride,
        g.spec.pad as isize,
        g.spec.dilation,
    );
    let (ih, iw, ic) = (g.input.h, g.input.w, g.input.c);
    let (ow, oc) = (g.output.w, g.output.c);
    let zp = p.input_zero_point;
    for ox in 0..ow {
        for o in 0..oc {
            let mut acc = p.bias.get(o);
            for ky in 0..k {
                let Some(iy) = coord((oy * s + ky * d) as isize - pad, ih) else {
                    continue;
                };
                let in_row = input.row(iy);
                for kx in 0..k {
                    let Some(ix) = coord((ox * s + kx * d) as isize - pad, iw) else {
                        continue;
                    };
                    for i in 0..ic {
                        let x = in_row[ix * ic + i] as i32 - zp;
                        let w = p.weights[p.layout.index(&g.spec, o, ky, kx, i)] as i32;
                        acc = acc.wrapping_add(x * w);
                    }
                }
            }
            row[ox * oc + o] = p.output.requantize(acc, p.rescale(o));
        }
    }
}

/// Output row `oy` of a ConvTranspose2d: output pixel `(oy, ox)` receives input pixel
/// `(iy, ix)` through tap `(ky, kx)` exactly when `oy = iy * s - p + ky`, i.e.
/// `iy = (oy + p - ky) / s` with no remainder.
fn conv_transpose2d_row(p: &ConvParams<'_>, input: &Rows<'_>, oy: usize, row: &mut [i8]) {
    let g = p.geometry;
    let (k, s, pad) = (g.spec.k, g.spec.stride as isize, g.spec.pad as isize);
    let (ih, iw, ic) = (g.input.h, g.input.w, g.input.c);
    let (ow, oc) = (g.output.w, g.output.c);
    let zp = p.input_zero_point;
    let source = |o: usize, kk: usize, n: usize| -> Option<usize> {
        let t = o as isize + pad - kk as isize;
        if t % s != 0 {
            return None;
        }
        coord(t / s, n)
    };
    for ox in 0..ow {
        for o in 0..oc {
            let mut acc = p.bias.get(o);
            for ky in 0..k {
                let Some(iy) = source(oy, ky, ih) else {
                    continue;
                };
                let in_row = input.row(iy);
                for kx in 0..k {
                    let Some(ix) = source(ox, kx, iw) else {
                        continue;
                    };
                    for i in 0..ic {
                        let x = in_row[ix * ic + i] as i32 - zp;
                        let w = p.weights[p.layout.index(&g.spec, o, ky, kx, i)] as i32;
                        acc = acc.wrapping_add(x * w);
                    }
                }
            }
            row[ox * oc + o] = p.output.requantize(acc, p.rescale(o));
        }
    }
}

pub(super) fn check_add(p: &AddParams, a: usize, b: usize, out: usize) -> Result<(), KernelError> {
    p.validate()?;
    if b != a {
        return Err(KernelError::Length {
            buffer: super::Buffer::InputB,
            found: b,
            expected: a,
        });
    }
    if out != a {
        return Err(KernelError::Length {
            buffer: super::Buffer::Output,
            found: out,
            expected: a,
        });
    }
    Ok(())
}

/// Step 1 of the recipe, one channel at a time.
fn eca_means(p: &EcaParams<'_>, shape: Shape, input: &[i8], means: &mut [i32]) {
    let pixels = shape.h * shape.w;
    for c in 0..shape.c {
        let mut sum = 0i32;
        for px in 0..pixels {
            sum = sum.wrapping_add(input[px * shape.c + c] as i32);
        }
        means[c] = p.channel_mean(sum, pixels);
    }
}

/// Steps 2 and 3 of the recipe for channel `c`.
fn eca_gate(p: &EcaParams<'_>, channels: usize, means: &[i32], c: usize) -> i32 {
    let k = p.weights.len();
    let r = (k - 1) / 2;
    let mut acc = 0i32;
    for j in 0..k {
        let src = c as isize + j as isize - r as isize;
        if src >= 0 && (src as usize) < channels {
            acc += p.weights[j] as i32 * means[src as usize];
        }
    }
    p.gate(acc)
}
