//! Generated Cornell-format scenes: planar objects on a table, with antipodal ground-truth
//! grasps, deterministic from a seed. They calibrate and test the int8 path without external
//! data, and give random-weight models realistic activation ranges
//! ([`crate::bn_calib::calibrate_batchnorm`]).
//!
//! A scene imitates the Cornell captures (DESIGN section 3): a 640 x 480 RGB image of a light
//! table top surrounded by a darker floor, and a float32 depth image in metres of a tilted,
//! slightly curved table plane (about 0.8 m at the bottom row to 1.5 m at the top, as the
//! Kinect sees the Cornell table) with Kinect-like noise (Gaussian, sigma growing with the
//! square of the distance). On it lie one or two planar objects: rectangles, ellipses,
//! capsules and L-shapes of random size (long side 40 to 160 px, narrow side 14 to 70 px),
//! colour, pose and height (1 to 8 cm above the table; capsules have a rounded top), each
//! casting a soft shadow in the RGB image.
//!
//! Ground truth: for each object, 2 to 5 antipodal rectangles across its narrow side at
//! positions along its long axis (an L-shape gets rectangles across each arm), the opening 6 to
//! 20 pixels wider than the object there, the jaw 0.45 to 0.95 of the opening (12 to 42 px),
//! the angle jittered by up to 8 degrees: the sizes of the Cornell annotations (openings 18 to
//! 82 px and jaws 15 to 42 px for 90 % of them, jaw / opening 0.7 at the median). Corners are written in the Cornell order: corners 0 and 1 span
//! the opening (the first gripper-plate edge), corners 1 and 2 the jaw. Negatives (`cneg.txt`)
//! are rectangles along the long axis at the centre, which no parallel gripper could close on.
//!
//! ```
//! use quantize_tool::synth::{scenes, scene_input};
//! let s = scenes(2, 7);
//! assert_eq!((s[0].rgb.width, s[0].rgb.height), (640, 480));
//! let prepared = scene_input(&s[0], 4, 96)?;
//! assert_eq!(prepared.input.shape.c, 4);
//! # Ok::<(), anyhow::Error>(())
//! ```

use std::f64::consts::PI;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use eca_grasp::float_ref::{Rng, Tensor};

use crate::cornell::{self, DepthImage, Prepared, RectPoints, RgbImage, Sample};
use crate::fsutil::write_atomic;

/// BatchNorm calibration lives in [`crate::bn_calib`]; these names stay here for the callers
/// (the test shim, the examples) that import them from `synth`.
pub use crate::bn_calib::{calibrate_batchnorm, set_head_range, MIN_RUNNING_VAR};

/// Width of a generated scene (the Cornell camera's).
pub const WIDTH: usize = 640;
/// Height of a generated scene.
pub const HEIGHT: usize = 480;

/// One generated sample: what a Cornell capture holds.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    /// 640 x 480 RGB8 image.
    pub rgb: RgbImage,
    /// 640 x 480 float32 depth in metres (table plane plus objects, with sensor noise).
    pub depth: DepthImage,
    /// Positive (antipodal) grasp rectangles, `[row, col]` corners in the Cornell order.
    pub rects: Vec<RectPoints>,
}

/// The object shapes.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    Rect,
    Ellipse,
    Capsule,
    /// An L: the main arm along the long axis, a second arm of length `arm2` along the narrow
    /// axis at one end.
    LShape {
        arm2: f64,
    },
}

/// One object on the table.
#[derive(Clone, Copy, Debug)]
struct Object {
    kind: Kind,
    /// Centre, (row, col) in pixels.
    center: [f64; 2],
    /// Unit long-axis direction, (row, col).
    v: [f64; 2],
    /// Unit narrow-axis direction, (row, col).
    u: [f64; 2],
    /// Long side (px).
    long: f64,
    /// Narrow side (px).
    narrow: f64,
    /// Height above the table (m).
    height: f64,
    colour: [f64; 3],
}

impl Object {
    /// Local coordinates (along v, along u) of pixel centre (row, col).
    fn local(&self, row: f64, col: f64) -> (f64, f64) {
        let d = [row - self.center[0], col - self.center[1]];
        (
            d[0] * self.v[0] + d[1] * self.v[1],
            d[0] * self.u[0] + d[1] * self.u[1],
        )
    }

    /// Height profile at local (a, b) as a fraction of the full height; `None` outside.
    fn profile(&self, a: f64, b: f64) -> Option<f64> {
        let (hl, hn) = (self.long / 2.0, self.narrow / 2.0);
        match self.kind {
            Kind::Rect => (a.abs() <= hl && b.abs() <= hn).then_some(1.0),
            Kind::Ellipse => {
                let r = (a / hl).powi(2) + (b / hn).powi(2);
                (r <= 1.0).then_some(1.0)
            }
            Kind::Capsule => {
                let seg = (hl - hn).max(0.0);
                let da = (a.abs() - seg).max(0.0);
                let r2 = (da * da + b * b) / (hn * hn);
                // A cylinder-like rounded top, never thinner than a third of the height.
                (r2 <= 1.0).then(|| (1.0 - r2).sqrt().max(0.33))
            }
            Kind::LShape { arm2 } => {
                let main = a.abs() <= hl && b.abs() <= hn;
                let second = a >= hl - self.narrow && a <= hl && b >= -hn && b <= -hn + arm2;
                (main || second).then_some(1.0)
            }
        }
    }

    /// Radius (px) of a disc around the centre containing the object.
    fn radius(&self) -> f64 {
        let (hl, hn) = (self.long / 2.0, self.narrow / 2.0);
        match self.kind {
            Kind::LShape { arm2 } => hl.hypot(hn.max(arm2 - hn)),
            _ => hl.hypot(hn),
        }
    }

    /// A point at local (a, b), (row, col).
    fn at(&self, a: f64, b: f64) -> [f64; 2] {
        [
            self.center[0] + a * self.v[0] + b * self.u[0],
            self.center[1] + a * self.v[1] + b * self.u[1],
        ]
    }

    /// Extent of the object across `u` at position `a` along `v` (main arm).
    fn narrow_extent(&self, a: f64) -> f64 {
        let (hl, hn) = (self.long / 2.0, self.narrow / 2.0);
        match self.kind {
            Kind::Ellipse => 2.0 * hn * (1.0 - (a / hl).powi(2)).max(0.0).sqrt(),
            Kind::Capsule => {
                let da = (a.abs() - (hl - hn).max(0.0)).max(0.0);
                2.0 * (hn * hn - da * da).max(0.0).sqrt()
            }
            _ => self.narrow,
        }
    }
}

/// A rectangle in the Cornell corner order: centre `c`, opening direction `o` (unit), jaw
/// direction `j` (unit, perpendicular), opening length `len`, jaw width `jaw`; corners 0-1
/// span the opening. Rounded to integer `[row, col]` with ties to even, as
/// [`cornell::parse_rects`] rounds.
fn rect(c: [f64; 2], o: [f64; 2], j: [f64; 2], len: f64, jaw: f64) -> RectPoints {
    let corner = |so: f64, sj: f64| {
        let p = [
            c[0] + so * len / 2.0 * o[0] + sj * jaw / 2.0 * j[0],
            c[1] + so * len / 2.0 * o[1] + sj * jaw / 2.0 * j[1],
        ];
        [p[0].round_ties_even() as i32, p[1].round_ties_even() as i32]
    };
    [
        corner(-1.0, -1.0),
        corner(1.0, -1.0),
        corner(1.0, 1.0),
        corner(-1.0, 1.0),
    ]
}

/// Rotates a unit vector (row, col) by `a` radians.
fn rotate(d: [f64; 2], a: f64) -> [f64; 2] {
    let (s, c) = a.sin_cos();
    [d[0] * c - d[1] * s, d[0] * s + d[1] * c]
}

/// Uniform and Gaussian draws over [`Rng`].
struct Draw(Rng);

impl Draw {
    fn unit(&mut self) -> f64 {
        (self.0.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }
    fn below(&mut self, n: usize) -> usize {
        self.0.below(n)
    }
    /// Standard normal (Box-Muller).
    fn gauss(&mut self) -> f64 {
        let u1 = 1.0 - self.unit(); // (0, 1]
        let u2 = self.unit();
        (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
    }
}

/// Fast pixel noise: standard normal values drawn from a table of [`NOISE_TABLE`] Box-Muller
/// samples, indexed by 12 random bits each (five draws per 64-bit word). Per-pixel
/// Box-Muller would cost most of a scene's generation time.
struct Noise {
    table: Vec<f64>,
    bits: u64,
    left: u32,
}

/// Entries of the [`Noise`] table (12 bits of index).
const NOISE_TABLE: usize = 4096;

impl Noise {
    fn new(d: &mut Draw) -> Self {
        Noise {
            table: (0..NOISE_TABLE).map(|_| d.gauss()).collect(),
            bits: 0,
            left: 0,
        }
    }

    fn gauss(&mut self, d: &mut Draw) -> f64 {
        if self.left == 0 {
            self.bits = d.0.next_u64();
            self.left = 5;
        }
        let i = (self.bits & (NOISE_TABLE as u64 - 1)) as usize;
        self.bits >>= 12;
        self.left -= 1;
        self.table[i]
    }
}

/// Grasp rectangles across `obj`: positives across the narrow side, negatives along the long
/// axis.
fn grasps(obj: &Object, d: &mut Draw) -> (Vec<RectPoints>, Vec<RectPoints>) {
    let mut pos = Vec::new();
    let margin = d.range(3.0, 10.0);
    // (centre of the arm's graspable part along v, its half length, second arm of an L)
    let mut arms: Vec<(f64, f64, bool)> = vec![(0.0, obj.long / 2.0, false)];
    if let Kind::LShape { arm2 } = obj.kind {
        arms[0] = (-obj.narrow / 2.0, obj.long / 2.0 - obj.narrow / 2.0, false);
        // the second arm's free part, beyond the main arm: b in [narrow / 2, arm2 - narrow / 2]
        arms.push((0.0, (arm2 - obj.narrow) / 2.0, true));
    }
    for &(offset, half, second) in &arms {
        let n = 2 + d.below(4);
        for _ in 0..n {
            let jaw0 = d.range(0.45, 0.95);
            let reach = (half * 0.7).max(1.0);
            let t = d.range(-reach, reach);
            let (c, o, j, extent) = if second {
                // The second arm runs along +u from the main arm's +v end.
                let (hl, hn) = (obj.long / 2.0, obj.narrow / 2.0);
                let b = hn + half + t;
                (obj.at(hl - hn, b), obj.v, obj.u, obj.narrow)
            } else {
                let a = offset + t;
                (obj.at(a, 0.0), obj.u, obj.v, obj.narrow_extent(a))
            };
            let len = (extent + 2.0 * margin).min(140.0);
            let jaw = (jaw0 * len).clamp(12.0, 42.0);
            let jitter = d.range(-8.0, 8.0).to_radians();
            pos.push(rect(c, rotate(o, jitter), rotate(j, jitter), len, jaw));
        }
    }
    let neg = vec![rect(
        obj.center,
        obj.v,
        obj.u,
        obj.long + 2.0 * margin,
        (0.7 * obj.narrow).clamp(12.0, 42.0),
    )];
    (pos, neg)
}

/// A random object centred near `center`.
fn random_object(d: &mut Draw, center: [f64; 2], max_long: f64, max_narrow: f64) -> Object {
    let kind = match d.below(4) {
        0 => Kind::Rect,
        1 => Kind::Ellipse,
        2 => Kind::Capsule,
        _ => Kind::LShape { arm2: 0.0 },
    };
    let long = d.range(40.0, max_long);
    let narrow = d.range(14.0, (0.75 * long).min(max_narrow));
    // An L's arms are slender: narrow side at most 0.4 of the long one, second arm 2 to 2.5
    // narrow sides long (or up to 0.8 of the long side).
    let (kind, narrow) = match kind {
        Kind::LShape { .. } => {
            let narrow = narrow.min(0.4 * long).max(14.0);
            let arm2 = d.range(2.0 * narrow, (0.8 * long).max(2.5 * narrow));
            (Kind::LShape { arm2 }, narrow)
        }
        k => (k, narrow),
    };
    let theta = d.range(0.0, PI);
    // Long axis at `theta` anticlockwise from the image x axis (rows grow downwards).
    let v = [-theta.sin(), theta.cos()];
    let u = [v[1], -v[0]];
    let colour = if d.below(3) == 0 {
        // dark (remote controls, tools)
        let g = d.range(15.0, 80.0);
        [g + d.range(-10.0, 10.0), g, g + d.range(-10.0, 10.0)]
    } else {
        // saturated: one strong channel, the others anywhere
        let mut c = [
            d.range(0.0, 200.0),
            d.range(0.0, 200.0),
            d.range(0.0, 200.0),
        ];
        c[d.below(3)] = d.range(150.0, 255.0);
        c
    };
    Object {
        kind,
        center,
        v,
        u,
        long,
        narrow,
        height: d.range(0.01, 0.08),
        colour,
    }
}

/// One scene and its negatives, from its own generator.
fn generate(d: &mut Draw) -> (Scene, Vec<RectPoints>) {
    let (w, h) = (WIDTH, HEIGHT);
    // Table: light, tinted; floor around it darker and further away.
    let table_grey = d.range(185.0, 245.0);
    let table_rgb = [
        table_grey + d.range(-12.0, 12.0),
        table_grey + d.range(-12.0, 12.0),
        table_grey + d.range(-12.0, 12.0),
    ];
    let floor_grey = d.range(60.0, 140.0);
    let floor_rgb = [
        floor_grey + d.range(-20.0, 20.0),
        floor_grey + d.range(-20.0, 20.0),
        floor_grey + d.range(-20.0, 20.0),
    ];
    let (t_left, t_right) = (d.range(0.0, 60.0), d.range(580.0, 640.0));
    let t_top = d.range(40.0, 120.0);
    let shade = [d.range(-0.08, 0.04), d.range(-0.05, 0.05)]; // brightness slope per image (rows, cols)
                                                              // Table plane (ray distance): tilted top to bottom, curved left to right.
    let d0 = d.range(1.05, 1.3);
    let g_row = d.range(-0.0018, -0.0009);
    let g_col = d.range(-0.0001, 0.0001);
    let curv = d.range(0.6e-6, 1.1e-6);
    let floor_drop = d.range(0.05, 0.25);
    let noise = d.range(0.0008, 0.0016); // sigma at 1 m
    let shadow = [d.range(1.0, 5.0), d.range(-4.0, 4.0)];

    // One object, or (one scene in four) two smaller ones side by side, apart.
    let two = d.below(4) == 0;
    // (a pair must fit the 224 crop centred between them)
    let (max_long, max_narrow) = if two { (80.0, 45.0) } else { (160.0, 70.0) };
    let base = [d.range(200.0, 290.0), d.range(250.0, 390.0)];
    let mut objects = vec![random_object(d, base, max_long, max_narrow)];
    if two {
        let mut o = random_object(d, base, max_long, max_narrow);
        let dist = objects[0].radius() + o.radius() + d.range(8.0, 30.0);
        let a = d.range(0.0, 2.0 * PI);
        let (mut dr, mut dc) = (dist * a.sin(), dist * a.cos());
        // stay in the middle of the image: mirror the offset when it would leave it
        if !(140.0..=340.0).contains(&(base[0] + dr)) {
            dr = -dr;
        }
        if !(170.0..=470.0).contains(&(base[1] + dc)) {
            dc = -dc;
        }
        o.center = [base[0] + dr, base[1] + dc];
        objects.push(o);
    }
    let mut rects = Vec::new();
    let mut negatives = Vec::new();
    for o in &objects {
        let (p, n) = grasps(o, d);
        rects.extend(p);
        negatives.extend(n);
    }

    let mut noise_src = Noise::new(d);
    let mut rgb = vec![0u8; w * h * 3];
    let mut depth = vec![0f32; w * h];
    for r in 0..h {
        for c in 0..w {
            let (rf, cf) = (r as f64, c as f64);
            let on_table = cf >= t_left && cf < t_right && rf >= t_top;
            let dr = rf - 240.0;
            let dc = cf - 320.0;
            let mut z = d0 + g_row * dr + g_col * dc + curv * (dc * dc + 0.3 * dr * dr);
            if !on_table {
                z += floor_drop;
            }
            let light = 1.0 + shade[0] * dr / 240.0 + shade[1] * dc / 320.0;
            let mut col = if on_table { table_rgb } else { floor_rgb };
            let mut top = None;
            let mut shadowed = false;
            for o in &objects {
                let (a, b) = o.local(rf, cf);
                if a.abs() > o.radius() + 8.0 || b.abs() > o.radius() + 8.0 {
                    continue;
                }
                if let Some(p) = o.profile(a, b) {
                    top = Some((o, p));
                } else {
                    let (a2, b2) = o.local(rf - shadow[0], cf - shadow[1]);
                    shadowed |= o.profile(a2, b2).is_some();
                }
            }
            let mut brightness = light;
            if let Some((o, p)) = top {
                z -= o.height * p;
                col = o.colour;
                // rounded tops are lit less towards their flanks
                brightness *= 0.85 + 0.15 * p;
            } else if shadowed {
                brightness *= 0.78;
            }
            z += noise * z * z * noise_src.gauss(d);
            depth[r * w + c] = z as f32;
            let i = (r * w + c) * 3;
            for ch in 0..3 {
                let v = col[ch] * brightness + 3.0 * noise_src.gauss(d);
                rgb[i + ch] = v.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    let scene = Scene {
        rgb: RgbImage {
            width: w,
            height: h,
            data: rgb,
        },
        depth: DepthImage {
            width: w,
            height: h,
            data: depth,
        },
        rects,
    };
    (scene, negatives)
}

/// The generator of scene `index` of the set `seed` (each scene has its own stream, so a
/// shorter set is a prefix of a longer one).
fn scene_rng(seed: u64, index: usize) -> Draw {
    Draw(Rng::new(
        seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(index as u64)
            .rotate_left(17),
    ))
}

/// `count` scenes, deterministic from `seed`; `scenes(n, s)` is a prefix of `scenes(m, s)` for
/// `n <= m`.
pub fn scenes(count: usize, seed: u64) -> Vec<Scene> {
    (0..count).map(|i| scene(seed, i)).collect()
}

/// Scene `index` of the set `seed` (the `index`-th of [`scenes`]).
pub fn scene(seed: u64, index: usize) -> Scene {
    generate(&mut scene_rng(seed, index)).0
}

/// The most generated scenes a command takes (`--calib-synthetic`, `synth --count`,
/// `demo --scenes`): each is a 640 x 480 RGB-D image pair in memory or on disk, so a larger
/// count is refused up front rather than exhausting memory or disk. (Cornell itself has
/// 885 images.)
pub const MAX_SCENES: usize = 1000;

/// `depth` as an uncompressed single-channel float32 TIFF (the `tiff` crate's encoder; Cornell's
/// own files use the same sample format, so [`cornell::load_depth`] reads both).
pub fn depth_tiff(depth: &DepthImage) -> Result<Vec<u8>> {
    let mut out = std::io::Cursor::new(Vec::new());
    tiff::encoder::TiffEncoder::new(&mut out)
        .and_then(|mut enc| {
            enc.write_image::<tiff::encoder::colortype::Gray32Float>(
                depth.width as u32,
                depth.height as u32,
                &depth.data,
            )
        })
        .context("encoding TIFF")?;
    Ok(out.into_inner())
}

/// Rectangles as a Cornell rectangle file: four `x y` lines (column, row) per rectangle.
pub fn rects_text(rects: &[RectPoints]) -> String {
    let mut s = String::with_capacity(rects.len() * 4 * 10);
    for r in rects {
        for p in r {
            s.push_str(&format!("{} {}\n", p[1], p[0]));
        }
    }
    s
}

/// `rgb` as an RGB8 PNG file's bytes.
pub fn png(rgb: &RgbImage) -> Result<Vec<u8>> {
    let img = image::RgbImage::from_raw(rgb.width as u32, rgb.height as u32, rgb.data.clone())
        .context("RGB buffer does not match its size")?;
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)
        .context("encoding PNG")?;
    Ok(out.into_inner())
}

/// Writes `count` scenes of the set `seed` into `dir` (created when absent) as Cornell samples
/// `pcd0000`, `pcd0001`, ...: `r.png`, `d.tiff` (float32, uncompressed),
/// `cpos.txt` and `cneg.txt` each. Returns the files written, four per sample in that order.
/// Existing files of the same names are replaced (each atomically).
pub fn write_dataset(dir: &Path, count: usize, seed: u64) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut written = Vec::with_capacity(4 * count);
    for i in 0..count {
        let (scene, negatives) = generate(&mut scene_rng(seed, i));
        let stem = format!("pcd{i:04}");
        let files = [
            (format!("{stem}r.png"), png(&scene.rgb)?),
            (format!("{stem}d.tiff"), depth_tiff(&scene.depth)?),
            (
                format!("{stem}cpos.txt"),
                rects_text(&scene.rects).into_bytes(),
            ),
            (
                format!("{stem}cneg.txt"),
                rects_text(&negatives).into_bytes(),
            ),
        ];
        for (name, bytes) in files {
            let path = dir.join(name);
            write_atomic(&path, &bytes)?;
            written.push(path);
        }
    }
    Ok(written)
}

/// The network input of a scene: exactly [`cornell::load_input`]'s pre-processing (through
/// [`cornell::prepare`]) on the in-memory images, so `scene_input` of a scene equals
/// `load_input` of the sample [`write_dataset`] wrote for it.
pub fn scene_input(scene: &Scene, channels: usize, size: usize) -> Result<Prepared> {
    let names = Sample {
        stem: "synthetic".into(),
        rgb: PathBuf::from("synthetic r.png (in memory)"),
        depth: PathBuf::from("synthetic d.tiff (in memory)"),
        cpos: PathBuf::from("synthetic cpos.txt (in memory)"),
        cneg: None,
    };
    Ok(cornell::prepare(
        &names,
        Some(&scene.rgb),
        Some(&scene.depth),
        &scene.rects,
        channels,
        size,
    )?)
}

/// The network inputs of `scenes` (see [`scene_input`]).
pub fn scene_inputs(scenes: &[Scene], channels: usize, size: usize) -> Result<Vec<Tensor>> {
    scenes
        .iter()
        .map(|s| Ok(scene_input(s, channels, size)?.input))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use eca_grasp::grasp::GraspRect;

    #[test]
    fn deterministic_and_prefix_stable() {
        let a = scenes(3, 11);
        let b = scenes(2, 11);
        assert_eq!(a[..2], b[..]);
        let c = scenes(1, 12);
        assert_ne!(a[0], c[0]);
        assert_ne!(a[0], a[1]);
    }

    #[test]
    fn scenes_look_like_cornell() {
        for (k, s) in scenes(12, 3).iter().enumerate() {
            assert_eq!((s.rgb.width, s.rgb.height), (WIDTH, HEIGHT));
            assert_eq!(s.rgb.data.len(), WIDTH * HEIGHT * 3);
            assert_eq!(s.depth.data.len(), WIDTH * HEIGHT);
            assert!(s
                .depth
                .data
                .iter()
                .all(|v| v.is_finite() && *v > 0.5 && *v < 2.5));
            assert!(s.rects.len() >= 2, "scene {k}: {} rects", s.rects.len());
            for r in &s.rects {
                let gr = GraspRect {
                    points: r.map(|p| [p[0] as f32, p[1] as f32]),
                };
                // Inside the image, opening at most the width map's 150 px.
                for p in r {
                    assert!((0..HEIGHT as i32).contains(&p[0]), "scene {k}: {r:?}");
                    assert!((0..WIDTH as i32).contains(&p[1]), "scene {k}: {r:?}");
                }
                let g = gr.as_grasp();
                assert!(g.length > 10.0 && g.length <= 150.0, "scene {k}: {g:?}");
                assert!(g.width >= 11.0 && g.width <= 43.0, "scene {k}: {g:?}");
                // The grasp centre lies on an object: closer than the table around it.
                let (row, col) = (g.row as usize, g.col as usize);
                let at = |r: usize, c: usize| s.depth.data[r * WIDTH + c];
                let centre = at(row, col);
                // The opening's ends are off the object (on the table), further away.
                let (sa, ca) = (g.angle as f64).sin_cos();
                let end = |sign: f64| {
                    let rr = g.row as f64 - sign * (g.length as f64 / 2.0 + 1.0) * sa;
                    let cc = g.col as f64 + sign * (g.length as f64 / 2.0 + 1.0) * ca;
                    at(rr.round() as usize, cc.round() as usize)
                };
                assert!(
                    end(1.0) - centre > 0.004 || end(-1.0) - centre > 0.004,
                    "scene {k}: centre {centre} ends {} {} ({g:?})",
                    end(1.0),
                    end(-1.0)
                );
            }
        }
    }

    #[test]
    fn dataset_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let sub = dir.path().join("synth");
        let files = write_dataset(&sub, 3, 5).unwrap();
        assert_eq!(files.len(), 12);
        let samples = cornell::discover(&sub).unwrap();
        assert_eq!(samples.len(), 3);
        let scenes = scenes(3, 5);
        for (s, scene) in samples.iter().zip(&scenes) {
            assert_eq!(s.positives().unwrap(), scene.rects);
            assert!(!s.negatives().unwrap().is_empty());
            assert_eq!(cornell::load_rgb(&s.rgb).unwrap(), scene.rgb);
            assert_eq!(cornell::load_depth(&s.depth).unwrap(), scene.depth);
            for (channels, size) in [(4, 224), (1, 96), (3, 64)] {
                let a = cornell::load_input(s, channels, size).unwrap();
                let b = scene_input(scene, channels, size).unwrap();
                assert_eq!(a.input, b.input);
                assert_eq!((a.crop_top, a.crop_left), (b.crop_top, b.crop_left));
                assert_eq!(a.gt, b.gt);
            }
        }
        let tiff = std::fs::read(&samples[0].depth).unwrap();
        assert!(tiff.len() > 4 * WIDTH * HEIGHT, "{} bytes", tiff.len());
        assert_eq!(&tiff[..4], b"II*\0");
    }

    #[test]
    fn prepare_names_missing_images() {
        let s = &scenes(1, 1)[0];
        let names = Sample {
            stem: "x".into(),
            rgb: "xr.png".into(),
            depth: "xd.tiff".into(),
            cpos: "xcpos.txt".into(),
            cneg: None,
        };
        let e = cornell::prepare(&names, Some(&s.rgb), None, &s.rects, 4, 64).unwrap_err();
        assert!(e.to_string().contains("depth"), "{e}");
        let e = cornell::prepare(&names, None, Some(&s.depth), &s.rects, 3, 64).unwrap_err();
        assert!(e.to_string().contains("RGB"), "{e}");
        let e = cornell::prepare(&names, Some(&s.rgb), Some(&s.depth), &[], 4, 64).unwrap_err();
        assert!(e.to_string().contains("xcpos.txt"), "{e}");
        assert!(cornell::prepare(&names, None, Some(&s.depth), &s.rects, 1, 64).is_ok());
    }
}
