//! 2-D shapes extruded into vertical prisms, and the ray tests the renderer and the
//! free-space rasteriser need.

use super::Point2;
use serde::{Deserialize, Serialize};

/// A footprint on the floor plane.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Shape {
    /// A rectangle centred at `center` with half extents along its own axes, rotated by
    /// `yaw` (CCW). Axis-aligned boxes have yaw 0.
    Box {
        center: Point2,
        half_x: f64,
        half_y: f64,
        yaw: f64,
    },
    /// A disc (cylinders: plants, lamps, office chairs).
    Circle { center: Point2, radius: f64 },
}

impl Shape {
    /// An axis-aligned rectangle from its corners (any order).
    pub fn aabb(x0: f64, y0: f64, x1: f64, y1: f64) -> Shape {
        Shape::Box {
            center: Point2::new((x0 + x1) / 2.0, (y0 + y1) / 2.0),
            half_x: (x1 - x0).abs() / 2.0,
            half_y: (y1 - y0).abs() / 2.0,
            yaw: 0.0,
        }
    }

    pub fn center(&self) -> Point2 {
        match *self {
            Shape::Box { center, .. } | Shape::Circle { center, .. } => center,
        }
    }

    /// Axis-aligned bounds `(x0, y0, x1, y1)`.
    pub fn bounds(&self) -> (f64, f64, f64, f64) {
        match *self {
            Shape::Box {
                center,
                half_x,
                half_y,
                yaw,
            } => {
                let (s, c) = yaw.sin_cos();
                let ex = (half_x * c).abs() + (half_y * s).abs();
                let ey = (half_x * s).abs() + (half_y * c).abs();
                (center.x - ex, center.y - ey, center.x + ex, center.y + ey)
            }
            Shape::Circle { center, radius } => (
                center.x - radius,
                center.y - radius,
                center.x + radius,
                center.y + radius,
            ),
        }
    }

    /// Euclidean distance from `p` to the shape (0 inside).
    pub fn distance_to(&self, p: Point2) -> f64 {
        match *self {
            Shape::Box {
                center,
                half_x,
                half_y,
                yaw,
            } => {
                let (s, c) = yaw.sin_cos();
                let dx = p.x - center.x;
                let dy = p.y - center.y;
                let lx = dx * c + dy * s;
                let ly = -dx * s + dy * c;
                let ox = (lx.abs() - half_x).max(0.0);
                let oy = (ly.abs() - half_y).max(0.0);
                ox.hypot(oy)
            }
            Shape::Circle { center, radius } => (p.distance(center) - radius).max(0.0),
        }
    }

    pub fn contains(&self, p: Point2) -> bool {
        match *self {
            Shape::Box {
                center,
                half_x,
                half_y,
                yaw,
            } => {
                let (s, c) = yaw.sin_cos();
                let dx = p.x - center.x;
                let dy = p.y - center.y;
                (dx * c + dy * s).abs() <= half_x && (-dx * s + dy * c).abs() <= half_y
            }
            Shape::Circle { center, radius } => p.distance(center) <= radius,
        }
    }

    /// Intersects the 2-D ray `o + s·d` (d need not be unit length) with the shape.
    /// Returns the entry and exit parameters and the outward normal at the entry
    /// (meaningless when the ray starts inside, where `s_in` < 0).
    pub fn ray_interval(&self, o: Point2, d: Point2) -> Option<(f64, f64, Point2)> {
        match *self {
            Shape::Box {
                center,
                half_x,
                half_y,
                yaw,
            } => {
                let (s, c) = yaw.sin_cos();
                // Local frame of the box: slab test on both axes.
                let ox = (o.x - center.x) * c + (o.y - center.y) * s;
                let oy = -(o.x - center.x) * s + (o.y - center.y) * c;
                let dx = d.x * c + d.y * s;
                let dy = -d.x * s + d.y * c;
                let mut s_in = f64::NEG_INFINITY;
                let mut s_out = f64::INFINITY;
                let mut normal_local = (0.0, 0.0);
                for (oo, dd, h, axis) in [(ox, dx, half_x, 0), (oy, dy, half_y, 1)] {
                    if dd.abs() < 1e-12 {
                        if oo.abs() > h {
                            return None;
                        }
                        continue;
                    }
                    let t1 = (-h - oo) / dd;
                    let t2 = (h - oo) / dd;
                    let (near, far, sign) = if t1 < t2 {
                        (t1, t2, -1.0)
                    } else {
                        (t2, t1, 1.0)
                    };
                    if near > s_in {
                        s_in = near;
                        normal_local = if axis == 0 { (sign, 0.0) } else { (0.0, sign) };
                    }
                    s_out = s_out.min(far);
                }
                if s_in > s_out || s_out < 0.0 {
                    return None;
                }
                let n = Point2::new(
                    normal_local.0 * c - normal_local.1 * s,
                    normal_local.0 * s + normal_local.1 * c,
                );
                Some((s_in, s_out, n))
            }
            Shape::Circle { center, radius } => {
                let fx = o.x - center.x;
                let fy = o.y - center.y;
                let a = d.x * d.x + d.y * d.y;
                if a < 1e-24 {
                    return None;
                }
                let b = 2.0 * (fx * d.x + fy * d.y);
                let cc = fx * fx + fy * fy - radius * radius;
                let disc = b * b - 4.0 * a * cc;
                if disc < 0.0 {
                    return None;
                }
                let sq = disc.sqrt();
                let s_in = (-b - sq) / (2.0 * a);
                let s_out = (-b + sq) / (2.0 * a);
                if s_out < 0.0 {
                    return None;
                }
                let hx = o.x + s_in * d.x - center.x;
                let hy = o.y + s_in * d.y - center.y;
                let len = hx.hypot(hy).max(1e-12);
                Some((s_in, s_out, Point2::new(hx / len, hy / len)))
            }
        }
    }
}

/// A vertical prism: a footprint extruded from `z0` to `z1` metres above the floor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Prism {
    pub shape: Shape,
    pub z0: f64,
    pub z1: f64,
    /// The scene object this prism belongs to (per-pixel ids).
    pub object_id: u32,
    pub color: [u8; 3],
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    #[test]
    fn box_ray_hits_near_face_with_outward_normal() {
        let b = Shape::aabb(2.0, -1.0, 3.0, 1.0);
        let (s_in, s_out, n) = b
            .ray_interval(Point2::new(0.0, 0.0), Point2::new(1.0, 0.0))
            .unwrap();
        assert!((s_in - 2.0).abs() < 1e-9 && (s_out - 3.0).abs() < 1e-9);
        assert!((n.x + 1.0).abs() < 1e-9 && n.y.abs() < 1e-9);
        assert!(
            b.ray_interval(Point2::new(0.0, 0.0), Point2::new(-1.0, 0.0))
                .is_none()
        );
    }

    #[test]
    fn rotated_box_and_circle_distances() {
        let b = Shape::Box {
            center: Point2::new(0.0, 0.0),
            half_x: 1.0,
            half_y: 0.5,
            yaw: std::f64::consts::FRAC_PI_2,
        };
        // Rotated 90°: long axis along y.
        assert!(b.contains(Point2::new(0.0, 0.9)));
        assert!(!b.contains(Point2::new(0.9, 0.0)));
        assert!((b.distance_to(Point2::new(1.5, 0.0)) - 1.0).abs() < 1e-9);
        let c = Shape::Circle {
            center: Point2::new(1.0, 1.0),
            radius: 0.5,
        };
        assert!((c.distance_to(Point2::new(3.0, 1.0)) - 1.5).abs() < 1e-9);
        let (s_in, _, n) = c
            .ray_interval(Point2::new(1.0, -2.0), Point2::new(0.0, 2.0))
            .unwrap();
        assert!((s_in - 1.25).abs() < 1e-9);
        assert!((n.y + 1.0).abs() < 1e-9);
    }
}
