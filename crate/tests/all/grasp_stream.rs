//! The streaming decoder ([`GraspStream`]) against the whole-map decoder ([`decode`],
//! [`decode_int8`]), which stays the reference: bit-identical grasps (same peaks, same order,
//! same angle / length / width / quality bits) on seeded random maps with planted peaks,
//! plateaus, thresholds, borders, NaN-free extremes and every N from 1 to 8; and bad input
//! as typed errors.

use eca_grasp::grasp::{
    decode, decode_int8, decode_scratch_len_for, stream_raw_len, stream_scratch_len, DecodeConfig,
    DecodeError, Grasp, GraspStream, MapKind, Precision, QuantMap, RowQuant, StreamError,
};
use eca_grasp::rng::Rng;

fn bits(g: &[Grasp]) -> Vec<[u32; 6]> {
    g.iter()
        .map(|g| [g.row, g.col, g.angle, g.length, g.width, g.quality].map(|v| v.to_bits()))
        .collect()
}

/// A random quality map of one of several kinds.
fn quality_map(rng: &mut Rng, h: usize, w: usize, kind: usize) -> Vec<f32> {
    let mut m = vec![0f32; h * w];
    match kind {
        // Uniform noise.
        0 => m.iter_mut().for_each(|v| *v = rng.uniform(-1.0, 2.0)),
        // Blocky plateaus of a few levels (+0.0 and -0.0 mixed): ties everywhere.
        1 => {
            const LEVELS: [f32; 7] = [0.0, -0.0, 0.1, 0.3, 0.3, 0.8, 1.0];
            let (bh, bw) = (1 + rng.below(6), 1 + rng.below(6));
            let gw = w.div_ceil(bw);
            let grid: Vec<f32> = (0..h.div_ceil(bh) * gw)
                .map(|_| LEVELS[rng.below(7)])
                .collect();
            for r in 0..h {
                for c in 0..w {
                    m[r * w + c] = grid[(r / bh) * gw + c / bw];
                }
            }
        }
        // Planted Gaussian peaks (some twins of equal height at chosen spacings, some near
        // the border), rounded to 1/64 so that ties happen near the maxima.
        2 => {
            let mut peaks: Vec<(f32, f32, f32, f32)> = (0..1 + rng.below(6))
                .map(|_| {
                    (
                        rng.uniform(0.0, h as f32),
                        rng.uniform(0.0, w as f32),
                        rng.uniform(0.2, 1.5),
                        rng.uniform(2.0, 80.0),
                    )
                })
                .collect();
            if rng.below(2) == 1 {
                // An equal twin at a Chebyshev distance around a typical min_distance.
                let (r, c, a, s) = peaks[0];
                let dist = [1.0, 2.0, 3.0, 19.0, 20.0, 21.0][rng.below(6)];
                peaks.push((r, c + dist, a, s));
            }
            for r in 0..h {
                for c in 0..w {
                    let mut v = 0.03 * rng.uniform(0.0, 1.0);
                    for &(pr, pc, a, s2) in &peaks {
                        let d2 = (r as f32 - pr).powi(2) + (c as f32 - pc).powi(2);
                        v += a * (-d2 / s2).exp();
                    }
                    m[r * w + c] = (v * 64.0).round() / 64.0;
                }
            }
        }
        // Constant (the trivial map), sometimes with one higher pixel or a saturated square.
        3 => {
            m.iter_mut().for_each(|v| *v = 0.5);
            match rng.below(3) {
                0 => {}
                1 => {
                    let i = rng.below(h * w);
                    m[i] = 0.9;
                }
                _ => {
                    let (r0, c0) = (rng.below(h), rng.below(w));
                    let s = 1 + rng.below(30);
                    for r in r0..(r0 + s).min(h) {
                        for c in c0..(c0 + s).min(w) {
                            m[r * w + c] = 1.0;
                        }
                    }
                }
            }
        }
        // NaN-free extremes: huge, tiny, subnormal and zero values of both signs.
        4 => {
            const X: [f32; 9] = [1e30, -1e30, 3e25, 1e-40, -1e-40, 0.0, -0.0, 1e-30, 7.5];
            m.iter_mut().for_each(|v| *v = X[rng.below(9)]);
        }
        // A saturated plateau (as an int8 head clipping at 127) in low noise.
        _ => {
            m.iter_mut().for_each(|v| *v = rng.uniform(0.0, 0.1));
            let (r0, c0) = (rng.below(h), rng.below(w));
            let (sh, sw) = (1 + rng.below(h), 1 + rng.below(w));
            for r in r0..(r0 + sh).min(h) {
                for c in c0..(c0 + sw).min(w) {
                    m[r * w + c] = 1.27;
                }
            }
        }
    }
    m
}

fn stream_f32<const N: usize>(
    maps: &[Vec<f32>; 4],
    h: usize,
    w: usize,
    cfg: &DecodeConfig,
) -> Vec<Grasp> {
    let mut floats = vec![f32::NAN; stream_scratch_len(h, w, cfg)];
    let mut raw = vec![f32::NAN; stream_raw_len(h, w, cfg)];
    let mut s = GraspStream::<f32, N>::new(h, w, cfg, &mut floats, &mut raw).unwrap();
    for y in 0..h {
        let row = |m: usize| &maps[m][y * w..(y + 1) * w];
        s.push_row(y, row(0), row(1), row(2), row(3)).unwrap();
    }
    s.finish().unwrap().to_vec()
}

fn whole_f32<const N: usize>(
    maps: &[Vec<f32>; 4],
    h: usize,
    w: usize,
    cfg: &DecodeConfig,
) -> Vec<Grasp> {
    let mut scratch = vec![f32::NAN; decode_scratch_len_for(h, w, cfg)];
    decode::<N>(
        &maps[0],
        &maps[1],
        &maps[2],
        &maps[3],
        h,
        w,
        &mut scratch,
        cfg,
    )
    .unwrap()
    .to_vec()
}

/// Compares the two decoders with output capacity `N`; returns the grasp count.
fn check<const N: usize>(maps: &[Vec<f32>; 4], h: usize, w: usize, cfg: &DecodeConfig) -> usize {
    let old = whole_f32::<N>(maps, h, w, cfg);
    let new = stream_f32::<N>(maps, h, w, cfg);
    assert_eq!(bits(&new), bits(&old), "N {N} {h}x{w} {cfg:?}");
    old.len()
}

fn check_all_n(maps: &[Vec<f32>; 4], h: usize, w: usize, cfg: &DecodeConfig) -> usize {
    check::<1>(maps, h, w, cfg)
        + check::<2>(maps, h, w, cfg)
        + check::<3>(maps, h, w, cfg)
        + check::<4>(maps, h, w, cfg)
        + check::<5>(maps, h, w, cfg)
        + check::<6>(maps, h, w, cfg)
        + check::<7>(maps, h, w, cfg)
        + check::<8>(maps, h, w, cfg)
}

fn random_config(rng: &mut Rng) -> DecodeConfig {
    let d = [0usize, 1, 2, 3, 5, 8, 20, 20][rng.below(8)];
    let eb = [0, d, 1, 3, 20, 25][rng.below(6)];
    let thr = [0.2f32, 0.2, -2.0, 0.0, 0.6, -1e31][rng.below(6)];
    let num_peaks = [1usize, 2, 3, 5, 8, 100, 0][rng.below(7)];
    let precision = if rng.below(3) == 0 {
        Precision::F32
    } else {
        Precision::F64
    };
    let sig = [2.0, 2.0, 1.0, 0.0, 0.5, 3.0];
    let (q_sigma, angle_sigma, width_sigma) = if rng.below(2) == 0 {
        (2.0, 2.0, 1.0)
    } else {
        (sig[rng.below(6)], sig[rng.below(6)], sig[rng.below(6)])
    };
    DecodeConfig {
        num_peaks,
        threshold_abs: thr,
        min_distance: d,
        exclude_border: eb,
        q_sigma,
        angle_sigma,
        width_sigma,
        precision,
        ..DecodeConfig::DEFAULT
    }
}

#[test]
fn float_stream_equals_whole_map_decoder_on_random_scenes() {
    let mut rng = Rng::new(0x5eed_2201);
    let sizes = [
        (1, 1),
        (1, 17),
        (17, 1),
        (3, 4),
        (12, 12),
        (24, 40),
        (41, 41),
        (45, 30),
        (64, 64),
        (80, 50),
    ];
    let (mut scenes, mut grasps) = (0, 0);
    for round in 0..30 {
        for &(h, w) in &sizes {
            let kind = rng.below(6);
            let q = quality_map(&mut rng, h, w, kind);
            let extreme = kind == 4 && round % 2 == 0;
            let side = |rng: &mut Rng| -> Vec<f32> {
                (0..h * w)
                    .map(|_| {
                        if extreme {
                            [1e30f32, -1e30, 0.0, -0.0, 1e-40][rng.below(5)]
                        } else {
                            rng.uniform(-1.0, 1.0)
                        }
                    })
                    .collect()
            };
            let maps = [q, side(&mut rng), side(&mut rng), side(&mut rng)];
            let cfg = random_config(&mut rng);
            grasps += check_all_n(&maps, h, w, &cfg);
            // And the reference configuration on the same maps.
            grasps += check_all_n(&maps, h, w, &DecodeConfig::DEFAULT);
            scenes += 2;
        }
    }
    assert_eq!(scenes, 30 * sizes.len() * 2);
    assert!(
        grasps > scenes * 3,
        "{grasps} grasps in {scenes} scenes x 8 N"
    );
}

/// Four int8 heads and their quantization (the quality head from a float scene).
fn int8_heads(rng: &mut Rng, h: usize, w: usize, kind: usize) -> [(Vec<i8>, RowQuant); 4] {
    let qf = quality_map(rng, h, w, [0, 1, 2, 3, 5][kind % 5]);
    let qq = RowQuant {
        scale: 0.01,
        zero_point: -100,
    };
    let q8 = qf
        .iter()
        .map(|&v| ((v / 0.01).round() as i32 - 100).clamp(-128, 127) as i8)
        .collect();
    let mut noise = || (0..h * w).map(|_| rng.i8()).collect::<Vec<i8>>();
    [
        (q8, qq),
        (
            noise(),
            RowQuant {
                scale: 1.0 / 127.0,
                zero_point: 0,
            },
        ),
        (
            noise(),
            RowQuant {
                scale: 1.0 / 127.0,
                zero_point: 3,
            },
        ),
        (
            noise(),
            RowQuant {
                scale: 0.002,
                zero_point: -128,
            },
        ),
    ]
}

fn check_int8<const N: usize>(
    heads: &[(Vec<i8>, RowQuant); 4],
    h: usize,
    w: usize,
    cfg: &DecodeConfig,
) -> usize {
    let qm = |m: usize| QuantMap {
        data: &heads[m].0,
        scale: heads[m].1.scale,
        zero_point: heads[m].1.zero_point,
    };
    let mut scratch = vec![f32::NAN; decode_scratch_len_for(h, w, cfg)];
    let old = decode_int8::<N>(qm(0), qm(1), qm(2), qm(3), h, w, &mut scratch, cfg).unwrap();
    let mut floats = vec![f32::NAN; stream_scratch_len(h, w, cfg)];
    let mut raw = vec![0i8; stream_raw_len(h, w, cfg)];
    let quant = [heads[0].1, heads[1].1, heads[2].1, heads[3].1];
    let mut s = GraspStream::<i8, N>::new_int8(h, w, cfg, quant, &mut floats, &mut raw).unwrap();
    // Two frames through the same decoder: reset must forget the first.
    for frame in 0..2 {
        if frame == 1 {
            s.reset();
        }
        for y in 0..h {
            let row = |m: usize| &heads[m].0[y * w..(y + 1) * w];
            s.push_row(y, row(0), row(1), row(2), row(3)).unwrap();
        }
        let new = s.finish().unwrap();
        assert_eq!(bits(&new), bits(&old), "int8 N {N} {h}x{w} {cfg:?}");
    }
    old.len()
}

#[test]
fn int8_stream_equals_int8_whole_map_decoder() {
    let mut rng = Rng::new(0x5eed_2202);
    let sizes = [
        (1, 1),
        (9, 13),
        (40, 40),
        (64, 48),
        (23, 90),
        (50, 1),
        (96, 96),
    ];
    let (mut scenes, mut grasps) = (0, 0);
    for round in 0..12 {
        for &(h, w) in &sizes {
            let heads = int8_heads(&mut rng, h, w, round);
            let cfg = if round % 2 == 0 {
                DecodeConfig::DEFAULT
            } else {
                random_config(&mut rng)
            };
            grasps += check_int8::<1>(&heads, h, w, &cfg)
                + check_int8::<2>(&heads, h, w, &cfg)
                + check_int8::<3>(&heads, h, w, &cfg)
                + check_int8::<4>(&heads, h, w, &cfg)
                + check_int8::<5>(&heads, h, w, &cfg)
                + check_int8::<6>(&heads, h, w, &cfg)
                + check_int8::<7>(&heads, h, w, &cfg)
                + check_int8::<8>(&heads, h, w, &cfg);
            scenes += 1;
        }
    }
    assert!(grasps > scenes * 3, "{grasps} grasps in {scenes} scenes");
}

/// Hand-made tie and border cases, with every N.
#[test]
fn plateaus_ties_and_borders() {
    let (h, w) = (60, 70);
    let flat = |v: f32| vec![v; h * w];
    let side = [flat(1.0), flat(0.0), flat(0.3)];
    let with_q = |q: Vec<f32>| [q, side[0].clone(), side[1].clone(), side[2].clone()];
    let cfg = |d: usize, eb: usize| DecodeConfig {
        num_peaks: 8,
        min_distance: d,
        exclude_border: eb,
        q_sigma: 0.0, // no smoothing: the planted values are the smoothed ones
        ..DecodeConfig::DEFAULT
    };
    let mut cases: Vec<(Vec<f32>, DecodeConfig)> = Vec::new();
    // A row plateau: accepted every d columns.
    let mut q = flat(0.0);
    for c in 5..60 {
        q[30 * w + c] = 1.0;
    }
    cases.push((q.clone(), cfg(3, 0)));
    cases.push((q.clone(), cfg(20, 2)));
    // A square plateau.
    let mut q = flat(0.0);
    for r in 10..40 {
        for c in 10..45 {
            q[r * w + c] = 0.7;
        }
    }
    cases.push((q.clone(), cfg(4, 0)));
    cases.push((q.clone(), cfg(20, 20)));
    // Equal separate peaks (row-major order), one exactly on the last allowed row / column,
    // one just inside the border, one exactly at the threshold.
    let mut q = flat(0.0);
    q[25 * w + 50] = 0.9;
    q[45 * w + 10] = 0.9;
    q[(h - 21) * w + (w - 21)] = 0.8;
    q[19 * w + 30] = 5.0;
    q[35 * w + 35] = 0.2;
    cases.push((q.clone(), cfg(5, 20)));
    cases.push((q.clone(), cfg(0, 20)));
    cases.push((q, cfg(1, 0)));
    // The trivial map and a map with one pixel above it.
    cases.push((flat(0.5), cfg(20, 0)));
    let mut q = flat(0.5);
    q[10 * w + 10] = 0.6;
    cases.push((q, cfg(20, 0)));
    // +0.0 / -0.0 plateaus above a negative threshold.
    let mut q = flat(-1.0);
    for c in 20..40 {
        q[30 * w + c] = if c % 2 == 0 { 0.0 } else { -0.0 };
    }
    cases.push((
        q,
        DecodeConfig {
            threshold_abs: -0.5,
            ..cfg(3, 0)
        },
    ));
    let mut total = 0;
    for (q, c) in cases {
        let maps = with_q(q);
        total += check_all_n(&maps, h, w, &c);
        // And smoothed, as the reference does.
        total += check_all_n(&maps, h, w, &DecodeConfig { q_sigma: 2.0, ..c });
    }
    assert!(total > 50, "{total}");
}

#[test]
fn bad_rows_are_typed_errors() {
    let (h, w) = (60, 64);
    let cfg = DecodeConfig {
        num_peaks: 4,
        ..DecodeConfig::DEFAULT
    };
    let mut floats = vec![0f32; stream_scratch_len(h, w, &cfg)];
    let mut raw = vec![0f32; stream_raw_len(h, w, &cfg)];
    let mut q = vec![0f32; h * w];
    q[30 * w + 33] = 20.0;
    q[31 * w + 21] = 19.0;
    let maps: [Vec<f32>; 4] = [q, vec![1.0; h * w], vec![0.0; h * w], vec![0.2; h * w]];
    let want = whole_f32::<4>(&maps, h, w, &cfg);
    let mut s = GraspStream::<f32, 4>::new(h, w, &cfg, &mut floats, &mut raw).unwrap();
    let row = |m: usize, y: usize| &maps[m][y * w..(y + 1) * w];
    assert_eq!(
        s.finish(),
        Err(StreamError::TooFewRows {
            expected: h,
            pushed: 0
        })
    );
    for y in 0..h {
        // Before each good row, a series of bad pushes that must change nothing.
        assert_eq!(
            s.push_row(y + 1, row(0, y), row(1, y), row(2, y), row(3, y)),
            Err(StreamError::RowOutOfOrder {
                expected: y,
                found: y + 1
            })
        );
        if y > 0 {
            assert_eq!(
                s.push_row(y - 1, row(0, y), row(1, y), row(2, y), row(3, y)),
                Err(StreamError::RowOutOfOrder {
                    expected: y,
                    found: y - 1
                })
            );
        }
        assert_eq!(
            s.push_row(y, row(0, y), row(1, y), &row(2, y)[1..], row(3, y)),
            Err(StreamError::RowLength {
                map: MapKind::Sin,
                expected: w,
                found: w - 1
            })
        );
        let long = vec![0f32; w + 1];
        assert!(matches!(
            s.push_row(y, &long, row(1, y), row(2, y), row(3, y)),
            Err(StreamError::RowLength {
                map: MapKind::Quality,
                ..
            })
        ));
        let mut bad = row(3, y).to_vec();
        bad[y % w] = if y % 2 == 0 {
            f32::NAN
        } else {
            f32::NEG_INFINITY
        };
        assert_eq!(
            s.push_row(y, row(0, y), row(1, y), row(2, y), &bad),
            Err(StreamError::NonFinite {
                map: MapKind::Width,
                row: y,
                col: y % w
            })
        );
        assert_eq!(s.rows_pushed(), y);
        s.push_row(y, row(0, y), row(1, y), row(2, y), row(3, y))
            .unwrap();
        if y + 1 < h {
            assert!(matches!(s.finish(), Err(StreamError::TooFewRows { .. })));
        }
    }
    assert_eq!(
        s.push_row(h, row(0, 0), row(1, 0), row(2, 0), row(3, 0)),
        Err(StreamError::TooManyRows { h })
    );
    assert_eq!(
        s.push_row(0, row(0, 0), row(1, 0), row(2, 0), row(3, 0)),
        Err(StreamError::TooManyRows { h })
    );
    let got = s.finish().unwrap();
    assert!(!want.is_empty());
    assert_eq!(bits(&got), bits(&want));
    // The errors print.
    let e = StreamError::RowOutOfOrder {
        expected: 3,
        found: 5,
    };
    assert_eq!(e.to_string(), "row 5 pushed, expected row 3");
    assert!(StreamError::NonFinite {
        map: MapKind::Cos,
        row: 1,
        col: 2
    }
    .to_string()
    .contains("cos map"));
}

#[test]
fn bad_construction_and_int8_are_typed_errors() {
    let (h, w) = (30, 25);
    let cfg = DecodeConfig::DEFAULT;
    let need = stream_scratch_len(h, w, &cfg);
    let need_raw = stream_raw_len(h, w, &cfg);
    let mut floats = vec![0f32; need];
    let mut raw = vec![0f32; need_raw];
    assert!(matches!(
        GraspStream::<f32, 1>::new(h, w, &cfg, &mut floats[..need - 1], &mut raw),
        Err(StreamError::ScratchTooSmall { need: n, have }) if n == need && have == need - 1
    ));
    assert!(matches!(
        GraspStream::<f32, 1>::new(h, w, &cfg, &mut floats, &mut raw[..need_raw - 1]),
        Err(StreamError::RawScratchTooSmall { need: n, .. }) if n == need_raw
    ));
    assert!(matches!(
        GraspStream::<f32, 1>::new(0, w, &cfg, &mut floats, &mut raw),
        Err(StreamError::Config(DecodeError::EmptyMap { .. }))
    ));
    assert!(matches!(
        GraspStream::<f32, 1>::new(h, 70_000, &cfg, &mut floats, &mut raw),
        Err(StreamError::Config(DecodeError::MapTooLarge { .. }))
    ));
    let bad_sigma = DecodeConfig {
        angle_sigma: f64::NAN,
        ..cfg
    };
    assert!(matches!(
        GraspStream::<f32, 1>::new(h, w, &bad_sigma, &mut floats, &mut raw),
        Err(StreamError::Config(DecodeError::BadSigma { .. }))
    ));
    // int8: bad quantization, and a dequantized value that overflows to infinity.
    let ok = RowQuant {
        scale: 0.01,
        zero_point: 0,
    };
    let mut raw8 = vec![0i8; need_raw];
    let mut q = [ok; 4];
    q[2].zero_point = 200;
    assert!(matches!(
        GraspStream::<i8, 1>::new_int8(h, w, &cfg, q, &mut floats, &mut raw8),
        Err(StreamError::Config(DecodeError::BadQuant {
            map: MapKind::Sin,
            ..
        }))
    ));
    let mut q = [ok; 4];
    q[1].scale = f32::MAX;
    let mut s = GraspStream::<i8, 1>::new_int8(h, w, &cfg, q, &mut floats, &mut raw8).unwrap();
    let zero = vec![0i8; w];
    let mut cos = zero.clone();
    s.push_row(0, &zero, &cos, &zero, &zero).unwrap();
    cos[7] = -3;
    assert_eq!(
        s.push_row(1, &zero, &cos, &zero, &zero),
        Err(StreamError::NonFinite {
            map: MapKind::Cos,
            row: 1,
            col: 7
        })
    );
    assert_eq!(s.rows_pushed(), 1);
}
