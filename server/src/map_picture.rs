//! The episode's map drawn like the paper's figure: explored floor, obstacles, the trajectory,
//! waypoints numbered by the decision taken there, the current target and path, the robot as
//! an arrow, the start and (with ground truth) the goal; below it a legend and a scale bar,
//! so the picture reads on its own. World x points right and world y up in the picture.
//! Text is drawn with a small built-in 5×7 bitmap font (no font files, no font crate).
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
const START: [u8; 3] = [0, 140, 140];
const GOAL: [u8; 3] = [230, 170, 0];
const TEXT: [u8; 3] = [40, 44, 56];
const PAPER: [u8; 3] = [255, 255, 255];

pub struct Overlay<'a> {
    pub trajectory: &'a [[f32; 2]],
    /// Waypoint ids, which are the indices of the decisions taken there.
    pub waypoints: &'a [(u32, [f64; 2])],
    pub target: Option<[f64; 2]>,
    pub path: &'a [[f64; 2]],
    pub robot: Option<[f64; 3]>,
    /// The episode's ground-truth goal, when the client gave one.
    pub goal: Option<[f64; 2]>,
}

/// Rows of a 5×7 glyph, the high bit of the low five the leftmost pixel.
fn glyph(ch: char) -> [u8; 7] {
    match ch.to_ascii_uppercase() {
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x0A, 0x04, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        '.' => [0, 0, 0, 0, 0, 0x0C, 0x0C],
        '-' => [0, 0, 0, 0x1F, 0, 0, 0],
        '=' => [0, 0, 0x1F, 0, 0x1F, 0, 0],
        _ => [0; 7],
    }
}

/// Metres of the scale bar: the largest of 0.5, 1, 2, 5, 10… that fits in `max_px`.
fn scale_bar_m(px_per_m: f64, max_px: f64) -> f64 {
    let mut best = 0.5;
    for m in [0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0] {
        if m * px_per_m <= max_px {
            best = m;
        }
    }
    best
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

    /// `text` in the 5×7 font, each font pixel `zoom`² picture pixels, from its top left.
    fn text(&mut self, x: i64, y: i64, text: &str, zoom: i64, c: [u8; 3]) {
        for (i, ch) in text.chars().enumerate() {
            let x0 = x + i as i64 * 6 * zoom;
            for (row, bits) in glyph(ch).iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        self.rect(x0 + col * zoom, y + row as i64 * zoom, zoom, zoom, c);
                    }
                }
            }
        }
    }

    fn rect(&mut self, x: i64, y: i64, w: i64, h: i64, c: [u8; 3]) {
        for dy in 0..h {
            for dx in 0..w {
                self.put(x + dx, y + dy, c);
            }
        }
    }

    /// A number on a white backing, so it reads over any cell.
    fn label(&mut self, x: i64, y: i64, text: &str, c: [u8; 3]) {
        let w = text.chars().count() as i64 * 6 + 1;
        self.rect(x - 1, y - 1, w + 1, 9, PAPER);
        self.text(x, y, text, 1, c);
    }

    fn start_mark(&mut self, x: i64, y: i64) {
        self.rect(x - 5, y - 5, 11, 11, PAPER);
        self.rect(x - 4, y - 4, 9, 9, START);
    }

    fn goal_mark(&mut self, x: i64, y: i64) {
        for r in [7i64, 6] {
            let c = if r == 7 { ROBOT } else { GOAL };
            for dy in -r..=r {
                let half = r - dy.abs();
                for dx in -half..=half {
                    self.put(x + dx, y + dy, c);
                }
            }
        }
    }
}

/// The map's cells in ROS's occupancy-grid convention (the layout `MapGrid` documents):
/// obstacles and collisions 100, explored floor 0, the rest unknown (255, ROS's -1).
pub fn grid(map: &OccupancyMap) -> lavira_proto::v1::MapGrid {
    use crate::robot_action::mapping::{COLLISION, EXPLORED, OBSTACLE};
    let cells = map
        .cells()
        .iter()
        .map(|&bits| {
            if bits & (OBSTACLE | COLLISION) != 0 {
                100
            } else if bits & EXPLORED != 0 {
                0
            } else {
                255
            }
        })
        .collect();
    let origin = map.origin();
    lavira_proto::v1::MapGrid {
        origin: Some(lavira_proto::v1::Point2 {
            x: origin[0],
            y: origin[1],
        }),
        resolution_m: map.cell_size(),
        width: map.cols() as u32,
        height: map.rows() as u32,
        cells,
    }
}

/// Height of the legend and scale bar under the map, picture pixels.
const LEGEND_H: u32 = 180;
/// The picture is at least this wide, so the legend fits.
const MIN_W: u32 = 416;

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
    let map_w = cols_v as u32 * scale;
    let map_h = rows_v as u32 * scale;
    let mut img =
        image::RgbImage::from_pixel(map_w.max(MIN_W), map_h + LEGEND_H, image::Rgb(PAPER));
    for y in 0..map_h {
        for x in 0..map_w {
            img.put_pixel(x, y, image::Rgb(UNKNOWN));
        }
    }
    let mut cv = Canvas {
        img,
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
    if let Some(first) = overlay.trajectory.first() {
        let (x, y) = cv.to_px([f64::from(first[0]), f64::from(first[1])]);
        cv.start_mark(x, y);
    }
    if let Some(goal) = overlay.goal {
        let (x, y) = cv.to_px(goal);
        cv.goal_mark(x, y);
    }
    for (id, p) in overlay.waypoints {
        let (x, y) = cv.to_px(*p);
        cv.dot(x, y, 4, WAYPOINT);
        cv.label(x + 6, y - 12, &id.to_string(), WAYPOINT);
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
    legend(&mut cv, map_h as i64, overlay.goal.is_some());
    let (w, h) = (cv.img.width(), cv.img.height());
    let mut png = Vec::new();
    image::DynamicImage::ImageRgb8(cv.img)
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| e.to_string())?;
    Ok((png, w, h))
}

/// The legend (two columns of swatches) and the scale bar, under the map at row `top`.
fn legend(cv: &mut Canvas, top: i64, with_goal: bool) {
    let entries: [(&str, [u8; 3]); 11] = [
        ("FREE FLOOR", EXPLORED),
        ("OBSTACLE", OBSTACLE),
        ("COLLISION", COLLISION),
        ("TRAJECTORY", TRAJECTORY),
        ("PLANNED PATH", PATH),
        ("N = DECISION N", WAYPOINT),
        ("TARGET", TARGET),
        ("ROBOT", ROBOT),
        ("START", START),
        ("GOAL", GOAL),
        ("UNKNOWN", UNKNOWN),
    ];
    let mut row = 0i64;
    let mut col = 0i64;
    for (name, colour) in entries {
        if name == "GOAL" && !with_goal {
            continue;
        }
        let (x, y) = (8 + col * 204, top + 10 + row * 22);
        cv.rect(x, y, 14, 14, TEXT);
        cv.rect(x + 1, y + 1, 12, 12, colour);
        cv.text(x + 20, y, name, 2, TEXT);
        col += 1;
        if col == 2 {
            col = 0;
            row += 1;
        }
    }
    // The scale bar: picture pixels per metre from the cell size and the drawing scale.
    let px_per_m = f64::from(cv.scale) / cv.cell;
    let metres = scale_bar_m(px_per_m, 160.0);
    let len = (metres * px_per_m).round() as i64;
    let (x, y) = (8, top + LEGEND_H as i64 - 20);
    cv.rect(x, y, len, 4, TEXT);
    cv.rect(x, y - 4, 2, 12, TEXT);
    cv.rect(x + len - 2, y - 4, 2, 12, TEXT);
    let text = if metres < 1.0 {
        format!("{metres:.1} M")
    } else {
        format!("{metres:.0} M")
    };
    cv.text(x + len + 8, y - 4, &text, 2, TEXT);
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_scale_bar_takes_the_largest_round_length_that_fits() {
        // 4 picture pixels per 5 cm cell: 80 px per metre.
        assert_eq!(scale_bar_m(80.0, 160.0), 2.0);
        assert_eq!(scale_bar_m(20.0, 160.0), 5.0);
        assert_eq!(scale_bar_m(400.0, 160.0), 0.5);
    }

    #[test]
    fn every_legend_letter_has_a_glyph() {
        for ch in "FREE FLOOR OBSTACLE COLLISION TRAJECTORY PLANNED PATH N = DECISION TARGET ROBOT START GOAL UNKNOWN 0123456789.M".chars() {
            assert!(ch == ' ' || glyph(ch) != [0; 7], "{ch}");
        }
    }
}
