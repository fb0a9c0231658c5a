//! The static activation arena: one 16-aligned byte buffer sized by a [`Plan`].
//!
//! # In firmware
//!
//! Size the arena at compile time from the const plan and put it in a `static` without
//! `static mut` and without copying it through the stack. The recommended way is
//! [`static_cell::ConstStaticCell`](https://docs.rs/static_cell), whose value is built in a
//! const context (so the zeroed arena lands in `.bss` and costs no flash) and handed out once
//! as `&'static mut`:
//!
//! ```ignore
//! use eca_grasp::{arena::Arena, graph::{Arch, Graph, NetSpec}, plan::{plan, Plan}};
//! use static_cell::ConstStaticCell;
//!
//! const G: Graph = match Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 16, 112, 112)) {
//!     Ok(g) => g,
//!     Err(_) => panic!("unsupported spec"),
//! };
//! const P: Plan = plan(&G);
//! static ARENA: ConstStaticCell<Arena<{ P.bytes() }>> = ConstStaticCell::new(Arena::new());
//!
//! let arena: &'static mut Arena<{ P.bytes() }> = ARENA.take(); // panics if taken twice
//! let bytes: &mut [u8] = arena.as_mut_slice();
//! ```
//!
//! Avoid `StaticCell::init(Arena::new())` for large arenas: the value is built on the stack
//! first. `cortex_m::singleton!` works as well (it uses a `static mut` internally). On the
//! host a `Vec<u8>` or a boxed `Arena` is fine; [`check_arena`] tells whether a buffer is
//! big enough.

use crate::plan::{Plan, ALIGN};
use core::fmt;
use core::ops::Range;

/// A zero-initialised, 16-aligned byte buffer of `N` bytes (its size is `N` rounded up to 16).
#[repr(C, align(16))]
#[derive(Clone)]
pub struct Arena<const N: usize> {
    bytes: [u8; N],
}

impl<const N: usize> Arena<N> {
    /// A zeroed arena (const, so it can initialise a `static`).
    pub const fn new() -> Self {
        Arena { bytes: [0; N] }
    }
    /// The bytes.
    pub fn as_mut_slice(&mut self) -> &mut [u8] {
        &mut self.bytes
    }
    /// The bytes, shared.
    pub fn as_slice(&self) -> &[u8] {
        &self.bytes
    }
    /// `N`.
    pub const fn len(&self) -> usize {
        N
    }
    /// True when `N` is 0.
    pub const fn is_empty(&self) -> bool {
        N == 0
    }
}

impl<const N: usize> Default for Arena<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> fmt::Debug for Arena<N> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Arena<{N}>")
    }
}

/// Why an arena buffer cannot be used.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum ArenaError {
    /// The buffer is smaller than the plan.
    TooSmall {
        /// Bytes the plan needs.
        need: usize,
        /// Bytes given.
        have: usize,
    },
    /// The buffer does not start at a multiple of 16 (see [`align_arena`]).
    Misaligned {
        /// Start address modulo 16.
        address_mod_16: usize,
    },
    /// A range asked of [`carve`] ends past the buffer.
    OutOfBounds {
        /// The range.
        start: usize,
        /// Its end.
        end: usize,
        /// Buffer length.
        len: usize,
    },
    /// Two ranges asked of [`carve`] overlap.
    Overlap {
        /// Index of one range.
        a: usize,
        /// Index of the other.
        b: usize,
    },
}

impl fmt::Display for ArenaError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            ArenaError::TooSmall { need, have } => {
                write!(f, "arena too small: need {need} bytes, have {have}")
            }
            ArenaError::Misaligned { address_mod_16 } => write!(
                f,
                "arena not 16-aligned: address is {address_mod_16} mod 16"
            ),
            ArenaError::OutOfBounds { start, end, len } => {
                write!(f, "arena range {start}..{end} past its {len} bytes")
            }
            ArenaError::Overlap { a, b } => write!(f, "arena ranges {a} and {b} overlap"),
        }
    }
}

impl core::error::Error for ArenaError {}

/// Checks that `arena` has at least [`Plan::bytes`] bytes.
pub fn check_arena(plan: &Plan, arena: &[u8]) -> Result<(), ArenaError> {
    if arena.len() < plan.bytes() {
        return Err(ArenaError::TooSmall {
            need: plan.bytes(),
            have: arena.len(),
        });
    }
    Ok(())
}

/// [`check_arena`], and that `arena` starts at a multiple of [`ALIGN`] (so every planned
/// buffer is 16-aligned in memory).
pub fn check_arena_aligned(plan: &Plan, arena: &[u8]) -> Result<(), ArenaError> {
    let address_mod_16 = arena.as_ptr() as usize % ALIGN;
    if address_mod_16 != 0 {
        return Err(ArenaError::Misaligned { address_mod_16 });
    }
    check_arena(plan, arena)
}

/// The largest 16-aligned tail of `buf` (for buffers of unknown alignment, e.g. a `Vec`).
pub fn align_arena(buf: &mut [u8]) -> &mut [u8] {
    let skip = buf.as_ptr().align_offset(ALIGN).min(buf.len());
    &mut buf[skip..]
}

/// Splits `arena` into `N` disjoint mutable slices, one per range (empty ranges allowed,
/// anywhere), without `unsafe`: how a runner gets a node's output, inputs and scratch at once.
pub fn carve<const N: usize>(
    arena: &mut [u8],
    ranges: [Range<usize>; N],
) -> Result<[&mut [u8]; N], ArenaError> {
    let len = arena.len();
    for (a, r) in ranges.iter().enumerate() {
        if r.start > r.end || r.end > len {
            return Err(ArenaError::OutOfBounds {
                start: r.start,
                end: r.end,
                len,
            });
        }
        for (b, s) in ranges.iter().enumerate().take(a) {
            if !r.is_empty() && !s.is_empty() && r.start < s.end && s.start < r.end {
                return Err(ArenaError::Overlap { a: b, b: a });
            }
        }
    }
    // Visit the non-empty ranges by start, cutting each off the remaining tail.
    let mut order: [usize; N] = core::array::from_fn(|i| i);
    order.sort_unstable_by_key(|&i| ranges[i].start);
    let mut out: [&mut [u8]; N] = core::array::from_fn(|_| <&mut [u8]>::default());
    let mut rest = arena;
    let mut base = 0;
    for &i in &order {
        let r = &ranges[i];
        if r.is_empty() {
            continue;
        }
        let tail = core::mem::take(&mut rest);
        let (_, tail) = tail.split_at_mut(r.start - base);
        let (piece, tail) = tail.split_at_mut(r.end - r.start);
        out[i] = piece;
        rest = tail;
        base = r.end;
    }
    Ok(out)
}
