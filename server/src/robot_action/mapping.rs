//! Occupancy map built from posed depth views (SemExp / CA-Nav lineage).
//!
//! Grid: `rows × cols` square cells of `cell_size` metres. Cell (row, col) covers world
//! x ∈ [origin.x + col·s, origin.x + (col+1)·s) and y ∈ [origin.y + row·s, …): columns
//! run along world +x, rows along world +y (draw with rows flipped for a north-up picture).
//!
//! Layers, one byte per cell in [`OccupancyMap::cells`]: bit 0 obstacle (a point in the
//! height band was seen there), bit 1 explored (any valid point landed there), bit 2
//! collision (marked by the rules after a blocked forward step), bit 3 visited (the robot's
//! centre passed through it). A second byte per cell holds the planning mask: obstacles
//! dilated by the robot radius, kept up to date incrementally as obstacles appear. The
//! mask is what target selection sees; the planner opens the robot's own footprint and the
//! visited cells on top of it ([`OccupancyMap::opened_for`]). Memory per episode: 2 bytes
//! per cell, i.e. 461 KB for the default 480 × 480 map; the 1-byte hit-count layer exists only during an update,
//! and the per-camera ray tables are shared by every map with the same camera. A snapshot ([`OccupancyMap::to_bytes`]) stores the layer byte
//! deflated, typically a few KB.

use std::io::{Read, Write};
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::geometry::{CameraModel, DepthImage, GeometryError, Pose2};

/// Obstacle bit of a cell.
pub const OBSTACLE: u8 = 1;
/// Explored bit of a cell.
pub const EXPLORED: u8 = 2;
/// Collision bit of a cell.
pub const COLLISION: u8 = 4;
/// Visited bit of a cell: the robot's centre was there, so the floor is known to carry it.
pub const VISITED: u8 = 8;

/// Mapping parameters (ARCHITECTURE.md §4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MapConfig {
    /// Cell side (m).
    pub cell_size: f64,
    /// Initial side of the square map (cells); 480 = 24 m at 5 cm.
    pub initial_cells: usize,
    /// Largest side the map may grow to (cells); beyond it, the map recentres.
    pub max_cells: usize,
    /// Grow or recentre when the robot comes this close to an edge (m).
    pub edge_margin: f64,
    /// Cells added on a side when growing.
    pub grow_cells: usize,
    /// Depth used for mapping up to this range (m).
    pub max_depth: f64,
    /// Lowest obstacle height above the floor (m).
    pub obstacle_min_height: f64,
    /// Highest obstacle height above the floor (m).
    pub obstacle_max_height: f64,
    /// Depth frames are sampled down to at most this many columns…
    pub sample_width: u32,
    /// …and rows.
    pub sample_height: u32,
    /// Points in the band needed in one update to mark an obstacle cell.
    pub min_obstacle_points: u8,
    /// Drop new obstacle cells with no obstacle among their 8 neighbours.
    pub remove_specks: bool,
    /// Robot radius for dilation (m).
    pub robot_radius: f64,
    /// Longest move between two poses whose straight segment is marked visited (m);
    /// beyond it (a jump, or a long waypoint run that may have turned corners) only the
    /// new pose's cell is.
    pub visited_max_step: f64,
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            cell_size: 0.05,
            initial_cells: 480,
            max_cells: 1200,
            edge_margin: 6.0,
            grow_cells: 120,
            max_depth: 5.0,
            obstacle_min_height: 0.25,
            obstacle_max_height: 0.85,
            sample_width: 160,
            sample_height: 120,
            min_obstacle_points: 1,
            remove_specks: true,
            robot_radius: 0.15,
            visited_max_step: 1.0,
        }
    }
}

/// Mapping errors.
#[derive(Debug, Error, PartialEq)]
pub enum MapError {
    /// A view's depth image is malformed.
    #[error("view {view}: {source}")]
    View {
        /// Index of the view.
        view: usize,
        /// What was wrong.
        source: GeometryError,
    },
    /// A pose is not finite.
    #[error("pose is not finite")]
    BadPose,
    /// A snapshot could not be decoded.
    #[error("map snapshot: {0}")]
    Snapshot(String),
    /// The configuration is unusable.
    #[error("map config: {0}")]
    Config(String),
}

/// What one update did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct UpdateStats {
    /// Valid depth samples projected.
    pub points: usize,
    /// Obstacle cells newly set.
    pub new_obstacles: usize,
    /// Candidate cells dropped as specks.
    pub specks_removed: usize,
    /// Whether the map grew or recentred first.
    pub reframed: bool,
}

/// Per-camera table of sampled pixels and their rays (point = ray · depth).
#[derive(Debug)]
struct RayTable {
    camera: CameraModel,
    sampling: (u32, u32),
    /// (pixel index into the depth image, ray in the camera frame).
    rays: Vec<(u32, [f32; 3])>,
}

/// The ray tables in use by any map, so episodes with the same cameras share one table
/// (≈0.3 MB per 640×480 camera) instead of each holding its own.
static RAY_TABLES: std::sync::Mutex<Vec<std::sync::Weak<RayTable>>> =
    std::sync::Mutex::new(Vec::new());

fn shared_ray_table(cam: &CameraModel, sampling: (u32, u32)) -> Arc<RayTable> {
    let mut tables = RAY_TABLES.lock().unwrap_or_else(|e| e.into_inner());
    tables.retain(|w| w.strong_count() > 0);
    if let Some(t) = tables
        .iter()
        .filter_map(std::sync::Weak::upgrade)
        .find(|t| t.camera == *cam && t.sampling == sampling)
    {
        return t;
    }
    let (sw, sh) = sampling;
    let mut rays = Vec::new();
    let mut row = sh / 2;
    while row < cam.height {
        let mut col = sw / 2;
        while col < cam.width {
            let p = cam.unproject_camera(f64::from(col) + 0.5, f64::from(row) + 0.5, 1.0);
            rays.push((row * cam.width + col, [p.x as f32, p.y as f32, p.z as f32]));
            col += sw;
        }
        row += sh;
    }
    let table = Arc::new(RayTable {
        camera: *cam,
        sampling,
        rays,
    });
    tables.push(Arc::downgrade(&table));
    table
}

/// The occupancy map of one episode.
#[derive(Debug, Clone)]
pub struct OccupancyMap {
    config: MapConfig,
    rows: usize,
    cols: usize,
    origin: [f64; 2],
    cells: Vec<u8>,
    blocked: Vec<u8>,
    /// Hit counts of the update in progress; empty between updates (memory per episode).
    scratch: Vec<u8>,
    touched: Vec<u32>,
    disc: Vec<(i32, i32)>,
    rays: Vec<Arc<RayTable>>,
}

fn check_config(c: &MapConfig) -> Result<(), MapError> {
    if !(c.cell_size.is_finite() && c.cell_size > 0.0) {
        return Err(MapError::Config("cell_size must be > 0".into()));
    }
    if c.initial_cells < 16 || c.initial_cells > c.max_cells || c.max_cells > 8192 {
        return Err(MapError::Config(
            "need 16 <= initial_cells <= max_cells <= 8192".into(),
        ));
    }
    if !(c.edge_margin.is_finite() && c.edge_margin >= 0.0)
        || 2.0 * c.edge_margin / c.cell_size >= c.initial_cells as f64
    {
        return Err(MapError::Config(
            "edge_margin must leave room in the initial map".into(),
        ));
    }
    if !(c.robot_radius.is_finite() && c.robot_radius >= 0.0 && c.robot_radius < 2.0) {
        return Err(MapError::Config("robot_radius must be in [0, 2) m".into()));
    }
    // Bounds the cells one trail segment walks.
    if !(c.visited_max_step.is_finite() && (0.0..=10.0).contains(&c.visited_max_step)) {
        return Err(MapError::Config(
            "visited_max_step must be in [0, 10] m".into(),
        ));
    }
    Ok(())
}

/// Radius (cells) of the dilation disc, which is also the robot's footprint.
fn disc_radius(c: &MapConfig) -> i32 {
    (c.robot_radius / c.cell_size).round() as i32
}

/// Bits no footprint or visited rule may open: something was seen or hit there.
const HARD: u8 = OBSTACLE | COLLISION;

impl OccupancyMap {
    /// An empty map of `initial_cells` square centred on `centre` (world x, y).
    pub fn new(config: MapConfig, centre: [f64; 2]) -> Result<Self, MapError> {
        check_config(&config)?;
        if !(centre[0].is_finite() && centre[1].is_finite()) {
            return Err(MapError::BadPose);
        }
        let n = config.initial_cells;
        let half = n as f64 * config.cell_size / 2.0;
        let r = disc_radius(&config);
        let disc = (-r..=r)
            .flat_map(|dr| (-r..=r).map(move |dc| (dr, dc)))
            .filter(|(dr, dc)| dr * dr + dc * dc <= r * r)
            .collect();
        Ok(Self {
            rows: n,
            cols: n,
            origin: [centre[0] - half, centre[1] - half],
            cells: vec![0; n * n],
            blocked: vec![0; n * n],
            scratch: Vec::new(),
            touched: Vec::new(),
            disc,
            rays: Vec::new(),
            config,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &MapConfig {
        &self.config
    }
    /// Rows (cells along world y).
    pub fn rows(&self) -> usize {
        self.rows
    }
    /// Columns (cells along world x).
    pub fn cols(&self) -> usize {
        self.cols
    }
    /// Cell side (m).
    pub fn cell_size(&self) -> f64 {
        self.config.cell_size
    }
    /// World (x, y) of the outer corner of cell (0, 0).
    pub fn origin(&self) -> [f64; 2] {
        self.origin
    }
    /// The layer bytes (row-major; bits [`OBSTACLE`], [`EXPLORED`], [`COLLISION`],
    /// [`VISITED`]).
    pub fn cells(&self) -> &[u8] {
        &self.cells
    }
    /// The planning mask (row-major; non-zero = blocked: dilated obstacle or collision).
    pub fn blocked_layer(&self) -> &[u8] {
        &self.blocked
    }

    /// Cell of a world point, `None` outside the map.
    pub fn world_to_cell(&self, p: [f64; 2]) -> Option<(usize, usize)> {
        let (r, c) = self.world_to_cell_signed(p);
        if r < 0 || c < 0 || r as usize >= self.rows || c as usize >= self.cols {
            None
        } else {
            Some((r as usize, c as usize))
        }
    }

    /// Cell coordinates of a world point, possibly outside the map.
    pub fn world_to_cell_signed(&self, p: [f64; 2]) -> (i64, i64) {
        let s = self.config.cell_size;
        let c = ((p[0] - self.origin[0]) / s).floor();
        let r = ((p[1] - self.origin[1]) / s).floor();
        // Clamped so absurd (but finite) inputs cannot overflow later arithmetic.
        (r.clamp(-1e12, 1e12) as i64, c.clamp(-1e12, 1e12) as i64)
    }

    /// World centre of a cell.
    pub fn cell_to_world(&self, row: usize, col: usize) -> [f64; 2] {
        let s = self.config.cell_size;
        [
            self.origin[0] + (col as f64 + 0.5) * s,
            self.origin[1] + (row as f64 + 0.5) * s,
        ]
    }

    fn index(&self, row: usize, col: usize) -> Option<usize> {
        (row < self.rows && col < self.cols).then_some(row * self.cols + col)
    }

    fn bits(&self, row: usize, col: usize) -> u8 {
        self.index(row, col)
            .and_then(|i| self.cells.get(i).copied())
            .unwrap_or(0)
    }

    /// Whether an obstacle was seen in the cell.
    pub fn obstacle(&self, row: usize, col: usize) -> bool {
        self.bits(row, col) & OBSTACLE != 0
    }
    /// Whether the cell was explored.
    pub fn explored(&self, row: usize, col: usize) -> bool {
        self.bits(row, col) & EXPLORED != 0
    }
    /// Whether a collision was marked in the cell.
    pub fn collision(&self, row: usize, col: usize) -> bool {
        self.bits(row, col) & COLLISION != 0
    }
    /// Whether the robot's centre passed through the cell.
    pub fn visited(&self, row: usize, col: usize) -> bool {
        self.bits(row, col) & VISITED != 0
    }
    /// Whether the cell is blocked in the planning mask (dilated obstacles and collisions;
    /// outside the map counts as blocked). Choosing a target keeps to this strict mask —
    /// the projection's pull-back and `progress.rs`'s free floor — so a target never lands
    /// in the inflation, not even on the robot's trail beside a wall; only the planner
    /// opens cells ([`Self::opened_for`]), and the velocity form's clearance reads the raw
    /// obstacle bits.
    pub fn blocked(&self, row: usize, col: usize) -> bool {
        self.index(row, col)
            .and_then(|i| self.blocked.get(i).copied())
            .is_none_or(|b| b != 0)
    }
    /// Whether the world point's cell is free in the planning mask ([`Self::blocked`]).
    pub fn traversable_at(&self, p: [f64; 2]) -> bool {
        self.world_to_cell(p)
            .is_some_and(|(r, c)| !self.blocked(r, c))
    }

    /// The dilation disc (cell offsets), which is also the robot's footprint.
    pub fn footprint(&self) -> &[(i32, i32)] {
        &self.disc
    }

    /// Whether the planner treats a cell as free for a robot at cell `robot` although the
    /// mask may block it: a cell that is neither a raw obstacle nor a collision mark, and
    /// is either visited or under the robot's footprint. The robot stands in its own
    /// footprint, and it has been on its visited cells, so the inflation must not wall it
    /// in when an obstacle is first seen close by.
    pub fn opened_for(&self, robot: (usize, usize), row: usize, col: usize) -> bool {
        let bits = self.bits(row, col);
        if self.index(row, col).is_none() || bits & HARD != 0 {
            return false;
        }
        let (dr, dc) = (row as i64 - robot.0 as i64, col as i64 - robot.1 as i64);
        let r = i64::from(disc_radius(&self.config));
        bits & VISITED != 0 || dr * dr + dc * dc <= r * r
    }

    /// Marks the robot's centre cell at `to` visited, and the cells the straight segment
    /// from `from` crosses (4-connected, so the Fast Marching front can follow it) when
    /// the move is at most `visited_max_step` and crosses no raw obstacle or collision
    /// mark (a longer or blocked segment is not a path the robot is known to have taken).
    /// Returns cells newly marked.
    pub fn mark_visited(&mut self, from: Option<[f64; 2]>, to: [f64; 2]) -> usize {
        if !(to[0].is_finite() && to[1].is_finite()) {
            return 0;
        }
        let mut cells = Vec::new();
        if let Some(a) = from
            && a[0].is_finite()
            && a[1].is_finite()
            && (to[0] - a[0]).hypot(to[1] - a[1]) <= self.config.visited_max_step
        {
            cells = self.segment_cells(a, to);
            if cells.iter().any(|&(r, c)| self.bits(r, c) & HARD != 0) {
                cells.clear();
            }
        }
        if cells.is_empty() {
            cells.extend(self.world_to_cell(to));
        }
        let mut marked = 0;
        for (r, c) in cells {
            if let Some(i) = self.index(r, c)
                && let Some(b) = self.cells.get_mut(i)
            {
                if *b & VISITED == 0 {
                    marked += 1;
                }
                *b |= VISITED;
            }
        }
        marked
    }

    /// Cells crossed by the segment a→b, in order (grid traversal, one axis step at a
    /// time); cells outside the map are left out.
    fn segment_cells(&self, a: [f64; 2], b: [f64; 2]) -> Vec<(usize, usize)> {
        let s = self.config.cell_size;
        let (mut r, mut c) = self.world_to_cell_signed(a);
        let (er, ec) = self.world_to_cell_signed(b);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let (sc, sr) = ((ec - c).signum(), (er - r).signum());
        // Parameter t ∈ [0, 1] along the segment at which the next column / row boundary
        // is crossed, and the t between boundaries.
        let first = |p: f64, o: f64, idx: i64, step: i64, d: f64| {
            if step == 0 || d == 0.0 {
                return f64::INFINITY;
            }
            let edge = o + (idx + i64::from(step > 0)) as f64 * s;
            (edge - p) / d
        };
        let mut tx = first(a[0], self.origin[0], c, sc, dx);
        let mut ty = first(a[1], self.origin[1], r, sr, dy);
        let (ddx, ddy) = (s / dx.abs(), s / dy.abs());
        let steps = (er - r).unsigned_abs() + (ec - c).unsigned_abs();
        let mut out = Vec::with_capacity(steps as usize + 1);
        let push = |r: i64, c: i64, out: &mut Vec<(usize, usize)>| {
            if r >= 0 && c >= 0 && (r as usize) < self.rows && (c as usize) < self.cols {
                out.push((r as usize, c as usize));
            }
        };
        push(r, c, &mut out);
        for _ in 0..steps {
            // Rounding may pick the wrong axis at the very end: never step past the end cell.
            if r == er || (c != ec && tx < ty) {
                c += sc;
                tx += ddx;
            } else {
                r += sr;
                ty += ddy;
            }
            push(r, c, &mut out);
        }
        out
    }

    /// Number of cells with the given bit set.
    pub fn count(&self, bit: u8) -> usize {
        self.cells.iter().filter(|&&b| b & bit != 0).count()
    }

    /// Sets the obstacle bit of a cell (maps built from known geometry, tests).
    pub fn set_obstacle(&mut self, row: usize, col: usize) {
        if let Some(i) = self.index(row, col) {
            self.commit_obstacle(i);
        }
    }

    /// Marks the explored bit of a cell.
    pub fn set_explored(&mut self, row: usize, col: usize) {
        if let Some(i) = self.index(row, col)
            && let Some(b) = self.cells.get_mut(i)
        {
            *b |= EXPLORED;
        }
    }

    fn commit_obstacle(&mut self, i: usize) -> bool {
        let Some(b) = self.cells.get_mut(i) else {
            return false;
        };
        if *b & OBSTACLE != 0 {
            return false;
        }
        *b |= OBSTACLE | EXPLORED;
        self.stamp(i);
        true
    }

    /// Marks the dilation disc around cell `i` as blocked.
    fn stamp(&mut self, i: usize) {
        let (r, c) = ((i / self.cols) as i64, (i % self.cols) as i64);
        for &(dr, dc) in &self.disc {
            let (rr, cc) = (r + i64::from(dr), c + i64::from(dc));
            if rr >= 0
                && cc >= 0
                && (rr as usize) < self.rows
                && (cc as usize) < self.cols
                && let Some(b) = self.blocked.get_mut(rr as usize * self.cols + cc as usize)
            {
                *b = 1;
            }
        }
    }

    /// Rebuilds the planning mask from the layers.
    fn rebuild_blocked(&mut self) {
        self.blocked.clear();
        self.blocked.resize(self.rows * self.cols, 0);
        for i in 0..self.cells.len() {
            let bits = self.cells.get(i).copied().unwrap_or(0);
            if bits & OBSTACLE != 0 {
                self.stamp(i);
            }
            if bits & COLLISION != 0
                && let Some(b) = self.blocked.get_mut(i)
            {
                *b = 1;
            }
        }
    }

    /// Removes every obstacle cell that has no obstacle among its 8 neighbours.
    pub fn remove_isolated_obstacles(&mut self) -> usize {
        let mut removed = Vec::new();
        for r in 0..self.rows {
            for c in 0..self.cols {
                if self.obstacle(r, c) && !self.has_obstacle_neighbour(r, c, false) {
                    removed.push(r * self.cols + c);
                }
            }
        }
        for &i in &removed {
            if let Some(b) = self.cells.get_mut(i) {
                *b &= !OBSTACLE;
            }
        }
        if !removed.is_empty() {
            self.rebuild_blocked();
        }
        removed.len()
    }

    /// Whether an 8-neighbour is an obstacle (or, with `candidates`, has pending hits).
    fn has_obstacle_neighbour(&self, r: usize, c: usize, candidates: bool) -> bool {
        let min = self.config.min_obstacle_points.max(1);
        for dr in -1i64..=1 {
            for dc in -1i64..=1 {
                if dr == 0 && dc == 0 {
                    continue;
                }
                let (rr, cc) = (r as i64 + dr, c as i64 + dc);
                if rr < 0 || cc < 0 || rr as usize >= self.rows || cc as usize >= self.cols {
                    continue;
                }
                let i = rr as usize * self.cols + cc as usize;
                if self.cells.get(i).is_some_and(|b| b & OBSTACLE != 0) {
                    return true;
                }
                if candidates && self.scratch.get(i).is_some_and(|&h| h >= min) {
                    return true;
                }
            }
        }
        false
    }

    /// Integrates posed depth views: each view's depth (sampled down to at most
    /// `sample_width × sample_height`) becomes points; points in the height band mark
    /// obstacles, all points mark explored. Grows or recentres the map first if the robot
    /// is near an edge. A malformed view is an error and changes nothing.
    pub fn update(
        &mut self,
        pose: &Pose2,
        views: &[(CameraModel, &DepthImage)],
    ) -> Result<UpdateStats, MapError> {
        if !(pose.x.is_finite() && pose.y.is_finite() && pose.yaw.is_finite()) {
            return Err(MapError::BadPose);
        }
        for (k, (cam, img)) in views.iter().enumerate() {
            img.check_for(cam)
                .map_err(|source| MapError::View { view: k, source })?;
        }
        let mut stats = UpdateStats {
            reframed: self.ensure_room(pose),
            ..UpdateStats::default()
        };
        self.mark_visited(None, [pose.x, pose.y]);
        let s = self.config.cell_size as f32;
        let (ox, oy) = (self.origin[0], self.origin[1]);
        let (zmin, zmax) = (
            self.config.obstacle_min_height as f32,
            self.config.obstacle_max_height as f32,
        );
        let min_hits = self.config.min_obstacle_points.max(1);
        self.scratch = vec![0; self.rows * self.cols];
        for (cam, img) in views {
            let table = self.ray_table(cam);
            let Some(table) = self.rays.get(table) else {
                continue;
            };
            let iso = cam.world_from_camera(pose);
            let m = iso.rotation.to_rotation_matrix();
            let m = m.matrix();
            // Rotation in f32, translation relative to the map origin (keeps f32 precise).
            let rot = [
                [m[(0, 0)] as f32, m[(0, 1)] as f32, m[(0, 2)] as f32],
                [m[(1, 0)] as f32, m[(1, 1)] as f32, m[(1, 2)] as f32],
                [m[(2, 0)] as f32, m[(2, 1)] as f32, m[(2, 2)] as f32],
            ];
            let t = iso.translation.vector;
            let (tx, ty, tz) = ((t.x - ox) as f32, (t.y - oy) as f32, t.z as f32);
            let dmin = cam.min_depth.max(0.0) as f32;
            let dmax = cam.max_depth.min(self.config.max_depth) as f32;
            let inv = 1.0 / s;
            let (rows, cols) = (self.rows as f32, self.cols as f32);
            for &(pix, ray) in &table.rays {
                let Some(&d) = img.data.get(pix as usize) else {
                    continue;
                };
                // NaN fails both comparisons.
                if !(d >= dmin && d <= dmax && d > 0.0) {
                    continue;
                }
                let (cx, cy, cz) = (ray[0] * d, ray[1] * d, ray[2] * d);
                let wx = rot[0][0] * cx + rot[0][1] * cy + rot[0][2] * cz + tx;
                let wy = rot[1][0] * cx + rot[1][1] * cy + rot[1][2] * cz + ty;
                let wz = rot[2][0] * cx + rot[2][1] * cy + rot[2][2] * cz + tz;
                let fc = wx * inv;
                let fr = wy * inv;
                if !(fc >= 0.0 && fr >= 0.0 && fc < cols && fr < rows) {
                    continue;
                }
                stats.points += 1;
                let i = fr as usize * self.cols + fc as usize;
                if let Some(b) = self.cells.get_mut(i) {
                    *b |= EXPLORED;
                }
                if wz >= zmin
                    && wz <= zmax
                    && let Some(h) = self.scratch.get_mut(i)
                {
                    if *h == 0 {
                        self.touched.push(i as u32);
                    }
                    *h = h.saturating_add(1);
                }
            }
        }
        let touched = std::mem::take(&mut self.touched);
        for &i in &touched {
            let i = i as usize;
            if self.scratch.get(i).is_some_and(|&h| h >= min_hits) {
                let (r, c) = (i / self.cols, i % self.cols);
                if self.config.remove_specks && !self.has_obstacle_neighbour(r, c, true) {
                    stats.specks_removed += 1;
                    continue;
                }
                if self.commit_obstacle(i) {
                    stats.new_obstacles += 1;
                }
            }
        }
        for &i in &touched {
            if let Some(h) = self.scratch.get_mut(i as usize) {
                *h = 0;
            }
        }
        drop(touched);
        // Between updates the map keeps only its layers.
        self.scratch = Vec::new();
        self.touched = Vec::new();
        Ok(stats)
    }

    /// Index of the ray table for `cam`, found or built on first use.
    fn ray_table(&mut self, cam: &CameraModel) -> usize {
        let sw = cam.width.div_ceil(self.config.sample_width.max(1)).max(1);
        let sh = cam.height.div_ceil(self.config.sample_height.max(1)).max(1);
        if let Some(i) = self
            .rays
            .iter()
            .position(|t| t.camera == *cam && t.sampling == (sw, sh))
        {
            return i;
        }
        // A handful of camera models per episode; drop the oldest beyond that.
        if self.rays.len() >= 8 {
            self.rays.remove(0);
        }
        self.rays.push(shared_ray_table(cam, (sw, sh)));
        self.rays.len() - 1
    }

    /// Marks collision cells in a robot-frame rectangle: `ahead` = (from, to) metres in
    /// front of the robot, `half_width` metres to each side. Returns cells newly marked.
    pub fn mark_collision(&mut self, pose: &Pose2, ahead: (f64, f64), half_width: f64) -> usize {
        let s = self.config.cell_size;
        let step = s / 2.0;
        let (cy, sy) = (pose.yaw.cos(), pose.yaw.sin());
        let mut marked = 0;
        let mut f = ahead.0;
        while f <= ahead.1 + 1e-9 {
            let mut l = -half_width;
            while l <= half_width + 1e-9 {
                let p = [pose.x + f * cy - l * sy, pose.y + f * sy + l * cy];
                if let Some((r, c)) = self.world_to_cell(p)
                    && let Some(i) = self.index(r, c)
                    && let (Some(b), Some(bl)) = (self.cells.get_mut(i), self.blocked.get_mut(i))
                {
                    if *b & COLLISION == 0 {
                        marked += 1;
                    }
                    *b |= COLLISION;
                    *bl = 1;
                }
                l += step;
            }
            f += step;
        }
        marked
    }

    /// Grows (up to `max_cells`) or recentres when `pose` is within `edge_margin` of an
    /// edge. Returns whether the frame changed.
    pub fn ensure_room(&mut self, pose: &Pose2) -> bool {
        let s = self.config.cell_size;
        let margin = (self.config.edge_margin / s).ceil() as i64;
        let (r, c) = self.world_to_cell_signed([pose.x, pose.y]);
        let (rows, cols) = (self.rows as i64, self.cols as i64);
        let grow = self.config.grow_cells.max(1) as i64;
        let max = self.config.max_cells as i64;
        // Per axis: (cells added before, new size).
        let axis = |pos: i64, size: i64| -> (i64, i64) {
            let low = pos < margin;
            let high = pos >= size - margin;
            if low == high {
                // Well inside (or the map is smaller than two margins: leave it).
                return (0, size);
            }
            let need = if low {
                margin - pos
            } else {
                pos - (size - margin) + 1
            };
            let add = need.max(grow);
            if size + add <= max {
                return if low {
                    (add, size + add)
                } else {
                    (0, size + add)
                };
            }
            // At the size limit: recentre on the robot, keeping the size.
            (size / 2 - pos, size)
        };
        let (add_r, new_rows) = axis(r, rows);
        let (add_c, new_cols) = axis(c, cols);
        if add_r == 0 && add_c == 0 && new_rows == rows && new_cols == cols {
            return false;
        }
        self.reframe(add_r, add_c, new_rows as usize, new_cols as usize);
        true
    }

    /// New frame: old cell (r, c) moves to (r + add_r, c + add_c); cells outside are lost.
    fn reframe(&mut self, add_r: i64, add_c: i64, rows: usize, cols: usize) {
        let mut cells = vec![0u8; rows * cols];
        for r in 0..self.rows {
            let nr = r as i64 + add_r;
            if nr < 0 || nr as usize >= rows {
                continue;
            }
            for c in 0..self.cols {
                let nc = c as i64 + add_c;
                if nc < 0 || nc as usize >= cols {
                    continue;
                }
                if let (Some(dst), Some(&src)) = (
                    cells.get_mut(nr as usize * cols + nc as usize),
                    self.cells.get(r * self.cols + c),
                ) {
                    *dst = src;
                }
            }
        }
        let s = self.config.cell_size;
        self.origin = [
            self.origin[0] - add_c as f64 * s,
            self.origin[1] - add_r as f64 * s,
        ];
        self.rows = rows;
        self.cols = cols;
        self.cells = cells;
        self.rebuild_blocked();
    }

    /// Compact snapshot: a small header and the deflated layer bytes. The planning mask
    /// is rebuilt on load.
    pub fn to_bytes(&self) -> Result<Vec<u8>, MapError> {
        let mut out = Vec::with_capacity(64);
        out.extend_from_slice(b"LVMAP1\0\0");
        out.extend_from_slice(&(self.rows as u32).to_le_bytes());
        out.extend_from_slice(&(self.cols as u32).to_le_bytes());
        out.extend_from_slice(&self.config.cell_size.to_le_bytes());
        out.extend_from_slice(&self.origin[0].to_le_bytes());
        out.extend_from_slice(&self.origin[1].to_le_bytes());
        let mut enc = flate2::write::DeflateEncoder::new(out, flate2::Compression::fast());
        enc.write_all(&self.cells)
            .map_err(|e| MapError::Snapshot(e.to_string()))?;
        enc.finish().map_err(|e| MapError::Snapshot(e.to_string()))
    }

    /// Restores a snapshot made by [`OccupancyMap::to_bytes`] with `config` (whose
    /// `cell_size` must match the snapshot's).
    pub fn from_bytes(config: MapConfig, bytes: &[u8]) -> Result<Self, MapError> {
        let bad = |m: &str| MapError::Snapshot(m.to_string());
        if bytes.len() < 40 || bytes.get(..8) != Some(b"LVMAP1\0\0") {
            return Err(bad("not a map snapshot"));
        }
        let u32_at = |o: usize| -> Result<u32, MapError> {
            let b: [u8; 4] = bytes
                .get(o..o + 4)
                .and_then(|s| s.try_into().ok())
                .ok_or_else(|| bad("truncated header"))?;
            Ok(u32::from_le_bytes(b))
        };
        let f64_at = |o: usize| -> Result<f64, MapError> {
            let b: [u8; 8] = bytes
                .get(o..o + 8)
                .and_then(|s| s.try_into().ok())
                .ok_or_else(|| bad("truncated header"))?;
            Ok(f64::from_le_bytes(b))
        };
        let rows = u32_at(8)? as usize;
        let cols = u32_at(12)? as usize;
        let cell = f64_at(16)?;
        let origin = [f64_at(24)?, f64_at(32)?];
        if rows == 0 || cols == 0 || rows > 8192 || cols > 8192 {
            return Err(bad("bad size"));
        }
        if (cell - config.cell_size).abs() > 1e-12 {
            return Err(bad("cell size differs from the configuration"));
        }
        if !(origin[0].is_finite() && origin[1].is_finite()) {
            return Err(bad("bad origin"));
        }
        let mut cells = Vec::with_capacity(rows * cols);
        let payload = bytes.get(40..).unwrap_or(&[]);
        flate2::read::DeflateDecoder::new(payload)
            .take((rows * cols + 1) as u64)
            .read_to_end(&mut cells)
            .map_err(|e| MapError::Snapshot(e.to_string()))?;
        if cells.len() != rows * cols {
            return Err(bad("layer size does not match the header"));
        }
        let mut map = Self::new(config, [0.0, 0.0])?;
        map.rows = rows;
        map.cols = cols;
        map.origin = origin;
        map.cells = cells;
        map.rebuild_blocked();
        Ok(map)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    /// Depth of a wall `dist` metres in front of a level camera (z-depth is constant).
    fn wall_view(cam: &CameraModel, dist: f32) -> DepthImage {
        DepthImage::new(
            cam.width,
            cam.height,
            vec![dist; (cam.width * cam.height) as usize],
        )
        .unwrap()
    }

    #[test]
    fn wall_in_front_becomes_an_obstacle_line() {
        let mut map = OccupancyMap::new(MapConfig::default(), [0.0, 0.0]).unwrap();
        let cam = CameraModel::r2r(0.0);
        let img = wall_view(&cam, 2.0);
        let stats = map.update(&Pose2::default(), &[(cam, &img)]).unwrap();
        assert!(stats.points > 10_000);
        assert!(stats.new_obstacles > 20);
        // Cells at x = 2.0 m straight ahead are obstacles; nearer cells are free.
        let (r, c) = map.world_to_cell([2.01, 0.0]).unwrap();
        assert!(map.obstacle(r, c));
        let (r1, c1) = map.world_to_cell([1.0, 0.0]).unwrap();
        assert!(!map.obstacle(r1, c1));
        // Dilation blocks the approach but not the robot.
        assert!(map.blocked(r, c - 2));
        assert!(!map.traversable_at([2.0, 0.0]));
        assert!(map.traversable_at([1.0, 0.0]));
        // Nothing behind the robot was seen.
        let (rb, cb) = map.world_to_cell([-2.0, 0.0]).unwrap();
        assert!(!map.explored(rb, cb));
    }

    #[test]
    fn floor_points_explore_without_obstacles() {
        let mut map = OccupancyMap::new(MapConfig::default(), [0.0, 0.0]).unwrap();
        let mut cam = CameraModel::r2r(0.0);
        cam.pitch = 0.5;
        // Flat floor seen by a pitched camera: z-depth of the floor for each pixel.
        let mut data = vec![0.0f32; 640 * 480];
        for v in 0..480 {
            for u in 0..640 {
                let ray = cam.unproject(&Pose2::default(), u as f64 + 0.5, v as f64 + 0.5, 1.0);
                let dz = ray.z - cam.mount_height; // per unit depth
                if dz < -1e-6 {
                    data[v * 640 + u] = (cam.mount_height / -dz) as f32;
                }
            }
        }
        let img = DepthImage::new(640, 480, data).unwrap();
        let stats = map.update(&Pose2::default(), &[(cam, &img)]).unwrap();
        assert_eq!(stats.new_obstacles, 0);
        assert!(map.count(EXPLORED) > 500);
    }

    #[test]
    fn specks_are_dropped() {
        let mut map = OccupancyMap::new(MapConfig::default(), [0.0, 0.0]).unwrap();
        let mut cam = CameraModel::r2r(0.0);
        cam.width = 8;
        cam.height = 6;
        cam.intrinsics = crate::robot_action::geometry::Intrinsics::from_hfov(1.5, 8, 6);
        // One pixel sees something at obstacle height; everything else is invalid.
        let mut data = vec![0.0f32; 48];
        data[3 * 8 + 4] = 3.0;
        let img = DepthImage::new(8, 6, data).unwrap();
        let stats = map.update(&Pose2::default(), &[(cam, &img)]).unwrap();
        assert_eq!(stats.new_obstacles, 0);
        assert_eq!(stats.specks_removed, 1);
    }

    /// A small map that grows soon (200 cells, 2 m margin, up to 320).
    fn growing_config() -> MapConfig {
        MapConfig {
            initial_cells: 200,
            max_cells: 320,
            edge_margin: 2.0,
            grow_cells: 60,
            ..MapConfig::default()
        }
    }

    #[test]
    fn grows_near_the_edge_and_keeps_what_it_saw() {
        let cfg = growing_config();
        let mut map = OccupancyMap::new(cfg, [0.0, 0.0]).unwrap();
        map.set_obstacle(100, 100);
        map.set_obstacle(100, 101);
        let w = map.cell_to_world(100, 100);
        // Walk east until the map must grow, then until it must recentre.
        let mut grew = false;
        for k in 0..40 {
            let pose = Pose2::new(k as f64 * 0.5, 0.0, 0.0);
            if map.ensure_room(&pose) {
                grew = true;
            }
            let (r, c) = map.world_to_cell([pose.x, pose.y]).unwrap();
            assert!(
                c >= 40 && c + 40 <= map.cols(),
                "robot too close to the edge"
            );
            let _ = r;
        }
        assert!(grew);
        assert_eq!(map.cols(), 320);
        assert_eq!(map.rows(), 200);
        // The obstacle seen at the start is still at the same world place if in frame.
        if let Some((r, c)) = map.world_to_cell(w) {
            assert!(map.obstacle(r, c));
        }
    }

    #[test]
    fn collision_marks_cells_ahead() {
        let mut map = OccupancyMap::new(MapConfig::default(), [0.0, 0.0]).unwrap();
        let n = map.mark_collision(
            &Pose2::new(0.0, 0.0, std::f64::consts::FRAC_PI_2),
            (0.2, 0.3),
            0.1,
        );
        assert!(n >= 6);
        let (r, c) = map.world_to_cell([0.0, 0.25]).unwrap();
        assert!(map.collision(r, c) && map.blocked(r, c));
        let (r2, c2) = map.world_to_cell([0.25, 0.0]).unwrap();
        assert!(!map.blocked(r2, c2));
    }

    #[test]
    fn snapshot_round_trip() {
        let mut map = OccupancyMap::new(MapConfig::default(), [3.0, -2.0]).unwrap();
        for c in 100..200 {
            map.set_obstacle(240, c);
        }
        map.mark_collision(&Pose2::new(3.0, -2.0, 0.0), (0.2, 0.3), 0.1);
        let bytes = map.to_bytes().unwrap();
        assert!(bytes.len() < 5_000, "snapshot is {} bytes", bytes.len());
        let back = OccupancyMap::from_bytes(MapConfig::default(), &bytes).unwrap();
        assert_eq!(back.cells(), map.cells());
        assert_eq!(back.blocked_layer(), map.blocked_layer());
        assert_eq!(back.origin(), map.origin());
        assert!(OccupancyMap::from_bytes(MapConfig::default(), &bytes[..30]).is_err());
        let mut corrupt = bytes.clone();
        corrupt.truncate(bytes.len() - 5);
        assert!(OccupancyMap::from_bytes(MapConfig::default(), &corrupt).is_err());
        let other = MapConfig {
            cell_size: 0.1,
            ..MapConfig::default()
        };
        assert!(OccupancyMap::from_bytes(other, &bytes).is_err());
    }

    #[test]
    fn updates_mark_the_robot_cell_visited_and_the_trail_is_4_connected() {
        let mut map = OccupancyMap::new(MapConfig::default(), [0.0, 0.0]).unwrap();
        map.update(&Pose2::new(0.02, 0.02, 0.0), &[]).unwrap();
        let (r, c) = map.world_to_cell([0.02, 0.02]).unwrap();
        assert!(map.visited(r, c) && !map.explored(r, c));
        assert_eq!(map.count(VISITED), 1);
        // A diagonal move of 0.5 m: every crossed cell, each one a 4-neighbour of the last.
        let n = map.mark_visited(Some([0.02, 0.02]), [0.37, 0.37]);
        assert!(n >= 14, "{n}");
        let trail: Vec<(usize, usize)> = (0..map.rows())
            .flat_map(|r| (0..map.cols()).map(move |c| (r, c)))
            .filter(|&(r, c)| map.visited(r, c))
            .collect();
        for &(r, c) in &trail {
            let linked = trail
                .iter()
                .any(|&(r2, c2)| r.abs_diff(r2) + c.abs_diff(c2) == 1);
            assert!(linked, "({r}, {c}) has no 4-neighbour on the trail");
        }
        let end = map.world_to_cell([0.37, 0.37]).unwrap();
        assert!(map.visited(end.0, end.1));
    }

    #[test]
    fn jumps_and_moves_through_obstacles_mark_only_the_new_cell() {
        let mut map = OccupancyMap::new(MapConfig::default(), [0.0, 0.0]).unwrap();
        // Longer than visited_max_step (1 m): a relocalisation, not a path.
        assert_eq!(map.mark_visited(Some([0.0, 0.0]), [2.0, 0.0]), 1);
        // Through a wall: the robot went around it, not along the segment.
        let (r, c) = map.world_to_cell([3.0, 0.0]).unwrap();
        map.set_obstacle(r, c);
        assert_eq!(map.mark_visited(Some([2.6, 0.0]), [3.4, 0.0]), 1);
        assert!(!map.visited(r, c));
        assert_eq!(map.count(VISITED), 2);
        assert_eq!(map.mark_visited(None, [f64::NAN, 0.0]), 0);
    }

    #[test]
    fn visited_cells_survive_snapshots_and_growth() {
        let cfg = growing_config();
        let mut map = OccupancyMap::new(cfg.clone(), [0.0, 0.0]).unwrap();
        let trail = [[0.0, 0.0], [0.25, 0.0], [0.5, 0.1]];
        let mut prev = None;
        for p in trail {
            map.update(&Pose2::new(p[0], p[1], 0.0), &[]).unwrap();
            map.mark_visited(prev, p);
            prev = Some(p);
        }
        map.set_obstacle(100, 110);
        let visited = map.count(VISITED);
        assert!(visited >= 10, "{visited}");
        let back = OccupancyMap::from_bytes(cfg, &map.to_bytes().unwrap()).unwrap();
        assert_eq!(back.cells(), map.cells());
        assert_eq!(back.count(VISITED), visited);
        // Walk east: the map grows (the trail keeps its world place), then recentres (what
        // stays in frame keeps its bit).
        let (mut grown, mut recentred) = (false, false);
        for k in 1..40 {
            let origin = map.origin();
            let cols = map.cols();
            let x = 0.5 * f64::from(k);
            if !map.update(&Pose2::new(x, 0.1, 0.0), &[]).unwrap().reframed {
                continue;
            }
            if map.cols() > cols {
                grown = true;
                for p in trail {
                    let (r, c) = map.world_to_cell(p).unwrap();
                    assert!(map.visited(r, c), "{p:?} after growing");
                }
            } else if map.origin() != origin {
                recentred = true;
            }
            let (r, c) = map.world_to_cell([x - 0.5, 0.1]).unwrap();
            assert!(map.visited(r, c), "last pose before reframing at {x}");
        }
        assert!(grown && recentred && map.cols() == 320);
        // The visited bit is not an obstacle: the mask is the dilation alone.
        let mut only_obstacles = map.clone();
        for b in &mut only_obstacles.cells {
            *b &= !VISITED;
        }
        only_obstacles.rebuild_blocked();
        assert_eq!(only_obstacles.blocked_layer(), map.blocked_layer());
    }

    #[test]
    fn the_footprint_and_visited_cells_open_only_what_nothing_was_seen_on() {
        let cfg = MapConfig {
            robot_radius: 0.18,
            ..MapConfig::default()
        };
        let mut map = OccupancyMap::new(cfg, [0.0, 0.0]).unwrap();
        assert_eq!(map.footprint().len(), 49); // r = 4 cells
        let robot = map.world_to_cell([0.02, 0.02]).unwrap();
        let (r, c) = robot;
        map.set_obstacle(r, c + 2);
        assert!(map.blocked(r, c + 1) && map.opened_for(robot, r, c + 1));
        assert!(
            !map.opened_for(robot, r, c + 2),
            "a raw obstacle stays shut"
        );
        assert!(map.blocked(r, c + 6) && !map.opened_for(robot, r, c + 6));
        map.mark_visited(None, map.cell_to_world(r, c + 6));
        assert!(map.opened_for(robot, r, c + 6));
        map.mark_collision(&Pose2::new(0.02, 0.02, 0.0), (0.05, 0.05), 0.0);
        let (cr, cc) = map.world_to_cell([0.07, 0.02]).unwrap();
        assert_eq!((cr, cc), (r, c + 1));
        assert!(map.collision(cr, cc) && !map.opened_for(robot, cr, cc));
    }

    #[test]
    fn malformed_view_changes_nothing() {
        let mut map = OccupancyMap::new(MapConfig::default(), [0.0, 0.0]).unwrap();
        let cam = CameraModel::r2r(0.0);
        let bad = DepthImage {
            width: 640,
            height: 480,
            data: vec![1.0; 10],
        };
        assert!(map.update(&Pose2::default(), &[(cam, &bad)]).is_err());
        assert_eq!(map.count(EXPLORED), 0);
        assert!(map.update(&Pose2::new(f64::NAN, 0.0, 0.0), &[]).is_err());
    }
}
