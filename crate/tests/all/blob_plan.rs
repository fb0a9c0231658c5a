//! The activation-arena plan: no two simultaneously live buffers share a byte (brute force
//! over every step), lifetimes as the graph implies, const usability, and the arena helpers.

use eca_grasp::arena::{align_arena, carve, check_arena, check_arena_aligned, Arena, ArenaError};
use eca_grasp::graph::{Arch, Graph, NetSpec, Op, MAX_NODES};
use eca_grasp::plan::{keep_all_bytes, plan, plan_with_scratch, Plan, ALIGN};
use std::ops::Range;

/// Greedy first-fit is not optimal in general; on these chain-like graphs it should stay
/// close to the lower bound (TFLite Micro's experience is similar). Fails if placement
/// degrades badly, e.g. through a broken first-fit walk.
const MAX_OVER_LOWER_BOUND: f64 = 1.5;

/// A buffer live at some step, as the test sees it.
#[derive(Debug, Clone)]
struct Live {
    what: String,
    tensor: Option<usize>,
    range: Range<usize>,
}

/// Lifetimes straight from the node list (not through the plan or `Graph::last_use`).
fn lifetimes(g: &Graph) -> Vec<(usize, usize)> {
    let n = g.len();
    (0..g.tensor_count())
        .map(|t| {
            let first = t.saturating_sub(1);
            let last = if g.outputs().contains(&t) {
                n
            } else {
                g.nodes()
                    .iter()
                    .enumerate()
                    .filter(|(_, nd)| nd.inputs().contains(&t))
                    .map(|(i, _)| i)
                    .max()
                    .unwrap_or(first)
            };
            (first, last)
        })
        .collect()
}

fn overlaps(a: &Range<usize>, b: &Range<usize>) -> bool {
    !a.is_empty() && !b.is_empty() && a.start < b.end && b.start < a.end
}

/// Checks every property of `p` for `g`; returns the independently computed lower bound.
fn check_plan(g: &Graph, p: &Plan, scratch: &[usize], decode: usize) -> usize {
    let n = g.len();
    let life = lifetimes(g);
    assert_eq!(p.node_count(), n);
    assert_eq!(p.tensor_count(), g.tensor_count());
    for (t, &lt) in life.iter().enumerate() {
        assert_eq!(p.tensor_lifetime(t), lt, "tensor {t}");
        assert_eq!(p.tensor_bytes(t), g.shape(t).len(), "tensor {t}");
        assert_eq!(p.tensor_offset(t) % ALIGN, 0);
        assert!(p.tensor_range(t).end <= p.bytes());
    }
    for (i, &sb) in scratch.iter().enumerate().take(n) {
        assert_eq!(p.scratch_bytes(i), sb);
        assert_eq!(p.scratch_offset(i) % ALIGN, 0);
        assert!(p.scratch_range(i).end <= p.bytes());
    }
    assert_eq!(p.decode_scratch_bytes(), decode);
    assert_eq!(p.decode_scratch_offset() % ALIGN, 0);
    assert!(p.decode_scratch_range().end <= p.bytes());

    // In-place choices are legal, and taken whenever an ECA's input dies at it.
    for (i, node) in g.nodes().iter().enumerate() {
        let out = i + 1;
        match p.in_place(i) {
            Some(x) => {
                assert!(matches!(node.op, Op::Eca { .. } | Op::Add), "node {i}");
                assert!(node.inputs().contains(&x));
                assert_eq!(life[x].1, i, "in-place input must die at node {i}");
                assert!(!g.outputs().contains(&x));
                assert_eq!(p.tensor_range(x), p.tensor_range(out));
            }
            None => {
                if let Op::Eca { .. } = node.op {
                    assert_ne!(life[node.inputs[0]].1, i, "ECA {i} could run in place");
                }
                if let Op::Add = node.op {
                    assert!(node.inputs().iter().all(|&x| life[x].1 != i));
                }
            }
        }
    }

    // Brute force: at every step, every pair of live buffers is disjoint, except an
    // in-place node's dying input and its output.
    let mut lower = 0;
    for step in 0..=n {
        let mut live: Vec<Live> = Vec::new();
        for (t, &(first, last)) in life.iter().enumerate() {
            if first <= step && step <= last {
                live.push(Live {
                    what: format!("tensor {t}"),
                    tensor: Some(t),
                    range: p.tensor_range(t),
                });
            }
        }
        if step < n {
            live.push(Live {
                what: format!("scratch {step}"),
                tensor: None,
                range: p.scratch_range(step),
            });
        } else {
            live.push(Live {
                what: "decode scratch".into(),
                tensor: None,
                range: p.decode_scratch_range(),
            });
        }
        for (a, la) in live.iter().enumerate() {
            for lb in &live[..a] {
                if !overlaps(&la.range, &lb.range) {
                    continue;
                }
                let allowed = step < n
                    && match (p.in_place(step), la.tensor, lb.tensor) {
                        (Some(x), Some(ta), Some(tb)) => {
                            (ta == step + 1 && tb == x) || (tb == step + 1 && ta == x)
                        }
                        _ => false,
                    };
                assert!(
                    allowed,
                    "{:?} step {step}: {} {:?} overlaps {} {:?}",
                    g.spec(),
                    la.what,
                    la.range,
                    lb.what,
                    lb.range
                );
            }
        }
        // Distinct ranges (an in-place pair counted once).
        let mut ranges: Vec<Range<usize>> = live.iter().map(|l| l.range.clone()).collect();
        ranges.sort_by_key(|r| (r.start, r.end));
        ranges.dedup();
        lower = lower.max(ranges.iter().map(|r| r.len()).sum::<usize>());
    }
    assert_eq!(p.peak_live_bytes(), lower);
    assert!(p.bytes() >= lower);
    lower
}

fn specs() -> Vec<NetSpec> {
    let mut v = Vec::new();
    for arch in [Arch::EcaGraspNet, Arch::GrConvNet3] {
        for c in [1usize, 2, 4, 8, 16, 32] {
            for (ic, h, w) in [
                (4, 4, 4),
                (1, 16, 16),
                (3, 32, 48),
                (4, 112, 112),
                (4, 224, 224),
            ] {
                v.push(NetSpec::new(arch, ic, c, h, w));
            }
        }
    }
    v
}

#[test]
fn no_live_buffers_overlap_with_current_scratch() {
    let mut worst: f64 = 1.0;
    for spec in specs() {
        let g = Graph::new(spec).unwrap();
        let p = plan(&g);
        // No kernel needs arena scratch: `plan` gives every node 0 bytes.
        let scratch = vec![0usize; g.len()];
        let out = g.output_shape();
        let decode = eca_grasp::grasp::stream_scratch_bytes::<i8>(
            out.h,
            out.w,
            &eca_grasp::grasp::DecodeConfig::DEFAULT,
        );
        let lower = check_plan(&g, &p, &scratch, decode);
        let ratio = p.bytes() as f64 / lower as f64;
        if ratio > 1.05 {
            eprintln!("{spec:?}: planned {} vs lower bound {lower}", p.bytes());
        }
        worst = worst.max(ratio);
        assert!(p.bytes() <= keep_all_bytes(&g) + scratch.iter().sum::<usize>() + decode);
    }
    eprintln!("worst planned / lower bound: {worst:.3}");
    assert!(worst <= MAX_OVER_LOWER_BOUND);
}

#[test]
fn no_live_buffers_overlap_with_random_scratch() {
    // Deterministic pseudo-random scratch sizes (the kernels need none; this keeps
    // `plan_with_scratch` honest for one that would).
    let mut rng = eca_grasp::rng::Rng::new(0x1234_5678_9abc_def0);
    let mut next = move |m: usize| rng.below(m);
    let mut worst: f64 = 1.0;
    let mut plans = 0;
    for spec in specs() {
        let g = Graph::new(spec).unwrap();
        let biggest = (0..g.tensor_count())
            .map(|t| g.shape(t).len())
            .max()
            .unwrap();
        for _ in 0..4 {
            let mut scratch = [0usize; MAX_NODES];
            for s in scratch.iter_mut().take(g.len()) {
                *s = match next(4) {
                    0 => 0,
                    1 => next(64) + 1,
                    _ => next(biggest) + 1,
                };
            }
            let decode = next(2 * biggest);
            let p = plan_with_scratch(&g, &scratch, decode);
            let lower = check_plan(&g, &p, &scratch[..g.len()], decode);
            let ratio = p.bytes() as f64 / lower as f64;
            if ratio > 1.2 {
                eprintln!(
                    "{spec:?} random scratch: planned {} vs lower bound {lower}",
                    p.bytes()
                );
            }
            worst = worst.max(ratio);
            plans += 1;
        }
    }
    eprintln!("{plans} plans with random scratch; worst planned / lower bound: {worst:.3}");
    assert!(worst <= MAX_OVER_LOWER_BOUND);
}

const G_SMALL: Graph = match Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 8, 32, 32)) {
    Ok(g) => g,
    Err(_) => panic!("spec"),
};
const P_SMALL: Plan = plan(&G_SMALL);
static ARENA_SMALL: Arena<{ P_SMALL.bytes() }> = Arena::new();

const G_PAPER: Graph = match Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 32, 224, 224)) {
    Ok(g) => g,
    Err(_) => panic!("spec"),
};
/// The paper-sized plan, evaluated at compile time.
const P_PAPER: Plan = plan(&G_PAPER);
const _: () = assert!(P_PAPER.bytes() < keep_all_bytes(&G_PAPER));

#[test]
fn plan_is_usable_in_const_context() {
    assert_eq!(P_SMALL, plan(&G_SMALL));
    assert_eq!(P_PAPER, plan(&G_PAPER));
    assert_eq!(ARENA_SMALL.len(), P_SMALL.bytes());
    assert_eq!(ARENA_SMALL.as_slice().as_ptr() as usize % ALIGN, 0);
    check_arena_aligned(&P_SMALL, ARENA_SMALL.as_slice()).unwrap();
    // A big arena in a static goes to .bss and is aligned too.
    static BIG: std::sync::Mutex<Arena<{ P_PAPER.bytes() }>> = std::sync::Mutex::new(Arena::new());
    let mut a = BIG.lock().unwrap();
    let s = a.as_mut_slice();
    assert_eq!(s.len(), P_PAPER.bytes());
    check_arena_aligned(&P_PAPER, s).unwrap();
}

#[test]
fn arena_checks_and_carving() {
    let p = P_SMALL;
    let mut boxed = Box::new(Arena::<{ P_SMALL.bytes() + 32 }>::new());
    let buf = boxed.as_mut_slice();
    check_arena(&p, buf).unwrap();
    assert_eq!(
        check_arena(&p, &buf[..p.bytes() - 1]),
        Err(ArenaError::TooSmall {
            need: p.bytes(),
            have: p.bytes() - 1
        })
    );
    assert_eq!(
        check_arena_aligned(&p, &buf[1..]),
        Err(ArenaError::Misaligned { address_mod_16: 1 })
    );
    let tail = align_arena(&mut buf[3..]);
    assert_eq!(tail.as_ptr() as usize % ALIGN, 0);
    assert_eq!(tail.len(), p.bytes() + 32 - 16);
    check_arena_aligned(&p, tail).unwrap();

    // A non-in-place node: output, input and scratch as three disjoint slices.
    let i = 0;
    let [out, inp, scratch] = carve(
        buf,
        [p.tensor_range(i + 1), p.tensor_range(0), p.scratch_range(i)],
    )
    .unwrap();
    assert_eq!(out.len(), p.tensor_bytes(1));
    assert_eq!(inp.len(), p.tensor_bytes(0));
    assert_eq!(scratch.len(), p.scratch_bytes(0));
    inp.fill(7);
    out.fill(9);
    assert!(inp.iter().all(|&b| b == 7), "carved slices share bytes");

    let mut v = vec![0u8; 100];
    assert_eq!(
        carve(&mut v, [0..10, 5..20]).unwrap_err(),
        ArenaError::Overlap { a: 0, b: 1 }
    );
    assert_eq!(
        carve(&mut v, [90..101, 0..0]).unwrap_err(),
        ArenaError::OutOfBounds {
            start: 90,
            end: 101,
            len: 100
        }
    );
    let [a, b, c, d] = carve(&mut v, [50..60, 3..3, 0..10, 10..50]).unwrap();
    assert_eq!((a.len(), b.len(), c.len(), d.len()), (10, 0, 10, 40));
    a[0] = 1;
    c[0] = 2;
    d[0] = 3;
    assert_eq!((v[50], v[0], v[10]), (1, 2, 3));
}

#[test]
fn plan_figures() {
    eprintln!(
        "| arch | C | input | scratch | planned arena | peak live (lower bound) | every tensor kept | saving |"
    );
    eprintln!("|---|---|---|---|---|---|---|---|");
    for arch in [Arch::EcaGraspNet, Arch::GrConvNet3] {
        for c in [32usize, 16] {
            for hw in [224usize, 112] {
                let g = Graph::new(NetSpec::new(arch, 4, c, hw, hw)).unwrap();
                let keep = keep_all_bytes(&g);
                for (what, p) in [
                    ("none", plan_with_scratch(&g, &[0; MAX_NODES], 0)),
                    ("current", plan(&g)),
                ] {
                    assert!(p.bytes() >= p.peak_live_bytes());
                    eprintln!(
                        "| {arch} | {c} | {hw} x {hw} | {what} | {} | {} | {} | {:.1}x |",
                        p.bytes(),
                        p.peak_live_bytes(),
                        keep,
                        keep as f64 / p.bytes() as f64
                    );
                }
                let out = g.output_shape();
                eprintln!(
                    "|   (kernel scratch 0, decode scratch {}) |",
                    eca_grasp::grasp::stream_scratch_bytes::<i8>(
                        out.h,
                        out.w,
                        &eca_grasp::grasp::DecodeConfig::DEFAULT
                    )
                );
            }
        }
    }
    eprintln!("(\"none\": activations only; \"current\": `plan`, no kernel scratch and the streaming decoder's scratch as it is now)");
}
