//! Activation-range calibration: observe every stored tensor of the float reference over a
//! set of inputs ([`calibrate`], into an [`Observer`]) and turn the observed values into int8
//! (scale, zero point) pairs ([`tensor_qparams`], by a [`Method`]), the tensor parameters
//! [`crate::blob_build::build_blob`] writes.
//!
//! The observed tensors are exactly the ones the int8 runtime stores: convolution outputs
//! after folded BatchNorm and fused ReLU (never a pre-ReLU tensor), ECA outputs, sums and
//! the four heads.
//!
//! Methods:
//! - `minmax`: the full observed range.
//! - `percentile`: the `p`-th percentile of the upper tail and the `(100 - p)`-th of the
//!   lower tail, over a deterministic subsample of every tensor of every input.
//! - `mse`: the clipping range (a fraction of the min-max range, searched on a grid) that
//!   minimises the mean squared quantization error over the same subsample.
//!   (grid: 0.93^k of the min-max range, k = 0..=48).

use std::fmt;

use anyhow::{bail, Result};
use eca_grasp::float_ref::{FloatModel, Tensor};
use eca_grasp::graph::{Graph, Op, TensorId};
use eca_grasp::quant::QuantParams;

use crate::blob_build::ConvCodes;
use crate::naming::tensor_name;

/// How activation ranges are chosen.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Method {
    /// Full observed range.
    MinMax,
    /// Percentile of the tails (e.g. 99.99).
    Percentile(f64),
    /// Clipping range minimising the quantization MSE.
    Mse,
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Method::MinMax => write!(f, "minmax"),
            Method::Percentile(p) => write!(f, "percentile {p}"),
            Method::Mse => write!(f, "mse"),
        }
    }
}

/// The `quantize` command's default method (`--method mse`): on the published GR-ConvNet it
/// gives the highest SQNR in nearly every layer and int8 41/50 (percentile 99.99: 39/50).
pub const DEFAULT_METHOD: Method = Method::Mse;

/// Values kept per tensor per input for the percentile / MSE methods.
const SAMPLES_PER_INPUT: usize = 16_384;

/// Observed statistics of every tensor.
#[derive(Clone, Debug)]
pub struct Observer {
    min: Vec<f32>,
    max: Vec<f32>,
    samples: Vec<Vec<f32>>,
    inputs: usize,
    /// Weight codes chosen on the same calibration images (`--weight-rounding gptq`).
    codes: Option<ConvCodes>,
}

impl Observer {
    /// An observer for `tensors` tensors.
    pub fn new(tensors: usize) -> Self {
        Observer {
            min: vec![f32::INFINITY; tensors],
            max: vec![f32::NEG_INFINITY; tensors],
            samples: vec![Vec::new(); tensors],
            inputs: 0,
            codes: None,
        }
    }

    /// The observer with the convolutions' int8 codes chosen on the same calibration images
    /// (e.g. [`crate::gptq::codes`]), which the blobs built from it ([`crate::precision::blob_for`])
    /// use instead of the nearest codes.
    pub fn with_weight_codes(mut self, codes: ConvCodes) -> Self {
        self.codes = Some(codes);
        self
    }

    /// The weight codes of [`Observer::with_weight_codes`], if any.
    pub fn weight_codes(&self) -> Option<&ConvCodes> {
        self.codes.as_ref()
    }

    /// Records tensor `t` of one input.
    pub fn observe(&mut self, t: TensorId, data: &[f32]) {
        if t == 0 {
            self.inputs += 1;
        }
        let (mut lo, mut hi) = (self.min[t], self.max[t]);
        for &v in data {
            lo = lo.min(v);
            hi = hi.max(v);
        }
        self.min[t] = lo;
        self.max[t] = hi;
        // Deterministic strided subsample with a per-input phase, so the kept values cover
        // the whole map.
        let stride = (data.len() / SAMPLES_PER_INPUT).max(1);
        let phase = self.inputs % stride;
        self.samples[t].extend(data.iter().skip(phase).step_by(stride).copied());
    }

    /// Number of inputs seen.
    pub fn inputs(&self) -> usize {
        self.inputs
    }

    /// Observed (min, max) of tensor `t`.
    pub fn min_max(&self, t: TensorId) -> (f32, f32) {
        (self.min[t], self.max[t])
    }

    /// The int8 parameters of tensor `t` under `method`.
    pub fn qparams(&self, t: TensorId, method: Method) -> QuantParams {
        let (lo, hi) = self.range(t, method);
        QuantParams::from_range(lo, hi)
    }

    /// The real range chosen for tensor `t` by `method` (always containing 0).
    pub fn range(&self, t: TensorId, method: Method) -> (f32, f32) {
        let (lo, hi) = (self.min[t].min(0.0), self.max[t].max(0.0));
        match method {
            Method::MinMax => (lo, hi),
            Method::Percentile(p) => {
                let mut v = self.samples[t].clone();
                if v.is_empty() {
                    return (lo, hi);
                }
                v.sort_by(f32::total_cmp);
                let q = |frac: f64| v[((v.len() - 1) as f64 * frac).round() as usize];
                let plo = q(1.0 - p / 100.0).min(0.0);
                let phi = q(p / 100.0).max(0.0);
                (plo, phi)
            }
            Method::Mse => {
                let v = &self.samples[t];
                let mut best = (f64::INFINITY, lo, hi);
                // Geometric grid of clipping fractions from 1 down to about 0.03.
                for step in 0..=48 {
                    let frac = 0.93f32.powi(step);
                    let (a, b) = (lo * frac, hi * frac);
                    let q = QuantParams::from_range(a, b);
                    let err: f64 = v
                        .iter()
                        .map(|&x| {
                            let d = q.dequantize(q.quantize(x)) - x;
                            (d as f64) * (d as f64)
                        })
                        .sum();
                    if err < best.0 {
                        best = (err, a, b);
                    }
                }
                (best.1, best.2)
            }
        }
    }
}

/// Observes every tensor of the float model over `inputs`. A non-finite value in any tensor
/// (finite weights whose products overflow, say) is an error naming the tensor and the
/// input, never a silently unusable range.
pub fn calibrate<'a>(
    model: &FloatModel,
    inputs: impl IntoIterator<Item = &'a Tensor>,
) -> Result<Observer> {
    let graph = model.graph();
    let mut obs = Observer::new(graph.tensor_count());
    for (i, input) in inputs.into_iter().enumerate() {
        let mut bad: Option<(TensorId, f32)> = None;
        model.forward_with(input, |t, x| {
            if bad.is_none() {
                if let Some(&v) = x.data.iter().find(|v| !v.is_finite()) {
                    bad = Some((t, v));
                }
            }
            obs.observe(t, &x.data)
        })?;
        if let Some((t, v)) = bad {
            bail!(
                "tensor {}: the float reference gives a non-finite value ({v}) on calibration input {} (weights too large?)",
                tensor_name(graph, t),
                i + 1
            );
        }
    }
    if obs.inputs() == 0 {
        bail!("no calibration input");
    }
    Ok(obs)
}

/// The int8 parameters of every tensor.
///
/// A max-pooling or upsampling output takes its input's parameters (its values lie within its
/// input's range, and the int8 kernels need both equal: `BlobError::QuantMismatch`).
pub fn tensor_qparams(obs: &Observer, graph: &Graph, method: Method) -> Vec<QuantParams> {
    let mut qp: Vec<QuantParams> = (0..graph.tensor_count())
        .map(|t| obs.qparams(t, method))
        .collect();
    for (i, n) in graph.nodes().iter().enumerate() {
        if matches!(n.op, Op::MaxPool { .. } | Op::Upsample { .. }) {
            qp[i + 1] = qp[n.inputs[0]];
        }
    }
    qp
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentile_clips_outliers() {
        let mut o = Observer::new(1);
        let mut data: Vec<f32> = (0..100_000).map(|i| (i % 1000) as f32 / 1000.0).collect();
        data[5] = 100.0;
        o.observe(0, &data);
        assert_eq!(o.range(0, Method::MinMax), (0.0, 100.0));
        let (lo, hi) = o.range(0, Method::Percentile(99.9));
        assert_eq!(lo, 0.0);
        assert!(hi < 1.0 && hi > 0.99, "{hi}");
        let (_, hi) = o.range(0, Method::Mse);
        assert!(hi < 100.0, "{hi}");
    }
}
