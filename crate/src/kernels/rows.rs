//! Row views of NHWC tensors: a whole tensor, or a ring buffer holding a few of its rows.
//!
//! The streamed schedule ([`crate::stream`]) computes a convolution one output row at a time
//! from the input rows it reads, which live in a ring of `slots` rows (row `y` in slot
//! `y % slots`). The tensor schedule passes whole tensors, which are the special case
//! `slots == h`. Every row kernel reads its input through [`Rows`], so both schedules run the
//! same code on the same values.

use super::error::{check_len, Buffer, KernelError};
use crate::graph::Shape;

/// Read-only rows of an NHWC tensor (`row_len = w * c` int8 values each): row `y` is
/// `data[(y % slots) * row_len..][..row_len]`.
#[derive(Clone, Copy, Debug)]
pub struct Rows<'a> {
    data: &'a [i8],
    row_len: usize,
    slots: usize,
}

impl<'a> Rows<'a> {
    /// A ring of `slots` rows of `row_len` values in `data` (which must hold exactly
    /// `slots * row_len` values; `slots` must be positive).
    pub fn ring(data: &'a [i8], row_len: usize, slots: usize) -> Result<Self, KernelError> {
        let expected = row_len.saturating_mul(slots);
        if slots == 0 || data.len() != expected {
            return Err(KernelError::Length {
                buffer: Buffer::Input,
                found: data.len(),
                expected,
            });
        }
        Ok(Rows {
            data,
            row_len,
            slots,
        })
    }

    /// A whole tensor of `h` rows of `row_len` values (row `y` at `y * row_len`).
    pub fn whole(data: &'a [i8], row_len: usize, h: usize) -> Result<Self, KernelError> {
        Self::ring(data, row_len, h)
    }

    /// Values per row.
    pub const fn row_len(&self) -> usize {
        self.row_len
    }

    /// Rows the view holds at once.
    pub const fn slots(&self) -> usize {
        self.slots
    }

    /// Offset in [`Rows::data`] of row `y`.
    #[inline(always)]
    pub fn start(&self, y: usize) -> usize {
        (y % self.slots) * self.row_len
    }

    /// Row `y` (whatever the slot holds: the caller keeps the ring filled).
    #[inline(always)]
    pub fn row(&self, y: usize) -> &'a [i8] {
        let s = self.start(y);
        &self.data[s..s + self.row_len]
    }

    /// The underlying buffer.
    pub const fn data(&self) -> &'a [i8] {
        self.data
    }
}

/// What every row kernel checks of its view and output row (after its own parameters): whole
/// input rows of `input` shape, an output row of `output` shape, `oy` inside the output, and
/// a view of at least `span` rows (or the whole input, if shorter).
pub(super) fn check_row_view(
    view: &Rows<'_>,
    oy: usize,
    row_len: usize,
    input: Shape,
    output: Shape,
    span: usize,
) -> Result<(), KernelError> {
    check_len(Buffer::Input, view.row_len(), input.w * input.c)?;
    check_len(Buffer::Output, row_len, output.w * output.c)?;
    if oy >= output.h {
        return Err(KernelError::Row {
            row: oy,
            rows: output.h,
        });
    }
    let need = span.min(input.h);
    if view.slots() < need {
        return Err(KernelError::RingTooShort {
            slots: view.slots(),
            need,
        });
    }
    Ok(())
}
