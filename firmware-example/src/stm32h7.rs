//! An STM32H743 board (NUCLEO-H743ZI2 pin-out): the busy LED is LD1 (green) on PB0, the
//! delay is the SysTick, the cycle counter is the DWT's, defmt goes out over RTT to probe-rs,
//! and a panic is reported by panic-probe. The core runs at its reset clock (HSI, 64 MHz);
//! caches on.

use core::convert::Infallible;
use cortex_m::delay::Delay;
use defmt_rtt as _; // the global defmt logger
use embedded_hal::digital::{ErrorType, OutputPin};
use panic_probe as _;
use stm32h7::stm32h743v as pac;

/// Core clock after reset (HSI).
pub const CORE_HZ: u32 = 64_000_000;

/// PB0 as a push-pull output.
pub struct Led {
    gpio: pac::GPIOB,
}

impl ErrorType for Led {
    type Error = Infallible;
}

impl OutputPin for Led {
    fn set_low(&mut self) -> Result<(), Infallible> {
        self.gpio.bsrr().write(|w| w.br0().set_bit());
        Ok(())
    }
    fn set_high(&mut self) -> Result<(), Infallible> {
        self.gpio.bsrr().write(|w| w.bs0().set_bit());
        Ok(())
    }
}

/// What the application needs from the board.
pub struct Board {
    /// The busy LED.
    pub led: Led,
    /// A SysTick delay (`embedded_hal::delay::DelayNs`).
    pub delay: Delay,
    dwt: cortex_m::peripheral::DWT,
}

impl Board {
    /// Takes the peripherals (once), enables the caches, the LED pin and the cycle counter.
    pub fn init() -> Board {
        let (Some(mut cp), Some(dp)) = (cortex_m::Peripherals::take(), pac::Peripherals::take())
        else {
            panic!("Board::init called twice");
        };
        cp.SCB.enable_icache();
        cp.SCB.enable_dcache(&mut cp.CPUID);
        cp.DCB.enable_trace();
        cp.DWT.enable_cycle_counter();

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

        Board {
            led: Led { gpio: dp.GPIOB },
            delay: Delay::new(cp.SYST, CORE_HZ),
            dwt: cp.DWT,
        }
    }

    /// The free-running core cycle counter.
    pub fn cycles(&self) -> u32 {
        self.dwt.cyccnt.read()
    }
}
