//! The node executor: one prepared node ([`NodeKernel`]) run on arena ranges, for a whole
//! tensor or one output row. Both schedules call it: the tensor runner with whole tensors, the
//! streamed runner with the rows of its rings. It holds the one op match, the one in-place
//! rule and, for the streamed schedule's row-wise ECA, the one channel sum and the gates.

use core::ops::Range;

use crate::arena::{carve, ArenaError};
use crate::kernels::{AddParams, Backend, KernelError, Rows};
use crate::prepare::NodeKernel;
use crate::runner::RunError;

/// Where a node reads its (first) input from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) enum Src {
    /// The caller's input frame (the streamed schedule keeps it outside the arena).
    Frame,
    /// Arena bytes holding `slots` rows of the tensor (a ring, or the whole tensor).
    Arena(Range<usize>, usize),
}

/// What part of its output a node computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Extent {
    /// The whole output tensor.
    Whole,
    /// Output row `y` only.
    Row(usize),
}

/// The arena ranges one node call reads and writes.
#[derive(Clone, Debug)]
pub(crate) struct NodeIo {
    /// The output (the whole tensor or the row).
    pub out: Range<usize>,
    /// The first input.
    pub a: Src,
    /// The second input of an addition (its row or its whole tensor).
    pub b: Range<usize>,
    /// An ECA row's gates (`4 c` bytes of int32 computed by [`finish_gates`]).
    pub gates: Range<usize>,
}

impl NodeIo {
    /// Output `out` from input `a` (no second input, no gates).
    pub(crate) fn unary(out: Range<usize>, a: Src) -> Self {
        NodeIo {
            out,
            a,
            b: 0..0,
            gates: 0..0,
        }
    }
}

/// Runs node `n`'s prepared kernel `k` on `arena` (and `frame`, where the node reads the
/// input frame): the whole output, or one row of it, as `extent` says. An output range equal
/// to an input range runs in place (ECA, addition).
pub(crate) fn run_node<B: Backend>(
    k: &NodeKernel<'_>,
    n: usize,
    arena: &mut [u8],
    frame: &[i8],
    io: &NodeIo,
    extent: Extent,
) -> Result<(), RunError> {
    let err = |error| RunError::Kernel { node: n, error };
    match k {
        NodeKernel::Conv(c) => {
            let g = c.params().geometry;
            windowed(
                arena,
                frame,
                &io.a,
                &io.out,
                g.input.w * g.input.c,
                |rows, out| match extent {
                    Extent::Whole => B::conv_prepared(c, rows.data(), out),
                    Extent::Row(y) => B::conv_row_prepared(c, rows, y, out),
                },
            )
            .map_err(|e| e.at(n))
        }
        NodeKernel::Resample(g) => windowed(
            arena,
            frame,
            &io.a,
            &io.out,
            g.input.w * g.input.c,
            |rows, out| match extent {
                Extent::Whole => B::resample(g, rows.data(), out),
                Extent::Row(y) => B::resample_row(g, rows, y, out),
            },
        )
        .map_err(|e| e.at(n)),
        NodeKernel::Eca { params, shape } => {
            let a = arena_range(&io.a, n)?;
            match extent {
                Extent::Whole if a == io.out => {
                    let [data] = carve(arena, [a])?;
                    B::eca_in_place(params, *shape, bytemuck::cast_slice_mut(data)).map_err(err)
                }
                Extent::Whole => {
                    let [out, inp] = carve(arena, [io.out.clone(), a])?;
                    let (inp, out) = (bytemuck::cast_slice(inp), bytemuck::cast_slice_mut(out));
                    B::eca(params, *shape, inp, out).map_err(err)
                }
                Extent::Row(_) => {
                    if a == io.out {
                        let [data, gates] = carve(arena, [a, io.gates.clone()])?;
                        let gates = gates_of(gates, shape.c)?;
                        B::eca_scale_in_place(params, gates, bytemuck::cast_slice_mut(data));
                    } else {
                        let [out, inp, gates] =
                            carve(arena, [io.out.clone(), a, io.gates.clone()])?;
                        let gates = gates_of(gates, shape.c)?;
                        let (inp, out) = (bytemuck::cast_slice(inp), bytemuck::cast_slice_mut(out));
                        B::eca_scale(params, gates, inp, out);
                    }
                    Ok(())
                }
            }
        }
        NodeKernel::Add(p) => {
            let a = arena_range(&io.a, n)?;
            add_ranges::<B>(arena, p, io.out.clone(), a, io.b.clone()).map_err(|e| e.at(n))
        }
        #[cfg(feature = "int16")]
        NodeKernel::Wide(w) => run_wide::<B>(w, n, arena, frame, io, extent),
    }
}

/// Runs a node with an int16 tensor ([`crate::kernels::wide`]) on whole tensors or, for the
/// streamed schedule, one output row (its inputs' rows as bytes: two a value for int16).
#[cfg(feature = "int16")]
fn run_wide<B: Backend>(
    w: &crate::kernels::wide::WideKernel<'_>,
    n: usize,
    arena: &mut [u8],
    frame: &[i8],
    io: &NodeIo,
    extent: Extent,
) -> Result<(), RunError> {
    use crate::kernels::wide::{maxpool16_in_place, resample16, WideKernel};
    let err = |error| RunError::Kernel { node: n, error };
    if let Extent::Row(y) = extent {
        return wide_row::<B>(w, n, arena, frame, io, y);
    }
    let a = arena_range(&io.a, n)?;
    match w {
        WideKernel::Conv(c) => {
            let [out, inp] = carve(arena, [io.out.clone(), a])?;
            B::wide_conv_checked(c, inp, out).map_err(err)
        }
        WideKernel::Eca { params, shape } => {
            copy_to_output(arena, &io.out, a, n)?;
            let [data] = carve(arena, [io.out.clone()])?;
            params.run_in_place(*shape, data).map_err(err)
        }
        WideKernel::Add { params, len } => wide_add(params, *len, arena, io, a, n),
        WideKernel::Resample(g) => {
            if a == io.out {
                // In place (a pooling the plan laid over its input).
                let [data] = carve(arena, [a])?;
                return maxpool16_in_place(g, data).map_err(err);
            }
            let [out, inp] = carve(arena, [io.out.clone(), a])?;
            resample16(g, inp, out).map_err(err)
        }
    }
}

/// Output row `y` of a node with an int16 tensor (the streamed schedule's rows):
/// convolutions and resampling from the window of input rows `io.a` holds (the frame or a
/// ring), ECA scaling its row by the gates in `io.gates` ([`finish_gates`]), additions of
/// one row.
#[cfg(feature = "int16")]
fn wide_row<B: Backend>(
    w: &crate::kernels::wide::WideKernel<'_>,
    n: usize,
    arena: &mut [u8],
    frame: &[i8],
    io: &NodeIo,
    y: usize,
) -> Result<(), RunError> {
    use crate::kernels::wide::{resample16_row, WideKernel};
    let err = |error| RunError::Kernel { node: n, error };
    match w {
        WideKernel::Conv(c) => {
            let g = c.geometry;
            let row_len = g.input.w * g.input.c * c.input.bytes();
            windowed(arena, frame, &io.a, &io.out, row_len, |rows, out| {
                B::wide_conv_row_checked(c, rows, y, bytemuck::cast_slice_mut(out))
            })
            .map_err(|e| e.at(n))
        }
        WideKernel::Resample(g) => {
            let row_len = 2 * g.input.w * g.input.c;
            windowed(arena, frame, &io.a, &io.out, row_len, |rows, out| {
                resample16_row(g, rows, y, bytemuck::cast_slice_mut(out))
            })
            .map_err(|e| e.at(n))
        }
        WideKernel::Eca { params, shape } => {
            copy_to_output(arena, &io.out, arena_range(&io.a, n)?, n)?;
            let [data, gates] = carve(arena, [io.out.clone(), io.gates.clone()])?;
            let gates = gates_of(gates, shape.c)?;
            params.scale_row(gates, data).map_err(err)
        }
        WideKernel::Add { params, .. } => {
            // One row: the output row's values.
            let len = io.out.len() / params.output.precision.bytes();
            wide_add(params, len, arena, io, arena_range(&io.a, n)?, n)
        }
    }
}

/// Copies input range `a` of node `n` over its output range `out` (an int16 ECA scales its
/// output in place; nothing to do when the plan put them together). Ranges of other lengths
/// are a [`KernelError::Length`].
#[cfg(feature = "int16")]
fn copy_to_output(
    arena: &mut [u8],
    out: &Range<usize>,
    a: Range<usize>,
    n: usize,
) -> Result<(), RunError> {
    if a == *out {
        return Ok(());
    }
    let [out, inp] = carve(arena, [out.clone(), a])?;
    if out.len() != inp.len() {
        return Err(RunError::Kernel {
            node: n,
            error: KernelError::Length {
                buffer: crate::kernels::Buffer::Output,
                found: out.len(),
                expected: inp.len(),
            },
        });
    }
    out.copy_from_slice(inp);
    Ok(())
}

/// Node `n`'s int16 addition of `len` values over arena ranges (`a`, `io.b` into `io.out`),
/// in place when the output is one input's range (over `b` with the roles swapped).
#[cfg(feature = "int16")]
fn wide_add(
    params: &crate::kernels::wide::WideAdd,
    len: usize,
    arena: &mut [u8],
    io: &NodeIo,
    a: Range<usize>,
    n: usize,
) -> Result<(), RunError> {
    let err = |error| RunError::Kernel { node: n, error };
    let b = io.b.clone();
    if io.out == a {
        let [acc, other] = carve(arena, [a, b])?;
        params.run(len, acc, other, None).map_err(err)
    } else if io.out == b {
        let [acc, other] = carve(arena, [b, a])?;
        params.swapped().run(len, acc, other, None).map_err(err)
    } else {
        let [out, x, y] = carve(arena, [io.out.clone(), a, b])?;
        params.run(len, x, y, Some(out)).map_err(err)
    }
}

/// The arena range of an input that must be in the arena (ECA and additions never read the
/// frame: the graphs begin with a convolution).
fn arena_range(src: &Src, n: usize) -> Result<Range<usize>, RunError> {
    match src {
        Src::Arena(r, _) => Ok(r.clone()),
        Src::Frame => Err(RunError::Layer { node: n }),
    }
}

/// Runs `kernel` on the input rows (the frame, or arena rows: a ring or a whole tensor of
/// `row_len`-value rows) and the output `out`: what convolutions, pooling and upsampling
/// share. A kernel error is reported at node 0 (the caller re-labels it).
fn windowed(
    arena: &mut [u8],
    frame: &[i8],
    src: &Src,
    out: &Range<usize>,
    row_len: usize,
    kernel: impl FnOnce(Rows<'_>, &mut [i8]) -> Result<(), KernelError>,
) -> Result<(), RunError> {
    let err = |error| RunError::Kernel { node: 0, error };
    match src {
        Src::Frame => {
            let h = frame.len().checked_div(row_len).unwrap_or(0);
            let rows = Rows::whole(frame, row_len, h).map_err(err)?;
            let [out] = carve(arena, [out.clone()])?;
            kernel(rows, bytemuck::cast_slice_mut(out)).map_err(err)
        }
        Src::Arena(in_r, slots) => {
            let [out, inp] = carve(arena, [out.clone(), in_r.clone()])?;
            let rows = Rows::ring(bytemuck::cast_slice(inp), row_len, *slots).map_err(err)?;
            kernel(rows, bytemuck::cast_slice_mut(out)).map_err(err)
        }
    }
}

/// `out = a + b` over arena ranges, in place when `out` is `a`'s or `b`'s range (over `b`
/// with the roles swapped: the recipe computes both terms alike, so `b + a` gives the same
/// bytes). A kernel error is reported at node 0 (the caller re-labels it with
/// [`RunError::at`]).
pub(crate) fn add_ranges<B: Backend>(
    arena: &mut [u8],
    p: &AddParams,
    out_r: Range<usize>,
    a_r: Range<usize>,
    b_r: Range<usize>,
) -> Result<(), RunError> {
    let err = |error| RunError::Kernel { node: 0, error };
    if out_r == a_r {
        let [acc, other] = carve(arena, [out_r, b_r])?;
        B::add_in_place(
            p,
            bytemuck::cast_slice_mut(acc),
            bytemuck::cast_slice(other),
        )
        .map_err(err)
    } else if out_r == b_r {
        let [acc, other] = carve(arena, [out_r, a_r])?;
        B::add_in_place(
            &p.swapped(),
            bytemuck::cast_slice_mut(acc),
            bytemuck::cast_slice(other),
        )
        .map_err(err)
    } else {
        let [out, x, y] = carve(arena, [out_r, a_r, b_r])?;
        B::add(
            p,
            bytemuck::cast_slice(x),
            bytemuck::cast_slice(y),
            bytemuck::cast_slice_mut(out),
        )
        .map_err(err)
    }
}

/// Adds one row (`row`: whole pixels of `c` channels) of an ECA input to the channel sums
/// in `sums` ([`Backend::channel_sums`], the sum the whole-tensor ECA takes too).
pub(crate) fn sum_row<B: Backend>(
    arena: &mut [u8],
    sums: Range<usize>,
    row: Range<usize>,
    c: usize,
) -> Result<(), RunError> {
    let [sums, row] = carve(arena, [sums, row])?;
    B::channel_sums(gates_of(sums, c)?, bytemuck::cast_slice(row));
    Ok(())
}

/// [`sum_row`] for an int16 ECA input: int64 sums ([`crate::kernels::wide::wide_channel_sums`]).
#[cfg(feature = "int16")]
pub(crate) fn sum_row16(
    arena: &mut [u8],
    sums: Range<usize>,
    row: Range<usize>,
    c: usize,
) -> Result<(), RunError> {
    let [sums, row] = carve(arena, [sums, row])?;
    crate::kernels::wide::wide_channel_sums(sums64_of(sums, c)?, row);
    Ok(())
}

/// Without feature `int16` an int16 ECA input cannot occur (such a model is refused when it
/// is prepared); this says so if it ever did.
#[cfg(not(feature = "int16"))]
pub(crate) fn sum_row16(
    _arena: &mut [u8],
    _sums: Range<usize>,
    _row: Range<usize>,
    _c: usize,
) -> Result<(), RunError> {
    Err(RunError::Kernel {
        node: 0,
        error: KernelError::Int16Unsupported {
            backend: "this build (feature `int16` is off)",
        },
    })
}

/// `c` int64 sums in arena bytes.
#[cfg(feature = "int16")]
fn sums64_of(b: &mut [u8], c: usize) -> Result<&mut [i64], RunError> {
    let address_mod_16 = b.as_ptr() as usize % 16;
    let all: &mut [i64] = bytemuck::try_cast_slice_mut(b)
        .map_err(|_| RunError::Arena(ArenaError::Misaligned { address_mod_16 }))?;
    let len = all.len();
    all.get_mut(..c)
        .ok_or(RunError::Arena(ArenaError::OutOfBounds {
            start: 0,
            end: 8 * c,
            len: 8 * len,
        }))
}

/// Turns ECA node `n`'s channel sums into its gates, in place
/// ([`crate::kernels::EcaParams::sums_to_gates`]).
pub(crate) fn finish_gates(
    k: &NodeKernel<'_>,
    n: usize,
    arena: &mut [u8],
    gates: Range<usize>,
) -> Result<(), RunError> {
    #[cfg(feature = "int16")]
    if let NodeKernel::Wide(crate::kernels::wide::WideKernel::Eca { params, shape }) = k {
        // int64 sums in, int32 gates out over their first half.
        let [buf] = carve(arena, [gates])?;
        let mut g = [0i32; crate::kernels::ECA_MAX_CHANNELS];
        let c = shape.c.min(g.len());
        params.gates_of_sums(*shape, sums64_of(buf, c)?, &mut g);
        gates_of(buf, c)?.copy_from_slice(&g[..c]);
        return Ok(());
    }
    let NodeKernel::Eca { params, shape } = k else {
        return Err(RunError::Layer { node: n });
    };
    let [buf] = carve(arena, [gates])?;
    params
        .sums_to_gates(gates_of(buf, shape.c)?, shape.h * shape.w)
        .map_err(|error| RunError::Kernel { node: n, error })
}

/// `c` int32 gates (or sums) in arena bytes.
fn gates_of(b: &mut [u8], c: usize) -> Result<&mut [i32], RunError> {
    let address_mod_16 = b.as_ptr() as usize % 16;
    let all: &mut [i32] = bytemuck::try_cast_slice_mut(b)
        .map_err(|_| RunError::Arena(ArenaError::Misaligned { address_mod_16 }))?;
    let len = all.len();
    all.get_mut(..c)
        .ok_or(RunError::Arena(ArenaError::OutOfBounds {
            start: 0,
            end: 4 * c,
            len: 4 * len,
        }))
}
