//! Mutated blobs never make the reader panic: it either errors or yields a model whose
//! accessors all work and keep the reader's promises.
//!
//! `BLOB_MUTATION_CASES` sets the proptest case count (default [`DEFAULT_CASES`]).
#![cfg(feature = "std")] // the writer builds the test blobs

mod blob_common;

use blob_common::*;
use eca_grasp::blob::{reseal, Model, HEADER_LEN};
use eca_grasp::graph::Graph;
use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};
use std::collections::BTreeMap;
use std::sync::OnceLock;

/// Enough cases to hit every check many times (each case is a few microseconds).
const DEFAULT_CASES: u32 = 20_000;

/// Valid blobs to mutate: both architectures, two seeds each, with and without metadata.
fn bases() -> &'static [(Vec<u8>, Graph)] {
    static B: OnceLock<Vec<(Vec<u8>, Graph)>> = OnceLock::new();
    B.get_or_init(|| {
        let mut v = Vec::new();
        for spec in small_specs() {
            for seed in [1u64, 2] {
                let g = Graph::new(spec).unwrap();
                v.push((random_blob(spec, seed), g));
            }
            let m = random_model(spec, 3);
            let b = eca_grasp::blob::write_blob(spec, &m.quants, &m.records, "").unwrap();
            v.push((b, Graph::new(spec).unwrap()));
        }
        v
    })
}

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
}

fn word() -> impl Strategy<Value = u32> {
    prop_oneof![
        any::<u32>(),
        (0u32..64),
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
    );
    runner
        .run(&strategy, |(base, muts, seal)| {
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
                    if b == *orig {
                        "Ok (unchanged)"
                    } else {
                        "Ok (changed)"
                    }
                    .to_string()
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
}

/// Exhaustive: every byte of the header, tables and metadata set to a few values, resealed
/// (one blob per architecture).
#[test]
fn every_structural_byte_every_value_class() {
    let mut parsed = 0u64;
    let mut accepted = 0u64;
    for (orig, g) in bases().iter().step_by(3) {
        let end = data_start(orig, g);
        for i in 0..end {
            for v in [0u8, 0xFF, orig[i] ^ 1, orig[i] ^ 0x80] {
                let mut b = orig.clone();
                b[i] = v;
                reseal(&mut b);
                parsed += 1;
                if let Ok(m) = Model::from_bytes(&b) {
                    exercise(&m);
                    accepted += 1;
                }
            }
        }
    }
    eprintln!("{parsed} single-byte structural mutations parsed, {accepted} still valid");
    assert!(parsed > 15_000);
}
