//! An STM32H743 board (NUCLEO-H743ZI2 pin-out): the busy LED is LD1 (green) on PB0, defmt goes
//! out over RTT to probe-rs, and a panic is reported by panic-probe.
//!
//! **Clocks** ([`Board::init`], RM0433 section 8 and 6): at `FW_SYSCLK_MHZ` (build time,
//! default 480) the core runs from PLL1 fed by the HSE in bypass mode (the Nucleo's 8 MHz
//! from the ST-LINK's MCO; if the HSE does not start, PLL1 takes the HSI instead, with the same
//! 8 MHz reference), AXI/AHB at half of it, the four APBs at a quarter (120 MHz at 480); with
//! `FW_SYSCLK_MHZ=64` the core stays on the reset clock (HSI, 64 MHz). At start-up the firmware
//! logs what the RCC registers say and the core clock it *measures*: DWT cycles over a number
//! of LPTIM1 ticks of a clock that does not go through PLL1 (the HSE itself, else the LSI).
//! I- and D-caches are on.
//!
//! **Time**: the DWT's 32-bit `CYCCNT` is extended to 64 bits by
//! [`eca_grasp::timing::CycleCounter64`], fed by every [`cycles64`] call and by the SysTick
//! exception (every 2^24 cycles, 35 ms at 480 MHz, well inside `CYCCNT`'s 8.9 s wrap). The
//! delay ([`CycleDelay`], `embedded_hal::delay::DelayNs`) busy-waits on that count. The frame
//! timer ([`FrameTimes`]) takes its marks from the LED (on: frame start, off: frame end, as
//! `app::run_frame` switches it), from [`Timed`] around the frame source (pre-processing) and
//! from [`mark`]`(Stage::NetworkDone)` (network / decoding split).
//!
//! **UART**: [`Uart`], USART3 on PD8/PD9 (the ST-LINK's virtual COM port), 115200 8N1.

use core::cell::Cell;
use core::convert::Infallible;
use cortex_m::interrupt::{self, Mutex};
use cortex_m::peripheral::syst::SystClkSource;
use cortex_m::peripheral::DWT;
use cortex_m_rt::exception;
use defmt_rtt as _; // the global defmt logger
use eca_grasp::blob::TensorQuant;
use eca_grasp::graph::Shape;
use eca_grasp::kernels::Precision;
use eca_grasp::timing::{cycles_to_micros, per_mille, CycleCounter64};
use embedded_hal::delay::DelayNs;
use embedded_hal::digital::{ErrorType, OutputPin};
use panic_probe as _;
use stm32h7::stm32h743v as pac;

/// `SYSCLK_MHZ`, from `FW_SYSCLK_MHZ` at build time (build.rs).
mod config {
    include!(concat!(env!("OUT_DIR"), "/clock.rs"));
}

/// The core clock asked for at build time (`FW_SYSCLK_MHZ`, default 480 MHz; 64 = the HSI).
pub const CONFIGURED_HZ: u32 = config::SYSCLK_MHZ * 1_000_000;
/// The HSE in bypass mode: the NUCLEO-H743ZI2's ST-LINK drives 8 MHz into PH0 (its MCO).
pub const HSE_HZ: u32 = 8_000_000;
/// The HSI after reset (HSIDIV = 1).
const HSI_HZ: u32 = 64_000_000;
/// The LSI, nominal (RM0433: 32 kHz; its spread is a few percent, so a measurement against
/// it is coarse).
const LSI_HZ: u32 = 32_000;
/// `DBGMCU_IDC.REV_ID` of revision V (the one with VOS0 and 480 MHz; revision Y stops at 400).
const REV_V: u16 = 0x2003;
/// Polls of a ready flag before giving up (tens of milliseconds at 64 MHz).
const POLLS: u32 = 2_000_000;

/// What [`Board::init`] set up and measured.
#[derive(Clone, Copy, defmt::Format)]
pub struct Clocks {
    /// The core clock as the RCC registers give it (SYSCLK / D1CPRE), in Hz.
    pub core_hz: u32,
    /// AXI / AHB clock (core / HPRE), in Hz.
    pub hclk_hz: u32,
    /// APB1 clock (hclk / D2PPRE1), the kernel clock of USART2/3 by default, in Hz.
    pub pclk1_hz: u32,
    /// SYSCLK source: 0 HSI, 1 CSI, 2 HSE, 3 PLL1 (`RCC_CFGR.SWS`).
    pub sws: u8,
    /// PLL1 input: 0 HSI, 1 CSI, 2 HSE (`RCC_PLLCKSELR.PLLSRC`).
    pub pll_src: u8,
    /// PLL1's M, N and P dividers as the registers hold them (the divider values).
    pub pll_mnp: (u32, u32, u32),
    /// `PWR_D3CR.VOS` (3 = VOS1) and `SYSCFG_PWRCR.ODEN` (1 with VOS1: VOS0).
    pub vos: (u8, bool),
    /// Flash wait states and WRHIGHFREQ (`FLASH_ACR`).
    pub flash_ws: (u8, u8),
    /// The silicon revision (`DBGMCU_IDC.REV_ID`: 0x1003 Y, 0x2003 V).
    pub rev_id: u16,
    /// Whether the HSE (bypass) started.
    pub hse: bool,
    /// The core clock measured against an independent reference, in Hz.
    pub measured_hz: u32,
    /// The reference of that measurement (`"HSE"` through LPTIM1, or `"LSI"`) and its
    /// nominal frequency.
    pub reference: (&'static str, u32),
}

/// PB0 as a push-pull output; switching it also marks the frame timer (see [`FrameTimes`]).
pub struct Led {
    gpio: pac::GPIOB,
}

impl ErrorType for Led {
    type Error = Infallible;
}

impl OutputPin for Led {
    fn set_low(&mut self) -> Result<(), Infallible> {
        self.gpio.bsrr().write(|w| w.br0().set_bit());
        mark(Stage::FrameEnd);
        Ok(())
    }
    fn set_high(&mut self) -> Result<(), Infallible> {
        mark(Stage::FrameStart);
        self.gpio.bsrr().write(|w| w.bs0().set_bit());
        Ok(())
    }
}

/// USART3 on PD8 (TX) / PD9 (RX), AF7: on the NUCLEO-H743ZI2 the ST-LINK's virtual COM port.
/// 115200 8N1, kernel clock PCLK1 (the reset choice of `RCC_D2CCIP2R.USART234578SEL`).
/// Blocking `embedded_io::Write`.
pub struct Uart {
    usart: pac::USART3,
}

/// The UART's baud rate.
pub const UART_BAUD: u32 = 115_200;

impl Uart {
    /// Enables GPIOD and USART3, sets PD8/PD9 to AF7 and the UART to 115200 8N1 at `pclk1_hz`.
    fn new(rcc: &pac::RCC, gpiod: pac::GPIOD, usart: pac::USART3, pclk1_hz: u32) -> Uart {
        rcc.ahb4enr().modify(|_, w| w.gpioden().set_bit());
        rcc.apb1lenr().modify(|_, w| w.usart3en().set_bit());
        let _ = rcc.apb1lenr().read();
        gpiod.afrh().modify(|_, w| w.afr8().af7().afr9().af7());
        gpiod
            .ospeedr()
            .modify(|_, w| w.ospeedr8().medium_speed().ospeedr9().medium_speed());
        gpiod
            .moder()
            .modify(|_, w| w.moder8().alternate().moder9().alternate());
        usart.cr1().write(|w| w.ue().clear_bit());
        // Oversampling by 16: USARTDIV = f_ck / baud, rounded (RM0433 48.5.7).
        let div = (pclk1_hz + UART_BAUD / 2) / UART_BAUD;
        usart.brr().write(|w| w.brr().set(div as u16));
        usart
            .cr1()
            .write(|w| w.ue().set_bit().te().set_bit().re().set_bit());
        Uart { usart }
    }
}

impl embedded_io::ErrorType for Uart {
    type Error = Infallible;
}

impl embedded_io::Write for Uart {
    fn write(&mut self, buf: &[u8]) -> Result<usize, Infallible> {
        for &b in buf {
            while self.usart.isr().read().txe().bit_is_clear() {}
            self.usart.tdr().write(|w| w.tdr().set(u16::from(b)));
        }
        Ok(buf.len())
    }
    fn flush(&mut self) -> Result<(), Infallible> {
        while self.usart.isr().read().tc().bit_is_clear() {}
        Ok(())
    }
}

/// A busy-wait delay on the 64-bit cycle count (`embedded_hal::delay::DelayNs`).
pub struct CycleDelay {
    hz: u32,
}

impl DelayNs for CycleDelay {
    fn delay_ns(&mut self, ns: u32) {
        let cycles = (u64::from(ns) * u64::from(self.hz)).div_ceil(1_000_000_000);
        let start = cycles64();
        while cycles64() - start < cycles {}
    }
}

/// What the application needs from the board.
pub struct Board {
    /// The busy LED.
    pub led: Led,
    /// A cycle-counting delay (`embedded_hal::delay::DelayNs`).
    pub delay: CycleDelay,
    /// USART3 to the ST-LINK's virtual COM port (`embedded_io::Write`, 115200 8N1), for the
    /// grasp messages.
    pub uart: Uart,
    /// The clock configuration and its measurement.
    pub clocks: Clocks,
}

/// The 64-bit extension of the DWT cycle counter (fed by [`cycles64`] and the SysTick).
static COUNTER: Mutex<Cell<CycleCounter64>> = Mutex::new(Cell::new(CycleCounter64::new(0)));

/// The DWT cycle count in 64 bits (cycles since the counter was enabled in [`Board::init`]).
pub fn cycles64() -> u64 {
    interrupt::free(|cs| {
        let cell = COUNTER.borrow(cs);
        let mut c = cell.get();
        let now = c.update(DWT::cycle_count());
        cell.set(c);
        now
    })
}

/// Reads `CYCCNT` at least once per 2^24 cycles, so that no wrap is missed while the
/// application does not call [`cycles64`].
#[exception]
fn SysTick() {
    cycles64();
}

/// A point of the frame the timer records.
#[derive(Clone, Copy, PartialEq, Eq, defmt::Format)]
pub enum Stage {
    /// The busy LED went on (`app::run_frame` starts).
    FrameStart,
    /// The frame source is called (pre-processing starts).
    PreStart,
    /// The frame source returned (the network starts).
    PreEnd,
    /// The network finished (grasp decoding starts): `crate::mark_network_done()`.
    NetworkDone,
    /// The busy LED went off (`app::run_frame` ends).
    FrameEnd,
}

/// The 64-bit cycle counts at the stages of one frame (0 where not reached).
#[derive(Clone, Copy, Default, defmt::Format)]
pub struct FrameTimes {
    armed: bool,
    running: bool,
    done: bool,
    start: u64,
    pre_start: u64,
    pre_end: u64,
    network_done: u64,
    end: u64,
}

impl FrameTimes {
    /// Cycles of the frame (busy LED on to off), if it completed.
    pub fn cycles(&self) -> Option<u64> {
        self.done.then(|| self.end - self.start)
    }
    /// Cycles of pre-processing (the frame source).
    pub fn preprocess(&self) -> u64 {
        self.pre_end.saturating_sub(self.pre_start)
    }
    /// Cycles of the network, if the network's end was marked.
    pub fn network(&self) -> Option<u64> {
        (self.network_done != 0).then(|| self.network_done.saturating_sub(self.pre_end))
    }
    /// Cycles of grasp decoding, if the network's end was marked.
    pub fn decode(&self) -> Option<u64> {
        (self.network_done != 0).then(|| self.end.saturating_sub(self.network_done))
    }
    /// Cycles from the end of pre-processing to the end of the frame (network + decoding).
    pub fn network_and_decode(&self) -> u64 {
        self.end.saturating_sub(self.pre_end)
    }
}

static FRAME_TIMES: Mutex<Cell<FrameTimes>> = Mutex::new(Cell::new(FrameTimes {
    armed: false,
    running: false,
    done: false,
    start: 0,
    pre_start: 0,
    pre_end: 0,
    network_done: 0,
    end: 0,
}));

/// Arms the frame timer: the next [`Stage::FrameStart`] starts a frame.
pub fn arm_frame_timer() {
    interrupt::free(|cs| {
        FRAME_TIMES.borrow(cs).set(FrameTimes {
            armed: true,
            ..FrameTimes::default()
        })
    });
}

/// The last frame's times (complete once [`FrameTimes::cycles`] is `Some`).
pub fn frame_times() -> FrameTimes {
    interrupt::free(|cs| FRAME_TIMES.borrow(cs).get())
}

/// Records `stage` of the frame being timed (ignored outside an armed frame).
pub fn mark(stage: Stage) {
    let now = cycles64();
    interrupt::free(|cs| {
        let cell = FRAME_TIMES.borrow(cs);
        let mut t = cell.get();
        match stage {
            Stage::FrameStart if t.armed && !t.running && !t.done => {
                t.running = true;
                t.start = now;
            }
            Stage::PreStart if t.running => t.pre_start = now,
            Stage::PreEnd if t.running => t.pre_end = now,
            Stage::NetworkDone if t.running => t.network_done = now,
            Stage::FrameEnd if t.running => {
                t.running = false;
                t.done = true;
                t.end = now;
            }
            _ => {}
        }
        cell.set(t);
    });
}

/// A frame source that marks the frame timer around each frame (pre-processing).
pub struct Timed<F>(pub F);

impl<F: crate::app::FrameSource> crate::app::FrameSource for Timed<F> {
    type Error = F::Error;
    fn read_frame(
        &mut self,
        shape: Shape,
        quant: TensorQuant,
        precision: Precision,
        input: &mut [i8],
    ) -> Result<(), F::Error> {
        mark(Stage::PreStart);
        let r = self.0.read_frame(shape, quant, precision, input);
        mark(Stage::PreEnd);
        r
    }
}

/// Logs one frame's times: cycles, milliseconds at `hz`, the shares of the stages.
pub fn log_frame_times(t: &FrameTimes, hz: u32) {
    let Some(total) = t.cycles() else {
        defmt::warn!("frame timer: no complete frame");
        return;
    };
    let us = cycles_to_micros(total, hz);
    defmt::info!(
        "frame: {=u64} cycles = {=u64}.{=u64:03} ms at {=u32} Hz (busy LED on to off)",
        total,
        us / 1000,
        us % 1000,
        hz
    );
    let pm = |c: u64| {
        let p = per_mille(c, total);
        (p / 10, p % 10)
    };
    let (pre, prf) = pm(t.preprocess());
    match (t.network(), t.decode()) {
        (Some(net), Some(dec)) => {
            let ((n, nf), (d, df)) = (pm(net), pm(dec));
            defmt::info!(
                "frame shares: pre-processing {=u32}.{=u32} % ({=u64} cycles), network {=u32}.{=u32} % ({=u64}), decoding {=u32}.{=u32} % ({=u64})",
                pre, prf, t.preprocess(), n, nf, net, d, df, dec
            );
        }
        _ => {
            let nd = t.network_and_decode();
            let (n, nf) = pm(nd);
            defmt::info!(
                "frame shares: pre-processing {=u32}.{=u32} % ({=u64} cycles), network + decoding {=u32}.{=u32} % ({=u64}; no network mark)",
                pre, prf, t.preprocess(), n, nf, nd
            );
        }
    }
}

/// Polls `ready` up to [`POLLS`] times; whether it became true.
fn wait(mut ready: impl FnMut() -> bool) -> bool {
    (0..POLLS).any(|_| ready())
}

impl Board {
    /// Takes the peripherals (once), sets the clocks (`FW_SYSCLK_MHZ`), enables the caches,
    /// the LED pin, the 64-bit cycle counter and the D2 SRAMs; measures the core clock.
    pub fn init() -> Board {
        let (Some(mut cp), Some(dp)) = (cortex_m::Peripherals::take(), pac::Peripherals::take())
        else {
            panic!("Board::init called twice");
        };
        cp.DCB.enable_trace();
        cp.DWT.enable_cycle_counter();
        cp.SYST.set_clock_source(SystClkSource::Core);
        cp.SYST.set_reload(0x00ff_ffff);
        cp.SYST.clear_current();
        cp.SYST.enable_interrupt();
        cp.SYST.enable_counter();

        let hse = set_clocks(&dp);
        cp.SCB.enable_icache();
        cp.SCB.enable_dcache(&mut cp.CPUID);
        let mut clocks = rcc_clocks(&dp, hse);
        let (measured_hz, reference) = measure_core_hz(&dp, hse);
        clocks.measured_hz = measured_hz;
        clocks.reference = reference;

        // SRAM1..3 (D2) hold the input frame (section .frame): their clocks are off at reset.
        dp.RCC.ahb2enr().modify(|_, w| {
            w.sram1en()
                .set_bit()
                .sram2en()
                .set_bit()
                .sram3en()
                .set_bit()
        });
        let _ = dp.RCC.ahb2enr().read();
        dp.RCC.ahb4enr().modify(|_, w| w.gpioben().set_bit());
        // Read back so the clock is on before the first GPIO access (RM0433 8.5.10).
        let _ = dp.RCC.ahb4enr().read();
        dp.GPIOB.moder().modify(|_, w| w.moder0().output());

        let uart = Uart::new(&dp.RCC, dp.GPIOD, dp.USART3, clocks.pclk1_hz);
        Board {
            led: Led { gpio: dp.GPIOB },
            uart,
            delay: CycleDelay { hz: clocks.core_hz },
            clocks,
        }
    }

    /// The DWT cycle count in 64 bits ([`cycles64`]).
    pub fn cycles64(&self) -> u64 {
        cycles64()
    }

    /// The core clock the cycle counts are converted at (from the RCC registers), in Hz.
    pub fn core_hz(&self) -> u32 {
        self.clocks.core_hz
    }

    /// Logs the clock configuration and its measurement.
    pub fn log_clocks(&self) {
        let c = &self.clocks;
        let src = ["HSI", "CSI", "HSE", "PLL1"];
        let pll_src = ["HSI", "CSI", "HSE", "none"];
        defmt::info!(
            "clocks (RCC registers): SYSCLK from {=str}, PLL1 input {=str} / M {=u32} x N {=u32} / P {=u32}; core {=u32} Hz, AXI/AHB {=u32} Hz, APB1 {=u32} Hz; PWR_D3CR.VOS {=u8} (3: VOS1) ODEN {=bool} (VOS0); flash {=u8} WS WRHIGHFREQ {=u8}; rev {=u16:#x}; HSE bypass {=bool}",
            src[usize::from(c.sws & 3)],
            pll_src[usize::from(c.pll_src & 3)],
            c.pll_mnp.0,
            c.pll_mnp.1,
            c.pll_mnp.2,
            c.core_hz,
            c.hclk_hz,
            c.pclk1_hz,
            c.vos.0,
            c.vos.1,
            c.flash_ws.0,
            c.flash_ws.1,
            c.rev_id,
            c.hse
        );
        defmt::info!(
            "clocks (measured): core {=u32} Hz, DWT cycles against LPTIM1 on the {=str} ({=u32} Hz nominal); configured {=u32} Hz (FW_SYSCLK_MHZ)",
            c.measured_hz,
            c.reference.0,
            c.reference.1,
            CONFIGURED_HZ
        );
        let off = c.measured_hz.abs_diff(c.core_hz);
        if u64::from(off) * 100 > u64::from(c.core_hz) {
            defmt::warn!(
                "clocks: the measured core clock is more than 1 % off the RCC's ({=u32} Hz)",
                off
            );
        }
    }
}

/// The RM0433 sequence for `CONFIGURED_HZ`; returns whether the HSE runs.
fn set_clocks(dp: &pac::Peripherals) -> bool {
    let (rcc, pwr, flash) = (&dp.RCC, &dp.PWR, &dp.FLASH);
    // 1. Supply: the LDO (the H743 has no SMPS). PWR_CR3 can be written once after a power-on
    //    reset; afterwards the write is ignored and the flag below is already set.
    pwr.cr3()
        .modify(|_, w| w.scuen().clear_bit().ldoen().set_bit().bypass().clear_bit());
    if !wait(|| pwr.csr1().read().actvosrdy().bit_is_set()) {
        defmt::warn!("clocks: PWR ACTVOSRDY not set (supply configuration)");
    }
    // 2. The HSE in bypass mode (HSEBYP is written while the HSE is off): PLL1's input and,
    //    at any clock, the reference the core clock is measured against.
    rcc.cr().modify(|_, w| w.hsebyp().set_bit());
    rcc.cr().modify(|_, w| w.hseon().set_bit());
    let hse = wait(|| rcc.cr().read().hserdy().bit_is_set());
    if !hse {
        rcc.cr().modify(|_, w| w.hseon().clear_bit());
        defmt::warn!("clocks: the HSE did not start (PLL1 would run from the HSI)");
    }
    if CONFIGURED_HZ == HSI_HZ {
        return hse; // stay on the HSI, as after reset (flash at its reset 7 wait states)
    }
    // 3. VOS1 (the reset scale is VOS3).
    // SAFETY: 0b11 is VOS1, a valid VOS value (RM0433 6.8.6).
    pwr.d3cr().write(|w| unsafe { w.vos().bits(0b11) });
    while pwr.d3cr().read().vosrdy().bit_is_clear() {}
    // 4. Above 400 MHz: VOS0 = VOS1 + SYSCFG_PWRCR.ODEN, revision V only.
    let rev = dp.DBGMCU.idc().read().rev_id().bits();
    let mut hz = CONFIGURED_HZ;
    if hz > 400_000_000 {
        if rev == REV_V {
            rcc.apb4enr().modify(|_, w| w.syscfgen().set_bit());
            let _ = rcc.apb4enr().read();
            dp.SYSCFG.pwrcr().modify(|_, w| w.oden().set_bit());
            while pwr.d3cr().read().vosrdy().bit_is_clear() {}
        } else {
            defmt::warn!(
                "clocks: revision {=u16:#x} has no VOS0: 400 MHz instead of {=u32} Hz",
                rev,
                hz
            );
            hz = 400_000_000;
        }
    }
    // 5. PLL1: reference 8 MHz (HSE / 1 or HSI / 8, input range 8..16 MHz), wide VCO
    //    8 MHz x N (N = 120: 960 MHz), P = 2: SYSCLK 4 x N MHz; Q = 4, R = 2.
    let divm: u8 = if hse { 1 } else { 8 };
    let divn = (hz / 4_000_000) as u16;
    rcc.pllckselr().modify(|_, w| {
        if hse {
            w.pllsrc().hse()
        } else {
            w.pllsrc().hsi()
        }
        .divm1()
        .set(divm)
    });
    rcc.pllcfgr().modify(|_, w| {
        w.pll1rge()
            .range8()
            .pll1vcosel()
            .wide_vco()
            .pll1fracen()
            .clear_bit()
            .divp1en()
            .set_bit()
    });
    rcc.pll1divr().write(|w| {
        // SAFETY: N - 1 in 23..=119 (96..=480 MHz, checked by build.rs; 99 for the 400 MHz
        // fallback), within DIVN1's 3..=511 (RM0433 8.7.13).
        unsafe { w.divn1().bits(divn - 1) }
            .divp1()
            .div2()
            .divq1()
            .set(3)
            .divr1()
            .set(1)
    });
    rcc.cr().modify(|_, w| w.pll1on().set_bit());
    while rcc.cr().read().pll1rdy().bit_is_clear() {}
    // 6. Flash: 4 wait states, WRHIGHFREQ 2 (RM0433 table 17: AXI 225..240 MHz at VOS0; more
    //    than enough for the lower clocks).
    // SAFETY: LATENCY 4 and WRHIGHFREQ 2 are valid values (RM0433 4.9.1).
    flash
        .acr()
        .modify(|_, w| unsafe { w.latency().bits(4).wrhighfreq().bits(2) });
    while flash.acr().read().latency().bits() != 4 {}
    // 7. Prescalers: D1CPRE 1 (core = SYSCLK), HPRE 2 (AXI/AHB 240 MHz), APB1..4 2 (120 MHz).
    rcc.d1cfgr()
        .modify(|_, w| w.d1cpre().div1().hpre().div2().d1ppre().div2());
    rcc.d2cfgr()
        .modify(|_, w| w.d2ppre1().div2().d2ppre2().div2());
    rcc.d3cfgr().modify(|_, w| w.d3ppre().div2());
    // 8. SYSCLK from PLL1.
    rcc.cfgr().modify(|_, w| w.sw().pll1());
    while !rcc.cfgr().read().sws().is_pll1() {}
    hse
}

/// The clocks as the RCC, PWR and FLASH registers say (not measured).
fn rcc_clocks(dp: &pac::Peripherals, hse: bool) -> Clocks {
    let rcc = &dp.RCC;
    let hsi = HSI_HZ >> ((rcc.cr().read().bits() >> 3) & 3);
    let sws = ((rcc.cfgr().read().bits() >> 3) & 7) as u8;
    let ck = rcc.pllckselr().read().bits();
    let (pll_src, divm) = ((ck & 3) as u8, (ck >> 4) & 0x3f);
    let div = rcc.pll1divr().read().bits();
    let (divn, divp) = ((div & 0x1ff) + 1, ((div >> 9) & 0x7f) + 1);
    let src_hz = match pll_src {
        0 => hsi,
        1 => 4_000_000,
        _ => HSE_HZ,
    };
    let pll_p = if divm == 0 {
        0
    } else {
        (u64::from(src_hz) * u64::from(divn) / u64::from(divm) / u64::from(divp)) as u32
    };
    let sysclk = match sws {
        0 => hsi,
        1 => 4_000_000,
        2 => HSE_HZ,
        _ => pll_p,
    };
    // 4-bit AHB-style prescalers: 0xxx = 1, 1000 = 2, ... 1011 = 16, 1100 = 64 .. 1111 = 512.
    let ahb = |v: u32| -> u32 {
        match v & 0xf {
            v if v < 8 => 1,
            v if v < 12 => 1 << (v - 7),
            v => 1 << (v - 6),
        }
    };
    // 3-bit APB prescalers: 0xx = 1, 100 = 2 .. 111 = 16.
    let apb = |v: u32| -> u32 {
        match v & 7 {
            v if v < 4 => 1,
            v => 1 << (v - 3),
        }
    };
    let d1 = rcc.d1cfgr().read().bits();
    let core_hz = sysclk / ahb(d1 >> 8);
    let hclk_hz = core_hz / ahb(d1);
    let pclk1_hz = hclk_hz / apb(rcc.d2cfgr().read().bits() >> 4);
    let acr = dp.FLASH.acr().read();
    Clocks {
        core_hz,
        hclk_hz,
        pclk1_hz,
        sws,
        pll_src,
        pll_mnp: (divm, divn, divp),
        vos: (
            dp.PWR.d3cr().read().vos().bits(),
            dp.SYSCFG.pwrcr().read().oden().bit_is_set(),
        ),
        flash_ws: (acr.latency().bits(), acr.wrhighfreq().bits()),
        rev_id: dp.DBGMCU.idc().read().rev_id().bits(),
        hse,
        measured_hz: 0,
        reference: ("", 0),
    }
}

/// The core clock measured as DWT cycles over LPTIM1 ticks of a clock that does not go
/// through PLL1: the HSE (through the peripheral clock `per_ck`, 40,000 ticks = 5 ms), else
/// the LSI (3,200 ticks, about 100 ms; coarse: the LSI is an RC oscillator).
fn measure_core_hz(dp: &pac::Peripherals, hse: bool) -> (u32, (&'static str, u32)) {
    let (rcc, lp) = (&dp.RCC, &dp.LPTIM1);
    let (name, ref_hz, ticks): (&'static str, u32, u16) = if hse {
        rcc.d1ccipr().modify(|_, w| w.ckpersel().hse());
        rcc.d2ccip2r().modify(|_, w| w.lptim1sel().per());
        ("HSE", HSE_HZ, 40_000)
    } else {
        rcc.csr().modify(|_, w| w.lsion().set_bit());
        if !wait(|| rcc.csr().read().lsirdy().bit_is_set()) {
            defmt::warn!("clocks: the LSI did not start: core clock not measured");
            return (0, ("none", 0));
        }
        rcc.d2ccip2r().modify(|_, w| w.lptim1sel().lsi());
        ("LSI", LSI_HZ, 3_200)
    };
    rcc.apb1lenr().modify(|_, w| w.lptim1en().set_bit());
    let _ = rcc.apb1lenr().read();
    lp.cfgr().reset();
    lp.cr().write(|w| w.enable().set_bit());
    lp.arr().write(|w| w.arr().set(0xffff));
    if !wait(|| lp.isr().read().arrok().bit_is_set()) {
        defmt::warn!("clocks: LPTIM1 did not take its ARR: core clock not measured");
        return (0, (name, ref_hz));
    }
    lp.cr().write(|w| w.enable().set_bit().cntstrt().set_bit());
    // LPTIM1's counter runs on its own clock: a read is good when two in a row agree.
    let cnt = || loop {
        let a = lp.cnt().read().cnt().bits();
        if lp.cnt().read().cnt().bits() == a {
            break a;
        }
    };
    // Start and stop right after a tick, so the polling latency cancels.
    let t0 = cnt();
    if !wait(|| cnt() != t0) {
        defmt::warn!("clocks: LPTIM1 does not count: core clock not measured");
        return (0, (name, ref_hz));
    }
    let (start, c0) = (cnt(), DWT::cycle_count());
    let mut n;
    loop {
        n = cnt().wrapping_sub(start);
        if n >= ticks {
            break;
        }
    }
    let c1 = DWT::cycle_count();
    lp.cr().write(|w| w.enable().clear_bit());
    rcc.apb1lenr().modify(|_, w| w.lptim1en().clear_bit());
    let cycles = u64::from(c1.wrapping_sub(c0));
    let hz = (cycles * u64::from(ref_hz) + u64::from(n) / 2) / u64::from(n);
    (hz as u32, (name, ref_hz))
}
