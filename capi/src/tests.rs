//! Unit tests of the C API from Rust: every status code has a text, every NULL / misaligned
//! / uninitialised handle and bad argument gives its code, and a small generated model runs
//! through both schedules with the maps-crc32 the runtime's own `Runner` gives. (The host C
//! test, `capi/c-test/test_capi.c`, run by `.ci/capi.sh`, covers the real blob and camera
//! frame against `quantize detect`.)

use super::*;
use core::ffi::CStr;
use eca_grasp::blob::{write_blob, LayerOp, LayerRecord, TensorQuant};
use eca_grasp::graph::{Arch, Graph, NetSpec, Op};
use eca_grasp::kernels::EcaScalars;
use eca_grasp::quant::Rescale;

/// A GR-ConvNet3 RGB-D blob at 16 x 16, C = 4: zero weights, a bias per conv, unit
/// requantization (the runtime's doc example, with biases so the maps are not constant).
fn small_blob() -> Vec<u8> {
    let spec = NetSpec::new(Arch::GrConvNet3, 4, 4, 16, 16);
    let graph = Graph::new(spec).expect("a supported spec");
    let records: Vec<LayerRecord> = graph
        .nodes()
        .iter()
        .map(|n| match n.op {
            Op::Conv { spec, .. } => LayerRecord::conv(
                &spec,
                &(0..spec.weight_len())
                    .map(|i| (i % 7) as i8 - 3)
                    .collect::<Vec<_>>(),
                &vec![5; spec.out_c],
                &vec![1 << 30; spec.out_c],
                &vec![0; spec.out_c],
                -128,
                127,
            ),
            Op::Eca { k, .. } => LayerRecord::eca(
                &vec![0; k],
                &[0; 256],
                &EcaScalars {
                    input_zero_point: -128,
                    output_zero_point: -128,
                    index: Rescale::ZERO,
                    output: Rescale::new(1 << 30, 0),
                }
                .to_words(),
            ),
            Op::Add => LayerRecord::add(&[20, 1 << 30, 0, 1 << 30, 0, 1 << 30, 0]),
            Op::MaxPool { .. } | Op::Upsample { .. } => LayerRecord::resample(LayerOp::of(&n.op)),
        })
        .collect();
    let quants = vec![
        TensorQuant {
            scale: 0.05,
            zero_point: -128,
        };
        graph.tensor_count()
    ];
    write_blob(spec, &quants, &records, "capi test").expect("a valid blob")
}

/// A 16-aligned heap buffer of `n` bytes (the arena).
fn aligned(n: usize) -> Vec<u128> {
    vec![0u128; n.div_ceil(16).max(1)]
}

fn boxed_model() -> Box<eg_model> {
    Box::new(eg_model {
        opaque: [0; EG_MODEL_WORDS],
    })
}

fn boxed_runner() -> Box<eg_runner> {
    Box::new(eg_runner {
        opaque: [0; EG_RUNNER_WORDS],
    })
}

/// A 32 x 24 RGB888 + f32 depth frame with some texture.
fn camera() -> (Vec<u8>, Vec<u8>) {
    let (w, h) = (32usize, 24usize);
    let colour = (0..w * h * 3).map(|i| (i * 37 % 251) as u8).collect();
    let depth = (0..w * h)
        .flat_map(|i| (0.5 + (i % 13) as f32 * 0.01).to_le_bytes())
        .collect();
    (colour, depth)
}

fn frame_of<'a>(colour: &'a [u8], depth: &'a [u8]) -> eg_camera_frame {
    eg_camera_frame {
        colour: eg_colour_image {
            data: colour.as_ptr(),
            len: colour.len(),
            width: 32,
            height: 24,
            stride: 0,
            format: EG_COLOUR_RGB888,
        },
        depth: eg_depth_image {
            data: depth.as_ptr(),
            len: depth.len(),
            width: 32,
            height: 24,
            stride: 0,
            format: EG_DEPTH_F32_LE,
            metres_per_unit: 0.0,
        },
    }
}

#[test]
fn every_status_has_its_own_text() {
    let texts: Vec<&str> = (0..EG_STATUS_COUNT)
        // SAFETY: `eg_status_str` returns a static NUL-terminated string.
        .map(|s| {
            unsafe { CStr::from_ptr(eg_status_str(s)) }
                .to_str()
                .unwrap()
        })
        .collect();
    for (i, t) in texts.iter().enumerate() {
        assert!(!t.is_empty(), "status {i}");
        assert!(!texts[..i].contains(t), "status {i} repeats {t:?}");
    }
    for s in [-1, EG_STATUS_COUNT, i32::MIN, i32::MAX] {
        // SAFETY: as above.
        let t = unsafe { CStr::from_ptr(eg_status_str(s)) };
        assert_eq!(t.to_str().unwrap(), "unknown status code");
    }
    // SAFETY: as above.
    let v = unsafe { CStr::from_ptr(eg_version()) };
    assert_eq!(v.to_str().unwrap(), env!("CARGO_PKG_VERSION"));
}

#[test]
fn null_misaligned_and_uninitialised_handles_are_refused() {
    let blob = small_blob();
    let mut m = boxed_model();
    let mut r = boxed_runner();
    let mut n = 0usize;
    // SAFETY (every call below): the pointers are NULL, or point at live, owned storage of
    // the type the function takes (or, for the misaligned ones, into a larger live buffer).
    unsafe {
        assert_eq!(
            eg_model_open(ptr::null_mut(), blob.as_ptr(), blob.len()),
            EG_ERR_NULL
        );
        assert_eq!(eg_model_open(&mut *m, ptr::null(), blob.len()), EG_ERR_NULL);
        assert_eq!(
            eg_arena_size(&*m, EG_SCHEDULE_TENSORS, &mut n, ptr::null_mut()),
            EG_ERR_HANDLE
        );
        let mut raw = vec![0u64; EG_MODEL_WORDS + 1];
        let odd = raw.as_mut_ptr().cast::<u8>().add(4).cast::<eg_model>();
        assert_eq!(
            eg_model_open(odd, blob.as_ptr(), blob.len()),
            EG_ERR_HANDLE_MISALIGNED
        );
        assert_eq!(
            eg_run(&mut *r, ptr::null_mut(), 1, ptr::null_mut()),
            EG_ERR_HANDLE
        );
        assert_eq!(
            eg_preprocess(ptr::null_mut(), ptr::null(), ptr::null(), ptr::null_mut()),
            EG_ERR_NULL
        );
        assert_eq!(eg_model_release(ptr::null_mut()), EG_ERR_NULL);
        assert_eq!(eg_runner_release(ptr::null_mut()), EG_ERR_NULL);
        assert_eq!(eg_model_open(&mut *m, blob.as_ptr(), blob.len()), EG_OK);
        assert_eq!(eg_model_release(&mut *m), EG_OK);
        assert_eq!(
            eg_arena_size(&*m, EG_SCHEDULE_TENSORS, &mut n, ptr::null_mut()),
            EG_ERR_HANDLE
        );
    }
}

#[test]
fn bad_blobs_give_their_codes() {
    let blob = small_blob();
    let mut m = boxed_model();
    let open = |m: &mut eg_model, b: &[u8]| {
        // SAFETY: `m` is owned storage, `b` a live slice.
        unsafe { eg_model_open(m, b.as_ptr(), b.len()) }
    };
    assert_eq!(open(&mut m, &blob[..0]), EG_ERR_BLOB_TRUNCATED);
    assert_eq!(open(&mut m, &blob[..blob.len() - 1]), EG_ERR_BLOB_TRUNCATED);
    let mut longer = blob.clone();
    longer.push(0);
    assert_eq!(open(&mut m, &longer), EG_ERR_BLOB_FORMAT);
    let mut corrupt = blob.clone();
    corrupt[40] ^= 1;
    assert_eq!(open(&mut m, &corrupt), EG_ERR_BLOB_CRC);
    // An unknown architecture with the CRC fixed.
    let mut forged = blob.clone();
    forged[10] = 9;
    let n = forged.len();
    let crc = eca_grasp::blob::crc32(&forged[..n - 4]);
    forged[n - 4..].copy_from_slice(&crc.to_le_bytes());
    assert_eq!(open(&mut m, &forged), EG_ERR_BLOB_INVALID);
    assert_eq!(open(&mut m, &blob), EG_OK);
}

#[test]
fn both_schedules_run_and_match_the_runtime() {
    let blob = small_blob();
    let (colour, depth) = camera();
    let frame = frame_of(&colour, &depth);
    let mut m = boxed_model();
    let mut r = boxed_runner();
    // SAFETY: `m` is owned storage, `blob` outlives every use of it.
    assert_eq!(
        unsafe { eg_model_open(&mut *m, blob.as_ptr(), blob.len()) },
        EG_OK
    );

    // The runtime's own answer: the Runner on the pre-processed input.
    let model = Model::from_bytes(&blob).unwrap();
    let mut arena_ref = aligned(plan(model.graph()).bytes());
    let bytes: &mut [u8] = bytemuck_bytes(&mut arena_ref);
    let mut runner = Runner::new(model, bytes).unwrap();
    let q = model.tensor_quant(0).unwrap();
    let f = Frame {
        colour: Some(ColourImage::new(&colour, 32, 24, ColourFormat::Rgb888).unwrap()),
        depth: Some(DepthImage::new(&depth, 32, 24, DepthFormat::F32Le).unwrap()),
    };
    to_int8(
        &f,
        Crop::Centre,
        model.graph().input_shape(),
        QuantParams::new(q.scale, q.zero_point),
        runner.input_mut(),
    )
    .unwrap();
    runner.run().unwrap();
    let want = runner.maps_crc32();

    for schedule in [EG_SCHEDULE_TENSORS, EG_SCHEDULE_STREAMED] {
        let (mut arena_bytes, mut input_bytes) = (0usize, 0usize);
        // SAFETY (this block): `m`, `r` are owned storage; the arena, input, frame, grasp
        // and detection buffers are live and outlive the runner's use.
        unsafe {
            assert_eq!(
                eg_arena_size(&*m, schedule, &mut arena_bytes, &mut input_bytes),
                EG_OK
            );
            let mut arena = aligned(arena_bytes + 16);
            let a = arena.as_mut_ptr().cast::<u8>();
            let mut input = vec![0i8; input_bytes.max(1)];
            let init = |r: &mut eg_runner, a: *mut u8, len: usize, i: *mut i8, il: usize| {
                eg_runner_init(r, &*m, schedule, a, len, i, il)
            };
            assert_eq!(
                init(
                    &mut r,
                    a.add(1),
                    arena_bytes,
                    input.as_mut_ptr(),
                    input_bytes
                ),
                EG_ERR_ARENA_MISALIGNED
            );
            assert_eq!(
                init(&mut r, a, arena_bytes - 16, input.as_mut_ptr(), input_bytes),
                EG_ERR_ARENA_TOO_SMALL
            );
            assert_eq!(
                init(&mut r, a, arena_bytes, input.as_mut_ptr(), input_bytes),
                EG_OK
            );
            let mut short = frame;
            short.depth.len -= 1;
            assert_eq!(
                eg_preprocess(&mut *r, &short, ptr::null(), ptr::null_mut()),
                EG_ERR_FRAME_SHORT
            );
            let crop = eg_crop {
                kind: EG_CROP_AT,
                row: 10,
                col: 0,
            };
            assert_eq!(
                eg_preprocess(&mut *r, &frame, &crop, ptr::null_mut()),
                EG_ERR_CROP
            );
            let mut window = eg_window::default();
            assert_eq!(
                eg_preprocess(&mut *r, &frame, ptr::null(), &mut window),
                EG_OK
            );
            assert_eq!((window.top, window.left), (4, 8));
            let mut grasps = [eg_grasp::default(); EG_MAX_GRASPS];
            let mut det = eg_detection::default();
            assert_eq!(
                eg_run(&mut *r, grasps.as_mut_ptr(), 0, &mut det),
                EG_ERR_ARGUMENT
            );
            assert_eq!(eg_run(&mut *r, a.cast(), 1, &mut det), EG_ERR_OVERLAP);
            assert_eq!(
                eg_run(&mut *r, grasps.as_mut_ptr(), EG_MAX_GRASPS, &mut det),
                EG_OK
            );
            assert_eq!(det.maps_crc32, want, "schedule {schedule}");
            assert!(det.n_grasps as usize <= EG_MAX_GRASPS);
            assert_eq!(eg_runner_release(&mut *r), EG_OK);
        }
    }
}

/// The bytes of a `u128` buffer (16-aligned).
fn bytemuck_bytes(v: &mut [u128]) -> &mut [u8] {
    // SAFETY: any `u128` buffer is a valid, initialised byte buffer of 16 times its length.
    unsafe { core::slice::from_raw_parts_mut(v.as_mut_ptr().cast::<u8>(), v.len() * 16) }
}
