//! TFLite export: the blob's int8 model as a TFLite flatbuffer with the same numbers
//! ([`lower`]), and the small model type it is written from and read back into ([`model`]).

pub mod lower;
pub mod model;
