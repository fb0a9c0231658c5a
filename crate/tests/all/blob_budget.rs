//! The work of one frame of any blob the reader accepts is bounded (`blob` module docs, "Work
//! per frame"): input height and width at most [`MAX_INPUT_SIDE`], at most
//! [`MAX_FRAME_MACS`] multiply-accumulates. A forged header (the section lengths do not depend
//! on the resolution, so a valid-CRC blob can ask for any size) is refused with
//! [`BlobError::InputTooLarge`] or [`BlobError::TooManyMacs`]; every size the project uses is
//! accepted; and within the bounds the tensor schedule's arena and the streamed schedule's
//! executed MACs stay under the figures the docs state ([`MAX_ARENA_BYTES`],
//! [`MAX_STREAMED_MACS`]), over every architecture, input channel count and channel size.
//!
//! `slowest_accepted_frames` (ignored: tens of seconds) times both schedules on the largest
//! accepted graphs and prints the figures the README quotes.
#![cfg(feature = "std")] // the writer builds the test blobs

use crate::blob_common::*;
use eca_grasp::arena::align_arena;
use eca_grasp::blob::{header as h, reseal, BlobError, Model, MAX_FRAME_MACS, MAX_INPUT_SIDE};
use eca_grasp::graph::{Arch, Graph, NetSpec, SpecError};
use eca_grasp::grasp::DecodeConfig;
use eca_grasp::plan::plan;
use eca_grasp::runner::Runner;
use eca_grasp::stream::{stream_plan, StreamRunner};
use std::time::Instant;

/// The tensor schedule's arena of any accepted blob is at most this, 64 MiB (measured
/// maximum: GG-CNN, C = 52 at 1020 x 1020, 58,368,544 bytes; see
/// `arena_and_streamed_macs_are_bounded`).
const MAX_ARENA_BYTES: usize = 64 << 20;

/// The streamed schedule of any accepted blob executes at most this many MACs per frame,
/// recomputation included, 28 G (measured maximum: ECA-GraspNet, C = 9 at 944 x 944,
/// 27,244,700,928, 1.70 times its graph's 16.0 G; see `arena_and_streamed_macs_are_bounded`).
const MAX_STREAMED_MACS: u64 = 28_000_000_000;

/// The side step of an architecture (GG-CNN maps only multiples of 12 onto themselves).
fn step(arch: Arch) -> usize {
    if arch == Arch::GgCnn {
        12
    } else {
        4
    }
}

/// The graph of `spec` when the reader's bounds accept it.
fn accepted(spec: NetSpec) -> Option<Graph> {
    if spec.height > MAX_INPUT_SIDE || spec.width > MAX_INPUT_SIDE {
        return None;
    }
    Graph::new(spec).ok().filter(|g| g.macs() <= MAX_FRAME_MACS)
}

/// The largest accepted square side for `arch`, `in_c`, `c` (MACs grow with the side).
fn largest_side(arch: Arch, in_c: usize, c: usize) -> Option<usize> {
    let s = step(arch);
    (1..=MAX_INPUT_SIDE / s)
        .rev()
        .map(|k| k * s)
        .find(|&side| accepted(NetSpec::new(arch, in_c, c, side, side)).is_some())
}

/// The blob: the published GG-CNN (C = 32, trained at 300 x 300), its header patched
/// to 4092 x 4092 and the CRC recomputed. It parsed and ran (8.6 s, 742 MB with the tensor
/// schedule; more than 20 s streamed); it is refused with the typed error.
#[test]
fn ggcnn_4092_header_is_refused() {
    let mut b = random_blob(NetSpec::new(Arch::GgCnn, 1, 32, 300, 300), 1);
    assert!(Model::from_bytes(&b).is_ok());
    set_u16(&mut b, h::HEIGHT, 4092);
    set_u16(&mut b, h::WIDTH, 4092);
    reseal(&mut b);
    // The graph itself is valid (Graph::new accepts up to 4096): only the bound refuses it.
    let g = Graph::new(NetSpec::new(Arch::GgCnn, 1, 32, 4092, 4092)).unwrap();
    assert_eq!(g.macs(), 98_196_978_880);
    let e = Model::from_bytes(&b).unwrap_err();
    assert_eq!(
        e,
        BlobError::InputTooLarge {
            height: 4092,
            width: 4092,
            max: MAX_INPUT_SIDE,
        }
    );
    let msg = e.to_string();
    assert!(
        msg.contains("4092 x 4092") && msg.contains("1024 x 1024"),
        "{msg}"
    );
    // The largest GG-CNN a blob may declare, 1020 x 1020 (6.1 G MACs), is accepted.
    set_u16(&mut b, h::HEIGHT, 1020);
    set_u16(&mut b, h::WIDTH, 1020);
    reseal(&mut b);
    let m = Model::from_bytes(&b).unwrap();
    assert_eq!(m.graph().macs(), 6_101_368_000);
    // 1032, the next size GG-CNN maps onto itself, is over the bound.
    set_u16(&mut b, h::HEIGHT, 1032);
    reseal(&mut b);
    assert_eq!(
        Model::from_bytes(&b).unwrap_err(),
        BlobError::InputTooLarge {
            height: 1032,
            width: 1020,
            max: MAX_INPUT_SIDE,
        }
    );
}

/// Every network size the project uses (README, tests, firmware: ECA-GraspNet C = 32 at 224
/// is the paper's network, C = 16 at 224 and 112 the shipped one and the firmware's; the
/// GR-ConvNet3s at 224; the GG-CNNs at 300) is far inside the bounds, and writes and parses.
#[test]
fn every_size_the_project_uses_is_accepted() {
    let sizes = [
        (
            NetSpec::new(Arch::EcaGraspNet, 4, 32, 224, 224),
            10_031_988_736u64,
        ),
        (
            NetSpec::new(Arch::EcaGraspNet, 4, 16, 224, 224),
            2_639_659_008,
        ),
        (
            NetSpec::new(Arch::EcaGraspNet, 4, 16, 112, 112),
            659_914_752,
        ),
        (
            NetSpec::new(Arch::GrConvNet3, 4, 32, 224, 224),
            11_020_715_008,
        ),
        (
            NetSpec::new(Arch::GrConvNet3, 4, 16, 224, 224),
            2_891_657_472,
        ),
        (NetSpec::new(Arch::GgCnn, 1, 32, 300, 300), 527_800_000),
        (NetSpec::new(Arch::GgCnn2, 1, 16, 300, 300), 1_571_040_000),
    ];
    let got: Vec<u64> = sizes
        .iter()
        .map(|&(spec, _)| Graph::new(spec).unwrap().macs())
        .collect();
    let want: Vec<u64> = sizes.iter().map(|&(_, macs)| macs).collect();
    assert_eq!(got, want);
    for (spec, macs) in sizes {
        // With room to spare: the largest is 1.45 times under the bound.
        assert!(macs * 145 / 100 <= MAX_FRAME_MACS, "{spec:?}: {macs}");
        let b = random_blob(spec, 3);
        assert_eq!(Model::from_bytes(&b).unwrap().spec(), spec);
    }
}

/// The header's size fields (height, width, channel size, input channels) set to every
/// boundary value, alone and as height-width pairs, on a blob of each architecture, resealed:
/// each is refused with a typed error or parses within the bounds.
#[test]
fn header_sizes_are_refused_or_within_the_bounds() {
    const VALUES: [u16; 22] = [
        0,
        1,
        3,
        4,
        8,
        12,
        16,
        24,
        32,
        64,
        300,
        1016,
        1020,
        1024,
        1028,
        1032,
        2048,
        4092,
        4096,
        4100,
        0x8000,
        u16::MAX,
    ];
    let mut specs = small_specs().to_vec();
    specs.push(NetSpec::new(Arch::GgCnn, 1, 32, 300, 300));
    specs.push(NetSpec::new(Arch::EcaGraspNet, 4, 16, 64, 64));
    let (mut tried, mut parsed) = (0u64, 0u64);
    let mut refused = std::collections::BTreeMap::<String, u64>::new();
    let mut try_blob = |b: &[u8]| {
        tried += 1;
        match Model::from_bytes(b) {
            Ok(m) => {
                let s = m.spec();
                assert!(
                    s.height <= MAX_INPUT_SIDE && s.width <= MAX_INPUT_SIDE,
                    "{s:?}"
                );
                assert!(m.graph().macs() <= MAX_FRAME_MACS, "{s:?}");
                exercise(&m);
                parsed += 1;
            }
            Err(e) => {
                let d = format!("{e:?}");
                let k = d.split(['(', ' ', '{']).next().unwrap().to_string();
                *refused.entry(k).or_default() += 1;
            }
        }
    };
    for spec in specs {
        let orig = random_blob(spec, 9);
        for field in [h::HEIGHT, h::WIDTH, h::CHANNELS, h::IN_CHANNELS] {
            for v in VALUES {
                let mut b = orig.clone();
                set_u16(&mut b, field, v);
                reseal(&mut b);
                try_blob(&b);
            }
        }
        for hv in VALUES {
            for wv in VALUES {
                let mut b = orig.clone();
                set_u16(&mut b, h::HEIGHT, hv);
                set_u16(&mut b, h::WIDTH, wv);
                reseal(&mut b);
                try_blob(&b);
            }
        }
    }
    eprintln!(
        "{tried} header size mutations: {parsed} parsed within the bounds, refused: {refused:?}"
    );
    for k in ["InputTooLarge", "TooManyMacs", "Spec", "LayerMismatch"] {
        assert!(refused.contains_key(k), "no {k} among {refused:?}");
    }
    assert!(parsed > 100, "{parsed}");
}

/// Over every architecture, input channel count and channel size, at the largest accepted
/// square and at the largest accepted width for the largest height: the tensor arena stays
/// under [`MAX_ARENA_BYTES`], and the MACs the streamed schedule executes (recomputation
/// included) under [`MAX_STREAMED_MACS`] (squares).
#[test]
fn arena_and_streamed_macs_are_bounded() {
    let (mut worst_arena, mut worst_streamed) = ((0usize, None), (0u64, None));
    let mut worst_ratio = 0f64;
    for arch in Arch::ALL {
        for in_c in [1, 3, 4] {
            for c in 1..=1024 {
                let Some(side) = largest_side(arch, in_c, c) else {
                    continue;
                };
                let sq = NetSpec::new(arch, in_c, c, side, side);
                let mut cands = vec![sq];
                // The largest height with the largest width that fits under it.
                let s = step(arch);
                let hmax = MAX_INPUT_SIDE / s * s;
                if let Some(w) = (1..=hmax / s)
                    .rev()
                    .map(|k| k * s)
                    .find(|&w| accepted(NetSpec::new(arch, in_c, c, hmax, w)).is_some())
                {
                    cands.push(NetSpec::new(arch, in_c, c, hmax, w));
                }
                for spec in cands {
                    let g = accepted(spec).unwrap();
                    let bytes = plan(&g).bytes();
                    if bytes > worst_arena.0 {
                        worst_arena = (bytes, Some(spec));
                    }
                    if let Ok(sp) = stream_plan(&g) {
                        let e = sp.executed_macs();
                        worst_ratio = worst_ratio.max(e as f64 / sp.graph_macs().max(1) as f64);
                        if e > worst_streamed.0 {
                            worst_streamed = (e, Some(spec));
                        }
                    }
                }
            }
        }
    }
    eprintln!(
        "within the bounds: largest tensor arena {} B ({:?}); most streamed MACs {} ({:?}); \
         largest streamed recomputation {worst_ratio:.2}x",
        worst_arena.0, worst_arena.1, worst_streamed.0, worst_streamed.1
    );
    assert!(worst_arena.0 <= MAX_ARENA_BYTES, "{worst_arena:?}");
    assert!(worst_streamed.0 <= MAX_STREAMED_MACS, "{worst_streamed:?}");
    // The bounds are not slack: the largest values are within a fifth of the stated figures.
    assert!(worst_arena.0 * 5 >= MAX_ARENA_BYTES * 4, "{worst_arena:?}");
    assert!(
        worst_streamed.0 * 5 >= MAX_STREAMED_MACS * 4,
        "{worst_streamed:?}"
    );
    // And Graph's own limit is still 4096 (the reader's is the tighter one).
    assert!(Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 1, 4096, 4096)).is_ok());
    assert_eq!(
        Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 1, 4100, 4096)).unwrap_err(),
        SpecError::Resolution {
            height: 4100,
            width: 4096
        }
    );
}

/// Times one frame (run and decode, both schedules) of the largest accepted graph of each
/// architecture at several channel sizes, and prints the slowest and the largest arena.
/// Ignored by default (tens of seconds); `ECA_GRASP_BUDGET_CS` lists channel sizes.
#[test]
#[ignore = "timing: tens of seconds; run with --ignored --nocapture"]
fn slowest_accepted_frames() {
    let cs: Vec<usize> = std::env::var("ECA_GRASP_BUDGET_CS")
        .ok()
        .map(|s| s.split(',').map(|c| c.parse().unwrap()).collect())
        .unwrap_or_else(|| vec![1, 4, 8, 16, 32, 48]);
    let mut slowest = (0f64, None);
    for arch in Arch::ALL {
        let in_c = if matches!(arch, Arch::GgCnn | Arch::GgCnn2) {
            1
        } else {
            4
        };
        for &c in &cs {
            if arch == Arch::GgCnn && c % 4 != 0 {
                continue;
            }
            let Some(side) = largest_side(arch, in_c, c) else {
                continue;
            };
            let spec = NetSpec::new(arch, in_c, c, side, side);
            let blob = random_blob(spec, 5);
            let m = Model::from_bytes(&blob).unwrap();
            let g = m.graph();
            let f = frame(&m, 0, 7);
            let p = plan(g);
            let mut buf = vec![0u8; p.bytes() + 16];
            let t = Instant::now();
            let mut r = Runner::new(m, align_arena(&mut buf)).unwrap();
            r.input_mut().copy_from_slice(&f);
            r.run().unwrap();
            let _ = r.detect::<8>(&DecodeConfig::DEFAULT).unwrap();
            let tensors = t.elapsed().as_secs_f64();
            let sp = stream_plan(g).unwrap();
            let mut sbuf = vec![0u8; sp.bytes() + 16];
            let t = Instant::now();
            let mut s = StreamRunner::new(m, &sp, align_arena(&mut sbuf)).unwrap();
            let _ = s.run_detect::<8>(&f, &DecodeConfig::DEFAULT).unwrap();
            let streamed = t.elapsed().as_secs_f64();
            eprintln!(
                "{arch} in {in_c} C={c} {side}x{side}: {:.2} G MACs; tensors {tensors:.2} s, arena {:.1} MB; streamed {streamed:.2} s, arena {:.1} MB",
                g.macs() as f64 / 1e9,
                p.bytes() as f64 / 1e6,
                sp.bytes() as f64 / 1e6
            );
            for (secs, what) in [(tensors, "tensors"), (streamed, "streamed")] {
                if secs > slowest.0 {
                    slowest = (secs, Some((spec, what)));
                }
            }
        }
    }
    eprintln!(
        "slowest accepted frame: {:.2} s ({:?})",
        slowest.0, slowest.1
    );
}
