//! The QEMU mps2-an500 board: no LED, no clock model (QEMU has no cycle model, so a delay
//! cannot mean anything and is not waited), defmt over semihosting, exit through semihosting.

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
