//! Pictures of a detection: the network's crop with the grasp rectangles drawn over it, and
//! optionally the quality map as a heat map beside it (lines drawn with `imageproc`).
//!
//! Colours: the best grasp has red jaw plates (the rectangle's short sides, corners 1-2 and
//! 3-0) and yellow opening edges (corners 0-1 and 2-3); the other grasps are drawn thinner in
//! cyan and blue. Each centre gets a dot. The heat map shows the int8 quality (pos) head,
//! dequantized, over `[0, 1]` (values outside are clamped), with the grasp centres marked.
//!
//! ```
//! use quantize_tool::overlay::{encode_png, render, Overlay};
//! let crop = image::RgbImage::new(32, 32);
//! let img = render(&Overlay { background: &crop, grasps: &[], quality: None, scale: 2 });
//! assert_eq!(img.dimensions(), (64, 64));
//! assert!(encode_png(&img)?.starts_with(b"\x89PNG"));
//! # Ok::<(), anyhow::Error>(())
//! ```

use anyhow::{bail, Context, Result};
use eca_grasp::graph::Shape;
use eca_grasp::grasp::Grasp;
use eca_grasp::quant::QuantParams;
use image::{Rgb, RgbImage};
use imageproc::drawing::{draw_filled_circle_mut, draw_filled_rect_mut, draw_line_segment_mut};
use imageproc::rect::Rect;

use crate::cornell;

/// Largest enlargement factor [`render`] accepts.
pub const MAX_SCALE: u32 = 8;

/// Pixels (before scaling) between the crop and the heat map.
const GAP: u32 = 4;

/// What to draw.
#[derive(Clone, Copy, Debug)]
pub struct Overlay<'a> {
    /// The crop the network saw, `size x size` (RGB, or depth as grey).
    pub background: &'a RgbImage,
    /// Grasps in crop coordinates, best first.
    pub grasps: &'a [Grasp],
    /// The quality map (`background`'s size, row-major) to show beside the crop.
    pub quality: Option<&'a [f32]>,
    /// Enlargement factor (1 to [`MAX_SCALE`]; clamped).
    pub scale: u32,
}

/// Draws the picture: the enlarged crop with the grasps, and the heat map to its right when
/// `quality` is given.
pub fn render(o: &Overlay<'_>) -> RgbImage {
    let s = o.scale.clamp(1, MAX_SCALE);
    let (w, h) = o.background.dimensions();
    let heat_w = if o.quality.is_some() { GAP + w } else { 0 };
    let mut img = RgbImage::from_pixel((w + heat_w) * s, h * s, Rgb([40, 40, 40]));
    for (x, y, p) in o.background.enumerate_pixels() {
        fill_cell(&mut img, x, y, s, *p);
    }
    if let Some(q) = o.quality {
        let x0 = w + GAP;
        for y in 0..h {
            for x in 0..w {
                let v = q.get((y * w + x) as usize).copied().unwrap_or(0.0);
                fill_cell(&mut img, x0 + x, y, s, heat_color(v));
            }
        }
        for g in o.grasps {
            let (cx, cy) = (
                (x0 as f32 + g.col + 0.5) * s as f32,
                (g.row + 0.5) * s as f32,
            );
            let arm = 3.0 * s as f32;
            let white = Rgb([255, 255, 255]);
            draw_thick(&mut img, (cx - arm, cy), (cx + arm, cy), 1.0, white);
            draw_thick(&mut img, (cx, cy - arm), (cx, cy + arm), 1.0, white);
        }
    }
    // Worst first, so the best grasp is drawn on top.
    for (i, g) in o.grasps.iter().enumerate().rev() {
        draw_grasp(&mut img, g, s, i == 0);
    }
    img
}

fn fill_cell(img: &mut RgbImage, x: u32, y: u32, s: u32, p: Rgb<u8>) {
    if s == 1 {
        img.put_pixel(x, y, p);
    } else {
        draw_filled_rect_mut(
            img,
            Rect::at((x * s) as i32, (y * s) as i32).of_size(s, s),
            p,
        );
    }
}

/// One grasp rectangle (crop coordinates, enlarged `s` times).
fn draw_grasp(img: &mut RgbImage, g: &Grasp, s: u32, best: bool) {
    let sf = s as f32;
    // [row, col] -> (x, y) at pixel centres of the enlarged picture.
    let c = g
        .corners_f64()
        .map(|p| ((p[1] as f32 + 0.5) * sf, (p[0] as f32 + 0.5) * sf));
    let (plate, opening, thick) = if best {
        (Rgb([235, 40, 40]), Rgb([255, 220, 40]), 1.5 * sf)
    } else {
        (Rgb([40, 210, 235]), Rgb([60, 90, 235]), 0.75 * sf)
    };
    draw_thick(img, c[0], c[1], thick * 0.6, opening);
    draw_thick(img, c[2], c[3], thick * 0.6, opening);
    draw_thick(img, c[1], c[2], thick, plate);
    draw_thick(img, c[3], c[0], thick, plate);
    let centre = (((g.col + 0.5) * sf) as i32, ((g.row + 0.5) * sf) as i32);
    draw_filled_circle_mut(img, centre, (thick as i32).max(1), plate);
}

/// A line `thickness` pixels wide: parallel one-pixel segments across its width.
fn draw_thick(img: &mut RgbImage, a: (f32, f32), b: (f32, f32), thickness: f32, color: Rgb<u8>) {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len = (dx * dx + dy * dy).sqrt();
    if len < 1e-3 {
        return;
    }
    let (nx, ny) = (-dy / len, dx / len);
    let steps = (thickness * 2.0).ceil().max(1.0) as i32;
    for k in 0..steps {
        let o = if steps == 1 {
            0.0
        } else {
            -thickness / 2.0 + thickness * k as f32 / (steps - 1) as f32
        };
        draw_line_segment_mut(
            img,
            (a.0 + nx * o, a.1 + ny * o),
            (b.0 + nx * o, b.1 + ny * o),
            color,
        );
    }
}

/// Heat-map colour of a quality value: black - purple - red - orange - pale yellow over
/// `[0, 1]` (an approximation of matplotlib's "inferno"), clamped outside; NaN is black.
pub fn heat_color(v: f32) -> Rgb<u8> {
    const STOPS: [[f32; 3]; 5] = [
        [0.0, 0.0, 4.0],
        [87.0, 16.0, 110.0],
        [188.0, 55.0, 84.0],
        [249.0, 142.0, 9.0],
        [252.0, 255.0, 164.0],
    ];
    let v = if v.is_nan() { 0.0 } else { v.clamp(0.0, 1.0) };
    let t = v * (STOPS.len() - 1) as f32;
    let i = (t.floor() as usize).min(STOPS.len() - 2);
    let f = t - i as f32;
    let mix = |k: usize| (STOPS[i][k] + (STOPS[i + 1][k] - STOPS[i][k]) * f).round() as u8;
    Rgb([mix(0), mix(1), mix(2)])
}

/// The `size x size` crop at `(top, left)` of a full RGB image.
pub fn crop_rgb(rgb: &cornell::RgbImage, top: usize, left: usize, size: usize) -> Result<RgbImage> {
    if top + size > rgb.height || left + size > rgb.width {
        bail!(
            "crop {size} x {size} at ({top}, {left}) does not fit the {} x {} image",
            rgb.width,
            rgb.height
        );
    }
    let mut img = RgbImage::new(size as u32, size as u32);
    for (x, y, p) in img.enumerate_pixels_mut() {
        let i = ((top + y as usize) * rgb.width + left + x as usize) * 3;
        *p = Rgb([rgb.data[i], rgb.data[i + 1], rgb.data[i + 2]]);
    }
    Ok(img)
}

/// A picture of a quantized HWC network input, for when the camera image is not at hand:
/// the R, G, B channels (the last three) stretched jointly to 0..255 (the pre-processing only
/// subtracted one mean from all three, so this is the crop up to contrast), or, for a
/// depth-only input, the depth channel as grey with near (smaller values) bright.
pub fn input_picture(frame: &[i8], shape: Shape, q: QuantParams) -> Result<RgbImage> {
    if frame.len() != shape.len() || shape.c == 0 {
        bail!(
            "frame has {} values, shape {shape} needs {}",
            frame.len(),
            shape.len()
        );
    }
    let (c, h, w) = (shape.c, shape.h, shape.w);
    let channels: Vec<usize> = if c >= 3 {
        (c - 3..c).collect()
    } else {
        vec![0]
    };
    let value = |px: usize, ch: usize| q.dequantize(frame[px * c + ch]);
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for px in 0..h * w {
        for &ch in &channels {
            lo = lo.min(value(px, ch));
            hi = hi.max(value(px, ch));
        }
    }
    let span = if hi > lo { hi - lo } else { 1.0 };
    let to_u8 = |v: f32| ((v - lo) / span * 255.0).round().clamp(0.0, 255.0) as u8;
    let mut img = RgbImage::new(w as u32, h as u32);
    for (x, y, p) in img.enumerate_pixels_mut() {
        let px = y as usize * w + x as usize;
        *p = if channels.len() == 3 {
            Rgb(core::array::from_fn(|k| to_u8(value(px, channels[k]))))
        } else {
            let g = 255 - to_u8(value(px, 0));
            Rgb([g, g, g])
        };
    }
    Ok(img)
}

/// [`input_picture`] of an input frame of either precision: an int16 frame (two
/// little-endian bytes a value) pictured from its top bytes, an int8 frame of 256 times the
/// scale, which is all the picture's 256 grey levels can show.
pub fn input_picture_of(
    frame: &[i8],
    precision: eca_grasp::kernels::Precision,
    shape: Shape,
    q: QuantParams,
) -> Result<RgbImage> {
    match precision {
        eca_grasp::kernels::Precision::Int8 => input_picture(frame, shape, q),
        eca_grasp::kernels::Precision::Int16 => {
            let top: Vec<i8> = frame.chunks_exact(2).map(|b| b[1]).collect();
            input_picture(&top, shape, QuantParams::new(q.scale * 256.0, 0))
        }
    }
}

/// PNG bytes of a picture (to be written with [`crate::fsutil::write_atomic`]).
pub fn encode_png(img: &RgbImage) -> Result<Vec<u8>> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)
        .context("encoding the PNG overlay")?;
    Ok(out.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grasp(row: f32, col: f32, angle: f32) -> Grasp {
        Grasp {
            row,
            col,
            angle,
            length: 20.0,
            width: 10.0,
            quality: 0.9,
        }
    }

    #[test]
    fn draws_the_rectangle_where_the_grasp_is() {
        let bg = RgbImage::new(64, 64);
        let g = [grasp(32.0, 32.0, 0.0)];
        let img = render(&Overlay {
            background: &bg,
            grasps: &g,
            quality: None,
            scale: 1,
        });
        let red = |x: u32, y: u32| img.get_pixel(x, y).0 == [235, 40, 40];
        // Angle 0: the opening runs along the columns (col 22..42), the jaw plates are the
        // vertical sides at col 22 and 42, rows 27..37.
        assert!(red(22, 32) && red(42, 32), "plates missing");
        assert!(!red(32, 10) && !red(5, 5), "drawn where no grasp is");
        assert_eq!(img.get_pixel(60, 5).0, [0, 0, 0], "background changed");
    }

    #[test]
    fn heat_map_doubles_the_width_and_follows_the_quality() {
        let bg = RgbImage::new(16, 16);
        let mut q = vec![0f32; 256];
        q[0] = 1.0;
        let img = render(&Overlay {
            background: &bg,
            grasps: &[],
            quality: Some(&q),
            scale: 2,
        });
        assert_eq!(img.dimensions(), (2 * (16 + GAP + 16), 32));
        let x0 = 2 * (16 + GAP);
        assert_eq!(*img.get_pixel(x0, 0), heat_color(1.0));
        assert_eq!(*img.get_pixel(x0 + 4, 0), heat_color(0.0));
        assert!(heat_color(0.0).0.iter().map(|&v| v as u32).sum::<u32>() < 10);
        assert!(heat_color(1.0).0.iter().map(|&v| v as u32).sum::<u32>() > 600);
        assert_eq!(heat_color(f32::NAN), heat_color(-3.0));
    }

    #[test]
    fn input_picture_recovers_the_rgb_order() {
        let shape = Shape::new(4, 1, 2);
        let q = QuantParams::new(0.01, 0);
        // pixel 0: pure red, pixel 1: pure blue (depth first)
        let frame = [5i8, 50, -50, -50, 5, -50, -50, 50];
        let img = input_picture(&frame, shape, q).unwrap();
        assert_eq!(img.get_pixel(0, 0).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(1, 0).0, [0, 0, 255]);
        assert!(input_picture(&frame[..7], shape, q).is_err());
    }
}
