//! Per-layer benchmark (`--features layer-bench`): runs one convolution layer shape
//! [`REPEAT`] times with the [`Optimized`] backend (through the [`Backend`] trait) on
//! deterministic pseudo-random int8 data, logs a checksum of the output, checks the output once
//! against the [`Reference`] backend and returns the exit code.
//!
//! The layer and the repeat count are chosen at build time, without editing code, by two
//! environment variables read with `option_env!` in const context (cargo rebuilds when they
//! change):
//!
//! * `LAYER_BENCH_SHAPE`: `conv3x3` (default), `conv4x4s2`, `conv9x9`, `convT4x4s2`, the
//!   check-only `tails3x3` and `tailsT3x3s2`, or the GG-CNN kinds `gg9x9s3`, `ggT9x9s3`,
//!   `gghead2x2` and `ggdil5x5d4` (see [`LAYERS`]);
//! * `LAYER_BENCH_REPEAT`: a decimal count, at least 1 (default 1);
//! * `LAYER_BENCH_PRECISION`: `int8` (default) or `int16`: the same shape as a 16x8
//!   convolution (TFLite's scheme: int16 input and output, int8 weights, int64 bias), run
//!   with [`Backend::wide_conv`] and checked against [`WideConv::run_direct`] (the heap-free
//!   definition the host's tests check against exact sums).
//!
//! Anything else fails the build. The instruction cost of one layer call is the difference
//! between the QEMU instruction counts of a build with `REPEAT = N` and one with `2N`
//! (`layer-bench.sh` does this): buffer filling, the reference check and the logs run once in
//! both and cancel. The repeat count is read from a static through [`core::hint::black_box`],
//! so the two builds compile to the same code and differ in one word of `.rodata`.
//!
//! Data: input int8 uniform over `-128..=127` (zero point -3), weights uniform over
//! `-127..=127`, per output channel a bias in `-1000..=1000`, a Q31 multiplier in
//! `[2^30, 2^31)` and a shift in `-12..=-10` (for these uniform weights that keeps most outputs
//! inside the int8 range; the count of clamped outputs is logged), output zero point 5, no
//! activation. All buffers are statics in `.bss` (at most 290 KB for these shapes, of 4 MiB).
//!
//! Exit codes: 0 success, 4 a kernel refused its arguments, 7 the optimized output differs
//! from the reference.

use core::hint::black_box;

use eca_grasp::graph::{ConvSpec, Shape};
use eca_grasp::kernels::wide::{ConvBias, WideConv, WideStage};
use eca_grasp::kernels::{
    Backend, ConvGeometry, ConvParams, I32s, Optimized, OutputStage, Precision, Reference,
};
use eca_grasp::quant::I64s;
use static_cell::ConstStaticCell;

/// One benchmarked layer shape.
#[derive(Clone, Copy)]
pub struct Layer {
    /// The `LAYER_BENCH_SHAPE` value that selects it.
    pub name: &'static str,
    /// Kernel, stride, padding, channels.
    pub spec: ConvSpec,
    /// Input shape.
    pub input: Shape,
}

const fn conv(in_c: usize, out_c: usize, k: usize, stride: usize, pad: usize) -> ConvSpec {
    ConvSpec {
        transposed: false,
        in_c,
        out_c,
        k,
        stride,
        pad,
        out_pad: 0,
        dilation: 1,
    }
}

/// The layer shapes `../shared/tools/qemu-insn/README.md` gives CMSIS-NN figures for, then two
/// small odd shapes that only check correctness: they reach every tail of the Cortex-M
/// micro-kernel (an odd dot-product length, an odd output-channel count, an unpaired pixel, and
/// for the transposed one phases of different tap counts), which the four even shapes and the
/// network never do.
pub const LAYERS: [Layer; 10] = [
    // conv 3x3, 64 -> 64, 28 x 28, pad 1
    Layer {
        name: "conv3x3",
        spec: conv(64, 64, 3, 1, 1),
        input: Shape::new(64, 28, 28),
    },
    // conv 4x4 stride 2, 32 -> 64, 56 -> 28, pad 1
    Layer {
        name: "conv4x4s2",
        spec: conv(32, 64, 4, 2, 1),
        input: Shape::new(32, 56, 56),
    },
    // conv 9x9, 4 -> 16, 56 x 56, pad 4
    Layer {
        name: "conv9x9",
        spec: conv(4, 16, 9, 1, 4),
        input: Shape::new(4, 56, 56),
    },
    // transposed conv 4x4 stride 2, 64 -> 32, 28 -> 56, pad 1
    Layer {
        name: "convT4x4s2",
        spec: ConvSpec {
            transposed: true,
            ..conv(64, 32, 4, 2, 1)
        },
        input: Shape::new(64, 28, 28),
    },
    // check only: conv 3x3, 3 -> 5, 15 -> 13, no padding (dot length 27, 5 channels, 13
    // pixels: the unpaired last pixel reads real inputs, not padding zeros)
    Layer {
        name: "tails3x3",
        spec: conv(3, 5, 3, 1, 0),
        input: Shape::new(3, 15, 15),
    },
    // check only: transposed conv 3x3 stride 2, 3 -> 5, 7 -> 13, pad 1 (phases of 2 and 1 taps)
    Layer {
        name: "tailsT3x3s2",
        spec: ConvSpec {
            transposed: true,
            ..conv(3, 5, 3, 2, 1)
        },
        input: Shape::new(3, 7, 7),
    },
    // GG-CNN / GG-CNN2 layer kinds the shapes above lack (no published CMSIS-NN figure), at
    // reduced spatial sizes: GG-CNN's conv1 (9x9 stride 3, 1 -> 32, 60 -> 20), its convt3
    // (transposed 9x9 stride 3 output padding 1, 16 -> 32, 20 -> 61), its 2x2 valid heads
    // (32 -> 1, 61 -> 60) and GG-CNN2's features.12 (5x5 dilation 4, 32 -> 32, 25 x 25, pad 8).
    Layer {
        name: "gg9x9s3",
        spec: conv(1, 32, 9, 3, 3),
        input: Shape::new(1, 60, 60),
    },
    Layer {
        name: "ggT9x9s3",
        spec: ConvSpec {
            transposed: true,
            out_pad: 1,
            ..conv(16, 32, 9, 3, 3)
        },
        input: Shape::new(16, 20, 20),
    },
    Layer {
        name: "gghead2x2",
        spec: conv(32, 1, 2, 1, 0),
        input: Shape::new(32, 61, 61),
    },
    Layer {
        name: "ggdil5x5d4",
        spec: ConvSpec {
            dilation: 4,
            ..conv(32, 32, 5, 1, 8)
        },
        input: Shape::new(32, 25, 25),
    },
];

const fn str_eq(a: &str, b: &str) -> bool {
    let (a, b) = (a.as_bytes(), b.as_bytes());
    if a.len() != b.len() {
        return false;
    }
    let mut i = 0;
    while i < a.len() {
        if a[i] != b[i] {
            return false;
        }
        i += 1;
    }
    true
}

const fn select_layer(name: Option<&str>) -> Layer {
    let Some(name) = name else {
        return LAYERS[0];
    };
    let mut i = 0;
    while i < LAYERS.len() {
        if str_eq(LAYERS[i].name, name) {
            return LAYERS[i];
        }
        i += 1;
    }
    panic!("LAYER_BENCH_SHAPE must be conv3x3, conv4x4s2, conv9x9, convT4x4s2, tails3x3, tailsT3x3s2, gg9x9s3, ggT9x9s3, gghead2x2 or ggdil5x5d4")
}

const fn parse_repeat(value: Option<&str>) -> u32 {
    let Some(value) = value else {
        return 1;
    };
    let digits = value.as_bytes();
    let mut n: u32 = 0;
    let mut i = 0;
    while i < digits.len() {
        let d = digits[i];
        if !d.is_ascii_digit() {
            panic!("LAYER_BENCH_REPEAT must be a decimal number");
        }
        n = match n.checked_mul(10) {
            Some(m) => match m.checked_add((d - b'0') as u32) {
                Some(v) => v,
                None => panic!("LAYER_BENCH_REPEAT is too large"),
            },
            None => panic!("LAYER_BENCH_REPEAT is too large"),
        };
        i += 1;
    }
    if n == 0 {
        panic!("LAYER_BENCH_REPEAT must be at least 1");
    }
    n
}

/// The layer this build runs (`LAYER_BENCH_SHAPE`).
pub const LAYER: Layer = select_layer(option_env!("LAYER_BENCH_SHAPE"));

/// How many times this build runs it (`LAYER_BENCH_REPEAT`).
pub const REPEAT: u32 = parse_repeat(option_env!("LAYER_BENCH_REPEAT"));

/// Whether this build runs the 16x8 form (`LAYER_BENCH_PRECISION=int16`).
pub const WIDE: bool = match option_env!("LAYER_BENCH_PRECISION") {
    None => false,
    Some(p) if str_eq(p, "int8") => false,
    Some(p) if str_eq(p, "int16") => true,
    Some(_) => panic!("LAYER_BENCH_PRECISION must be int8 or int16"),
};

/// [`REPEAT`] as data: read through [`black_box`], so the builds for two repeat counts
/// compile to the same code and differ in this one word of `.rodata`.
static REPEAT_WORD: u32 = REPEAT;

const GEOMETRY: ConvGeometry = match ConvGeometry::new(LAYER.spec, LAYER.input) {
    Ok(g) => g,
    Err(_) => panic!("the benchmark layer's geometry is invalid"),
};
const IN_LEN: usize = GEOMETRY.input_len();
const OUT_LEN: usize = GEOMETRY.output_len();
const W_LEN: usize = GEOMETRY.weight_len();
const OC: usize = LAYER.spec.out_c;

/// Multiply-accumulates of one call: `out_h * out_w * out_c * k * k * in_c` for a convolution;
/// for the transposed one the dense-equivalent `in_h * in_w * in_c * k * k * out_c` (every
/// input pixel meets every tap; the taps that land in the cropped padding are counted too).
pub const MACS: u64 = {
    let s = LAYER.spec;
    let kk = (s.k * s.k) as u64;
    if s.transposed {
        (LAYER.input.h * LAYER.input.w * s.in_c) as u64 * kk * s.out_c as u64
    } else {
        (GEOMETRY.output.h * GEOMETRY.output.w * s.out_c) as u64 * kk * s.in_c as u64
    }
};

const INPUT_ZERO_POINT: i32 = -3;
const OUTPUT_ZERO_POINT: i32 = 5;

/// The int8 form's buffers (empty in a 16x8 build, whose own are below).
const IN8: usize = if WIDE { 0 } else { IN_LEN };
const OUT8: usize = if WIDE { 0 } else { OUT_LEN };
static INPUT: ConstStaticCell<[i8; IN8]> = ConstStaticCell::new([0; IN8]);
static OUTPUT: ConstStaticCell<[i8; OUT8]> = ConstStaticCell::new([0; OUT8]);
static EXPECTED: ConstStaticCell<[i8; OUT8]> = ConstStaticCell::new([0; OUT8]);
static WEIGHTS: ConstStaticCell<[i8; W_LEN]> = ConstStaticCell::new([0; W_LEN]);
static BIAS: ConstStaticCell<[u8; 4 * OC]> = ConstStaticCell::new([0; 4 * OC]);
static MULTIPLIER: ConstStaticCell<[u8; 4 * OC]> = ConstStaticCell::new([0; 4 * OC]);
static SHIFT: ConstStaticCell<[u8; 4 * OC]> = ConstStaticCell::new([0; 4 * OC]);

/// The 16x8 form's buffers (empty in an int8 build).
const IN16: usize = if WIDE { IN_LEN } else { 0 };
const OUT16: usize = if WIDE { 2 * OUT_LEN } else { 0 };
const OC16: usize = if WIDE { OC } else { 0 };
static INPUT16: ConstStaticCell<[i16; IN16]> = ConstStaticCell::new([0; IN16]);
// The two int16 outputs in `.arena` (not initialised at boot, which QEMU's zeroed RAM makes
// all zero, as these all-zero statics are): on the M55's map the 4 MiB SRAM, where the
// transposed layer's 401,408 bytes fit beside nothing else (its DTCM holds 512 KiB in all).
#[link_section = ".arena"]
static OUTPUT16: ConstStaticCell<[u8; OUT16]> = ConstStaticCell::new([0; OUT16]);
#[link_section = ".arena"]
static EXPECTED16: ConstStaticCell<[u8; OUT16]> = ConstStaticCell::new([0; OUT16]);
static BIAS64: ConstStaticCell<[u8; 8 * OC16]> = ConstStaticCell::new([0; 8 * OC16]);

/// The workspace's one deterministic generator, with the two draws this bench makes.
struct Rng(eca_grasp::rng::Rng);

impl Rng {
    fn new(seed: u64) -> Self {
        Rng(eca_grasp::rng::Rng::new(seed))
    }

    fn next(&mut self) -> u32 {
        self.0.next_u32()
    }

    /// Uniform over `lo..=hi`.
    fn range(&mut self, lo: i32, hi: i32) -> i32 {
        self.0.range(i64::from(lo), i64::from(hi)) as i32
    }
}

fn fill_i32(bytes: &mut [u8], mut value: impl FnMut() -> i32) {
    for b in bytes.chunks_exact_mut(4) {
        b.copy_from_slice(&value().to_le_bytes());
    }
}

/// Runs the benchmark; returns the exit code (0 on success).
pub fn run() -> i32 {
    let s = LAYER.spec;
    let g = GEOMETRY;
    defmt::info!(
        "layer-bench: {=str}: {=usize} -> {=usize}, k {=usize}, stride {=usize}, pad {=usize}, {=usize}x{=usize} -> {=usize}x{=usize}",
        LAYER.name,
        s.in_c,
        s.out_c,
        s.k,
        s.stride,
        s.pad,
        g.input.h,
        g.input.w,
        g.output.h,
        g.output.w
    );
    let repeat = *black_box(&REPEAT_WORD);
    defmt::info!(
        "layer-bench: {=u64} MACs per call, {=u32} calls, backend {=str}",
        MACS,
        repeat,
        Optimized::NAME
    );

    if let Some(code) = lanes::check() {
        return code;
    }
    if WIDE {
        return run16(repeat);
    }
    let input = INPUT.take();
    let output = OUTPUT.take();
    let expected = EXPECTED.take();
    let weights = WEIGHTS.take();
    let (bias, multiplier, shift) = (BIAS.take(), MULTIPLIER.take(), SHIFT.take());

    let mut rng = Rng::new(0x2545_f491);
    input.iter_mut().for_each(|x| *x = rng.next() as u8 as i8);
    weights
        .iter_mut()
        .for_each(|w| *w = rng.range(-127, 127) as i8);
    fill_i32(bias, || rng.range(-1000, 1000));
    fill_i32(multiplier, || (1 << 30) | (rng.next() >> 2) as i32);
    fill_i32(shift, || rng.range(-12, -10));

    // The lengths are multiples of 4 by construction.
    let (Ok(bias), Ok(multiplier), Ok(shift)) =
        (I32s::new(bias), I32s::new(multiplier), I32s::new(shift))
    else {
        return 4;
    };
    let p = ConvParams {
        geometry: g,
        weights,
        layout: eca_grasp::kernels::WeightLayout::Ohwi,
        bias,
        multiplier,
        shift,
        input_zero_point: INPUT_ZERO_POINT,
        output: OutputStage::none(OUTPUT_ZERO_POINT),
    };

    // The measured part: `repeat` calls (black_box: the compiler may not assume that a call
    // is redundant).
    for _ in 0..repeat {
        if let Err(e) = Optimized::conv(
            black_box(&p),
            black_box(&input[..]),
            black_box(&mut output[..]),
        ) {
            defmt::error!("layer-bench: optimized kernel failed: {}", e);
            return 4;
        }
    }

    let crc = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);
    let out_bytes: &[u8] = bytemuck::cast_slice(&output[..]);
    let clamped = output.iter().filter(|&&q| q == -128 || q == 127).count();
    defmt::info!(
        "layer-bench: output crc32 {=u32:08x}, {=usize} of {=usize} outputs clamped to -128 or 127",
        crc.checksum(out_bytes),
        clamped,
        OUT_LEN
    );

    // Once, outside the measured difference: the reference backend must agree byte for byte.
    if let Err(e) = Reference::conv(&p, &input[..], &mut expected[..]) {
        defmt::error!("layer-bench: reference kernel failed: {}", e);
        return 4;
    }
    if output[..] != expected[..] {
        let first = output.iter().zip(expected.iter()).position(|(a, b)| a != b);
        defmt::error!(
            "layer-bench: optimized output differs from the reference (first at {=usize})",
            first.unwrap_or(0)
        );
        return 7;
    }
    defmt::info!("layer-bench: output matches the reference backend");
    0
}

/// The 16x8 form of the layer: int16 input uniform over the whole range, the int8 weights as
/// the int8 bench draws them, an int64 bias in `-2^20..=2^20`, shifts `-20..=-18` (most
/// outputs inside the int16 range), output unclamped.
fn run16(repeat: u32) -> i32 {
    let input = INPUT16.take();
    let output = OUTPUT16.take();
    let expected = EXPECTED16.take();
    let weights = WEIGHTS.take();
    let (bias, multiplier, shift) = (BIAS64.take(), MULTIPLIER.take(), SHIFT.take());
    let mut rng = Rng::new(0x1608_2545);
    input.iter_mut().for_each(|x| *x = rng.next() as u16 as i16);
    weights
        .iter_mut()
        .for_each(|w| *w = rng.range(-127, 127) as i8);
    for b in bias.chunks_exact_mut(8) {
        b.copy_from_slice(&i64::from(rng.range(-(1 << 20), 1 << 20)).to_le_bytes());
    }
    fill_i32(multiplier, || (1 << 30) | (rng.next() >> 2) as i32);
    fill_i32(shift, || rng.range(-20, -18));
    let (Ok(bias), Ok(multiplier), Ok(shift)) =
        (I64s::new(bias), I32s::new(multiplier), I32s::new(shift))
    else {
        return 4;
    };
    let p = WideConv {
        geometry: GEOMETRY,
        weights,
        layout: eca_grasp::kernels::WeightLayout::Ohwi,
        bias: ConvBias::Int64(bias),
        multiplier,
        shift,
        input: Precision::Int16,
        input_zero_point: 0,
        output: WideStage::none(Precision::Int16, 0),
    };
    let in_bytes: &[u8] = bytemuck::cast_slice(&input[..]);
    for _ in 0..repeat {
        if let Err(e) = Optimized::wide_conv(
            black_box(&p),
            black_box(in_bytes),
            black_box(&mut output[..]),
        ) {
            defmt::error!("layer-bench: optimized 16x8 kernel failed: {}", e);
            return 4;
        }
    }
    let crc = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);
    let clamped = output
        .chunks_exact(2)
        .filter(|b| matches!(i16::from_le_bytes([b[0], b[1]]), i16::MIN | i16::MAX))
        .count();
    defmt::info!(
        "layer-bench: 16x8: output crc32 {=u32:08x}, {=usize} of {=usize} outputs clamped to the int16 range",
        crc.checksum(&output[..]),
        clamped,
        OUT_LEN
    );
    if let Err(e) = p.run_direct(in_bytes, &mut expected[..]) {
        defmt::error!("layer-bench: the 16x8 definition failed: {}", e);
        return 4;
    }
    if output[..] != expected[..] {
        let first = output.iter().zip(expected.iter()).position(|(a, b)| a != b);
        defmt::error!(
            "layer-bench: optimized 16x8 output differs from the definition (first byte at {=usize})",
            first.unwrap_or(0)
        );
        return 7;
    }
    defmt::info!("layer-bench: output matches the reference backend (16x8: WideConv::run_direct)");
    0
}

/// On a Helium core: the assembly lanes against their portable model (`mve::Model`) on
/// every run length 0..=70 and on edge values, before the layer runs (exit 8 on a mismatch).
mod lanes {
    #[cfg(fw_m55)]
    pub fn check() -> Option<i32> {
        use eca_grasp::kernels::optimized::mve::{LaneParams, Lanes, Model, Stage};
        use eca_grasp::kernels::optimized::mve_asm::Mve;
        let mut rng = super::Rng::new(0x1234_5678);
        let mut buf = [[0i8; 80]; 4];
        for n in 0..=70usize {
            for b in buf.iter_mut() {
                b.iter_mut().for_each(|v| *v = rng.next() as u8 as i8);
            }
            let init = [rng.next() as i32, 7, -9, i32::MAX];
            let (mut a, mut m) = (init, init);
            Mve::dot2x2(&mut a, n, &buf[0], &buf[1], &buf[2], &buf[3]);
            Model::dot2x2(&mut m, n, &buf[0], &buf[1], &buf[2], &buf[3]);
            if a != m {
                defmt::error!("lanes: dot2x2 n {=usize}: asm {}, model {}", n, a, m);
                return Some(8);
            }
            // Several rows: run lengths n / 3 + 1 at strides n / 3 + 1 ..= n / 3 + 6.
            let rows = 1 + n % 4;
            let run = n / 3 + 1;
            let xs = run + n % 6;
            if (rows - 1) * xs + run <= 80 {
                let (mut a, mut m) = (init, init);
                Mve::dot2x2_rows(
                    &mut a, rows, run, &buf[0], &buf[1], xs, &buf[2], &buf[3], run,
                );
                Model::dot2x2_rows(
                    &mut m, rows, run, &buf[0], &buf[1], xs, &buf[2], &buf[3], run,
                );
                if a != m {
                    defmt::error!(
                        "lanes: dot2x2_rows {=usize} x {=usize}: asm {}, model {}",
                        rows,
                        run,
                        a,
                        m
                    );
                    return Some(8);
                }
            }
            let mut copied = [0i8; 80];
            Mve::copy(&mut copied[..n], &buf[1][..n]);
            if copied[..n] != buf[1][..n] || copied[n..].iter().any(|&v| v != 0) {
                defmt::error!("lanes: copy of {=usize} bytes differs", n);
                return Some(8);
            }
            // The int16 lanes of the 16x8 convolutions against plain sums.
            let mut h = [[0i16; 80]; 4];
            for b in h.iter_mut() {
                b.iter_mut().for_each(|v| *v = rng.next() as u16 as i16);
            }
            let d =
                eca_grasp::kernels::optimized::mve_asm::dot2x2_s16(n, &h[0], &h[1], &h[2], &h[3]);
            let dot = |x: &[i16], w: &[i16]| {
                x[..n].iter().zip(&w[..n]).fold(0i32, |s, (&a, &b)| {
                    s.wrapping_add(i32::from(a) * i32::from(b))
                })
            };
            let want = [
                [dot(&h[0], &h[2]), dot(&h[1], &h[2])],
                [dot(&h[0], &h[3]), dot(&h[1], &h[3])],
            ];
            if d != want {
                defmt::error!("lanes: dot2x2_s16 n {=usize}: asm {}, sums {}", n, d, want);
                return Some(8);
            }
            let (sa, sm) = (Mve::sum(&buf[0][..n]), Model::sum(&buf[0][..n]));
            if sa != sm {
                defmt::error!("lanes: sum n {=usize}: asm {=i32}, model {=i32}", n, sa, sm);
                return Some(8);
            }
        }
        let ident = LaneParams {
            bias: [0; 4],
            left: [0; 4],
            multiplier: [i32::MAX; 4],
            right: [0; 4],
        };
        let st = Stage {
            zero_point: 0,
            min: -128,
            max: 127,
        };
        let lanes_out = Mve::requantize([1, 2, 3, 4], &ident, st);
        if lanes_out != [1, 2, 3, 4] {
            defmt::error!(
                "lanes: the accumulators land in lanes {} (want [1, 2, 3, 4])",
                lanes_out
            );
            return Some(8);
        }
        let edges = [i32::MIN, -1 << 30, -3, -1, 0, 1, 3, 1 << 30, i32::MAX];
        for i in 0..400u32 {
            let acc = core::array::from_fn(|_| {
                if i % 3 == 0 {
                    edges[(rng.next() % 9) as usize]
                } else {
                    rng.next() as i32
                }
            });
            let shift = (rng.next() % 62) as i32 - 31;
            let p = LaneParams {
                bias: core::array::from_fn(|_| (rng.next() % 2001) as i32 - 1000),
                left: [shift.max(0); 4],
                multiplier: core::array::from_fn(|_| (1 << 30) | (rng.next() >> 2) as i32),
                right: [shift.min(0), shift.min(0), 0, -1],
            };
            let zp = (rng.next() % 256) as i32 - 128;
            let s = Stage {
                zero_point: zp,
                min: if i % 2 == 0 { zp } else { -128 },
                max: 127,
            };
            let (qa, qm) = (Mve::requantize(acc, &p, s), Model::requantize(acc, &p, s));
            if qa != qm {
                defmt::error!(
                    "lanes: requantize {} shift {=i32}: asm {}, model {}",
                    acc,
                    shift,
                    qa,
                    qm
                );
                return Some(8);
            }
        }
        // The vector addition against the scalar `finish`, out of place and in place.
        use eca_grasp::kernels::AddParams;
        use eca_grasp::quant::QuantParams;
        for t in 0..8u32 {
            let qa = QuantParams::new(
                0.01 + (t % 3) as f32 * 0.03,
                (rng.next() % 200) as i32 - 100,
            );
            let qb = QuantParams::new(
                0.02 + (t % 5) as f32 * 0.01,
                (rng.next() % 200) as i32 - 100,
            );
            let qo = QuantParams::new(0.015 + t as f32 * 0.02, (rng.next() % 200) as i32 - 100);
            let p = AddParams::from_quant(qa, qb, qo);
            let mut ta = [0i32; 256];
            let mut tb = [0i32; 256];
            for i in 0..256 {
                ta[i] = p.term_a(i as u8 as i8);
                tb[i] = p.term_b(i as u8 as i8);
            }
            let n = 57 + t as usize;
            let mut out = [0i8; 80];
            Mve::add_elements(&p, &ta, &tb, &buf[0][..n], &buf[1][..n], &mut out[..n]);
            let mut inplace = buf[0];
            Mve::add_elements_in_place(&p, &ta, &tb, &mut inplace[..n], &buf[1][..n]);
            for i in 0..n {
                let want = p.finish(ta[buf[0][i] as u8 as usize], tb[buf[1][i] as u8 as usize]);
                if out[i] != want || inplace[i] != want {
                    defmt::error!(
                        "lanes: add element {=usize}: asm {=i8} / {=i8}, scalar {=i8}",
                        i,
                        out[i],
                        inplace[i],
                        want
                    );
                    return Some(8);
                }
            }
            if out[n..].iter().any(|&v| v != 0) || inplace[n..] != buf[0][n..] {
                defmt::error!("lanes: add wrote past its {=usize} elements", n);
                return Some(8);
            }
        }
        defmt::info!("lanes: the Helium assembly equals its model (dot2x2, dot2x2_rows, copy and sum on lengths 0..=70, dot2x2_s16 against plain sums on the same lengths, 400 requantizations, 8 vector additions)");
        None
    }

    #[cfg(not(fw_m55))]
    pub fn check() -> Option<i32> {
        None
    }
}
