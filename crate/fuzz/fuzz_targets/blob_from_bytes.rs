//! Fuzzes `Model::from_bytes`: it must never panic, and an accepted blob's accessors must
//! all work.
//!
//! The first input byte picks the mode:
//! - even: the rest of the input is parsed as is (framing, magic, version, CRC);
//! - odd: the rest is a list of `(u16 LE offset, u8 value)` patches applied to a valid
//!   built-in blob (ECA-GraspNet or GR-ConvNet3, C = 4, 16 x 16), after which the CRC is
//!   recomputed, so the fuzzer reaches the content checks behind the CRC.
#![no_main]

use eca_grasp::blob::{reseal, write_blob, LayerParams, LayerRecord, Model, TensorQuant};
use eca_grasp::graph::{Arch, Graph, NetSpec, Op};
use libfuzzer_sys::fuzz_target;
use std::sync::OnceLock;

fn base(arch: Arch) -> Vec<u8> {
    let spec = NetSpec::new(arch, 4, 4, 16, 16);
    let g = Graph::new(spec).unwrap();
    let records: Vec<LayerRecord> = g
        .nodes()
        .iter()
        .enumerate()
        .map(|(i, n)| match n.op {
            Op::Conv { spec, .. } => {
                let w: Vec<i8> = (0..spec.weight_len())
                    .map(|j| (((i * 7 + j * 13) % 255) as i32 - 127) as i8)
                    .collect();
                let oc = spec.out_c;
                LayerRecord::conv(
                    &spec,
                    &w,
                    &(0..oc as i32).map(|c| c * 1000 - 3000).collect::<Vec<_>>(),
                    &vec![1 << 30; oc],
                    &(0..oc as i32).map(|c| c % 8 - 4).collect::<Vec<_>>(),
                    0,
                    127,
                )
            }
            Op::Eca { k, .. } => LayerRecord::eca(&vec![3; k], &[0x1234; 256], &[1, 2]),
            Op::Add => LayerRecord::add(&[20, 1 << 30, -1, 1 << 30, -1, 1 << 30, -20]),
        })
        .collect();
    let quants: Vec<TensorQuant> = (0..g.tensor_count())
        .map(|t| TensorQuant {
            scale: 0.01 * (t + 1) as f32,
            zero_point: 0,
        })
        .collect();
    write_blob(spec, &quants, &records, "fuzz base").unwrap()
}

fn bases() -> &'static [Vec<u8>; 2] {
    static B: OnceLock<[Vec<u8>; 2]> = OnceLock::new();
    B.get_or_init(|| [base(Arch::EcaGraspNet), base(Arch::GrConvNet3)])
}

fn exercise(m: &Model<'_>) {
    let g = m.graph();
    assert_eq!(Graph::new(m.spec()).unwrap(), *g);
    let _ = m.metadata().len();
    for t in 0..g.tensor_count() {
        let q = m.tensor_quant(t).unwrap();
        assert!(q.scale.is_finite() && q.scale > 0.0 && (-128..=127).contains(&q.zero_point));
    }
    assert!(m.layer(g.len()).is_none());
    for (i, n) in g.nodes().iter().enumerate() {
        let l = m.layer(i).unwrap();
        match (l.params(), n.op) {
            (LayerParams::Conv(c), Op::Conv { spec, .. }) => {
                assert_eq!(c.weights.len(), spec.weight_len());
                assert_eq!(c.bias.len(), spec.out_c);
                assert!(c.multiplier.iter().all(|v| v == 0 || v >= 1 << 30));
                assert!(c.shift.iter().all(|v| (-31..=30).contains(&v)));
                assert!(c.act_min <= c.act_max);
            }
            (LayerParams::Eca(e), Op::Eca { k, .. }) => {
                assert_eq!(e.weights.len(), k);
                assert_eq!(e.table.len(), 256);
            }
            (LayerParams::Add(_), Op::Add) => {}
            _ => panic!("layer {i} does not match its node"),
        }
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    if mode & 1 == 0 {
        if let Ok(m) = Model::from_bytes(rest) {
            exercise(&m);
        }
        return;
    }
    let mut b = bases()[(mode as usize >> 1) & 1].clone();
    for p in rest.chunks_exact(3) {
        let off = u16::from_le_bytes([p[0], p[1]]) as usize;
        if off < b.len() {
            b[off] = p[2];
        }
    }
    reseal(&mut b);
    if let Ok(m) = Model::from_bytes(&b) {
        exercise(&m);
    }
});
