//! The int8 ECA-GraspNet on a Cortex-M7: one frame from static buffers.
//!
//! Embeds a model blob (`assets/model.egq`, made by the host `quantize` tool) and one frame
//! (`assets/frame.bin`: a raw camera frame, RGB + depth buffers as a camera's DMA would leave
//! them, pre-processed on the device; or the already-quantized network input), sizes the
//! activation arena at compile time from the runtime's const plan of `SPEC`, runs detection
//! and logs through defmt: model info, arena bytes, the grasps and `maps-crc32`, which must
//! equal what `quantize detect` prints on the host for the same blob and frame.
//!
//! Boards (cargo features, exactly one): `qemu` (default, QEMU `mps2-an500`, exits through
//! semihosting with status 0 on success) and `stm32h7` (an STM32H743 board through probe-rs).
//!
//! With `--features layer-bench` (QEMU only) the entry is instead a per-layer instruction-count
//! benchmark of the int8 convolution kernels (`src/layer_bench.rs`); it embeds no assets.
#![no_std]
#![no_main]

#[cfg(all(feature = "qemu", feature = "stm32h7"))]
compile_error!("choose one board: `qemu` (default) or `--no-default-features --features stm32h7`");
#[cfg(not(any(feature = "qemu", feature = "stm32h7")))]
compile_error!("choose a board feature: `qemu` or `stm32h7`");
#[cfg(all(feature = "layer-bench", not(feature = "qemu")))]
compile_error!("`layer-bench` runs under QEMU: build it with the default `qemu` board feature");

#[cfg(not(feature = "layer-bench"))]
mod app;
#[cfg(not(feature = "layer-bench"))]
mod frame;
#[cfg(feature = "layer-bench")]
pub mod layer_bench;
#[cfg(not(feature = "layer-bench"))]
mod link;
#[cfg(feature = "qemu")]
#[cfg_attr(feature = "layer-bench", allow(dead_code))]
mod qemu;
mod stack;
#[cfg(feature = "stm32h7")]
mod stm32h7;

#[cfg(not(feature = "layer-bench"))]
use eca_grasp::arena::Arena;
#[cfg(not(feature = "layer-bench"))]
use eca_grasp::graph::{Graph, NetSpec, MAX_TENSORS};
#[cfg(all(not(feature = "layer-bench"), not(feature = "streamed")))]
use eca_grasp::plan::{plan, plan_mixed, Plan};
#[cfg(all(not(feature = "layer-bench"), feature = "streamed"))]
use eca_grasp::stream::{stream_plan_mixed, StreamPlan};

/// `ARCH`, `IN_CHANNELS`, `CHANNELS` and `SIZE`, fixed at build time by `FW_ARCH`,
/// `FW_CHANNELS` and `FW_SIZE` (build.rs).
#[cfg(not(feature = "layer-bench"))]
mod spec {
    use eca_grasp::graph::Arch;
    include!(concat!(env!("OUT_DIR"), "/spec.rs"));
}

/// The network this firmware is built for: `FW_ARCH` (default ECA-GraspNet; also GR-ConvNet3,
/// GG-CNN, GG-CNN2), RGB-D input (depth only for the GG-CNNs), C = `FW_CHANNELS` (default 16)
/// at `FW_SIZE` x `FW_SIZE` (default 112). The embedded blob must hold exactly this network
/// (checked at boot); change it together with the blob.
#[cfg(not(feature = "layer-bench"))]
pub const SPEC: NetSpec = NetSpec::new(
    spec::ARCH,
    spec::IN_CHANNELS,
    spec::CHANNELS,
    spec::SIZE,
    spec::SIZE,
);

/// The graph of [`SPEC`], built at compile time.
#[cfg(not(feature = "layer-bench"))]
const GRAPH: Graph = match Graph::new(SPEC) {
    Ok(g) => g,
    Err(_) => panic!("SPEC is not a supported network"),
};

/// Which tensors of [`GRAPH`] are int16 (`FW_INT16` at build time; all false for an int8
/// blob). The embedded blob's must be these (checked at boot).
#[cfg(not(feature = "layer-bench"))]
const INT16: [bool; MAX_TENSORS] = {
    let mut wide = [false; MAX_TENSORS];
    let mut i = 0;
    while i < spec::INT16_TENSORS.len() {
        let t = spec::INT16_TENSORS[i];
        if t >= GRAPH.tensor_count() {
            panic!("FW_INT16 names a tensor past the graph's last");
        }
        wide[t] = true;
        i += 1;
    }
    wide
};

/// The tensor schedule's memory plan of [`GRAPH`] (two bytes a value for the [`INT16`]
/// tensors): the arena size is a compile-time constant.
#[cfg(all(not(feature = "layer-bench"), not(feature = "streamed")))]
const PLAN: Plan = if spec::INT16_TENSORS.is_empty() {
    plan(&GRAPH)
} else {
    plan_mixed(&GRAPH, &INT16)
};

// An arena planned for int16 tensors needs the int16 kernels.
#[cfg(all(not(feature = "layer-bench"), not(feature = "int16")))]
const _: () = assert!(
    spec::INT16_TENSORS.is_empty(),
    "FW_INT16 names int16 tensors: build with --features int16"
);

/// [`INT16`] as the streamed planner's mask (bit `t`: tensor `t`).
#[cfg(all(not(feature = "layer-bench"), feature = "streamed"))]
const WIDE: u64 = {
    let mut m = 0u64;
    let mut t = 0;
    // The planner's masks are u64: every tensor has its bit.
    assert!(MAX_TENSORS <= 64);
    while t < MAX_TENSORS {
        if INT16[t] {
            m |= 1 << t;
        }
        t += 1;
    }
    m
};

// FW_KEEP plans the streamed schedule; the tensor schedule keeps every tensor anyway.
#[cfg(all(not(feature = "layer-bench"), not(feature = "streamed")))]
const _: () = assert!(
    spec::STREAM_KEEP == 0,
    "FW_KEEP is the streamed plan's keep mask: build with --features streamed"
);

/// The streamed schedule of [`GRAPH`] (feature `streamed`; two bytes a value for the
/// [`INT16`] tensors), computed at compile time. In
/// `.data` (copied from flash at boot), so that on the STM32H743 the step table the runner
/// reads at every step is in the zero-wait-state DTCM with the stack (13,672 bytes for
/// ECA-GraspNet C = 16 at 224 x 224).
#[cfg(all(not(feature = "layer-bench"), feature = "streamed"))]
#[link_section = ".data.stream_plan"]
static STREAM_PLAN: StreamPlan = match stream_plan_mixed(&GRAPH, spec::STREAM_KEEP, WIDE) {
    Ok(p) => p,
    Err(_) => panic!("GRAPH has no streamed schedule with FW_KEEP's mask"),
};

/// Bytes of the activation arena.
#[cfg(all(not(feature = "layer-bench"), not(feature = "streamed")))]
pub const ARENA_BYTES: usize = PLAN.bytes();
/// Bytes of the activation arena.
#[cfg(all(not(feature = "layer-bench"), feature = "streamed"))]
pub const ARENA_BYTES: usize = match stream_plan_mixed(&GRAPH, spec::STREAM_KEEP, WIDE) {
    Ok(p) => p.bytes(),
    Err(_) => panic!("GRAPH has no streamed schedule with FW_KEEP's mask"),
};

/// Bytes of the input frame buffer (the streamed schedule reads the frame outside the
/// arena; the tensor schedule keeps it in the arena and needs none): two a value for an
/// int16 input.
#[cfg(all(not(feature = "layer-bench"), feature = "streamed"))]
pub const FRAME_BYTES: usize = GRAPH.input_shape().len() * if INT16[0] { 2 } else { 1 };
/// Bytes of the input frame buffer (none: the tensor schedule's input is in the arena).
#[cfg(all(not(feature = "layer-bench"), not(feature = "streamed")))]
pub const FRAME_BYTES: usize = 0;

/// The activation arena, in its own section (`.arena`: the AXI SRAM on an STM32H743).
#[cfg(not(feature = "layer-bench"))]
#[link_section = ".arena"]
static mut ARENA: Arena<ARENA_BYTES> = Arena::new();
/// The input frame buffer, in its own section (`.frame`: SRAM1..3 on an STM32H743).
#[cfg(not(feature = "layer-bench"))]
#[link_section = ".frame"]
static mut FRAME_BUF: Arena<FRAME_BYTES> = Arena::new();
#[cfg(not(feature = "layer-bench"))]
static TAKEN: core::sync::atomic::AtomicBool = core::sync::atomic::AtomicBool::new(false);

/// The arena and the frame buffer, zeroed (their sections are not initialised at boot);
/// `None` when already taken.
#[cfg(not(feature = "layer-bench"))]
fn take_buffers() -> Option<(&'static mut [u8], &'static mut [u8])> {
    if TAKEN.swap(true, core::sync::atomic::Ordering::AcqRel) {
        return None;
    }
    // SAFETY: `TAKEN` lets this function hand out the two statics only once, and nothing
    // else names them, so these are the only references to them ever created.
    let (arena, frame) = unsafe {
        (
            (*core::ptr::addr_of_mut!(ARENA)).as_mut_slice(),
            (*core::ptr::addr_of_mut!(FRAME_BUF)).as_mut_slice(),
        )
    };
    arena.fill(0);
    frame.fill(0);
    Some((arena, frame))
}

/// 16-byte alignment for embedded assets (`include_bytes!` gives alignment 1), so the blob's
/// sections are 16-aligned in memory as they are in the file.
#[cfg(not(feature = "layer-bench"))]
#[repr(C, align(16))]
struct Aligned<T: ?Sized>(T);

/// The model blob (section `.assets`: flash, or QSPI on the AN547).
#[cfg(not(feature = "layer-bench"))]
static BLOB: &Aligned<[u8]> = &BLOB_DATA;
#[cfg(not(feature = "layer-bench"))]
#[link_section = ".assets"]
static BLOB_DATA: Aligned<[u8; include_bytes!("../assets/model.egq").len()]> =
    Aligned(*include_bytes!("../assets/model.egq"));
/// The frame: a camera-frame file (raw colour + depth, pre-processed on the device) or the
/// quantized NHWC int8 network input (see `frame.rs`).
#[cfg(not(feature = "layer-bench"))]
static FRAME: &Aligned<[u8]> = &FRAME_DATA;
#[cfg(not(feature = "layer-bench"))]
#[link_section = ".assets"]
static FRAME_DATA: Aligned<[u8; include_bytes!("../assets/frame.bin").len()]> =
    Aligned(*include_bytes!("../assets/frame.bin"));

/// The sequence number of the frame's grasp message (the firmware runs one frame).
#[cfg(not(feature = "layer-bench"))]
const SEQUENCE: u32 = 0;

/// Runs one frame with whatever LED, delay, frame source and serial link the board provides;
/// sends the frame's grasp message on `link` (`link.rs`: its grasps, or the exit code of the
/// failure), with the core cycles `cycles` counts around the frame (`run_frame`: frame
/// source, network, decoding; a board without a cycle counter, QEMU, passes one that says
/// 0); returns the process exit code (0 on success).
#[cfg(not(feature = "layer-bench"))]
fn run<L, D, F, W>(
    led: &mut L,
    delay: &mut D,
    source: &mut F,
    link: &mut W,
    cycles: fn() -> u64,
) -> i32
where
    L: embedded_hal::digital::OutputPin,
    D: embedded_hal::delay::DelayNs,
    F: app::FrameSource,
    W: embedded_io::Write,
{
    defmt::info!("eca-grasp firmware {=str}", env!("CARGO_PKG_VERSION"));
    let Some((arena, frame)) = take_buffers() else {
        defmt::error!("buffers taken twice");
        link::report(link, SEQUENCE, 0, Err(1));
        return 1;
    };
    #[cfg(not(feature = "streamed"))]
    let engine = {
        let _ = frame;
        app::load(&BLOB.0, SPEC, &INT16, arena)
    };
    #[cfg(feature = "streamed")]
    let engine = app::load_streamed(
        &BLOB.0,
        SPEC,
        &INT16,
        &STREAM_PLAN,
        arena,
        bytemuck::cast_slice_mut(frame),
    );
    let mut frame_cycles = 0u64;
    let result = engine.and_then(|engine| {
        let start = cycles();
        let report = app::run_frame(engine, source, led);
        frame_cycles = cycles().wrapping_sub(start);
        let report = report?;
        app::log_report(&report);
        Ok(report.grasps)
    });
    let code = match &result {
        Ok(_) => 0,
        Err(e) => {
            defmt::error!("frame failed: {} (exit code {=i32})", e, e.exit_code());
            e.exit_code()
        }
    };
    let outcome = match &result {
        Ok(grasps) => Ok(grasps.as_slice()),
        Err(_) => Err(code),
    };
    link::report(link, SEQUENCE, frame_cycles, outcome);
    if let Err(kind) = app::signal(led, delay, code == 0, 3) {
        defmt::error!("LED: {}", kind);
    }
    let (stack_used, stack_size) = stack::usage();
    defmt::info!(
        "ram: arena {=usize} bytes, frame {=usize} bytes, stack {=usize} of {=usize} bytes used",
        ARENA_BYTES,
        FRAME_BYTES,
        stack_used,
        stack_size
    );
    code
}

#[cfg(all(feature = "qemu", not(feature = "layer-bench")))]
#[cortex_m_rt::entry]
fn main() -> ! {
    let mut led = qemu::NoLed::default();
    let mut delay = qemu::NoDelay::default();
    let mut source = frame::EmbeddedFrame::new(&FRAME.0);
    #[cfg(not(fw_m55))]
    let mut uart = qemu::Uart0::new();
    // The AN547 (Cortex-M55) has its UARTs elsewhere; its messages are not sent.
    #[cfg(fw_m55)]
    let mut uart = link::NoLink;
    // QEMU has no cycle model: the message's cycles are 0.
    let code = run(&mut led, &mut delay, &mut source, &mut uart, || 0);
    defmt::info!(
        "led switched on {=u32} times; {=u64} ns of delay requested (not waited: QEMU has no cycle model)",
        led.switched_on,
        delay.requested_ns
    );
    defmt::info!("exit {=i32}", code);
    qemu::exit(code)
}

#[cfg(feature = "stm32h7")]
#[cortex_m_rt::entry]
fn main() -> ! {
    let mut board = stm32h7::Board::init();
    board.log_clocks();
    let mut source = stm32h7::Timed(frame::EmbeddedFrame::new(&FRAME.0));
    stm32h7::arm_frame_timer();
    let start = board.cycles64();
    // The grasp message goes out on USART3 (the ST-LINK's virtual COM port).
    let code = run(
        &mut board.led,
        &mut board.delay,
        &mut source,
        &mut board.uart,
        stm32h7::cycles64,
    );
    let all = board.cycles64() - start;
    stm32h7::log_frame_times(&stm32h7::frame_times(), board.core_hz());
    defmt::info!(
        "frame + report (load, frame, logs, LED signal): {=u64} cycles at {=u32} Hz",
        all,
        board.core_hz()
    );
    // Keep showing the result: short blinks for success, long ones for failure.
    loop {
        if let Err(kind) = app::signal(&mut board.led, &mut board.delay, code == 0, 3) {
            defmt::error!("LED: {}", kind);
        }
        embedded_hal::delay::DelayNs::delay_ms(&mut board.delay, 1000);
    }
}

/// Marks the end of the network in the board's frame timer (`stm32h7`: the 64-bit cycle
/// count at this point splits network from grasp decoding; QEMU: nothing). Called by the
/// tensor schedule's `app::Engine::run_detect` between `Runner::run` and `Runner::detect`
/// (the streamed schedule may decode rows while its last pass runs: no mark there).
#[cfg(not(feature = "layer-bench"))]
#[allow(dead_code)]
#[inline(always)]
pub fn mark_network_done() {
    #[cfg(feature = "stm32h7")]
    stm32h7::mark(stm32h7::Stage::NetworkDone);
}

// Copies the hot kernels (section `.itcm`: `eca-grasp`'s feature `itcm`) from their load
// address in flash (`__siitcm`) to the ITCM (`__sitcm..__eitcm`), before cortex-m-rt
// initialises RAM and calls `main`: cortex-m-rt's `__pre_init` hook, in assembly because no
// Rust may run before RAM is initialised. Every memory map defines the three symbols (the
// AN547's code already runs from its ITCM there: the copy is onto itself).
core::arch::global_asm!(
    ".section .text.__pre_init, \"ax\", %progbits",
    ".global __pre_init",
    ".type __pre_init, %function",
    ".thumb_func",
    "__pre_init:",
    "    ldr r0, =__sitcm",
    "    ldr r1, =__eitcm",
    "    ldr r2, =__siitcm",
    "0:  cmp r0, r1",
    "    bhs 1f",
    "    ldr r3, [r2], #4",
    "    str r3, [r0], #4",
    "    b 0b",
    "1:  dsb",
    "    isb",
    "    bx lr",
    ".ltorg",
    ".size __pre_init, . - __pre_init",
);

#[cfg(feature = "layer-bench")]
#[cortex_m_rt::entry]
fn main() -> ! {
    let code = layer_bench::run();
    let (stack_used, stack_size) = stack::usage();
    defmt::info!(
        "ram: stack {=usize} of {=usize} bytes used",
        stack_used,
        stack_size
    );
    defmt::info!("exit {=i32}", code);
    qemu::exit(code)
}
