//! `quantize listen`: the firmware's grasp messages ([`eca_grasp::wire`]) from a serial port
//! or a captured byte stream, one line per frame on stdout, optionally as JSON lines.
//!
//! The byte stream is cut at each 0x00 ([`FrameSplitter`]); each frame is decoded
//! ([`wire::decode`]: COBS, CRC-32, version, postcard). A bad frame (a corrupted byte, a
//! truncated frame, bad COBS, a CRC mismatch, an unknown version, an over-long stretch)
//! gives one line on stderr, `bad frame at byte OFFSET: REASON`, and the reader goes on with
//! the next frame after the next 0x00. Bytes left without a delimiter at the end of a file
//! are a truncated frame (one more bad frame). The exit status is 0 when every frame
//! decoded, 2 when any was bad (or on an error: a port that does not open, a file that
//! cannot be read).

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result};
use serde::Serialize;

use eca_grasp::wire::{self, FrameSplitter, GraspMessage, MAX_FRAME_LEN};

use crate::fsutil;

/// The largest capture file `--file` reads.
pub const MAX_CAPTURE_BYTES: u64 = 256 << 20;

/// The default baud rate of `--port`.
pub const DEFAULT_BAUD: u32 = 115_200;

/// Where the bytes come from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ListenSource {
    /// A serial port (`/dev/ttyACM0`, `COM3`) at this baud rate, read until `count` frames
    /// (good or bad) have come, or for ever.
    Port {
        /// Port name.
        path: String,
        /// Baud rate.
        baud: u32,
        /// Frames to read before stopping (`None`: until interrupted).
        count: Option<u64>,
    },
    /// A captured byte stream (QEMU's `-serial file:PATH`, a logic analyser's dump), read to
    /// its end.
    File(PathBuf),
}

/// Validated arguments of `quantize listen`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ListenConfig {
    /// The byte source.
    pub source: ListenSource,
    /// Write one JSON object per good frame here ([`FrameJson`], JSON lines), atomically:
    /// with `--file` once at the end, with `--port` again after each good frame (the file
    /// always holds whole lines).
    pub json: Option<PathBuf>,
}

/// One grasp of a message as `--json` writes it: the f32 values as sent (written as the
/// f64 of the same value, so equal to `detect --json`'s fields bit for bit).
#[derive(Clone, Copy, Debug, Serialize, PartialEq)]
pub struct GraspLineJson {
    /// Centre row in the output map.
    pub row: f64,
    /// Centre column in the output map.
    pub col: f64,
    /// Angle (radians).
    pub angle: f64,
    /// Opening (pixels).
    pub length: f64,
    /// Jaw width (pixels).
    pub width: f64,
    /// Smoothed quality at the centre.
    pub quality: f64,
}

/// One good frame as a JSON line: `{"sequence", "cycles", "error", "grasps"}`.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct FrameJson {
    /// The sender's frame counter.
    pub sequence: u32,
    /// Core cycles of the frame (0 where the device has no cycle counter, e.g. QEMU).
    pub cycles: u64,
    /// 0, or the firmware's exit code of the failure.
    pub error: u8,
    /// The grasps, best first.
    pub grasps: Vec<GraspLineJson>,
}

impl From<&GraspMessage> for FrameJson {
    fn from(m: &GraspMessage) -> Self {
        FrameJson {
            sequence: m.sequence,
            cycles: m.cycles,
            error: m.error,
            grasps: m
                .grasps
                .iter()
                .map(|g| GraspLineJson {
                    row: g.row as f64,
                    col: g.col as f64,
                    angle: g.angle as f64,
                    length: g.length as f64,
                    width: g.width as f64,
                    quality: g.quality as f64,
                })
                .collect(),
        }
    }
}

/// What a run saw.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ListenSummary {
    /// Frames decoded.
    pub good: u64,
    /// Bad frames (each reported on stderr).
    pub bad: u64,
}

/// What the firmware's exit codes mean (firmware-example/README.md), for the printed line.
pub fn error_name(code: u8) -> &'static str {
    match code {
        0 => "ok",
        1 => "buffers taken twice",
        2 => "blob does not parse",
        3 => "blob of another network",
        4 => "runtime error",
        5 => "bad frame",
        6 => "LED error",
        101 => "panic",
        102 => "hard fault",
        _ => "unknown error",
    }
}

/// The stdout line of a good frame: sequence, cycles, error, then the grasps with the
/// precision `detect` prints (angle in degrees, 2 decimals; quality 4).
pub fn frame_line(m: &GraspMessage) -> String {
    let mut line = format!(
        "frame {}: cycles {}, error {} ({}), {} grasp{}",
        m.sequence,
        m.cycles,
        m.error,
        error_name(m.error),
        m.grasps.len(),
        if m.grasps.len() == 1 { "" } else { "s" }
    );
    for (i, g) in m.grasps.iter().enumerate() {
        line.push_str(if i == 0 { ": " } else { "; " });
        line.push_str(&format!(
            "#{} row {} col {} angle {:.2} deg length {:.2} width {:.2} quality {:.4}",
            i + 1,
            g.row,
            g.col,
            g.angle.to_degrees(),
            g.length,
            g.width,
            g.quality
        ));
    }
    line
}

/// Decodes a byte stream incrementally: frames, their lines, the JSON lines.
struct Listener<'o, O: Write, E: Write> {
    splitter: FrameSplitter<MAX_FRAME_LEN>,
    /// Bytes taken so far (the offset of the next byte).
    offset: u64,
    /// Offset of the first byte of the frame in progress.
    frame_start: u64,
    summary: ListenSummary,
    json: Vec<u8>,
    out: &'o mut O,
    err: &'o mut E,
}

impl<O: Write, E: Write> Listener<'_, O, E> {
    /// Takes `bytes`; returns how many frames (good or bad) they completed and whether a
    /// good frame was among them.
    fn take(&mut self, bytes: &[u8]) -> Result<(u64, bool)> {
        let (mut frames, mut good) = (0, false);
        for &b in bytes {
            let at = self.offset;
            self.offset += 1;
            let Some(f) = self.splitter.push(b) else {
                if b == 0 {
                    self.frame_start = self.offset;
                }
                continue;
            };
            frames += 1;
            let start = self.frame_start;
            self.frame_start = self.offset;
            match f.and_then(wire::decode) {
                Ok(m) => {
                    self.summary.good += 1;
                    good = true;
                    writeln!(self.out, "{}", frame_line(&m)).context("writing to stdout")?;
                    serde_json::to_writer(&mut self.json, &FrameJson::from(&m))?;
                    self.json.push(b'\n');
                }
                Err(e) => {
                    self.summary.bad += 1;
                    writeln!(
                        self.err,
                        "bad frame at byte {start} (delimiter at {at}): {e}"
                    )
                    .context("writing to stderr")?;
                }
            }
        }
        self.out.flush().context("writing to stdout")?;
        Ok((frames, good))
    }

    /// The end of the stream: bytes without a delimiter are a truncated frame.
    fn finish(&mut self) -> Result<()> {
        let pending = self.splitter.pending();
        if pending > 0 {
            self.summary.bad += 1;
            writeln!(
                self.err,
                "bad frame at byte {}: truncated: {pending} bytes and no 0x00 delimiter at the end of the stream",
                self.frame_start
            )
            .context("writing to stderr")?;
            self.splitter.reset();
        }
        Ok(())
    }
}

/// Runs `listen`: decodes the source's frames, printing one line per good frame to `out` and
/// one per bad frame to `err`, and writes `--json`. A closed `out` (`| head`) is an error
/// the caller may treat as the end.
pub fn run(
    cfg: &ListenConfig,
    out: &mut impl Write,
    err: &mut impl Write,
) -> Result<ListenSummary> {
    let mut l = Listener {
        splitter: FrameSplitter::new(),
        offset: 0,
        frame_start: 0,
        summary: ListenSummary::default(),
        json: Vec::new(),
        out,
        err,
    };
    match &cfg.source {
        ListenSource::File(path) => {
            let bytes = fsutil::read_bounded(path, MAX_CAPTURE_BYTES)?;
            l.take(&bytes)?;
            l.finish()?;
            write_json(cfg.json.as_deref(), &l.json)?;
        }
        ListenSource::Port { path, baud, count } => {
            let mut port = serialport::new(path, *baud)
                .timeout(Duration::from_millis(200))
                .open()
                .with_context(|| format!("opening serial port {path} at {baud} baud"))?;
            let mut seen = 0u64;
            let mut buf = [0u8; 1024];
            // Empty, so that an absent file means no frame yet.
            write_json(cfg.json.as_deref(), &l.json)?;
            while count.is_none_or(|c| seen < c) {
                let n = match port.read(&mut buf) {
                    Ok(0) => break,
                    Ok(n) => n,
                    Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                    Err(e) => return Err(e).with_context(|| format!("reading serial port {path}")),
                };
                // With --count, stop at the frame that completes it.
                let mut chunk = &buf[..n];
                while !chunk.is_empty() && count.is_none_or(|c| seen < c) {
                    let end = chunk
                        .iter()
                        .position(|&b| b == 0)
                        .map_or(chunk.len(), |i| i + 1);
                    let (frames, good) = l.take(&chunk[..end])?;
                    seen += frames;
                    if good {
                        write_json(cfg.json.as_deref(), &l.json)?;
                    }
                    chunk = &chunk[end..];
                }
            }
        }
    }
    Ok(l.summary)
}

/// Writes the JSON lines to `path`, if any, atomically.
fn write_json(path: Option<&Path>, lines: &[u8]) -> Result<()> {
    match path {
        Some(p) => fsutil::write_atomic(p, lines),
        None => Ok(()),
    }
}
