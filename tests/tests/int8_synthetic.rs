//! exploratory
use eca_grasp::graph::{Arch, Head};
use eca_grasp_tests::{compare_int8, synthetic_model};
use quantize_tool::calibrate::Method;
use quantize_tool::pipeline::quantize_model;
use std::time::Instant;

fn run(arch: Arch, c: usize, size: usize, seed: u64) {
    let t0 = Instant::now();
    let m = synthetic_model(arch, c, size, seed, (4, 8, 24)).unwrap();
    let t1 = t0.elapsed();
    let (blob, layers) =
        quantize_model(&m.model, &m.calib, Method::Percentile(99.99), "synthetic").unwrap();
    let t2 = t0.elapsed();
    let cmp = compare_int8(&m.model, &blob, &m.eval).unwrap();
    let t3 = t0.elapsed();
    eprintln!("{arch} C={c} {size}: model {t1:?} quantize {t2:?} compare {t3:?}");
    let g = m.model.graph();
    for l in &layers {
        eprintln!(
            "  {:<12} calib {:7.2} eval {:7.2} scale {:.5} zp {}",
            l.label,
            l.sqnr_db,
            cmp.db(l.node + 1),
            l.scale,
            l.zero_point
        );
    }
    for h in Head::ALL {
        let t = g.outputs()[h as usize];
        eprintln!("  head {h:?} {:.2}", cmp.db(t));
    }
    eprintln!(
        "  images {} float_found {} agree {} agree_found {} float_correct {} int8_correct {}",
        cmp.images,
        cmp.float_found,
        cmp.agree,
        cmp.agree_found,
        cmp.float_correct,
        cmp.int8_correct
    );
    // pos stats
    let out = m.model.forward(&m.eval[0].input).unwrap();
    let mut v = out.pos.data.clone();
    v.sort_by(f32::total_cmp);
    let n = v.len();
    eprintln!(
        "  pos pct 1/50/99/max {:.3} {:.3} {:.3} {:.3}",
        v[n / 100],
        v[n / 2],
        v[n * 99 / 100],
        v[n - 1]
    );
    let mut v = out.width.data.clone();
    v.sort_by(f32::total_cmp);
    eprintln!(
        "  width pct 1/50/99 {:.3} {:.3} {:.3}",
        v[n / 100],
        v[n / 2],
        v[n * 99 / 100]
    );
}

#[test]
fn explore() {
    for (arch, size) in [
        (Arch::EcaGraspNet, 64),
        (Arch::GrConvNet3, 64),
        (Arch::EcaGraspNet, 96),
        (Arch::GrConvNet3, 96),
    ] {
        run(arch, 8, size, 1);
    }
}
