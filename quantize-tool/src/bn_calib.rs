//! Trained-like activation ranges for a random-weight model: every BatchNorm's running
//! statistics measured on real forward passes ([`calibrate_batchnorm`]), and an output
//! head rescaled to a trained model's range ([`set_head_range`]). Generated scenes
//! ([`crate::synth`]) are the usual inputs. This is BatchNorm calibration of the float
//! model, not the int8 activation calibration of [`crate::calibrate`].

use anyhow::{bail, Context, Result};
use eca_grasp::float_ref::{conv2d, FloatModel, StateDict, Tensor};
use eca_grasp::graph::{Graph, Head, Op};

/// Smallest running variance written by [`calibrate_batchnorm`] (a channel that is constant
/// over the inputs would otherwise be scaled by `1 / sqrt(eps)`).
pub const MIN_RUNNING_VAR: f32 = 1e-4;

/// Sets every BatchNorm's running statistics of `sd` from real forward passes over `inputs`,
/// so that a random-weight model has the activation ranges of a trained one: in execution
/// order, each BatchNorm's `running_mean` / `running_var` become the per-channel mean and
/// (population) variance of its convolution's output (before BatchNorm) over all pixels of
/// all inputs, with the BatchNorms before it already set. Each BatchNorm then normalises its
/// channels to mean `beta` and deviation `gamma` on these inputs, as training-mode statistics
/// do. Costs one forward pass per input per BatchNorm.
pub fn calibrate_batchnorm(graph: &Graph, sd: &mut StateDict, inputs: &[Tensor]) -> Result<()> {
    if inputs.is_empty() {
        bail!("no input to set BatchNorm statistics from");
    }
    for node in graph.nodes() {
        let Op::Conv {
            name,
            bn: Some(bn),
            spec,
            ..
        } = node.op
        else {
            continue;
        };
        let model = FloatModel::new(*graph, sd)?;
        let weight = sd
            .get(&format!("{name}.weight"))
            .with_context(|| format!("{name}.weight"))?
            .data
            .clone();
        let bias = sd
            .get(&format!("{name}.bias"))
            .with_context(|| format!("{name}.bias"))?
            .data
            .clone();
        let c = spec.out_c;
        let (mut sum, mut sq, mut n) = (vec![0f64; c], vec![0f64; c], 0usize);
        for input in inputs {
            let mut conv_in = None;
            let want = node.inputs[0];
            model.forward_with(input, |t, x| {
                if t == want && conv_in.is_none() {
                    conv_in = Some(x.clone());
                }
            })?;
            let conv_in = conv_in.context("convolution input not produced")?;
            let pre = conv2d(&spec, &conv_in, &weight, &bias, false)?;
            let hw = pre.shape.h * pre.shape.w;
            for ch in 0..c {
                for &v in pre.plane(ch) {
                    sum[ch] += v as f64;
                    sq[ch] += (v as f64) * (v as f64);
                }
            }
            n += hw;
        }
        let mean: Vec<f32> = sum.iter().map(|s| (s / n as f64) as f32).collect();
        let var: Vec<f32> = (0..c)
            .map(|ch| {
                let m = sum[ch] / n as f64;
                ((sq[ch] / n as f64 - m * m).max(0.0) as f32).max(MIN_RUNNING_VAR)
            })
            .collect();
        sd.insert(format!("{bn}.running_mean"), vec![c], mean)?;
        sd.insert(format!("{bn}.running_var"), vec![c], var)?;
    }
    Ok(())
}

/// Rescales output head `head` of `sd` (a convolution without BatchNorm) so that its output
/// over all pixels of `inputs` has mean `mean` and standard deviation `std`: weights times
/// `std / s`, bias `(b - m) * std / s + mean`, with `m`, `s` the measured mean and deviation.
/// A random-weight model's width head otherwise spans hundreds of pixels either side of
/// zero, where a trained one gives openings of tens of pixels (`width * 150`).
pub fn set_head_range(
    graph: &Graph,
    sd: &mut StateDict,
    inputs: &[Tensor],
    head: Head,
    mean: f32,
    std: f32,
) -> Result<()> {
    if inputs.is_empty() {
        bail!("no input to measure the {} head on", head.name());
    }
    let model = FloatModel::new(*graph, sd)?;
    let (mut s1, mut s2, mut n) = (0f64, 0f64, 0usize);
    for input in inputs {
        let out = model.forward(input)?;
        for &v in &out.get(head).data {
            s1 += v as f64;
            s2 += (v as f64) * (v as f64);
            n += 1;
        }
    }
    let m = s1 / n as f64;
    let sd_out = (s2 / n as f64 - m * m).max(0.0).sqrt();
    if sd_out < 1e-12 {
        bail!("the {} head is constant on these inputs", head.name());
    }
    let k = std as f64 / sd_out;
    let name = head.name();
    for field in ["weight", "bias"] {
        let key = format!("{name}.{field}");
        let e = sd.get_mut(&key).with_context(|| key.clone())?;
        for v in &mut e.data {
            *v = if field == "weight" {
                (*v as f64 * k) as f32
            } else {
                ((*v as f64 - m) * k + mean as f64) as f32
            };
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{scene_inputs, scenes};

    #[test]
    fn batchnorm_statistics_come_from_the_inputs() {
        use eca_grasp::graph::{Arch, NetSpec};
        let g = Graph::new(NetSpec::new(Arch::GrConvNet3, 4, 4, 32, 32)).unwrap();
        let mut sd = StateDict::random(&g, 3);
        let inputs = scene_inputs(&scenes(2, 9), 4, 32).unwrap();
        calibrate_batchnorm(&g, &mut sd, &inputs).unwrap();
        set_head_range(&g, &mut sd, &inputs, Head::Width, 0.3, 0.1).unwrap();
        let model = FloatModel::new(g, &sd).unwrap();
        // res1.bn2 has no ReLU: its output is what BatchNorm made of the measured statistics,
        // per channel mean beta and deviation gamma over these inputs.
        let t = g.tensor_by_label("res1.bn2").unwrap();
        let c = g.shape(t).c;
        let (mut s1, mut s2, mut n) = (vec![0f64; c], vec![0f64; c], 0usize);
        let (mut w1, mut w2, mut wn) = (0f64, 0f64, 0usize);
        for x in &inputs {
            let all = model.forward_all(x).unwrap();
            for ch in 0..c {
                for &v in all[t].plane(ch) {
                    s1[ch] += v as f64;
                    s2[ch] += (v as f64).powi(2);
                }
            }
            n += g.shape(t).h * g.shape(t).w;
            for &v in &all[g.outputs()[3]].data {
                w1 += v as f64;
                w2 += (v as f64).powi(2);
                wn += 1;
            }
        }
        let gamma = &sd.get("res1.bn2.weight").unwrap().data;
        let beta = &sd.get("res1.bn2.bias").unwrap().data;
        for ch in 0..c {
            let m = s1[ch] / n as f64;
            let sdv = (s2[ch] / n as f64 - m * m).sqrt();
            assert!(
                (m - beta[ch] as f64).abs() < 1e-3,
                "channel {ch}: mean {m} vs {}",
                beta[ch]
            );
            assert!(
                (sdv - gamma[ch] as f64).abs() < 1e-3,
                "channel {ch}: deviation {sdv} vs {}",
                gamma[ch]
            );
        }
        let m = w1 / wn as f64;
        let sdv = (w2 / wn as f64 - m * m).sqrt();
        assert!(
            (m - 0.3).abs() < 1e-4 && (sdv - 0.1).abs() < 1e-4,
            "width head {m} +- {sdv}"
        );
        assert!(calibrate_batchnorm(&g, &mut sd, &[]).is_err());
    }
}
