//! Mutated blobs (header, tables, records and sections; the CRC recomputed for most) never
//! make the reader panic: it either returns a typed error or yields a model whose accessors
//! all work and keep the reader's promises, and which both runners (tensor and streamed
//! schedule) run on random and extreme frames without any error, with equal output maps and
//! finite grasps ([`run_both`]): a blob that parses never fails on a parameter. The header's
//! size fields are mutated too ([`Mutation::HeaderSize`]): whatever parses keeps the work
//! bounds of one frame (input sides at most `MAX_INPUT_SIDE`, at most `MAX_FRAME_MACS`), and
//! is run when its input is at most [`MAX_RUN_SIDE`] square.
//!
//! `BLOB_MUTATION_CASES` sets the proptest case count (default [`DEFAULT_CASES`]).
#![cfg(feature = "std")] // the writer builds the test blobs

use crate::blob_common::*;
use eca_grasp::blob::{
    header as h, record, reseal, Model, HEADER_LEN, MAX_FRAME_MACS, MAX_INPUT_SIDE,
    TENSOR_QUANT_LEN,
};
use eca_grasp::graph::{Graph, Op};
use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};
use std::collections::BTreeMap;
use std::sync::OnceLock;

/// Enough cases to hit every check many times in the default test run (a case that parses
/// runs both schedules: about a millisecond); CI's heavy step runs 20,000
/// (`BLOB_MUTATION_CASES=20000`).
const DEFAULT_CASES: u32 = 5_000;

/// Valid blobs to mutate: every architecture, two seeds each, with and without metadata, and
/// one packed for the Cortex-M55.
fn bases() -> &'static [(Vec<u8>, Graph)] {
    static B: OnceLock<Vec<(Vec<u8>, Graph)>> = OnceLock::new();
    B.get_or_init(|| {
        let mut v = Vec::new();
        for spec in small_specs().into_iter().chain(tiny_specs()) {
            for seed in [1u64, 2] {
                let g = Graph::new(spec).unwrap();
                v.push((random_blob(spec, seed), g));
            }
            let m = random_model(spec, 3);
            let b = eca_grasp::blob::write_blob(spec, &m.quants, &m.records, "").unwrap();
            // And packed for the Cortex-M55 (columns on the dense convolutions).
            let (p, _) = eca_grasp::blob::pack(&b, eca_grasp::blob::Packing::M55).unwrap();
            v.push((b, Graph::new(spec).unwrap()));
            v.push((p, Graph::new(spec).unwrap()));
            // Format version 3: every tensor int16, and a random mix.
            for (seed, mask) in [(4u64, u64::MAX), (5, 0x5a5a_5a5a)] {
                v.push((
                    random_blob_mixed(spec, seed, mask),
                    Graph::new(spec).unwrap(),
                ));
            }
        }
        v
    })
}

/// Values next to every parameter rule's boundary (as little-endian words).
const BOUNDARY_WORDS: [u32; 24] = [
    20,
    21,
    30,
    31,
    32,
    (-31i32) as u32,
    (-32i32) as u32,
    127,
    128,
    (-128i32) as u32,
    (-129i32) as u32,
    200,
    65408,
    (1 << 30) - 1,
    (1 << 30) + 1,
    i32::MAX as u32,
    (-1_042_808_844i32) as u32,
    0x7F7F_FFFF, // f32::MAX (3.4e38)
    0x7F80_0000, // +inf
    0x7FC0_0000, // NaN
    0x4974_2400, // 1e6, the largest scale
    0x4974_2410, // just above it
    0x2B8C_BCCC, // 1e-12, the smallest scale
    0x0000_0001, // the smallest subnormal
];

#[derive(Clone, Debug)]
enum Mutation {
    /// Flip bit `bit` of the byte at `pos` (a fraction of the length).
    Flip { pos: f64, bit: u8 },
    /// Overwrite one byte.
    Byte { pos: f64, value: u8 },
    /// Overwrite four bytes at a 4-aligned offset with an interesting word.
    Word { pos: f64, value: u32 },
    /// Same, but inside the header and tables, where the structure is.
    TableWord { pos: f64, value: u32 },
    /// Cut the blob to a fraction of its length.
    Truncate { keep: f64 },
    /// Append bytes.
    Extend { bytes: Vec<u8> },
    /// Set a size field of the header (input channels, C, height, width) to a `u16`: the
    /// section lengths do not depend on the resolution, so a resealed blob can ask for any
    /// size, and the reader's work bounds must hold.
    HeaderSize { field: usize, value: u16 },
}

/// Header size values next to the bounds' and the graphs' boundaries.
const BOUNDARY_SIZES: [u16; 16] = [
    0,
    1,
    3,
    4,
    8,
    12,
    16,
    24,
    1020,
    1024,
    1028,
    1032,
    4092,
    4096,
    4100,
    u16::MAX,
];

/// Largest input side the mutation test runs the runners at: a mutated header within the
/// reader's bounds can still ask for a frame of seconds (up to 1024 x 1024); such a blob is
/// parsed, its accessors and the bounds checked, but not run.
const MAX_RUN_SIDE: usize = 32;

/// Words that sit on or next to a validation boundary (shifts, left shifts, zero points,
/// multipliers, scales as f32 bits, lengths and offsets).
fn word() -> impl Strategy<Value = u32> {
    prop_oneof![
        any::<u32>(),
        (0u32..64),
        (-64i32..0).prop_map(|x| x as u32),
        prop::sample::select(BOUNDARY_WORDS.to_vec()),
        Just(u32::MAX),
        Just(0x8000_0000),
        Just(1 << 30),
        (0u32..0x1_0000).prop_map(|x| x << 4),
    ]
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let pos = 0.0f64..1.0;
    prop_oneof![
        1 => (pos.clone(), 0u8..8).prop_map(|(pos, bit)| Mutation::Flip { pos, bit }),
        1 => (pos.clone(), any::<u8>()).prop_map(|(pos, value)| Mutation::Byte { pos, value }),
        1 => (pos.clone(), word()).prop_map(|(pos, value)| Mutation::Word { pos, value }),
        3 => (pos.clone(), word()).prop_map(|(pos, value)| Mutation::TableWord { pos, value }),
        1 => (0.0f64..1.0).prop_map(|keep| Mutation::Truncate { keep }),
        1 => proptest::collection::vec(any::<u8>(), 1..40).prop_map(|bytes| Mutation::Extend { bytes }),
        1 => (
            prop::sample::select(vec![h::IN_CHANNELS, h::CHANNELS, h::HEIGHT, h::WIDTH]),
            prop_oneof![prop::sample::select(BOUNDARY_SIZES.to_vec()), any::<u16>(), 1u16..=64],
        )
            .prop_map(|(field, value)| Mutation::HeaderSize { field, value }),
    ]
}

fn apply(b: &mut Vec<u8>, g: &Graph, m: &Mutation) {
    let len = b.len();
    if len == 0 {
        return;
    }
    let at = |f: f64, n: usize| ((f * n as f64) as usize).min(n.saturating_sub(1));
    match *m {
        Mutation::Flip { pos, bit } => {
            let i = at(pos, len);
            b[i] ^= 1 << bit;
        }
        Mutation::Byte { pos, value } => {
            let i = at(pos, len);
            b[i] = value;
        }
        Mutation::Word { pos, value } | Mutation::TableWord { pos, value } => {
            // A blob cut shorter than its header (an earlier Truncate) has no data region.
            let span = if matches!(m, Mutation::TableWord { .. }) && len >= HEADER_LEN {
                data_start(b, g).min(len)
            } else {
                len
            };
            if span >= 4 {
                let i = at(pos, span - 3) & !3;
                b[i..i + 4].copy_from_slice(&value.to_le_bytes());
            }
        }
        Mutation::Truncate { keep } => b.truncate(at(keep, len)),
        Mutation::Extend { ref bytes } => b.extend_from_slice(bytes),
        Mutation::HeaderSize { field, value } => {
            if len >= field + 2 {
                b[field..field + 2].copy_from_slice(&value.to_le_bytes());
            }
        }
    }
}

#[test]
fn mutated_blobs_never_panic() {
    let cases = std::env::var("BLOB_MUTATION_CASES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(DEFAULT_CASES);
    let mut runner = TestRunner::new(Config {
        cases,
        failure_persistence: None,
        ..Config::default()
    });
    let outcomes = std::cell::RefCell::new(BTreeMap::<String, u64>::new());
    let strategy = (
        0..bases().len(),
        proptest::collection::vec(mutation(), 1..4),
        prop_oneof![1 => Just(false), 3 => Just(true)],
        (0u8..4, any::<u64>()),
    );
    runner
        .run(&strategy, |(base, muts, seal, (kind, seed))| {
            let (orig, g) = &bases()[base];
            let mut b = orig.clone();
            for m in &muts {
                apply(&mut b, g, m);
            }
            if seal {
                reseal(&mut b);
            }
            let key = match Model::from_bytes(&b) {
                Ok(model) => {
                    exercise(&model);
                    let s = model.spec();
                    // The work of one frame is bounded (blob module docs, "Work per frame").
                    assert!(
                        s.height <= MAX_INPUT_SIDE && s.width <= MAX_INPUT_SIDE,
                        "{s:?}"
                    );
                    assert!(model.graph().macs() <= MAX_FRAME_MACS, "{s:?}");
                    if s.height > MAX_RUN_SIDE || s.width > MAX_RUN_SIDE {
                        "Ok (changed), too large to run".to_string()
                    } else {
                        // Parsed, so it must run: any runner error panics inside.
                        run_both(&model, &frame(&model, kind, seed));
                        if b == *orig {
                            "Ok (unchanged), ran"
                        } else {
                            "Ok (changed), ran"
                        }
                        .to_string()
                    }
                }
                Err(e) => {
                    assert!(!e.to_string().is_empty());
                    format!("{e:?}")
                        .split(|c: char| !c.is_alphanumeric())
                        .next()
                        .unwrap()
                        .to_string()
                }
            };
            *outcomes.borrow_mut().entry(key).or_default() += 1;
            Ok(())
        })
        .unwrap();
    let outcomes = outcomes.into_inner();
    let total: u64 = outcomes.values().sum();
    eprintln!("{total} mutated blobs parsed; outcomes:");
    for (k, v) in &outcomes {
        eprintln!("  {k:>24}: {v}");
    }
    assert_eq!(total, cases as u64);
    // The resealed mutations must get past the CRC often enough to test deeper checks.
    let deep = total
        - [
            "CrcMismatch",
            "Truncated",
            "TrailingBytes",
            "BadMagic",
            "UnsupportedVersion",
        ]
        .iter()
        .map(|k| outcomes.get(*k).copied().unwrap_or(0))
        .sum::<u64>();
    assert!(
        deep * 4 >= total,
        "only {deep} of {total} reached the content checks"
    );
    // And enough changed blobs were accepted, so that the runners ran on forged parameters.
    let ran = outcomes.get("Ok (changed), ran").copied().unwrap_or(0);
    assert!(
        ran * 50 >= total,
        "only {ran} of {total} changed blobs parsed and ran"
    );
}

/// Every scalar of every record, every tensor-table word and every per-channel multiplier and
/// shift of every conv, set to each boundary value and resealed (the tiny graphs): each blob
/// is refused with a typed error or runs on a random frame.
#[test]
fn every_parameter_word_every_boundary_value() {
    let (mut tried, mut accepted) = (0u64, 0u64);
    let mut refused = BTreeMap::<String, u64>::new();
    for spec in tiny_specs() {
        let g = Graph::new(spec).unwrap();
        let orig = random_blob(spec, 7);
        let mut words = Vec::new();
        for t in 0..g.tensor_count() {
            words.push(HEADER_LEN + TENSOR_QUANT_LEN * t); // scale
            words.push(HEADER_LEN + TENSOR_QUANT_LEN * t + 4); // zero point
        }
        for (i, n) in g.nodes().iter().enumerate() {
            words.extend((0..8).map(|j| rec(&g, i) + record::SCALARS + 4 * j));
            if let Op::Conv { spec: cs, .. } = n.op {
                for sec in [2, 3] {
                    let (off, _) = section(&orig, &g, i, sec);
                    words.extend((0..cs.out_c).map(|c| off + 4 * c));
                }
            }
        }
        for &at in &words {
            for v in BOUNDARY_WORDS.iter().copied().chain([0, 1, u32::MAX]) {
                let mut b = orig.clone();
                b[at..at + 4].copy_from_slice(&v.to_le_bytes());
                reseal(&mut b);
                tried += 1;
                match Model::from_bytes(&b) {
                    Ok(m) => {
                        exercise(&m);
                        run_both(&m, &frame(&m, (at / 4 % 4) as u8, at as u64 ^ u64::from(v)));
                        accepted += 1;
                    }
                    Err(e) => {
                        let d = format!("{e:?}");
                        let k = d.split(['(', ' ', '{']).next().unwrap().to_string();
                        *refused.entry(k).or_default() += 1;
                    }
                }
            }
        }
    }
    eprintln!("{tried} parameter words set to boundary values: {accepted} parsed and ran, refused: {refused:?}");
    assert!(accepted * 10 >= tried && refused.values().sum::<u64>() * 10 >= tried);
    for k in ["Parameter", "BadScale", "BadZeroPoint", "ZeroPointMismatch"] {
        assert!(refused.contains_key(k), "no {k} among {refused:?}");
    }
}

/// Exhaustive: every byte of the header, tables and metadata set to a few values, resealed
/// (one blob per spec, and two all-int16 blobs). About 37 s of one core, so `#[ignore]`d in
/// the default run (whose 6-minute bound on a fresh clone it would break); `.ci/run` runs it
/// with the heavy tests (`blob_mutation:: -- --include-ignored`).
#[test]
#[ignore]
fn every_structural_byte_every_value_class() {
    let mut parsed = 0u64;
    let mut accepted = 0u64;
    // The first blob of each spec (six per spec in `bases`), and the all-int16 blob of the
    // first two (format version 3).
    let picked = bases()
        .iter()
        .enumerate()
        .filter(|(k, _)| k % 6 == 0 || *k == 4 || *k == 10)
        .map(|(_, b)| b);
    for (orig, g) in picked {
        let end = data_start(orig, g);
        for i in 0..end {
            for v in [0u8, 0xFF, orig[i] ^ 1, orig[i] ^ 0x80] {
                let mut b = orig.clone();
                b[i] = v;
                reseal(&mut b);
                parsed += 1;
                if let Ok(m) = Model::from_bytes(&b) {
                    exercise(&m);
                    let s = m.spec();
                    assert!(
                        s.height <= MAX_INPUT_SIDE && s.width <= MAX_INPUT_SIDE,
                        "{s:?}"
                    );
                    assert!(m.graph().macs() <= MAX_FRAME_MACS, "{s:?}");
                    // One byte changes one side (the other stays 16): cheap to run.
                    run_both(&m, &frame(&m, v, i as u64));
                    accepted += 1;
                }
            }
        }
    }
    eprintln!("{parsed} single-byte structural mutations parsed, {accepted} still valid");
    assert!(parsed > 15_000);
}
