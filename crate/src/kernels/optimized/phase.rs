//! The phase geometry shared by the int16-tile row kernels (`conv.rs`, the Cortex-M
//! micro-kernel in `arm.rs`, the AVX-512 VNNI kernel in `x86.rs`): which input coordinates an
//! output coordinate reads along one axis, through which taps. A leaf module: it depends on no
//! kernel, so the kernels that share it do not depend on each other.
//!
//! Along each axis, output coordinate `o` reads `J` consecutive input coordinates
//! `start(o) .. start(o) + J`:
//!
//! * Conv2d: `start = o * s - p`, `J = k`, the `j`-th of them through tap `j`.
//! * ConvTranspose2d: with phase `f = (o + p) mod s`, the taps `f, f + s, ...` (there are
//!   `J = ceil((k - f) / s)`) read inputs `(o + p) / s, (o + p) / s - 1, ...`; reversed, that is
//!   `start = (o + p) / s - (J - 1)` and the `j`-th input goes through tap `f + (J - 1 - j) s`.

use crate::kernels::ConvParams;

/// One spatial axis of a (transposed) convolution.
#[derive(Clone, Copy, Debug)]
pub(super) struct Axis {
    k: usize,
    s: usize,
    p: usize,
    transposed: bool,
}

/// What output coordinate `o` reads along one axis.
#[derive(Clone, Copy, Debug)]
pub(super) struct Reach {
    /// Phase (`(o + p) mod s` for transposed convolutions, 0 otherwise).
    pub(super) phase: usize,
    /// First input coordinate read (may be negative or past the end: padding).
    pub(super) start: isize,
    /// Number of consecutive input coordinates read.
    pub(super) taps: usize,
}

impl Axis {
    /// The axis of a kernel of size `k`, stride `s` and padding `p`.
    #[inline]
    pub(super) fn new(k: usize, s: usize, p: usize, transposed: bool) -> Self {
        Axis {
            k,
            s,
            p,
            transposed,
        }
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
            (t - 1) * self.s + self.k
        }
    }
}

/// The (vertical, horizontal) axes of `p`'s convolution.
#[inline]
pub(super) fn axes(p: &ConvParams<'_>) -> (Axis, Axis) {
    let s = p.geometry.spec;
    (
        Axis::new(s.k, s.stride, s.pad, s.transposed),
        Axis::new(s.k, s.stride, s.pad, s.transposed),
    )
}
