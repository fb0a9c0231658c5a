//! The grasp protocol on a serial link (feature `wire`): one framed message per camera frame.
//!
//! A frame on the wire is
//!
//! ```text
//! COBS( postcard(GraspMessage) ++ crc32_le ) ++ 0x00
//! ```
//!
//! * the message ([`GraspMessage`]) is serialised with `postcard`: `version` one byte,
//!   `sequence` (u32) and `cycles` (u64) as LEB128 varints, `error` one byte, then the grasp
//!   count as a varint and each grasp as six little-endian f32 (`row`, `col`, `angle`,
//!   `length`, `width`, `quality`; [`WireGrasp`]);
//! * a CRC-32/ISO-HDLC (the zlib / Ethernet CRC) over those serialised bytes follows them,
//!   4 bytes little-endian;
//! * the whole is COBS-encoded (no 0x00 inside) and ends with one 0x00 delimiter.
//!
//! [`encode`] writes a frame into a caller's buffer ([`MAX_FRAME_LEN`] bytes always suffice;
//! [`max_frame_len`] for another grasp count), [`decode`] checks and parses one, and
//! [`FrameSplitter`] cuts a byte stream into frames at each 0x00, resynchronising after
//! garbage. Nothing here allocates, panics or needs `unsafe`.
//!
//! ```
//! use eca_grasp::wire::{decode, encode, GraspMessage, WireGrasp, MAX_FRAME_LEN};
//! let mut msg = GraspMessage::new(7, 1_000_000, 0);
//! let g = WireGrasp { row: 41.0, col: 43.0, angle: -0.23, length: 52.5, width: 26.2, quality: 0.97 };
//! msg.grasps.push(g).unwrap();
//! let mut buf = [0u8; MAX_FRAME_LEN];
//! let frame = encode(&msg, &mut buf)?;
//! assert_eq!(frame.last(), Some(&0));
//! assert_eq!(decode(frame)?, msg);
//! # Ok::<(), eca_grasp::wire::WireError>(())
//! ```

use core::fmt;

use serde::{Deserialize, Serialize};

use crate::grasp::Grasp;

/// The protocol version this module writes and the only one it reads (the first byte of
/// the serialised message).
pub const VERSION: u8 = 1;

/// Most grasps one message carries.
pub const MAX_WIRE_GRASPS: usize = 8;

/// Bytes of the CRC-32 after the serialised message.
pub const CRC_LEN: usize = 4;

/// Bytes of the shortest serialised message: version, sequence 0, cycles 0, error and a
/// grasp count of 0, one byte each.
pub const MIN_MESSAGE_LEN: usize = 5;

/// Bytes of one serialised grasp: six f32.
pub const GRASP_LEN: usize = 6 * 4;

/// The CRC of the protocol: CRC-32/ISO-HDLC (poly 0x04C11DB7 reflected, init and xorout
/// 0xFFFFFFFF; zlib's `crc32`).
pub const CRC: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);

/// Bytes of a LEB128 varint holding at most `bits` bits.
const fn varint_len(bits: usize) -> usize {
    bits.div_ceil(7)
}

/// Bytes of a LEB128 varint of `v`.
const fn varint_len_of(mut v: usize) -> usize {
    let mut n = 1;
    while v >= 0x80 {
        v >>= 7;
        n += 1;
    }
    n
}

/// The longest serialised message (without CRC) with `grasps` grasps.
pub const fn max_message_len(grasps: usize) -> usize {
    1 + varint_len(32) + varint_len(64) + 1 + varint_len_of(grasps) + grasps * GRASP_LEN
}

/// The longest frame with `grasps` grasps, the 0x00 delimiter included: what a buffer for
/// [`encode`] needs (COBS adds one byte per 254 started, at least one).
pub const fn max_frame_len(grasps: usize) -> usize {
    let raw = max_message_len(grasps) + CRC_LEN;
    raw + raw.div_ceil(254) + 1
}

/// The longest frame of this protocol ([`MAX_WIRE_GRASPS`] grasps), the delimiter included:
/// the size of a static transmit buffer.
pub const MAX_FRAME_LEN: usize = max_frame_len(MAX_WIRE_GRASPS);

/// The longest serialised message plus CRC.
const MAX_RAW_LEN: usize = max_message_len(MAX_WIRE_GRASPS) + CRC_LEN;

/// One grasp as sent: [`Grasp`]'s fields, in the runtime's f32, in this order.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct WireGrasp {
    /// Row of the grasp centre in the output map (pixels).
    pub row: f32,
    /// Column of the grasp centre in the output map (pixels).
    pub col: f32,
    /// Grasp angle in radians, in `[-pi/2, pi/2]`.
    pub angle: f32,
    /// Opening along the grasp axis (pixels).
    pub length: f32,
    /// Jaw width (pixels).
    pub width: f32,
    /// Smoothed quality at the centre.
    pub quality: f32,
}

impl From<Grasp> for WireGrasp {
    fn from(g: Grasp) -> Self {
        WireGrasp {
            row: g.row,
            col: g.col,
            angle: g.angle,
            length: g.length,
            width: g.width,
            quality: g.quality,
        }
    }
}

impl From<&Grasp> for WireGrasp {
    fn from(g: &Grasp) -> Self {
        WireGrasp::from(*g)
    }
}

impl From<WireGrasp> for Grasp {
    fn from(g: WireGrasp) -> Self {
        Grasp {
            row: g.row,
            col: g.col,
            angle: g.angle,
            length: g.length,
            width: g.width,
            quality: g.quality,
        }
    }
}

/// One frame's result: what [`encode`] sends and [`decode`] returns. The fields are
/// serialised in declaration order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct GraspMessage {
    /// Protocol version ([`VERSION`]).
    pub version: u8,
    /// Frame counter of the sender (wraps at `u32::MAX`).
    pub sequence: u32,
    /// Core cycles the frame took on the device (0 where there is no cycle counter, e.g.
    /// under QEMU, which has no cycle model).
    pub cycles: u64,
    /// 0 when the frame was processed, else the firmware's exit code of the failure (its
    /// error class; then `grasps` is empty).
    pub error: u8,
    /// The grasps, best first.
    pub grasps: heapless::Vec<WireGrasp, MAX_WIRE_GRASPS>,
}

impl GraspMessage {
    /// A message of this [`VERSION`] without grasps.
    pub const fn new(sequence: u32, cycles: u64, error: u8) -> Self {
        GraspMessage {
            version: VERSION,
            sequence,
            cycles,
            error,
            grasps: heapless::Vec::new(),
        }
    }

    /// A message of this [`VERSION`] with the first [`MAX_WIRE_GRASPS`] of `grasps` (best
    /// first); the others are dropped.
    pub fn with_grasps<'g>(
        sequence: u32,
        cycles: u64,
        error: u8,
        grasps: impl IntoIterator<Item = &'g Grasp>,
    ) -> Self {
        let mut msg = GraspMessage::new(sequence, cycles, error);
        for g in grasps.into_iter().take(MAX_WIRE_GRASPS) {
            // Cannot fail: at most MAX_WIRE_GRASPS are taken.
            let _ = msg.grasps.push(WireGrasp::from(g));
        }
        msg
    }
}

/// Why a frame could not be encoded or decoded.
#[derive(Clone, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum WireError {
    /// The output buffer of [`encode`] is too small for the frame.
    BufferTooSmall {
        /// Bytes the frame needs (at most: the COBS overhead is not known before encoding).
        needed: usize,
        /// Bytes of the buffer.
        available: usize,
    },
    /// The frame is longer than any frame of this protocol ([`MAX_FRAME_LEN`]).
    TooLong {
        /// Bytes of the frame (without its delimiter), or of the stream before the next
        /// delimiter ([`FrameSplitter`]), as far as counted.
        len: usize,
        /// The longest frame without its delimiter.
        max: usize,
    },
    /// The frame is not valid COBS: a length code runs past its end (a truncated frame, or
    /// a corrupted code byte).
    Cobs {
        /// Bytes of the frame (without its delimiter).
        len: usize,
        /// Bytes its length codes span.
        needed: usize,
    },
    /// The frame holds a 0x00 before its end (only [`decode`] on a slice can see this; a
    /// stream is cut there by [`FrameSplitter`]).
    ZeroInFrame {
        /// Offset of the 0x00.
        at: usize,
    },
    /// The decoded frame is shorter than the shortest message and its CRC.
    TooShort {
        /// Decoded bytes.
        len: usize,
        /// The least there must be.
        min: usize,
    },
    /// The CRC in the frame is not the CRC of the bytes before it (a corrupted byte).
    CrcMismatch {
        /// The CRC the frame carries.
        found: u32,
        /// The CRC of its message bytes.
        computed: u32,
    },
    /// The message is of a protocol version this decoder does not read.
    UnknownVersion(u8),
    /// The message's grasp count is above [`MAX_WIRE_GRASPS`].
    TooManyGrasps {
        /// The count in the message.
        count: u32,
        /// [`MAX_WIRE_GRASPS`].
        max: usize,
    },
    /// `postcard` could not serialise or parse the message.
    Postcard(postcard::Error),
    /// The message parsed, with bytes left over before the CRC.
    TrailingBytes {
        /// Bytes left over.
        extra: usize,
    },
}

impl fmt::Display for WireError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            WireError::BufferTooSmall { needed, available } => write!(
                f,
                "frame buffer too small: {available} bytes, up to {needed} needed"
            ),
            WireError::TooLong { len, max } => write!(
                f,
                "frame too long: {len} bytes before the delimiter, at most {max}"
            ),
            WireError::Cobs { len, needed } => write!(
                f,
                "bad COBS encoding: the length codes span {needed} bytes, the frame has {len} (a truncated frame or a corrupted code byte)"
            ),
            WireError::ZeroInFrame { at } => {
                write!(f, "bad COBS encoding: a 0x00 at byte {at}, inside the frame")
            }
            WireError::TooShort { len, min } => write!(
                f,
                "frame too short: {len} bytes decoded, at least {min} needed"
            ),
            WireError::CrcMismatch { found, computed } => write!(
                f,
                "CRC mismatch: frame says {found:08x}, its bytes give {computed:08x}"
            ),
            WireError::UnknownVersion(v) => write!(
                f,
                "unknown protocol version {v} (this decoder reads version {VERSION})"
            ),
            WireError::TooManyGrasps { count, max } => {
                write!(f, "too many grasps: {count}, at most {max}")
            }
            WireError::Postcard(e) => write!(f, "bad message: {e}"),
            WireError::TrailingBytes { extra } => {
                write!(f, "bad message: {extra} bytes after it before the CRC")
            }
        }
    }
}

impl core::error::Error for WireError {}

#[cfg(feature = "defmt")]
impl defmt::Format for WireError {
    fn format(&self, f: defmt::Formatter<'_>) {
        match self {
            WireError::BufferTooSmall { needed, available } => defmt::write!(
                f,
                "frame buffer too small: {=usize} bytes, up to {=usize} needed",
                available,
                needed
            ),
            WireError::TooLong { len, max } => defmt::write!(
                f,
                "frame too long: {=usize} bytes, at most {=usize}",
                len,
                max
            ),
            WireError::Cobs { len, needed } => defmt::write!(
                f,
                "bad COBS encoding: codes span {=usize} of {=usize} bytes",
                needed,
                len
            ),
            WireError::ZeroInFrame { at } => {
                defmt::write!(f, "bad COBS encoding: a 0x00 at byte {=usize}", at)
            }
            WireError::TooShort { len, min } => defmt::write!(
                f,
                "frame too short: {=usize} bytes, at least {=usize}",
                len,
                min
            ),
            WireError::CrcMismatch { found, computed } => {
                defmt::write!(f, "CRC mismatch: {=u32:08x} != {=u32:08x}", found, computed)
            }
            WireError::UnknownVersion(v) => {
                defmt::write!(f, "unknown protocol version {=u8}", v)
            }
            WireError::TooManyGrasps { count, max } => {
                defmt::write!(f, "too many grasps: {=u32}, at most {=usize}", count, max)
            }
            WireError::Postcard(e) => {
                defmt::write!(f, "bad message: {}", defmt::Debug2Format(e))
            }
            WireError::TrailingBytes { extra } => {
                defmt::write!(f, "bad message: {=usize} trailing bytes", extra)
            }
        }
    }
}

/// Encodes `msg` as one frame (COBS, CRC-32, the 0x00 delimiter) into `buf`; returns the
/// frame, delimiter included. A buffer of [`MAX_FRAME_LEN`] bytes always suffices.
pub fn encode<'b>(msg: &GraspMessage, buf: &'b mut [u8]) -> Result<&'b [u8], WireError> {
    let mut raw = [0u8; MAX_RAW_LEN];
    let (body, _) = raw.split_at_mut(MAX_RAW_LEN - CRC_LEN);
    let n = postcard::to_slice(msg, body)
        .map_err(WireError::Postcard)?
        .len();
    let crc = CRC.checksum(&raw[..n]).to_le_bytes();
    let end = n + CRC_LEN;
    raw[n..end].copy_from_slice(&crc);
    let needed = end + end.div_ceil(254) + 1;
    let too_small = WireError::BufferTooSmall {
        needed,
        available: buf.len(),
    };
    let m = cobs::try_encode(&raw[..end], buf).map_err(|_| too_small.clone())?;
    *buf.get_mut(m).ok_or(too_small)? = 0;
    Ok(&buf[..=m])
}

/// Decodes one frame: its COBS bytes, with or without the final 0x00 delimiter. Checks, in
/// this order: the length ([`WireError::TooLong`]), the COBS encoding
/// ([`WireError::ZeroInFrame`], [`WireError::Cobs`]), the decoded length,
/// the CRC, the version, the grasp count, then parses the message.
pub fn decode(frame: &[u8]) -> Result<GraspMessage, WireError> {
    let frame = match frame.split_last() {
        Some((0, rest)) => rest,
        _ => frame,
    };
    let max = MAX_FRAME_LEN - 1;
    if frame.len() > max {
        return Err(WireError::TooLong {
            len: frame.len(),
            max,
        });
    }
    let min = MIN_MESSAGE_LEN + CRC_LEN;
    if frame.is_empty() {
        return Err(WireError::TooShort { len: 0, min });
    }
    if let Some(at) = frame.iter().position(|&b| b == 0) {
        return Err(WireError::ZeroInFrame { at });
    }
    // Each length code `c` covers itself and the `c - 1` bytes after it.
    let mut needed = 0;
    while needed < frame.len() {
        needed += frame[needed] as usize;
    }
    let bad_cobs = WireError::Cobs {
        len: frame.len(),
        needed,
    };
    if needed != frame.len() {
        return Err(bad_cobs);
    }
    let mut raw = [0u8; MAX_FRAME_LEN];
    let n = cobs::decode(frame, &mut raw).map_err(|_| bad_cobs.clone())?;
    let raw = raw.get(..n).ok_or(bad_cobs)?;
    if n < min {
        return Err(WireError::TooShort { len: n, min });
    }
    let (body, crc) = raw.split_at(n - CRC_LEN);
    let found = u32::from_le_bytes([crc[0], crc[1], crc[2], crc[3]]);
    let computed = CRC.checksum(body);
    if found != computed {
        return Err(WireError::CrcMismatch { found, computed });
    }
    if body[0] != VERSION {
        return Err(WireError::UnknownVersion(body[0]));
    }
    // The header alone first, so that an over-long grasp list is named as such.
    let ((_, _, _, _, count), _) =
        postcard::take_from_bytes::<(u8, u32, u64, u8, u32)>(body).map_err(WireError::Postcard)?;
    if count as usize > MAX_WIRE_GRASPS {
        return Err(WireError::TooManyGrasps {
            count,
            max: MAX_WIRE_GRASPS,
        });
    }
    let (msg, rest) =
        postcard::take_from_bytes::<GraspMessage>(body).map_err(WireError::Postcard)?;
    if !rest.is_empty() {
        return Err(WireError::TrailingBytes { extra: rest.len() });
    }
    Ok(msg)
}

/// Cuts a byte stream into frames at each 0x00, without a heap: bytes are kept in an
/// `N`-byte buffer until the delimiter. Empty frames (consecutive delimiters) are skipped; a
/// frame longer than `N` bytes is reported once, as [`WireError::TooLong`], at its
/// delimiter, and the splitter starts afresh after it (resynchronisation: garbage before a
/// delimiter spoils at most the frame it is in). `N` = [`MAX_FRAME_LEN`] holds any frame
/// of this protocol.
#[derive(Clone, Debug)]
pub struct FrameSplitter<const N: usize = MAX_FRAME_LEN> {
    buf: [u8; N],
    len: usize,
    /// Bytes seen since the last delimiter, counted beyond `N` (saturating).
    seen: usize,
}

impl<const N: usize> Default for FrameSplitter<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> FrameSplitter<N> {
    /// An empty splitter.
    pub const fn new() -> Self {
        FrameSplitter {
            buf: [0; N],
            len: 0,
            seen: 0,
        }
    }

    /// Takes one byte; at a delimiter that ends a non-empty frame, returns the frame
    /// (without the delimiter, what [`decode`] takes), or [`WireError::TooLong`] when it did
    /// not fit.
    pub fn push(&mut self, byte: u8) -> Option<Result<&[u8], WireError>> {
        if byte != 0 {
            if let Some(slot) = self.buf.get_mut(self.len) {
                *slot = byte;
                self.len += 1;
            }
            self.seen = self.seen.saturating_add(1);
            return None;
        }
        let (len, seen) = (self.len, self.seen);
        self.len = 0;
        self.seen = 0;
        if seen > len {
            return Some(Err(WireError::TooLong { len: seen, max: N }));
        }
        if len == 0 {
            return None;
        }
        Some(Ok(&self.buf[..len]))
    }

    /// Takes `bytes`, calling `frame` with each frame (or over-long stretch) they complete.
    pub fn feed(&mut self, bytes: &[u8], mut frame: impl FnMut(Result<&[u8], WireError>)) {
        for &b in bytes {
            if let Some(f) = self.push(b) {
                frame(f);
            }
        }
    }

    /// Bytes waiting for their delimiter (a frame in progress; at the end of a stream, a
    /// truncated frame).
    pub fn pending(&self) -> usize {
        self.seen
    }

    /// Forgets the bytes waiting for their delimiter.
    pub fn reset(&mut self) {
        self.len = 0;
        self.seen = 0;
    }
}
