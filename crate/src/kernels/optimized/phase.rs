//! The phase geometry shared by the int16-tile row kernels (`conv.rs`, the Cortex-M
//! micro-kernel in `arm.rs`, the AVX-512 VNNI kernel in `x86.rs`): which input coordinates an
//! output coordinate reads along one axis, through which taps. A leaf module: it depends on no
//! kernel, so the kernels that share it do not depend on each other.
//!
//! Along each axis, output coordinate `o` reads `J` input coordinates
//! `start(o) + j d` (`j < J`; `d` is the dilation, 1 but for dilated convolutions):
//!
//! * Conv2d: `start = o * s - p`, `J = k`, the `j`-th of them through tap `j`.
//! * ConvTranspose2d: with phase `f = (o + p) mod s`, the taps `f, f + s, ...` (there are
//!   `J = ceil((k - f) / s)`) read inputs `(o + p) / s, (o + p) / s - 1, ...`; reversed, that is
//!   `start = (o + p) / s - (J - 1)` and the `j`-th input goes through tap `f + (J - 1 - j) s`.
//!
//! A tile of input columns ([`TileCols`]) is stored by residue class of the column modulo `d`,
//! so that the `J` columns `start + j d` of any output coordinate are consecutive in it.

use crate::kernels::ConvParams;

/// One spatial axis of a (transposed) convolution.
#[derive(Clone, Copy, Debug)]
pub(super) struct Axis {
    k: usize,
    s: usize,
    p: usize,
    d: usize,
    transposed: bool,
}

/// What output coordinate `o` reads along one axis.
#[derive(Clone, Copy, Debug)]
pub(super) struct Reach {
    /// Phase (`(o + p) mod s` for transposed convolutions, 0 otherwise).
    pub(super) phase: usize,
    /// First input coordinate read (may be negative or past the end: padding).
    pub(super) start: isize,
    /// Number of input coordinates read (`start + j d`, `j < taps`).
    pub(super) taps: usize,
}

impl Reach {
    /// The taps `j0..j1` of `self` whose input coordinate `start + j d` lies in `0..n`.
    #[inline(always)]
    pub(super) fn inside(&self, n: usize, d: usize) -> (usize, usize) {
        let d = d as isize;
        let ceil_div = |a: isize| if a <= 0 { -((-a) / d) } else { (a + d - 1) / d };
        let t = self.taps as isize;
        let j0 = ceil_div(-self.start).clamp(0, t);
        let j1 = ceil_div(n as isize - self.start).clamp(j0, t);
        (j0 as usize, j1 as usize)
    }
}

impl Axis {
    /// The axis of a dense kernel of size `k`, stride `s` and padding `p`.
    #[inline]
    pub(super) fn new(k: usize, s: usize, p: usize, transposed: bool) -> Self {
        Axis {
            k,
            s,
            p,
            d: 1,
            transposed,
        }
    }

    /// The axis of a convolution (not transposed) of dilation `d`.
    #[inline]
    pub(super) fn dilated(k: usize, s: usize, p: usize, d: usize) -> Self {
        Axis {
            k,
            s,
            p,
            d,
            transposed: false,
        }
    }

    /// The dilation (distance between the input coordinates of consecutive taps).
    #[inline(always)]
    pub(super) fn dilation(&self) -> usize {
        self.d
    }

    /// Taps of phase `f`.
    #[inline(always)]
    pub(super) fn phase_taps(&self, f: usize) -> usize {
        if !self.transposed {
            self.k
        } else if f < self.k {
            (self.k - f).div_ceil(self.s)
        } else {
            0
        }
    }

    /// What output coordinate `o` reads.
    #[inline(always)]
    pub(super) fn reach(&self, o: usize) -> Reach {
        if self.transposed {
            let t = o + self.p;
            let phase = t % self.s;
            let taps = self.phase_taps(phase);
            Reach {
                phase,
                start: (t / self.s) as isize - taps as isize + 1,
                taps,
            }
        } else {
            Reach {
                phase: 0,
                start: (o * self.s) as isize - self.p as isize,
                taps: self.k,
            }
        }
    }

    /// Kernel tap through which the `j`-th input of a phase-`f` coordinate with `taps` inputs
    /// is read.
    #[inline(always)]
    pub(super) fn tap(&self, f: usize, taps: usize, j: usize) -> usize {
        if self.transposed {
            f + (taps - 1 - j) * self.s
        } else {
            j
        }
    }

    /// Number of phases.
    #[inline(always)]
    pub(super) fn phases(&self) -> usize {
        if self.transposed {
            self.s
        } else {
            1
        }
    }

    /// Sum of the taps of the phases before `f` (offset of phase `f` in phase-major storage).
    #[inline(always)]
    pub(super) fn phase_offset(&self, f: usize) -> usize {
        (0..f).map(|g| self.phase_taps(g)).sum()
    }

    /// Most taps any coordinate reads.
    #[inline]
    pub(super) fn max_taps(&self) -> usize {
        (0..self.phases())
            .map(|f| self.phase_taps(f))
            .max()
            .unwrap_or(0)
    }

    /// An upper bound on the input coordinates a run of `t` consecutive outputs reads.
    #[inline]
    pub(super) fn span_bound(&self, t: usize) -> usize {
        if t == 0 {
            0
        } else if self.transposed {
            (t - 1) / self.s + 1 + self.k
        } else {
            (t - 1) * self.s + (self.k - 1) * self.d + 1
        }
    }
}

/// The input columns `lo..lo + cols` of a tile, stored by residue class modulo the dilation
/// `d`: column `lo + c` at position `offset(c mod d) + c / d`, where class `q` starts after
/// the `q (cols / d) + min(q, cols mod d)` columns of the classes before it. The columns
/// `start + j d` an output pixel reads are then the consecutive positions from
/// [`TileCols::pos`]`(start)`. With `d == 1` the position is `column - lo`.
#[derive(Clone, Copy, Debug)]
pub(super) struct TileCols {
    /// First input column (may be negative: padding).
    pub(super) lo: isize,
    /// Number of columns.
    pub(super) cols: usize,
    /// Dilation.
    pub(super) d: usize,
}

impl TileCols {
    /// Position in the tile of input column `x` (`lo <= x < lo + cols`).
    #[inline(always)]
    pub(super) fn pos(&self, x: isize) -> usize {
        let c = (x - self.lo) as usize;
        if self.d == 1 {
            c
        } else {
            let q = c % self.d;
            q * (self.cols / self.d) + q.min(self.cols % self.d) + c / self.d
        }
    }

    /// The input column stored at each position, in position order.
    #[inline]
    pub(super) fn columns(&self) -> impl Iterator<Item = isize> + '_ {
        (0..self.d.min(self.cols)).flat_map(move |q| {
            (q..self.cols)
                .step_by(self.d)
                .map(move |c| self.lo + c as isize)
        })
    }
}

/// The (vertical, horizontal) axes of `p`'s convolution (dilated ones included: only the
/// int16-tile kernels of `conv.rs` and `arm.rs` read them; the AVX-512 VNNI kernel runs dense
/// convolutions only).
#[inline]
pub(super) fn axes(p: &ConvParams<'_>) -> (Axis, Axis) {
    let s = p.geometry.spec;
    if s.dilation > 1 && !s.transposed {
        let a = Axis::dilated(s.k, s.stride, s.pad, s.dilation);
        return (a, a);
    }
    (
        Axis::new(s.k, s.stride, s.pad, s.transposed),
        Axis::new(s.k, s.stride, s.pad, s.transposed),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every column has one position, the positions are `0..cols` in [`TileCols::columns`]
    /// order, and a pixel's columns `start + j d` are consecutive.
    #[test]
    fn tile_columns_by_residue_class() {
        for d in 1..=5 {
            for cols in 0..=23 {
                let t = TileCols { lo: -3, cols, d };
                let order: std::vec::Vec<isize> = t.columns().collect();
                assert_eq!(order.len(), cols);
                for (i, &x) in order.iter().enumerate() {
                    assert_eq!(t.pos(x), i, "d {d} cols {cols} x {x}");
                }
                for start in -3..-3 + cols as isize {
                    let mut j = 1;
                    while start + (j * d) as isize - -3 < cols as isize {
                        let x = start + (j * d) as isize;
                        assert_eq!(t.pos(x), t.pos(start) + j);
                        j += 1;
                    }
                }
            }
        }
    }

    #[test]
    fn inside_clips_dilated_taps() {
        let r = Reach {
            phase: 0,
            start: -8,
            taps: 5,
        };
        // coordinates -8, -4, 0, 4, 8 in 0..6: taps 2 and 3
        assert_eq!(r.inside(6, 4), (2, 4));
        assert_eq!(r.inside(1, 4), (2, 3));
        let r = Reach {
            phase: 0,
            start: 3,
            taps: 5,
        };
        assert_eq!(r.inside(4, 2), (0, 1));
        assert_eq!(r.inside(2, 2), (0, 0));
        assert_eq!(r.inside(20, 1), (0, 5));
    }
}
