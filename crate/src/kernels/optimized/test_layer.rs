//! A random dense (transposed) convolution for the host kernels' unit tests (`host.rs`,
//! `x86.rs`): its buffers and the [`ConvParams`] over them.

use std::vec::Vec;

use crate::graph::{ConvSpec, Shape};
use crate::kernels::{ConvGeometry, ConvParams, OutputStage, WeightLayout};
use crate::quant::I32s;
use crate::rng::Rng;

/// One layer's input, OHWI weights and per-channel bias, multiplier and shift, drawn from
/// `rng` in that order.
pub(super) struct TestLayer {
    pub(super) geometry: ConvGeometry,
    pub(super) input: Vec<i8>,
    weights: Vec<i8>,
    bias: Vec<i32>,
    mult: Vec<i32>,
    shift: Vec<i32>,
    input_zero_point: i32,
    output_zero_point: i32,
}

impl TestLayer {
    /// Layer `spec` on an input of `shape`: random int8 values and weights, biases in
    /// `-bias_span..=bias_span`, Q31 multipliers in `2^30..2^30 + 2^29`, shifts -9 to -11.
    pub(super) fn new(
        spec: ConvSpec,
        shape: Shape,
        rng: &mut Rng,
        bias_span: u64,
        input_zero_point: i32,
        output_zero_point: i32,
    ) -> Self {
        let geometry = ConvGeometry::new(spec, shape).unwrap();
        let input = (0..geometry.input_len()).map(|_| rng.i8()).collect();
        let weights = (0..geometry.weight_len()).map(|_| rng.i8()).collect();
        let bias = (0..spec.out_c)
            .map(|_| (rng.next_u64() % (2 * bias_span + 1)) as i32 - bias_span as i32)
            .collect();
        let mult = (0..spec.out_c)
            .map(|_| (1 << 30) + (rng.next_u64() % (1 << 29)) as i32)
            .collect();
        let shift = (0..spec.out_c)
            .map(|_| -9 - (rng.next_u64() % 3) as i32)
            .collect();
        TestLayer {
            geometry,
            input,
            weights,
            bias,
            mult,
            shift,
            input_zero_point,
            output_zero_point,
        }
    }

    /// The layer's parameters (OHWI weights, no activation).
    pub(super) fn params(&self) -> ConvParams<'_> {
        let [bias, mult, shift] =
            [&self.bias, &self.mult, &self.shift].map(|v| bytemuck::cast_slice(v));
        ConvParams {
            geometry: self.geometry,
            weights: &self.weights,
            layout: WeightLayout::Ohwi,
            bias: I32s::new(bias).unwrap(),
            multiplier: I32s::new(mult).unwrap(),
            shift: I32s::new(shift).unwrap(),
            input_zero_point: self.input_zero_point,
            output: OutputStage {
                zero_point: self.output_zero_point,
                min: -128,
                max: 127,
            },
        }
    }
}
