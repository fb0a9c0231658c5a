//! One precisely corrupted blob per [`BlobError`] variant (and per distinct check where a
//! variant covers several): each must give exactly the expected error.
#![cfg(feature = "std")] // the writer builds the test blobs

use crate::blob_common::*;
use eca_grasp::blob::{
    header as h, layer_table_offset, metadata_offset, record as r, reseal, write_blob, BlobError,
    LayerOp, Model, CRC_LEN, FORMAT_VERSION, HEADER_LEN, MAX_FRAME_MACS, MAX_INPUT_SIDE,
    TENSOR_QUANT_LEN,
};
use eca_grasp::graph::{Arch, Graph, NetSpec, Op, SpecError};
use eca_grasp::kernels::{Buffer, KernelError, Precision, RescaleOf};
use eca_grasp::quant::{SCALE_MAX, SCALE_MIN};
use std::collections::BTreeSet;

struct Case {
    bytes: Vec<u8>,
    graph: Graph,
}

impl Case {
    fn eca() -> Case {
        let spec = small_specs()[0];
        Case {
            bytes: random_blob(spec, 11),
            graph: Graph::new(spec).unwrap(),
        }
    }
    fn ggcnn2() -> Case {
        let spec = small_specs()[3];
        Case {
            bytes: random_blob(spec, 13),
            graph: Graph::new(spec).unwrap(),
        }
    }
    fn grconv() -> Case {
        let spec = small_specs()[1];
        Case {
            bytes: random_blob(spec, 12),
            graph: Graph::new(spec).unwrap(),
        }
    }
    /// Applies `f`, recomputes the CRC and parses.
    fn sealed(&self, f: impl FnOnce(&mut Vec<u8>, &Graph)) -> BlobError {
        let mut b = self.bytes.clone();
        f(&mut b, &self.graph);
        reseal(&mut b);
        Model::from_bytes(&b).expect_err("corruption must be detected")
    }
    /// Applies `f` without fixing the CRC.
    fn raw(&self, f: impl FnOnce(&mut Vec<u8>, &Graph)) -> BlobError {
        let mut b = self.bytes.clone();
        f(&mut b, &self.graph);
        Model::from_bytes(&b).expect_err("corruption must be detected")
    }
    fn node(&self, label: &str) -> usize {
        self.graph.tensor_by_label(label).unwrap() - 1
    }
    fn first(&self, pred: impl Fn(&Op) -> bool) -> usize {
        self.graph.nodes().iter().position(|n| pred(&n.op)).unwrap()
    }
}

fn shift(of: RescaleOf, found: i32) -> KernelError {
    KernelError::Shift { of, found }
}
fn multiplier(of: RescaleOf, found: i32) -> KernelError {
    KernelError::Multiplier { of, found }
}
fn zero_point(of: Buffer, found: i32) -> KernelError {
    KernelError::ZeroPoint { of, found }
}

/// Defines [`variant`], an exhaustive `match` over `BlobError` (no wildcard arm: the enum is
/// not `#[non_exhaustive]`) naming each variant, and [`ALL_VARIANTS`], the same names. A new
/// variant does not compile until it is listed here, and then the coverage check of
/// `every_variant_is_produced_precisely` fails until a malformed blob below produces it.
macro_rules! blob_error_variants {
    ($($v:ident),* $(,)?) => {
        /// The name of `e`'s variant.
        fn variant(e: &BlobError) -> &'static str {
            match e {
                $(BlobError::$v { .. } => stringify!($v),)*
            }
        }
        /// Every variant of `BlobError`; the test fails when one of them is never produced.
        const ALL_VARIANTS: &[&str] = &[$(stringify!($v)),*];
    };
}

blob_error_variants!(
    Truncated,
    BadMagic,
    UnsupportedVersion,
    DeclaredLengthTooSmall,
    TrailingBytes,
    CrcMismatch,
    ReservedNonZero,
    UnknownArch,
    InputTooLarge,
    TooManyMacs,
    Spec,
    NodeCount,
    MetadataNotUtf8,
    BadScale,
    BadZeroPoint,
    BadPrecision,
    PrecisionMismatch,
    UnknownOp,
    BadWeightLayout,
    OpMismatch,
    LayerMismatch,
    ScalarCount,
    SectionCount,
    Parameter,
    ZeroPointMismatch,
    QuantMismatch,
    ReluFloor,
    SectionMisaligned,
    SectionLength,
    SectionOutOfBounds,
    SectionOverlap,
    BadWeight,
    WriterInput,
);

/// `bytes` (a version-2 blob) as version 3: every tensor entry's zero point as `i16`, its
/// precision int8.
fn to_v3(bytes: &[u8], g: &Graph) -> Vec<u8> {
    let mut b = bytes.to_vec();
    set_u16(&mut b, h::VERSION, 3);
    for t in 0..g.tensor_count() {
        let at = HEADER_LEN + TENSOR_QUANT_LEN * t + 4;
        let zp = i32::from_le_bytes(b[at..at + 4].try_into().unwrap());
        b[at..at + 2].copy_from_slice(&(zp as i16).to_le_bytes());
        b[at + 2] = 0;
        b[at + 3] = 0;
    }
    reseal(&mut b);
    b
}

/// A version-2 blob rewritten as version 3 (all int8) gives the same maps.
#[test]
fn version_2_blobs_equal_their_version_3_form() {
    for spec in small_specs() {
        let blob = random_blob(spec, 21);
        let g = Graph::new(spec).unwrap();
        let v3 = to_v3(&blob, &g);
        let (a, b) = (
            Model::from_bytes(&blob).unwrap(),
            Model::from_bytes(&v3).unwrap(),
        );
        assert!(b.is_int8());
        for kind in 0..3 {
            let f = frame(&a, kind, 5);
            assert_eq!(run_both(&a, &f), run_both(&b, &f), "{spec:?}");
        }
    }
}

#[test]
fn every_variant_is_produced_precisely() {
    let mut seen: Vec<(BlobError, BlobError)> = Vec::new();
    let mut check = |got: BlobError, want: BlobError| {
        // Compared through Debug so that a NaN scale equals itself.
        assert_eq!(format!("{got:?}"), format!("{want:?}"));
        assert!(!format!("{got}").is_empty());
        seen.push((got, want));
    };
    let e = Case::eca();
    let gr = Case::grconv();
    let len = e.bytes.len();
    let n = e.graph.len();

    // Framing.
    check(
        Model::from_bytes(&e.bytes[..len - 1]).unwrap_err(),
        BlobError::Truncated {
            need: len,
            have: len - 1,
        },
    );
    check(
        Model::from_bytes(&e.bytes[..20]).unwrap_err(),
        BlobError::Truncated {
            need: HEADER_LEN,
            have: 20,
        },
    );
    check(
        Model::from_bytes(&e.bytes[..5]).unwrap_err(),
        BlobError::Truncated {
            need: HEADER_LEN,
            have: 5,
        },
    );
    check(
        Model::from_bytes(&[]).unwrap_err(),
        BlobError::Truncated {
            need: HEADER_LEN,
            have: 0,
        },
    );
    check(
        e.raw(|b, _| b[3] ^= 0x20),
        BlobError::BadMagic {
            found: *b"ECAgRASP",
        },
    );
    check(
        Model::from_bytes(b"PK\x03").unwrap_err(),
        BlobError::BadMagic {
            found: [b'P', b'K', 3, 0, 0, 0, 0, 0],
        },
    );
    check(
        e.raw(|b, _| set_u16(b, h::VERSION, FORMAT_VERSION + 1)),
        BlobError::UnsupportedVersion {
            found: FORMAT_VERSION + 1,
            expected: FORMAT_VERSION,
        },
    );
    check(
        e.raw(|b, _| set_u32(b, h::TOTAL_LEN, 35)),
        BlobError::DeclaredLengthTooSmall {
            declared: 35,
            min: (HEADER_LEN + CRC_LEN) as u64,
        },
    );
    check(
        e.sealed(|b, _| set_u32(b, h::METADATA_LEN, u32::MAX)),
        BlobError::DeclaredLengthTooSmall {
            declared: len as u32,
            min: metadata_offset(n) as u64 + u32::MAX as u64 + CRC_LEN as u64,
        },
    );
    check(
        e.raw(|b, _| b.push(0)),
        BlobError::TrailingBytes {
            declared: len,
            have: len + 1,
        },
    );
    {
        let mut b = e.bytes.clone();
        let (off, _) = section(&b, &e.graph, 0, 0);
        b[off] ^= 1;
        let stored = get_u32(&b, len - 4);
        let computed = eca_grasp::blob::crc32(&b[..len - 4]);
        assert_ne!(stored, computed);
        check(
            Model::from_bytes(&b).unwrap_err(),
            BlobError::CrcMismatch { stored, computed },
        );
    }

    // Header contents.
    check(
        e.sealed(|b, _| b[h::RESERVED0] = 1),
        BlobError::ReservedNonZero {
            offset: h::RESERVED0,
        },
    );
    check(
        e.sealed(|b, _| set_u16(b, h::RESERVED1, 0x100)),
        BlobError::ReservedNonZero {
            offset: h::RESERVED1,
        },
    );
    check(
        e.sealed(|b, _| b[h::ARCH] = 9),
        BlobError::UnknownArch { code: 9 },
    );
    check(
        e.sealed(|b, _| set_u16(b, h::IN_CHANNELS, 2)),
        BlobError::Spec(SpecError::InChannels { found: 2 }),
    );
    check(
        e.sealed(|b, _| set_u16(b, h::HEIGHT, 18)),
        BlobError::Spec(SpecError::Resolution {
            height: 18,
            width: 16,
        }),
    );
    // The work of one frame: sides over MAX_INPUT_SIDE (before the graph is built, so a side
    // over Graph's own 4096 is this error too), then the MACs.
    for (height, width) in [
        (1028u16, 16u16),
        (16, 1028),
        (4096, 4096),
        (4100, 16),
        (u16::MAX, 1),
    ] {
        check(
            e.sealed(|b, _| {
                set_u16(b, h::HEIGHT, height);
                set_u16(b, h::WIDTH, width);
            }),
            BlobError::InputTooLarge {
                height: height as usize,
                width: width as usize,
                max: MAX_INPUT_SIDE,
            },
        );
    }
    {
        // ECA-GraspNet C = 16 (2.64 G at 224 x 224) at 1024 x 1024: 55.2 G.
        let spec = NetSpec::new(Arch::EcaGraspNet, 4, 16, 224, 224);
        let big = Case {
            bytes: random_blob(spec, 15),
            graph: Graph::new(spec).unwrap(),
        };
        let macs = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 16, 1024, 1024))
            .unwrap()
            .macs();
        assert_eq!(macs, 55_163_486_208);
        check(
            big.sealed(|b, _| {
                set_u16(b, h::HEIGHT, 1024);
                set_u16(b, h::WIDTH, 1024);
            }),
            BlobError::TooManyMacs {
                macs,
                max: MAX_FRAME_MACS,
            },
        );
    }
    check(
        e.sealed(|b, _| set_u16(b, h::NODE_COUNT, n as u16 - 1)),
        BlobError::NodeCount {
            found: n - 1,
            expected: n,
        },
    );
    // Arch switched to GR-ConvNet3: another node count.
    check(
        e.sealed(|b, _| b[h::ARCH] = 2),
        BlobError::NodeCount {
            found: n,
            expected: gr.graph.len(),
        },
    );
    // Padding between the tensor-quant table and the layer table (ECA: 29 tensors -> 264 ->
    // 272), and between the metadata and the data region.
    let quant_end = HEADER_LEN + TENSOR_QUANT_LEN * (n + 1);
    assert!(
        quant_end < layer_table_offset(n),
        "the test needs padding here"
    );
    check(
        e.sealed(|b, _| b[quant_end + 1] = 7),
        BlobError::ReservedNonZero {
            offset: quant_end + 1,
        },
    );
    let meta_len = get_u32(&e.bytes, h::METADATA_LEN) as usize;
    let meta_end = metadata_offset(n) + meta_len;
    assert!(
        meta_end < data_start(&e.bytes, &e.graph),
        "the test needs padding here"
    );
    check(
        e.sealed(|b, _| b[meta_end] = 1),
        BlobError::ReservedNonZero { offset: meta_end },
    );
    check(
        e.sealed(|b, _| b[metadata_offset(n) + 2] = 0xFF),
        BlobError::MetadataNotUtf8 { valid_up_to: 2 },
    );

    // Tensor quantization.
    let q = |t: usize| HEADER_LEN + TENSOR_QUANT_LEN * t;
    // Not positive, infinite, or outside the sane range (3.4e38 made every length infinite).
    for bad in [
        0.0f32,
        -0.5,
        f32::INFINITY,
        f32::MAX,
        3.4e38,
        SCALE_MAX * 1.01,
        SCALE_MIN / 2.0,
        f32::MIN_POSITIVE,
    ] {
        check(
            e.sealed(|b, _| b[q(3)..q(3) + 4].copy_from_slice(&bad.to_le_bytes())),
            BlobError::BadScale {
                tensor: 3,
                scale: bad,
            },
        );
    }
    {
        let got = e.sealed(|b, _| b[q(0)..q(0) + 4].copy_from_slice(&f32::NAN.to_le_bytes()));
        assert!(matches!(got, BlobError::BadScale { tensor: 0, scale } if scale.is_nan()));
        check(
            got,
            BlobError::BadScale {
                tensor: 0,
                scale: f32::NAN,
            },
        );
    }
    check(
        e.sealed(|b, _| set_i32(b, q(5) + 4, 128)),
        BlobError::BadZeroPoint {
            tensor: 5,
            found: 128,
        },
    );
    check(
        e.sealed(|b, _| set_i32(b, q(5) + 4, 65408)),
        BlobError::BadZeroPoint {
            tensor: 5,
            found: 65408,
        },
    );
    check(
        e.sealed(|b, _| set_i32(b, q(n) + 4, -129)),
        BlobError::BadZeroPoint {
            tensor: n,
            found: -129,
        },
    );

    // Format version 3: the same all-int8 blob with version-3 tensor entries parses; a
    // precision code, its reserved byte, an int16 zero point and heads of two precisions are
    // checked.
    let v3 = to_v3(&e.bytes, &e.graph);
    assert!(Model::from_bytes(&v3).is_ok());
    let e3 = Case {
        bytes: v3,
        graph: e.graph,
    };
    check(
        e3.sealed(|b, _| b[q(4) + 6] = 2),
        BlobError::BadPrecision { tensor: 4, code: 2 },
    );
    check(
        e3.sealed(|b, _| b[q(4) + 7] = 1),
        BlobError::ReservedNonZero { offset: q(4) + 7 },
    );
    let head = e.graph.outputs()[1];
    check(
        e3.sealed(|b, _| {
            b[q(head) + 6] = 1;
            b[q(head) + 4..q(head) + 6].fill(0);
        }),
        BlobError::PrecisionMismatch {
            tensor: head,
            found: Precision::Int16,
            expected: Precision::Int8,
        },
    );
    check(
        e3.sealed(|b, _| {
            b[q(4) + 6] = 1;
            b[q(4) + 4..q(4) + 6].copy_from_slice(&3i16.to_le_bytes());
        }),
        BlobError::BadZeroPoint {
            tensor: 4,
            found: 3,
        },
    );

    // Record op, flags, inputs, geometry.
    let g = &e.graph;
    check(
        e.sealed(|b, g| b[rec(g, 1) + r::OP] = 0),
        BlobError::UnknownOp { node: 1, code: 0 },
    );
    check(
        e.sealed(|b, g| b[rec(g, 0) + r::FLAGS] |= 2 << r::LAYOUT_SHIFT),
        BlobError::BadWeightLayout { node: 0, code: 2 },
    );
    check(
        e.sealed(|b, g| b[rec(g, 0) + r::OP] = LayerOp::Add.code()),
        BlobError::OpMismatch {
            node: 0,
            found: LayerOp::Add,
            expected: LayerOp::Conv2d,
        },
    );
    let conv4 = e.node("bn4");
    check(
        e.sealed(|b, g| b[rec(g, conv4) + r::OP] = LayerOp::Conv2d.code()),
        BlobError::OpMismatch {
            node: conv4,
            found: LayerOp::Conv2d,
            expected: LayerOp::ConvTranspose2d,
        },
    );
    check(
        e.sealed(|b, g| b[rec(g, 0) + r::FLAGS] |= 0x08),
        BlobError::ReservedNonZero {
            offset: rec(g, 0) + r::FLAGS,
        },
    );
    check(
        e.sealed(|b, g| b[rec(g, 0) + r::FLAGS] = 0),
        BlobError::LayerMismatch {
            node: 0,
            field: "relu",
            found: 0,
            expected: 1,
        },
    );
    let skip5 = e.node("skip5");
    let e2 = e.graph.tensor_by_label("eca2").unwrap();
    for (field, at, value, want) in [
        ("input0", r::INPUT0, 3u16, 0u32),
        ("in_c", r::IN_C, 5, 4),
        ("out_c", r::OUT_C, 5, 4),
        ("k", r::K, 3, 9),
        ("stride", r::STRIDE, 2, 1),
        ("pad", r::PAD, 0, 4),
        ("out_pad", r::OUT_PAD, 1, 0),
        ("input1", r::INPUT1, 0, 0xFFFF),
    ] {
        let got = e.sealed(|b, g| {
            let at = rec(g, 0) + at;
            if at - rec(g, 0) >= r::K {
                b[at] = value as u8;
            } else {
                set_u16(b, at, value);
            }
        });
        check(
            got,
            BlobError::LayerMismatch {
                node: 0,
                field,
                found: value as u32,
                expected: want,
            },
        );
    }
    check(
        e.sealed(|b, g| set_u16(b, rec(g, skip5) + r::INPUT1, 1)),
        BlobError::LayerMismatch {
            node: skip5,
            field: "input1",
            found: 1,
            expected: e2 as u32,
        },
    );

    // Scalars.
    let add = e.first(|op| matches!(op, Op::Add));
    check(
        e.sealed(|b, g| b[rec(g, 0) + r::N_SCALARS] = 1),
        BlobError::ScalarCount {
            node: 0,
            found: 1,
            min: 2,
            max: 8,
        },
    );
    check(
        e.sealed(|b, g| b[rec(g, add) + r::N_SCALARS] = 9),
        BlobError::ScalarCount {
            node: add,
            found: 9,
            min: 7,
            max: 8,
        },
    );
    let eca = e.first(|op| matches!(op, Op::Eca { .. }));
    check(
        e.sealed(|b, g| {
            b[rec(g, eca) + r::N_SCALARS] = 5;
            b[rec(g, eca) + r::SCALARS + 4 * 5..rec(g, eca) + r::SCALARS + 32].fill(0);
        }),
        BlobError::ScalarCount {
            node: eca,
            found: 5,
            min: 6,
            max: 8,
        },
    );
    check(
        e.sealed(|b, g| {
            b[rec(g, add) + r::N_SCALARS] = 6;
            b[rec(g, add) + r::SCALARS + 4 * 6..rec(g, add) + r::SCALARS + 32].fill(0);
        }),
        BlobError::ScalarCount {
            node: add,
            found: 6,
            min: 7,
            max: 8,
        },
    );
    check(
        e.sealed(|b, g| {
            let at = rec(g, add) + r::N_SCALARS;
            b[at] = 7;
            set_i32(b, rec(g, add) + r::SCALARS + 4 * 7, 1);
        }),
        BlobError::ReservedNonZero {
            offset: rec(g, add) + r::SCALARS + 4 * 7,
        },
    );
    // Add scalars: every one the kernel's `AddParams::validate` refuses, and nothing else.
    let add_cases = [
        (0usize, 21i32, KernelError::LeftShift { found: 21 }),
        (0, 31, KernelError::LeftShift { found: 31 }),
        (0, -1, KernelError::LeftShift { found: -1 }),
        (1, -1, multiplier(RescaleOf::AddInputA, -1)),
        (1, 5, multiplier(RescaleOf::AddInputA, 5)),
        (2, -32, shift(RescaleOf::AddInputA, -32)),
        (2, 31, shift(RescaleOf::AddInputA, 31)),
        (
            3,
            (1 << 30) - 1,
            multiplier(RescaleOf::AddInputB, (1 << 30) - 1),
        ),
        (4, 31, shift(RescaleOf::AddInputB, 31)),
        (5, i32::MIN, multiplier(RescaleOf::AddOutput, i32::MIN)),
        (6, 40, shift(RescaleOf::AddOutput, 40)),
        (6, 31, shift(RescaleOf::AddOutput, 31)),
    ];
    for (index, value, error) in add_cases {
        check(
            e.sealed(|b, g| set_i32(b, rec(g, add) + r::SCALARS + 4 * index, value)),
            BlobError::Parameter { node: add, error },
        );
    }
    // ECA scalars: zero points (range, then agreement with the tensor table), rescales.
    let eca_in = e.graph.node(eca).inputs()[0];
    let zp = |b: &[u8], t: usize| i32::from_le_bytes(b[q(t) + 4..q(t) + 8].try_into().unwrap());
    let eca_cases = [
        (0usize, 200i32, zero_point(Buffer::Input, 200)),
        (1, -129, zero_point(Buffer::Output, -129)),
        (
            2,
            -1_042_808_844,
            multiplier(RescaleOf::EcaIndex, -1_042_808_844),
        ),
        (3, 31, shift(RescaleOf::EcaIndex, 31)),
        (3, -32, shift(RescaleOf::EcaIndex, -32)),
        (4, 1, multiplier(RescaleOf::EcaOutput, 1)),
        (5, 31, shift(RescaleOf::EcaOutput, 31)),
        (5, -32, shift(RescaleOf::EcaOutput, -32)),
    ];
    for (index, value, error) in eca_cases {
        check(
            e.sealed(|b, g| set_i32(b, rec(g, eca) + r::SCALARS + 4 * index, value)),
            BlobError::Parameter { node: eca, error },
        );
    }
    for (scalar, tensor) in [(0usize, eca_in), (1, eca + 1)] {
        let stored = zp(&e.bytes, tensor);
        let other = if stored == 0 { 1 } else { 0 };
        check(
            e.sealed(|b, g| set_i32(b, rec(g, eca) + r::SCALARS + 4 * scalar, other)),
            BlobError::ZeroPointMismatch {
                node: eca,
                scalar,
                tensor,
                found: other,
                expected: stored,
            },
        );
    }
    let lin = e.node("res1.bn2"); // conv without ReLU
    for (lo, hi) in [(5, 4), (-129, 0), (0, 128)] {
        check(
            e.sealed(|b, g| {
                set_i32(b, rec(g, lin) + r::SCALARS, lo);
                set_i32(b, rec(g, lin) + r::SCALARS + 4, hi);
            }),
            BlobError::Parameter {
                node: lin,
                error: KernelError::Clamp { min: lo, max: hi },
            },
        );
    }
    {
        // ReLU conv 0 clamps at its output zero point; lower the clamp below it.
        let zp = Model::from_bytes(&e.bytes)
            .unwrap()
            .tensor_quant(1)
            .unwrap()
            .zero_point;
        let (zp, act_min) = if zp > -128 {
            (zp, zp - 1)
        } else {
            (-100, -128)
        };
        check(
            e.sealed(|b, g| {
                set_i32(b, q(1) + 4, zp);
                set_i32(b, rec(g, 0) + r::SCALARS, act_min);
                set_i32(b, rec(g, 0) + r::SCALARS + 4, 127);
            }),
            BlobError::ReluFloor {
                node: 0,
                act_min,
                zero_point: zp,
            },
        );
    }

    // Sections.
    check(
        e.sealed(|b, g| b[rec(g, 0) + r::N_SECTIONS] = 3),
        BlobError::SectionCount {
            node: 0,
            found: 3,
            expected: 4,
        },
    );
    check(
        e.sealed(|b, g| b[rec(g, add) + r::N_SECTIONS] = 1),
        BlobError::SectionCount {
            node: add,
            found: 1,
            expected: 0,
        },
    );
    check(
        e.sealed(|b, g| set_u32(b, rec(g, add) + r::SECTIONS + 4, 16)),
        BlobError::ReservedNonZero {
            offset: rec(g, add) + r::SECTIONS,
        },
    );
    let eca2 = e.node("eca2");
    check(
        e.sealed(|b, g| set_u32(b, rec(g, eca2) + r::SECTIONS + 8 * 3, 64)),
        BlobError::ReservedNonZero {
            offset: rec(g, eca2) + r::SECTIONS + 8 * 3,
        },
    );
    let (off01, len01) = section(&e.bytes, g, 0, 1);
    check(
        e.sealed(|b, g| set_u32(b, rec(g, 0) + r::SECTIONS + 8, off01 as u32 + 4)),
        BlobError::SectionMisaligned {
            node: 0,
            section: 1,
            offset: off01 as u32 + 4,
        },
    );
    check(
        e.sealed(|b, g| set_u32(b, rec(g, 0) + r::SECTIONS + 12, len01 as u32 + 4)),
        BlobError::SectionLength {
            node: 0,
            section: 1,
            found: len01 as u32 + 4,
            expected: len01 as u64,
        },
    );
    check(
        e.sealed(|b, g| set_u32(b, rec(g, eca2) + r::SECTIONS + 12, 256)),
        BlobError::SectionLength {
            node: eca2,
            section: 1,
            found: 256,
            expected: 512,
        },
    );
    let start = data_start(&e.bytes, g);
    let end = len - CRC_LEN;
    for bad_off in [0u32, (start - 16) as u32, (end & !15) as u32, !15u32] {
        check(
            e.sealed(|b, g| set_u32(b, rec(g, 0) + r::SECTIONS + 8, bad_off)),
            BlobError::SectionOutOfBounds {
                node: 0,
                section: 1,
                offset: bad_off,
                len: len01 as u32,
                start,
                end,
            },
        );
    }
    {
        // Node 1's bias placed over node 0's bias (same length).
        let (off11, len11) = section(&e.bytes, g, 1, 1);
        let (off13, _) = section(&e.bytes, g, 1, 3);
        assert_ne!(len11, len01, "overlap only needs a shared byte");
        check(
            e.sealed(|b, g| set_u32(b, rec(g, 1) + r::SECTIONS + 8, off01 as u32)),
            BlobError::SectionOverlap {
                node: 1,
                section: 1,
                other_node: 0,
                other_section: 1,
            },
        );
        // Node 1's shift over its own bias, shifted by 16 so it only partly overlaps.
        check(
            e.sealed(|b, g| set_u32(b, rec(g, 1) + r::SECTIONS + 8 * 3, off11 as u32 + 16)),
            BlobError::SectionOverlap {
                node: 1,
                section: 3,
                other_node: 1,
                other_section: 1,
            },
        );
        assert_ne!(off13, off11 + 16);
    }

    // Section contents.
    let (w0, _) = section(&e.bytes, g, 0, 0);
    check(
        e.sealed(|b, _| b[w0 + 7] = 0x80),
        BlobError::BadWeight { node: 0, index: 7 },
    );
    let (m2, _) = section(&e.bytes, g, 3, 2);
    for bad in [1i32, (1 << 30) - 1, -1, i32::MIN] {
        check(
            e.sealed(|b, _| set_i32(b, m2 + 4, bad)),
            BlobError::Parameter {
                node: 3,
                error: multiplier(RescaleOf::Channel(1), bad),
            },
        );
    }
    let (s3, _) = section(&gr.bytes, &gr.graph, 2, 3);
    for bad in [31i32, -32, i32::MAX] {
        check(
            gr.sealed(|b, _| set_i32(b, s3, bad)),
            BlobError::Parameter {
                node: 2,
                error: shift(RescaleOf::Channel(0), bad),
            },
        );
    }

    // GG-CNN2: pooling / upsampling records and the dilation bits.
    let g2 = Case::ggcnn2();
    let pool = g2.node("features.4");
    let up = g2.node("features.14");
    let dilated = g2.node("features.10");
    assert!(matches!(g2.graph.node(pool).op, Op::MaxPool { k: 2 }));
    let quant_at = |t: usize| HEADER_LEN + TENSOR_QUANT_LEN * t;
    for (node, input) in [
        (pool, g2.graph.node(pool).inputs()[0]),
        (up, g2.graph.node(up).inputs()[0]),
    ] {
        // The output's zero point, then its scale, differs from the input's.
        check(
            g2.sealed(|b, _| {
                let zp = get_u32(b, quant_at(node + 1) + 4) as i32;
                set_i32(b, quant_at(node + 1) + 4, if zp == 0 { 1 } else { 0 });
            }),
            BlobError::QuantMismatch {
                node,
                input,
                output: node + 1,
            },
        );
        check(
            g2.sealed(|b, _| {
                let s = f32::from_bits(get_u32(b, quant_at(node + 1)));
                set_u32(b, quant_at(node + 1), (s * 1.5).to_bits());
            }),
            BlobError::QuantMismatch {
                node,
                input,
                output: node + 1,
            },
        );
    }
    check(
        g2.sealed(|b, g| b[rec(g, pool) + r::OP] = LayerOp::Upsample.code()),
        BlobError::OpMismatch {
            node: pool,
            found: LayerOp::Upsample,
            expected: LayerOp::MaxPool2d,
        },
    );
    check(
        g2.sealed(|b, g| b[rec(g, pool) + r::K] = 3),
        BlobError::LayerMismatch {
            node: pool,
            field: "k",
            found: 3,
            expected: 2,
        },
    );
    check(
        g2.sealed(|b, g| b[rec(g, up) + r::STRIDE] = 3),
        BlobError::LayerMismatch {
            node: up,
            field: "stride",
            found: 3,
            expected: 2,
        },
    );
    // Dilation 2 stored as bits 4..=7 = 1: cleared, raised, or set on a non-convolution.
    assert_eq!(
        g2.bytes[rec(&g2.graph, dilated) + r::FLAGS] & r::DILATION_MASK,
        0x10
    );
    check(
        g2.sealed(|b, g| b[rec(g, dilated) + r::FLAGS] &= !r::DILATION_MASK),
        BlobError::LayerMismatch {
            node: dilated,
            field: "dilation",
            found: 1,
            expected: 2,
        },
    );
    check(
        g2.sealed(|b, g| b[rec(g, dilated) + r::FLAGS] |= 0xF0),
        BlobError::LayerMismatch {
            node: dilated,
            field: "dilation",
            found: 16,
            expected: 2,
        },
    );
    check(
        g2.sealed(|b, g| b[rec(g, up) + r::FLAGS] |= 0x30),
        BlobError::LayerMismatch {
            node: up,
            field: "dilation",
            found: 4,
            expected: 1,
        },
    );
    // Weight-layout code 1 (columns) on a dilated convolution: a layout it may not have.
    check(
        g2.sealed(|b, g| b[rec(g, dilated) + r::FLAGS] |= 0x02),
        BlobError::BadWeightLayout {
            node: dilated,
            code: 1,
        },
    );
    check(
        g2.sealed(|b, g| b[rec(g, pool) + r::N_SECTIONS] = 1),
        BlobError::SectionCount {
            node: pool,
            found: 1,
            expected: 0,
        },
    );

    // Writer input.
    let m = random_model(small_specs()[1], 5);
    check(
        write_blob(m.spec, &m.quants, &m.records[1..], "").unwrap_err(),
        BlobError::WriterInput {
            what: "number of layer records",
            found: m.records.len() - 1,
            expected: m.records.len(),
        },
    );
    check(
        write_blob(m.spec, &m.quants[1..], &m.records, "").unwrap_err(),
        BlobError::WriterInput {
            what: "number of tensor quants",
            found: m.quants.len() - 1,
            expected: m.quants.len(),
        },
    );
    let mut big = m.records.clone();
    big[0].scalars.resize(9, 0);
    check(
        write_blob(m.spec, &m.quants, &big, "").unwrap_err(),
        BlobError::WriterInput {
            what: "scalars in a record",
            found: 9,
            expected: 8,
        },
    );
    let mut spec = m.spec;
    spec.channels = 0;
    check(
        write_blob(spec, &m.quants, &m.records, "").unwrap_err(),
        BlobError::Spec(SpecError::Channels { found: 0 }),
    );

    // Coverage: every variant came up at least once.
    let produced: BTreeSet<&str> = seen.iter().map(|(g, _)| variant(g)).collect();
    let expected: BTreeSet<&str> = ALL_VARIANTS.iter().copied().collect();
    assert_eq!(produced, expected);
    eprintln!("{} precise corruptions checked", seen.len());
}

#[test]
fn display_names_the_numbers() {
    let e = BlobError::Truncated {
        need: 1234,
        have: 56,
    };
    let s = e.to_string();
    assert!(s.contains("1234") && s.contains("56"), "{s}");
    let e = BlobError::UnsupportedVersion {
        found: 7,
        expected: FORMAT_VERSION,
    };
    assert!(e.to_string().contains('7'));
    let e: Box<dyn std::error::Error> =
        Box::new(BlobError::Spec(SpecError::InChannels { found: 2 }));
    assert!(e.to_string().contains("found 2"), "{e}");
}
