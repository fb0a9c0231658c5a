//! The same fuzz target as `fuzz_targets/blob_from_bytes.rs`, driven without libFuzzer (stable
//! Rust, no sanitizer, no coverage feedback): loops over seeded random mutations of the seed
//! corpus (bit flips, byte sets, inserted and erased bytes, appended patches with boundary
//! values, splices of two seeds), runs `eca_grasp_fuzz::one_input` on each under
//! `catch_unwind`, and writes every panicking input to the artifacts folder.
//!
//! `blob_mutate [--runs N] [--time SECONDS] [--seed S] [--artifacts DIR] CORPUS_DIR...`
//! prints progress lines and a final `executions N, corpus M, crashes K` line; the exit
//! status is 1 when there was a crash.

use eca_grasp_fuzz::{one_input, Outcome};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Bytes next to the parameter rules' boundaries (shifts, left shifts, zero points, the high
/// bytes of multipliers and scales).
const INTERESTING: [u8; 16] = [
    0, 1, 20, 21, 30, 31, 32, 0x7F, 0x80, 0xC8, 0xE0, 0xE1, 0xFF, 0x3F, 0x40, 0x49,
];

/// The workspace's one generator.
use eca_grasp::rng::Rng as Mix;

fn mutate(rng: &mut Mix, input: &mut Vec<u8>, other: &[u8]) {
    for _ in 0..1 + rng.below(4) {
        let len = input.len();
        match rng.below(7) {
            0 if len > 0 => {
                let i = rng.below(len);
                input[i] ^= 1 << rng.below(8);
            }
            1 if len > 0 => {
                let i = rng.below(len);
                input[i] = INTERESTING[rng.below(INTERESTING.len())];
            }
            2 if len > 0 => {
                let i = rng.below(len);
                input[i] = rng.next_u64() as u8;
            }
            3 => {
                let i = rng.below(len + 1);
                input.insert(i, rng.next_u64() as u8);
            }
            4 if len > 1 => {
                input.remove(rng.below(len));
            }
            5 => {
                // A patch of a patched-base input: anywhere in the first 4 KiB (header,
                // tables, records) or anywhere at all, with a boundary or random value.
                let off = if rng.below(2) == 0 {
                    rng.below(4096)
                } else {
                    rng.below(65536)
                } as u16;
                let v = if rng.below(2) == 0 {
                    INTERESTING[rng.below(INTERESTING.len())]
                } else {
                    rng.next_u64() as u8
                };
                input.extend_from_slice(&off.to_le_bytes());
                input.push(v);
            }
            _ if !other.is_empty() => {
                // Splice: keep a prefix, append a suffix of another seed.
                let cut = rng.below(len + 1);
                let from = rng.below(other.len());
                input.truncate(cut);
                input.extend_from_slice(&other[from..]);
            }
            _ => {}
        }
    }
    input.truncate(1 << 16);
}

/// Writes the seed corpus: per built-in blob, the bare mode byte (the blob as is), the raw
/// blob (even mode), and patches that set a parameter of the first node of each op, a conv
/// weight and a tensor scale and zero point to a boundary value (offsets read from the blob's
/// own layout).
fn write_seeds(dir: &std::path::Path) {
    use eca_grasp::blob::{
        header, layer_table_offset, record, Model, HEADER_LEN, RECORD_LEN, TENSOR_QUANT_LEN,
    };
    use eca_grasp::graph::Op;
    std::fs::create_dir_all(dir).expect("seed folder");
    for (b, blob) in eca_grasp_fuzz::bases().iter().enumerate() {
        let mode = eca_grasp_fuzz::base_mode(b);
        let m = Model::from_bytes(blob).expect("base parses");
        let g = m.graph();
        let mut seeds: Vec<(String, Vec<u8>)> = vec![
            (format!("base{b}"), vec![mode]),
            (format!("base{b}-raw"), [&[2 * b as u8][..], blob].concat()),
        ];
        let rec = |i: usize| layer_table_offset(g.len()) + RECORD_LEN * i;
        let mut patch = |name: &str, at: usize, bytes: &[u8]| {
            let mut s = vec![mode];
            for (k, &v) in bytes.iter().enumerate() {
                s.extend_from_slice(&((at + k) as u16).to_le_bytes());
                s.push(v);
            }
            seeds.push((format!("base{b}-{name}"), s));
        };
        // The first node of each op (Add, ECA, Conv2d, ConvTranspose2d).
        let mut seen = Vec::new();
        for (i, n) in g.nodes().iter().enumerate() {
            let op = eca_grasp::blob::LayerOp::of(&n.op);
            if seen.contains(&op) {
                continue;
            }
            seen.push(op);
            let sc = rec(i) + record::SCALARS;
            match n.op {
                Op::Add => {
                    patch(&format!("n{i}-left-shift-21"), sc, &21i32.to_le_bytes());
                    patch(&format!("n{i}-out-shift-31"), sc + 24, &31i32.to_le_bytes());
                }
                Op::Eca { .. } => {
                    patch(&format!("n{i}-zp-200"), sc, &200i32.to_le_bytes());
                    patch(
                        &format!("n{i}-index-shift-m32"),
                        sc + 12,
                        &(-32i32).to_le_bytes(),
                    );
                }
                Op::MaxPool { .. } | Op::Upsample { .. } => {
                    // The output's zero point off its input's (QuantMismatch).
                    let zp = HEADER_LEN + TENSOR_QUANT_LEN * (i + 1) + 4;
                    patch(&format!("n{i}-out-zp"), zp, &[0x55]);
                    patch(
                        &format!("n{i}-flags-dilation"),
                        rec(i) + record::FLAGS,
                        &[0x10],
                    );
                }
                Op::Conv { .. } => {
                    // Section offsets, from the sections' addresses inside the blob.
                    let l = m.layer(i).expect("layer");
                    let at = |j: usize| l.section(j).as_ptr() as usize - blob.as_ptr() as usize;
                    patch(&format!("n{i}-shift-31"), at(3), &31i32.to_le_bytes());
                    patch(&format!("n{i}-weight"), at(0), &[0x11]);
                }
            }
        }
        // The header's size fields: the work bounds (sides over MAX_INPUT_SIDE, the largest
        // accepted and the next GG-CNN size, the 4092 x 4092) and a channel size.
        for (name, hw) in [
            ("hw-1020", 1020u16),
            ("hw-1024", 1024),
            ("hw-1032", 1032),
            ("hw-4092", 4092),
            ("hw-4096", 4096),
        ] {
            let v = hw.to_le_bytes();
            patch(name, header::HEIGHT, &[v[0], v[1], v[0], v[1]]);
        }
        patch("c-64", header::CHANNELS, &64u16.to_le_bytes());
        let out = g.tensor_count() - 1;
        patch(
            "scale-3.4e38",
            HEADER_LEN + TENSOR_QUANT_LEN * out,
            &3.4e38f32.to_le_bytes(),
        );
        patch(
            "zp-65408",
            HEADER_LEN + TENSOR_QUANT_LEN * out + 4,
            &65408i32.to_le_bytes(),
        );
        for (name, s) in seeds {
            std::fs::write(dir.join(name), s).expect("write seed");
        }
    }
}

fn main() {
    if let [_, flag, dir] = std::env::args().collect::<Vec<_>>().as_slice() {
        if flag == "--write-seeds" {
            write_seeds(std::path::Path::new(dir));
            return;
        }
    }
    let mut runs: Option<u64> = None;
    let mut time: Option<u64> = None;
    let mut seed = 1u64;
    let mut artifacts = PathBuf::from("artifacts");
    let mut dirs = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut val = |name: &str| {
            args.next()
                .unwrap_or_else(|| panic!("{name} needs a value"))
        };
        match a.as_str() {
            "--runs" => runs = Some(val("--runs").parse().expect("--runs N")),
            "--time" => time = Some(val("--time").parse().expect("--time SECONDS")),
            "--seed" => seed = val("--seed").parse().expect("--seed S"),
            "--artifacts" => artifacts = PathBuf::from(val("--artifacts")),
            _ => dirs.push(PathBuf::from(a)),
        }
    }
    let mut corpus: Vec<Vec<u8>> = Vec::new();
    for d in &dirs {
        let mut entries: Vec<_> = std::fs::read_dir(d)
            .unwrap_or_else(|e| panic!("{}: {e}", d.display()))
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file())
            .collect();
        entries.sort();
        for p in entries {
            corpus.push(std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())));
        }
    }
    if corpus.is_empty() {
        corpus.push(vec![1]);
    }
    std::fs::create_dir_all(&artifacts).expect("artifacts folder");
    // Quiet panics: the first message of each crash is printed once, below.
    std::panic::set_hook(Box::new(|_| {}));
    let start = Instant::now();
    let limit = time.map(Duration::from_secs);
    let mut rng = Mix::new(seed);
    let (mut execs, mut crashes) = (0u64, 0u64);
    let mut outcomes = BTreeMap::<Outcome, u64>::new();
    let mut next_report = 1u64;
    // The seeds themselves first, then mutations.
    let mut pending: Vec<Vec<u8>> = corpus.clone();
    loop {
        if runs.is_some_and(|n| execs >= n) || limit.is_some_and(|l| start.elapsed() >= l) {
            break;
        }
        let input = pending.pop().unwrap_or_else(|| {
            let mut x = corpus[rng.below(corpus.len())].clone();
            let other = &corpus[rng.below(corpus.len())];
            mutate(&mut rng, &mut x, other);
            x
        });
        execs += 1;
        match std::panic::catch_unwind(|| one_input(&input)) {
            Ok(o) => *outcomes.entry(o).or_default() += 1,
            Err(payload) => {
                crashes += 1;
                let msg = payload
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                let name = format!("crash-{:08x}", eca_grasp::blob::crc32(&input));
                let path = artifacts.join(name);
                std::fs::write(&path, &input).expect("write artifact");
                eprintln!("CRASH #{crashes}: {msg} (input in {})", path.display());
            }
        }
        if execs == next_report {
            eprintln!(
                "#{execs} {:.0} s, {:.0} exec/s, outcomes {outcomes:?}, crashes {crashes}",
                start.elapsed().as_secs_f64(),
                execs as f64 / start.elapsed().as_secs_f64().max(1e-9)
            );
            next_report *= 4;
        }
    }
    let secs = start.elapsed().as_secs_f64();
    eprintln!("outcomes {outcomes:?}");
    println!(
        "executions {execs}, corpus {}, crashes {crashes} ({secs:.0} s, {:.0} exec/s, engine std)",
        corpus.len(),
        execs as f64 / secs.max(1e-9)
    );
    std::process::exit(i32::from(crashes > 0));
}
