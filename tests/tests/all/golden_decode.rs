//! Grasp decoding and the rectangle metric against the reference's golden outputs: smoothing
//! of the raw head outputs, top-1 peak, angle / length / width, max IoU and success.

use std::path::Path;

use eca_grasp::grasp::{
    self, decode, decode_scratch_len, gaussian_filter, peak_local_max, DecodeConfig, Precision,
};
use eca_grasp::metric;
use eca_grasp_tests::{max_abs, read_npy_f32, shared_dir};
use quantize_tool::cornell;

const GOLDEN: &str = "golden/grconvnet3-ch16";
const STEMS: [&str; 3] = ["pcd0100", "pcd0101", "pcd0102"];
const H: usize = 224;
const W: usize = 224;

/// Smoothed maps vs the reference's: the arithmetic is scipy's (float64 accumulation, float32
/// between passes), so differences are last-ulp effects of `exp` / `atan2`; 1e-5 absolute is
/// far above those and far below anything that could move a peak.
const FILTER_TOL: f64 = 1e-5;
/// Angle, length and width of the top grasp (float32 values of order 1 and 100).
const GRASP_TOL: f64 = 1e-4;
/// max IoU: a ratio of pixel counts, so equal pixel sets give equal values.
const IOU_TOL: f64 = 1e-9;
/// float32 accumulation stays within a few float32 ulps of the float64 result (values up to
/// ~150 for the width map: ulp ~1.5e-5).
const F32_FILTER_TOL: f64 = 1e-4;

struct Golden {
    crop_top: usize,
    crop_left: usize,
    success: bool,
    row: usize,
    col: usize,
    angle: f64,
    length: f64,
    width: f64,
    max_iou: f64,
}

fn golden(shared: &Path, stem: &str) -> Golden {
    let text = std::fs::read_to_string(shared.join(GOLDEN).join("golden.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let img = v["images"]
        .as_array()
        .unwrap()
        .iter()
        .find(|i| i["stem"] == stem)
        .unwrap();
    let g = &img["grasps"][0];
    let f = |k: &str| g[k].as_f64().unwrap();
    Golden {
        crop_top: img["crop_top"].as_u64().unwrap() as usize,
        crop_left: img["crop_left"].as_u64().unwrap() as usize,
        success: img["success"].as_bool().unwrap(),
        row: g["row"].as_u64().unwrap() as usize,
        col: g["col"].as_u64().unwrap() as usize,
        angle: f("angle"),
        length: f("length"),
        width: f("width"),
        max_iou: f("max_iou"),
    }
}

fn npy(shared: &Path, name: &str) -> Vec<f32> {
    let (shape, data) = read_npy_f32(&shared.join(GOLDEN).join(name)).unwrap();
    assert_eq!(shape, vec![H, W], "{name}");
    data
}

struct Outputs {
    pos: Vec<f32>,
    cos: Vec<f32>,
    sin: Vec<f32>,
    width: Vec<f32>,
}

fn outputs(shared: &Path, stem: &str) -> Outputs {
    Outputs {
        pos: npy(shared, &format!("{stem}_out_pos.npy")),
        cos: npy(shared, &format!("{stem}_out_cos.npy")),
        sin: npy(shared, &format!("{stem}_out_sin.npy")),
        width: npy(shared, &format!("{stem}_out_width.npy")),
    }
}

/// The three smoothed maps, computed the way the decoder does (angle `atan2(sin, cos) / 2`,
/// width `* 150`), over the whole map.
fn smoothed(o: &Outputs, p: Precision) -> [Vec<f32>; 3] {
    let ang: Vec<f32> = o
        .cos
        .iter()
        .zip(&o.sin)
        .map(|(&c, &s)| (f64::atan2(s as f64, c as f64) as f32) / 2.0)
        .collect();
    let wpx: Vec<f32> = o.width.iter().map(|&v| v * 150.0).collect();
    let mut tmp = vec![0f32; H * W];
    let mut run = |input: &[f32], sigma: f64| {
        let mut out = vec![0f32; H * W];
        gaussian_filter(input, H, W, sigma, 4.0, p, &mut out, &mut tmp).unwrap();
        out
    };
    [run(&o.pos, 2.0), run(&ang, 2.0), run(&wpx, 1.0)]
}

#[test]
fn smoothing_matches_golden_filtered_maps() {
    let Some(shared) = shared_dir("smoothing_matches_golden_filtered_maps") else {
        return;
    };
    for stem in STEMS {
        let o = outputs(&shared, stem);
        let ours = smoothed(&o, Precision::F64);
        let ours32 = smoothed(&o, Precision::F32);
        for (k, name) in ["q", "angle", "width"].iter().enumerate() {
            let want = npy(&shared, &format!("{stem}_{name}_filtered.npy"));
            let d = max_abs(&ours[k], &want);
            let exact = ours[k]
                .iter()
                .zip(&want)
                .filter(|(a, b)| a.to_bits() == b.to_bits())
                .count();
            let d32 = max_abs(&ours32[k], &want);
            eprintln!(
                "{stem} {name}: f64 max |diff| {d:.3e} (bit-exact {exact}/{}), f32 max |diff| {d32:.3e}",
                H * W
            );
            assert!(d < FILTER_TOL, "{stem} {name}: {d}");
            assert!(d32 < F32_FILTER_TOL, "{stem} {name} (f32): {d32}");
        }
    }
}

#[test]
fn top_grasp_iou_and_success_match_golden() {
    let Some(shared) = shared_dir("top_grasp_iou_and_success_match_golden") else {
        return;
    };
    let samples = cornell::discover(&shared.join("cornell")).unwrap();
    let mut scratch = vec![0f32; decode_scratch_len(H, W)];
    for stem in STEMS {
        let g = golden(&shared, stem);
        let o = outputs(&shared, stem);
        let got = decode::<1>(
            &o.pos,
            &o.cos,
            &o.sin,
            &o.width,
            H,
            W,
            &mut scratch,
            &DecodeConfig::DEFAULT,
        )
        .unwrap();
        assert_eq!(got.len(), 1, "{stem}: one grasp");
        let t = got[0];
        eprintln!(
            "{stem}: ({}, {}) angle {:.7} length {:.5} width {:.5} q {:.4} | golden ({}, {}) angle {:.7} length {:.5}",
            t.row, t.col, t.angle, t.length, t.width, t.quality, g.row, g.col, g.angle, g.length
        );
        assert_eq!(
            (t.row as usize, t.col as usize),
            (g.row, g.col),
            "{stem}: peak"
        );
        assert!(
            (t.angle as f64 - g.angle).abs() < GRASP_TOL,
            "{stem}: angle {} vs {}",
            t.angle,
            g.angle
        );
        assert!(
            (t.length as f64 - g.length).abs() < GRASP_TOL,
            "{stem}: length {} vs {}",
            t.length,
            g.length
        );
        assert!(
            (t.width as f64 - g.width).abs() < GRASP_TOL,
            "{stem}: width {} vs {}",
            t.width,
            g.width
        );

        // The decoder smooths angle / width at the peak only: same bits as the full maps.
        let full = smoothed(&o, Precision::F64);
        let i = g.row * W + g.col;
        assert_eq!(t.quality.to_bits(), full[0][i].to_bits(), "{stem}: quality");
        assert_eq!(
            t.angle.to_bits(),
            full[1][i].to_bits(),
            "{stem}: angle at the peak"
        );
        assert_eq!(
            t.length.to_bits(),
            full[2][i].to_bits(),
            "{stem}: length at the peak"
        );

        // Peak finding alone on the reference's own smoothed q gives the same peak.
        let qf = npy(&shared, &format!("{stem}_q_filtered.npy"));
        let pk = peak_local_max::<1>(
            &qf,
            H,
            W,
            &DecodeConfig::DEFAULT.peak_params(),
            &mut scratch,
        )
        .unwrap();
        assert_eq!(
            &pk[..],
            &[(g.row as u16, g.col as u16)],
            "{stem}: peak on golden q"
        );

        // float32 accumulation finds the same grasp.
        let cfg32 = DecodeConfig {
            precision: Precision::F32,
            ..DecodeConfig::DEFAULT
        };
        let t32 =
            decode::<1>(&o.pos, &o.cos, &o.sin, &o.width, H, W, &mut scratch, &cfg32).unwrap()[0];
        assert_eq!((t32.row, t32.col), (t.row, t.col), "{stem}: f32 peak");
        assert!(
            (t32.length - t.length).abs() < 1e-3 && (t32.angle - t.angle).abs() < 1e-5,
            "{stem}: f32 grasp"
        );

        // The metric against the ground truth in crop coordinates.
        let s = samples.iter().find(|s| s.stem == stem).unwrap();
        let rects = s.positives().unwrap();
        let (top, left) = cornell::crop_origin(cornell::gt_center(&rects).unwrap(), 224, 640, 480);
        assert_eq!((top, left), (g.crop_top, g.crop_left), "{stem}: crop");
        let gts = cornell::to_crop_coords(&rects, top, left);
        let iou = metric::max_iou(&t, &gts);
        eprintln!(
            "{stem}: max IoU {iou:.12} (golden {:.12}), success {}",
            g.max_iou,
            metric::is_correct(&t, &gts)
        );
        assert!(
            (iou - g.max_iou).abs() < IOU_TOL,
            "{stem}: max IoU {iou} vs {}",
            g.max_iou
        );
        assert_eq!(metric::is_correct(&t, &gts), g.success, "{stem}: success");
        // With the golden grasp itself (f32 values from golden.json) the IoU is the same.
        let gg = grasp::Grasp {
            row: g.row as f32,
            col: g.col as f32,
            angle: g.angle as f32,
            length: g.length as f32,
            width: g.width as f32,
            quality: 1.0,
        };
        assert!(
            (metric::max_iou(&gg, &gts) - g.max_iou).abs() < IOU_TOL,
            "{stem}: IoU of golden grasp"
        );
    }
}

#[test]
fn int8_decode_of_quantized_golden_outputs_finds_the_same_grasp() {
    let Some(shared) = shared_dir("int8_decode_of_quantized_golden_outputs_finds_the_same_grasp")
    else {
        return;
    };
    let mut scratch = vec![0f32; decode_scratch_len(H, W)];
    for stem in STEMS {
        let g = golden(&shared, stem);
        let o = outputs(&shared, stem);
        // Per-map asymmetric int8 quantization over the map's range.
        let quant = |m: &[f32]| -> (Vec<i8>, f32, i32) {
            let (lo, hi) = m
                .iter()
                .fold((0f32, 0f32), |(a, b), &v| (a.min(v), b.max(v)));
            let scale = (hi - lo) / 255.0;
            let zp = (-128.0 - lo / scale).round() as i32;
            let q = m
                .iter()
                .map(|&v| ((v / scale).round() as i32 + zp).clamp(-128, 127) as i8)
                .collect();
            (q, scale, zp)
        };
        let maps = [quant(&o.pos), quant(&o.cos), quant(&o.sin), quant(&o.width)];
        let qm = |k: usize| grasp::QuantMap {
            data: &maps[k].0,
            scale: maps[k].1,
            zero_point: maps[k].2,
        };
        let t = grasp::decode_int8::<1>(
            qm(0),
            qm(1),
            qm(2),
            qm(3),
            H,
            W,
            &mut scratch,
            &DecodeConfig::DEFAULT,
        )
        .unwrap()[0];
        let deq = |k: usize| {
            (0..H * W)
                .map(|i| qm(k).dequantize(i))
                .collect::<Vec<f32>>()
        };
        let f = decode::<1>(
            &deq(0),
            &deq(1),
            &deq(2),
            &deq(3),
            H,
            W,
            &mut scratch,
            &DecodeConfig::DEFAULT,
        )
        .unwrap()[0];
        assert_eq!(
            t, f,
            "{stem}: int8 decode == float decode of the dequantized maps"
        );
        eprintln!(
            "{stem}: int8 maps -> ({}, {}), golden ({}, {})",
            t.row, t.col, g.row, g.col
        );
    }
}

#[test]
fn metric_reproduces_golden_iou_and_success_for_all_images() {
    let Some(shared) = shared_dir("metric_reproduces_golden_iou_and_success_for_all_images") else {
        return;
    };
    let samples = cornell::discover(&shared.join("cornell")).unwrap();
    let text = std::fs::read_to_string(shared.join(GOLDEN).join("golden.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let images = v["images"].as_array().unwrap();
    let mut correct = 0;
    for img in images {
        let stem = img["stem"].as_str().unwrap();
        let g = &img["grasps"][0];
        // golden.json holds the reference's float32 values, widened: narrowing is exact.
        let f = |k: &str| g[k].as_f64().unwrap() as f32;
        let pred = grasp::Grasp {
            row: f("row"),
            col: f("col"),
            angle: f("angle"),
            length: f("length"),
            width: f("width"),
            quality: 1.0,
        };
        let s = samples.iter().find(|s| s.stem == stem).unwrap();
        let rects = s.positives().unwrap();
        let (top, left) = cornell::crop_origin(cornell::gt_center(&rects).unwrap(), 224, 640, 480);
        let gts = cornell::to_crop_coords(&rects, top, left);
        let iou = metric::max_iou(&pred, &gts);
        let want = g["max_iou"].as_f64().unwrap();
        assert!(
            (iou - want).abs() < IOU_TOL,
            "{stem}: max IoU {iou} vs golden {want}"
        );
        let ok = metric::is_correct(&pred, &gts);
        assert_eq!(ok, img["success"].as_bool().unwrap(), "{stem}: success");
        correct += ok as usize;
    }
    eprintln!(
        "metric on golden grasps: {correct}/{} correct",
        images.len()
    );
    assert_eq!(correct as u64, v["correct"].as_u64().unwrap());
}
