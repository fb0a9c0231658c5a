//! The runtime's pre-processing (`eca_grasp::preprocess`, the code the firmware runs) against
//! the float pre-processing the host tool used before it (kept here, verbatim, as the
//! reference): every f32 value and every int8 byte equal, on the 50 Cornell images (when
//! `../shared` is present), on generated scenes always, on RGB565 / z16 frames derived from
//! the same scenes, on frames with invalid depth, and for every allowed channel set.

use eca_grasp::graph::Shape;
use eca_grasp::pairwise::numpy_pairwise_sum;
use eca_grasp::preprocess::{
    rgb565, to_f32, to_int8, ColourFormat, ColourImage, Crop, DepthFormat, DepthImage, Frame,
    PreprocessError,
};
use eca_grasp::quant::QuantParams;
use eca_grasp_tests::shared_dir;
use quantize_tool::cornell::{self, DepthImage as ToolDepth, RgbImage};
use quantize_tool::synth;

/// The old tool's `normalise_depth` (quantize-tool/src/cornell.rs before the move), minus its
/// error plumbing: NumPy's buffered mean (8192-element chunks, each pairwise in f32) when
/// every pixel is finite, else the f64 mean of the finite ones; non-finite pixels become 0.
fn old_depth(d: &ToolDepth, top: usize, left: usize, size: usize) -> Option<Vec<f32>> {
    let row = |r: usize| &d.data[(top + r) * d.width + left..][..size];
    let all_finite = (0..size).all(|r| row(r).iter().all(|v| v.is_finite()));
    let mean = if all_finite {
        let crop: Vec<f32> = (0..size).flat_map(|r| row(r).iter().copied()).collect();
        let mut acc = 0f32;
        for chunk in crop.chunks(8192) {
            acc += numpy_pairwise_sum(chunk);
        }
        acc / crop.len() as f32
    } else {
        let (mut s, mut n) = (0f64, 0usize);
        for r in 0..size {
            for &v in row(r).iter().filter(|v| v.is_finite()) {
                s += v as f64;
                n += 1;
            }
        }
        if n == 0 {
            return None;
        }
        (s / n as f64) as f32
    };
    let mut out = Vec::with_capacity(size * size);
    for r in 0..size {
        out.extend(row(r).iter().map(|&v| {
            if v.is_finite() {
                (v - mean).clamp(-1.0, 1.0)
            } else {
                0.0
            }
        }));
    }
    Some(out)
}

/// The old tool's `normalise_rgb`: CHW planes of `v / 255 - mean`, the mean a pairwise f32
/// sum over the HWC crop.
fn old_rgb(rgb: &RgbImage, top: usize, left: usize, size: usize) -> Vec<f32> {
    let mut hwc = Vec::with_capacity(size * size * 3);
    for r in 0..size {
        let start = ((top + r) * rgb.width + left) * 3;
        hwc.extend(
            rgb.data[start..start + size * 3]
                .iter()
                .map(|&b| b as f32 / 255.0),
        );
    }
    let mean = numpy_pairwise_sum(&hwc) / hwc.len() as f32;
    let plane = size * size;
    let mut out = vec![0f32; 3 * plane];
    for (i, px) in hwc.chunks_exact(3).enumerate() {
        for ch in 0..3 {
            out[ch * plane + i] = px[ch] - mean;
        }
    }
    out
}

/// The old tool's input: depth plane first, then R, G, B (channels present only).
fn old_input(
    rgb: &RgbImage,
    depth: &ToolDepth,
    top: usize,
    left: usize,
    size: usize,
    channels: usize,
) -> Option<Vec<f32>> {
    let mut v = Vec::new();
    if channels != 3 {
        v.extend(old_depth(depth, top, left, size)?);
    }
    if channels != 1 {
        v.extend(old_rgb(rgb, top, left, size));
    }
    Some(v)
}

/// The old tool's quantization (`quantize_input`): CHW f32 to HWC int8 with `q.quantize`.
fn old_quantize(x: &[f32], s: Shape, q: QuantParams) -> Vec<i8> {
    let mut out = vec![0i8; s.len()];
    for c in 0..s.c {
        for y in 0..s.h {
            for xx in 0..s.w {
                out[(y * s.w + xx) * s.c + c] = q.quantize(x[(c * s.h + y) * s.w + xx]);
            }
        }
    }
    out
}

fn f32_bytes(d: &[f32]) -> Vec<u8> {
    d.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Input quantizations to check: the shipped models' ranges are about +-1 (depth) and
/// +-0.6 (RGB); a coarse and a fine one, with zero points off centre.
const QUANTS: [QuantParams; 3] = [
    QuantParams::new(2.0 / 255.0, 0),
    QuantParams::new(0.0071, -17),
    QuantParams::new(0.031, 40),
];

/// Checks one frame at `crop` for every channel set; returns the window (with all channels).
fn check_frame(
    what: &str,
    rgb: &RgbImage,
    depth: &ToolDepth,
    crop: Crop,
    size: usize,
) -> Option<(usize, usize)> {
    let d_bytes = f32_bytes(&depth.data);
    let frame = Frame {
        colour: Some(
            ColourImage::new(&rgb.data, rgb.width, rgb.height, ColourFormat::Rgb888).unwrap(),
        ),
        depth: Some(
            DepthImage::new(&d_bytes, depth.width, depth.height, DepthFormat::F32Le).unwrap(),
        ),
    };
    let mut window = None;
    for channels in [1usize, 3, 4] {
        let shape = Shape::new(channels, size, size);
        let mut f = vec![0f32; shape.len()];
        let got = to_f32(&frame, crop, shape, &mut f);
        let w = match got {
            Ok(w) => w,
            Err(PreprocessError::NoValidDepth) => {
                assert_ne!(channels, 3, "{what}");
                let w = crop.window(size, size, depth.width, depth.height).unwrap();
                assert!(old_depth(depth, w.top, w.left, size).is_none(), "{what}");
                continue;
            }
            Err(e) => panic!("{what}: {e}"),
        };
        let want = old_input(rgb, depth, w.top, w.left, size, channels)
            .unwrap_or_else(|| panic!("{what}: the old code found no valid depth"));
        assert_eq!(f.len(), want.len(), "{what}, {channels} channels: lengths");
        let same = f
            .iter()
            .zip(&want)
            .filter(|(a, b)| a.to_bits() == b.to_bits())
            .count();
        assert_eq!(
            same,
            want.len(),
            "{what}, {channels} channels: f32 values differ"
        );
        for q in QUANTS {
            let mut i8s = vec![0i8; shape.len()];
            assert_eq!(to_int8(&frame, crop, shape, q, &mut i8s), Ok(w));
            assert_eq!(
                i8s,
                old_quantize(&want, shape, q),
                "{what}, {channels} channels, {q:?}"
            );
        }
        window = Some((w.top, w.left));
    }
    window
}

#[test]
fn cornell_images_equal_the_old_preprocessing() {
    let Some(shared) = shared_dir("cornell_images_equal_the_old_preprocessing") else {
        return;
    };
    let samples = cornell::discover(&shared.join("cornell")).unwrap();
    assert_eq!(samples.len(), 50);
    for s in &samples {
        let rgb = cornell::load_rgb(&s.rgb).unwrap();
        let depth = cornell::load_depth(&s.depth).unwrap();
        let c = cornell::gt_center(&s.positives().unwrap()).unwrap();
        let crop = Crop::CentredOn {
            row: c[0],
            col: c[1],
        };
        let w = check_frame(&s.stem, &rgb, &depth, crop, 224).unwrap();
        assert_eq!(w, cornell::crop_origin(c, 224, 640, 480), "{}", s.stem);
        // The live-frame crop (image centre) too, at both sizes the firmware runs.
        check_frame(&s.stem, &rgb, &depth, Crop::Centre, 224).unwrap();
        check_frame(&s.stem, &rgb, &depth, Crop::Centre, 112).unwrap();
        // And the tool's loader gives the same tensor.
        let p = cornell::load_input(s, 4, 224).unwrap();
        let want = old_input(&rgb, &depth, w.0, w.1, 224, 4).unwrap();
        // The lengths first: `zip` stops at the shorter, so a short tensor would pass.
        assert_eq!(p.input.data.len(), want.len(), "{}", s.stem);
        assert_eq!(want.len(), 4 * 224 * 224, "{}", s.stem);
        assert!(
            p.input
                .data
                .iter()
                .zip(&want)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{}",
            s.stem
        );
    }
}

#[test]
fn generated_scenes_equal_the_old_preprocessing_with_and_without_invalid_depth() {
    for (i, scene) in synth::scenes(6, 11).iter().enumerate() {
        let c = cornell::gt_center(&scene.rects).unwrap();
        let crop = Crop::CentredOn {
            row: c[0],
            col: c[1],
        };
        check_frame(&format!("scene {i}"), &scene.rgb, &scene.depth, crop, 224);
        check_frame(
            &format!("scene {i}"),
            &scene.rgb,
            &scene.depth,
            Crop::Centre,
            112,
        );
        // Invalid depth: NaN and infinity holes (a depth camera's shadows), in a pattern.
        let mut holes = scene.depth.clone();
        for (k, v) in holes.data.iter_mut().enumerate() {
            if (k * 7 + i) % 23 == 0 {
                *v = f32::NAN;
            } else if k % 101 == 3 {
                *v = f32::INFINITY;
            }
        }
        check_frame(
            &format!("scene {i} with holes"),
            &scene.rgb,
            &holes,
            crop,
            224,
        );
        // A window with no reading at all: a typed error from both, never a value.
        let mut blind = scene.depth.clone();
        blind.data.iter_mut().for_each(|v| *v = f32::NAN);
        let bytes = f32_bytes(&blind.data);
        let frame = Frame {
            colour: None,
            depth: Some(DepthImage::new(&bytes, 640, 480, DepthFormat::F32Le).unwrap()),
        };
        assert!(old_depth(&blind, 0, 0, 224).is_none());
        assert_eq!(
            to_int8(
                &frame,
                Crop::Centre,
                Shape::new(1, 224, 224),
                QUANTS[0],
                &mut vec![0; 224 * 224]
            ),
            Err(PreprocessError::NoValidDepth)
        );
    }
}

#[test]
fn rgb565_and_z16_frames_of_the_scenes_equal_their_widened_frames() {
    for (i, scene) in synth::scenes(3, 5).iter().enumerate() {
        let (w, h) = (scene.rgb.width, scene.rgb.height);
        // RGB565 of the scene (truncating each channel), and the RGB888 it stands for.
        let px: Vec<u16> = scene
            .rgb
            .data
            .chunks_exact(3)
            .map(|p| ((p[0] as u16 >> 3) << 11) | ((p[1] as u16 >> 2) << 5) | (p[2] as u16 >> 3))
            .collect();
        let c565: Vec<u8> = px.iter().flat_map(|v| v.to_le_bytes()).collect();
        let widened = RgbImage {
            width: w,
            height: h,
            data: px.iter().flat_map(|&v| rgb565(v)).collect(),
        };
        // z16 millimetres of the depth (rounded), with every 13th pixel dropped to 0, and the
        // f32 depth it stands for.
        let z: Vec<u16> = scene
            .depth
            .data
            .iter()
            .enumerate()
            .map(|(k, &m)| {
                if k % 13 == 0 {
                    0
                } else {
                    (m * 1000.0).round() as u16
                }
            })
            .collect();
        let zb: Vec<u8> = z.iter().flat_map(|v| v.to_le_bytes()).collect();
        let metres = ToolDepth {
            width: w,
            height: h,
            data: z
                .iter()
                .map(|&u| if u == 0 { f32::NAN } else { u as f32 * 0.001 })
                .collect(),
        };
        let frame = Frame {
            colour: Some(ColourImage::new(&c565, w, h, ColourFormat::Rgb565Le).unwrap()),
            depth: Some(
                DepthImage::new(
                    &zb,
                    w,
                    h,
                    DepthFormat::Z16Le {
                        metres_per_unit: 0.001,
                    },
                )
                .unwrap(),
            ),
        };
        for channels in [1usize, 3, 4] {
            let shape = Shape::new(channels, 224, 224);
            let mut got = vec![0i8; shape.len()];
            let win = to_int8(&frame, Crop::Centre, shape, QUANTS[1], &mut got).unwrap();
            let want = old_input(&widened, &metres, win.top, win.left, 224, channels).unwrap();
            assert_eq!(
                got,
                old_quantize(&want, shape, QUANTS[1]),
                "scene {i}, {channels} channels"
            );
        }
    }
}
