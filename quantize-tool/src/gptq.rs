//! GPTQ weight rounding (`quantize --weight-rounding gptq`; Frantar et al. 2022, "GPTQ:
//! accurate post-training quantization for generative pre-trained transformers").
//!
//! The blob's int8 grid stays as it is: per output channel, symmetric, `max |w| / 127`
//! ([`quantize_conv_weights`]'s scales). What changes is which code each weight gets: instead
//! of the nearest, the codes of one output channel are chosen one input column after the
//! other, and each column's rounding error is spread over the columns not yet rounded through
//! the inverse of the layer's input second moment `H = E[x x^T]` (`x`: the input patch one
//! output pixel reads, in the float model, on the calibration images), so that the layer's
//! outputs on those images move least (`(w - q)^T H (w - q)` small rather than each
//! `|w - q|`). Columns go in "act order", largest `H` diagonal first, with GPTQ's damping of
//! 1 % of the mean diagonal.
//!
//! Every convolution, transposed ones included (their patch of an output pixel is the taps of
//! its phase; the others read zeros). ECA's one 1-D kernel keeps the nearest codes.

use anyhow::{bail, Result};
use eca_grasp::float_ref::{FloatModel, Tensor};
use eca_grasp::graph::{ConvSpec, Graph, Op, Shape, TensorId};
use rayon::prelude::*;

use crate::blob_build::{quantize_conv_weights, ConvCodes};
use crate::naming::tensor_name;

/// About this many output pixels per input image and layer are sampled for `H` (a strided
/// grid with a per-image phase).
const PATCHES_PER_INPUT: usize = 2_000;
/// GPTQ's damping: this fraction of the mean of `H`'s diagonal is added to the diagonal.
const DAMP: f64 = 0.01;
/// The most inputs per output (`in_c * k * k`) a layer may have: `H` is `d x d` f64 (128 MiB
/// at this bound) and its factorisation takes `d^3` operations. The paper's C = 32 network's
/// largest is 2,592.
pub const MAX_INPUTS_PER_OUTPUT: usize = 4096;

/// The sum of `x x^T` (upper triangle, row-major `d x d`) over the patches seen, and their
/// count.
#[derive(Clone, Debug)]
struct Moment {
    d: usize,
    h: Vec<f64>,
    n: usize,
}

impl Moment {
    fn new(d: usize) -> Self {
        Moment {
            d,
            h: vec![0.0; d * d],
            n: 0,
        }
    }

    fn add(&mut self, other: &Moment) {
        for (a, b) in self.h.iter_mut().zip(&other.h) {
            *a += b;
        }
        self.n += other.n;
    }
}

/// Fills `v` (length `in_c * k * k`, PyTorch's weight order `(i, ky, kx)`) with the input
/// values output pixel `(oy, ox)` of `spec` reads from `x` (zero for padding and, in a
/// transposed convolution, for the taps of other phases).
fn patch(spec: &ConvSpec, x: &Tensor, (oy, ox): (usize, usize), v: &mut [f64]) {
    let (k, s, p, dl) = (
        spec.k as isize,
        spec.stride as isize,
        spec.pad as isize,
        spec.dilation as isize,
    );
    let (ih, iw) = (x.shape.h as isize, x.shape.w as isize);
    // The input coordinate tap `j` reads for output coordinate `o`, if any.
    let at = |o: usize, j: isize, n: isize| -> Option<isize> {
        let o = o as isize;
        let i = if spec.transposed {
            let t = o + p - j;
            if t < 0 || t % s != 0 {
                return None;
            }
            t / s
        } else {
            o * s - p + j * dl
        };
        (0..n).contains(&i).then_some(i)
    };
    for i in 0..spec.in_c {
        let plane = x.plane(i);
        for ky in 0..k {
            let iy = at(oy, ky, ih);
            for kx in 0..k {
                let a = ((i as isize * k + ky) * k + kx) as usize;
                v[a] = match (iy, at(ox, kx, iw)) {
                    (Some(y), Some(xx)) => plane[(y * iw + xx) as usize] as f64,
                    _ => 0.0,
                };
            }
        }
    }
}

/// Adds the sampled patches of one input image's tensor `x` (the input of convolution
/// `spec` with output `out`) to `m`; `image` sets the sampling grid's phase.
fn add_patches(spec: &ConvSpec, x: &Tensor, out: Shape, image: usize, m: &mut Moment) {
    let step = ((out.h * out.w) as f64 / PATCHES_PER_INPUT as f64)
        .sqrt()
        .ceil()
        .max(1.0) as usize;
    let d = m.d;
    let mut v = vec![0f64; d];
    for oy in (image % step..out.h).step_by(step) {
        for ox in ((image / step) % step..out.w).step_by(step) {
            patch(spec, x, (oy, ox), &mut v);
            for a in 0..d {
                let va = v[a];
                if va == 0.0 {
                    continue;
                }
                let row = &mut m.h[a * d..(a + 1) * d];
                for b in a..d {
                    row[b] += va * v[b];
                }
            }
            m.n += 1;
        }
    }
}

/// The second moments of every convolution's input patches over `inputs` (float model),
/// `None` for other nodes.
fn moments(model: &FloatModel, inputs: &[Tensor]) -> Result<Vec<Option<Moment>>> {
    let graph = *model.graph();
    let empty = || -> Vec<Option<Moment>> {
        graph
            .nodes()
            .iter()
            .map(|n| match n.op {
                Op::Conv { spec, .. } => Some(Moment::new(spec.in_c * spec.k * spec.k)),
                _ => None,
            })
            .collect()
    };
    // The convolutions reading each tensor.
    let mut readers: Vec<Vec<usize>> = vec![Vec::new(); graph.tensor_count()];
    for (i, n) in graph.nodes().iter().enumerate() {
        if matches!(n.op, Op::Conv { .. }) {
            readers[n.inputs[0]].push(i);
        }
    }
    let per_image = |(image, x): (usize, &Tensor)| -> Result<Vec<Option<Moment>>> {
        let mut m = empty();
        model.forward_with(x, |t: TensorId, tensor| {
            for &i in &readers[t] {
                let n = graph.node(i);
                if let (Op::Conv { spec, .. }, Some(m)) = (n.op, m[i].as_mut()) {
                    add_patches(&spec, tensor, n.out_shape, image, m);
                }
            }
        })?;
        Ok(m)
    };
    inputs
        .par_iter()
        .enumerate()
        .map(per_image)
        .try_reduce(empty, |mut a, b| {
            for (x, y) in a.iter_mut().zip(&b) {
                if let (Some(x), Some(y)) = (x.as_mut(), y.as_ref()) {
                    x.add(y);
                }
            }
            Ok(a)
        })
}

/// The lower Cholesky factor of the symmetric `d x d` matrix `a` (row-major), `None` when it
/// is not positive definite.
fn cholesky(a: &[f64], d: usize) -> Option<Vec<f64>> {
    let mut l = vec![0f64; d * d];
    for i in 0..d {
        for j in 0..=i {
            let dot: f64 = (0..j).map(|k| l[i * d + k] * l[j * d + k]).sum();
            let s = a[i * d + j] - dot;
            if i == j {
                if !(s > 0.0 && s.is_finite()) {
                    return None;
                }
                l[i * d + i] = s.sqrt();
            } else {
                l[i * d + j] = s / l[j * d + j];
            }
        }
    }
    Some(l)
}

/// GPTQ's factor: the upper triangular `U` with `U^T U = H^-1` (row-major), from the damped
/// `h` (full, symmetric).
fn inverse_factor(h: &[f64], d: usize) -> Option<Vec<f64>> {
    let l = cholesky(h, d)?;
    // L^-1, lower triangular.
    let mut li = vec![0f64; d * d];
    for c in 0..d {
        li[c * d + c] = 1.0 / l[c * d + c];
        for r in c + 1..d {
            let s: f64 = (c..r).map(|k| l[r * d + k] * li[k * d + c]).sum();
            li[r * d + c] = -s / l[r * d + r];
        }
    }
    // H^-1 = L^-T L^-1.
    let mut hi = vec![0f64; d * d];
    for a in 0..d {
        for b in 0..=a {
            let s: f64 = (a..d).map(|k| li[k * d + a] * li[k * d + b]).sum();
            hi[a * d + b] = s;
            hi[b * d + a] = s;
        }
    }
    // H^-1 = M M^T with M lower: U = M^T.
    let m = cholesky(&hi, d)?;
    let mut u = vec![0f64; d * d];
    for a in 0..d {
        for b in a..d {
            u[a * d + b] = m[b * d + a];
        }
    }
    Some(u)
}

/// GPTQ's codes of convolution node `node` (folded `weight` in PyTorch layout, the
/// per-channel `scales` of [`quantize_conv_weights`]), in the blob's OHWI order.
fn conv_codes(
    graph: &Graph,
    node: usize,
    weight: &[f32],
    scales: &[f32],
    m: &Moment,
) -> Result<Vec<i8>> {
    let Op::Conv { spec, .. } = graph.node(node).op else {
        bail!("node {node} is not a convolution");
    };
    let (o_n, i_n, k) = (spec.out_c, spec.in_c, spec.k);
    let d = m.d;
    if m.n == 0 {
        bail!(
            "{}: no calibration patches for GPTQ",
            tensor_name(graph, node + 1)
        );
    }
    // Full symmetric H / n, damped.
    let mut h = vec![0f64; d * d];
    for a in 0..d {
        for b in a..d {
            let v = m.h[a * d + b] / m.n as f64;
            h[a * d + b] = v;
            h[b * d + a] = v;
        }
    }
    let mean_diag = (0..d).map(|a| h[a * d + a]).sum::<f64>() / d as f64;
    // A layer whose inputs were all zero: any codes give the same outputs.
    let damp = DAMP * if mean_diag > 0.0 { mean_diag } else { 1.0 };
    for a in 0..d {
        h[a * d + a] += damp;
    }
    // Act order.
    let mut perm: Vec<usize> = (0..d).collect();
    perm.sort_by(|&a, &b| h[b * d + b].total_cmp(&h[a * d + a]).then(a.cmp(&b)));
    let hp: Vec<f64> = (0..d * d)
        .map(|x| h[perm[x / d] * d + perm[x % d]])
        .collect();
    let Some(u) = inverse_factor(&hp, d) else {
        bail!(
            "{}: the calibration patches' second moment is not positive definite (GPTQ)",
            tensor_name(graph, node + 1)
        );
    };
    // PyTorch's index of (o, a) with a = (i * k + ky) * k + kx; the blob's OHWI index.
    let src = |o: usize, a: usize| {
        if spec.transposed {
            let (i, t) = (a / (k * k), a % (k * k));
            (i * o_n + o) * k * k + t
        } else {
            o * d + a
        }
    };
    let dst = |o: usize, a: usize| {
        let (i, t) = (a / (k * k), a % (k * k));
        (o * k * k + t) * i_n + i
    };
    let mut q = vec![0i8; weight.len()];
    let mut w = vec![0f64; d];
    for o in 0..o_n {
        let s = scales[o] as f64;
        for (j, &a) in perm.iter().enumerate() {
            w[j] = weight[src(o, a)] as f64;
        }
        for j in 0..d {
            let c = (w[j] / s).round().clamp(-127.0, 127.0);
            let e = (w[j] - c * s) / u[j * d + j];
            for b in j + 1..d {
                w[b] -= e * u[j * d + b];
            }
            q[dst(o, perm[j])] = c as i8;
        }
    }
    Ok(q)
}

/// GPTQ's int8 codes for every convolution of `model`, chosen on the float model's
/// activations of `inputs` (module docs); the scales are [`quantize_conv_weights`]'s.
pub fn codes(model: &FloatModel, inputs: &[Tensor]) -> Result<ConvCodes> {
    if inputs.is_empty() {
        bail!("GPTQ needs calibration images");
    }
    let graph = *model.graph();
    for (i, n) in graph.nodes().iter().enumerate() {
        if let Op::Conv { spec, .. } = n.op {
            let d = spec.in_c * spec.k * spec.k;
            if d > MAX_INPUTS_PER_OUTPUT {
                bail!(
                    "{}: {d} inputs per output (in_c x k x k) is more than GPTQ's {MAX_INPUTS_PER_OUTPUT}; use --weight-rounding nearest",
                    tensor_name(&graph, i + 1)
                );
            }
        }
    }
    let moments = moments(model, inputs)?;
    let nodes = (0..graph.len())
        .into_par_iter()
        .map(|i| -> Result<Option<(Vec<i8>, Vec<f32>)>> {
            let Some(m) = &moments[i] else {
                return Ok(None);
            };
            let Some((w, _)) = model.conv_params(i) else {
                bail!("node {i}: no convolution parameters");
            };
            let (_, scales) = quantize_conv_weights(&graph, i, w)?;
            let q = conv_codes(&graph, i, w, &scales, m)?;
            Ok(Some((q, scales)))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(ConvCodes::new(nodes))
}

#[cfg(test)]
mod tests {
    use super::*;
    use eca_grasp::float_ref::StateDict;
    use eca_grasp::graph::{Arch, NetSpec};

    /// `(w - q)^T H (w - q)` of one output channel, `q` the dequantized codes (OHWI).
    fn output_error(spec: &ConvSpec, w: &[f32], q: &[i8], s: f32, o: usize, m: &Moment) -> f64 {
        let (k, d) = (spec.k, m.d);
        let diff: Vec<f64> = (0..d)
            .map(|a| {
                let (i, t) = (a / (k * k), a % (k * k));
                let src = if spec.transposed {
                    (i * spec.out_c + o) * k * k + t
                } else {
                    o * d + a
                };
                w[src] as f64 - q[(o * k * k + t) * spec.in_c + i] as f64 * s as f64
            })
            .collect();
        let mut e = 0.0;
        for a in 0..d {
            for b in 0..d {
                let h = if a <= b {
                    m.h[a * d + b]
                } else {
                    m.h[b * d + a]
                };
                e += diff[a] * h * diff[b];
            }
        }
        e
    }

    /// On random weights and generated inputs, GPTQ's codes move every layer's outputs on
    /// its calibration patches no more than the nearest codes do (summed over channels), and
    /// the whole network's by a fifth less at least, on the same grid, within [-127, 127].
    #[test]
    fn gptq_codes_move_the_outputs_less_than_nearest_codes() {
        for arch in [Arch::EcaGraspNet, Arch::GgCnn2] {
            let spec = NetSpec::new(arch, 4, 8, 32, 32);
            let graph = Graph::new(spec).unwrap();
            let model = FloatModel::new(graph, &StateDict::random(&graph, 7)).unwrap();
            let inputs: Vec<Tensor> = (0..3)
                .map(|s| Tensor::random(graph.input_shape(), s, -1.0, 1.0))
                .collect();
            let m = moments(&model, &inputs).unwrap();
            let codes = codes(&model, &inputs).unwrap();
            let (mut convs, mut total_g, mut total_n) = (0, 0.0, 0.0);
            for (i, n) in graph.nodes().iter().enumerate() {
                let Op::Conv { spec, .. } = n.op else {
                    assert!(codes.get(i).is_none());
                    continue;
                };
                let (w, _) = model.conv_params(i).unwrap();
                let (nearest, scales) = quantize_conv_weights(&graph, i, w).unwrap();
                let (q, s) = codes.get(i).expect("codes of a convolution");
                assert_eq!(s, &scales[..], "node {i}: the grid is the blob's");
                assert!(q.iter().all(|&c| c >= -127), "node {i}");
                let m = m[i].as_ref().unwrap();
                let (mut eg, mut en) = (0.0, 0.0);
                for (o, &so) in s.iter().enumerate() {
                    eg += output_error(&spec, w, q, so, o, m);
                    en += output_error(&spec, w, &nearest, so, o, m);
                }
                eprintln!(
                    "{arch:?} node {i} ({}): GPTQ {eg:e}, nearest {en:e}",
                    n.label
                );
                assert!(
                    eg <= en,
                    "{arch:?} node {i} ({}): GPTQ {eg:e} against nearest {en:e}",
                    n.label
                );
                (total_g, total_n) = (total_g + eg, total_n + en);
                convs += 1;
            }
            assert!(convs > 5);
            assert!(
                total_g < 0.8 * total_n,
                "{arch:?}: GPTQ {total_g:e} against nearest {total_n:e}"
            );
        }
    }

    /// A layer beyond GPTQ's size bound is refused with one line naming it, before any
    /// memory is taken for it.
    #[test]
    fn layers_beyond_the_bound_are_refused() {
        // GG-CNN2 C = 96: its second dilated convolution reads 192 channels x 5 x 5 = 4,800.
        let graph = Graph::new(NetSpec::new(Arch::GgCnn2, 1, 96, 8, 8)).unwrap();
        let model = FloatModel::new(graph, &StateDict::random(&graph, 1)).unwrap();
        let x = Tensor::random(graph.input_shape(), 1, -1.0, 1.0);
        let e = codes(&model, &[x]).unwrap_err().to_string();
        assert!(
            e.contains("features.12") && e.contains("4800 inputs") && e.contains("nearest"),
            "{e}"
        );
        assert_eq!(e.lines().count(), 1, "{e}");
    }

    /// The patch of a transposed convolution holds exactly the input values its phase's
    /// taps read: its dot product with the weights is the float reference's output.
    #[test]
    fn patches_reproduce_the_float_convolution() {
        use eca_grasp::float_ref::conv2d;
        for (transposed, k, stride, pad, out_pad, dilation) in [
            (false, 3, 1, 1, 0, 1),
            (false, 5, 1, 4, 0, 2),
            (false, 4, 2, 1, 0, 1),
            (true, 4, 2, 1, 0, 1),
            (true, 3, 2, 1, 1, 1),
        ] {
            let spec = ConvSpec {
                transposed,
                in_c: 3,
                out_c: 2,
                k,
                stride,
                pad,
                out_pad,
                dilation,
            };
            let x = Tensor::random(Shape::new(3, 9, 7), 3, -1.0, 1.0);
            let w: Vec<f32> = (0..spec.weight_len())
                .map(|j| ((j * 37 % 11) as f32 - 5.0) / 7.0)
                .collect();
            // The float reference runs a dilated convolution as the dense one of its
            // spread-out kernel (zeros between the taps).
            let y = if dilation > 1 {
                let kd = (k - 1) * dilation + 1;
                let mut wd = vec![0f32; 2 * 3 * kd * kd];
                for (j, &v) in w.iter().enumerate() {
                    let (oi, t) = (j / (k * k), j % (k * k));
                    let (ky, kx) = (t / k * dilation, t % k * dilation);
                    wd[oi * kd * kd + ky * kd + kx] = v;
                }
                let dense = ConvSpec {
                    k: kd,
                    dilation: 1,
                    ..spec
                };
                conv2d(&dense, &x, &wd, &[0.0; 2], false).unwrap()
            } else {
                conv2d(&spec, &x, &w, &[0.0; 2], false).unwrap()
            };
            let d = 3 * k * k;
            let mut v = vec![0f64; d];
            for oy in 0..y.shape.h {
                for ox in 0..y.shape.w {
                    patch(&spec, &x, (oy, ox), &mut v);
                    for o in 0..2 {
                        let dot: f64 = (0..d)
                            .map(|a| {
                                let (i, t) = (a / (k * k), a % (k * k));
                                let src = if transposed {
                                    (i * 2 + o) * k * k + t
                                } else {
                                    o * d + a
                                };
                                w[src] as f64 * v[a]
                            })
                            .sum();
                        let r = y.at(o, oy, ox) as f64;
                        assert!(
                            (dot - r).abs() < 1e-4,
                            "{spec:?} ({oy}, {ox}) channel {o}: {dot} against {r}"
                        );
                    }
                }
            }
        }
    }
}
