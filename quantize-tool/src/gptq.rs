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
//!
//! [`codes`] takes every layer's `H` from the float model; [`codes_sequential`]
//! (`--weight-rounding gptq-sequential`) rounds the layers in graph order, each on the
//! inputs the earlier layers' codes give, towards the float model's outputs.

use anyhow::{bail, Result};
use eca_grasp::float_ref::{FloatModel, Tensor};
use eca_grasp::graph::{ConvSpec, Graph, Op, Shape};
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
    add_patch_pairs(spec, x, None, out, image, m, None);
}

/// [`add_patches`], and with `float` (the float model's tensor in place of `x`) the cross
/// moment `e += x (f - x)^T` (full `d x d`, row-major) of the same patches. The patches are
/// gathered first; then the rows of the sums are added in parallel, each over the patches
/// in their order (the same sums as one patch after the other, whatever the threads).
fn add_patch_pairs(
    spec: &ConvSpec,
    x: &Tensor,
    float: Option<&Tensor>,
    out: Shape,
    image: usize,
    m: &mut Moment,
    e: Option<&mut [f64]>,
) {
    let step = ((out.h * out.w) as f64 / PATCHES_PER_INPUT as f64)
        .sqrt()
        .ceil()
        .max(1.0) as usize;
    let d = m.d;
    let mut pixels = Vec::new();
    for oy in (image % step..out.h).step_by(step) {
        for ox in ((image / step) % step..out.w).step_by(step) {
            pixels.push((oy, ox));
        }
    }
    let mut xs = vec![0f64; pixels.len() * d];
    for (v, &p) in xs.chunks_exact_mut(d).zip(&pixels) {
        patch(spec, x, p, v);
    }
    if let (Some(f), Some(e)) = (float, e) {
        let mut fs = vec![0f64; pixels.len() * d];
        for ((v, &p), xv) in fs.chunks_exact_mut(d).zip(&pixels).zip(xs.chunks_exact(d)) {
            patch(spec, f, p, v);
            for (f, x) in v.iter_mut().zip(xv) {
                *f -= x;
            }
        }
        e.par_chunks_mut(d).enumerate().for_each(|(a, row)| {
            for (v, vf) in xs.chunks_exact(d).zip(fs.chunks_exact(d)) {
                let va = v[a];
                if va == 0.0 {
                    continue;
                }
                for (r, f) in row.iter_mut().zip(vf) {
                    *r += va * f;
                }
            }
        });
    }
    m.h.par_chunks_mut(d).enumerate().for_each(|(a, row)| {
        for v in xs.chunks_exact(d) {
            let va = v[a];
            if va == 0.0 {
                continue;
            }
            for b in a..d {
                row[b] += va * v[b];
            }
        }
    });
    m.n += pixels.len();
}

/// The second moments of every convolution's input patches over `inputs` (float model),
/// `None` for other nodes. Each layer's sum runs over the images in their order (the layers
/// in parallel), so that the codes, and the blob, do not depend on the threads.
fn moments(model: &FloatModel, inputs: &[Tensor]) -> Result<Vec<Option<Moment>>> {
    let graph = *model.graph();
    let mut m: Vec<Option<Moment>> = graph
        .nodes()
        .iter()
        .map(|n| match n.op {
            Op::Conv { spec, .. } => Some(Moment::new(spec.in_c * spec.k * spec.k)),
            _ => None,
        })
        .collect();
    for (image, x) in inputs.iter().enumerate() {
        let all = model.forward_all(x)?;
        m.par_iter_mut().enumerate().for_each(|(i, m)| {
            let n = graph.node(i);
            if let (Op::Conv { spec, .. }, Some(m)) = (n.op, m.as_mut()) {
                add_patches(&spec, &all[n.inputs[0]], n.out_shape, image, m);
            }
        });
    }
    Ok(m)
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

/// The solution `x` of `L L^T x = b`, `l` lower triangular (row-major `d x d`).
fn solve_cholesky(l: &[f64], d: usize, b: &[f64]) -> Vec<f64> {
    let mut y = vec![0f64; d];
    for i in 0..d {
        let s: f64 = (0..i).map(|k| l[i * d + k] * y[k]).sum();
        y[i] = (b[i] - s) / l[i * d + i];
    }
    let mut x = vec![0f64; d];
    for i in (0..d).rev() {
        let s: f64 = (i + 1..d).map(|k| l[k * d + i] * x[k]).sum();
        x[i] = (y[i] - s) / l[i * d + i];
    }
    x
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
    e: Option<&[f64]>,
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
    // With the cross moment `e` (sequential GPTQ), each channel's target is the weight
    // vector whose outputs on the layer's inputs in the quantized model come nearest to the
    // float model's outputs: `w + H^-1 e w / n` (the damped `H`; `e = 0` gives `w`).
    let target_factor = match e {
        Some(_) => match cholesky(&h, d) {
            Some(l) => Some(l),
            None => bail!(
                "{}: the calibration patches' second moment is not positive definite (GPTQ)",
                tensor_name(graph, node + 1)
            ),
        },
        None => None,
    };
    let mut q = vec![0i8; weight.len()];
    let mut w = vec![0f64; d];
    let mut wa = vec![0f64; d];
    for o in 0..o_n {
        let s = scales[o] as f64;
        for (a, v) in wa.iter_mut().enumerate() {
            *v = weight[src(o, a)] as f64;
        }
        if let (Some(e), Some(l)) = (e, &target_factor) {
            let t: Vec<f64> = (0..d)
                .map(|a| {
                    let row = &e[a * d..(a + 1) * d];
                    row.iter().zip(&wa).map(|(x, y)| x * y).sum::<f64>() / m.n as f64
                })
                .collect();
            let delta = solve_cholesky(l, d, &t);
            for (v, dv) in wa.iter_mut().zip(delta) {
                *v += dv;
            }
        }
        for (j, &a) in perm.iter().enumerate() {
            w[j] = wa[a];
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

/// Refuses, with one line naming it, a layer beyond [`MAX_INPUTS_PER_OUTPUT`].
fn check_bound(graph: &Graph) -> Result<()> {
    for (i, n) in graph.nodes().iter().enumerate() {
        if let Op::Conv { spec, .. } = n.op {
            let d = spec.in_c * spec.k * spec.k;
            if d > MAX_INPUTS_PER_OUTPUT {
                bail!(
                    "{}: {d} inputs per output (in_c x k x k) is more than GPTQ's {MAX_INPUTS_PER_OUTPUT}; use --weight-rounding nearest",
                    tensor_name(graph, i + 1)
                );
            }
        }
    }
    Ok(())
}

/// GPTQ's int8 codes for every convolution of `model`, chosen on the float model's
/// activations of `inputs` (module docs); the scales are [`quantize_conv_weights`]'s.
pub fn codes(model: &FloatModel, inputs: &[Tensor]) -> Result<ConvCodes> {
    if inputs.is_empty() {
        bail!("GPTQ needs calibration images");
    }
    let graph = *model.graph();
    check_bound(&graph)?;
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
            let q = conv_codes(&graph, i, w, &scales, m, None)?;
            Ok(Some((q, scales)))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(ConvCodes::new(nodes))
}

/// The most bytes [`codes_sequential`] may hold in tensors (8 GiB).
pub const MAX_SEQUENTIAL_BYTES: usize = 8 << 30;

/// The most values one forward pass holds at once: while each node runs, the tensors made
/// so far that it or a later node reads, its output, the input and the heads.
fn peak_live_values(graph: &Graph) -> usize {
    let outputs = graph.outputs();
    (0..graph.len())
        .map(|i| {
            (0..=i + 1)
                .filter(|&t| {
                    t == 0 || outputs.contains(&t) || graph.last_use(t).is_some_and(|u| u >= i)
                })
                .map(|t| graph.shape(t).len())
                .sum::<usize>()
        })
        .max()
        .unwrap_or(0)
}

/// A weight in PyTorch layout from the OHWI codes `q` of convolution `spec` (the blob's
/// order, [`ConvCodes`]'): element `(o, i, ky, kx)` is `value(o, code)`.
pub fn from_codes(spec: &ConvSpec, q: &[i8], value: impl Fn(usize, i8) -> f32) -> Vec<f32> {
    let (k, kk) = (spec.k, spec.k * spec.k);
    (0..q.len())
        .map(|j| {
            let (o, i, t) = if spec.transposed {
                ((j / kk) % spec.out_c, j / (kk * spec.out_c), j % kk)
            } else {
                (j / (kk * spec.in_c), (j / kk) % spec.in_c, j % kk)
            };
            value(o, q[((o * k + t / k) * k + t % k) * spec.in_c + i])
        })
        .collect()
}

/// The folded weight (PyTorch layout) of OHWI codes `q` with per-channel `scales`.
fn dequantized(spec: &ConvSpec, q: &[i8], scales: &[f32]) -> Vec<f32> {
    from_codes(spec, q, |o, c| (c as f64 * scales[o] as f64) as f32)
}

/// Sequential GPTQ: the convolutions in graph order, each on its inputs in the model whose
/// earlier convolutions already run their codes (activations float), its target the float
/// model's outputs (`w + H^-1 E[x (f - x)^T] w` rounded as [`codes`] rounds `w`: `x` the
/// layer's input patches in that model, `f` the float model's). Later layers so correct
/// what the earlier ones' codes moved. Every image's live tensors of both models are kept,
/// node after node.
pub fn codes_sequential(model: &FloatModel, inputs: &[Tensor]) -> Result<ConvCodes> {
    if inputs.is_empty() {
        bail!("GPTQ needs calibration images");
    }
    let graph = *model.graph();
    check_bound(&graph)?;
    for x in inputs {
        if x.shape != graph.input_shape() || x.data.len() != x.shape.len() {
            bail!(
                "a calibration input of shape {} ({} values) for a model taking {}",
                x.shape,
                x.data.len(),
                graph.input_shape()
            );
        }
    }
    let outputs = graph.outputs();
    let held = 2 * 4 * peak_live_values(&graph) as u128 * inputs.len() as u128;
    if held > MAX_SEQUENTIAL_BYTES as u128 {
        bail!(
            "sequential GPTQ holds every calibration image's live tensors of two models: {} MiB for {} images, more than its {} MiB; use fewer images or --weight-rounding gptq",
            held >> 20,
            inputs.len(),
            MAX_SEQUENTIAL_BYTES >> 20
        );
    }
    let mut quant = model.clone();
    // Per image, per tensor: (float model's, quantized model's).
    let mut live: Vec<Vec<Option<(Tensor, Tensor)>>> = inputs
        .iter()
        .map(|x| {
            let mut v = vec![None; graph.tensor_count()];
            v[0] = Some((x.clone(), x.clone()));
            v
        })
        .collect();
    let mut nodes = Vec::with_capacity(graph.len());
    for (i, n) in graph.nodes().iter().enumerate() {
        let mut chosen = None;
        if let Op::Conv { spec, .. } = n.op {
            let d = spec.in_c * spec.k * spec.k;
            let mut m = Moment::new(d);
            let mut e = vec![0f64; d * d];
            // In image order, so that the sums do not depend on the threads.
            for (image, t) in live.iter().enumerate() {
                let (f, x) = t[n.inputs[0]].as_ref().expect("a live input");
                add_patch_pairs(&spec, x, Some(f), n.out_shape, image, &mut m, Some(&mut e));
            }
            let Some((w, _)) = model.conv_params(i) else {
                bail!("node {i}: no convolution parameters");
            };
            let (_, scales) = quantize_conv_weights(&graph, i, w)?;
            let q = conv_codes(&graph, i, w, &scales, &m, Some(&e))?;
            quant.set_conv_weight(i, &dequantized(&spec, &q, &scales))?;
            chosen = Some((q, scales));
        }
        nodes.push(chosen);
        live.par_iter_mut().try_for_each(|t| -> Result<()> {
            let (f, x) = {
                let ins: Vec<&(Tensor, Tensor)> = n
                    .inputs()
                    .iter()
                    .map(|&u| t[u].as_ref().expect("a live input"))
                    .collect();
                let fs: Vec<&Tensor> = ins.iter().map(|p| &p.0).collect();
                let xs: Vec<&Tensor> = ins.iter().map(|p| &p.1).collect();
                (model.forward_node(i, &fs)?, quant.forward_node(i, &xs)?)
            };
            t[i + 1] = Some((f, x));
            for &u in n.inputs() {
                if u != 0 && graph.last_use(u) == Some(i) && !outputs.contains(&u) {
                    t[u] = None;
                }
            }
            Ok(())
        })?;
    }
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

    /// The squared difference of the four heads of `model` with `codes`' weights from
    /// `model`'s own, summed over `inputs`.
    fn network_error(model: &FloatModel, codes: &ConvCodes, inputs: &[Tensor]) -> f64 {
        let graph = *model.graph();
        let mut q = model.clone();
        for (i, n) in graph.nodes().iter().enumerate() {
            if let (Op::Conv { spec, .. }, Some((c, s))) = (n.op, codes.get(i)) {
                q.set_conv_weight(i, &dequantized(&spec, c, s)).unwrap();
            }
        }
        let mut e = 0.0;
        for x in inputs {
            let (a, b) = (model.forward(x).unwrap(), q.forward(x).unwrap());
            for (u, v) in [
                (&a.pos, &b.pos),
                (&a.cos, &b.cos),
                (&a.sin, &b.sin),
                (&a.width, &b.width),
            ] {
                e += u
                    .data
                    .iter()
                    .zip(&v.data)
                    .map(|(x, y)| ((x - y) as f64).powi(2))
                    .sum::<f64>();
            }
        }
        e
    }

    /// Sequential GPTQ, whose layers correct what the earlier layers' codes moved, brings
    /// the network's outputs on its calibration images nearer the float model's than
    /// GPTQ layer by layer does, and that nearer than the nearest codes; on the same grid.
    #[test]
    fn sequential_codes_move_the_network_least() {
        for arch in [Arch::EcaGraspNet, Arch::GgCnn2, Arch::GrConvNet3] {
            let graph = Graph::new(NetSpec::new(arch, 4, 8, 32, 32)).unwrap();
            let model = FloatModel::new(graph, &StateDict::random(&graph, 7)).unwrap();
            let inputs: Vec<Tensor> = (0..4)
                .map(|s| Tensor::random(graph.input_shape(), s, -1.0, 1.0))
                .collect();
            let nearest = ConvCodes::new(
                (0..graph.len())
                    .map(|i| {
                        model
                            .conv_params(i)
                            .map(|(w, _)| quantize_conv_weights(&graph, i, w).unwrap())
                    })
                    .collect(),
            );
            let per_layer = codes(&model, &inputs).unwrap();
            let seq = codes_sequential(&model, &inputs).unwrap();
            for i in 0..graph.len() {
                assert_eq!(
                    seq.get(i).map(|c| c.1),
                    per_layer.get(i).map(|c| c.1),
                    "grid"
                );
            }
            let (en, ep, es) = (
                network_error(&model, &nearest, &inputs),
                network_error(&model, &per_layer, &inputs),
                network_error(&model, &seq, &inputs),
            );
            eprintln!("{arch:?}: nearest {en:e}, GPTQ {ep:e}, sequential {es:e}");
            assert!(
                es < ep && ep < en,
                "{arch:?}: nearest {en:e}, GPTQ {ep:e}, sequential {es:e}"
            );
        }
    }

    /// A calibration set whose tensors would not fit [`MAX_SEQUENTIAL_BYTES`] is refused
    /// with one line before any forward pass; the peak it counts is at least the largest
    /// node's input and output.
    #[test]
    fn sequential_gptq_refuses_what_it_cannot_hold() {
        let graph = Graph::new(NetSpec::new(Arch::GgCnn2, 1, 8, 32, 32)).unwrap();
        let model = FloatModel::new(graph, &StateDict::random(&graph, 5)).unwrap();
        let peak = peak_live_values(&graph);
        for n in graph.nodes() {
            let io: usize = n.inputs().iter().map(|&t| graph.shape(t).len()).sum();
            assert!(peak >= io + n.out_shape.len(), "{}", n.label);
        }
        let images = MAX_SEQUENTIAL_BYTES / (8 * peak) + 1;
        let inputs = vec![Tensor::zeros(graph.input_shape()); images];
        let err = codes_sequential(&model, &inputs).unwrap_err().to_string();
        assert!(
            err.contains("sequential GPTQ") && err.contains(&format!("{images} images")),
            "{err}"
        );
        assert!(!err.contains('\n'));
        // An input of another shape is refused, not read out of bounds.
        let small = Tensor::zeros(Shape::new(1, 16, 16));
        let err = codes_sequential(&model, &[small]).unwrap_err().to_string();
        assert!(err.contains("calibration input of shape"), "{err}");
    }

    /// The codes do not depend on the threads: one thread and the default pool give the same.
    #[test]
    fn codes_are_the_same_on_any_number_of_threads() {
        let graph = Graph::new(NetSpec::new(Arch::GgCnn2, 1, 8, 32, 32)).unwrap();
        let model = FloatModel::new(graph, &StateDict::random(&graph, 5)).unwrap();
        let inputs: Vec<Tensor> = (0..6)
            .map(|s| Tensor::random(graph.input_shape(), s, -1.0, 1.0))
            .collect();
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| codes(&model, &inputs).unwrap());
        let many = rayon::ThreadPoolBuilder::new()
            .num_threads(4)
            .build()
            .unwrap()
            .install(|| codes(&model, &inputs).unwrap());
        assert_eq!(one, many);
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
