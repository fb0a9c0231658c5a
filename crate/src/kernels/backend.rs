//! The [`Backend`] trait every set of int8 kernels implements, and [`Active`], the one the
//! runtime uses.

use super::wide::{CheckedWideConv, WideConv};
use super::{
    max_pool_in_place, resample_row, AddParams, ConvKernel, ConvParams, EcaParams, KernelError,
    Optimized, ResampleGeometry, Rows,
};
use crate::graph::Shape;

/// The backend the runtime uses (chosen at compile time).
pub type Active = Optimized;

/// The int8 operations, implemented by [`Reference`](super::Reference) and [`Optimized`]; every backend passes
/// the same conformance tests (`crate/tests/all/kernels_conformance.rs`).
pub trait Backend {
    /// Name for reports.
    const NAME: &'static str;

    /// Prepares convolution `p` once for this backend: checks every parameter
    /// ([`ConvParams::validate`] with its geometry's buffer lengths) and chooses the
    /// [`Route`](super::Route) its rows take. The default chooses none
    /// ([`Route::Generic`](super::Route::Generic)).
    fn prepare_conv<'a>(p: &ConvParams<'a>) -> Result<ConvKernel<'a>, KernelError> {
        ConvKernel::new(*p)
    }

    /// The whole (transposed) convolution of a prepared kernel: only the buffers' lengths
    /// are checked. A kernel another backend prepared gives the same bytes (its route is
    /// chosen again).
    fn conv_prepared(
        k: &ConvKernel<'_>,
        input: &[i8],
        output: &mut [i8],
    ) -> Result<(), KernelError>;

    /// Output row `oy` of a prepared kernel (`row` holds `out_w * out_c` values), its input
    /// rows read from `input` (a ring or the whole tensor): only the row view is checked
    /// ([`ConvKernel::check_row`]), so a row costs no re-validation of the parameters.
    fn conv_row_prepared(
        k: &ConvKernel<'_>,
        input: Rows<'_>,
        oy: usize,
        row: &mut [i8],
    ) -> Result<(), KernelError>;

    /// Conv2d: `out[oy][ox][o] = stage(bias[o] + sum (in[oy*s-p+ky][ox*s-p+kx][i] - in_zp) *
    /// w[o][ky][kx][i])`, zero padding (padded taps contribute nothing). Checks the
    /// parameters on every call; a runner prepares once ([`Backend::prepare_conv`]).
    fn conv2d(p: &ConvParams<'_>, input: &[i8], output: &mut [i8]) -> Result<(), KernelError> {
        p.validate(false, input.len(), output.len())?;
        Self::conv_prepared(&Self::prepare_conv(p)?, input, output)
    }

    /// ConvTranspose2d: `out[iy*s-p+ky][ix*s-p+kx][o] += (in[iy][ix][i] - in_zp) *
    /// w[o][ky][kx][i]`, plus bias, then the output stage (output padding only adds bias).
    fn conv_transpose2d(
        p: &ConvParams<'_>,
        input: &[i8],
        output: &mut [i8],
    ) -> Result<(), KernelError> {
        p.validate(true, input.len(), output.len())?;
        Self::conv_prepared(&Self::prepare_conv(p)?, input, output)
    }

    /// [`Backend::conv2d`] or [`Backend::conv_transpose2d`] as the spec says.
    fn conv(p: &ConvParams<'_>, input: &[i8], output: &mut [i8]) -> Result<(), KernelError> {
        if p.geometry.spec.transposed {
            Self::conv_transpose2d(p, input, output)
        } else {
            Self::conv2d(p, input, output)
        }
    }

    /// Output row `oy` of [`Backend::conv`] (`row` holds `out_w * out_c` values), its input
    /// rows read from `input` (a ring or the whole tensor): the same bytes as row `oy` of the
    /// whole-tensor call, provided the rows it reads are in the view (the caller's duty; the
    /// kernel checks the view's row length and that it holds enough rows). Checks and
    /// prepares the parameters on every call: [`Backend::conv_row_prepared`] does not.
    fn conv_row(
        p: &ConvParams<'_>,
        input: Rows<'_>,
        oy: usize,
        row: &mut [i8],
    ) -> Result<(), KernelError> {
        p.validate_row(&input, oy, row.len())?;
        Self::conv_row_prepared(&Self::prepare_conv(p)?, input, oy, row)
    }

    /// A (transposed) convolution with an int16 input or output, TFLite's 16x8 scheme
    /// ([`WideConv`]; `input` and `output` hold their precisions' bytes): every backend
    /// gives [`WideConv::run_direct`]'s bytes. Checks `p`, then runs
    /// [`Backend::wide_conv_checked`].
    fn wide_conv(p: &WideConv<'_>, input: &[u8], output: &mut [u8]) -> Result<(), KernelError> {
        Self::wide_conv_checked(&CheckedWideConv::new(*p)?, input, output)
    }

    /// [`Backend::wide_conv`] of parameters checked once ([`CheckedWideConv`], what a
    /// prepared model holds): only the buffers are checked. The default is [`WideConv::run`].
    fn wide_conv_checked(
        p: &CheckedWideConv<'_>,
        input: &[u8],
        output: &mut [u8],
    ) -> Result<(), KernelError> {
        p.run(input, output)
    }

    /// Output row `oy` of a [`WideConv`] from the input rows of `input` (a ring or the whole
    /// input, rows of the input's precision as bytes) into `row` (the output's precision):
    /// the streamed schedule's 16x8 rows. Every backend gives [`WideConv::run_row_direct`]'s
    /// bytes. Checks `p`, then runs [`Backend::wide_conv_row_checked`].
    fn wide_conv_row(
        p: &WideConv<'_>,
        input: Rows<'_>,
        oy: usize,
        row: &mut [u8],
    ) -> Result<(), KernelError> {
        Self::wide_conv_row_checked(&CheckedWideConv::new(*p)?, input, oy, row)
    }

    /// [`Backend::wide_conv_row`] of parameters checked once ([`CheckedWideConv`]): only the
    /// row view and the row are checked. The default is [`WideConv::run_row_direct`].
    fn wide_conv_row_checked(
        p: &CheckedWideConv<'_>,
        input: Rows<'_>,
        oy: usize,
        row: &mut [u8],
    ) -> Result<(), KernelError> {
        p.run_row_direct(input, oy, row)
    }

    /// Element-wise `a + b` ([`AddParams`]).
    fn add(p: &AddParams, a: &[i8], b: &[i8], output: &mut [i8]) -> Result<(), KernelError>;

    /// `a = a + b` in place.
    fn add_in_place(p: &AddParams, a: &mut [i8], b: &[i8]) -> Result<(), KernelError>;

    /// ECA of an HWC `shape` tensor ([`EcaScalars`](super::EcaScalars) gives the recipe).
    fn eca(
        p: &EcaParams<'_>,
        shape: Shape,
        input: &[i8],
        output: &mut [i8],
    ) -> Result<(), KernelError>;

    /// ECA in place (output buffer = input buffer).
    fn eca_in_place(p: &EcaParams<'_>, shape: Shape, data: &mut [i8]) -> Result<(), KernelError>;

    /// Step 4 of the ECA recipe over whole pixels, as the streamed schedule runs it row by
    /// row: `out[px][c] = scale(input[px][c], gates[c])` ([`EcaParams::scale_pixels`], which
    /// is the default), `gates.len()` channels per pixel.
    fn eca_scale(p: &EcaParams<'_>, gates: &[i32], input: &[i8], out: &mut [i8]) {
        p.scale_pixels(gates, input, out);
    }

    /// [`Backend::eca_scale`] in place.
    fn eca_scale_in_place(p: &EcaParams<'_>, gates: &[i32], data: &mut [i8]) {
        p.scale_pixels_in_place(gates, data);
    }

    /// Step 1 of the ECA recipe, a run of pixels at a time: `sums[c] += data[px][c]`
    /// (wrapping) over the whole pixels of `data`, `sums.len()` channels per pixel. The
    /// whole-tensor ECA and the streamed schedule's row sums both add through it.
    fn channel_sums(sums: &mut [i32], data: &[i8]) {
        add_channel_sums(sums, data);
    }

    /// Output row `oy` of a max-pooling or a bilinear upsampling ([`Resample`](super::Resample)), its input rows
    /// read from `input` (a ring or the whole tensor). Input and output share one
    /// quantization, so the kernel works on the int8 values directly. The default is the
    /// scalar definition ([`resample_row`]); a backend may override it.
    fn resample_row(
        g: &ResampleGeometry,
        input: Rows<'_>,
        oy: usize,
        row: &mut [i8],
    ) -> Result<(), KernelError> {
        g.validate_row(&input, oy, row.len())?;
        resample_row(g, &input, oy, row);
        Ok(())
    }

    /// The whole-tensor [`Backend::resample_row`].
    fn resample(g: &ResampleGeometry, input: &[i8], output: &mut [i8]) -> Result<(), KernelError> {
        g.validate(input.len(), output.len())?;
        let rows = Rows::whole(input, g.input.w * g.input.c, g.input.h)?;
        let row_len = g.output.w * g.output.c;
        if row_len == 0 {
            return Ok(());
        }
        for (oy, row) in output.chunks_mut(row_len).enumerate() {
            resample_row(g, &rows, oy, row);
        }
        Ok(())
    }

    /// Max-pooling in place: `data` holds the input; the output is written over its first
    /// `output.len()` values (safe in raster order: every value is written at or before the
    /// lowest position any later value reads). Only [`Resample::MaxPool`](super::Resample::MaxPool).
    fn max_pool_in_place(g: &ResampleGeometry, data: &mut [i8]) -> Result<(), KernelError> {
        g.validate(data.len(), g.output_len())?;
        max_pool_in_place(g, data)
    }
}

/// `sums[c] += data[px][c]` (wrapping) over the whole pixels of `data`, `sums.len()`
/// channels per pixel: the scalar channel sums.
pub fn add_channel_sums(sums: &mut [i32], data: &[i8]) {
    let c = sums.len().max(1);
    for px in data.chunks_exact(c) {
        for (s, &q) in sums.iter_mut().zip(px) {
            *s = s.wrapping_add(q as i32);
        }
    }
}
