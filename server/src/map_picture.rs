//! The episode's map drawn like the paper's figure: explored floor, obstacles, the trajectory,
//! waypoints with their ids, the current target and path, and the robot as an arrow.
//! World x points right and world y up in the picture.
use crate::robot_action::OccupancyMap;

const UNKNOWN: [u8; 3] = [250, 250, 250];
const EXPLORED: [u8; 3] = [214, 226, 238];
const OBSTACLE: [u8; 3] = [60, 60, 70];
const COLLISION: [u8; 3] = [230, 120, 40];
const TRAJECTORY: [u8; 3] = [40, 90, 220];
const PATH: [u8; 3] = [30, 170, 80];
const TARGET: [u8; 3] = [220, 30, 30];
const WAYPOINT: [u8; 3] = [150, 40, 170];
const ROBOT: [u8; 3] = [10, 10, 10];

pub struct Overlay<'a> {
    pub trajectory: &'a [[f32; 2]],
    pub waypoints: &'a [(u32, [f64; 2])],
    pub target: Option<[f64; 2]>,
    pub path: &'a [[f64; 2]],
    pub robot: Option<[f64; 3]>,
}

struct Canvas {
    img: image::RgbImage,
    scale: u32,
    row0: usize,
    col0: usize,
    rows: usize,
    origin: [f64; 2],
    cell: f64,
}

impl Canvas {
    fn to_px(&self, p: [f64; 2]) -> (i64, i64) {
        let col = ((p[0] - self.origin[0]) / self.cell).floor() as i64 - self.col0 as i64;
        let row = ((p[1] - self.origin[1]) / self.cell).floor() as i64 - self.row0 as i64;
        let s = i64::from(self.scale);
        (col * s + s / 2, (self.rows as i64 - 1 - row) * s + s / 2)
    }

    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as u32) < self.img.width() && (y as u32) < self.img.height() {
            self.img.put_pixel(x as u32, y as u32, image::Rgb(c));
        }
    }

    fn dot(&mut self, x: i64, y: i64, r: i64, c: [u8; 3]) {
        for dy in -r..=r {
            for dx in -r..=r {
                if dx * dx + dy * dy <= r * r {
                    self.put(x + dx, y + dy, c);
                }
            }
        }
    }

    fn line(&mut self, a: (i64, i64), b: (i64, i64), thick: i64, c: [u8; 3]) {
        let n = (b.0 - a.0).abs().max((b.1 - a.1).abs()).max(1);
        for i in 0..=n {
            let x = a.0 + (b.0 - a.0) * i / n;
            let y = a.1 + (b.1 - a.1) * i / n;
            self.dot(x, y, thick, c);
        }
    }

    /// Digits in a 3×5 pixel font, scaled by 2.
    fn number(&mut self, x: i64, y: i64, n: u32, c: [u8; 3]) {
        const FONT: [[u8; 5]; 10] = [
            [7, 5, 5, 5, 7],
            [2, 6, 2, 2, 7],
            [7, 1, 7, 4, 7],
            [7, 1, 7, 1, 7],
            [5, 5, 7, 1, 1],
            [7, 4, 7, 1, 7],
            [7, 4, 7, 5, 7],
            [7, 1, 1, 1, 1],
            [7, 5, 7, 5, 7],
            [7, 5, 7, 1, 7],
        ];
        for (i, ch) in n.to_string().bytes().enumerate() {
            let glyph = FONT[usize::from(ch - b'0') % 10];
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..3 {
                    if bits & (4 >> col) != 0 {
                        for s in 0..4 {
                            let px = x + i as i64 * 8 + col * 2 + s % 2;
                            let py = y + row as i64 * 2 + s / 2;
                            self.put(px, py, c);
                        }
                    }
                }
            }
        }
    }
}

/// Draws the map cropped to what was explored (plus a margin), as PNG bytes.
pub fn draw(map: &OccupancyMap, overlay: &Overlay<'_>) -> Result<(Vec<u8>, u32, u32), String> {
    let (rows, cols) = (map.rows(), map.cols());
    let cells = map.cells();
    let (mut rmin, mut rmax, mut cmin, mut cmax) = (rows, 0usize, cols, 0usize);
    for r in 0..rows {
        for c in 0..cols {
            if map.explored(r, c) || map.obstacle(r, c) {
                rmin = rmin.min(r);
                rmax = rmax.max(r);
                cmin = cmin.min(c);
                cmax = cmax.max(c);
            }
        }
    }
    if rmin > rmax {
        (rmin, rmax, cmin, cmax) = (0, rows.saturating_sub(1), 0, cols.saturating_sub(1));
    }
    let margin = 10;
    let row0 = rmin.saturating_sub(margin);
    let col0 = cmin.saturating_sub(margin);
    let rows_v = (rmax + margin + 1).min(rows) - row0;
    let cols_v = (cmax + margin + 1).min(cols) - col0;
    // Small maps are drawn larger so the marks stay legible.
    let scale = (600 / rows_v.max(cols_v).max(1)).clamp(1, 4) as u32;
    let mut cv = Canvas {
        img: image::RgbImage::from_pixel(
            cols_v as u32 * scale,
            rows_v as u32 * scale,
            image::Rgb(UNKNOWN),
        ),
        scale,
        row0,
        col0,
        rows: rows_v,
        origin: map.origin(),
        cell: map.cell_size(),
    };
    for r in 0..rows_v {
        for c in 0..cols_v {
            let (mr, mc) = (row0 + r, col0 + c);
            if mr * cols + mc >= cells.len() {
                continue;
            }
            let colour = if map.collision(mr, mc) {
                COLLISION
            } else if map.obstacle(mr, mc) {
                OBSTACLE
            } else if map.explored(mr, mc) {
                EXPLORED
            } else {
                continue;
            };
            let y0 = (rows_v - 1 - r) as u32 * scale;
            for dy in 0..scale {
                for dx in 0..scale {
                    cv.img
                        .put_pixel(c as u32 * scale + dx, y0 + dy, image::Rgb(colour));
                }
            }
        }
    }
    for w in overlay.path.windows(2) {
        let (a, b) = (cv.to_px(w[0]), cv.to_px(w[1]));
        cv.line(a, b, 1, PATH);
    }
    for w in overlay.trajectory.windows(2) {
        let a = cv.to_px([f64::from(w[0][0]), f64::from(w[0][1])]);
        let b = cv.to_px([f64::from(w[1][0]), f64::from(w[1][1])]);
        cv.line(a, b, 1, TRAJECTORY);
    }
    for (id, p) in overlay.waypoints {
        let (x, y) = cv.to_px(*p);
        cv.dot(x, y, 4, WAYPOINT);
        cv.number(x + 6, y - 12, *id, WAYPOINT);
    }
    if let Some(t) = overlay.target {
        let (x, y) = cv.to_px(t);
        cv.line((x - 6, y - 6), (x + 6, y + 6), 1, TARGET);
        cv.line((x - 6, y + 6), (x + 6, y - 6), 1, TARGET);
    }
    if let Some([x, y, yaw]) = overlay.robot {
        let (px, py) = cv.to_px([x, y]);
        let len = 14.0;
        let tip = (px + (yaw.cos() * len) as i64, py - (yaw.sin() * len) as i64);
        cv.dot(px, py, 4, ROBOT);
        cv.line((px, py), tip, 1, ROBOT);
        for side in [2.5f64, -2.5] {
            let a = yaw + side;
            let wing = (
                tip.0 + (a.cos() * 6.0) as i64,
                tip.1 - (a.sin() * 6.0) as i64,
            );
            cv.line(tip, wing, 1, ROBOT);
        }
    }
    let (w, h) = (cv.img.width(), cv.img.height());
    let mut png = Vec::new();
    image::DynamicImage::ImageRgb8(cv.img)
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| e.to_string())?;
    Ok((png, w, h))
}
