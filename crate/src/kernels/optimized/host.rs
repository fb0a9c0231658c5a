//! The host's (`std`) single output rows of [`Backend::conv_row`](crate::kernels::Backend::conv_row),
//! what the streamed schedule runs off the AVX-512 VNNI layers: the int16 tiles (with AVX2 on
//! an x86_64 CPU that has it), with buffers that persist per thread instead of being allocated
//! per row.

use core::cell::RefCell;
use core::ops::Range;
use std::vec::Vec;

use super::conv::{self, conv_row_pixels, Widened};
use crate::kernels::{ConvParams, Route, Rows};

/// The weights a host configuration of [`super::Optimized`] packs for a layer once, when it
/// prepares it ([`HostPack::new`], from its `prepare_conv`), held by the layer's
/// [`ConvKernel`](crate::kernels::ConvKernel): no call or row packs them again.
pub(crate) struct HostPack {
    /// The int16 tiles' weights, widened ([`Route::HostRows`]; a [`Route::Vnni`] layer's
    /// rows, in either schedule, run the VNNI kernel on its own pack).
    pub(super) widened: Option<Widened>,
    /// The AVX-512 VNNI kernel's packed weights ([`Route::Vnni`]).
    #[cfg(target_arch = "x86_64")]
    pub(super) vnni: Option<super::x86::Packed>,
}

impl HostPack {
    /// The weights of validated layer `p` packed for `route`'s kernels (`None`: a route whose
    /// kernels read the blob's weights as they are, or the `SMLAD` micro-kernel's
    /// configurations, which widen per row as the boards do).
    pub(super) fn new(p: &ConvParams<'_>, route: Route, smlad: bool) -> Option<Self> {
        if smlad || !matches!(route, Route::HostRows | Route::Vnni) {
            return None;
        }
        Some(HostPack {
            widened: (route == Route::HostRows).then(|| Widened::new(p)),
            #[cfg(target_arch = "x86_64")]
            vnni: (route == Route::Vnni).then(|| super::x86::pack(p)),
        })
    }

    /// Bytes it holds.
    pub(crate) fn bytes(&self) -> usize {
        #[cfg(target_arch = "x86_64")]
        let vnni = self.vnni.as_ref().map_or(0, super::x86::Packed::bytes);
        #[cfg(not(target_arch = "x86_64"))]
        let vnni = 0;
        self.widened.as_ref().map_or(0, Widened::bytes) + vnni
    }
}

impl core::fmt::Debug for HostPack {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        #[cfg(target_arch = "x86_64")]
        let vnni = self.vnni.is_some();
        #[cfg(not(target_arch = "x86_64"))]
        let vnni = false;
        f.debug_struct("HostPack")
            .field(
                "row_variants",
                &self.widened.as_ref().map(Widened::variants),
            )
            .field("vnni", &vnni)
            .field("bytes", &self.bytes())
            .finish()
    }
}

/// Per-thread int16 buffers (input tile, weight block).
#[derive(Default)]
struct Scratch {
    x: Vec<i16>,
    w: Vec<i16>,
}

std::thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// `v` grown (never shrunk) to at least `n` values.
fn at_least<T: Copy + Default>(v: &mut Vec<T>, n: usize) -> &mut [T] {
    if v.len() < n {
        v.resize(n, T::default());
    }
    &mut v[..n]
}

/// Output row `oy` of a validated convolution (`row`: `out_w * out_c` values), with the
/// `SMLAD` micro-kernel or the dot-product one, on the calling thread (a row split across
/// two threads was slower: see the README's host speed section); `packed`: the dot-product
/// kernel's weights widened at prepare time (else widened here).
pub(super) fn conv_row(
    p: &ConvParams<'_>,
    rows: &Rows<'_>,
    oy: usize,
    row: &mut [i8],
    smlad: bool,
    packed: Option<&Widened>,
) {
    let g = p.geometry;
    if g.output.w == 0 || g.output.c == 0 {
        return;
    }
    // Taken out of the thread's slot while in use (a caller's rayon thread waiting for other
    // work may run another row's call meanwhile).
    let mut s = SCRATCH.with(|s| core::mem::take(&mut *s.borrow_mut()));
    pixels(p, rows, oy, row, 0..g.output.w, &mut s, smlad, packed);
    SCRATCH.with(|slot| *slot.borrow_mut() = s);
}

/// Pixels `px` of row `oy` into `row` (the whole row), one tile, buffers from `s`.
#[allow(clippy::too_many_arguments)]
fn pixels(
    p: &ConvParams<'_>,
    rows: &Rows<'_>,
    oy: usize,
    row: &mut [i8],
    px: Range<usize>,
    s: &mut Scratch,
    smlad: bool,
    packed: Option<&Widened>,
) {
    let tile = px.len();
    let x = at_least(&mut s.x, conv::tile_len(p, tile, smlad));
    // Widened weights are read where they were packed; the block buffer only without them.
    let wl = if packed.is_some() && !smlad {
        0
    } else {
        conv::weights_len(p, smlad)
    };
    let w = at_least(&mut s.w, wl);
    if smlad {
        conv_row_pixels::<true>(p, rows, oy, row, px, tile, x, w, None);
        return;
    }
    #[cfg(target_arch = "x86_64")]
    super::x86::tiles_row(p, rows, oy, row, px, tile, x, w, packed);
    #[cfg(not(target_arch = "x86_64"))]
    conv_row_pixels::<false>(p, rows, oy, row, px, tile, x, w, packed);
}

#[cfg(test)]
mod tests {
    use super::super::test_layer::TestLayer;
    use super::*;
    use crate::graph::{ConvSpec, Shape};
    use crate::kernels::{Backend, Reference};
    use crate::rng::Rng;

    /// Long rows against the reference's whole tensor: a plain, a strided, a dilated and a
    /// transposed convolution, with the dot-product micro-kernel (weights widened at prepare
    /// time and per row) and the `SMLAD` one.
    #[test]
    fn rows_equal_the_reference() {
        let specs = [
            (false, 3, 1, 1, 1, 0),
            (false, 4, 2, 1, 1, 0),
            (false, 3, 1, 2, 2, 0),
            (true, 4, 2, 1, 1, 1),
        ];
        let mut rng = Rng::new(0xC0FF_EE00);
        for (transposed, k, stride, pad, dilation, out_pad) in specs {
            let (in_c, out_c) = (24usize, 20usize);
            let spec = ConvSpec {
                transposed,
                in_c,
                out_c,
                k,
                stride,
                pad,
                out_pad,
                dilation,
            };
            let layer = TestLayer::new(spec, Shape::new(in_c, 7, 161), &mut rng, 2000, 3, -5);
            let (g, input, p) = (layer.geometry, &layer.input, layer.params());
            let ol = g.output.w * g.output.c;
            let mut want = vec![0i8; g.output_len()];
            Reference::conv(&p, input, &mut want).unwrap();
            let rows = Rows::whole(input, g.input.w * in_c, g.input.h).unwrap();
            // The weights widened once (the prepared layer's) and widened per row.
            let widened = Widened::new(&p);
            assert!(
                widened.variants() >= 2,
                "{spec:?}: edge rows have variants of their own"
            );
            for (smlad, packed) in [(false, None), (false, Some(&widened)), (true, None)] {
                let mut got = vec![0x55i8; g.output_len()];
                for (oy, row) in got.chunks_mut(ol).enumerate() {
                    conv_row(&p, &rows, oy, row, smlad, packed);
                }
                let packed = packed.is_some();
                assert_eq!(got, want, "{spec:?} smlad {smlad} packed {packed}");
            }
        }
    }
}
