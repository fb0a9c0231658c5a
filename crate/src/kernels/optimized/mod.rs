//! The optimized backend, chosen at compile time; byte-identical to [`super::Reference`].
//!
//! * Convolutions are output-stationary: for one output row, a block of output channels (four
//!   on x86, two on Cortex-M) and one output pixel (two on Cortex-M), the accumulators stay in
//!   registers. The input rows the output row reads are widened once into an int16 tile
//!   (`x - zp`, zeros for padding) and the block's weights into int16, laid out so that each
//!   output pixel is a single dot product of two contiguous int16 runs (see `conv.rs`): LLVM
//!   turns that loop into `pmaddwd` on x86 (`vpmaddwd` with AVX2). On Cortex-M7, `arm.rs`
//!   computes 2 channels x 2 pixels (of the same stride phase) per inner loop with inline-asm
//!   `SMLAD`s, each loaded word of inputs or weights feeding two of them (18 instructions per
//!   16 MACs; a tail pixel or channel takes the one-channel path). One-channel convolutions
//!   without padding (the grasp heads) skip the tiles there: `arm::conv_row_1ch` reads the
//!   int8 rows directly (`SXTB16` + `SMLAD`, the input zero point folded into the bias).
//!   Tiles of [`StackTiles`] are balanced across the row and, where they fit, a multiple of
//!   twice the phase count, so that pixels pair up.
//! * ConvTranspose2d is evaluated per output pixel through its stride phase: output row `oy`
//!   only meets the taps `ky = (oy + p) mod s, + s, ...` (k / s of them), each reading input row
//!   `(oy + p - ky) / s`; stride 1 is the same walk, a convolution with flipped taps. No int32
//!   buffer the size of the output (TFLite Micro's approach) is needed.
//! * Dilated convolutions (GG-CNN2) run on the same int16 tiles: an output row gathers the
//!   input rows `start + j d` only, and a tile stores its columns by residue class modulo the
//!   dilation (`phase::TileCols`), so that the `k` columns `start + j d` a pixel reads are
//!   consecutive and each pixel is still one dot product of contiguous runs (the `SMLAD`
//!   micro-kernel unchanged). The AVX-512 VNNI kernel and the Helium driver are dense-only
//!   and decline dilated layers, which then take the int16 tiles.
//! * With the `std` feature, output rows are split across threads with rayon; every row is
//!   computed by the same code either way, so results are bit-identical.
//! * The addition precomputes both inputs' rescaled terms for all 256 int8 values (two
//!   1 KiB tables on the stack), leaving one requantization per element.
//! * ECA sums channels in blocks of [`ECA_BLOCK`] over contiguous pixels.
//!
//! Four configurations of the convolutions exist, all bit-identical and all run through the
//! conformance suite on the host: [`Optimized`] (with `std`: rows in parallel, int16 buffers
//! of one output row per worker on the heap; without: the same as [`StackTiles`], falling back
//! to [`Int8Rows`] for layers whose weight block exceeds [`WEIGHT_CAPACITY`]), [`StackTiles`]
//! (serial, int16 tiles on the stack, at most [`TILE_CAPACITY`] + [`WEIGHT_CAPACITY`] values:
//! 28 KiB), [`Int8Rows`] (serial, no buffers, int8 operands widened in registers) and
//! [`SmladTiles`] (what a Cortex-M with the DSP extension runs: [`StackTiles`] with the
//! `SMLAD` micro-kernel, a portable `smlad` off those targets, and the table-driven
//! addition). A Cortex-M3 or M0 (no DSP extension) runs the dot-product micro-kernel instead.

use super::reference::check_add;
use super::{
    AddParams, Backend, ConvParams, EcaParams, KernelError, ResampleGeometry, Rows,
    ECA_MAX_CHANNELS,
};
use crate::graph::Shape;

mod arm;
mod conv;
mod conv_i8;
mod dot;
#[cfg(feature = "std")]
mod host;
pub mod mve;
#[cfg(eca_grasp_mve)]
pub mod mve_asm;
mod phase;
mod upsample;
#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod x86;

/// Fewest output channels for which [`Optimized`] uses the AVX-512 VNNI kernel (it computes
/// output channels in blocks of 16; the one-channel heads run faster on the int16 tiles).
#[cfg(all(feature = "std", target_arch = "x86_64"))]
pub const VNNI_MIN_OUT_C: usize = 8;

/// int16 input-tile capacity of [`StackTiles`] (on the stack: 48 KiB).
pub const TILE_CAPACITY: usize = 24576;
/// int16 weight-block capacity of [`StackTiles`] (on the stack: 12 KiB).
pub const WEIGHT_CAPACITY: usize = 6144;

/// Channels summed / scaled per pass by the ECA kernel.
pub const ECA_BLOCK: usize = 64;

/// Elements per parallel chunk of the addition.
#[cfg(feature = "std")]
const ADD_CHUNK: usize = 1 << 16;

/// The optimized backend.
#[derive(Clone, Copy, Debug, Default)]
pub struct Optimized;

/// How the rows of a convolution are computed.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// `std`: parallel rows with heap row buffers; otherwise [`Mode::Stack`].
    Best,
    /// Serial rows, stack tiles (falling back to [`Mode::Int8`] when they cannot fit).
    Stack,
    /// Serial rows, no buffers.
    Int8,
    /// Serial rows, AVX-512 VNNI for every layer when the CPU has it (else [`Mode::Best`]).
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    Vnni,
    /// [`Mode::Stack`] with the `SMLAD` micro-kernel on every target (portable `smlad` off the
    /// DSP targets) and the table-driven addition: the Cortex-M kernels.
    Smlad,
}

impl Mode {
    /// Whether the int16-tile rows use the `SMLAD` micro-kernel.
    const fn smlad(self) -> bool {
        conv::NATIVE_SMLAD || matches!(self, Mode::Smlad)
    }
}

/// A validated (transposed) convolution, row by row, in configuration `mode`.
fn run_conv(p: &ConvParams<'_>, input: &[i8], output: &mut [i8], mode: Mode) {
    let g = p.geometry;
    let row_len = g.output.w * g.output.c;
    if row_len == 0 {
        return;
    }
    // The AVX-512 VNNI kernel runs dense convolutions only; dilated ones take the int16 tiles.
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    match mode {
        _ if g.spec.dilation > 1 => {}
        Mode::Best if g.output.c >= VNNI_MIN_OUT_C && x86::available() => {
            x86::conv(p, input, output, true);
            return;
        }
        Mode::Vnni if x86::available() => {
            x86::conv(p, input, output, false);
            return;
        }
        _ => {}
    }
    // Validated: the input holds `h` rows of `w * c` values.
    let Ok(rows) = Rows::whole(input, g.input.w * g.input.c, g.input.h) else {
        return;
    };

    #[cfg(feature = "std")]
    // `Mode::Best`, or `Mode::Vnni` on a CPU without VNNI
    if mode != Mode::Stack && mode != Mode::Int8 && mode != Mode::Smlad {
        use rayon::prelude::*;
        let tile = g.output.w;
        let smlad = mode.smlad();
        let (xl, wl) = (conv::tile_len(p, tile, smlad), conv::weights_len(p, smlad));
        output.par_chunks_mut(row_len).enumerate().for_each_init(
            || {
                (
                    std::vec![0i16; xl],
                    std::vec![0i16; wl],
                    arm::WeightCache::new(),
                )
            },
            |(x, w, cache), (oy, row)| {
                // x86_64: the dot-product micro-kernel compiled for AVX2 where the CPU has it.
                #[cfg(target_arch = "x86_64")]
                if !smlad {
                    return x86::tiles_row(p, &rows, oy, row, 0..tile, tile, x, w);
                }
                tiles_row(p, &rows, oy, row, tile, x, w, cache, smlad)
            },
        );
        return;
    }
    // Helium: the weights reordered once, one dot product per output pixel.
    #[cfg(eca_grasp_mve)]
    if mode != Mode::Int8 && mve::conv_tensor::<mve_asm::Mve>(p, &rows, output) {
        return;
    }
    if one_channel_direct(p, mode) {
        for (oy, row) in output.chunks_mut(row_len).enumerate() {
            arm::conv_row_1ch(p, &rows, oy, row);
        }
        return;
    }
    // One set of stack tiles for the whole tensor (not zeroed again for every row).
    let mut bufs = TileBufs::new();
    for (oy, row) in output.chunks_mut(row_len).enumerate() {
        serial_row(p, &rows, oy, row, mode, &mut bufs);
    }
}

/// The int16 stack tiles of [`serial_row`]: an input tile of [`TILE_CAPACITY`] and a weight
/// block of [`WEIGHT_CAPACITY`] values. Every value a row reads is written by that row first,
/// so one set serves every row of a tensor.
struct TileBufs {
    x: [i16; TILE_CAPACITY],
    w: [i16; WEIGHT_CAPACITY],
    /// Which widened weights `w` holds (for the tensor being computed only).
    cache: arm::WeightCache,
}

impl TileBufs {
    /// Zeroed tiles, nothing cached.
    #[inline(always)]
    fn new() -> Self {
        TileBufs {
            x: [0; TILE_CAPACITY],
            w: [0; WEIGHT_CAPACITY],
            cache: arm::WeightCache::new(),
        }
    }
}

/// One output row of the int16 tiles with the `SMLAD` micro-kernel or the dot-product one.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn tiles_row(
    p: &ConvParams<'_>,
    rows: &Rows<'_>,
    oy: usize,
    row: &mut [i8],
    tile: usize,
    x: &mut [i16],
    w: &mut [i16],
    cache: &mut arm::WeightCache,
    smlad: bool,
) {
    if smlad {
        conv::conv_row::<true>(p, rows, oy, row, tile, x, w, cache);
    } else {
        conv::conv_row::<false>(p, rows, oy, row, tile, x, w, cache);
    }
}

/// One output row from input rows `rows`, serially: stack tiles where they fit (unless
/// `mode` is [`Mode::Int8`]), else the buffer-free int8 loops. Not inlined: its callers'
/// code does not then change its register allocation.
/// With feature `itcm` it is linked into section `.itcm.serial_row` (with what it inlines: the
/// int16 tile kernels), which the firmware places in the Cortex-M7's ITCM.
#[inline(never)]
// `link_section` counts as unsafe code (the linker script must place the section in memory
// the core executes from: the firmware's memory maps do, and copy it there before `main`).
#[cfg_attr(feature = "itcm", allow(unsafe_code))]
#[cfg_attr(feature = "itcm", link_section = ".itcm.serial_row")]
fn serial_row(
    p: &ConvParams<'_>,
    rows: &Rows<'_>,
    oy: usize,
    row: &mut [i8],
    mode: Mode,
    bufs: &mut TileBufs,
) {
    // Helium: int8 operands, `VMLADAVA` (every dense layer whose strip fits its stack buffer;
    // dilated ones take the int16 tiles below).
    #[cfg(eca_grasp_mve)]
    if mode != Mode::Int8 && mve::conv_row::<mve_asm::Mve>(p, rows, oy, row) {
        return;
    }
    let smlad = mode.smlad();
    let tile = balanced_tile(p, smlad);
    if mode != Mode::Int8 && tile > 0 && conv::weights_len(p, smlad) <= WEIGHT_CAPACITY {
        tiles_row(
            p,
            rows,
            oy,
            row,
            tile,
            &mut bufs.x,
            &mut bufs.w,
            &mut bufs.cache,
            smlad,
        );
    } else if p.geometry.spec.transposed {
        conv_i8::conv_transpose2d_row(p, rows, oy, row);
    } else {
        conv_i8::conv2d_row(p, rows, oy, row);
    }
}

/// One output row for [`Backend::conv_row`]: serial; with `std` (unless `mode` asks for the
/// stack or int8 forms) `host::conv_row`: per-thread int16 buffers on the heap, and a long
/// row split into pixel ranges across threads.
fn one_row(p: &ConvParams<'_>, rows: &Rows<'_>, oy: usize, row: &mut [i8], mode: Mode) {
    #[cfg(feature = "std")]
    if mode != Mode::Stack && mode != Mode::Int8 && mode != Mode::Smlad {
        host::conv_row(p, rows, oy, row, mode.smlad());
        return;
    }
    // Helium rows first: they need no int16 tiles, so none are made (and zeroed) for them.
    #[cfg(eca_grasp_mve)]
    if mode != Mode::Int8 && mve::conv_row::<mve_asm::Mve>(p, rows, oy, row) {
        return;
    }
    if one_channel_direct(p, mode) {
        arm::conv_row_1ch(p, rows, oy, row);
    } else {
        serial_row(p, rows, oy, row, mode, &mut TileBufs::new());
    }
}

/// Whether the serial rows of `mode` compute layer `p` with [`arm::conv_row_1ch`] (the
/// one-channel heads, straight from the int8 rows with `SXTB16` + `SMLAD`): wherever they use
/// the `SMLAD` micro-kernel, except in [`Mode::Int8`] and on Helium targets (whose kernels
/// keep every dense layer).
fn one_channel_direct(p: &ConvParams<'_>, mode: Mode) -> bool {
    mode.smlad() && mode != Mode::Int8 && !cfg!(eca_grasp_mve) && arm::one_channel_direct(p)
}

/// Output pixels per tile of [`Mode::Stack`] (0: not even one pixel's input tile fits
/// [`TILE_CAPACITY`]): the fewest tiles per row that fit, of balanced size, rounded up to a
/// multiple of twice the number of stride phases where that still fits (the Cortex-M
/// micro-kernel computes pixels in pairs of equal phase; an unpaired pixel costs more).
fn balanced_tile(p: &ConvParams<'_>, smlad: bool) -> usize {
    let ow = p.geometry.output.w;
    let most = largest_tile(p, smlad);
    if most == 0 {
        return 0;
    }
    let tile = ow.div_ceil(ow.div_ceil(most));
    let unit = 2 * phase::axes(p).1.phases();
    let even = tile.next_multiple_of(unit);
    if even <= most {
        even
    } else {
        tile
    }
}

/// The most output pixels per tile whose input tile fits [`TILE_CAPACITY`] (0: not even one).
fn largest_tile(p: &ConvParams<'_>, smlad: bool) -> usize {
    let (mut lo, mut hi) = (0usize, p.geometry.output.w);
    while lo < hi {
        let mid = (lo + hi).div_ceil(2);
        if conv::tile_len(p, mid, smlad) <= TILE_CAPACITY {
            lo = mid;
        } else {
            hi = mid - 1;
        }
    }
    lo
}

/// [`Optimized`] restricted to serial rows and stack tiles (what it does without `std`).
#[derive(Clone, Copy, Debug, Default)]
pub struct StackTiles;

/// [`Optimized`] restricted to serial, buffer-free int8 rows (its fallback without `std`).
#[derive(Clone, Copy, Debug, Default)]
pub struct Int8Rows;

/// The kernels a Cortex-M with the DSP extension runs, on any target: [`StackTiles`] with the
/// 2-channel x 2-pixel `SMLAD` micro-kernel of `arm.rs` (the same Rust tiling, pairing and
/// tails; off the DSP targets only the instruction is swapped for a portable `smlad`) and the
/// table-driven addition (never the AVX-512 one). On a DSP target it is [`Optimized`] without
/// `std`. The host's conformance suite runs it byte for byte against [`super::Reference`].
#[derive(Clone, Copy, Debug, Default)]
pub struct SmladTiles;

macro_rules! optimized_backend {
    ($ty:ty, $name:expr, $mode:expr) => {
        optimized_backend!($ty, $name, $mode, true);
    };
    ($ty:ty, $name:expr, $mode:expr, $vector_add:expr) => {
        impl Backend for $ty {
            const NAME: &'static str = $name;

            fn conv2d(
                p: &ConvParams<'_>,
                input: &[i8],
                output: &mut [i8],
            ) -> Result<(), KernelError> {
                p.validate(false, input.len(), output.len())?;
                run_conv(p, input, output, $mode);
                Ok(())
            }

            fn conv_transpose2d(
                p: &ConvParams<'_>,
                input: &[i8],
                output: &mut [i8],
            ) -> Result<(), KernelError> {
                p.validate(true, input.len(), output.len())?;
                run_conv(p, input, output, $mode);
                Ok(())
            }

            fn conv_row(
                p: &ConvParams<'_>,
                input: Rows<'_>,
                oy: usize,
                row: &mut [i8],
            ) -> Result<(), KernelError> {
                p.validate_row(&input, oy, row.len())?;
                one_row(p, &input, oy, row, $mode);
                Ok(())
            }

            fn add(
                p: &AddParams,
                a: &[i8],
                b: &[i8],
                output: &mut [i8],
            ) -> Result<(), KernelError> {
                add(p, a, b, output, $vector_add)
            }

            fn add_in_place(p: &AddParams, a: &mut [i8], b: &[i8]) -> Result<(), KernelError> {
                add_in_place(p, a, b, $vector_add)
            }

            fn eca(
                p: &EcaParams<'_>,
                shape: Shape,
                input: &[i8],
                output: &mut [i8],
            ) -> Result<(), KernelError> {
                eca(p, shape, input, output)
            }

            fn eca_in_place(
                p: &EcaParams<'_>,
                shape: Shape,
                data: &mut [i8],
            ) -> Result<(), KernelError> {
                eca_in_place(p, shape, data)
            }

            fn resample_row(
                g: &ResampleGeometry,
                input: Rows<'_>,
                oy: usize,
                row: &mut [i8],
            ) -> Result<(), KernelError> {
                g.validate_row(&input, oy, row.len())?;
                upsample::row(g, &input, oy, row);
                Ok(())
            }

            fn resample(
                g: &ResampleGeometry,
                input: &[i8],
                output: &mut [i8],
            ) -> Result<(), KernelError> {
                resample(g, input, output, $mode)
            }
        }
    };
}

optimized_backend!(Optimized, "optimized", Mode::Best);
optimized_backend!(StackTiles, "optimized (stack tiles)", Mode::Stack);
optimized_backend!(Int8Rows, "optimized (int8 rows)", Mode::Int8);
optimized_backend!(
    SmladTiles,
    "optimized (Cortex-M: smlad tiles, table addition)",
    Mode::Smlad,
    false
);

/// [`Optimized`] restricted to serial rows and the AVX-512 VNNI kernel for every convolution
/// (any output channel count), so that the conformance suite exercises it on its own; on a CPU
/// without AVX-512 VNNI it is [`Optimized`].
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[derive(Clone, Copy, Debug, Default)]
pub struct Avx512Vnni;

#[cfg(all(feature = "std", target_arch = "x86_64"))]
impl Avx512Vnni {
    /// True when this CPU runs the VNNI kernel (AVX-512F and AVX-512 VNNI detected).
    pub fn available() -> bool {
        x86::available()
    }
}

#[cfg(all(feature = "std", target_arch = "x86_64"))]
optimized_backend!(Avx512Vnni, "optimized (avx512 vnni)", Mode::Vnni);

/// A whole-tensor resampling, row by row ([`upsample::row`]); with `std` (in [`Mode::Best`])
/// rows in parallel.
fn resample(
    g: &ResampleGeometry,
    input: &[i8],
    output: &mut [i8],
    mode: Mode,
) -> Result<(), KernelError> {
    g.validate(input.len(), output.len())?;
    let rows = Rows::whole(input, g.input.w * g.input.c, g.input.h)?;
    let row_len = g.output.w * g.output.c;
    if row_len == 0 {
        return Ok(());
    }
    let _ = mode;
    #[cfg(feature = "std")]
    if mode == Mode::Best {
        use rayon::prelude::*;
        output
            .par_chunks_mut(row_len)
            .enumerate()
            .for_each(|(oy, row)| upsample::row(g, &rows, oy, row));
        return Ok(());
    }
    for (oy, row) in output.chunks_mut(row_len).enumerate() {
        upsample::row(g, &rows, oy, row);
    }
    Ok(())
}

/// `out = a + b`: the AVX-512 kernel where `vector` and the CPU has it, else the tables.
fn add(
    p: &AddParams,
    a: &[i8],
    b: &[i8],
    output: &mut [i8],
    vector: bool,
) -> Result<(), KernelError> {
    check_add(p, a.len(), b.len(), output.len())?;
    let _ = vector;
    let (ta, tb) = add_tables(p);
    let run = |a: &[i8], b: &[i8], out: &mut [i8]| {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if vector && x86::available() {
            return x86::add(p, a, b, out);
        }
        #[cfg(eca_grasp_mve)]
        if vector {
            return mve_asm::add(p, &ta, &tb, a, b, out);
        }
        for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
            *o = p.finish(ta[x as u8 as usize], tb[y as u8 as usize]);
        }
    };
    #[cfg(feature = "std")]
    {
        use rayon::prelude::*;
        output
            .par_chunks_mut(ADD_CHUNK)
            .zip(a.par_chunks(ADD_CHUNK))
            .zip(b.par_chunks(ADD_CHUNK))
            .for_each(|((o, a), b)| run(a, b, o));
    }
    #[cfg(not(feature = "std"))]
    run(a, b, output);
    Ok(())
}

/// `a = a + b` ([`add`]'s choice of kernel).
fn add_in_place(p: &AddParams, a: &mut [i8], b: &[i8], vector: bool) -> Result<(), KernelError> {
    check_add(p, a.len(), b.len(), a.len())?;
    let _ = vector;
    let (ta, tb) = add_tables(p);
    let run = |a: &mut [i8], b: &[i8]| {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if vector && x86::available() {
            return x86::add_in_place(p, a, b);
        }
        #[cfg(eca_grasp_mve)]
        if vector {
            return mve_asm::add_in_place(p, &ta, &tb, a, b);
        }
        for (x, &y) in a.iter_mut().zip(b) {
            *x = p.finish(ta[*x as u8 as usize], tb[y as u8 as usize]);
        }
    };
    #[cfg(feature = "std")]
    {
        use rayon::prelude::*;
        a.par_chunks_mut(ADD_CHUNK)
            .zip(b.par_chunks(ADD_CHUNK))
            .for_each(|(a, b)| run(a, b));
    }
    #[cfg(not(feature = "std"))]
    run(a, b);
    Ok(())
}

fn eca(
    p: &EcaParams<'_>,
    shape: Shape,
    input: &[i8],
    output: &mut [i8],
) -> Result<(), KernelError> {
    p.validate(shape, input.len(), output.len())?;
    let mut means = [0i16; ECA_MAX_CHANNELS];
    eca_means(p, shape, input, &mut means);
    let c = shape.c;
    let mut c0 = 0;
    while c0 < c {
        let nb = ECA_BLOCK.min(c - c0);
        let gates = eca_gates(p, c, &means, c0, nb);
        // Helium: all channels in one block, four per vector.
        #[cfg(eca_grasp_mve)]
        if nb == c {
            mve_asm::eca_scale(p, &gates[..nb], input, output);
            break;
        }
        for (src, dst) in input.chunks_exact(c).zip(output.chunks_exact_mut(c)) {
            for ((o, &q), &g) in dst[c0..c0 + nb]
                .iter_mut()
                .zip(&src[c0..c0 + nb])
                .zip(&gates[..nb])
            {
                *o = p.scale(q, g);
            }
        }
        c0 += nb;
    }
    Ok(())
}

fn eca_in_place(p: &EcaParams<'_>, shape: Shape, data: &mut [i8]) -> Result<(), KernelError> {
    p.validate(shape, data.len(), data.len())?;
    let mut means = [0i16; ECA_MAX_CHANNELS];
    eca_means(p, shape, data, &mut means);
    let c = shape.c;
    let mut c0 = 0;
    while c0 < c {
        let nb = ECA_BLOCK.min(c - c0);
        let gates = eca_gates(p, c, &means, c0, nb);
        #[cfg(eca_grasp_mve)]
        if nb == c {
            mve_asm::eca_scale_in_place(p, &gates[..nb], data);
            break;
        }
        for px in data.chunks_exact_mut(c) {
            for (q, &g) in px[c0..c0 + nb].iter_mut().zip(&gates[..nb]) {
                *q = p.scale(*q, g);
            }
        }
        c0 += nb;
    }
    Ok(())
}

/// `term_a` / `term_b` for every int8 value, indexed by `q as u8`.
fn add_tables(p: &AddParams) -> ([i32; 256], [i32; 256]) {
    let mut ta = [0i32; 256];
    let mut tb = [0i32; 256];
    for i in 0..256 {
        let q = i as u8 as i8;
        ta[i] = p.term_a(q);
        tb[i] = p.term_b(q);
    }
    (ta, tb)
}

/// Channel means, summing [`ECA_BLOCK`] channels per pass over the pixels.
fn eca_means(p: &EcaParams<'_>, shape: Shape, input: &[i8], means: &mut [i16]) {
    let c = shape.c;
    let pixels = shape.h * shape.w;
    let mut c0 = 0;
    while c0 < c {
        let nb = ECA_BLOCK.min(c - c0);
        let mut sums = [0i32; ECA_BLOCK];
        // Helium: 16 channels per pass over the pixels, four vector accumulators.
        #[cfg(eca_grasp_mve)]
        if nb.is_multiple_of(16) {
            for b in (0..nb).step_by(16) {
                match mve_asm::eca_sums16(input, c, c0 + b, pixels) {
                    Some(s16) => sums[b..b + 16].copy_from_slice(&s16),
                    None => {
                        for px in input.chunks_exact(c) {
                            for (s, &q) in sums[b..b + 16].iter_mut().zip(&px[c0 + b..]) {
                                *s = s.wrapping_add(q as i32);
                            }
                        }
                    }
                }
            }
            for (m, &s) in means[c0..c0 + nb].iter_mut().zip(&sums[..nb]) {
                *m = p.channel_mean(s, pixels) as i16;
            }
            c0 += nb;
            continue;
        }
        for px in input.chunks_exact(c) {
            for (s, &q) in sums[..nb].iter_mut().zip(&px[c0..c0 + nb]) {
                *s = s.wrapping_add(q as i32);
            }
        }
        for (m, &s) in means[c0..c0 + nb].iter_mut().zip(&sums[..nb]) {
            // |mean| <= 255 * 2^ECA_MEAN_FRAC_BITS fits an i16
            *m = p.channel_mean(s, pixels) as i16;
        }
        c0 += nb;
    }
}

/// Gates of channels `c0..c0 + nb` from the means (Conv1d with zero padding, then the table).
fn eca_gates(
    p: &EcaParams<'_>,
    channels: usize,
    means: &[i16],
    c0: usize,
    nb: usize,
) -> [i32; ECA_BLOCK] {
    let k = p.weights.len();
    let r = (k - 1) / 2;
    let mut gates = [0i32; ECA_BLOCK];
    for (j, g) in gates[..nb].iter_mut().enumerate() {
        let c = c0 + j;
        // taps t with 0 <= c + t - r < channels
        let t0 = r.saturating_sub(c);
        let t1 = k.min(channels + r - c);
        let mut acc = 0i32;
        for t in t0..t1 {
            acc += p.weights[t] as i32 * means[c + t - r] as i32;
        }
        *g = p.gate(acc);
    }
    gates
}
