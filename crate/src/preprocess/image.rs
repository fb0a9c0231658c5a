//! Views over the raw buffers a camera driver hands over: colour (RGB888, RGB565) and depth
//! (f32 metres, z16 with a depth scale), each with a row stride, checked once on creation so
//! that every pixel read afterwards is in bounds.

use super::{ImageKind, PreprocessError};

/// How a colour pixel is stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum ColourFormat {
    /// Three bytes per pixel, R, G, B.
    Rgb888,
    /// Two bytes per pixel, a little-endian `u16` with R in bits 15..11, G in 10..5, B in
    /// 4..0 (the usual DCMI / parallel-camera layout). Each field is widened to 8 bits by
    /// bit replication (`r8 = r5 << 3 | r5 >> 2`, `g8 = g6 << 2 | g6 >> 4`), so black and
    /// white stay 0 and 255.
    Rgb565Le,
    /// [`ColourFormat::Rgb565Le`] with the two bytes swapped (big-endian `u16`).
    Rgb565Be,
}

impl ColourFormat {
    /// Bytes per pixel.
    pub const fn bytes_per_pixel(self) -> usize {
        match self {
            ColourFormat::Rgb888 => 3,
            ColourFormat::Rgb565Le | ColourFormat::Rgb565Be => 2,
        }
    }
}

/// How a depth pixel is stored.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum DepthFormat {
    /// Little-endian `f32` metres (the Cornell TIFFs). A non-finite value (NaN, infinity) is
    /// no reading.
    F32Le,
    /// Little-endian `u16` counts of `metres_per_unit` metres (z16, what RealSense-class
    /// cameras give; 0.001 for millimetres). 0 is no reading. A count `u` stands for the f32
    /// `u as f32 * metres_per_unit`, and the frame is then pre-processed exactly as the
    /// [`DepthFormat::F32Le`] frame of those values would be.
    Z16Le {
        /// Metres per count: finite, positive, and small enough that 65535 counts are finite.
        metres_per_unit: f32,
    },
}

impl DepthFormat {
    /// Bytes per pixel.
    pub const fn bytes_per_pixel(self) -> usize {
        match self {
            DepthFormat::F32Le => 4,
            DepthFormat::Z16Le { .. } => 2,
        }
    }
}

/// Checks width, height and stride against the buffer length for `bpp` bytes per pixel.
fn check_layout(
    what: ImageKind,
    len: usize,
    width: usize,
    height: usize,
    stride: usize,
    bpp: usize,
) -> Result<(), PreprocessError> {
    if width == 0 || height == 0 {
        return Err(PreprocessError::EmptyImage { what });
    }
    let row = width.checked_mul(bpp).ok_or(PreprocessError::RowTooLong {
        what,
        width,
        bytes_per_pixel: bpp,
    })?;
    if stride < row {
        return Err(PreprocessError::StrideTooSmall {
            what,
            stride,
            min: row,
        });
    }
    // The last row needs only `row` bytes, not a whole stride.
    let needed = stride
        .checked_mul(height - 1)
        .and_then(|b| b.checked_add(row))
        .unwrap_or(usize::MAX);
    if len < needed {
        return Err(PreprocessError::BufferTooShort {
            what,
            needed,
            found: len,
        });
    }
    Ok(())
}

/// A colour image over a raw buffer, rows `stride` bytes apart.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ColourImage<'a> {
    data: &'a [u8],
    width: usize,
    height: usize,
    stride: usize,
    format: ColourFormat,
}

impl<'a> ColourImage<'a> {
    /// A `width x height` image with tightly packed rows (`stride = width * bytes per pixel`;
    /// a width whose row overflows `usize` is [`PreprocessError::RowTooLong`]).
    pub fn new(
        data: &'a [u8],
        width: usize,
        height: usize,
        format: ColourFormat,
    ) -> Result<Self, PreprocessError> {
        // Saturating: an overflowing row is refused by `check_layout` (RowTooLong).
        Self::with_stride(
            data,
            width,
            height,
            width.saturating_mul(format.bytes_per_pixel()),
            format,
        )
    }

    /// A `width x height` image whose rows start `stride` bytes apart (a camera's line
    /// padding). The buffer must hold `stride * (height - 1) + width * bytes per pixel`
    /// bytes.
    pub fn with_stride(
        data: &'a [u8],
        width: usize,
        height: usize,
        stride: usize,
        format: ColourFormat,
    ) -> Result<Self, PreprocessError> {
        let bpp = format.bytes_per_pixel();
        check_layout(ImageKind::Colour, data.len(), width, height, stride, bpp)?;
        Ok(ColourImage {
            data,
            width,
            height,
            stride,
            format,
        })
    }

    /// Width in pixels.
    pub const fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub const fn height(&self) -> usize {
        self.height
    }

    /// Bytes from one row to the next.
    pub const fn stride(&self) -> usize {
        self.stride
    }

    /// The pixel format.
    pub const fn format(&self) -> ColourFormat {
        self.format
    }

    /// The buffer.
    pub const fn data(&self) -> &'a [u8] {
        self.data
    }

    /// The 8-bit R, G, B of pixel `(y, x)` (RGB565 widened by [`rgb565`]), `None` outside
    /// the image.
    pub fn get(&self, y: usize, x: usize) -> Option<[u8; 3]> {
        (y < self.height && x < self.width).then(|| self.rgb(y, x))
    }

    /// The 8-bit R, G, B of pixel `(y, x)` (in bounds: checked by the caller's window).
    #[inline]
    pub(crate) fn rgb(&self, y: usize, x: usize) -> [u8; 3] {
        let at = y * self.stride + x * self.format.bytes_per_pixel();
        match self.format {
            ColourFormat::Rgb888 => [self.data[at], self.data[at + 1], self.data[at + 2]],
            ColourFormat::Rgb565Le => {
                rgb565(u16::from_le_bytes([self.data[at], self.data[at + 1]]))
            }
            ColourFormat::Rgb565Be => {
                rgb565(u16::from_be_bytes([self.data[at], self.data[at + 1]]))
            }
        }
    }
}

/// RGB565 widened to RGB888 by bit replication.
#[inline]
pub const fn rgb565(v: u16) -> [u8; 3] {
    let r = (v >> 11) as u8;
    let g = ((v >> 5) & 0x3f) as u8;
    let b = (v & 0x1f) as u8;
    [
        (r << 3) | (r >> 2),
        (g << 2) | (g >> 4),
        (b << 3) | (b >> 2),
    ]
}

/// A depth image over a raw buffer, rows `stride` bytes apart.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthImage<'a> {
    data: &'a [u8],
    width: usize,
    height: usize,
    stride: usize,
    format: DepthFormat,
}

impl<'a> DepthImage<'a> {
    /// A `width x height` image with tightly packed rows (a width whose row overflows
    /// `usize` is [`PreprocessError::RowTooLong`]).
    pub fn new(
        data: &'a [u8],
        width: usize,
        height: usize,
        format: DepthFormat,
    ) -> Result<Self, PreprocessError> {
        // Saturating: an overflowing row is refused by `check_layout` (RowTooLong).
        Self::with_stride(
            data,
            width,
            height,
            width.saturating_mul(format.bytes_per_pixel()),
            format,
        )
    }

    /// A `width x height` image whose rows start `stride` bytes apart. A z16 depth scale
    /// that is not finite, not positive, or makes 65535 counts overflow is
    /// [`PreprocessError::DepthScale`].
    pub fn with_stride(
        data: &'a [u8],
        width: usize,
        height: usize,
        stride: usize,
        format: DepthFormat,
    ) -> Result<Self, PreprocessError> {
        if let DepthFormat::Z16Le { metres_per_unit: s } = format {
            if !(s.is_finite() && s > 0.0 && (s * 65535.0).is_finite()) {
                return Err(PreprocessError::DepthScale);
            }
        }
        let bpp = format.bytes_per_pixel();
        check_layout(ImageKind::Depth, data.len(), width, height, stride, bpp)?;
        Ok(DepthImage {
            data,
            width,
            height,
            stride,
            format,
        })
    }

    /// Width in pixels.
    pub const fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub const fn height(&self) -> usize {
        self.height
    }

    /// Bytes from one row to the next.
    pub const fn stride(&self) -> usize {
        self.stride
    }

    /// The pixel format.
    pub const fn format(&self) -> DepthFormat {
        self.format
    }

    /// The buffer.
    pub const fn data(&self) -> &'a [u8] {
        self.data
    }

    /// The depth of pixel `(y, x)` in metres, `None` where the camera has no reading or
    /// outside the image.
    pub fn get(&self, y: usize, x: usize) -> Option<f32> {
        if y < self.height && x < self.width {
            self.metres(y, x)
        } else {
            None
        }
    }

    /// The depth of pixel `(y, x)` in metres, `None` where the camera has no reading.
    #[inline]
    pub(crate) fn metres(&self, y: usize, x: usize) -> Option<f32> {
        let at = y * self.stride + x * self.format.bytes_per_pixel();
        let d = &self.data[at..];
        match self.format {
            DepthFormat::F32Le => {
                let v = f32::from_le_bytes([d[0], d[1], d[2], d[3]]);
                v.is_finite().then_some(v)
            }
            DepthFormat::Z16Le { metres_per_unit } => {
                let u = u16::from_le_bytes([d[0], d[1]]);
                (u != 0).then_some(u as f32 * metres_per_unit)
            }
        }
    }
}
