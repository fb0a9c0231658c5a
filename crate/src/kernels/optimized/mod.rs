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
//! * With the `std` feature, the tensor schedule's output rows are computed in parallel with
//!   rayon (the streamed schedule's rows one at a time, each on its calling thread); every
//!   row is computed by the same code either way, so results are bit-identical.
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
use super::wide::CheckedWideConv;
use super::{
    AddParams, Backend, ConvKernel, ConvParams, EcaParams, KernelError, Reference,
    ResampleGeometry, Route, Rows, WeightLayout, ECA_MAX_CHANNELS,
};
use crate::graph::Shape;

mod arm;
mod conv;
mod conv_i8;
mod dot;
#[cfg(feature = "std")]
mod host;
#[cfg(feature = "std")]
pub(crate) use host::HostPack;
pub mod mve;
#[cfg(eca_grasp_mve)]
pub mod mve_asm;
mod phase;
#[cfg(all(test, feature = "std"))]
mod test_layer;
mod upsample;
mod wide_dsp;
/// Whether the SMLAD kernels compute a 16x8 convolution (for the unit tests' counts).
#[cfg(test)]
pub(crate) fn wide_dsp_eligible(p: &super::wide::WideConv<'_>) -> bool {
    wide_dsp::eligible(p) || wide_dsp::eligible8(p)
}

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

/// The [`Route`] the rows of convolution `p` take in configuration `mode`: chosen once, when
/// the layer is prepared, and not again per row (the only place where the backends' choices
/// are made).
fn choose_route(p: &ConvParams<'_>, mode: Mode) -> Route {
    let g = p.geometry;
    let _ = g;
    // Weights packed for the Helium strips: that route, or none of this target's (the
    // caller refuses the layer, or on the host runs the reference rows).
    if p.layout != WeightLayout::Ohwi {
        #[cfg(eca_grasp_mve)]
        if mode != Mode::Int8 && mve::fits(p) {
            return Route::Helium;
        }
        return Route::Generic;
    }
    // The AVX-512 VNNI kernel runs dense convolutions only; dilated ones take the int16 tiles.
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if g.spec.dilation == 1 && x86::available() {
        match mode {
            Mode::Best if g.output.c >= VNNI_MIN_OUT_C => return Route::Vnni,
            Mode::Vnni => return Route::Vnni,
            _ => {}
        }
    }
    // `Mode::Best`, or `Mode::Vnni` on a CPU without VNNI.
    #[cfg(feature = "std")]
    if mode != Mode::Stack && mode != Mode::Int8 && mode != Mode::Smlad {
        return Route::HostRows;
    }
    // Helium: int8 operands, `VMLADAVA` (every dense layer whose strip fits its stack
    // buffer; dilated ones take the int16 tiles).
    #[cfg(eca_grasp_mve)]
    if mode != Mode::Int8 && mve::fits(p) {
        return Route::Helium;
    }
    if one_channel_direct(p, mode) {
        return Route::OneChannel;
    }
    let smlad = mode.smlad();
    let tile = balanced_tile(p, smlad);
    if mode != Mode::Int8 && tile > 0 && conv::weights_len(p, smlad) <= WEIGHT_CAPACITY {
        Route::Tiles { tile }
    } else {
        Route::Int8
    }
}

/// The route of kernel `k` in configuration `mode` of backend `name`: the one chosen at
/// prepare time, or chosen now for a kernel another backend prepared.
fn route_of(k: &ConvKernel<'_>, name: &str, mode: Mode) -> Route {
    k.route_for(name)
        .unwrap_or_else(|| choose_route(k.params(), mode))
}

/// A kernel another backend prepared whose weights none of this target's kernels read
/// ([`Route::Generic`] from [`choose_route`]: packed for another target): with `std` the
/// reference computes it (`reference`); a board build refuses it, as its `prepare_conv` does,
/// and links no reference kernel for it.
fn foreign_layout(
    k: &ConvKernel<'_>,
    name: &'static str,
    reference: impl FnOnce(&ConvKernel<'_>) -> Result<(), KernelError>,
) -> Result<(), KernelError> {
    #[cfg(feature = "std")]
    {
        let _ = name;
        reference(k)
    }
    #[cfg(not(feature = "std"))]
    {
        let _ = reference;
        Err(KernelError::WeightLayout {
            layout: k.params().layout,
            backend: name,
        })
    }
}

/// A prepared (transposed) convolution over whole tensors, row by row, along `route`.
fn run_conv(p: &ConvParams<'_>, route: Route, input: &[i8], output: &mut [i8], mode: Mode) {
    let g = p.geometry;
    let row_len = g.output.w * g.output.c;
    if row_len == 0 {
        return;
    }
    // Checked: the input holds `h` rows of `w * c` values.
    let Ok(rows) = Rows::whole(input, g.input.w * g.input.c, g.input.h) else {
        return;
    };
    let _ = mode;
    // Helium: the weights reordered once, one dot product per output pixel.
    #[cfg(eca_grasp_mve)]
    if route == Route::Helium && mve::conv_tensor::<mve_asm::Mve>(p, &rows, output) {
        return;
    }
    match route {
        Route::OneChannel => {
            for (oy, row) in output.chunks_mut(row_len).enumerate() {
                arm::conv_row_1ch(p, &rows, oy, row);
            }
        }
        Route::Tiles { tile } => {
            // One set of stack tiles for the whole tensor (not zeroed again for every row).
            let mut bufs = TileBufs::new();
            for (oy, row) in output.chunks_mut(row_len).enumerate() {
                serial_row(p, &rows, oy, row, tile, mode.smlad(), &mut bufs);
            }
        }
        _ => {
            for (oy, row) in output.chunks_mut(row_len).enumerate() {
                plain_row(p, &rows, oy, row, route);
            }
        }
    }
}

/// A prepared convolution over whole tensors on a host route ([`Route::HostRows`],
/// [`Route::Vnni`]; `std`), with the weights packed when it was prepared (`pack`; `None`: a
/// kernel another backend prepared, packed here). False for the other routes.
#[cfg(feature = "std")]
fn host_conv(
    p: &ConvParams<'_>,
    route: Route,
    pack: Option<&HostPack>,
    input: &[i8],
    output: &mut [i8],
    mode: Mode,
) -> bool {
    if !matches!(route, Route::HostRows | Route::Vnni) {
        return false;
    }
    let g = p.geometry;
    let row_len = g.output.w * g.output.c;
    if row_len == 0 {
        return true;
    }
    #[cfg(target_arch = "x86_64")]
    if route == Route::Vnni {
        x86::conv(
            p,
            pack.and_then(|k| k.vnni.as_ref()),
            input,
            output,
            mode == Mode::Best,
        );
        return true;
    }
    // Checked: the input holds `h` rows of `w * c` values.
    let Ok(rows) = Rows::whole(input, g.input.w * g.input.c, g.input.h) else {
        return true;
    };
    use rayon::prelude::*;
    let tile = g.output.w;
    let smlad = mode.smlad();
    let widened = pack.and_then(|k| k.widened.as_ref()).filter(|_| !smlad);
    // Widened weights are read where they were packed: no weight buffer then.
    let (xl, wl) = (
        conv::tile_len(p, tile, smlad),
        if widened.is_some() {
            0
        } else {
            conv::weights_len(p, smlad)
        },
    );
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
                return x86::tiles_row(p, &rows, oy, row, 0..tile, tile, x, w, widened);
            }
            #[cfg(not(target_arch = "x86_64"))]
            if !smlad {
                return conv::conv_row_pixels::<false>(
                    p,
                    &rows,
                    oy,
                    row,
                    0..tile,
                    tile,
                    x,
                    w,
                    widened,
                );
            }
            tiles_row(p, &rows, oy, row, tile, x, w, cache, smlad)
        },
    );
    true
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

/// One output row of the int16 stack tiles ([`Route::Tiles`], `tile` pixels each). Not
/// inlined: its callers' code does not then change its register allocation.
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
    tile: usize,
    smlad: bool,
    bufs: &mut TileBufs,
) {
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
}

/// One output row of a route that needs no int16 tiles: Helium strips, the one-channel
/// heads, or the buffer-free int8 loops (also where a route does not apply on this target).
fn plain_row(p: &ConvParams<'_>, rows: &Rows<'_>, oy: usize, row: &mut [i8], route: Route) {
    // Helium: int8 operands, `VMLADAVA`.
    #[cfg(eca_grasp_mve)]
    if route == Route::Helium && mve::conv_row::<mve_asm::Mve>(p, rows, oy, row) {
        return;
    }
    if route == Route::OneChannel {
        arm::conv_row_1ch(p, rows, oy, row);
    } else if p.geometry.spec.transposed {
        conv_i8::conv_transpose2d_row(p, rows, oy, row);
    } else {
        conv_i8::conv2d_row(p, rows, oy, row);
    }
}

/// One output row of a prepared convolution along `route` ([`Backend::conv_row_prepared`]):
/// [`Route::HostRows`] and [`Route::Vnni`] (`std`) take `host::conv_row`, with per-thread
/// int16 buffers on the heap.
fn one_row(
    p: &ConvParams<'_>,
    route: Route,
    rows: &Rows<'_>,
    oy: usize,
    row: &mut [i8],
    mode: Mode,
) {
    match route {
        // (With `std` the backends' `conv_row_prepared` takes these routes itself, with the
        // weights the kernel packed; this arm, widening per row, is what is left without a
        // kernel to carry them.)
        #[cfg(feature = "std")]
        Route::HostRows | Route::Vnni => host::conv_row(p, rows, oy, row, mode.smlad(), None),
        // The int16 tiles, made (and zeroed) for this row only: a row call keeps no state.
        Route::Tiles { tile } => {
            serial_row(p, rows, oy, row, tile, mode.smlad(), &mut TileBufs::new())
        }
        _ => plain_row(p, rows, oy, row, route),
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

            fn prepare_conv<'a>(p: &ConvParams<'a>) -> Result<ConvKernel<'a>, KernelError> {
                let g = p.geometry;
                p.validate(g.spec.transposed, g.input_len(), g.output_len())?;
                let route = choose_route(p, $mode);
                // A layer packed for another target: a board configuration refuses it; the
                // host's `Optimized` computes it with the reference rows (the tool unpacks
                // such blobs when it reads them, `blob::unpack`).
                if route == Route::Generic && !(cfg!(feature = "std") && $mode == Mode::Best) {
                    return Err(KernelError::WeightLayout {
                        layout: p.layout,
                        backend: Self::NAME,
                    });
                }
                let kernel = ConvKernel::checked(*p, route, Self::NAME);
                // The host's weights packed now, once (never per call or row).
                #[cfg(feature = "std")]
                let kernel = match HostPack::new(p, route, $mode.smlad()) {
                    Some(pack) => kernel.with_host_pack(pack),
                    None => kernel,
                };
                Ok(kernel)
            }

            fn conv_prepared(
                k: &ConvKernel<'_>,
                input: &[i8],
                output: &mut [i8],
            ) -> Result<(), KernelError> {
                k.check_tensor(input.len(), output.len())?;
                let route = route_of(k, Self::NAME, $mode);
                if route == Route::Generic {
                    return foreign_layout(k, Self::NAME, |k| {
                        Reference::conv_prepared(k, input, output)
                    });
                }
                #[cfg(feature = "std")]
                if host_conv(
                    k.params(),
                    route,
                    k.host_pack(Self::NAME),
                    input,
                    output,
                    $mode,
                ) {
                    return Ok(());
                }
                run_conv(k.params(), route, input, output, $mode);
                Ok(())
            }

            fn wide_conv_checked(
                p: &CheckedWideConv<'_>,
                input: &[u8],
                output: &mut [u8],
            ) -> Result<(), KernelError> {
                // The `SMLAD` kernels where they are this configuration's (an int16 input,
                // 2-aligned in memory as the arena's tensors are).
                if $mode.smlad() && wide_dsp::eligible(p) {
                    if let Ok(x) = bytemuck::try_cast_slice::<u8, i16>(input) {
                        p.check_buffers(input.len(), output.len())?;
                        wide_dsp::conv16(p, x, output);
                        return Ok(());
                    }
                }
                if $mode.smlad() && wide_dsp::eligible8(p) {
                    p.check_buffers(input.len(), output.len())?;
                    wide_dsp::conv8(p, bytemuck::cast_slice(input), output);
                    return Ok(());
                }
                p.run(input, output)
            }

            fn wide_conv_row_checked(
                p: &CheckedWideConv<'_>,
                input: Rows<'_>,
                oy: usize,
                row: &mut [u8],
            ) -> Result<(), KernelError> {
                // The `SMLAD` kernels' rows (on every mode: a row is too short for the host's
                // gathering kernel to pay, and their sums are exact, so the bytes are the
                // reference's).
                let ring = bytemuck::cast_slice::<i8, u8>(input.data());
                if wide_dsp::eligible(p) {
                    if let Ok(x) = bytemuck::try_cast_slice::<u8, i16>(ring) {
                        p.check_row(&input, oy, row.len())?;
                        wide_dsp::conv16_row(p, x, input.slots(), oy, row);
                        return Ok(());
                    }
                }
                if wide_dsp::eligible8(p) {
                    p.check_row(&input, oy, row.len())?;
                    wide_dsp::conv8_row(p, input.data(), input.slots(), oy, row);
                    return Ok(());
                }
                p.run_row_direct(input, oy, row)
            }

            fn conv_row_prepared(
                k: &ConvKernel<'_>,
                input: Rows<'_>,
                oy: usize,
                row: &mut [i8],
            ) -> Result<(), KernelError> {
                k.check_row(&input, oy, row.len())?;
                let route = route_of(k, Self::NAME, $mode);
                if route == Route::Generic {
                    return foreign_layout(k, Self::NAME, |k| {
                        Reference::conv_row_prepared(k, input, oy, row)
                    });
                }
                #[cfg(feature = "std")]
                if matches!(route, Route::HostRows | Route::Vnni) {
                    // The streamed schedule's rows of a VNNI layer: the VNNI tiles on a window
                    // of the rows, with the weights packed at prepare time.
                    #[cfg(target_arch = "x86_64")]
                    if route == Route::Vnni {
                        if let Some(vnni) = k.host_pack(Self::NAME).and_then(|h| h.vnni.as_ref()) {
                            x86::conv_rows(k.params(), vnni, &input, oy, row);
                            return Ok(());
                        }
                    }
                    // Else the int16 tiles, with the weights widened at prepare time.
                    let widened = k.host_pack(Self::NAME).and_then(|h| h.widened.as_ref());
                    host::conv_row(k.params(), &input, oy, row, $mode.smlad(), widened);
                    return Ok(());
                }
                one_row(k.params(), route, &input, oy, row, $mode);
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

            fn eca_scale(p: &EcaParams<'_>, gates: &[i32], input: &[i8], out: &mut [i8]) {
                eca_scale(p, gates, input, out);
            }

            fn eca_scale_in_place(p: &EcaParams<'_>, gates: &[i32], data: &mut [i8]) {
                eca_scale_in_place(p, gates, data);
            }

            fn channel_sums(sums: &mut [i32], data: &[i8]) {
                channel_sums(sums, data);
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

/// ECA over a whole tensor: the channel sums ([`channel_sums`]), the gates
/// ([`EcaParams::sums_to_gates`], the one definition both schedules use), then the scaling
/// ([`eca_scale`]).
fn eca(
    p: &EcaParams<'_>,
    shape: Shape,
    input: &[i8],
    output: &mut [i8],
) -> Result<(), KernelError> {
    p.validate(shape, input.len(), output.len())?;
    let mut gates = [0i32; ECA_MAX_CHANNELS];
    let gates = eca_gates(p, shape, input, &mut gates)?;
    eca_scale(p, gates, input, output);
    Ok(())
}

/// [`eca`] in place (every sum is taken before anything is overwritten).
fn eca_in_place(p: &EcaParams<'_>, shape: Shape, data: &mut [i8]) -> Result<(), KernelError> {
    p.validate(shape, data.len(), data.len())?;
    let mut gates = [0i32; ECA_MAX_CHANNELS];
    let gates = eca_gates(p, shape, data, &mut gates)?;
    eca_scale_in_place(p, gates, data);
    Ok(())
}

/// The `shape.c` gates of a whole ECA input, in `buf`.
fn eca_gates<'b>(
    p: &EcaParams<'_>,
    shape: Shape,
    input: &[i8],
    buf: &'b mut [i32; ECA_MAX_CHANNELS],
) -> Result<&'b [i32], KernelError> {
    let gates = buf.get_mut(..shape.c).ok_or(KernelError::TooManyChannels {
        found: shape.c,
        max: ECA_MAX_CHANNELS,
    })?;
    channel_sums(gates, input);
    p.sums_to_gates(gates, shape.h * shape.w)?;
    Ok(gates)
}

/// ECA's scaling of whole pixels: Helium 4 channels per instruction, else
/// [`EcaParams::scale_pixels`].
fn eca_scale(p: &EcaParams<'_>, gates: &[i32], input: &[i8], out: &mut [i8]) {
    #[cfg(eca_grasp_mve)]
    {
        mve_asm::eca_scale(p, gates, input, out);
    }
    #[cfg(not(eca_grasp_mve))]
    p.scale_pixels(gates, input, out);
}

/// [`eca_scale`] in place.
fn eca_scale_in_place(p: &EcaParams<'_>, gates: &[i32], data: &mut [i8]) {
    #[cfg(eca_grasp_mve)]
    {
        mve_asm::eca_scale_in_place(p, gates, data);
    }
    #[cfg(not(eca_grasp_mve))]
    p.scale_pixels_in_place(gates, data);
}

/// `sums[c] += data[px][c]` over whole pixels ([`Backend::channel_sums`]): Helium 16
/// channels per pass over the pixels where the channels come in sixteens, else
/// [`ECA_BLOCK`] channels per pass.
fn channel_sums(sums: &mut [i32], data: &[i8]) {
    let c = sums.len();
    if c == 0 {
        return;
    }
    #[cfg(eca_grasp_mve)]
    if c.is_multiple_of(16) {
        let pixels = data.len() / c;
        for c0 in (0..c).step_by(16) {
            let block = &mut sums[c0..c0 + 16];
            match mve_asm::eca_sums16(data, c, c0, pixels) {
                Some(s16) => {
                    for (s, v) in block.iter_mut().zip(s16) {
                        *s = s.wrapping_add(v);
                    }
                }
                None => {
                    for px in data.chunks_exact(c) {
                        for (s, &q) in block.iter_mut().zip(&px[c0..]) {
                            *s = s.wrapping_add(q as i32);
                        }
                    }
                }
            }
        }
        return;
    }
    let mut c0 = 0;
    while c0 < c {
        let nb = ECA_BLOCK.min(c - c0);
        for px in data.chunks_exact(c) {
            for (s, &q) in sums[c0..c0 + nb].iter_mut().zip(&px[c0..c0 + nb]) {
                *s = s.wrapping_add(q as i32);
            }
        }
        c0 += nb;
    }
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
