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
        NodeKernel::Wide(w) => run_wide::<B>(w, n, arena, io, extent),
    }
}

/// Runs a node with an int16 tensor on whole tensors ([`crate::kernels::wide`]; the tensor
/// schedule only: the streamed schedule refuses such a model before it runs).
#[cfg(feature = "int16")]
fn run_wide<B: Backend>(
    w: &crate::kernels::wide::WideKernel<'_>,
    n: usize,
    arena: &mut [u8],
    io: &NodeIo,
    extent: Extent,
) -> Result<(), RunError> {
    use crate::kernels::wide::{maxpool16_in_place, resample16, WideKernel};
    let err = |error| RunError::Kernel { node: n, error };
    if extent != Extent::Whole {
        return Err(err(KernelError::Int16Unsupported {
            backend: "streamed rows",
        }));
    }
    let a = arena_range(&io.a, n)?;
    match w {
        WideKernel::Conv(c) => {
            let [out, inp] = carve(arena, [io.out.clone(), a])?;
            B::wide_conv(c, inp, out).map_err(err)
        }
        WideKernel::Eca { params, shape } => {
            if a != io.out {
                let [out, inp] = carve(arena, [io.out.clone(), a])?;
                if out.len() != inp.len() {
                    return Err(err(KernelError::Length {
                        buffer: crate::kernels::Buffer::Output,
                        found: out.len(),
                        expected: inp.len(),
                    }));
                }
                out.copy_from_slice(inp);
            }
            let [data] = carve(arena, [io.out.clone()])?;
            params.run_in_place(*shape, data).map_err(err)
        }
        WideKernel::Add { params, len } => {
            let b = io.b.clone();
            if io.out == a {
                let [acc, other] = carve(arena, [a, b])?;
                params.run(*len, acc, other, None).map_err(err)
            } else if io.out == b {
                let [acc, other] = carve(arena, [b, a])?;
                params.swapped().run(*len, acc, other, None).map_err(err)
            } else {
                let [out, x, y] = carve(arena, [io.out.clone(), a, b])?;
                params.run(*len, x, y, Some(out)).map_err(err)
            }
        }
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

/// Turns ECA node `n`'s channel sums into its gates, in place
/// ([`crate::kernels::EcaParams::sums_to_gates`]).
pub(crate) fn finish_gates(
    k: &NodeKernel<'_>,
    n: usize,
    arena: &mut [u8],
    gates: Range<usize>,
) -> Result<(), RunError> {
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
