//! The grasp message of a frame on the board's serial link: `eca_grasp::wire` (postcard,
//! CRC-32, COBS, a 0x00 delimiter; see the README's "Grasp protocol") through any
//! [`embedded_io::Write`] the board provides (QEMU: the CMSDK UART0; STM32H743: USART3).

use eca_grasp::grasp::Grasp;
use eca_grasp::wire::{self, GraspMessage, WireError, MAX_FRAME_LEN};

/// Why a message was not sent.
#[derive(Debug)]
pub enum LinkError<E> {
    /// The message could not be encoded (cannot happen with the protocol's own limits).
    Encode(WireError),
    /// The writer failed.
    Write(E),
}

impl<E: embedded_io::Error> defmt::Format for LinkError<E> {
    fn format(&self, f: defmt::Formatter<'_>) {
        match self {
            LinkError::Encode(e) => defmt::write!(f, "encoding the message: {}", e),
            LinkError::Write(e) => defmt::write!(f, "writing: {}", defmt::Debug2Format(&e.kind())),
        }
    }
}

/// A writer that drops everything: for a board without a serial link yet.
#[allow(dead_code)]
pub struct NoLink;

impl embedded_io::ErrorType for NoLink {
    type Error = core::convert::Infallible;
}

impl embedded_io::Write for NoLink {
    fn write(&mut self, buf: &[u8]) -> Result<usize, Self::Error> {
        Ok(buf.len())
    }
    fn flush(&mut self) -> Result<(), Self::Error> {
        Ok(())
    }
}

/// The message of one frame: its grasps (best first) when it succeeded, else the exit code
/// of the failure (`error`, no grasps). An exit code outside 1..=255 is sent as 255.
pub fn message(sequence: u32, cycles: u64, outcome: Result<&[Grasp], i32>) -> GraspMessage {
    match outcome {
        Ok(grasps) => GraspMessage::with_grasps(sequence, cycles, 0, grasps),
        Err(code) => {
            let code = u8::try_from(code)
                .ok()
                .filter(|&c| c != 0)
                .unwrap_or(u8::MAX);
            GraspMessage::new(sequence, cycles, code)
        }
    }
}

/// Encodes `msg` as one frame and writes it whole to `w`, then flushes; returns the bytes
/// written.
pub fn send<W: embedded_io::Write>(
    w: &mut W,
    msg: &GraspMessage,
) -> Result<usize, LinkError<W::Error>> {
    let mut buf = [0u8; MAX_FRAME_LEN];
    let frame = wire::encode(msg, &mut buf).map_err(LinkError::Encode)?;
    w.write_all(frame).map_err(LinkError::Write)?;
    w.flush().map_err(LinkError::Write)?;
    Ok(frame.len())
}

/// Sends the frame's message ([`message`], [`send`]) and logs what happened.
pub fn report<W: embedded_io::Write>(
    w: &mut W,
    sequence: u32,
    cycles: u64,
    outcome: Result<&[Grasp], i32>,
) {
    let msg = message(sequence, cycles, outcome);
    match send(w, &msg) {
        Ok(n) => defmt::info!(
            "link: message {=u32} sent, {=usize} bytes ({=usize} grasps, error {=u8}, {=u64} cycles)",
            sequence,
            n,
            msg.grasps.len(),
            msg.error,
            cycles
        ),
        Err(e) => defmt::error!("link: message {=u32} not sent: {}", sequence, e),
    }
}
