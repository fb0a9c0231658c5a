//! Grasp <-> rectangle conversions (DESIGN sections 3 and 5), with the reference's arithmetic
//! (`Grasp.as_gr` and the `GraspRectangle` properties of GR-ConvNet's `grasp.py`).

use super::{Grasp, GraspRect};

/// Python's float `%` (NumPy `remainder`): the result has the sign of the divisor.
pub(crate) fn py_mod(a: f64, b: f64) -> f64 {
    let mut m = libm::fmod(a, b);
    if m != 0.0 {
        if (b < 0.0) != (m < 0.0) {
            m += b;
        }
    } else {
        m = libm::copysign(0.0, b);
    }
    m
}

/// `((atan2(-dy, dx) + pi/2) mod pi) - pi/2` of the edge from corner 0 to corner 1, in f64.
pub(crate) fn edge_angle(p: &[[f64; 2]; 4]) -> f64 {
    use core::f64::consts::{FRAC_PI_2, PI};
    let dx = p[1][1] - p[0][1];
    let dy = p[1][0] - p[0][0];
    py_mod(libm::atan2(-dy, dx) + FRAC_PI_2, PI) - FRAC_PI_2
}

impl Grasp {
    /// The rectangle's corners `[row, col]` in float64, computed as the reference does from a
    /// float32 grasp: `xo = cos(angle)`, `yo = sin(angle)`, `L/2 * yo` and `W/2 * xo` in f32,
    /// the sums with the integer centre in f64.
    pub fn corners_f64(&self) -> [[f64; 2]; 4] {
        let xo = libm::cos(self.angle as f64) as f32;
        let yo = libm::sin(self.angle as f64) as f32;
        let (r, c) = (self.row as f64, self.col as f64);
        let l2 = self.length / 2.0;
        let w2 = self.width / 2.0;
        let (ly, lx) = ((l2 * yo) as f64, (l2 * xo) as f64);
        let (wx, wy) = ((w2 * xo) as f64, (w2 * yo) as f64);
        let (y1, x1) = (r + ly, c - lx);
        let (y2, x2) = (r - ly, c + lx);
        [
            [y1 - wx, x1 - wy],
            [y2 - wx, x2 - wy],
            [y2 + wx, x2 + wy],
            [y1 + wx, x1 + wy],
        ]
    }

    /// The grasp's rectangle (DESIGN 5): corners `p1 - W/2 (xo, yo)`, `p2 - W/2 (xo, yo)`,
    /// `p2 + W/2 (xo, yo)`, `p1 + W/2 (xo, yo)` with `p1 = (row + L/2 yo, col - L/2 xo)`,
    /// `p2 = (row - L/2 yo, col + L/2 xo)`, rounded to f32.
    ///
    /// ```
    /// use eca_grasp::grasp::Grasp;
    /// let g = Grasp { row: 50.0, col: 60.0, angle: 0.0, length: 40.0, width: 20.0, quality: 1.0 };
    /// let r = g.rect();
    /// assert_eq!(r.points, [[40.0, 40.0], [40.0, 80.0], [60.0, 80.0], [60.0, 40.0]]);
    /// assert_eq!(r.length(), 40.0);
    /// assert_eq!(r.width(), 20.0);
    /// ```
    pub fn rect(&self) -> GraspRect {
        let p = self.corners_f64();
        let mut points = [[0f32; 2]; 4];
        for (o, q) in points.iter_mut().zip(p.iter()) {
            *o = [q[0] as f32, q[1] as f32];
        }
        GraspRect { points }
    }
}

impl GraspRect {
    /// The corners widened to f64.
    pub fn points_f64(&self) -> [[f64; 2]; 4] {
        let mut p = [[0f64; 2]; 4];
        for (o, q) in p.iter_mut().zip(self.points.iter()) {
            *o = [q[0] as f64, q[1] as f64];
        }
        p
    }

    /// Grasp angle: `((atan2(-(p1.row - p0.row), p1.col - p0.col) + pi/2) mod pi) - pi/2`, in
    /// `[-pi/2, pi/2)`.
    pub fn angle(&self) -> f64 {
        edge_angle(&self.points_f64())
    }

    /// Length along the grasp axis: `|p1 - p0|`.
    pub fn length(&self) -> f64 {
        let p = self.points_f64();
        let (dx, dy) = (p[1][1] - p[0][1], p[1][0] - p[0][0]);
        libm::sqrt(dx * dx + dy * dy)
    }

    /// Jaw width: `|p2 - p1|`.
    pub fn width(&self) -> f64 {
        let p = self.points_f64();
        let (dy, dx) = (p[2][1] - p[1][1], p[2][0] - p[1][0]);
        libm::sqrt(dx * dx + dy * dy)
    }

    /// Centre `[row, col]`: the mean of the four corners truncated towards zero (NumPy
    /// `points.mean(axis=0).astype(int)`).
    pub fn center(&self) -> [i32; 2] {
        let p = self.points_f64();
        let mut out = [0i32; 2];
        for (k, o) in out.iter_mut().enumerate() {
            let m = (p[0][k] + p[1][k] + p[2][k] + p[3][k]) / 4.0;
            *o = m as i32; // `as` truncates towards zero (and saturates)
        }
        out
    }

    /// The rectangle as a grasp (DESIGN 3): centre, angle, length and width as above,
    /// quality 1.
    pub fn as_grasp(&self) -> Grasp {
        let c = self.center();
        Grasp {
            row: c[0] as f32,
            col: c[1] as f32,
            angle: self.angle() as f32,
            length: self.length() as f32,
            width: self.width() as f32,
            quality: 1.0,
        }
    }

    /// The rectangle shifted by `(d_row, d_col)`.
    pub fn offset(&self, d_row: f32, d_col: f32) -> GraspRect {
        let mut points = self.points;
        for p in &mut points {
            p[0] += d_row;
            p[1] += d_col;
        }
        GraspRect { points }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::f64::consts::{FRAC_PI_2, PI};

    #[test]
    fn py_mod_matches_python() {
        assert_eq!(py_mod(-1.0, PI), -1.0 + PI);
        assert_eq!(py_mod(1.0, PI), 1.0);
        assert_eq!(py_mod(0.0, PI).to_bits(), 0f64.to_bits());
        assert_eq!(py_mod(-0.0, PI).to_bits(), 0f64.to_bits());
        assert_eq!(py_mod(7.0, -2.0), -1.0);
    }

    #[test]
    fn rect_roundtrip_and_angle_range() {
        for &a in &[0.0f32, 0.4, -0.4, 1.2, -1.2, 1.57, -1.57] {
            let g = Grasp {
                row: 100.0,
                col: 80.0,
                angle: a,
                length: 50.0,
                width: 25.0,
                quality: 0.5,
            };
            let r = g.rect();
            let back = r.as_grasp();
            assert!((back.length - 50.0).abs() < 1e-4);
            assert!((back.width - 25.0).abs() < 1e-4);
            let mut d = back.angle as f64 - a as f64;
            d = py_mod(d + FRAC_PI_2, PI) - FRAC_PI_2;
            assert!(d.abs() < 1e-5, "angle {a} -> {}", back.angle);
            let half = core::f32::consts::FRAC_PI_2;
            assert!(back.angle >= -half && back.angle <= half, "{}", back.angle);
            // centre truncated from 100 +- tiny float errors
            assert!((back.row - 100.0).abs() <= 1.0 && (back.col - 80.0).abs() <= 1.0);
        }
    }

    #[test]
    fn gt_rect_properties() {
        // Cornell-style: points (row, col); first edge vertical-ish.
        let r = GraspRect {
            points: [[10.0, 10.0], [10.0, 20.0], [15.0, 20.0], [15.0, 10.0]],
        };
        assert_eq!(r.angle(), 0.0);
        assert_eq!(r.length(), 10.0);
        assert_eq!(r.width(), 5.0);
        assert_eq!(r.center(), [12, 15]); // 12.5 truncated
                                          // Edge pointing up-right (row decreasing): positive angle.
        let r = GraspRect {
            points: [[10.0, 10.0], [0.0, 20.0], [5.0, 25.0], [15.0, 15.0]],
        };
        assert!((r.angle() - PI / 4.0).abs() < 1e-12);
        // An edge pointing left maps into [-pi/2, pi/2): angle pi -> 0.
        let r = GraspRect {
            points: [[10.0, 20.0], [10.0, 10.0], [15.0, 10.0], [15.0, 20.0]],
        };
        assert_eq!(r.angle(), 0.0);
        // Straight down: atan2(-dy, 0) = -pi/2 -> stays -pi/2; straight up pi/2 -> -pi/2.
        let up = GraspRect {
            points: [[20.0, 0.0], [10.0, 0.0], [10.0, 5.0], [20.0, 5.0]],
        };
        assert!((up.angle() + FRAC_PI_2).abs() < 1e-12);
        let neg = GraspRect {
            points: [[-3.0, -3.0], [-3.0, -1.0], [-2.0, -1.0], [-2.0, -3.0]],
        };
        assert_eq!(neg.center(), [-2, -2]); // -2.5 truncated towards zero
    }
}
