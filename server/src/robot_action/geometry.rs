//! Camera geometry: intrinsics, mounting, pixel ↔ world, target pixel and depth selection.
//!
//! Frames (ARCHITECTURE.md §3): world and robot base follow ROS REP 103 (x forward, y left, z up,
//! yaw counter-clockwise from x); the camera optical frame has z forward, x right, y down.
//! Pixel coordinates are continuous: pixel (column i, row j) covers [i, i+1) × [j, j+1), so
//! its centre is (i + 0.5, j + 0.5) and an image spans [0, width] × [0, height].
//!
//! A camera is mounted on the base at `mount_height` above the floor, `mount_offset`
//! (forward, left) from the base origin, turned by `yaw_offset` (the named view: front 0,
//! left +π/2, back π, right −π/2) and tilted down by `pitch` (positive = looking down).

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Pinhole intrinsics in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Focal length along x (pixels).
    pub fx: f64,
    /// Focal length along y (pixels).
    pub fy: f64,
    /// Principal point x (continuous pixel coordinates).
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
}

impl Intrinsics {
    /// From explicit values.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Self { fx, fy, cx, cy }
    }

    /// From the horizontal field of view (radians) and image size, square pixels, principal
    /// point at the image centre (Habitat's convention).
    pub fn from_hfov(hfov: f64, width: u32, height: u32) -> Self {
        let f = f64::from(width) / 2.0 / (hfov / 2.0).tan();
        Self {
            fx: f,
            fy: f,
            cx: f64::from(width) / 2.0,
            cy: f64::from(height) / 2.0,
        }
    }

    /// The same camera at another resolution (both axes scaled).
    pub fn scaled(&self, sx: f64, sy: f64) -> Self {
        Self {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
        }
    }
}

/// What a depth value measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum DepthSemantics {
    /// Distance along the optical axis (Habitat, most RGB-D cameras).
    #[default]
    ZDepth,
    /// Euclidean distance along the pixel's ray (some simulators, lidars).
    RayDistance,
}

/// A mounted depth camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraModel {
    /// Intrinsics at `width` × `height`.
    pub intrinsics: Intrinsics,
    /// Image width (pixels).
    pub width: u32,
    /// Image height (pixels).
    pub height: u32,
    /// Optical centre height above the floor (m).
    pub mount_height: f64,
    /// Optical centre offset from the base origin, (forward, left) in metres.
    pub mount_offset: [f64; 2],
    /// Yaw of the view relative to the robot heading (rad, CCW).
    pub yaw_offset: f64,
    /// Downward tilt (rad; positive looks down).
    pub pitch: f64,
    /// Depth semantics.
    pub depth: DepthSemantics,
    /// Nearest valid depth (m).
    pub min_depth: f64,
    /// Farthest valid depth, also the fallback range limit (m).
    pub max_depth: f64,
}

impl CameraModel {
    /// The R2R-CE camera: 640×480, HFOV 90°, 0.88 m high, z-depth 0.5–5 m, looking along
    /// `yaw_offset`.
    pub fn r2r(yaw_offset: f64) -> Self {
        Self {
            intrinsics: Intrinsics::from_hfov(90f64.to_radians(), 640, 480),
            width: 640,
            height: 480,
            mount_height: 0.88,
            mount_offset: [0.0, 0.0],
            yaw_offset,
            pitch: 0.0,
            depth: DepthSemantics::ZDepth,
            min_depth: 0.5,
            max_depth: 5.0,
        }
    }

    /// Whether a raw depth value is usable.
    #[inline]
    pub fn valid_depth(&self, d: f32) -> bool {
        let d = f64::from(d);
        d.is_finite() && d > 0.0 && d >= self.min_depth && d <= self.max_depth
    }

    /// Camera optical frame → robot base frame.
    pub fn base_from_camera(&self) -> Isometry3<f64> {
        // Optical axes expressed in the base frame: x_c → −y_b, y_c → −z_b, z_c → x_b.
        let optical = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        let optical = Rotation3::from_matrix_unchecked(optical);
        let mount = Rotation3::from_axis_angle(&Vector3::z_axis(), self.yaw_offset)
            * Rotation3::from_axis_angle(&Vector3::y_axis(), self.pitch);
        let rot = UnitQuaternion::from_rotation_matrix(&(mount * optical));
        Isometry3::from_parts(
            Translation3::new(
                self.mount_offset[0],
                self.mount_offset[1],
                self.mount_height,
            ),
            rot,
        )
    }

    /// Camera optical frame → world, for a robot at `pose` (floor at z = 0).
    pub fn world_from_camera(&self, pose: &Pose2) -> Isometry3<f64> {
        pose.world_from_base() * self.base_from_camera()
    }

    /// Point in the camera frame for pixel (u, v) (continuous) and a depth value of this
    /// camera's semantics.
    pub fn unproject_camera(&self, u: f64, v: f64, depth: f64) -> Point3<f64> {
        let k = &self.intrinsics;
        let ray = Vector3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0);
        let ray = match self.depth {
            DepthSemantics::ZDepth => ray,
            DepthSemantics::RayDistance => ray / ray.norm(),
        };
        Point3::from(ray * depth)
    }

    /// World point for pixel (u, v) with `depth`, robot at `pose`.
    pub fn unproject(&self, pose: &Pose2, u: f64, v: f64, depth: f64) -> Point3<f64> {
        self.world_from_camera(pose) * self.unproject_camera(u, v, depth)
    }

    /// Pixel (u, v) and depth (of this camera's semantics) of a world point; `None` if the
    /// point is behind the camera.
    pub fn project(&self, pose: &Pose2, world: &Point3<f64>) -> Option<(f64, f64, f64)> {
        let p = self.world_from_camera(pose).inverse_transform_point(world);
        if p.z <= 1e-9 {
            return None;
        }
        let k = &self.intrinsics;
        let u = k.fx * p.x / p.z + k.cx;
        let v = k.fy * p.y / p.z + k.cy;
        let depth = match self.depth {
            DepthSemantics::ZDepth => p.z,
            DepthSemantics::RayDistance => p.coords.norm(),
        };
        Some((u, v, depth))
    }
}

/// Robot pose on the floor plane.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose2 {
    /// Forward (m).
    pub x: f64,
    /// Left (m).
    pub y: f64,
    /// Heading (rad, CCW from x).
    pub yaw: f64,
}

impl Pose2 {
    /// A pose.
    pub fn new(x: f64, y: f64, yaw: f64) -> Self {
        Self { x, y, yaw }
    }

    /// Robot base → world.
    pub fn world_from_base(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(self.x, self.y, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw),
        )
    }

    /// Distance on the floor to a point.
    pub fn distance_to(&self, p: [f64; 2]) -> f64 {
        (p[0] - self.x).hypot(p[1] - self.y)
    }

    /// Bearing of a point relative to the heading, in (−π, π].
    pub fn bearing_to(&self, p: [f64; 2]) -> f64 {
        wrap_angle((p[1] - self.y).atan2(p[0] - self.x) - self.yaw)
    }
}

/// Wraps an angle into (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let mut a = a % std::f64::consts::TAU;
    if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    } else if a <= -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    }
    a
}

/// Depth image in metres, row-major. 0, NaN or outside the camera's range = invalid.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct DepthImage {
    /// Width (pixels).
    pub width: u32,
    /// Height (pixels).
    pub height: u32,
    /// width × height values.
    pub data: Vec<f32>,
}

/// Geometry input errors.
#[derive(Debug, Error, PartialEq)]
pub enum GeometryError {
    /// Depth buffer length does not match its declared size.
    #[error("depth image has {actual} values, expected {width}×{height}")]
    DepthSize {
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
        /// Values present.
        actual: usize,
    },
    /// Depth image size differs from the camera's.
    #[error("depth image is {image_w}×{image_h} but the camera is {cam_w}×{cam_h}")]
    CameraSize {
        /// Image width.
        image_w: u32,
        /// Image height.
        image_h: u32,
        /// Camera width.
        cam_w: u32,
        /// Camera height.
        cam_h: u32,
    },
    /// A bounding box is empty, not finite, or outside the image.
    #[error("bounding box {0:?} is empty or outside the image")]
    BadBox([f64; 4]),
}

impl DepthImage {
    /// A checked image.
    pub fn new(width: u32, height: u32, data: Vec<f32>) -> Result<Self, GeometryError> {
        let img = Self {
            width,
            height,
            data,
        };
        img.check()?;
        Ok(img)
    }

    /// From uint16 millimetres (0 = invalid), the other depth encoding of ARCHITECTURE.md §3.
    pub fn from_millimetres(width: u32, height: u32, mm: &[u16]) -> Result<Self, GeometryError> {
        Self::new(
            width,
            height,
            mm.iter().map(|&v| f32::from(v) / 1000.0).collect(),
        )
    }

    /// Checks that the buffer matches the declared size.
    pub fn check(&self) -> Result<(), GeometryError> {
        if self.data.len() != self.width as usize * self.height as usize {
            return Err(GeometryError::DepthSize {
                width: self.width,
                height: self.height,
                actual: self.data.len(),
            });
        }
        Ok(())
    }

    /// Checks buffer size and that it matches `camera`.
    pub fn check_for(&self, camera: &CameraModel) -> Result<(), GeometryError> {
        self.check()?;
        if self.width != camera.width || self.height != camera.height {
            return Err(GeometryError::CameraSize {
                image_w: self.width,
                image_h: self.height,
                cam_w: camera.width,
                cam_h: camera.height,
            });
        }
        Ok(())
    }

    /// Raw value at (col, row), `None` outside.
    #[inline]
    pub fn get(&self, col: u32, row: u32) -> Option<f32> {
        if col >= self.width || row >= self.height {
            return None;
        }
        self.data
            .get(row as usize * self.width as usize + col as usize)
            .copied()
    }
}

/// Bounding box in pixels of the original image: `[x1, y1, x2, y2]`, x1 < x2, y1 < y2.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BoundingBox {
    /// Left.
    pub x1: f64,
    /// Top.
    pub y1: f64,
    /// Right.
    pub x2: f64,
    /// Bottom.
    pub y2: f64,
}

impl BoundingBox {
    /// A box; coordinates are reordered if swapped.
    pub fn new(x1: f64, y1: f64, x2: f64, y2: f64) -> Self {
        Self {
            x1: x1.min(x2),
            y1: y1.min(y2),
            x2: x1.max(x2),
            y2: y1.max(y2),
        }
    }

    /// The box clipped to a `width` × `height` image; error if nothing remains.
    pub fn clipped(&self, width: u32, height: u32) -> Result<Self, GeometryError> {
        let all = [self.x1, self.y1, self.x2, self.y2];
        if all.iter().any(|v| !v.is_finite()) {
            return Err(GeometryError::BadBox(all));
        }
        let (w, h) = (f64::from(width), f64::from(height));
        let b = Self::new(
            self.x1.clamp(0.0, w),
            self.y1.clamp(0.0, h),
            self.x2.clamp(0.0, w),
            self.y2.clamp(0.0, h),
        );
        if b.x2 - b.x1 <= 0.0 || b.y2 - b.y1 <= 0.0 {
            return Err(GeometryError::BadBox(all));
        }
        Ok(b)
    }
}

/// Which pixel (and depth) of a box stands for the target (the paper's ablation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum PixelSelection {
    /// Bottom-centre ((x1+x2)/2, y2): where the object meets the floor (paper's best).
    #[default]
    BottomCentre,
    /// The box centre, standing for a point emitted by the model.
    ModelPoint,
    /// The box centre with the median of all valid depths inside the box.
    BoxMedianDepth,
}

/// A pixel and the depth chosen for it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PixelDepth {
    /// Continuous pixel x.
    pub u: f64,
    /// Continuous pixel y.
    pub v: f64,
    /// Depth (m, camera semantics).
    pub depth: f64,
    /// Whether no valid depth was found and the range limit was used.
    pub range_fallback: bool,
}

/// Median of valid depths in the square window around (col, row), widening 3, 5, 7, 9;
/// `None` if none is valid.
pub fn window_median_depth(
    camera: &CameraModel,
    depth: &DepthImage,
    col: u32,
    row: u32,
) -> Option<f64> {
    let mut vals: Vec<f32> = Vec::with_capacity(81);
    for half in 1..=4i64 {
        vals.clear();
        for dy in -half..=half {
            for dx in -half..=half {
                let (c, r) = (i64::from(col) + dx, i64::from(row) + dy);
                if c < 0 || r < 0 {
                    continue;
                }
                if let Some(d) = depth.get(c as u32, r as u32)
                    && camera.valid_depth(d)
                {
                    vals.push(d);
                }
            }
        }
        if !vals.is_empty() {
            return Some(median(&mut vals));
        }
    }
    None
}

fn median(vals: &mut [f32]) -> f64 {
    vals.sort_by(f32::total_cmp);
    let n = vals.len();
    let hi = vals.get(n / 2).copied().unwrap_or(0.0);
    if n % 2 == 1 {
        f64::from(hi)
    } else {
        let lo = vals.get(n / 2 - 1).copied().unwrap_or(hi);
        (f64::from(lo) + f64::from(hi)) / 2.0
    }
}

/// Pixel index holding a continuous coordinate; the far edge maps to the last pixel.
fn pixel_index(coord: f64, size: u32) -> u32 {
    let i = coord.floor();
    if i < 0.0 {
        0
    } else {
        (i as u32).min(size.saturating_sub(1))
    }
}

/// Picks the target pixel of `bbox` and its depth; no valid depth → the range limit.
pub fn select_pixel(
    camera: &CameraModel,
    depth: &DepthImage,
    bbox: &BoundingBox,
    selection: PixelSelection,
) -> Result<PixelDepth, GeometryError> {
    depth.check_for(camera)?;
    let b = bbox.clipped(depth.width, depth.height)?;
    let (u, v) = match selection {
        PixelSelection::BottomCentre => ((b.x1 + b.x2) / 2.0, b.y2),
        PixelSelection::ModelPoint | PixelSelection::BoxMedianDepth => {
            ((b.x1 + b.x2) / 2.0, (b.y1 + b.y2) / 2.0)
        }
    };
    // The bottom edge y2 lies on the boundary of the last row inside the box.
    let col = pixel_index(u, depth.width);
    let row = if v >= f64::from(depth.height) {
        depth.height.saturating_sub(1)
    } else if selection == PixelSelection::BottomCentre {
        pixel_index(v - 0.5, depth.height)
    } else {
        pixel_index(v, depth.height)
    };
    let found = match selection {
        PixelSelection::BoxMedianDepth => box_median_depth(camera, depth, &b),
        _ => window_median_depth(camera, depth, col, row),
    };
    Ok(match found {
        Some(d) => PixelDepth {
            u,
            v,
            depth: d,
            range_fallback: false,
        },
        None => PixelDepth {
            u,
            v,
            depth: camera.max_depth,
            range_fallback: true,
        },
    })
}

fn box_median_depth(camera: &CameraModel, depth: &DepthImage, b: &BoundingBox) -> Option<f64> {
    let (c0, c1) = (
        pixel_index(b.x1, depth.width),
        pixel_index(b.x2 - 1e-9, depth.width),
    );
    let (r0, r1) = (
        pixel_index(b.y1, depth.height),
        pixel_index(b.y2 - 1e-9, depth.height),
    );
    let mut vals = Vec::new();
    for r in r0..=r1 {
        for c in c0..=c1 {
            if let Some(d) = depth.get(c, r)
                && camera.valid_depth(d)
            {
                vals.push(d);
            }
        }
    }
    if vals.is_empty() {
        None
    } else {
        Some(median(&mut vals))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng, rngs::StdRng};

    #[test]
    fn hfov_intrinsics() {
        let k = Intrinsics::from_hfov(90f64.to_radians(), 640, 480);
        assert!((k.fx - 320.0).abs() < 1e-9);
        assert!((k.cy - 240.0).abs() < 1e-9);
    }

    #[test]
    fn centre_pixel_of_front_camera_looks_forward() {
        let cam = CameraModel::r2r(0.0);
        let p = cam.unproject(&Pose2::default(), 320.0, 240.0, 2.0);
        assert!((p.x - 2.0).abs() < 1e-9 && p.y.abs() < 1e-9 && (p.z - 0.88).abs() < 1e-9);
        // Right of centre is −y (right) in REP 103; below centre is lower.
        let q = cam.unproject(&Pose2::default(), 480.0, 400.0, 2.0);
        assert!(q.y < 0.0 && q.z < 0.88);
        // The left view looks along +y.
        let left = CameraModel::r2r(std::f64::consts::FRAC_PI_2);
        let l = left.unproject(&Pose2::default(), 320.0, 240.0, 2.0);
        assert!(l.x.abs() < 1e-9 && (l.y - 2.0).abs() < 1e-9);
        // A robot turned left by 90° with a front camera sees the same.
        let r = cam.unproject(
            &Pose2::new(1.0, 0.0, std::f64::consts::FRAC_PI_2),
            320.0,
            240.0,
            2.0,
        );
        assert!((r.x - 1.0).abs() < 1e-9 && (r.y - 2.0).abs() < 1e-9);
    }

    #[test]
    fn positive_pitch_looks_down() {
        let mut cam = CameraModel::r2r(0.0);
        cam.pitch = 0.3;
        let p = cam.unproject(&Pose2::default(), 320.0, 240.0, 1.0);
        assert!(p.z < 0.88);
    }

    #[test]
    fn ray_distance_depth_is_euclidean() {
        let mut cam = CameraModel::r2r(0.0);
        cam.depth = DepthSemantics::RayDistance;
        let c = cam.unproject_camera(600.0, 50.0, 3.0);
        assert!((c.coords.norm() - 3.0).abs() < 1e-9);
        cam.depth = DepthSemantics::ZDepth;
        let z = cam.unproject_camera(600.0, 50.0, 3.0);
        assert!((z.z - 3.0).abs() < 1e-9);
    }

    #[test]
    fn project_unproject_round_trip_random() {
        let mut rng = StdRng::seed_from_u64(42);
        for _ in 0..2000 {
            let w = rng.random_range(64..1280u32);
            let h = rng.random_range(48..960u32);
            let k = if rng.random_bool(0.5) {
                Intrinsics::from_hfov(rng.random_range(0.6..2.2), w, h)
            } else {
                Intrinsics::new(
                    rng.random_range(100.0..1500.0),
                    rng.random_range(100.0..1500.0),
                    rng.random_range(0.3..0.7) * f64::from(w),
                    rng.random_range(0.3..0.7) * f64::from(h),
                )
            };
            let cam = CameraModel {
                intrinsics: k,
                width: w,
                height: h,
                mount_height: rng.random_range(0.2..1.8),
                mount_offset: [rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3)],
                yaw_offset: rng.random_range(-3.2..3.2),
                pitch: rng.random_range(-0.5..0.5),
                depth: if rng.random_bool(0.5) {
                    DepthSemantics::ZDepth
                } else {
                    DepthSemantics::RayDistance
                },
                min_depth: 0.1,
                max_depth: 10.0,
            };
            let pose = Pose2::new(
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
                rng.random_range(-3.2..3.2),
            );
            // Random pixel and depth → world → pixel → world.
            let u = rng.random_range(0.0..f64::from(w));
            let v = rng.random_range(0.0..f64::from(h));
            let d = rng.random_range(0.2..9.0);
            let world = cam.unproject(&pose, u, v, d);
            let (u2, v2, d2) = cam.project(&pose, &world).unwrap();
            let back = cam.unproject(&pose, u2, v2, d2);
            assert!(
                (back - world).norm() < 0.01,
                "round trip off by {}",
                (back - world).norm()
            );
            assert!((u2 - u).abs() < 1e-6 && (v2 - v).abs() < 1e-6);
        }
    }

    fn flat(w: u32, h: u32, v: f32) -> DepthImage {
        DepthImage::new(w, h, vec![v; (w * h) as usize]).unwrap()
    }

    #[test]
    fn window_median_widens_and_falls_back() {
        let mut cam = CameraModel::r2r(0.0);
        cam.width = 20;
        cam.height = 20;
        let mut img = flat(20, 20, 0.0);
        // One valid value 3 pixels away: found only by the 7×7 window.
        img.data[10 * 20 + 13] = 2.5;
        assert_eq!(window_median_depth(&cam, &img, 10, 10), Some(2.5));
        // Values in the 3×3 window win over farther ones.
        img.data[11 * 20 + 10] = 1.0;
        img.data[9 * 20 + 10] = 3.0;
        img.data[10 * 20 + 11] = f32::NAN;
        assert_eq!(window_median_depth(&cam, &img, 10, 10), Some(2.0));
        // Out-of-range values are invalid → fallback to the range limit.
        let far = flat(20, 20, 7.0);
        let b = BoundingBox::new(5.0, 5.0, 15.0, 15.0);
        let pd = select_pixel(&cam, &far, &b, PixelSelection::BottomCentre).unwrap();
        assert!(pd.range_fallback);
        assert_eq!(pd.depth, 5.0);
    }

    #[test]
    fn pixel_selection_variants() {
        let mut cam = CameraModel::r2r(0.0);
        cam.width = 40;
        cam.height = 40;
        let mut img = flat(40, 40, 4.0);
        for r in 30..40 {
            for c in 0..40 {
                img.data[r * 40 + c] = 1.5;
            }
        }
        let b = BoundingBox::new(10.0, 10.0, 30.0, 34.0);
        let bc = select_pixel(&cam, &img, &b, PixelSelection::BottomCentre).unwrap();
        assert_eq!((bc.u, bc.v, bc.depth), (20.0, 34.0, 1.5));
        let mp = select_pixel(&cam, &img, &b, PixelSelection::ModelPoint).unwrap();
        assert_eq!((mp.u, mp.v, mp.depth), (20.0, 22.0, 4.0));
        let md = select_pixel(&cam, &img, &b, PixelSelection::BoxMedianDepth).unwrap();
        assert_eq!(md.depth, 4.0); // 20 of 24 rows are at 4.0
        assert!(
            select_pixel(
                &cam,
                &img,
                &BoundingBox::new(50.0, 50.0, 60.0, 60.0),
                PixelSelection::BottomCentre
            )
            .is_err()
        );
        let bad = DepthImage {
            width: 40,
            height: 40,
            data: vec![1.0; 3],
        };
        assert!(select_pixel(&cam, &bad, &b, PixelSelection::BottomCentre).is_err());
    }

    #[test]
    fn millimetre_depth() {
        let img = DepthImage::from_millimetres(2, 1, &[0, 1500]).unwrap();
        assert_eq!(img.data, vec![0.0, 1.5]);
        assert!(DepthImage::from_millimetres(2, 2, &[1, 2, 3]).is_err());
    }

    #[test]
    fn wrap_angle_range() {
        for a in [-10.0, -3.2, 0.0, 3.15, 7.0, std::f64::consts::PI] {
            let w = wrap_angle(a);
            assert!(w > -std::f64::consts::PI - 1e-12 && w <= std::f64::consts::PI + 1e-12);
            assert!(
                ((w - a) / std::f64::consts::TAU).fract().abs() < 1e-9
                    || ((w - a) / std::f64::consts::TAU).fract().abs() > 1.0 - 1e-9
            );
        }
    }
}
