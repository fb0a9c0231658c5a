//! A [`FrameSource`] over a frame embedded in flash (the host tool's `--save-frame` output:
//! the quantized network input, NHWC int8, exactly `H * W * C` bytes, no header).

use crate::app::FrameSource;
use eca_grasp::blob::TensorQuant;
use eca_grasp::graph::Shape;

/// Why the embedded frame cannot be used.
#[derive(Clone, Copy, Debug, PartialEq, Eq, defmt::Format)]
pub enum FrameError {
    /// The frame is not `H * W * C` bytes for the model's input.
    Length {
        /// Bytes embedded.
        found: usize,
        /// Bytes the model's input takes.
        expected: usize,
    },
}

/// Serves the same embedded frame on every read.
pub struct EmbeddedFrame<'a> {
    bytes: &'a [u8],
}

impl<'a> EmbeddedFrame<'a> {
    /// A source over `bytes`.
    pub const fn new(bytes: &'a [u8]) -> Self {
        EmbeddedFrame { bytes }
    }
}

impl FrameSource for EmbeddedFrame<'_> {
    type Error = FrameError;

    fn read_frame(
        &mut self,
        shape: Shape,
        _quant: TensorQuant,
        input: &mut [i8],
    ) -> Result<(), FrameError> {
        let expected = shape.len();
        if self.bytes.len() != expected || input.len() != expected {
            return Err(FrameError::Length {
                found: self.bytes.len(),
                expected,
            });
        }
        input.copy_from_slice(bytemuck::cast_slice(self.bytes));
        Ok(())
    }
}
