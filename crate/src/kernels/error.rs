//! Why a kernel refused its arguments ([`KernelError`], naming the [`Buffer`] or the
//! [`RescaleOf`] at fault), and the checks every kernel shares to say so.

use core::fmt;

use super::{Resample, ECA_MAX_K};
use crate::graph::{ConvSpec, Shape};
use crate::quant::{zero_point_is_valid, Rescale};

/// Which buffer a [`KernelError`] is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum Buffer {
    /// The (first) input activation.
    Input,
    /// The second input of an addition.
    InputB,
    /// The output activation.
    Output,
    /// Convolution or ECA weights.
    Weights,
    /// Per-channel bias.
    Bias,
    /// Per-channel multiplier.
    Multiplier,
    /// Per-channel shift.
    Shift,
    /// ECA gate table.
    Table,
}

impl fmt::Display for Buffer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Buffer::Input => "input",
            Buffer::InputB => "second input",
            Buffer::Output => "output",
            Buffer::Weights => "weights",
            Buffer::Bias => "bias",
            Buffer::Multiplier => "multiplier",
            Buffer::Shift => "shift",
            Buffer::Table => "table",
        })
    }
}

/// Which requantization step a [`KernelError::Shift`] or [`KernelError::Multiplier`] is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum RescaleOf {
    /// Output channel `c` of a (transposed) convolution.
    Channel(usize),
    /// The addition's rescale of its first input ([`AddParams::a`](super::AddParams::a)).
    AddInputA,
    /// The addition's rescale of its second input ([`AddParams::b`](super::AddParams::b)).
    AddInputB,
    /// The addition's output rescale ([`AddParams::rescale`](super::AddParams::rescale)).
    AddOutput,
    /// ECA's Conv1d-to-table-index rescale ([`EcaScalars::index`](super::EcaScalars::index)).
    EcaIndex,
    /// ECA's output rescale ([`EcaScalars::output`](super::EcaScalars::output)).
    EcaOutput,
}

impl fmt::Display for RescaleOf {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RescaleOf::Channel(c) => write!(f, "output channel {c} rescale"),
            RescaleOf::AddInputA => f.write_str("addition's first-input rescale"),
            RescaleOf::AddInputB => f.write_str("addition's second-input rescale"),
            RescaleOf::AddOutput => f.write_str("addition's output rescale"),
            RescaleOf::EcaIndex => f.write_str("ECA table-index rescale"),
            RescaleOf::EcaOutput => f.write_str("ECA output rescale"),
        }
    }
}

/// Why a kernel refused its arguments (nothing was written).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum KernelError {
    /// A buffer has the wrong number of elements.
    Length {
        /// Which buffer.
        buffer: Buffer,
        /// Elements given.
        found: usize,
        /// Elements expected.
        expected: usize,
    },
    /// The input shape does not fit the convolution (channel count, empty output, zero kernel
    /// or stride, or sizes that overflow `usize`).
    Geometry {
        /// The convolution.
        spec: ConvSpec,
        /// The input shape given.
        input: Shape,
    },
    /// The input shape does not fit the max-pooling or upsampling (zero window or factor,
    /// empty output, sizes that overflow `usize`), or the output shape is not the one it
    /// derives.
    ResampleGeometry {
        /// The operation.
        op: Resample,
        /// The input shape given.
        input: Shape,
    },
    /// A plain convolution was given to the transposed kernel or the other way round.
    Transposed {
        /// What the spec says.
        found: bool,
        /// What the kernel computes.
        expected: bool,
    },
    /// A rescale's shift outside [`SHIFT_MIN`](crate::quant::SHIFT_MIN)`..=`[`SHIFT_MAX`](crate::quant::SHIFT_MAX).
    Shift {
        /// Which rescale.
        of: RescaleOf,
        /// The shift.
        found: i32,
    },
    /// A rescale's Q31 multiplier that is neither 0 nor in `[2^30, 2^31)`
    /// ([`MULTIPLIER_MIN`](crate::quant::MULTIPLIER_MIN)).
    Multiplier {
        /// Which rescale.
        of: RescaleOf,
        /// The multiplier.
        found: i32,
    },
    /// A zero point outside `-128..=127`.
    ZeroPoint {
        /// Whose zero point: [`Buffer::Input`], [`Buffer::InputB`] or [`Buffer::Output`].
        of: Buffer,
        /// The zero point.
        found: i32,
    },
    /// An activation clamp that is not a sub-range of `-128..=127`.
    Clamp {
        /// Lower bound.
        min: i32,
        /// Upper bound.
        max: i32,
    },
    /// The addition's input left shift is outside `0..=20`.
    LeftShift {
        /// The shift.
        found: i32,
    },
    /// More channels than the kernel's stack buffers hold.
    TooManyChannels {
        /// Channels given.
        found: usize,
        /// Most supported.
        max: usize,
    },
    /// More pixels than int32 channel sums can hold.
    TooManyPixels {
        /// Pixels given.
        found: usize,
        /// Most supported.
        max: usize,
    },
    /// ECA's Conv1d kernel must have odd length in `1..=`[`ECA_MAX_K`].
    EcaKernel {
        /// Length given.
        found: usize,
    },
    /// An output row past the tensor's last.
    Row {
        /// Row asked for.
        row: usize,
        /// Rows the output has.
        rows: usize,
    },
    /// The weights are ordered in a layout this backend's kernels do not read (a blob packed
    /// for another target; `quantize` writes the portable OHWI layout unless told to pack),
    /// or in one the convolution may not have (`backend` "any": columns on a transposed or
    /// dilated convolution).
    WeightLayout {
        /// The weights' layout.
        layout: super::WeightLayout,
        /// The backend that refused it.
        backend: &'static str,
    },
    /// A convolution's bias is stored for the other input precision (int32 for int8
    /// inputs, int64 for int16 ones).
    BiasWidth {
        /// The input's precision.
        input: super::Precision,
        /// The precision the bias is for.
        found: super::Precision,
    },
    /// A 16x8 convolution channel whose accumulator can reach `2^47` (`|bias| + X * sum |w|`,
    /// `X` the largest `|x - zp|`: 32768 for an int16 input, 255 for an int8 one), beyond
    /// TFLite's 64-bit requantization.
    Accumulator {
        /// The output channel.
        channel: usize,
    },
    /// A tensor of the wrong precision for the operation (an ECA, pooling or upsampling
    /// changes no precision; an in-place output has its input's).
    Precision {
        /// Which tensor.
        of: Buffer,
        /// Its precision.
        found: super::Precision,
        /// The one the operation needs.
        expected: super::Precision,
    },
    /// An int16 tensor where the kernels run int8 only: a build without feature `int16` (a
    /// board build that links no int16 kernel), or the streamed schedule's rows (the int16
    /// kernels run whole tensors).
    Int16Unsupported {
        /// The backend.
        backend: &'static str,
    },
    /// A ring of input rows holds fewer rows than one output row reads.
    RingTooShort {
        /// Rows the ring holds.
        slots: usize,
        /// Rows one output row reads.
        need: usize,
    },
}

impl fmt::Display for KernelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            KernelError::Length {
                buffer,
                found,
                expected,
            } => write!(f, "{buffer} has {found} elements, expected {expected}"),
            KernelError::Geometry { spec, input } => write!(
                f,
                "input {input} does not fit a {}convolution {} -> {} k{} s{} p{} op{} d{}",
                if spec.transposed { "transposed " } else { "" },
                spec.in_c,
                spec.out_c,
                spec.k,
                spec.stride,
                spec.pad,
                spec.out_pad,
                spec.dilation
            ),
            KernelError::ResampleGeometry { op, input } => {
                write!(f, "input {input} does not fit a {op}")
            }
            KernelError::Transposed { found, expected } => write!(
                f,
                "spec says transposed = {found}, kernel computes transposed = {expected}"
            ),
            KernelError::Shift { of, found } => write!(
                f,
                "shift {found} of the {of} is outside {}..={}",
                crate::quant::SHIFT_MIN,
                crate::quant::SHIFT_MAX
            ),
            KernelError::Multiplier { of, found } => write!(
                f,
                "multiplier {found} of the {of} is neither 0 nor in [2^30, 2^31)"
            ),
            KernelError::ZeroPoint { of, found } => write!(
                f,
                "{of} zero point {found} is outside -128..=127 (int8) or not 0 (int16)"
            ),
            KernelError::Clamp { min, max } => write!(
                f,
                "clamp {min}..={max} is not a sub-range of the output's range (int8 \
                 -128..=127, int16 -32768..=32767)"
            ),
            KernelError::LeftShift { found } => write!(
                f,
                "addition left shift {found} is outside 0..=20 (0..=15 with an int16 input)"
            ),
            KernelError::BiasWidth { input, found } => write!(
                f,
                "the bias is stored for an {found} input, the input is {input}"
            ),
            KernelError::Accumulator { channel } => write!(
                f,
                "output channel {channel}'s 16x8 accumulator can reach 2^47 (|bias| + \
                 max |x - zp| * sum |w|), beyond the 64-bit requantization"
            ),
            KernelError::Precision {
                of,
                found,
                expected,
            } => write!(f, "the {of} is {found}, the operation needs {expected}"),
            KernelError::Int16Unsupported { backend } => write!(
                f,
                "the model has int16 activations, which the {backend} kernels do not run \
                 (the int16 kernels need feature int16 and run the tensor schedule)"
            ),
            KernelError::TooManyChannels { found, max } => {
                write!(f, "{found} channels, at most {max} supported")
            }
            KernelError::TooManyPixels { found, max } => {
                write!(f, "{found} pixels, at most {max} supported")
            }
            KernelError::EcaKernel { found } => {
                write!(f, "ECA kernel length {found} is not odd in 1..={ECA_MAX_K}")
            }
            KernelError::Row { row, rows } => {
                write!(f, "output row {row} of a tensor of {rows} rows")
            }
            KernelError::WeightLayout { layout, backend } if *backend == "any" => write!(
                f,
                "weights in the {layout} layout, which only an undilated convolution or a \
                 stride-1 transposed one may have"
            ),
            KernelError::WeightLayout { layout, backend } => write!(
                f,
                "weights packed in the {layout} layout, which the {backend} kernels do not \
                 read (a blob packed for another target: re-quantize without --pack, or \
                 unpack it on the host)"
            ),
            KernelError::RingTooShort { slots, need } => write!(
                f,
                "a ring of {slots} input rows, one output row reads {need}"
            ),
        }
    }
}

impl core::error::Error for KernelError {}

/// The zero-point rule ([`zero_point_is_valid`]) as a kernel error about buffer `of`.
pub(crate) const fn check_zero_point(of: Buffer, zp: i32) -> Result<(), KernelError> {
    if zero_point_is_valid(zp) {
        Ok(())
    } else {
        Err(KernelError::ZeroPoint { of, found: zp })
    }
}

/// The rescale rule ([`Rescale::is_valid`]) as a kernel error about rescale `of`.
pub(crate) const fn check_rescale(of: RescaleOf, r: Rescale) -> Result<(), KernelError> {
    if !r.shift_is_valid() {
        Err(KernelError::Shift { of, found: r.shift })
    } else if !r.multiplier_is_valid() {
        Err(KernelError::Multiplier {
            of,
            found: r.multiplier,
        })
    } else {
        Ok(())
    }
}

pub(crate) const fn check_len(
    buffer: Buffer,
    found: usize,
    expected: usize,
) -> Result<(), KernelError> {
    if found == expected {
        Ok(())
    } else {
        Err(KernelError::Length {
            buffer,
            found,
            expected,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::{AddParams, EcaParams, EcaScalars, ECA_TABLE_LEN};
    use crate::quant::{QuantParams, U16s};

    #[test]
    fn validators_name_the_parameter() {
        let ok = EcaScalars {
            input_zero_point: -3,
            output_zero_point: 4,
            index: Rescale::new(1 << 30, -5),
            output: Rescale::new(i32::MAX, 30),
        };
        assert_eq!(ok.validate(), Ok(()));
        let bad = [
            (
                EcaScalars {
                    input_zero_point: 200,
                    ..ok
                },
                KernelError::ZeroPoint {
                    of: Buffer::Input,
                    found: 200,
                },
            ),
            (
                EcaScalars {
                    output_zero_point: -129,
                    ..ok
                },
                KernelError::ZeroPoint {
                    of: Buffer::Output,
                    found: -129,
                },
            ),
            (
                EcaScalars {
                    index: Rescale::new(1 << 30, 31),
                    ..ok
                },
                KernelError::Shift {
                    of: RescaleOf::EcaIndex,
                    found: 31,
                },
            ),
            (
                EcaScalars {
                    output: Rescale::new(-1_042_808_844, 0),
                    ..ok
                },
                KernelError::Multiplier {
                    of: RescaleOf::EcaOutput,
                    found: -1_042_808_844,
                },
            ),
        ];
        let table = [0u8; 2 * ECA_TABLE_LEN];
        for (scalars, want) in bad {
            assert_eq!(scalars.validate(), Err(want));
            let p = EcaParams {
                scalars,
                weights: &[1, 2, 3],
                table: U16s::new(&table).unwrap(),
            };
            // both the whole-tensor and the streamed entry points refuse it
            assert_eq!(p.validate(Shape::new(2, 1, 1), 2, 2), Err(want));
            assert_eq!(p.sums_to_gates(&mut [0, 0], 1), Err(want));
        }
        let a = AddParams::from_quant(
            QuantParams::new(0.02, -3),
            QuantParams::new(0.05, 10),
            QuantParams::new(0.06, 1),
        );
        assert_eq!(AddParams::from_words(a.to_words(), [-3, 10, 1]), a);
        for (words, want) in [
            (
                [21, 1 << 30, 0, 1 << 30, 0, 1 << 30, 0],
                KernelError::LeftShift { found: 21 },
            ),
            (
                [20, 1 << 30, 31, 1 << 30, 0, 1 << 30, 0],
                KernelError::Shift {
                    of: RescaleOf::AddInputA,
                    found: 31,
                },
            ),
            (
                [20, 1 << 30, 0, 5, 0, 1 << 30, 0],
                KernelError::Multiplier {
                    of: RescaleOf::AddInputB,
                    found: 5,
                },
            ),
            (
                [20, 1 << 30, 0, 1 << 30, 0, 1 << 30, -32],
                KernelError::Shift {
                    of: RescaleOf::AddOutput,
                    found: -32,
                },
            ),
        ] {
            assert_eq!(
                AddParams::from_words(words, [0, 0, 0]).validate(),
                Err(want)
            );
        }
    }
}
