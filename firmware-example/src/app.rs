//! The board-independent application: one grasp-detection frame, written against
//! `embedded-hal` 1.0 traits and a small [`FrameSource`] trait, so the same code runs under
//! QEMU and on a real board (see `qemu.rs` and `stm32h7.rs` for the implementations).

use eca_grasp::blob::{BlobError, Model, TensorQuant};
use eca_grasp::graph::{NetSpec, Shape, MAX_TENSORS};
use eca_grasp::grasp::{DecodeConfig, Grasp};
use eca_grasp::kernels::Precision;
use eca_grasp::runner::RunError;
#[cfg(not(feature = "streamed"))]
use eca_grasp::runner::Runner;
#[cfg(feature = "streamed")]
use eca_grasp::stream::{StreamPlan, StreamRunner};
use embedded_hal::delay::DelayNs;
use embedded_hal::digital::{Error as _, ErrorKind, OutputPin};
use static_cell::StaticCell;

/// Most grasps one frame reports (the decoder's `num_peaks` caps it further).
pub const MAX_GRASPS: usize = 4;

/// One schedule's runner, as the application drives it.
pub trait Engine<'m> {
    /// The model.
    fn model(&self) -> &Model<'m>;
    /// The buffer the frame source fills (NHWC int8 network input).
    fn input_mut(&mut self) -> &mut [i8];
    /// Runs the network and decodes its grasps (`decode` false: the network only, no grasps;
    /// the `skip-decode` baseline), with the maps' CRC.
    fn run_detect(&mut self, decode: bool) -> Result<Report, RunError>;
}

#[cfg(not(feature = "streamed"))]
impl<'m> Engine<'m> for Runner<'m, '_> {
    fn model(&self) -> &Model<'m> {
        Runner::model(self)
    }
    fn input_mut(&mut self) -> &mut [i8] {
        Runner::input_mut(self)
    }
    fn run_detect(&mut self, decode: bool) -> Result<Report, RunError> {
        Runner::run(self)?;
        // The board's frame timer splits network and decoding here. (The streamed schedule
        // may decode rows while the network runs: there the board logs the two as one share.)
        crate::mark_network_done();
        if !decode {
            // The `skip-decode` baseline: no decoding, no maps' CRC.
            return Ok(Report {
                grasps: heapless::Vec::new(),
                maps_crc32: 0,
            });
        }
        Ok(Report {
            grasps: Runner::detect::<MAX_GRASPS>(self, &DecodeConfig::DEFAULT)?,
            maps_crc32: Runner::maps_crc32(self),
        })
    }
}

/// The streamed schedule's runner and the frame buffer it reads.
#[cfg(feature = "streamed")]
pub struct Streamed<'m, 'p, 'a, 'f> {
    runner: StreamRunner<'m, 'p, 'a>,
    frame: &'f mut [i8],
}

#[cfg(feature = "streamed")]
impl<'m> Engine<'m> for Streamed<'m, '_, '_, '_> {
    fn model(&self) -> &Model<'m> {
        self.runner.model()
    }
    fn input_mut(&mut self) -> &mut [i8] {
        self.frame
    }
    fn run_detect(&mut self, decode: bool) -> Result<Report, RunError> {
        if decode {
            let d = self
                .runner
                .run_detect::<MAX_GRASPS>(self.frame, &DecodeConfig::DEFAULT)?;
            return Ok(Report {
                grasps: d.grasps,
                maps_crc32: d.maps_crc32,
            });
        }
        // The network alone (the `skip-decode` baseline: no decoding, no maps' CRC).
        self.runner
            .run_rows(self.frame, |_, _| Ok::<(), RunError>(()))?;
        Ok(Report {
            grasps: heapless::Vec::new(),
            maps_crc32: 0,
        })
    }
}

/// Where the network input comes from: a camera pipeline on a real board, an embedded
/// frame under QEMU.
pub trait FrameSource {
    /// Why a frame could not be read.
    type Error: defmt::Format;

    /// Fills `input` with the next frame: the quantized network input, NHWC of `shape` in
    /// `precision` (int8: `shape.len()` bytes; int16: twice that, little-endian), quantized
    /// with `quant` (the blob's input tensor).
    fn read_frame(
        &mut self,
        shape: Shape,
        quant: TensorQuant,
        precision: Precision,
        input: &mut [i8],
    ) -> Result<(), Self::Error>;
}

/// Why a frame failed.
#[derive(Clone, Copy, Debug, defmt::Format)]
pub enum AppError<E> {
    /// The embedded blob does not parse.
    Blob(BlobError),
    /// The blob is for another network than the one the firmware's arena was sized for.
    SpecMismatch {
        /// What the blob holds.
        found: NetSpec,
        /// What the firmware was built for.
        expected: NetSpec,
    },
    /// The blob's tensor precisions are not the ones the firmware's arena was planned for
    /// (`FW_INT16` at build time; feature `int16`).
    #[cfg(feature = "int16")]
    PrecisionMismatch {
        /// The first tensor that differs.
        tensor: usize,
        /// Whether the blob has it int16.
        blob_int16: bool,
    },
    /// The runtime failed (arena, kernel or grasp decoding).
    Run(RunError),
    /// The frame source failed.
    Frame(E),
    /// The busy LED could not be driven.
    Led(ErrorKind),
    /// The runner's static was already taken (the model loaded twice).
    Loaded,
}

impl<E> AppError<E> {
    /// A non-zero process exit code per error class (for semihosting exits and CI logs).
    pub fn exit_code(&self) -> i32 {
        match self {
            AppError::Blob(_) => 2,
            AppError::SpecMismatch { .. } => 3,
            AppError::Run(_) => 4,
            AppError::Frame(_) => 5,
            AppError::Led(_) => 6,
            AppError::Loaded => 7,
            #[cfg(feature = "int16")]
            AppError::PrecisionMismatch { .. } => 8,
        }
    }
}

/// What one frame produced.
pub struct Report {
    /// Decoded grasps, best first.
    pub grasps: heapless::Vec<Grasp, MAX_GRASPS>,
    /// CRC-32/ISO-HDLC of the four int8 output maps concatenated in `Head::ALL` order (the
    /// figure the host's `quantize detect` prints as `maps-crc32`).
    pub maps_crc32: u32,
}

/// The tensor schedule's runner: its prepared model (every node's kernel, 7,664 bytes with
/// the runner on the Cortex-M7) lives in this static, not on the stack.
#[cfg(not(feature = "streamed"))]
static RUNNER: StaticCell<Runner<'static, 'static>> = StaticCell::new();

/// The streamed schedule's runner and frame, in a static as [`RUNNER`] is.
#[cfg(feature = "streamed")]
static STREAMED: StaticCell<Streamed<'static, 'static, 'static, 'static>> = StaticCell::new();

/// Parses `blob`, checks it is the network `expected` (the one the `arena` was sized for),
/// binds the arena, logs the model, and returns the runner, placed in a static. Not inlined:
/// the runner is built in this function's frame, which is gone before the frame runs.
#[cfg(not(feature = "streamed"))]
#[inline(never)]
pub fn load<E>(
    blob: &'static [u8],
    expected: NetSpec,
    int16: &[bool; MAX_TENSORS],
    arena: &'static mut [u8],
) -> Result<&'static mut Runner<'static, 'static>, AppError<E>> {
    let model = open(blob, expected, int16)?;
    let arena_len = arena.len();
    let runner = Runner::new(model, arena).map_err(AppError::Run)?;
    defmt::info!(
        "arena: {=usize} bytes planned, {=usize} bytes static (schedule tensors)",
        runner.arena_used(),
        arena_len
    );
    RUNNER.try_init(runner).ok_or(AppError::Loaded)
}

/// [`load`] for the streamed schedule: `plan` is the firmware's compile-time plan (a blob
/// of another graph is [`RunError::PlanMismatch`]), `frame` the input frame buffer.
#[cfg(feature = "streamed")]
#[inline(never)]
pub fn load_streamed<E>(
    blob: &'static [u8],
    expected: NetSpec,
    int16: &[bool; MAX_TENSORS],
    plan: &'static StreamPlan,
    arena: &'static mut [u8],
    frame: &'static mut [i8],
) -> Result<&'static mut Streamed<'static, 'static, 'static, 'static>, AppError<E>> {
    let model = open(blob, expected, int16)?;
    let arena_len = arena.len();
    let runner = StreamRunner::new(model, plan, arena).map_err(AppError::Run)?;
    defmt::info!(
        "arena: {=usize} bytes planned, {=usize} bytes static (schedule streamed: {=usize} steps, {=u64} MACs executed per frame, keep mask {=u64:#x})",
        plan.bytes(),
        arena_len,
        plan.step_count(),
        plan.executed_macs(),
        plan.keep_mask()
    );
    STREAMED
        .try_init(Streamed { runner, frame })
        .ok_or(AppError::Loaded)
}

/// Parses `blob`, checks it holds network `expected` with the int16 tensors `int16`, and
/// logs the model.
fn open<'b, E>(
    blob: &'b [u8],
    expected: NetSpec,
    int16: &[bool; MAX_TENSORS],
) -> Result<Model<'b>, AppError<E>> {
    let model = Model::from_bytes(blob).map_err(AppError::Blob)?;
    let found = model.spec();
    if found != expected {
        return Err(AppError::SpecMismatch { found, expected });
    }
    // (A build without feature `int16` links no int16 kernel: preparing the model refuses
    // an int16 blob, KernelError::Int16Unsupported.)
    #[cfg(feature = "int16")]
    {
        let blob_int16 = model.wide_tensors();
        if let Some(tensor) = (0..MAX_TENSORS).find(|&t| blob_int16[t] != int16[t]) {
            return Err(AppError::PrecisionMismatch {
                tensor,
                blob_int16: blob_int16[tensor],
            });
        }
        let wide = blob_int16.iter().filter(|&&w| w).count();
        defmt::info!(
            "model: {=usize} of {=usize} tensors int16 (16x8), the input {=str}",
            wide,
            model.graph().tensor_count(),
            if blob_int16[0] { "int16" } else { "int8" }
        );
    }
    #[cfg(not(feature = "int16"))]
    let _ = int16;
    let graph = *model.graph();
    let input = graph.input_shape();
    let out = graph.output_shape();
    defmt::info!(
        "model: {=str} C={=usize}, {=usize} input channels, {=usize}x{=usize} -> 4 x {=usize}x{=usize}",
        found.arch.name(),
        found.channels,
        found.in_channels,
        input.h,
        input.w,
        out.h,
        out.w
    );
    defmt::info!(
        "model: {=usize} nodes, {=usize} parameters, {=u64} MACs per frame, blob {=usize} bytes",
        graph.len(),
        graph.param_count(),
        graph.macs(),
        blob.len()
    );
    if !model.metadata().is_empty() {
        defmt::info!("model metadata: {=str}", model.metadata());
    }
    Ok(model)
}

/// Runs one frame: LED on, read the frame, run the network, decode grasps, LED off.
pub fn run_frame<'m, R, F, L>(
    runner: &mut R,
    source: &mut F,
    led: &mut L,
) -> Result<Report, AppError<F::Error>>
where
    R: Engine<'m>,
    F: FrameSource,
    L: OutputPin,
{
    let led_err = |e: L::Error| AppError::Led(e.kind());
    led.set_high().map_err(led_err)?;
    let shape = runner.model().graph().input_shape();
    let quant = runner.model().tensor_quant(0).unwrap_or(TensorQuant {
        scale: 1.0,
        zero_point: 0,
    });
    let precision = runner.model().precision(0);
    source
        .read_frame(shape, quant, precision, runner.input_mut())
        .map_err(AppError::Frame)?;
    let report = if cfg!(feature = "skip-inference") {
        defmt::warn!("skip-inference: the network and the decoding are not run");
        Report {
            grasps: heapless::Vec::new(),
            maps_crc32: 0,
        }
    } else {
        let decode = !cfg!(feature = "skip-decode");
        if !decode {
            defmt::warn!("skip-decode: the grasps are not decoded, the maps' CRC not computed");
        }
        runner.run_detect(decode).map_err(AppError::Run)?
    };
    led.set_low().map_err(led_err)?;
    Ok(report)
}

/// Logs a frame's result in the format the run script checks.
pub fn log_report(report: &Report) {
    defmt::info!("grasps: {=usize}", report.grasps.len());
    for (i, g) in report.grasps.iter().enumerate() {
        defmt::info!(
            "grasp {=usize}: row {=f32} col {=f32} angle {=f32} deg length {=f32} px width {=f32} px quality {=f32}",
            i + 1,
            g.row,
            g.col,
            g.angle.to_degrees(),
            g.length,
            g.width,
            g.quality
        );
    }
    defmt::info!("maps-crc32: {=u32:08x}", report.maps_crc32);
}

/// Shows a result on the LED: `blinks` short flashes for success, one long one for failure.
pub fn signal<L: OutputPin, D: DelayNs>(
    led: &mut L,
    delay: &mut D,
    ok: bool,
    blinks: u32,
) -> Result<(), ErrorKind> {
    let (n, on_ms) = if ok { (blinks, 100) } else { (1, 1000) };
    for _ in 0..n {
        led.set_high().map_err(|e| e.kind())?;
        delay.delay_ms(on_ms);
        led.set_low().map_err(|e| e.kind())?;
        delay.delay_ms(100);
    }
    Ok(())
}
