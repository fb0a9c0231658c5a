//! The camera-frame file: a raw colour and / or depth buffer with a 32-byte header that
//! names their formats, the form a camera's DMA buffers take when they are recorded (or
//! embedded in flash, as the firmware example does). Read zero-copy by
//! [`parse_camera_file`]; written by [`encode_camera_file`] (feature `std`).
//!
//! Layout (all little-endian):
//!
//! | offset | size | field                                                       |
//! |--------|------|-------------------------------------------------------------|
//! | 0      | 4    | magic `EGCF`                                                |
//! | 4      | 2    | version (1)                                                 |
//! | 6      | 1    | colour format: 0 none, 1 RGB888, 2 RGB565 LE, 3 RGB565 BE   |
//! | 7      | 1    | depth format: 0 none, 1 f32 LE metres, 2 z16 LE            |
//! | 8      | 4    | width                                                       |
//! | 12     | 4    | height                                                      |
//! | 16     | 4    | z16 metres per unit (f32; 0 unless z16)                     |
//! | 20     | 4    | colour bytes (`width * height * bytes per pixel`, or 0)     |
//! | 24     | 4    | depth bytes (likewise)                                      |
//! | 28     | 4    | reserved, 0                                                 |
//! | 32     | ...  | colour rows, tightly packed; then 0 to 3 padding bytes to a multiple of 4, which must be 0 ([`CameraFileError::Padding`]) |
//! | ...    | ...  | depth rows, tightly packed; nothing after                   |

use core::fmt;

use super::{ColourFormat, ColourImage, DepthFormat, DepthImage, Frame, PreprocessError};

/// The file's first four bytes.
pub const CAMERA_FILE_MAGIC: [u8; 4] = *b"EGCF";
/// The format version this crate reads and writes.
pub const CAMERA_FILE_VERSION: u16 = 1;
/// Bytes of the header.
pub const CAMERA_FILE_HEADER: usize = 32;

/// Why bytes are not a camera-frame file.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum CameraFileError {
    /// Shorter than the header.
    Truncated {
        /// Bytes present.
        len: usize,
    },
    /// Not `EGCF`.
    BadMagic,
    /// A version this build does not read.
    Version {
        /// The version found.
        found: u16,
    },
    /// An unknown colour or depth format code, or a frame with neither image.
    Format {
        /// The colour format code.
        colour: u8,
        /// The depth format code.
        depth: u8,
    },
    /// A reserved field or a scale that should be 0 is not.
    Reserved,
    /// A section size field (`colour bytes` at offset 20, `depth bytes` at offset 24) that
    /// does not match width, height and format.
    SectionSize {
        /// `"colour"` or `"depth"`.
        section: &'static str,
        /// The header field's value.
        declared: u64,
        /// What width, height and format give.
        expected: u64,
    },
    /// A padding byte after the colour rows (the 0 to 3 bytes that align the depth section
    /// to a multiple of 4) is not zero.
    Padding {
        /// Offset of the first nonzero padding byte in the file.
        offset: usize,
        /// Its value.
        value: u8,
    },
    /// A file whose length is not the header plus the sections.
    Length {
        /// Bytes the header implies.
        expected: u64,
        /// Bytes present.
        found: usize,
    },
    /// The images themselves are not valid (a z16 scale that is not usable, a zero size).
    Image(PreprocessError),
}

impl fmt::Display for CameraFileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            CameraFileError::Truncated { len } => write!(
                f,
                "camera frame file: {len} bytes, shorter than its {CAMERA_FILE_HEADER}-byte header"
            ),
            CameraFileError::BadMagic => f.write_str("not a camera frame file (no EGCF magic)"),
            CameraFileError::Version { found } => write!(
                f,
                "camera frame file version {found}; this build reads version {CAMERA_FILE_VERSION}"
            ),
            CameraFileError::Format { colour, depth } => write!(
                f,
                "camera frame file: colour format {colour}, depth format {depth} (colour 0..=3, depth 0..=2, not both 0)"
            ),
            CameraFileError::Reserved => f.write_str("camera frame file: a reserved header field is not 0"),
            CameraFileError::SectionSize {
                section,
                declared,
                expected,
            } => write!(
                f,
                "camera frame file: the header's {section} bytes field says {declared}, but its width, height and {section} format give {expected}"
            ),
            CameraFileError::Padding { offset, value } => write!(
                f,
                "camera frame file: padding byte at offset {offset} after the colour rows is {value:#04x}, not 0"
            ),
            CameraFileError::Length { expected, found } => write!(
                f,
                "camera frame file: {found} bytes, but its header describes {expected} (header, colour and depth sections)"
            ),
            CameraFileError::Image(e) => write!(f, "camera frame file: {e}"),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for CameraFileError {}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

const fn pad4(n: u64) -> u64 {
    (n + 3) & !3
}

/// Reads a camera-frame file into a [`Frame`] borrowing its bytes.
pub fn parse_camera_file(bytes: &[u8]) -> Result<Frame<'_>, CameraFileError> {
    if bytes.len() < CAMERA_FILE_HEADER {
        return Err(CameraFileError::Truncated { len: bytes.len() });
    }
    if bytes[..4] != CAMERA_FILE_MAGIC {
        return Err(CameraFileError::BadMagic);
    }
    let version = u16::from_le_bytes([bytes[4], bytes[5]]);
    if version != CAMERA_FILE_VERSION {
        return Err(CameraFileError::Version { found: version });
    }
    let (cf, df) = (bytes[6], bytes[7]);
    let width = u32_at(bytes, 8) as usize;
    let height = u32_at(bytes, 12) as usize;
    let scale = f32::from_le_bytes([bytes[16], bytes[17], bytes[18], bytes[19]]);
    let colour_bytes = u32_at(bytes, 20) as u64;
    let depth_bytes = u32_at(bytes, 24) as u64;
    if u32_at(bytes, 28) != 0 {
        return Err(CameraFileError::Reserved);
    }
    let bad_format = CameraFileError::Format {
        colour: cf,
        depth: df,
    };
    let colour = match cf {
        0 => None,
        1 => Some(ColourFormat::Rgb888),
        2 => Some(ColourFormat::Rgb565Le),
        3 => Some(ColourFormat::Rgb565Be),
        _ => return Err(bad_format),
    };
    let depth = match df {
        0 => None,
        1 => Some(DepthFormat::F32Le),
        2 => Some(DepthFormat::Z16Le {
            metres_per_unit: scale,
        }),
        _ => return Err(bad_format),
    };
    if colour.is_none() && depth.is_none() {
        return Err(bad_format);
    }
    if df != 2 && scale.to_bits() != 0 {
        return Err(CameraFileError::Reserved);
    }
    let pixels = width as u64 * height as u64;
    let expect = |f: Option<usize>| f.map_or(0, |bpp| pixels.saturating_mul(bpp as u64));
    let want_c = expect(colour.map(ColourFormat::bytes_per_pixel));
    let want_d = expect(depth.map(DepthFormat::bytes_per_pixel));
    let total = (CAMERA_FILE_HEADER as u64)
        .saturating_add(pad4(want_c.min(u64::MAX - 3)))
        .saturating_add(want_d);
    for (section, declared, expected) in [
        ("colour", colour_bytes, want_c),
        ("depth", depth_bytes, want_d),
    ] {
        if declared != expected {
            return Err(CameraFileError::SectionSize {
                section,
                declared,
                expected,
            });
        }
    }
    if total != bytes.len() as u64 {
        return Err(CameraFileError::Length {
            expected: total,
            found: bytes.len(),
        });
    }
    // Every size now fits in `bytes.len()`, so the casts below are exact.
    let c_at = CAMERA_FILE_HEADER;
    let d_at = c_at + pad4(want_c) as usize;
    let pad_at = c_at + want_c as usize;
    if let Some(p) = bytes[pad_at..d_at].iter().position(|&b| b != 0) {
        return Err(CameraFileError::Padding {
            offset: pad_at + p,
            value: bytes[pad_at + p],
        });
    }
    let colour = colour
        .map(|f| ColourImage::new(&bytes[c_at..c_at + want_c as usize], width, height, f))
        .transpose()
        .map_err(CameraFileError::Image)?;
    let depth = depth
        .map(|f| DepthImage::new(&bytes[d_at..], width, height, f))
        .transpose()
        .map_err(CameraFileError::Image)?;
    Ok(Frame { colour, depth })
}

/// Writes `frame` as a camera-frame file (rows tightly packed whatever the images' strides).
/// The images must be the same size.
#[cfg(feature = "std")]
pub fn encode_camera_file(frame: &Frame<'_>) -> Result<Vec<u8>, CameraFileError> {
    let (w, h) = match (&frame.colour, &frame.depth) {
        (Some(c), Some(d)) => {
            if (c.width(), c.height()) != (d.width(), d.height()) {
                return Err(CameraFileError::Image(PreprocessError::SizeMismatch {
                    colour: (c.width(), c.height()),
                    depth: (d.width(), d.height()),
                }));
            }
            (c.width(), c.height())
        }
        (Some(c), None) => (c.width(), c.height()),
        (None, Some(d)) => (d.width(), d.height()),
        (None, None) => {
            return Err(CameraFileError::Format {
                colour: 0,
                depth: 0,
            })
        }
    };
    let too_big = CameraFileError::Length {
        expected: u64::MAX,
        found: 0,
    };
    let (w32, h32) = (
        u32::try_from(w).map_err(|_| too_big)?,
        u32::try_from(h).map_err(|_| too_big)?,
    );
    let rows = |data: &[u8], stride: usize, row: usize| -> Vec<u8> {
        (0..h)
            .flat_map(|y| data[y * stride..y * stride + row].iter().copied())
            .collect()
    };
    let colour = frame.colour.map(|c| {
        let code = match c.format() {
            ColourFormat::Rgb888 => 1u8,
            ColourFormat::Rgb565Le => 2,
            ColourFormat::Rgb565Be => 3,
        };
        (
            code,
            rows(c.data(), c.stride(), w * c.format().bytes_per_pixel()),
        )
    });
    let depth = frame.depth.map(|d| {
        let (code, scale) = match d.format() {
            DepthFormat::F32Le => (1u8, 0f32),
            DepthFormat::Z16Le { metres_per_unit } => (2, metres_per_unit),
        };
        (
            code,
            scale,
            rows(d.data(), d.stride(), w * d.format().bytes_per_pixel()),
        )
    });
    let c_len = colour.as_ref().map_or(0, |c| c.1.len());
    let d_len = depth.as_ref().map_or(0, |d| d.2.len());
    let mut out = Vec::with_capacity(CAMERA_FILE_HEADER + c_len + 3 + d_len);
    out.extend_from_slice(&CAMERA_FILE_MAGIC);
    out.extend_from_slice(&CAMERA_FILE_VERSION.to_le_bytes());
    out.push(colour.as_ref().map_or(0, |c| c.0));
    out.push(depth.as_ref().map_or(0, |d| d.0));
    out.extend_from_slice(&w32.to_le_bytes());
    out.extend_from_slice(&h32.to_le_bytes());
    out.extend_from_slice(&depth.as_ref().map_or(0f32, |d| d.1).to_le_bytes());
    out.extend_from_slice(&u32::try_from(c_len).map_err(|_| too_big)?.to_le_bytes());
    out.extend_from_slice(&u32::try_from(d_len).map_err(|_| too_big)?.to_le_bytes());
    out.extend_from_slice(&0u32.to_le_bytes());
    if let Some((_, c)) = &colour {
        out.extend_from_slice(c);
        out.resize(CAMERA_FILE_HEADER + pad4(c_len as u64) as usize, 0);
    }
    if let Some((_, _, d)) = &depth {
        out.extend_from_slice(d);
    }
    Ok(out)
}
