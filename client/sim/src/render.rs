//! RGB-D + object-id rendering by casting one 2-D ray per image column.
//!
//! Pinhole model (the server's unprojection convention): `fx = fy = (w/2)/tan(hfov/2)`,
//! `cx = w/2`, `cy = h/2`, and pixel `(u, v)` (integer indices) looks along the camera-frame
//! ray `((u − cx)/fx, (v − cy)/fy, 1)`. Depth is z-depth in metres (distance along the
//! optical axis), 0 where nothing is within `max_depth_m`.
//!
//! Without pitch, every pixel of a column sees along the same vertical plane, so the column's
//! 2-D ray is intersected with every prism once and each row picks the first prism whose
//! height range it crosses (side, top or bottom face), else the floor or the ceiling. With
//! pitch the horizontal direction varies along the column, so each pixel casts its own ray
//! (slower; the default rig has no pitch).

use super::geometry::{Prism, Shape};
use super::scene::{CEILING_ID, FLOOR_ID, NO_HIT_ID, Scene};
use super::{Point2, Pose};
use serde::{Deserialize, Serialize};

/// One camera of a rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraSpec {
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub hfov_rad: f64,
    /// Optical centre height above the floor, metres.
    pub mount_height_m: f64,
    /// View yaw relative to the robot heading, radians CCW.
    pub yaw_offset_rad: f64,
    /// Downward tilt of the optical axis, radians (positive looks down).
    pub pitch_rad: f64,
    /// Depth beyond this is reported as 0 (no return).
    pub max_depth_m: f64,
}

impl CameraSpec {
    /// A 640×480, 90° camera 0.88 m high looking `yaw_offset_rad` from the heading.
    pub fn new(name: &str, yaw_offset_rad: f64) -> CameraSpec {
        CameraSpec {
            name: name.to_string(),
            width: 640,
            height: 480,
            hfov_rad: std::f64::consts::FRAC_PI_2,
            mount_height_m: 0.88,
            yaw_offset_rad,
            pitch_rad: 0.0,
            max_depth_m: 10.0,
        }
    }

    /// `(fx, fy, cx, cy)` in pixels.
    pub fn intrinsics(&self) -> (f64, f64, f64, f64) {
        let fx = (self.width as f64 / 2.0) / (self.hfov_rad / 2.0).tan();
        (fx, fx, self.width as f64 / 2.0, self.height as f64 / 2.0)
    }

    /// The world heading of the optical axis for a robot pose.
    pub fn heading(&self, pose: Pose) -> f64 {
        pose.yaw + self.yaw_offset_rad
    }

    /// Projects a world point (metres, z up) into pixel coordinates `(u, v)` and its z-depth.
    /// None when behind the camera.
    pub fn project(&self, pose: Pose, p: Point2, z: f64) -> Option<(f64, f64, f64)> {
        let (fx, fy, cx, cy) = self.intrinsics();
        let th = self.heading(pose);
        let (s, c) = th.sin_cos();
        let dx = p.x - pose.x;
        let dy = p.y - pose.y;
        let fwd = dx * c + dy * s;
        let right = dx * s - dy * c;
        let down = self.mount_height_m - z;
        let (sp, cp) = self.pitch_rad.sin_cos();
        // Camera frame: z forward (tilted down by pitch), y down.
        let zc = fwd * cp + down * sp;
        let yc = -fwd * sp + down * cp;
        if zc <= 1e-9 {
            return None;
        }
        Some((cx + fx * right / zc, cy + fy * yc / zc, zc))
    }

    /// Unprojects pixel `(u, v)` with z-depth `depth` into the world: `(x, y, z)`.
    pub fn unproject(&self, pose: Pose, u: f64, v: f64, depth: f64) -> (f64, f64, f64) {
        let (fx, fy, cx, cy) = self.intrinsics();
        let xc = (u - cx) / fx * depth;
        let yc = (v - cy) / fy * depth;
        let zc = depth;
        let (sp, cp) = self.pitch_rad.sin_cos();
        let fwd = zc * cp - yc * sp;
        let down = zc * sp + yc * cp;
        let th = self.heading(pose);
        let (s, c) = th.sin_cos();
        (
            pose.x + fwd * c + xc * s,
            pose.y + fwd * s - xc * c,
            self.mount_height_m - down,
        )
    }
}

/// The cameras a robot carries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rig {
    pub views: Vec<CameraSpec>,
}

impl Rig {
    /// Four cameras 90° apart: front, left, right, back (the method's default observation).
    pub fn four_views() -> Rig {
        use std::f64::consts::{FRAC_PI_2, PI};
        Rig {
            views: vec![
                CameraSpec::new("front", 0.0),
                CameraSpec::new("left", FRAC_PI_2),
                CameraSpec::new("right", -FRAC_PI_2),
                CameraSpec::new("back", PI),
            ],
        }
    }

    /// One forward camera (the standard R2R-CE agent).
    pub fn front_only() -> Rig {
        Rig {
            views: vec![CameraSpec::new("front", 0.0)],
        }
    }

    pub fn view(&self, name: &str) -> Option<&CameraSpec> {
        self.views.iter().find(|v| v.name == name)
    }
}

/// A rendered view: row-major rgb8, float32 z-depth metres (0 = no return), object ids.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
    pub ids: Vec<u32>,
}

impl Frame {
    pub fn new(width: u32, height: u32) -> Frame {
        let n = width as usize * height as usize;
        Frame {
            width,
            height,
            rgb: vec![0; n * 3],
            depth: vec![0.0; n],
            ids: vec![NO_HIT_ID; n],
        }
    }

    pub fn depth_at(&self, u: u32, v: u32) -> Option<f32> {
        if u >= self.width || v >= self.height {
            return None;
        }
        self.depth.get((v * self.width + u) as usize).copied()
    }

    pub fn id_at(&self, u: u32, v: u32) -> Option<u32> {
        if u >= self.width || v >= self.height {
            return None;
        }
        self.ids.get((v * self.width + u) as usize).copied()
    }

    /// Little-endian uint16 millimetres of the depth (the server's DEPTH_U16 encoding, as
    /// RGB-D cameras send it; 0 = no return). Half the bytes of float32, 1 mm resolution.
    pub fn depth_mm_le_bytes(&self) -> Vec<u8> {
        let mut out = vec![0u8; self.depth.len() * 2];
        for (b, d) in out.chunks_exact_mut(2).zip(&self.depth) {
            // Depths are ≥ 0; `as` saturates, and + 0.5 rounds without the libm call.
            let mm = (d * 1000.0 + 0.5) as u16;
            b.copy_from_slice(&mm.to_le_bytes());
        }
        out
    }
}

/// One prism crossed by a column's 2-D ray.
#[derive(Debug, Clone, Copy)]
struct ColumnHit {
    s_in: f64,
    s_out: f64,
    z0: f64,
    z1: f64,
    normal: Point2,
    prism: usize,
}

/// What a single camera ray sees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayHit {
    /// z-depth in metres (not clipped to the range).
    pub depth: f64,
    pub object_id: u32,
    /// Shading factor in (0, 1].
    pub shade: f64,
    pub color: [u8; 3],
}

/// A prism with its trigonometry done once, for the inner loop.
#[derive(Debug, Clone, Copy)]
struct Prepared {
    circle: bool,
    cx: f64,
    cy: f64,
    /// cos/sin of the box yaw; half extents (or radius in `hx`).
    c: f64,
    s: f64,
    hx: f64,
    hy: f64,
    /// Bounding radius.
    reach: f64,
}

impl Prepared {
    fn new(shape: &Shape) -> Prepared {
        match *shape {
            Shape::Box {
                center,
                half_x,
                half_y,
                yaw,
            } => {
                let (s, c) = yaw.sin_cos();
                Prepared {
                    circle: false,
                    cx: center.x,
                    cy: center.y,
                    c,
                    s,
                    hx: half_x,
                    hy: half_y,
                    reach: half_x.hypot(half_y),
                }
            }
            Shape::Circle { center, radius } => Prepared {
                circle: true,
                cx: center.x,
                cy: center.y,
                c: 1.0,
                s: 0.0,
                hx: radius,
                hy: radius,
                reach: radius,
            },
        }
    }

    /// Same contract as [`Shape::ray_interval`].
    #[inline]
    fn ray_interval(&self, o: Point2, d: Point2) -> Option<(f64, f64, Point2)> {
        let (rx, ry) = (o.x - self.cx, o.y - self.cy);
        if self.circle {
            let a = d.x * d.x + d.y * d.y;
            let b = 2.0 * (rx * d.x + ry * d.y);
            let cc = rx * rx + ry * ry - self.hx * self.hx;
            let disc = b * b - 4.0 * a * cc;
            if disc < 0.0 || a < 1e-24 {
                return None;
            }
            let sq = disc.sqrt();
            let s_in = (-b - sq) / (2.0 * a);
            let s_out = (-b + sq) / (2.0 * a);
            if s_out < 0.0 {
                return None;
            }
            let hx = rx + s_in * d.x;
            let hy = ry + s_in * d.y;
            let len = hx.hypot(hy).max(1e-12);
            return Some((s_in, s_out, Point2::new(hx / len, hy / len)));
        }
        let (c, s) = (self.c, self.s);
        let ox = rx * c + ry * s;
        let oy = -rx * s + ry * c;
        let dx = d.x * c + d.y * s;
        let dy = -d.x * s + d.y * c;
        let mut s_in = f64::NEG_INFINITY;
        let mut s_out = f64::INFINITY;
        let mut nl = (0.0, 0.0);
        if dx.abs() < 1e-12 {
            if ox.abs() > self.hx {
                return None;
            }
        } else {
            let inv = 1.0 / dx;
            let t1 = (-self.hx - ox) * inv;
            let t2 = (self.hx - ox) * inv;
            let (near, far, sign) = if t1 < t2 {
                (t1, t2, -1.0)
            } else {
                (t2, t1, 1.0)
            };
            s_in = near;
            nl = (sign, 0.0);
            s_out = far;
        }
        if dy.abs() < 1e-12 {
            if oy.abs() > self.hy {
                return None;
            }
        } else {
            let inv = 1.0 / dy;
            let t1 = (-self.hy - oy) * inv;
            let t2 = (self.hy - oy) * inv;
            let (near, far, sign) = if t1 < t2 {
                (t1, t2, -1.0)
            } else {
                (t2, t1, 1.0)
            };
            if near > s_in {
                s_in = near;
                nl = (0.0, sign);
            }
            s_out = s_out.min(far);
        }
        if s_in > s_out || s_out < 0.0 {
            return None;
        }
        Some((
            s_in,
            s_out,
            Point2::new(nl.0 * c - nl.1 * s, nl.0 * s + nl.1 * c),
        ))
    }
}

/// Reusable buffers for rendering.
#[derive(Debug, Default)]
pub struct Renderer {
    hits: Vec<ColumnHit>,
    prepared: Vec<Prepared>,
    /// Indices of the prisms that can appear in the current frame.
    active: Vec<usize>,
    /// Which scene `prepared` belongs to (address, seed, prism count).
    prepared_for: Option<(usize, u64, usize)>,
    /// Per-row constants of the frame, and the current column's depth buffer: the nearest
    /// start found so far per row and the index (in `hits`) of the surface that gave it.
    rows: Vec<Row>,
    column_best: Vec<f64>,
    column_hit: Vec<u32>,
}

impl Renderer {
    pub fn new() -> Renderer {
        Renderer::default()
    }

    /// Renders `camera` on a robot at `pose` into `frame` (resized as needed).
    pub fn render_into(
        &mut self,
        scene: &Scene,
        pose: Pose,
        camera: &CameraSpec,
        frame: &mut Frame,
    ) {
        if frame.width != camera.width || frame.height != camera.height {
            *frame = Frame::new(camera.width, camera.height);
        }
        let (fx, fy, cx, cy) = camera.intrinsics();
        let (w, h) = (camera.width as usize, camera.height as usize);
        self.prepare(scene);
        self.cull(pose, camera);
        let th = camera.heading(pose);
        let f = Point2::new(th.cos(), th.sin());
        let r = Point2::new(th.sin(), -th.cos());
        let o = pose.position();
        let hc = camera.mount_height_m;
        let (sp, cp) = camera.pitch_rad.sin_cos();
        let max_d = camera.max_depth_m;
        if camera.pitch_rad == 0.0 {
            // Column by column: each surface the column's ray crosses is tested only on the
            // rows it can cover, against a per-row depth buffer. The tests are exactly those
            // of `shade_row`, in the same order, so a pixel gets the same surface either way
            // (`cast_pixel` checks it). Column-major writes stay in cache: one column touches
            // 3·h cache lines, shared with the next ~16 columns.
            self.rows.clear();
            self.rows
                .extend((0..h).map(|v| Row::new(scene, hc, (v as f64 - cy) / fy)));
            let wall_h = scene.wall_height();
            for u in 0..w {
                let a = (u as f64 - cx) / fx;
                let d = Point2::new(f.x + a * r.x, f.y + a * r.y);
                let inv_len = 1.0 / d.x.hypot(d.y).max(1e-12);
                self.cast_column(scene, o, d);
                self.column_best.clear();
                self.column_best
                    .extend(self.rows.iter().map(|row| row.vertical.0));
                self.column_hit.clear();
                self.column_hit.resize(h, u32::MAX);
                for (k, hit) in self.hits.iter().enumerate() {
                    let (v0, v1) = hit_rows(hit, hc, cy, fy, h);
                    let rows = self.rows.get(v0..v1).unwrap_or(&[]);
                    let best = self.column_best.get_mut(v0..v1).unwrap_or(&mut []);
                    let idx = self.column_hit.get_mut(v0..v1).unwrap_or(&mut []);
                    for ((row, best), idx) in rows.iter().zip(best).zip(idx) {
                        if let Some(start) = hit_start(hit, row)
                            && start < *best
                        {
                            *best = start;
                            *idx = k as u32;
                        }
                    }
                    // A full-height surface in front hides everything behind it.
                    if hit.s_in >= 0.0 && hit.z0 <= 0.0 && hit.z1 >= wall_h {
                        break;
                    }
                }
                for v in 0..h {
                    let (Some(row), Some(&best), Some(&k)) = (
                        self.rows.get(v),
                        self.column_best.get(v),
                        self.column_hit.get(v),
                    ) else {
                        continue;
                    };
                    let face = self.hits.get(k as usize).map(|hit| {
                        let side = best <= hit.s_in + 1e-9 && hit.s_in >= 0.0;
                        (hit.prism, side.then_some(hit.normal))
                    });
                    let chosen = if face.is_some() {
                        (best, 0)
                    } else {
                        row.vertical
                    };
                    let hit = surface(scene, chosen, face, o, d, inv_len, row);
                    write_pixel(frame, v * w + u, &hit, hit.depth, max_d);
                }
            }
            return;
        }
        for u in 0..w {
            let a = (u as f64 - cx) / fx;
            for v in 0..h {
                let b = (v as f64 - cy) / fy;
                // Horizontal component of the tilted ray, as an untilted ray a', b'.
                let k = cp - b * sp;
                let hit = if k > 1e-6 {
                    let d = Point2::new(f.x + a / k * r.x, f.y + a / k * r.y);
                    self.cast_column(scene, o, d);
                    let row = Row::new(scene, hc, (sp + b * cp) / k);
                    let mut hit = shade_row(
                        scene,
                        &self.hits,
                        o,
                        d,
                        1.0 / d.x.hypot(d.y).max(1e-12),
                        &row,
                    );
                    hit.depth /= k;
                    hit
                } else {
                    vertical_hit(scene, hc, sp + b * cp)
                };
                write_pixel(frame, v * w + u, &hit, hit.depth, max_d);
            }
        }
    }

    /// Renders a fresh frame.
    pub fn render(&mut self, scene: &Scene, pose: Pose, camera: &CameraSpec) -> Frame {
        let mut frame = Frame::new(camera.width, camera.height);
        self.render_into(scene, pose, camera, &mut frame);
        frame
    }

    /// Casts the single ray of pixel `(u, v)` (fractional pixels allowed).
    pub fn cast_pixel(
        &mut self,
        scene: &Scene,
        pose: Pose,
        camera: &CameraSpec,
        u: f64,
        v: f64,
    ) -> RayHit {
        let (fx, fy, cx, cy) = camera.intrinsics();
        let th = camera.heading(pose);
        let f = Point2::new(th.cos(), th.sin());
        let r = Point2::new(th.sin(), -th.cos());
        let a = (u - cx) / fx;
        let b = (v - cy) / fy;
        let (sp, cp) = camera.pitch_rad.sin_cos();
        let k = cp - b * sp;
        if k <= 1e-6 {
            return vertical_hit(scene, camera.mount_height_m, sp + b * cp);
        }
        let d = Point2::new(f.x + a / k * r.x, f.y + a / k * r.y);
        self.prepare(scene);
        self.active.clear();
        self.active.extend(0..self.prepared.len());
        self.cast_column(scene, pose.position(), d);
        let row = Row::new(scene, camera.mount_height_m, (sp + b * cp) / k);
        let mut hit = shade_row(
            scene,
            &self.hits,
            pose.position(),
            d,
            1.0 / d.x.hypot(d.y).max(1e-12),
            &row,
        );
        hit.depth /= k;
        hit
    }

    fn prepare(&mut self, scene: &Scene) {
        let key = (
            scene as *const Scene as usize,
            scene.seed,
            scene.prisms.len(),
        );
        if self.prepared_for != Some(key) || self.prepared.len() != scene.prisms.len() {
            self.prepared = scene
                .prisms
                .iter()
                .map(|p| Prepared::new(&p.shape))
                .collect();
            self.prepared_for = Some(key);
        }
    }

    /// Keeps the prisms whose bounding circle meets the view's horizontal wedge (all of
    /// them for a pitched camera, whose rows fan out wider).
    fn cull(&mut self, pose: Pose, camera: &CameraSpec) {
        self.active.clear();
        let half = (camera.hfov_rad / 2.0).abs();
        if camera.pitch_rad != 0.0 || half >= std::f64::consts::FRAC_PI_2 - 1e-3 {
            self.active.extend(0..self.prepared.len());
            return;
        }
        let th = camera.heading(pose);
        for (i, p) in self.prepared.iter().enumerate() {
            let (rx, ry) = (p.cx - pose.x, p.cy - pose.y);
            let dist = rx.hypot(ry);
            if dist <= p.reach + 1e-6 {
                self.active.push(i);
                continue;
            }
            let off = crate::wrap_angle(ry.atan2(rx) - th).abs();
            if off <= half + (p.reach / dist).min(1.0).asin() + 1e-3 {
                self.active.push(i);
            }
        }
    }

    fn cast_column(&mut self, scene: &Scene, o: Point2, d: Point2) {
        self.hits.clear();
        for &i in &self.active {
            let (Some(pp), Some(p)) = (self.prepared.get(i), scene.prisms.get(i)) else {
                continue;
            };
            if let Some((s_in, s_out, normal)) = pp.ray_interval(o, d) {
                self.hits.push(ColumnHit {
                    s_in,
                    s_out,
                    z0: p.z0,
                    z1: p.z1,
                    normal,
                    prism: i,
                });
            }
        }
        self.hits.sort_unstable_by(|a, b| a.s_in.total_cmp(&b.s_in));
    }
}

/// The first surface seen by the row with slope `b` (z(s) = hc − s·b).
/// Per-row constants of the untilted ray family `z(s) = hc − s·b`: the divisions are done
/// once per row, not per pixel.
#[derive(Debug, Clone, Copy)]
struct Row {
    hc: f64,
    b: f64,
    inv_b: f64,
    /// Floor or ceiling distance and id.
    vertical: (f64, u32),
    /// Distance fade of the floor/ceiling at this row.
    vertical_fade: f64,
    inv_cell: f64,
}

impl Row {
    fn new(scene: &Scene, hc: f64, b: f64) -> Row {
        let vertical = vertical_hit_raw(scene, hc, b);
        Row {
            hc,
            b,
            inv_b: if b.abs() < 1e-12 { 0.0 } else { 1.0 / b },
            vertical,
            vertical_fade: 1.0 / (1.0 + 0.03 * vertical.0),
            inv_cell: 1.0 / scene.grid.cell,
        }
    }
}

/// The first surface seen along the column ray `o + s·d` by the row `row`; `inv_len` is
/// 1/|d|.
fn shade_row(
    scene: &Scene,
    hits: &[ColumnHit],
    o: Point2,
    d: Point2,
    inv_len: f64,
    row: &Row,
) -> RayHit {
    let mut best = row.vertical;
    let mut best_face: Option<(usize, Option<Point2>)> = None;
    for hit in hits {
        if hit.s_in >= best.0 {
            break;
        }
        if let Some(start) = hit_start(hit, row)
            && start < best.0
        {
            let side = start <= hit.s_in + 1e-9 && hit.s_in >= 0.0;
            best = (start, 0);
            best_face = Some((hit.prism, side.then_some(hit.normal)));
        }
    }
    surface(scene, best, best_face, o, d, inv_len, row)
}

/// Where the row's ray enters the prism crossed by `hit` (None if it passes above or
/// below): the ray's height `hc − s·b` must lie within [z0, z1] inside [s_in, s_out].
#[inline(always)]
fn hit_start(hit: &ColumnHit, row: &Row) -> Option<f64> {
    let (hc, b) = (row.hc, row.b);
    let (lo, hi) = if b.abs() < 1e-12 {
        if hc >= hit.z0 && hc <= hit.z1 {
            (f64::NEG_INFINITY, f64::INFINITY)
        } else {
            return None;
        }
    } else {
        let sa = (hc - hit.z1) * row.inv_b;
        let sb = (hc - hit.z0) * row.inv_b;
        (sa.min(sb), sa.max(sb))
    };
    let start = hit.s_in.max(lo).max(0.0);
    let end = hit.s_out.min(hi);
    (start <= end).then_some(start)
}

/// The rows (v0..v1) whose rays can meet the prism crossed by `hit`, with a margin of
/// rows on both sides; every row when the camera is inside the prism's footprint.
fn hit_rows(hit: &ColumnHit, hc: f64, cy: f64, fy: f64, h: usize) -> (usize, usize) {
    if hit.s_in <= 1e-6 || !hit.s_out.is_finite() {
        return (0, h);
    }
    // b = (hc − z)/s over z ∈ [z0, z1], s ∈ [s_in, s_out]: extremes at the corners.
    let (near, far) = (1.0 / hit.s_in, 1.0 / hit.s_out);
    let b_min = ((hc - hit.z1) * near).min((hc - hit.z1) * far);
    let b_max = ((hc - hit.z0) * near).max((hc - hit.z0) * far);
    let v0 = (cy + b_min * fy).floor() - 2.0;
    let v1 = (cy + b_max * fy).ceil() + 3.0;
    let clamp = |v: f64| (v.max(0.0) as usize).min(h);
    (clamp(v0), clamp(v1))
}

/// Colour, id and shading of the surface chosen for a pixel: `best` is (distance, id of the
/// floor/ceiling when no prism won), `face` the winning prism and its visible side's normal.
#[inline(always)]
fn surface(
    scene: &Scene,
    best: (f64, u32),
    best_face: Option<(usize, Option<Point2>)>,
    o: Point2,
    d: Point2,
    inv_len: f64,
    row: &Row,
) -> RayHit {
    let s = best.0;
    match best_face {
        Some((pi, normal)) => {
            let prism: Option<&Prism> = scene.prisms.get(pi);
            let (color, id) = prism
                .map(|p| (p.color, p.object_id))
                .unwrap_or(([128; 3], NO_HIT_ID));
            let shade = match normal {
                Some(n) => 0.45 + 0.55 * ((n.x * d.x + n.y * d.y) * inv_len).abs(),
                None => 0.95,
            };
            RayHit {
                depth: s,
                object_id: id,
                shade: shade / (1.0 + 0.03 * s),
                color,
            }
        }
        None if best.1 == FLOOR_ID => {
            let p = Point2::new(o.x + s * d.x, o.y + s * d.y);
            let g = &scene.grid;
            let fi = (p.x - g.origin_x) * row.inv_cell;
            let fj = (p.y - g.origin_y) * row.inv_cell;
            let (ci, cj) = (fi as usize, fj as usize);
            let room = if fi >= 0.0 && fj >= 0.0 && ci < g.width {
                g.room.get(cj * g.width + ci).copied()
            } else {
                None
            };
            let color = room
                .and_then(|r| scene.rooms.get(r as usize))
                .map(|r| r.floor_color)
                .unwrap_or([150, 140, 130]);
            // Tiles every 0.5 m give the floor some texture.
            let tile = (floor_i64(p.x * 2.0) + floor_i64(p.y * 2.0)) & 1;
            let shade = if tile == 0 { 0.92 } else { 1.0 };
            RayHit {
                depth: s,
                object_id: FLOOR_ID,
                shade: shade * row.vertical_fade,
                color,
            }
        }
        None => RayHit {
            depth: s,
            object_id: best.1,
            shade: row.vertical_fade,
            color: [225, 225, 228],
        },
    }
}

/// Floor (b > 0) or ceiling (b < 0) parameter and id.
fn vertical_hit_raw(scene: &Scene, hc: f64, b: f64) -> (f64, u32) {
    if b > 1e-12 {
        (hc / b, FLOOR_ID)
    } else if b < -1e-12 {
        ((hc - scene.wall_height()) / b, CEILING_ID)
    } else {
        (f64::INFINITY, NO_HIT_ID)
    }
}

fn vertical_hit(scene: &Scene, hc: f64, b: f64) -> RayHit {
    let (s, id) = vertical_hit_raw(scene, hc, b);
    RayHit {
        depth: s,
        object_id: id,
        shade: 0.8,
        color: [200, 200, 200],
    }
}

fn write_pixel(frame: &mut Frame, idx: usize, hit: &RayHit, depth: f64, max_d: f64) {
    if let (Some(px), Some(d), Some(id)) = (
        frame.rgb.get_mut(idx * 3..idx * 3 + 3),
        frame.depth.get_mut(idx),
        frame.ids.get_mut(idx),
    ) {
        store_pixel(px, d, id, hit, depth, max_d);
    }
}

#[inline(always)]
fn store_pixel(px: &mut [u8], d: &mut f32, id: &mut u32, hit: &RayHit, depth: f64, max_d: f64) {
    let in_range = depth.is_finite() && depth <= max_d;
    *d = if in_range { depth as f32 } else { 0.0 };
    *id = if in_range { hit.object_id } else { NO_HIT_ID };
    let q = (hit.shade.clamp(0.0, 1.0) * 256.0) as u32;
    for (c, &base) in px.iter_mut().zip(hit.color.iter()) {
        *c = ((base as u32 * q) >> 8).min(255) as u8;
    }
}

/// ⌊x⌋ without the libm call `f64::floor` becomes on baseline x86-64 (no SSE4.1).
#[inline(always)]
fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    if (t as f64) > x { t - 1 } else { t }
}

/// Renders every view of `rig` for a robot at `pose`.
pub fn render_rig(scene: &Scene, pose: Pose, rig: &Rig) -> Vec<(String, Frame)> {
    let mut renderer = RigRenderer::default();
    renderer.render(scene, pose, rig);
    rig.views
        .iter()
        .map(|cam| cam.name.clone())
        .zip(renderer.frames)
        .collect()
}

/// A renderer and one frame per view, kept across the steps of an episode so rendering
/// allocates nothing.
#[derive(Debug, Default)]
pub struct RigRenderer {
    renderer: Renderer,
    frames: Vec<Frame>,
}

impl RigRenderer {
    /// Renders every view of `rig` at `pose`; the frames are in the rig's order.
    pub fn render(&mut self, scene: &Scene, pose: Pose, rig: &Rig) -> &[Frame] {
        self.frames
            .resize_with(rig.views.len(), || Frame::new(0, 0));
        for (cam, frame) in rig.views.iter().zip(self.frames.iter_mut()) {
            self.renderer.render_into(scene, pose, cam, frame);
        }
        &self.frames
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use crate::scene::{SceneConfig, ScenePlan};

    fn room() -> Scene {
        ScenePlan::empty_room("office", 8.0, 6.0).build(0, &SceneConfig::default())
    }

    #[test]
    fn depth_on_the_optical_axis_is_the_distance_to_the_wall() {
        let scene = room();
        let cam = CameraSpec::new("front", 0.0);
        // Wall centre line at x = 8, inner face at 7.95.
        let pose = Pose::new(2.0, 3.0, 0.0);
        let frame = Renderer::new().render(&scene, pose, &cam);
        let d = frame.depth_at(320, 240).unwrap();
        assert!((d as f64 - 5.95).abs() < 1e-4, "depth {d}");
        // z-depth is constant across a wall facing the camera squarely.
        let d2 = frame.depth_at(400, 200).unwrap();
        assert!((d2 as f64 - 5.95).abs() < 1e-4, "depth {d2}");
        // Looking left (+y), the wall at y = 6 is 2.95 away.
        let left = CameraSpec::new("left", std::f64::consts::FRAC_PI_2);
        let f = Renderer::new().render(&scene, pose, &left);
        assert!((f.depth_at(320, 240).unwrap() as f64 - 2.95).abs() < 1e-4);
    }

    #[test]
    fn unprojected_pixels_land_on_the_surface_they_show() {
        let scene = room();
        let cam = CameraSpec::new("front", 0.3);
        let pose = Pose::new(3.0, 2.0, 0.4);
        let frame = Renderer::new().render(&scene, pose, &cam);
        let mut floor = 0;
        let mut wall = 0;
        for &(u, v) in &[
            (10u32, 10u32),
            (600, 50),
            (320, 470),
            (50, 400),
            (630, 300),
            (320, 100),
        ] {
            let d = frame.depth_at(u, v).unwrap() as f64;
            let id = frame.id_at(u, v).unwrap();
            assert!(d > 0.0);
            let (x, y, z) = cam.unproject(pose, u as f64, v as f64, d);
            if id == FLOOR_ID {
                floor += 1;
                assert!(z.abs() < 1e-6, "floor pixel ({u},{v}) at z {z}");
            } else if id == CEILING_ID {
                assert!((z - 2.5).abs() < 1e-6);
            } else {
                wall += 1;
                // On an inner wall face.
                let on_face = (x - 0.05).abs() < 1e-6
                    || (x - 7.95).abs() < 1e-6
                    || (y - 0.05).abs() < 1e-6
                    || (y - 5.95).abs() < 1e-6;
                assert!(on_face, "pixel ({u},{v}) unprojects to ({x},{y},{z})");
            }
            // Projecting back gives the same pixel.
            let (pu, pv, pd) = cam.project(pose, Point2::new(x, y), z).unwrap();
            assert!((pu - u as f64).abs() < 1e-6 && (pv - v as f64).abs() < 1e-6);
            assert!((pd - d).abs() < 1e-5);
        }
        assert!(floor >= 1 && wall >= 1);
    }

    #[test]
    fn pitched_camera_sees_the_floor_where_it_projects() {
        let scene = room();
        let mut cam = CameraSpec::new("front", 0.0);
        cam.pitch_rad = 0.3;
        let pose = Pose::new(2.0, 3.0, 0.0);
        let frame = Renderer::new().render(&scene, pose, &cam);
        let (u, v, z) = cam.project(pose, Point2::new(4.0, 3.5), 0.0).unwrap();
        let (ui, vi) = (u.round() as u32, v.round() as u32);
        assert_eq!(frame.id_at(ui, vi), Some(FLOOR_ID));
        let d = frame.depth_at(ui, vi).unwrap() as f64;
        let (x, y, zz) = cam.unproject(pose, ui as f64, vi as f64, d);
        assert!(zz.abs() < 1e-6 && (x - 4.0).abs() < 0.05 && (y - 3.5).abs() < 0.05);
        assert!((d - z).abs() < 0.05);
    }

    #[test]
    fn furniture_occludes_the_wall_and_carries_its_id() {
        let mut plan = ScenePlan::empty_room("living room", 8.0, 6.0);
        let id = plan.add_object(
            "sofa",
            "blue",
            crate::scene::ObjectKind::Furniture,
            Some(0),
            crate::geometry::Shape::aabb(5.0, 2.5, 6.0, 3.5),
            0.0,
            0.85,
            [40, 70, 200],
        );
        let scene = plan.build(0, &SceneConfig::default());
        let cam = CameraSpec::new("front", 0.0);
        let frame = Renderer::new().render(&scene, Pose::new(2.0, 3.0, 0.0), &cam);
        // Below the horizon (the sofa top is below the 0.88 m camera), centre column.
        let v = 260;
        assert_eq!(frame.id_at(320, v), Some(id));
        assert!((frame.depth_at(320, v).unwrap() as f64 - 3.0).abs() < 1e-4);
        // Above the horizon the wall behind is visible.
        assert_ne!(frame.id_at(320, 200), Some(id));
        // A pixel that sees the sofa's top face: depth beyond the front face.
        let (_, v_top, _) = cam
            .project(Pose::new(2.0, 3.0, 0.0), Point2::new(5.5, 3.0), 0.85)
            .unwrap();
        let vt = v_top.round() as u32;
        assert_eq!(frame.id_at(320, vt), Some(id));
        let rgb = &frame.rgb[((vt * 640 + 320) * 3) as usize..((vt * 640 + 320) * 3 + 3) as usize];
        assert!(rgb[2] > rgb[0], "blue sofa rendered {rgb:?}");
    }

    #[test]
    fn generated_scenes_render_consistent_depth_ids_and_geometry() {
        use crate::scene::ObjectKind;
        let cam = CameraSpec::new("front", 0.0);
        let mut r = Renderer::new();
        let mut checked_furniture = 0;
        for seed in 0..4u64 {
            let scene = Scene::generate(seed, &SceneConfig::default());
            let g = &scene.grid;
            // A few navigable poses spread over the plan.
            let poses: Vec<Pose> = (0..g.width * g.height)
                .step_by(997)
                .filter(|&k| g.navigable[k])
                .map(|k| {
                    let p = g.center(k % g.width, k / g.width);
                    Pose::new(p.x, p.y, k as f64 * 0.37)
                })
                .take(6)
                .collect();
            assert!(!poses.is_empty());
            for pose in poses {
                let f = r.render(&scene, pose, &cam);
                for v in (0..480).step_by(23) {
                    for u in (0..640).step_by(29) {
                        let d = f.depth_at(u, v).unwrap() as f64;
                        let id = f.id_at(u, v).unwrap();
                        if d == 0.0 {
                            assert_eq!(id, NO_HIT_ID);
                            continue;
                        }
                        let (x, y, z) = cam.unproject(pose, u as f64, v as f64, d);
                        let p = Point2::new(x, y);
                        match id {
                            FLOOR_ID => assert!(z.abs() < 1e-4),
                            CEILING_ID => assert!((z - 2.5).abs() < 1e-4),
                            _ => {
                                let obj = scene.object(id).unwrap();
                                // The point lies on one of the object's prisms.
                                let on =
                                    scene
                                        .prisms
                                        .iter()
                                        .filter(|pr| pr.object_id == id)
                                        .any(|pr| {
                                            pr.shape.distance_to(p) < 1e-3
                                                && z >= pr.z0 - 1e-3
                                                && z <= pr.z1 + 1e-3
                                        });
                                assert!(
                                    on,
                                    "seed {seed} pixel ({u},{v}) id {id} {} at ({x},{y},{z})",
                                    obj.label()
                                );
                                if obj.kind == ObjectKind::Furniture {
                                    checked_furniture += 1;
                                }
                            }
                        }
                    }
                }
            }
        }
        assert!(checked_furniture > 20, "{checked_furniture}");
    }

    #[test]
    fn single_pixel_casts_agree_with_the_frame() {
        let scene = Scene::generate(3, &SceneConfig::default());
        let g = &scene.grid;
        let k = (0..g.navigable.len())
            .step_by(211)
            .find(|&k| g.navigable[k])
            .unwrap();
        let p = g.center(k % g.width, k / g.width);
        let pose = Pose::new(p.x, p.y, 0.7);
        let cam = CameraSpec::new("left", std::f64::consts::FRAC_PI_2);
        let mut r = Renderer::new();
        let frame = r.render(&scene, pose, &cam);
        for &(u, v) in &[
            (0u32, 0u32),
            (639, 479),
            (320, 240),
            (600, 440),
            (17, 300),
            (333, 111),
        ] {
            let hit = Renderer::new().cast_pixel(&scene, pose, &cam, u as f64, v as f64);
            assert_eq!(
                frame.id_at(u, v),
                Some(if hit.depth <= cam.max_depth_m {
                    hit.object_id
                } else {
                    NO_HIT_ID
                })
            );
            if hit.depth <= cam.max_depth_m {
                assert!((frame.depth_at(u, v).unwrap() as f64 - hit.depth).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn every_pixel_of_a_frame_is_its_single_ray_cast() {
        for seed in [3u64, 8, 21] {
            let scene = Scene::generate(seed, &SceneConfig::default());
            let g = &scene.grid;
            for (n, k) in (0..g.navigable.len())
                .filter(|&k| g.navigable[k])
                .step_by(997)
                .take(3)
                .enumerate()
            {
                let p = g.center(k % g.width, k / g.width);
                let pose = Pose::new(p.x, p.y, 0.4 + 2.1 * n as f64);
                let mut cam = CameraSpec::new("front", 0.3 * n as f64);
                cam.width = 96;
                cam.height = 72;
                let frame = Renderer::new().render(&scene, pose, &cam);
                let mut single = Renderer::new();
                for v in 0..cam.height {
                    for u in 0..cam.width {
                        let hit = single.cast_pixel(&scene, pose, &cam, u as f64, v as f64);
                        let mut want = Frame::new(1, 1);
                        write_pixel(&mut want, 0, &hit, hit.depth, cam.max_depth_m);
                        let i = (v * cam.width + u) as usize;
                        assert_eq!(frame.ids[i], want.ids[0], "seed {seed} pixel ({u}, {v})");
                        assert_eq!(frame.depth[i].to_bits(), want.depth[0].to_bits());
                        assert_eq!(frame.rgb[i * 3..i * 3 + 3], want.rgb[..]);
                    }
                }
            }
        }
    }
}
