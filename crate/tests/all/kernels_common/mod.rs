//! Problem types shared by the kernel tests and benches: owned buffers plus the borrowed
//! kernel parameters built from them.
#![allow(dead_code)]

use eca_grasp::graph::{Arch, ConvSpec, Graph, NetSpec, Op, Shape};
use eca_grasp::kernels::{ConvGeometry, ConvParams, OutputStage};
use eca_grasp::quant::{i32_le_bytes, I32s, QuantParams, Rescale};

/// The workspace's one deterministic generator, so a proptest case is its seed.
pub use eca_grasp::rng::Rng;

/// `n` random int8 values at a time.
pub trait I8s {
    /// `n` random int8 values.
    fn i8s(&mut self, n: usize) -> Vec<i8>;
}

impl I8s for Rng {
    fn i8s(&mut self, n: usize) -> Vec<i8> {
        (0..n).map(|_| self.i8()).collect()
    }
}

/// A convolution geometry of a graph: `(transposed, k, stride, pad, out_pad, dilation)`.
pub type GraphGeometry = (bool, usize, usize, usize, usize, usize);

/// Every distinct convolution geometry of the graphs of `archs`, read from the one graph
/// description (each graph built at the first of a few resolutions it accepts).
pub fn graph_geometries_of(archs: &[Arch]) -> Vec<GraphGeometry> {
    let mut out = Vec::new();
    for &arch in archs {
        let g = [224, 300, 24, 16]
            .into_iter()
            .find_map(|hw| Graph::new(NetSpec::new(arch, 4, 16, hw, hw)).ok())
            .unwrap_or_else(|| panic!("no test resolution builds {arch:?}"));
        for n in g.nodes() {
            if let Op::Conv { spec, .. } = n.op {
                let key = (
                    spec.transposed,
                    spec.k,
                    spec.stride,
                    spec.pad,
                    spec.out_pad,
                    spec.dilation,
                );
                if !out.contains(&key) {
                    out.push(key);
                }
            }
        }
    }
    out
}

/// Every distinct convolution geometry of every supported graph ([`Arch::ALL`]), dilated ones
/// (GG-CNN2) included.
pub fn graph_geometries() -> Vec<GraphGeometry> {
    graph_geometries_of(&Arch::ALL)
}

/// An owned int8 convolution problem.
#[derive(Clone, Debug)]
pub struct ConvProblem {
    pub geometry: ConvGeometry,
    pub input: Vec<i8>,
    pub weights: Vec<i8>,
    pub bias: Vec<u8>,
    pub multiplier: Vec<u8>,
    pub shift: Vec<u8>,
    pub input_zero_point: i32,
    pub output: OutputStage,
}

impl ConvProblem {
    /// Random data and parameters for `spec` on `input`. The shifts scatter by `spread`
    /// around the one that maps a typical accumulator (uniform int8 data: each product has a
    /// standard deviation near 128^2 / 3, and there are `k^2 in_c / stride^2` of them on
    /// average) to about +-64, so most outputs are neither 0 nor clamped.
    pub fn random(
        spec: ConvSpec,
        input: Shape,
        rng: &mut Rng,
        spread: i64,
        relu: bool,
    ) -> Option<Self> {
        let geometry = ConvGeometry::new(spec, input).ok()?;
        let oc = spec.out_c;
        let stride2 = if spec.transposed {
            spec.stride * spec.stride
        } else {
            1
        };
        let taps = (spec.k * spec.k * spec.in_c) as f64 / stride2 as f64;
        let centre = (64.0 / (5461.0 * taps.sqrt())).log2().round() as i64;
        let shifts = (centre - spread, (centre + spread).min(30));
        let bias: Vec<i32> = (0..oc).map(|_| rng.range(-40_000, 40_000) as i32).collect();
        let mult: Vec<i32> = (0..oc)
            .map(|_| rng.range(1 << 30, i32::MAX as i64) as i32)
            .collect();
        let shift: Vec<i32> = (0..oc)
            .map(|_| rng.range(shifts.0, shifts.1) as i32)
            .collect();
        let out_zp = rng.range(-128, 127) as i32;
        Some(ConvProblem {
            geometry,
            input: rng.i8s(geometry.input_len()),
            weights: rng.i8s(geometry.weight_len()),
            bias: i32_le_bytes(&bias),
            multiplier: i32_le_bytes(&mult),
            shift: i32_le_bytes(&shift),
            input_zero_point: rng.range(-128, 127) as i32,
            output: OutputStage::with_relu(out_zp, relu),
        })
    }

    /// Parameters from float scales (what the quantizer would produce): per-channel weight
    /// scales `w_scale`, bias quantized with `in.scale * w_scale[c]`.
    #[allow(clippy::too_many_arguments)]
    pub fn with_scales(
        geometry: ConvGeometry,
        input: Vec<i8>,
        weights: Vec<i8>,
        bias: &[i32],
        in_q: QuantParams,
        w_scale: &[f32],
        out_q: QuantParams,
        relu: bool,
    ) -> Self {
        let (mult, shift): (Vec<i32>, Vec<i32>) = w_scale
            .iter()
            .map(|&ws| {
                let r = Rescale::from_real(
                    f64::from(in_q.scale) * f64::from(ws) / f64::from(out_q.scale),
                );
                (r.multiplier, r.shift)
            })
            .unzip();
        ConvProblem {
            geometry,
            input,
            weights,
            bias: i32_le_bytes(bias),
            multiplier: i32_le_bytes(&mult),
            shift: i32_le_bytes(&shift),
            input_zero_point: in_q.zero_point,
            output: OutputStage::with_relu(out_q.zero_point, relu),
        }
    }

    pub fn params(&self) -> ConvParams<'_> {
        ConvParams {
            geometry: self.geometry,
            weights: &self.weights,
            layout: eca_grasp::kernels::WeightLayout::Ohwi,
            bias: I32s::new(&self.bias).unwrap(),
            multiplier: I32s::new(&self.multiplier).unwrap(),
            shift: I32s::new(&self.shift).unwrap(),
            input_zero_point: self.input_zero_point,
            output: self.output,
        }
    }

    pub fn output_buffer(&self) -> Vec<i8> {
        vec![0; self.geometry.output_len()]
    }
}

/// Float conv / convT on dequantized values, written from PyTorch's definitions (the transposed
/// one as a scatter, unlike the kernels' gather; taps `dilation` apart): returns HWC real
/// outputs.
pub fn float_conv(g: &ConvGeometry, x: &[f64], w: &[f64], bias: &[f64]) -> Vec<f64> {
    let s = g.spec;
    let (k, st, pad, dil) = (s.k, s.stride as isize, s.pad as isize, s.dilation as isize);
    let (ih, iw, ic) = (g.input.h, g.input.w, g.input.c);
    let (oh, ow, oc) = (g.output.h, g.output.w, g.output.c);
    let mut out = vec![0.0; oh * ow * oc];
    for (i, o) in out.iter_mut().enumerate() {
        *o = bias[i % oc];
    }
    if s.transposed {
        for iy in 0..ih {
            for ix in 0..iw {
                for ky in 0..k {
                    for kx in 0..k {
                        let oy = iy as isize * st - pad + ky as isize;
                        let ox = ix as isize * st - pad + kx as isize;
                        if oy < 0 || ox < 0 || oy >= oh as isize || ox >= ow as isize {
                            continue;
                        }
                        for o in 0..oc {
                            let mut acc = 0.0;
                            for i in 0..ic {
                                acc += x[(iy * iw + ix) * ic + i]
                                    * w[((o * k + ky) * k + kx) * ic + i];
                            }
                            out[(oy as usize * ow + ox as usize) * oc + o] += acc;
                        }
                    }
                }
            }
        }
    } else {
        for oy in 0..oh {
            for ox in 0..ow {
                for o in 0..oc {
                    let mut acc = 0.0;
                    for ky in 0..k {
                        for kx in 0..k {
                            let iy = oy as isize * st - pad + ky as isize * dil;
                            let ix = ox as isize * st - pad + kx as isize * dil;
                            if iy < 0 || ix < 0 || iy >= ih as isize || ix >= iw as isize {
                                continue;
                            }
                            for i in 0..ic {
                                acc += x[(iy as usize * iw + ix as usize) * ic + i]
                                    * w[((o * k + ky) * k + kx) * ic + i];
                            }
                        }
                    }
                    out[(oy * ow + ox) * oc + o] += acc;
                }
            }
        }
    }
    out
}

/// A convolution quantized the way the quantizer does it (random float weights and bias,
/// symmetric per-channel weights, bias at `in_scale * w_scale`, output range from the float
/// result), with the float result of the dequantized values.
#[derive(Clone, Debug)]
pub struct QuantizedConv {
    pub problem: ConvProblem,
    pub in_q: QuantParams,
    pub w_scale: Vec<f32>,
    pub bias_q: Vec<i32>,
    pub out_q: QuantParams,
    pub relu: bool,
    /// Real outputs (before the activation) of the dequantized input, weights and bias.
    pub real: Vec<f64>,
}

impl QuantizedConv {
    pub fn random(spec: ConvSpec, input: Shape, seed: u64, relu: bool) -> Self {
        let mut rng = Rng::new(seed);
        let geometry = ConvGeometry::new(spec, input).unwrap();
        let in_q = QuantParams::new(
            (0.005 + rng.unit() * 0.05) as f32,
            rng.range(-100, 100) as i32,
        );
        let q_in = rng.i8s(geometry.input_len());
        let x: Vec<f64> = q_in
            .iter()
            .map(|&q| f64::from(in_q.dequantize(q)))
            .collect();
        let per = spec.k * spec.k * spec.in_c;
        let mut wq = vec![0i8; geometry.weight_len()];
        let mut w_deq = vec![0f64; geometry.weight_len()];
        let mut w_scale = vec![0f32; spec.out_c];
        let mut bias_q = vec![0i32; spec.out_c];
        let mut bias_deq = vec![0f64; spec.out_c];
        for o in 0..spec.out_c {
            let wf: Vec<f32> = (0..per)
                .map(|_| (rng.unit() * 2.0 - 1.0) as f32 * 0.3)
                .collect();
            let max = wf.iter().fold(0f32, |m, v| m.max(v.abs()));
            let ws = max / 127.0;
            w_scale[o] = ws;
            for (j, v) in wf.iter().enumerate() {
                let q = (v / ws).round().clamp(-127.0, 127.0) as i8;
                wq[o * per + j] = q;
                w_deq[o * per + j] = f64::from(q) * f64::from(ws);
            }
            let bs = f64::from(in_q.scale) * f64::from(ws);
            bias_q[o] = ((rng.unit() - 0.5) * 2.0 / bs).round() as i32;
            bias_deq[o] = f64::from(bias_q[o]) * bs;
        }
        let real = float_conv(&geometry, &x, &w_deq, &bias_deq);
        let (lo, hi) = real
            .iter()
            .fold((0f64, 0f64), |(l, h), &v| (l.min(v), h.max(v)));
        let out_q = QuantParams::from_range(lo as f32, hi as f32);
        let problem =
            ConvProblem::with_scales(geometry, q_in, wq, &bias_q, in_q, &w_scale, out_q, relu);
        QuantizedConv {
            problem,
            in_q,
            w_scale,
            bias_q,
            out_q,
            relu,
            real,
        }
    }

    /// The float result after the activation, quantized with round-half-away.
    pub fn expected(&self) -> Vec<i32> {
        self.real
            .iter()
            .map(|&r| {
                let r = if self.relu { r.max(0.0) } else { r };
                ((r / f64::from(self.out_q.scale)).round() + f64::from(self.out_q.zero_point))
                    .clamp(-128.0, 127.0) as i32
            })
            .collect()
    }
}
