//! exploratory
use eca_grasp::graph::{Arch, Head};
use eca_grasp_tests::{compare_int8, synthetic_model};
use quantize_tool::calibrate::Method;
use quantize_tool::pipeline::quantize_model;
use std::time::Instant;

fn run(arch: Arch, c: usize, size: usize, seed: u64, n: (usize, usize, usize)) {
    let t0 = Instant::now();
    let m = synthetic_model(arch, c, size, seed, n).unwrap();
    let t1 = t0.elapsed();
    let (blob, layers) = quantize_model(&m.model, &m.calib, Method::Percentile(99.99), "synthetic").unwrap();
    let t2 = t0.elapsed();
    let cmp = compare_int8(&m.model, &blob, &m.eval).unwrap();
    let t3 = t0.elapsed();
    let g = m.model.graph();
    let minc = layers.iter().map(|l| l.sqnr_db).fold(f64::INFINITY, f64::min);
    let mine = layers.iter().map(|l| cmp.db(l.node + 1)).fold(f64::INFINITY, f64::min);
    let (wl, we) = layers.iter().map(|l| (l.label.clone(), cmp.db(l.node+1))).min_by(|a, b| a.1.total_cmp(&b.1)).unwrap();
    let heads: Vec<String> = Head::ALL.iter().map(|&h| format!("{:.1}", cmp.db(g.outputs()[h as usize]))).collect();
    eprintln!("{arch} C={c} {size} seed {seed} {n:?}: t {:.1}/{:.1}/{:.1}s | min layer calib {minc:.2} eval {mine:.2} ({wl} {we:.2}) | heads {heads:?} | agree {}/{} found {}/{} corr f{} q{}",
        t1.as_secs_f64(), t2.as_secs_f64(), t3.as_secs_f64(), cmp.agree, cmp.images, cmp.agree_found, cmp.float_found, cmp.float_correct, cmp.int8_correct);
}

#[test]
fn explore() {
    for seed in [1, 2, 3] {
        for (arch, size) in [(Arch::EcaGraspNet, 64), (Arch::GrConvNet3, 64), (Arch::EcaGraspNet, 96), (Arch::GrConvNet3, 96)] {
            run(arch, 8, size, seed, (4, 32, 32));
        }
    }
}
