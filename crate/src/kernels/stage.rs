//! The output stage every kernel ends in ([`OutputStage`]): one definition of requantization
//! and clamping for the reference and every optimized kernel.

use super::error::{check_zero_point, Buffer, KernelError};
use crate::quant::{PreparedRescale, Rescale};

/// The output stage shared by every kernel: add the output zero point to the rescaled
/// accumulator and clamp (the fused activation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct OutputStage {
    /// Output zero point.
    pub zero_point: i32,
    /// Lower clamp (`-128`, or the zero point for a fused ReLU).
    pub min: i32,
    /// Upper clamp (`127`).
    pub max: i32,
}

impl OutputStage {
    /// No activation: clamp to the int8 range.
    pub const fn none(zero_point: i32) -> Self {
        OutputStage {
            zero_point,
            min: -128,
            max: 127,
        }
    }

    /// Fused ReLU: clamp below at the zero point (`max(zero_point, -128)`).
    pub const fn relu(zero_point: i32) -> Self {
        OutputStage {
            zero_point,
            min: if zero_point > -128 { zero_point } else { -128 },
            max: 127,
        }
    }

    /// [`OutputStage::relu`] when `relu`, else [`OutputStage::none`].
    pub const fn with_relu(zero_point: i32, relu: bool) -> Self {
        if relu {
            Self::relu(zero_point)
        } else {
            Self::none(zero_point)
        }
    }

    /// Checks the zero point and the clamp range.
    pub const fn validate(&self) -> Result<(), KernelError> {
        if let Err(e) = check_zero_point(Buffer::Output, self.zero_point) {
            return Err(e);
        }
        if self.min < -128 || self.max > 127 || self.min > self.max {
            return Err(KernelError::Clamp {
                min: self.min,
                max: self.max,
            });
        }
        Ok(())
    }

    /// [`OutputStage::requantize`] with the rescale prepared ([`PreparedRescale`]): the same
    /// value, for the inner loops of the optimized kernels.
    #[inline(always)]
    pub const fn requantize_prepared(&self, acc: i32, r: &PreparedRescale) -> i8 {
        let v = self.zero_point.saturating_add(r.apply(acc));
        let v = if v < self.min {
            self.min
        } else if v > self.max {
            self.max
        } else {
            v
        };
        v as i8
    }

    /// `clamp(zero_point + r(acc), min, max)`: the one requantization every kernel ends in.
    #[inline(always)]
    pub const fn requantize(&self, acc: i32, r: Rescale) -> i8 {
        let v = self.zero_point.saturating_add(r.apply(acc));
        let v = if v < self.min {
            self.min
        } else if v > self.max {
            self.max
        } else {
            v
        };
        v as i8
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_stage() {
        let r = Rescale::new(1 << 30, 0); // 0.5
        assert_eq!(OutputStage::none(3).requantize(-20, r), -7);
        assert_eq!(OutputStage::relu(3).requantize(-20, r), 3);
        assert_eq!(OutputStage::relu(-128).min, -128);
        assert_eq!(OutputStage::none(0).requantize(1000, r), 127);
        assert_eq!(OutputStage::none(0).requantize(i32::MIN, r), -128);
        assert_eq!(
            OutputStage::none(100).requantize(1000, Rescale::new(i32::MAX, 10)),
            127
        );
        // the left shift wraps like TFLite's compiled `x * (1 << shift)`; no panic
        assert_eq!(
            OutputStage::none(0).requantize(i32::MAX, Rescale::new(1 << 30, 1)),
            -1
        );
        assert!(OutputStage::none(128).validate().is_err());
        assert!(OutputStage {
            zero_point: 0,
            min: 5,
            max: 4
        }
        .validate()
        .is_err());
    }
}
