//! Cycle counting in 64 bits from a 32-bit hardware counter.
//!
//! A Cortex-M's DWT cycle counter (`CYCCNT`) is 32 bits wide: at 480 MHz it wraps every
//! 8.9 s, and one frame of the full network takes longer than that. [`CycleCounter64`]
//! extends it: feed it every reading of the 32-bit counter (from the code that wants the time
//! *and* from a periodic interrupt, so that two consecutive readings are never a whole wrap
//! apart) and it counts the wraps. The type holds no hardware: it is plain arithmetic on the
//! readings, so the host tests cover it, and the firmware owns the register and the
//! interrupt (and a critical section around [`CycleCounter64::update`] when both an
//! interrupt and the main code feed it).
//!
//! ```
//! use eca_grasp::timing::CycleCounter64;
//! let mut c = CycleCounter64::new(0xffff_fff0);
//! assert_eq!(c.update(0xffff_fff8), 0xffff_fff8);
//! assert_eq!(c.update(0x0000_0010), 0x1_0000_0010); // wrapped once
//! ```

/// A 64-bit count extended from the readings of a free-running 32-bit up-counter.
///
/// Correct as long as consecutive readings are less than 2^32 counts apart (one wrap): a
/// reading smaller than the previous one is taken as exactly one wrap. A reading equal to
/// the previous one is no wrap (no time, or less than one count, passed).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct CycleCounter64 {
    /// Wraps seen so far (the upper 32 bits of the count).
    wraps: u32,
    /// The last reading (the lower 32 bits of the count).
    last: u32,
}

impl CycleCounter64 {
    /// A counter whose 64-bit count starts at `first`, the counter's current reading.
    pub const fn new(first: u32) -> Self {
        Self {
            wraps: 0,
            last: first,
        }
    }

    /// Takes a new reading of the 32-bit counter and returns the 64-bit count at it.
    pub fn update(&mut self, reading: u32) -> u64 {
        if reading < self.last {
            self.wraps = self.wraps.wrapping_add(1);
        }
        self.last = reading;
        self.count()
    }

    /// The 64-bit count at the last reading.
    pub const fn count(&self) -> u64 {
        ((self.wraps as u64) << 32) | self.last as u64
    }
}

/// `cycles` at a clock of `hz` in microseconds, rounded down (exact in 128-bit arithmetic,
/// saturating at `u64::MAX`; 0 for a clock of 0 Hz).
pub const fn cycles_to_micros(cycles: u64, hz: u32) -> u64 {
    if hz == 0 {
        return 0;
    }
    let us = (cycles as u128 * 1_000_000) / hz as u128;
    if us > u64::MAX as u128 {
        u64::MAX
    } else {
        us as u64
    }
}

/// The share of `part` in `total` in tenths of a percent (per mille), rounded to nearest;
/// 0 when `total` is 0.
pub const fn per_mille(part: u64, total: u64) -> u32 {
    if total == 0 {
        return 0;
    }
    ((part as u128 * 1000 + total as u128 / 2) / total as u128) as u32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counter_extends_across_one_wrap() {
        let mut c = CycleCounter64::new(0xffff_ff00);
        assert_eq!(c.count(), 0xffff_ff00);
        assert_eq!(c.update(0xffff_ffff), 0xffff_ffff);
        assert_eq!(c.update(0), 0x1_0000_0000);
        assert_eq!(c.update(5), 0x1_0000_0005);
    }

    #[test]
    fn counter_extends_across_several_wraps() {
        // Readings 3/4 of a wrap apart: every second one wraps.
        let step = 3u64 << 30;
        let start = 0x1234_5678u64;
        let mut c = CycleCounter64::new(start as u32);
        for i in 1..=40u64 {
            let now = start + i * step;
            assert_eq!(c.update(now as u32), now, "reading {i}");
        }
        assert!(c.count() >> 32 >= 29, "{:#x}", c.count());
    }

    #[test]
    fn equal_reading_is_no_wrap() {
        let mut c = CycleCounter64::new(7);
        assert_eq!(c.update(7), 7);
        assert_eq!(c.update(7), 7);
        assert_eq!(c.update(u32::MAX), u64::from(u32::MAX));
        assert_eq!(c.update(u32::MAX), u64::from(u32::MAX));
        assert_eq!(c.update(0), 1 << 32);
        assert_eq!(c.update(0), 1 << 32);
    }

    #[test]
    fn micros_and_per_mille() {
        // 480 MHz: 4.8e9 cycles are 10 s; beyond u64 * 1e6 without the 128-bit product.
        assert_eq!(cycles_to_micros(4_800_000_000, 480_000_000), 10_000_000);
        assert_eq!(cycles_to_micros(u64::MAX, 1), u64::MAX);
        assert_eq!(cycles_to_micros(u64::MAX, 1_000_000), u64::MAX);
        assert_eq!(cycles_to_micros(1, 0), 0);
        assert_eq!(per_mille(1, 3), 333);
        assert_eq!(per_mille(2, 3), 667);
        assert_eq!(per_mille(5, 0), 0);
        assert_eq!(per_mille(u64::MAX, u64::MAX), 1000);
    }
}
