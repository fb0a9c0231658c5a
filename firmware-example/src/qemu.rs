//! The QEMU mps2-an500 board: no LED, no clock model (QEMU has no cycle model, so a delay
//! cannot mean anything and is not waited), defmt over semihosting, exit through semihosting,
//! and the CMSDK APB UART0 ([`Uart0`]) for the grasp messages (`link.rs`).

use core::convert::Infallible;
use cortex_m_semihosting::debug;
use defmt_semihosting as _; // the global defmt logger
use embedded_hal::delay::DelayNs;
use embedded_hal::digital::{ErrorType, OutputPin};

/// The "busy" LED: QEMU's model has none, so this remembers the level and how often it
/// was switched on (logged at the end).
#[derive(Default)]
pub struct NoLed {
    /// Current level.
    pub high: bool,
    /// Rising edges so far.
    pub switched_on: u32,
}

impl ErrorType for NoLed {
    type Error = Infallible;
}

impl OutputPin for NoLed {
    fn set_low(&mut self) -> Result<(), Infallible> {
        self.high = false;
        Ok(())
    }
    fn set_high(&mut self) -> Result<(), Infallible> {
        self.switched_on += u32::from(!self.high);
        self.high = true;
        Ok(())
    }
}

/// A cycle-free delay: QEMU's SysTick follows the host's clock, so waiting on it would make
/// the instruction count depend on the machine; this only adds up what was asked for.
#[derive(Default)]
pub struct NoDelay {
    /// Nanoseconds requested so far.
    pub requested_ns: u64,
}

impl DelayNs for NoDelay {
    fn delay_ns(&mut self, ns: u32) {
        self.requested_ns += u64::from(ns);
    }
}

/// The CMSDK APB UART0 of the MPS2 boards (AN385, AN500, ...; QEMU's `serial0`, which
/// `-serial file:PATH` captures), transmit only, polled: [`embedded_io::Write`].
///
/// Registers (ARM DDI0479C, QEMU's `hw/char/cmsdk-apb-uart.c`): DATA at +0x0, STATE at
/// +0x4 (bit 0: TX buffer full), CTRL at +0x8 (bit 0: TX enable), BAUDDIV at +0x10 (at
/// least 16). QEMU writes each byte to the character backend at once and ignores the baud
/// rate; a byte written while TX is disabled is dropped.
#[cfg(not(fw_m55))]
pub struct Uart0 {
    _private: (),
}

#[cfg(not(fw_m55))]
impl Uart0 {
    const BASE: usize = 0x4000_4000;
    const DATA: *mut u32 = Self::BASE as *mut u32;
    const STATE: *mut u32 = (Self::BASE + 0x4) as *mut u32;
    const CTRL: *mut u32 = (Self::BASE + 0x8) as *mut u32;
    const BAUDDIV: *mut u32 = (Self::BASE + 0x10) as *mut u32;
    const STATE_TX_FULL: u32 = 1 << 0;
    const CTRL_TX_EN: u32 = 1 << 0;
    /// 115,200 baud from the FPGA images' 25 MHz peripheral clock.
    const DIVIDER: u32 = 25_000_000 / 115_200;

    /// Sets the baud divider and enables the transmitter. Call once (the board's UART0
    /// has no other user).
    pub fn new() -> Self {
        // SAFETY: UART0's BAUDDIV and CTRL registers, word-aligned MMIO on every MPS2 image;
        // only this driver touches UART0.
        unsafe {
            core::ptr::write_volatile(Self::BAUDDIV, Self::DIVIDER);
            core::ptr::write_volatile(Self::CTRL, Self::CTRL_TX_EN);
        }
        Uart0 { _private: () }
    }

    fn tx_full() -> bool {
        // SAFETY: UART0's STATE register, word-aligned MMIO; reading has no side effect.
        unsafe { core::ptr::read_volatile(Self::STATE) & Self::STATE_TX_FULL != 0 }
    }
}

#[cfg(not(fw_m55))]
impl embedded_io::ErrorType for Uart0 {
    type Error = Infallible;
}

#[cfg(not(fw_m55))]
impl embedded_io::Write for Uart0 {
    fn write(&mut self, buf: &[u8]) -> Result<usize, Infallible> {
        for &b in buf {
            while Self::tx_full() {}
            // SAFETY: UART0's DATA register, word-aligned MMIO; the TX buffer is not full.
            unsafe { core::ptr::write_volatile(Self::DATA, u32::from(b)) };
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> Result<(), Infallible> {
        while Self::tx_full() {}
        Ok(())
    }
}

/// Semihosting `SYS_EXIT_EXTENDED` (semihosting 2.0; QEMU implements it for A32/T32 too).
const SYS_EXIT_EXTENDED: usize = 0x20;
/// `ADP_Stopped_ApplicationExit`: a normal exit, whose subcode is the exit status.
const ADP_STOPPED_APPLICATION_EXIT: usize = 0x2_0026;

/// Ends the QEMU process with exit status `code` (0 = success).
pub fn exit(code: i32) -> ! {
    let block = [ADP_STOPPED_APPLICATION_EXIT, code as u32 as usize];
    // SAFETY: a semihosting call with a valid, live two-word parameter block; QEMU runs
    // with `-semihosting-config enable=on`, so the BKPT is serviced by the host.
    unsafe { cortex_m_semihosting::syscall(SYS_EXIT_EXTENDED, &block) };
    // A host without the extension returns: fall back to the plain exit (status 0 or 1).
    debug::exit(if code == 0 {
        debug::EXIT_SUCCESS
    } else {
        debug::EXIT_FAILURE
    });
    // Only reached when semihosting is off (then QEMU would run on): stop here.
    loop {
        cortex_m::asm::wfi();
    }
}

#[panic_handler]
fn panic(info: &core::panic::PanicInfo) -> ! {
    defmt::error!("panic: {}", defmt::Display2Format(info));
    exit(101)
}

#[cortex_m_rt::exception]
unsafe fn HardFault(frame: &cortex_m_rt::ExceptionFrame) -> ! {
    defmt::error!("hard fault at pc {=u32:#010x}", frame.pc());
    exit(102)
}
