//! The old home of quantization and of the host engine, split by what each part does; the
//! names stay importable from here:
//!
//! - calibration: [`crate::calibrate`] ([`calibrate`], [`tensor_qparams`]);
//! - blob building: [`crate::blob_build`] ([`build_blob`], [`quantize_conv_weights`]);
//! - the execution schedules: [`crate::schedule`] ([`Schedule`], [`ScheduleCost`]);
//! - the int8 runtime on the host: [`crate::engine`] ([`Int8Engine`], [`Int8Frame`],
//!   [`quantize_input`], [`dequantize_hwc`]);
//! - SQNR: [`crate::sqnr`] ([`Sqnr`], [`measure_sqnr`]);
//! - tensor names in messages: [`crate::naming`] ([`tensor_name`]).
//!
//! The whole path from a state dict to a blob and its report is [`crate::pipeline`].

pub use crate::blob_build::{build_blob, quantize_conv_weights};
pub use crate::calibrate::{calibrate, tensor_qparams};
pub use crate::engine::{dequantize_hwc, quantize_input, Int8Engine, Int8Frame};
pub use crate::naming::tensor_name;
pub use crate::schedule::{Schedule, ScheduleCost};
pub use crate::sqnr::{measure_sqnr, Sqnr};
