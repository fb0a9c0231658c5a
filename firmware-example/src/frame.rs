//! A [`FrameSource`] over a frame embedded in flash, standing in for a camera's DMA buffers.
//! Two forms, told apart by the first bytes:
//!
//! * a **camera-frame file** (`EGCF` header, `quantize detect --save-camera`): the raw RGB888
//!   / RGB565 colour and f32 / z16 depth buffers of a whole camera frame. They are
//!   pre-processed here, on the device, by the runtime's one definition of DESIGN 4
//!   ([`eca_grasp::preprocess::to_int8`], or [`to_int16`] for a blob whose input is int16:
//!   the crop centred on the frame, the depth and RGB normalisation, the quantization),
//!   straight into the network input;
//! * the **quantized network input** (`quantize detect --save-frame`): NHWC int8, exactly
//!   `H * W * C` bytes (int16: twice that, little-endian), no header, copied as it is.

use crate::app::FrameSource;
use eca_grasp::blob::TensorQuant;
use eca_grasp::graph::Shape;
use eca_grasp::kernels::Precision;
#[cfg(feature = "int16")]
use eca_grasp::preprocess::to_int16;
use eca_grasp::preprocess::{
    parse_camera_file, to_int8, CameraFileError, Crop, PreprocessError, CAMERA_FILE_MAGIC,
};
use eca_grasp::quant::QuantParams;

/// Why the embedded frame cannot be used.
#[derive(Clone, Copy, Debug, PartialEq, defmt::Format)]
pub enum FrameError {
    /// A quantized frame that is not the model input's bytes (`H * W * C` values in the
    /// input's precision).
    Length {
        /// Bytes embedded.
        found: usize,
        /// Bytes the model's input takes.
        expected: usize,
    },
    /// A camera-frame file that does not parse.
    Camera(CameraFileError),
    /// A camera frame the pre-processing refuses (crop outside the frame, no valid depth,
    /// a missing image, ...).
    Preprocess(PreprocessError),
    /// An int16 input buffer that is not 2-aligned (the runner's arena is 16-aligned, so
    /// this is a caller's buffer).
    #[cfg(feature = "int16")]
    Misaligned,
    /// An int16 input in a build without feature `int16`.
    #[cfg(not(feature = "int16"))]
    Int16Unsupported,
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
        quant: TensorQuant,
        precision: Precision,
        input: &mut [i8],
    ) -> Result<(), FrameError> {
        if self.bytes.starts_with(&CAMERA_FILE_MAGIC) {
            let frame = parse_camera_file(self.bytes).map_err(FrameError::Camera)?;
            if cfg!(feature = "skip-frame") {
                defmt::warn!("skip-frame: the camera frame is not pre-processed");
                return Ok(());
            }
            let q = QuantParams::new(quant.scale, quant.zero_point);
            let w = match precision {
                Precision::Int8 => to_int8(&frame, Crop::Centre, shape, q, input),
                // (A build without feature `int16` refuses an int16 blob at boot.)
                #[cfg(feature = "int16")]
                Precision::Int16 => {
                    let input: &mut [i16] =
                        bytemuck::try_cast_slice_mut(input).map_err(|_| FrameError::Misaligned)?;
                    to_int16(&frame, Crop::Centre, shape, q, input)
                }
                #[cfg(not(feature = "int16"))]
                Precision::Int16 => return Err(FrameError::Int16Unsupported),
            }
            .map_err(FrameError::Preprocess)?;
            let (fw, fh) = frame
                .colour
                .map(|c| (c.width(), c.height()))
                .or(frame.depth.map(|d| (d.width(), d.height())))
                .unwrap_or((0, 0));
            defmt::info!(
                "frame: camera {=usize}x{=usize} (colour {}, depth {}) pre-processed on the device, crop {=usize}x{=usize} at row {=usize}, col {=usize}",
                fw,
                fh,
                frame.colour.map(|c| c.format()),
                frame.depth.map(|d| d.format()),
                w.height,
                w.width,
                w.top,
                w.left
            );
            return Ok(());
        }
        let expected = shape.len() * precision.bytes();
        if self.bytes.len() != expected || input.len() != expected {
            return Err(FrameError::Length {
                found: self.bytes.len(),
                expected,
            });
        }
        if !cfg!(feature = "skip-frame") {
            input.copy_from_slice(bytemuck::cast_slice(self.bytes));
        }
        defmt::info!("frame: quantized network input, {=usize} bytes", expected);
        Ok(())
    }
}
