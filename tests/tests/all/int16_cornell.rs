//! Int16 activations (issue 23) on the 50 real Cornell images of `../shared/cornell`: the four
//! networks quantized as `quantize --precision int16` and `--precision auto` do it
//! (calibrated on the 50 images, the default MSE method for the int8 tensors), scored against
//! the float reference with the rectangle metric (top-1 grasp) and the top-1 agreement. Every
//! count is the README's int16 table's figure; the bounds are checked where they
//! hold, and the figures that miss them are pinned as stated there (see the README).
//!
//! `#[ignore]`d (minutes: the int16 kernels are the host's scalar reference); CI runs them in
//! its heavy step, but for `auto_on_cornell` (12 minutes since `auto` measures on all 50
//! images) and the weight studies. Run with `--nocapture` to see the measured figures.

use std::path::Path;

use eca_grasp_tests::{compare_int8, shared_dir, workspace_root, Comparison};
use quantize_tool::calibrate::{calibrate, DEFAULT_METHOD};
use quantize_tool::cornell::{self, Prepared};
use quantize_tool::eval::load_float_model;
use quantize_tool::precision::{all_int16, arena_bytes, blob_for, choose_auto};
use quantize_tool::schedule::Schedule;

/// One network's stated figures.
pub(crate) struct Net {
    pub(crate) name: &'static str,
    /// The weights: in `../shared` (`shared`) or in the repository.
    weights: &'static str,
    shared: bool,
    pub(crate) channels: usize,
    pub(crate) size: usize,
    pub(crate) float_correct: usize,
    /// `--precision int16`: (correct, agreeing images) of 50.
    int16: (usize, usize),
    /// `--precision auto` with the default budget: (correct, agreeing images, int16 tensors).
    auto: (usize, usize, usize),
}

pub(crate) const NETS: [Net; 4] = [
    Net {
        name: "ECA-GraspNet C=16",
        weights: "models/eca-graspnet-c16.safetensors",
        shared: false,
        channels: 4,
        size: 224,
        float_correct: 43,
        int16: (44, 50),
        auto: (44, 50, 26),
    },
    Net {
        name: "GR-ConvNet3",
        weights: "models/grconvnet3_cornell_rgbd_ch16.safetensors",
        shared: true,
        channels: 4,
        size: 224,
        float_correct: 41,
        int16: (41, 50),
        auto: (42, 49, 22),
    },
    Net {
        name: "GG-CNN",
        weights: "models/ggcnn_cornell_depth.safetensors",
        shared: true,
        channels: 1,
        size: 300,
        float_correct: 32,
        int16: (31, 50),
        auto: (31, 50, 10),
    },
    Net {
        name: "GG-CNN2",
        weights: "models/ggcnn2_cornell_depth.safetensors",
        shared: true,
        channels: 1,
        size: 300,
        float_correct: 22,
        int16: (21, 48),
        auto: (22, 48, 12),
    },
];

/// The bound for every tensor int16: top-1 agreement of at least 0.99 (50 of 50).
const INT16_MIN_AGREE: usize = 50;
/// The bound for `auto`: at least 0.98 (49 of 50) and the float model's accuracy.
const AUTO_MIN_AGREE: usize = 49;
/// Calibration inputs `auto` measures each group's output error on (the CLI's bound: all 50 here).
const AUTO_INPUTS: usize = quantize_tool::precision::AUTO_INPUTS;

impl Net {
    /// The weights' file: in `shared` or in the repository.
    pub(crate) fn weights_in(&self, shared: &Path) -> std::path::PathBuf {
        if self.shared {
            shared.join(self.weights)
        } else {
            workspace_root().join(self.weights)
        }
    }
}

pub(crate) fn prepared(shared: &Path, channels: usize, size: usize) -> Vec<Prepared> {
    let samples = cornell::discover(&shared.join("cornell")).expect("discover Cornell samples");
    assert_eq!(samples.len(), 50, "../shared/cornell holds the 50 images");
    samples
        .iter()
        .map(|s| cornell::load_input(s, channels, size).expect("load a Cornell sample"))
        .collect()
}

fn report(name: &str, what: &str, cmp: &Comparison) {
    eprintln!(
        "{name} {what}: float {}/{}, runtime {}/{}, top-1 agreement {}/{}",
        cmp.float_correct, cmp.images, cmp.int8_correct, cmp.images, cmp.agree, cmp.images
    );
}

fn run(auto: bool) {
    let Some(shared) = shared_dir(if auto {
        "int16_cornell auto"
    } else {
        "int16_cornell"
    }) else {
        return;
    };
    let mut missed = Vec::new();
    for net in NETS {
        let weights = net.weights_in(&shared);
        let model = load_float_model(&weights, None, net.size).expect("load the model");
        let graph = *model.graph();
        let prep = prepared(&shared, net.channels, net.size);
        let inputs: Vec<_> = prep.iter().map(|p| p.input.clone()).collect();
        let obs = calibrate(&model, &inputs).expect("calibrate");
        let (precisions, label) = if auto {
            let budget = arena_bytes(&graph, &[]) / 2 * 3;
            let (p, c) = choose_auto(
                &model,
                &obs,
                DEFAULT_METHOD,
                &inputs,
                (Schedule::Tensors, budget),
                AUTO_INPUTS,
            )
            .expect("auto");
            assert!(c.arena_bytes <= budget);
            (p, "auto")
        } else {
            (all_int16(&graph), "int16")
        };
        let blob =
            blob_for(&model, &obs, DEFAULT_METHOD, &precisions, "int16_cornell").expect("quantize");
        let cmp = compare_int8(&model, &blob, &prep).expect("compare with float");
        report(net.name, label, &cmp);
        assert_eq!(cmp.float_correct, net.float_correct, "{}", net.name);
        let wide = precisions
            .iter()
            .filter(|&&p| p == eca_grasp::kernels::Precision::Int16)
            .count();
        if auto {
            let (correct, agree, tensors) = net.auto;
            eprintln!("{} auto: {wide} int16 tensors", net.name);
            assert_eq!(
                (cmp.int8_correct, cmp.agree, wide),
                (correct, agree, tensors),
                "{}: auto's figures differ from the README's",
                net.name
            );
            if cmp.agree < AUTO_MIN_AGREE || cmp.int8_correct < net.float_correct {
                missed.push(net.name);
            }
        } else {
            assert_eq!(
                (cmp.int8_correct, cmp.agree),
                net.int16,
                "{}: int16's figures differ from the README's",
                net.name
            );
            if cmp.agree < INT16_MIN_AGREE {
                missed.push(net.name);
            }
        }
    }
    eprintln!("below the issue's bound (as the README states): {missed:?}");
}

#[test]
#[ignore]
fn every_tensor_int16_on_cornell() {
    run(false);
}

#[test]
#[ignore]
fn auto_on_cornell() {
    run(true);
}

/// `sd0` with every convolution's and ECA's weights on the blob's int8 grid (per output
/// channel, symmetric, `max |w| / 127`; ECA's one scale), each code `round(w / scale)` by
/// `round` (nearest, or another rounding of the same grid), the rest as they are.
fn weights_on_int8_grid(
    graph: &eca_grasp::graph::Graph,
    sd0: &eca_grasp::float_ref::StateDict,
    round: &mut dyn FnMut(f32) -> f32,
) -> eca_grasp::float_ref::StateDict {
    use eca_grasp::graph::Op;
    let mut sd = sd0.clone();
    let mut fake_quant = |data: &mut [f32], groups: Vec<Vec<usize>>| {
        for g in groups {
            let m = g.iter().fold(0f32, |m, &i| m.max(data[i].abs()));
            let s = if m > 0.0 { m / 127.0 } else { 1.0 };
            for i in g {
                data[i] = round(data[i] / s).clamp(-127.0, 127.0) * s;
            }
        }
    };
    for n in graph.nodes() {
        match n.op {
            Op::Conv { name, spec, .. } => {
                let e = sd.get_mut(&format!("{name}.weight")).expect("conv weight");
                let kk = spec.k * spec.k;
                let of = |i: usize| {
                    if spec.transposed {
                        (i / kk) % spec.out_c
                    } else {
                        i / (kk * spec.in_c)
                    }
                };
                let mut groups = vec![Vec::new(); spec.out_c];
                for i in 0..e.data.len() {
                    groups[of(i)].push(i);
                }
                fake_quant(&mut e.data, groups);
            }
            Op::Eca { name, .. } => {
                let e = sd
                    .get_mut(&format!("{name}.conv.weight"))
                    .expect("eca weight");
                let n = e.data.len();
                fake_quant(&mut e.data, vec![(0..n).collect()]);
            }
            _ => {}
        }
    }
    sd
}

/// What limits int16: the float reference with one error source at a time, against the float
/// reference. (a) Only the weights int8 (per output channel, symmetric, as the blob stores
/// them; quantizing before or after the BatchNorm fold gives the same codes), activations
/// float; (b) only the input frame int8 (the calibration's MSE parameters). The README states
/// the agreeing images of 50 and names the disagreeing images.
#[test]
#[ignore]
fn error_sources_on_cornell() {
    use eca_grasp::float_ref::FloatModel;
    use quantize_tool::eval::{decode_float, top1_agree};
    // (weights only, input only): agreeing images, as the README states them.
    const STATED: [(usize, usize); 4] = [(50, 50), (50, 49), (50, 49), (48, 49)];
    let Some(shared) = shared_dir("int16_cornell error sources") else {
        return;
    };
    for (net, stated) in NETS.iter().zip(STATED) {
        let path = net.weights_in(&shared);
        let sd0 = quantize_tool::weights::load_state_dict(&path).expect("weights");
        let model = load_float_model(&path, None, net.size).expect("load the model");
        let graph = *model.graph();
        let sd = weights_on_int8_grid(&graph, &sd0, &mut |v| v.round());
        let weights_int8 = FloatModel::new(graph, &sd).expect("fake-quantized model");
        let prep = prepared(&shared, net.channels, net.size);
        let inputs: Vec<_> = prep.iter().map(|p| p.input.clone()).collect();
        let q0 = calibrate(&model, &inputs)
            .expect("calibrate")
            .qparams(0, DEFAULT_METHOD);
        let (mut agree_w, mut agree_in) = (0, 0);
        for (p, s) in prep
            .iter()
            .zip(cornell::discover(&shared.join("cornell")).unwrap())
        {
            let f = decode_float(&model.forward(&p.input).unwrap()).unwrap();
            let w = decode_float(&weights_int8.forward(&p.input).unwrap()).unwrap();
            let mut x = p.input.clone();
            for v in x.data.iter_mut() {
                *v = q0.dequantize(q0.quantize(*v));
            }
            let i = decode_float(&model.forward(&x).unwrap()).unwrap();
            for (what, ok, n) in [
                ("weights", top1_agree(&f, &w), &mut agree_w),
                ("input", top1_agree(&f, &i), &mut agree_in),
            ] {
                *n += ok as usize;
                if !ok {
                    eprintln!(
                        "{}: int8 {what} alone moves the grasp of {}",
                        net.name, s.stem
                    );
                }
            }
        }
        eprintln!(
            "{}: agreement with int8 weights alone {agree_w}/50, with an int8 input alone {agree_in}/50",
            net.name
        );
        assert_eq!((agree_w, agree_in), stated, "{}", net.name);
    }
}

/// One network's float reference on the 50 images, for the studies that change one thing
/// of it: its state dict, model, inputs and top-1 grasps.
struct FloatStudy {
    sd0: eca_grasp::float_ref::StateDict,
    model: eca_grasp::float_ref::FloatModel,
    inputs: Vec<eca_grasp::float_ref::Tensor>,
    float: Vec<Vec<eca_grasp::grasp::Grasp>>,
}

impl FloatStudy {
    fn new(net: &Net, shared: &Path) -> Self {
        let path = net.weights_in(shared);
        let sd0 = quantize_tool::weights::load_state_dict(&path).expect("weights");
        let model = load_float_model(&path, None, net.size).expect("load the model");
        let inputs: Vec<_> = prepared(shared, net.channels, net.size)
            .into_iter()
            .map(|p| p.input)
            .collect();
        let float = inputs
            .iter()
            .map(|x| quantize_tool::eval::decode_float(&model.forward(x).unwrap()).unwrap())
            .collect();
        FloatStudy {
            sd0,
            model,
            inputs,
            float,
        }
    }

    fn graph(&self) -> eca_grasp::graph::Graph {
        *self.model.graph()
    }

    /// The top-1 grasps of the float model of `sd` on each image.
    fn grasps(&self, sd: &eca_grasp::float_ref::StateDict) -> Vec<Vec<eca_grasp::grasp::Grasp>> {
        let m = eca_grasp::float_ref::FloatModel::new(self.graph(), sd).expect("model");
        self.inputs
            .iter()
            .map(|x| quantize_tool::eval::decode_float(&m.forward(x).unwrap()).unwrap())
            .collect()
    }

    /// The signal-to-error ratio (dB) of the four heads of the float model of `sd` against
    /// the float model's, over the images.
    fn heads_sqnr_db(&self, sd: &eca_grasp::float_ref::StateDict) -> f64 {
        let m = eca_grasp::float_ref::FloatModel::new(self.graph(), sd).expect("model");
        let (mut signal, mut noise) = (0f64, 0f64);
        for x in &self.inputs {
            let (a, b) = (self.model.forward(x).unwrap(), m.forward(x).unwrap());
            for (u, v) in [
                (a.pos, b.pos),
                (a.cos, b.cos),
                (a.sin, b.sin),
                (a.width, b.width),
            ] {
                for (p, q) in u.data.iter().zip(&v.data) {
                    signal += (*p as f64).powi(2);
                    noise += ((p - q) as f64).powi(2);
                }
            }
        }
        10.0 * (signal / noise).log10()
    }

    /// For each image, whether the float model of `sd` picks the float model's top-1 grasp.
    fn agreeing(&self, sd: &eca_grasp::float_ref::StateDict) -> Vec<bool> {
        self.grasps(sd)
            .iter()
            .zip(&self.float)
            .map(|(g, f)| quantize_tool::eval::top1_agree(f, g))
            .collect()
    }
}

/// How much of GG-CNN2's last 0.04 of agreement is its weights' rounding: the float reference
/// with its weights on the int8 grid (activations float), rounded to nearest (the blob's
/// codes) and by [`ROUNDINGS`] seeded stochastic roundings of the same grid (each code
/// rounded up with the probability of its fraction: another int8 weight set of the same
/// scales, as close to the float weights). For each network it prints the images that any
/// rounding moves and in how many of the roundings.
#[test]
#[ignore]
fn weight_roundings_on_cornell() {
    use eca_grasp::rng::Rng;
    const ROUNDINGS: usize = 12;
    // (nearest, fewest and most agreeing images over the stochastic roundings), as the
    // README states them.
    const STATED: [(usize, usize, usize); 4] =
        [(50, 46, 50), (50, 48, 50), (50, 46, 49), (48, 44, 49)];
    let Some(shared) = shared_dir("int16_cornell weight roundings") else {
        return;
    };
    let samples = cornell::discover(&shared.join("cornell")).unwrap();
    for (net, stated) in NETS.iter().zip(STATED) {
        let st = FloatStudy::new(net, &shared);
        let (graph, sd0) = (st.graph(), &st.sd0);
        let agreeing = |sd: &eca_grasp::float_ref::StateDict| st.agreeing(sd);
        let nearest = agreeing(&weights_on_int8_grid(&graph, sd0, &mut |v| v.round()));
        let mut rng = Rng::new(0x5eed_0023);
        let mut counts = vec![0usize; st.inputs.len()];
        let mut totals = Vec::new();
        for _ in 0..ROUNDINGS {
            let mut stochastic = |v: f32| {
                let f = v.floor();
                if (rng.unit() as f32) < v - f {
                    f + 1.0
                } else {
                    f
                }
            };
            let a = agreeing(&weights_on_int8_grid(&graph, sd0, &mut stochastic));
            totals.push(a.iter().filter(|&&x| x).count());
            for (c, x) in counts.iter_mut().zip(a) {
                *c += x as usize;
            }
        }
        for (i, s) in samples.iter().enumerate() {
            if counts[i] < ROUNDINGS || !nearest[i] {
                eprintln!(
                    "{}: {} agrees with nearest rounding: {}, in {}/{ROUNDINGS} stochastic roundings",
                    net.name, s.stem, nearest[i], counts[i]
                );
            }
        }
        let nearest = nearest.iter().filter(|&&x| x).count();
        eprintln!(
            "{}: nearest {nearest}/50; stochastic roundings {totals:?}",
            net.name
        );
        let (lo, hi) = (totals.iter().min().unwrap(), totals.iter().max().unwrap());
        assert_eq!((nearest, *lo, *hi), stated, "{}", net.name);
    }
}

/// Per input channel and tap, the mean over the output pixels of the input value that tap
/// reads (zero where it reads padding), index `i * k * k + t`: with these, a convolution's
/// mean output per channel is exactly `bias + sum_i,t w[o, i, t] * m[i * k * k + t]`.
fn tap_means(
    spec: &eca_grasp::graph::ConvSpec,
    x: &eca_grasp::float_ref::Tensor,
    out: eca_grasp::graph::Shape,
) -> Vec<f64> {
    let (k, s, p, d) = (
        spec.k as isize,
        spec.stride as isize,
        spec.pad as isize,
        spec.dilation as isize,
    );
    let (ih, iw) = (x.shape.h as isize, x.shape.w as isize);
    let (oh, ow) = (out.h as isize, out.w as isize);
    let mut m = vec![0f64; spec.in_c * (k * k) as usize];
    for i in 0..spec.in_c {
        let plane = x.plane(i);
        for ky in 0..k {
            for kx in 0..k {
                let mut sum = 0f64;
                if spec.transposed {
                    for iy in 0..ih {
                        let oy = iy * s - p + ky;
                        if !(0..oh).contains(&oy) {
                            continue;
                        }
                        for ix in 0..iw {
                            let ox = ix * s - p + kx;
                            if (0..ow).contains(&ox) {
                                sum += plane[(iy * iw + ix) as usize] as f64;
                            }
                        }
                    }
                } else {
                    for oy in 0..oh {
                        let iy = oy * s - p + ky * d;
                        if !(0..ih).contains(&iy) {
                            continue;
                        }
                        for ox in 0..ow {
                            let ix = ox * s - p + kx * d;
                            if (0..iw).contains(&ix) {
                                sum += plane[(iy * iw + ix) as usize] as f64;
                            }
                        }
                    }
                }
                m[i * (k * k) as usize + (ky * k + kx) as usize] = sum / (oh * ow) as f64;
            }
        }
    }
    m
}

/// Bias correction (Nagel et al. 2019, "empirical"): `sd_q` (weights on the int8 grid) with
/// each convolution's bias moved by the mean output change its weights' rounding causes on
/// the float model's activations of `inputs`, so that every channel's mean output is the float
/// model's again.
fn bias_corrected(
    model: &eca_grasp::float_ref::FloatModel,
    sd_q: &eca_grasp::float_ref::StateDict,
    inputs: &[eca_grasp::float_ref::Tensor],
) -> eca_grasp::float_ref::StateDict {
    use eca_grasp::float_ref::FloatModel;
    use eca_grasp::graph::Op;
    let graph = *model.graph();
    let model_q = FloatModel::new(graph, sd_q).expect("model on the int8 grid");
    let mut sums: Vec<Vec<f64>> = graph
        .nodes()
        .iter()
        .map(|n| match n.op {
            Op::Conv { spec, .. } => vec![0.0; spec.in_c * spec.k * spec.k],
            _ => Vec::new(),
        })
        .collect();
    for x in inputs {
        let all = model.forward_all(x).expect("forward");
        for (i, n) in graph.nodes().iter().enumerate() {
            if let Op::Conv { spec, .. } = n.op {
                for (a, b) in
                    sums[i]
                        .iter_mut()
                        .zip(tap_means(&spec, &all[n.inputs[0]], n.out_shape))
                {
                    *a += b / inputs.len() as f64;
                }
            }
        }
    }
    let mut sd = sd_q.clone();
    for (i, n) in graph.nodes().iter().enumerate() {
        if let Op::Conv { name, bn, spec, .. } = n.op {
            let (wf, _) = model.conv_params(i).unwrap();
            let (wq, _) = model_q.conv_params(i).unwrap();
            let kk = spec.k * spec.k;
            let mut delta = vec![0f64; spec.out_c];
            for (j, (f, q)) in wf.iter().zip(wq).enumerate() {
                let (o, i_c, t) = if spec.transposed {
                    ((j / kk) % spec.out_c, j / (kk * spec.out_c), j % kk)
                } else {
                    (j / (kk * spec.in_c), (j / kk) % spec.in_c, j % kk)
                };
                delta[o] += (*f as f64 - *q as f64) * sums[i][i_c * kk + t];
            }
            let key = match bn {
                Some(bn) => format!("{bn}.bias"),
                None => format!("{name}.bias"),
            };
            let e = sd.get_mut(&key).expect("bias");
            for (b, d) in e.data.iter_mut().zip(delta) {
                *b += d as f32;
            }
        }
    }
    sd
}

/// Whether bias correction lifts the int8 weights' agreement: the float reference with its
/// weights on the int8 grid (nearest, the blob's codes; activations float), without and with
/// [`bias_corrected`] (calibrated on the 50 images, as the README's tables are), against the
/// float reference. For every image a rounding moves it prints both grasps and the range of
/// the float model's raw angles around its grasp.
#[test]
#[ignore]
fn bias_correction_on_cornell() {
    // (nearest, bias-corrected): agreeing images, as the README states them.
    const STATED: [(usize, usize); 4] = [(50, 50), (50, 50), (50, 50), (48, 46)];
    let Some(shared) = shared_dir("int16_cornell bias correction") else {
        return;
    };
    let samples = cornell::discover(&shared.join("cornell")).unwrap();
    for (net, stated) in NETS.iter().zip(STATED) {
        let st = FloatStudy::new(net, &shared);
        let agree = |sd: &eca_grasp::float_ref::StateDict, what: &str| -> usize {
            let grasps = st.grasps(sd);
            let agreeing = st.agreeing(sd);
            for (i, s) in samples.iter().enumerate().filter(|(i, _)| !agreeing[*i]) {
                let (f, g) = (st.float[i].first(), grasps[i].first());
                eprintln!(
                    "{}: {what} moves {}: float {} -> {}; float raw angles near it {:.1?}",
                    net.name,
                    s.stem,
                    show(f),
                    show(g),
                    f.map(|a| raw_angle_range(&st.model, &st.inputs[i], a))
                );
            }
            agreeing.iter().filter(|&&a| a).count()
        };
        let sd_q = weights_on_int8_grid(&st.graph(), &st.sd0, &mut |v| v.round());
        let nearest = agree(&sd_q, "nearest");
        let corrected = agree(
            &bias_corrected(&st.model, &sd_q, &st.inputs),
            "bias-corrected",
        );
        eprintln!(
            "{}: nearest {nearest}/50, bias-corrected {corrected}/50",
            net.name
        );
        assert_eq!((nearest, corrected), stated, "{}", net.name);
    }
}

/// A grasp in one line.
fn show(a: Option<&eca_grasp::grasp::Grasp>) -> String {
    a.map_or("none".to_string(), |a| {
        format!(
            "(row {:.0}, col {:.0}, {:.1} deg, length {:.1}, width {:.1}, quality {:.4})",
            a.row,
            a.col,
            a.angle.to_degrees(),
            a.length,
            a.width,
            a.quality
        )
    })
}

/// The range of the float model's raw angles (`atan2(sin, cos) / 2`, degrees) within 6 pixels
/// (3 sigma of the angle smoothing) of grasp `a`: whether the smoothing window straddles the
/// +-90 degree wrap.
fn raw_angle_range(
    model: &eca_grasp::float_ref::FloatModel,
    x: &eca_grasp::float_ref::Tensor,
    a: &eca_grasp::grasp::Grasp,
) -> (f32, f32) {
    let out = model.forward(x).unwrap();
    let sh = out.cos.shape;
    let (r0, c0) = (a.row as isize, a.col as isize);
    let (mut lo, mut hi) = (f32::MAX, f32::MIN);
    for r in (r0 - 6).max(0)..(r0 + 7).min(sh.h as isize) {
        for c in (c0 - 6).max(0)..(c0 + 7).min(sh.w as isize) {
            let i = r as usize * sh.w + c as usize;
            let v = out.sin.data[i].atan2(out.cos.data[i]).to_degrees() / 2.0;
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    (lo, hi)
}

/// `sd0` with every convolution's weights on the int8 grid at `codes` (those `quantize
/// --weight-rounding gptq` chooses, [`quantize_tool::gptq::codes`]; unfolded from the
/// BatchNorm the model folds), ECA's rounded to nearest, the rest as they are.
fn gptq_weights(
    model: &eca_grasp::float_ref::FloatModel,
    sd0: &eca_grasp::float_ref::StateDict,
    codes: &quantize_tool::blob_build::ConvCodes,
) -> eca_grasp::float_ref::StateDict {
    use eca_grasp::graph::Op;
    let graph = *model.graph();
    let mut sd = weights_on_int8_grid(&graph, sd0, &mut |v| v.round());
    for (i, n) in graph.nodes().iter().enumerate() {
        let Op::Conv { name, bn, spec, .. } = n.op else {
            continue;
        };
        let (q, scales) = codes.get(i).expect("codes of a convolution");
        // The BatchNorm scale the model folds into output channel o.
        let fold = |o: usize| -> f64 {
            bn.map_or(1.0, |bn| {
                let f = |k: &str| sd0.get(&format!("{bn}.{k}")).unwrap().data[o] as f64;
                f("weight") / (f("running_var") + eca_grasp::float_ref::BN_EPS).sqrt()
            })
        };
        sd.get_mut(&format!("{name}.weight")).unwrap().data =
            quantize_tool::gptq::from_codes(&spec, q, |o, c| {
                (c as f64 * scales[o] as f64 / fold(o)) as f32
            });
    }
    sd
}

/// Whether GPTQ's choice of codes on the same int8 grid (`--weight-rounding gptq`, chosen on
/// the 50 images) lifts the int8 weights' agreement (activations float), against nearest
/// rounding, and sequential GPTQ's (`--weight-rounding gptq-sequential`); with the four
/// heads' signal-to-error ratio against the float model's over the 50 images.
#[test]
#[ignore]
fn gptq_weights_on_cornell() {
    // (nearest, GPTQ, sequential GPTQ): agreeing images, and the heads' SQNR in dB, as the
    // README states them (to 0.01 dB).
    const STATED: [(usize, usize, usize); 4] =
        [(50, 50, 50), (50, 50, 50), (50, 49, 49), (48, 49, 49)];
    const SQNR_DB: [[f64; 3]; 4] = [
        [42.21, 51.64, 51.79],
        [51.97, 61.42, 62.37],
        [44.19, 49.94, 48.78],
        [41.97, 51.96, 53.35],
    ];
    let Some(shared) = shared_dir("int16_cornell gptq") else {
        return;
    };
    for ((net, stated), sqnr) in NETS.iter().zip(STATED).zip(SQNR_DB) {
        let st = FloatStudy::new(net, &shared);
        let count = |a: Vec<bool>| a.iter().filter(|&&x| x).count();
        let nearest = count(
            st.agreeing(&weights_on_int8_grid(&st.graph(), &st.sd0, &mut |v| {
                v.round()
            })),
        );
        let near_sd = weights_on_int8_grid(&st.graph(), &st.sd0, &mut |v| v.round());
        let codes = quantize_tool::gptq::codes(&st.model, &st.inputs).expect("GPTQ codes");
        let gptq_sd = gptq_weights(&st.model, &st.sd0, &codes);
        let gptq = count(st.agreeing(&gptq_sd));
        let seq = quantize_tool::gptq::codes_sequential(&st.model, &st.inputs).expect("codes");
        let seq_sd = gptq_weights(&st.model, &st.sd0, &seq);
        let sequential = count(st.agreeing(&seq_sd));
        let db = [&near_sd, &gptq_sd, &seq_sd].map(|sd| st.heads_sqnr_db(sd));
        eprintln!(
            "{}: nearest {nearest}/50, GPTQ {gptq}/50, sequential GPTQ {sequential}/50; heads' SQNR {:.2} / {:.2} / {:.2} dB",
            net.name, db[0], db[1], db[2]
        );
        assert_eq!((nearest, gptq, sequential), stated, "{}", net.name);
        for (got, want) in db.iter().zip(sqnr) {
            assert!(
                (got - want).abs() < 0.006,
                "{}: {db:?} against {sqnr:?}",
                net.name
            );
        }
    }
}
