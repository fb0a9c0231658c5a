//! Cornell I/O and pre-processing: the real samples against the reference's golden inputs and
//! crop offsets, and the parsers' / loaders' errors on broken files.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use eca_grasp_tests::{max_abs, read_npy_f32, shared_dir};
use quantize_tool::cornell::{self, CornellError};

/// Largest difference allowed between our input and the reference's (float32 arithmetic is
/// reproduced, so the expected difference is 0; 1e-5 leaves room for a last-bit difference in
/// the means).
const INPUT_TOL: f64 = 1e-5;

const GOLDEN: &str = "golden/grconvnet3-ch16";

fn golden_json(shared: &Path) -> serde_json::Value {
    let text =
        std::fs::read_to_string(shared.join(GOLDEN).join("golden.json")).expect("golden.json");
    serde_json::from_str(&text).expect("golden.json parses")
}

#[test]
fn discovers_the_fifty_samples_sorted() {
    let Some(shared) = shared_dir("discovers_the_fifty_samples_sorted") else {
        return;
    };
    let samples = cornell::discover(&shared.join("cornell")).unwrap();
    assert_eq!(samples.len(), 50);
    assert_eq!(samples[0].stem, "pcd0100");
    assert_eq!(samples[49].stem, "pcd0149");
    assert!(samples.windows(2).all(|w| w[0].stem < w[1].stem));
    assert!(samples.iter().all(|s| s.cneg.is_some()));
}

#[test]
fn inputs_match_golden() {
    let Some(shared) = shared_dir("inputs_match_golden") else {
        return;
    };
    let samples = cornell::discover(&shared.join("cornell")).unwrap();
    for stem in ["pcd0100", "pcd0101", "pcd0102"] {
        let s = samples.iter().find(|s| s.stem == stem).unwrap();
        let p = cornell::load_input(s, 4, 224).unwrap();
        let (shape, want) =
            read_npy_f32(&shared.join(GOLDEN).join(format!("{stem}_input.npy"))).unwrap();
        assert_eq!(shape, vec![4, 224, 224]);
        assert_eq!(
            (p.input.shape.c, p.input.shape.h, p.input.shape.w),
            (4, 224, 224)
        );
        let plane = 224 * 224;
        for ch in 0..4 {
            let (a, b) = (
                &p.input.data[ch * plane..][..plane],
                &want[ch * plane..][..plane],
            );
            let d = max_abs(a, b);
            let exact = a
                .iter()
                .zip(b)
                .filter(|(x, y)| x.to_bits() == y.to_bits())
                .count();
            eprintln!("{stem} channel {ch}: max |diff| {d:.3e}, bit-exact {exact}/{plane}");
            assert!(d <= INPUT_TOL, "{stem} channel {ch}: max |diff| {d}");
            // The reference's float32 arithmetic (including NumPy's summation order for the
            // means) is reproduced, so the inputs are in fact identical.
            assert_eq!(exact, plane, "{stem} channel {ch}: not bit-exact");
        }
        // Depth-only and RGB-only inputs are the corresponding planes.
        let d1 = cornell::load_input(s, 1, 224).unwrap();
        assert_eq!(d1.input.data[..], p.input.data[..plane]);
        let c3 = cornell::load_input(s, 3, 224).unwrap();
        assert_eq!(c3.input.data[..], p.input.data[plane..]);
        assert!(p.input.data.iter().all(|v| v.is_finite()));
    }
}

#[test]
fn crop_offsets_match_golden_for_all_images() {
    let Some(shared) = shared_dir("crop_offsets_match_golden_for_all_images") else {
        return;
    };
    let samples = cornell::discover(&shared.join("cornell")).unwrap();
    let golden = golden_json(&shared);
    let images = golden["images"].as_array().unwrap();
    assert_eq!(images.len(), 50);
    for g in images {
        let stem = g["stem"].as_str().unwrap();
        let s = samples.iter().find(|s| s.stem == stem).unwrap();
        let rects = s.positives().unwrap();
        let c = cornell::gt_center(&rects).unwrap();
        let (top, left) = cornell::crop_origin(c, 224, 640, 480);
        assert_eq!(top as u64, g["crop_top"].as_u64().unwrap(), "{stem} top");
        assert_eq!(left as u64, g["crop_left"].as_u64().unwrap(), "{stem} left");
    }
    // A crop of another size stays inside the image.
    let p = cornell::load_input(&samples[0], 4, 112).unwrap();
    assert_eq!((p.input.shape.h, p.input.shape.w), (112, 112));
    assert!(p.crop_top + 112 <= 480 && p.crop_left + 112 <= 640);
}

// ---- broken files ------------------------------------------------------------------------

/// A fresh folder under the system temp dir, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        static N: AtomicUsize = AtomicUsize::new(0);
        let p = std::env::temp_dir().join(format!(
            "eca-grasp-cornell-{tag}-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
    fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn write_png(path: &Path, w: u32, h: u32, rgba: bool) {
    let img: image::DynamicImage = if rgba {
        image::RgbaImage::from_fn(w, h, |x, y| image::Rgba([x as u8, y as u8, 7, 99])).into()
    } else {
        image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7])).into()
    };
    img.save_with_format(path, image::ImageFormat::Png).unwrap();
}

fn write_tiff_f32(path: &Path, w: u32, h: u32) {
    let data: Vec<f32> = (0..w * h).map(|i| 0.5 + i as f32 * 1e-4).collect();
    let f = std::fs::File::create(path).unwrap();
    let mut enc = tiff::encoder::TiffEncoder::new(f).unwrap();
    enc.write_image::<tiff::encoder::colortype::Gray32Float>(w, h, &data)
        .unwrap();
}

/// A little-endian, uncompressed, single-strip float32 TIFF laid out like the Cornell files:
/// header, directory at offset 8, then the strip.
fn cornell_layout_tiff(w: u32, h: u32, data: &[f32]) -> Vec<u8> {
    // (tag, type, value): type 3 = SHORT, 4 = LONG
    let n_tags = 10u32;
    let strip_at = 8 + 2 + 12 * n_tags + 4;
    let tags: [(u16, u16, u32); 10] = [
        (256, 4, w),
        (257, 4, h),
        (258, 3, 32),
        (259, 3, 1),
        (262, 3, 1),
        (273, 4, strip_at),
        (277, 3, 1),
        (278, 4, h),
        (279, 4, 4 * w * h),
        (339, 3, 3),
    ];
    let mut b = Vec::new();
    b.extend_from_slice(b"II*\0");
    b.extend_from_slice(&8u32.to_le_bytes());
    b.extend_from_slice(&(n_tags as u16).to_le_bytes());
    for (tag, ty, v) in tags {
        b.extend_from_slice(&tag.to_le_bytes());
        b.extend_from_slice(&ty.to_le_bytes());
        b.extend_from_slice(&1u32.to_le_bytes());
        if ty == 3 {
            b.extend_from_slice(&(v as u16).to_le_bytes());
            b.extend_from_slice(&[0, 0]);
        } else {
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    b.extend_from_slice(&0u32.to_le_bytes());
    assert_eq!(b.len() as u32, strip_at);
    for v in data {
        b.extend_from_slice(&v.to_le_bytes());
    }
    b
}

#[test]
fn nan_rectangles_are_skipped_and_malformed_lines_named() {
    let dir = TempDir::new("parse");
    let f = dir.path().join("pcd0001cpos.txt");
    std::fs::write(&f, "1 2\r\n3 4\r\n5 6\r\n7 8\r\nNaN NaN\r\n1 1\r\n2 2\r\n3 3\r\n10.5 11.5\r\n12 13\r\n14 15\r\n16 17\r\n").unwrap();
    let r = cornell::read_rects(&f).unwrap();
    assert_eq!(r.len(), 2, "the NaN rectangle is skipped");
    assert_eq!(r[1][0], [12, 10], "[round(y), round(x)] with half-to-even");

    std::fs::write(&f, "1 2\n3 4\n5 6\n7 8\n1 2\n3 four\n5 6\n7 8\n").unwrap();
    let e = cornell::read_rects(&f).unwrap_err();
    assert!(matches!(e, CornellError::Parse { line: 6, .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("pcd0001cpos.txt:6") && msg.contains("four"),
        "{msg}"
    );

    std::fs::write(&f, "1 2\n3 4\n5 6\n7 8\n9 10\n").unwrap();
    let e = cornell::read_rects(&f).unwrap_err();
    assert!(
        matches!(e, CornellError::Parse { line: 5, .. }),
        "trailing partial rectangle: {e}"
    );

    let e = cornell::read_rects(&dir.path().join("absent.txt")).unwrap_err();
    assert!(
        matches!(e, CornellError::Io { .. }) && e.to_string().contains("absent.txt"),
        "{e}"
    );
}

#[test]
fn broken_images_are_errors_naming_the_file() {
    let dir = TempDir::new("images");
    // PNG: good RGB, good RGBA (alpha dropped), truncated, grayscale.
    let png = dir.path().join("a.png");
    write_png(&png, 6, 5, false);
    let img = cornell::load_rgb(&png).unwrap();
    assert_eq!((img.width, img.height, img.data.len()), (6, 5, 90));
    let rgba = dir.path().join("rgba.png");
    write_png(&rgba, 6, 5, true);
    assert_eq!(cornell::load_rgb(&rgba).unwrap(), img);
    let bytes = std::fs::read(&png).unwrap();
    let cut = dir.path().join("cut.png");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = cornell::load_rgb(&cut).unwrap_err();
    assert!(
        matches!(e, CornellError::Png { .. }) && e.to_string().contains("cut.png"),
        "{e}"
    );
    let gray = dir.path().join("gray.png");
    image::GrayImage::from_pixel(4, 4, image::Luma([3]))
        .save(&gray)
        .unwrap();
    let e = cornell::load_rgb(&gray).unwrap_err();
    assert!(
        matches!(e, CornellError::Format { .. }) && e.to_string().contains("gray.png"),
        "{e}"
    );

    // TIFF: good float32, truncated, wrong sample format (u16, and u32 of the same bit depth).
    let tif = dir.path().join("d.tiff");
    write_tiff_f32(&tif, 8, 6);
    let d = cornell::load_depth(&tif).unwrap();
    assert_eq!((d.width, d.height), (8, 6));
    assert_eq!(d.data[3], 0.5 + 3.0 * 1e-4);
    // Truncated: (a) the tiff encoder's layout (strip, then directory): the directory is lost;
    // (b) the Cornell layout (directory first, one strip after it): the strip is cut short.
    let bytes = std::fs::read(&tif).unwrap();
    let cut = dir.path().join("cut.tiff");
    std::fs::write(&cut, &bytes[..40]).unwrap();
    let e = cornell::load_depth(&cut).unwrap_err();
    assert!(
        matches!(e, CornellError::Tiff { .. }) && e.to_string().contains("cut.tiff"),
        "{e}"
    );
    let whole = cornell_layout_tiff(8, 6, &[0.25f32; 48]);
    let ok = dir.path().join("cornell.tiff");
    std::fs::write(&ok, &whole).unwrap();
    assert_eq!(cornell::load_depth(&ok).unwrap().data, vec![0.25f32; 48]);
    let cut2 = dir.path().join("cut2.tiff");
    std::fs::write(&cut2, &whole[..whole.len() - 50]).unwrap();
    let e = cornell::load_depth(&cut2).unwrap_err();
    assert!(
        matches!(e, CornellError::Tiff { .. }) && e.to_string().contains("cut2.tiff"),
        "{e}"
    );
    let u16f = dir.path().join("u16.tiff");
    let mut enc = tiff::encoder::TiffEncoder::new(std::fs::File::create(&u16f).unwrap()).unwrap();
    enc.write_image::<tiff::encoder::colortype::Gray16>(4, 4, &[7u16; 16])
        .unwrap();
    let e = cornell::load_depth(&u16f).unwrap_err();
    assert!(
        matches!(e, CornellError::Format { .. }) && e.to_string().contains("u16.tiff"),
        "{e}"
    );
    let u32f = dir.path().join("u32.tiff");
    let mut enc = tiff::encoder::TiffEncoder::new(std::fs::File::create(&u32f).unwrap()).unwrap();
    enc.write_image::<tiff::encoder::colortype::Gray32>(4, 4, &[7u32; 16])
        .unwrap();
    let e = cornell::load_depth(&u32f).unwrap_err();
    assert!(
        matches!(e, CornellError::Format { .. }) && e.to_string().contains("u32.tiff"),
        "{e}"
    );
}

#[test]
fn empty_missing_and_incomplete_folders_are_errors() {
    let dir = TempDir::new("folders");
    let e = cornell::discover(dir.path()).unwrap_err();
    assert!(matches!(e, CornellError::NoSamples(_)), "{e}");
    let e = cornell::discover(&dir.path().join("nope")).unwrap_err();
    assert!(
        matches!(e, CornellError::Io { .. }) && e.to_string().contains("nope"),
        "{e}"
    );

    // A complete sample in a sub-folder (no cneg), and discovery + loading end to end.
    let sub = dir.path().join("07");
    std::fs::create_dir_all(&sub).unwrap();
    write_png(&sub.join("pcd0700r.png"), 40, 30, false);
    write_tiff_f32(&sub.join("pcd0700d.tiff"), 40, 30);
    std::fs::write(sub.join("pcd0700cpos.txt"), "10 10\n20 10\n20 15\n10 15\n").unwrap();
    let s = cornell::discover(dir.path()).unwrap();
    assert_eq!(s.len(), 1);
    assert_eq!(s[0].stem, "pcd0700");
    assert!(s[0].cneg.is_none());
    let p = cornell::load_input(&s[0], 4, 16).unwrap();
    // centre (row 12, col 15) -> top = max(0, min(12 - 8, 30 - 16)) = 4, left = 7
    assert_eq!((p.crop_top, p.crop_left), (4, 7));
    assert_eq!(p.gt[0].points[0], [6.0, 3.0]);
    assert!(p.input.data.iter().all(|v| v.is_finite()));
    assert!(matches!(
        cornell::load_input(&s[0], 4, 64),
        Err(CornellError::CropTooLarge { .. })
    ));
    assert!(matches!(
        cornell::load_input(&s[0], 2, 16),
        Err(CornellError::Unsupported { .. })
    ));

    // A cpos without its depth file.
    std::fs::write(sub.join("pcd0701cpos.txt"), "1 1\n2 2\n3 3\n4 4\n").unwrap();
    write_png(&sub.join("pcd0701r.png"), 4, 4, false);
    let e = cornell::discover(dir.path()).unwrap_err();
    assert!(
        matches!(e, CornellError::MissingFile { .. }) && e.to_string().contains("pcd0701d.tiff"),
        "{e}"
    );
}
