//! The Cornell rectangle metric (DESIGN section 6), as GR-ConvNet's `GraspRectangle.iou` and
//! `Grasp.max_iou` compute it:
//!
//! - angle test: `|((a_pred - a_gt + pi/2) mod pi) - pi/2| <= pi/6` (else the IoU counts as 0),
//!   where both angles are the rectangles' edge angles (corner 0 -> corner 1), in f64;
//! - IoU on the pixel grid with `skimage.draw.polygon` semantics: pixel `(r, c)` belongs to a
//!   rectangle when it is inside, on an edge or (within 1e-12) on a vertex of the polygon;
//!   only pixels in the polygon's bounding box `[max(0, min), ceil(max)]` are considered, so
//!   parts at negative coordinates are dropped (the reference calls `polygon()` without a
//!   shape, so nothing is clipped at the high end); an empty pixel set gives IoU 0;
//! - a prediction is correct when its IoU with at least one ground truth exceeds 0.25.
//!
//! Everything runs without allocation: pixels are counted by scanning each polygon's
//! bounding box, and their intersection, row by row.
//!
//! ```
//! use eca_grasp::grasp::{Grasp, GraspRect};
//! use eca_grasp::metric::{is_correct, max_iou};
//! let gt = GraspRect { points: [[40.0, 40.0], [40.0, 80.0], [60.0, 80.0], [60.0, 40.0]] };
//! let pred = Grasp { row: 50.0, col: 62.0, angle: 0.1, length: 40.0, width: 20.0, quality: 1.0 };
//! assert!(max_iou(&pred, &[gt]) > 0.7);
//! assert!(is_correct(&pred, &[gt]));
//! ```

use crate::grasp::rect::{edge_angle, py_mod};
use crate::grasp::{Grasp, GraspRect};
use core::f64::consts::{FRAC_PI_2, PI};

/// Largest angle difference a correct grasp may have: 30 degrees (`np.pi / 6`).
pub const ANGLE_THRESHOLD: f64 = PI / 6.0;

/// IoU a correct grasp must exceed.
pub const IOU_THRESHOLD: f64 = 0.25;

/// The angle difference of two grasp angles modulo pi, in `[0, pi/2]`:
/// `|((a - b + pi/2) mod pi) - pi/2|`.
pub fn angle_diff(a: f64, b: f64) -> f64 {
    libm::fabs(py_mod(a - b + FRAC_PI_2, PI) - FRAC_PI_2)
}

/// Whether two angles are within [`ANGLE_THRESHOLD`] of each other (modulo pi).
pub fn angles_match(a: f64, b: f64) -> bool {
    // `<=` (not `!(>)`): a NaN angle never matches.
    angle_diff(a, b) <= ANGLE_THRESHOLD
}

/// skimage's `point_in_polygon` (O'Rourke's crossing test with an edge / vertex class): true
/// for inside, on an edge, or on a vertex (within 1e-12). `x` = column, `y` = row.
fn point_in_polygon(xp: &[f64; 4], yp: &[f64; 4], x: f64, y: f64) -> bool {
    const EPS: f64 = 1e-12;
    let (mut l_cross, mut r_cross) = (0u32, 0u32);
    let mut x1 = xp[3] - x;
    let mut y1 = yp[3] - y;
    for i in 0..4 {
        let x0 = xp[i] - x;
        let y0 = yp[i] - y;
        if -EPS < x0 && x0 < EPS && -EPS < y0 && y0 < EPS {
            return true; // vertex
        }
        if (y0 > 0.0) != (y1 > 0.0) && (x0 * y1 - x1 * y0) / (y1 - y0) > 0.0 {
            r_cross += 1;
        }
        if (y0 < 0.0) != (y1 < 0.0) && (x0 * y1 - x1 * y0) / (y1 - y0) < 0.0 {
            l_cross += 1;
        }
        x1 = x0;
        y1 = y0;
    }
    // edge when the parities differ, inside when r_cross is odd
    (r_cross & 1) != (l_cross & 1) || (r_cross & 1) == 1
}

/// A polygon prepared for rasterisation: vertex columns / rows and the pixel bounding box
/// `[r0, r1] x [c0, c1]` (empty when `r1 < r0` or `c1 < c0`).
struct Raster {
    xs: [f64; 4],
    ys: [f64; 4],
    r0: i64,
    r1: i64,
    c0: i64,
    c1: i64,
}

/// Clamps an f64 to the i64 range used for pixel bounds (values are pixel coordinates; this
/// only guards against absurd inputs).
fn to_i64(v: f64) -> i64 {
    const LIM: f64 = (1u64 << 40) as f64;
    if v.is_nan() {
        0
    } else if v > LIM {
        LIM as i64
    } else if v < -LIM {
        -LIM as i64
    } else {
        v as i64
    }
}

impl Raster {
    fn new(p: &[[f64; 2]; 4]) -> Raster {
        let ys = [p[0][0], p[1][0], p[2][0], p[3][0]];
        let xs = [p[0][1], p[1][1], p[2][1], p[3][1]];
        let min = |a: &[f64; 4]| {
            a.iter()
                .fold(f64::INFINITY, |m, &v| if v < m { v } else { m })
        };
        let max = |a: &[f64; 4]| {
            a.iter()
                .fold(f64::NEG_INFINITY, |m, &v| if v > m { v } else { m })
        };
        // int(max(0, min)) and int(ceil(max))
        let lo = |m: f64| if m > 0.0 { to_i64(m) } else { 0 };
        let finite = p.iter().all(|q| q[0].is_finite() && q[1].is_finite());
        let (r0, r1, c0, c1) = if finite {
            (
                lo(min(&ys)),
                to_i64(libm::ceil(max(&ys))),
                lo(min(&xs)),
                to_i64(libm::ceil(max(&xs))),
            )
        } else {
            (0, -1, 0, -1)
        };
        Raster {
            xs,
            ys,
            r0,
            r1,
            c0,
            c1,
        }
    }

    #[inline]
    fn contains(&self, r: i64, c: i64) -> bool {
        r >= self.r0
            && r <= self.r1
            && c >= self.c0
            && c <= self.c1
            && point_in_polygon(&self.xs, &self.ys, c as f64, r as f64)
    }
}

/// Largest polygon bounding box (in pixels) [`polygon_iou`] rasterises: 2^26, a square of
/// 8192 pixels a side, far beyond any grasp in a camera image. A larger polygon counts as
/// IoU 0 (the reference would allocate a canvas of that size).
pub const MAX_RASTER_PIXELS: u64 = 1 << 26;

impl Raster {
    fn area(&self) -> u64 {
        if self.r1 < self.r0 || self.c1 < self.c0 {
            0
        } else {
            ((self.r1 - self.r0 + 1) as u64).saturating_mul((self.c1 - self.c0 + 1) as u64)
        }
    }

    fn count(&self) -> u64 {
        let mut n = 0;
        for r in self.r0..=self.r1 {
            for c in self.c0..=self.c1 {
                n += self.contains(r, c) as u64;
            }
        }
        n
    }
}

/// Pixel-grid IoU of two polygons (corners `[row, col]`, f64) with `skimage.draw.polygon`
/// semantics and no angle test; 0 when either pixel set is empty (or larger than
/// [`MAX_RASTER_PIXELS`]'s bounding box). Pixels are counted in each bounding box and in
/// their intersection: `|A u B| = |A| + |B| - |A n B|`.
pub fn polygon_iou(a: &[[f64; 2]; 4], b: &[[f64; 2]; 4]) -> f64 {
    let (ra, rb) = (Raster::new(a), Raster::new(b));
    let (aa, ab) = (ra.area(), rb.area());
    if aa == 0 || ab == 0 || aa > MAX_RASTER_PIXELS || ab > MAX_RASTER_PIXELS {
        return 0.0;
    }
    let (na, nb) = (ra.count(), rb.count());
    if na == 0 || nb == 0 {
        return 0.0;
    }
    let mut inter = 0u64;
    for r in ra.r0.max(rb.r0)..=ra.r1.min(rb.r1) {
        for c in ra.c0.max(rb.c0)..=ra.c1.min(rb.c1) {
            inter += (ra.contains(r, c) && rb.contains(r, c)) as u64;
        }
    }
    let union = na + nb - inter;
    inter as f64 / union as f64
}

/// `GraspRectangle.iou`: the IoU of a predicted polygon with a ground-truth rectangle, 0 when
/// their edge angles differ by more than 30 degrees.
pub fn rect_iou(pred: &[[f64; 2]; 4], gt: &GraspRect) -> f64 {
    let g = gt.points_f64();
    if !angles_match(edge_angle(pred), edge_angle(&g)) {
        return 0.0;
    }
    polygon_iou(pred, &g)
}

/// Largest [`rect_iou`] of a predicted rectangle over the ground truths (0 for none).
pub fn max_iou_rect(pred: &GraspRect, gts: &[GraspRect]) -> f64 {
    max_iou_poly(&pred.points_f64(), gts)
}

fn max_iou_poly(p: &[[f64; 2]; 4], gts: &[GraspRect]) -> f64 {
    gts.iter().map(|g| rect_iou(p, g)).fold(0.0, f64::max)
}

/// `Grasp.max_iou`: the largest angle-gated IoU of the grasp's rectangle (corners computed
/// with the reference's arithmetic, [`Grasp::corners_f64`]) over the ground truths.
pub fn max_iou(pred: &Grasp, gts: &[GraspRect]) -> f64 {
    max_iou_poly(&pred.corners_f64(), gts)
}

/// The Cornell criterion: against at least one ground truth, angle difference <= 30 degrees
/// and IoU > 0.25.
pub fn is_correct(pred: &Grasp, gts: &[GraspRect]) -> bool {
    max_iou(pred, gts) > IOU_THRESHOLD
}

/// [`is_correct`] for a predicted rectangle.
pub fn is_correct_rect(pred: &GraspRect, gts: &[GraspRect]) -> bool {
    max_iou_rect(pred, gts) > IOU_THRESHOLD
}

#[cfg(test)]
mod tests {
    use super::*;

    fn axis_rect(r0: f32, c0: f32, r1: f32, c1: f32) -> GraspRect {
        // first edge along the columns (angle 0)
        GraspRect {
            points: [[r0, c0], [r0, c1], [r1, c1], [r1, c0]],
        }
    }

    fn grasp(row: f32, col: f32, angle: f32, length: f32, width: f32) -> Grasp {
        Grasp {
            row,
            col,
            angle,
            length,
            width,
            quality: 1.0,
        }
    }

    /// Brute-force pixel count with the same membership test over a generous box.
    fn count(p: &[[f64; 2]; 4]) -> u64 {
        let ra = Raster::new(p);
        let mut n = 0;
        for r in -50..200 {
            for c in -50..200 {
                n += ra.contains(r, c) as u64;
            }
        }
        n
    }

    #[test]
    fn identical_rectangles_have_iou_one() {
        let r = axis_rect(10.0, 10.0, 20.0, 30.0);
        assert_eq!(polygon_iou(&r.points_f64(), &r.points_f64()), 1.0);
        assert_eq!(max_iou_rect(&r, &[r]), 1.0);
        let g = grasp(50.0, 50.0, 0.7, 40.0, 20.0);
        assert_eq!(max_iou_rect(&g.rect(), &[g.rect()]), 1.0);
        assert!(is_correct_rect(&r, &[r]));
    }

    #[test]
    fn boundary_pixels_are_included() {
        // Integer corners: the closed rectangle [10, 20] x [10, 30] holds 11 * 21 pixels.
        let r = axis_rect(10.0, 10.0, 20.0, 30.0);
        assert_eq!(count(&r.points_f64()), 11 * 21);
        // A half-open box would have 10 * 20: half overlapping in rows shares 6 of 11 rows.
        let s = axis_rect(15.0, 10.0, 25.0, 30.0);
        let iou = polygon_iou(&r.points_f64(), &s.points_f64());
        assert!((iou - (6.0 * 21.0) / (16.0 * 21.0)).abs() < 1e-12, "{iou}");
        // A degenerate (zero-area) polygon keeps only its vertex pixels, as in skimage (no
        // edge straddles the scan row, so only the vertex test fires).
        let line = axis_rect(5.0, 5.0, 5.0, 9.0);
        assert_eq!(count(&line.points_f64()), 2);
    }

    #[test]
    fn partly_outside_the_crop() {
        // Rows -10..=10, cols -5..=5: only rows 0..=10 and cols 0..=5 exist (min clipped at 0).
        let r = axis_rect(-10.0, -5.0, 10.0, 5.0);
        assert_eq!(count(&r.points_f64()), 11 * 6);
        let inside = axis_rect(0.0, 0.0, 10.0, 5.0);
        assert_eq!(polygon_iou(&r.points_f64(), &inside.points_f64()), 1.0);
        // Entirely at negative coordinates: no pixels -> IoU 0, even against itself.
        let out = axis_rect(-20.0, -20.0, -10.0, -10.0);
        assert_eq!(polygon_iou(&out.points_f64(), &out.points_f64()), 0.0);
        // The high end is not clipped (no shape): pixels beyond 224 still count.
        let far = axis_rect(220.0, 220.0, 230.0, 230.0);
        assert_eq!(polygon_iou(&far.points_f64(), &far.points_f64()), 1.0);
    }

    #[test]
    fn iou_just_above_and_below_quarter() {
        // gt: rows [0, 9] x cols [0, 39]: 10 x 40 = 400 pixels. pred shifted by k columns:
        // inter = 10 (40 - k), union = 10 (40 + k): IoU = (40 - k) / (40 + k).
        // k = 24: 16/64 = 0.25 exactly (not > 0.25); k = 23: 17/63 > 0.25.
        let gt = axis_rect(0.0, 0.0, 9.0, 39.0);
        let at = |k: f32| axis_rect(0.0, k, 9.0, 39.0 + k);
        let iou24 = max_iou_rect(&at(24.0), &[gt]);
        let iou23 = max_iou_rect(&at(23.0), &[gt]);
        assert_eq!(iou24, 0.25);
        assert!((iou23 - 17.0 / 63.0).abs() < 1e-15);
        assert!(!is_correct_rect(&at(24.0), &[gt]));
        assert!(is_correct_rect(&at(23.0), &[gt]));
        // The same through a Grasp: centre (4.5 -> row 4.5), angle 0, length 39, width 9.
        let g = grasp(4.5, 19.5 + 23.0, 0.0, 39.0, 9.0);
        assert!((max_iou(&g, &[gt]) - 17.0 / 63.0).abs() < 1e-15);
    }

    #[test]
    fn thirty_degree_boundary() {
        let d = ANGLE_THRESHOLD;
        assert!(angles_match(0.0, d));
        assert!(angles_match(0.0, -d));
        assert!(!angles_match(0.0, d + 1e-9));
        assert!(!angles_match(0.0, -(d + 1e-9)));
        // IoU is zeroed by the angle gate even for identical footprints of another angle:
        // a square rotated by 31 degrees against the unrotated one.
        let gt = grasp(50.0, 50.0, 0.0, 30.0, 30.0).rect();
        let rot = |deg: f32| grasp(50.0, 50.0, deg.to_radians(), 30.0, 30.0);
        assert!(max_iou(&rot(29.0), &[gt]) > 0.5);
        assert_eq!(max_iou(&rot(31.0), &[gt]), 0.0);
        assert!(is_correct(&rot(29.0), &[gt]));
        assert!(!is_correct(&rot(31.0), &[gt]));
    }

    #[test]
    fn angle_wraps_at_plus_minus_ninety() {
        // +89 and -89 degrees are 2 degrees apart modulo 180.
        let a = 89f64.to_radians();
        assert!((angle_diff(a, -a) - 2f64.to_radians()).abs() < 1e-12);
        assert!(angles_match(a, -a));
        assert!((angle_diff(FRAC_PI_2, -FRAC_PI_2)).abs() < 1e-12);
        // A grasp at +88 degrees matches a ground truth at -88 degrees with the same footprint.
        let gt = grasp(60.0, 60.0, (-88f32).to_radians(), 40.0, 20.0).rect();
        let pred = grasp(60.0, 60.0, 88f32.to_radians(), 40.0, 20.0);
        assert!(max_iou(&pred, &[gt]) > 0.7);
        // Reversed corner order (edge pointing the other way) is the same angle modulo pi.
        let p = gt.points;
        let rev = GraspRect {
            points: [p[1], p[0], p[3], p[2]],
        };
        assert!(angle_diff(rev.angle(), gt.angle()) < 1e-6);
    }

    #[test]
    fn far_apart_and_huge_polygons() {
        let a = axis_rect(0.0, 0.0, 9.0, 9.0);
        let b = axis_rect(500.0, 500.0, 509.0, 509.0);
        assert_eq!(polygon_iou(&a.points_f64(), &b.points_f64()), 0.0);
        let huge = grasp(100.0, 100.0, 0.3, 1e9, 5e8);
        assert_eq!(max_iou(&grasp(0.0, 0.0, 0.3, 1e30, 1e30), &[a]), 0.0);
        assert_eq!(max_iou(&huge, &[a]), 0.0);
        let nan = grasp(100.0, 100.0, f32::NAN, 10.0, 5.0);
        assert_eq!(max_iou(&nan, &[a]), 0.0);
    }

    #[test]
    fn max_over_several_ground_truths() {
        let a = axis_rect(0.0, 0.0, 9.0, 39.0);
        let b = axis_rect(0.0, 23.0, 9.0, 62.0);
        let pred = axis_rect(0.0, 0.0, 9.0, 39.0);
        assert_eq!(max_iou_rect(&pred, &[b, a]), 1.0);
        assert_eq!(max_iou_rect(&pred, &[]), 0.0);
    }
}
