//! Path planning on the occupancy map with the Fast Marching field.
//!
//! The geodesic field is computed from the goal over the planning mask (dilated obstacles
//! and collision cells blocked), with cells opened where the robot is known to fit: its
//! own 3×3 cells (as SemExp does), its footprint (the dilation disc around it) and the
//! cells it visited, the last two except raw obstacle and collision cells. Without that, a
//! robot that first sees an obstacle within the inflation radius is walled in by the
//! inflation and every target ends at once as "closest reached". Only the planner's grid
//! is opened; the map's mask stays strict for choosing targets (ARCHITECTURE.md §4,
//! "blocked target"). March stops early once the robot's neighbourhood is settled. The
//! path is a steepest descent on the field from the robot's cell (8-connected, no corner
//! cutting), shortened by line-of-sight on the same opened grid; the short-term goal is the
//! first path cell at least `ring_cells` from the robot (5 cells = 25 cm), or the goal if
//! nearer. An unreachable goal (blocked, outside the map, or disconnected) is
//! replaced by the reachable cell nearest to it in a straight line, and the plan says so.
//!
//! Memory: the planner keeps a traversability copy (1 byte per cell) and the FMM buffers
//! (8 bytes per padded cell): about 2.1 MB for a 480 × 480 map, reused on every replan.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::fmm::{EarlyStop, FmmError, FmmOptions, FmmOrder, FmmSolver};
use super::geometry::Pose2;
use super::mapping::{COLLISION, OBSTACLE, OccupancyMap, VISITED};

/// Planner parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PlannerConfig {
    /// Radius of the short-term-goal ring (cells).
    pub ring_cells: f64,
    /// Fast Marching order.
    pub order: FmmOrder,
    /// Stop marching once the robot's neighbourhood is settled.
    pub early_stop: bool,
    /// Plan first in the bounding box of robot and goal grown by this many cells (the
    /// whole map if they do not connect inside it).
    pub window_margin_cells: usize,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self {
            ring_cells: 5.0,
            order: FmmOrder::Second,
            early_stop: true,
            window_margin_cells: 40,
        }
    }
}

/// Planning errors.
#[derive(Debug, Error, PartialEq)]
pub enum PlanError {
    /// The robot is outside the map.
    #[error("robot at ({0:.2}, {1:.2}) is outside the map")]
    RobotOutside(f64, f64),
    /// The goal is not a finite point.
    #[error("goal is not finite")]
    BadGoal,
    /// Fast Marching rejected its input.
    #[error(transparent)]
    Fmm(#[from] FmmError),
}

/// A plan from the robot to a goal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// Whether the requested goal itself is reachable.
    pub reachable: bool,
    /// The goal asked for.
    pub requested_goal: [f64; 2],
    /// The goal planned to: the requested one, or the nearest reachable cell toward it.
    pub planned_goal: [f64; 2],
    /// Next short-term goal (world).
    pub short_term_goal: [f64; 2],
    /// Simplified path (world), from the robot's position to `planned_goal`.
    pub path: Vec<[f64; 2]>,
    /// Geodesic length from the robot to `planned_goal` (m).
    pub geodesic_distance: f64,
}

/// A planner. Its working buffers (field, grid, path cells: up to 9 bytes per marched
/// cell) are borrowed from a pool shared by all planners for the length of one `plan`, so
/// memory follows the number of plans running at once, not the number of episodes.
#[derive(Debug, Default, Clone)]
pub struct Planner {
    config: PlannerConfig,
    fmm: FmmSolver,
    grid: Vec<u8>,
    win: Window,
    cells: Vec<(usize, usize)>,
}

/// The buffers a plan works in.
#[derive(Default)]
struct Buffers {
    fmm: FmmSolver,
    grid: Vec<u8>,
    cells: Vec<(usize, usize)>,
}

/// Idle buffers kept for the next plans: a few (plans run on a handful of threads).
const POOLED_BUFFERS: usize = 4;
static BUFFERS: std::sync::Mutex<Vec<Buffers>> = std::sync::Mutex::new(Vec::new());

impl Planner {
    fn swap_buffers(&mut self, b: &mut Buffers) {
        std::mem::swap(&mut self.fmm, &mut b.fmm);
        std::mem::swap(&mut self.grid, &mut b.grid);
        std::mem::swap(&mut self.cells, &mut b.cells);
    }
}

/// The part of the map the planner marches on (cells).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
struct Window {
    r0: usize,
    c0: usize,
    rows: usize,
    cols: usize,
}

impl Window {
    /// Bounding box of `a` and `b` grown by `margin` cells, clipped to the map.
    fn around(
        a: (usize, usize),
        b: (usize, usize),
        margin: usize,
        rows: usize,
        cols: usize,
    ) -> Self {
        let r0 = a.0.min(b.0).saturating_sub(margin);
        let c0 = a.1.min(b.1).saturating_sub(margin);
        let r1 = (a.0.max(b.0) + margin + 1).min(rows);
        let c1 = (a.1.max(b.1) + margin + 1).min(cols);
        Self {
            r0,
            c0,
            rows: r1 - r0,
            cols: c1 - c0,
        }
    }

    /// Lower bound (cells) on the length of any route from `a` to `b` (both inside) that
    /// leaves the window: it crosses a side that has map beyond it, so it is at least the
    /// broken line a → side → b, whose shortest length is the distance from `a` to `b`
    /// mirrored in that side. `+inf` when the window is the whole map.
    fn exit_bound(&self, a: (usize, usize), b: (usize, usize), rows: usize, cols: usize) -> f64 {
        let (ar, ac) = (a.0 as f64, a.1 as f64);
        let (br, bc) = (b.0 as f64, b.1 as f64);
        let mirrored = |r: f64, c: f64| (ar - r).hypot(ac - c);
        // Sides lie half a cell outside the window's first and last rows and columns.
        let top = self.r0 as f64 - 0.5;
        let bottom = (self.r0 + self.rows) as f64 - 0.5;
        let left = self.c0 as f64 - 0.5;
        let right = (self.c0 + self.cols) as f64 - 0.5;
        let mut bound = f64::INFINITY;
        if self.r0 > 0 {
            bound = bound.min(mirrored(2.0 * top - br, bc));
        }
        if self.r0 + self.rows < rows {
            bound = bound.min(mirrored(2.0 * bottom - br, bc));
        }
        if self.c0 > 0 {
            bound = bound.min(mirrored(br, 2.0 * left - bc));
        }
        if self.c0 + self.cols < cols {
            bound = bound.min(mirrored(br, 2.0 * right - bc));
        }
        bound
    }
}

const NEIGHBOURS: [(i64, i64); 8] = [
    (-1, 0),
    (1, 0),
    (0, -1),
    (0, 1),
    (-1, -1),
    (-1, 1),
    (1, -1),
    (1, 1),
];

impl Planner {
    /// A planner.
    pub fn new(config: PlannerConfig) -> Self {
        Self {
            config,
            ..Self::default()
        }
    }

    /// The configuration.
    pub fn config(&self) -> &PlannerConfig {
        &self.config
    }

    /// Fills `self.grid` with the traversability of the map window at (r0, c0) of size
    /// h × w: the planning mask, opened on visited cells and the robot's footprint
    /// ([`OccupancyMap::opened_for`]), with the robot's 3×3 cells forced free.
    fn fill_grid(&mut self, map: &OccupancyMap, rc: (usize, usize), win: Window) {
        self.win = win;
        self.grid.clear();
        let blocked = map.blocked_layer();
        let layers = map.cells();
        let hard = OBSTACLE | COLLISION;
        for r in win.r0..win.r0 + win.rows {
            let start = r * map.cols() + win.c0;
            if let (Some(row), Some(bits)) = (
                blocked.get(start..start + win.cols),
                layers.get(start..start + win.cols),
            ) {
                self.grid.extend(row.iter().zip(bits).map(|(&b, &bits)| {
                    u8::from(b == 0 || (bits & VISITED != 0 && bits & hard == 0))
                }));
            }
        }
        for &(dr, dc) in map.footprint() {
            let (r, c) = (rc.0 as i64 + i64::from(dr), rc.1 as i64 + i64::from(dc));
            if r >= 0
                && c >= 0
                && map.opened_for(rc, r as usize, c as usize)
                && let Some(i) =
                    cell_index(r - win.r0 as i64, c - win.c0 as i64, win.rows, win.cols)
                && let Some(g) = self.grid.get_mut(i)
            {
                *g = 1;
            }
        }
        for dr in -1i64..=1 {
            for dc in -1i64..=1 {
                let (r, c) = (
                    rc.0 as i64 + dr - win.r0 as i64,
                    rc.1 as i64 + dc - win.c0 as i64,
                );
                if let Some(i) = cell_index(r, c, win.rows, win.cols)
                    && let Some(g) = self.grid.get_mut(i)
                {
                    *g = 1;
                }
            }
        }
    }

    /// Plans from `robot` to `goal` on `map`.
    pub fn plan(
        &mut self,
        map: &OccupancyMap,
        robot: &Pose2,
        goal: [f64; 2],
    ) -> Result<Plan, PlanError> {
        let mut buffers = BUFFERS
            .lock()
            .ok()
            .and_then(|mut pool| pool.pop())
            .unwrap_or_default();
        self.swap_buffers(&mut buffers);
        let plan = self.plan_in_buffers(map, robot, goal);
        self.swap_buffers(&mut buffers);
        if let Ok(mut pool) = BUFFERS.lock()
            && pool.len() < POOLED_BUFFERS
        {
            pool.push(buffers);
        }
        plan
    }

    fn plan_in_buffers(
        &mut self,
        map: &OccupancyMap,
        robot: &Pose2,
        goal: [f64; 2],
    ) -> Result<Plan, PlanError> {
        if !(goal[0].is_finite() && goal[1].is_finite()) {
            return Err(PlanError::BadGoal);
        }
        let (rows, cols) = (map.rows(), map.cols());
        let rc = map
            .world_to_cell([robot.x, robot.y])
            .ok_or(PlanError::RobotOutside(robot.x, robot.y))?;
        let full = Window {
            r0: 0,
            c0: 0,
            rows,
            cols,
        };
        let near_robot = |(r, c): (usize, usize)| r.abs_diff(rc.0) <= 1 && c.abs_diff(rc.1) <= 1;
        // The goal is judged by the planning grid's rule, so a target the robot has stood
        // on (a backtrack waypoint by a wall) is still reachable.
        let goal_cell = map
            .world_to_cell(goal)
            .filter(|&(r, c)| !map.blocked(r, c) || near_robot((r, c)) || map.opened_for(rc, r, c));
        let margin = (self.config.ring_cells + 3.0) as f32;
        let order = self.config.order;
        let early = self.config.early_stop;

        if let Some(gc) = goal_cell {
            // First a window around robot and goal (replanning stays local and cheap),
            // then the whole map if the window does not connect them.
            let m = self.config.window_margin_cells;
            let win = Window::around(rc, gc, m, rows, cols);
            let tries = if win == full {
                vec![full]
            } else {
                vec![win, full]
            };
            for w in tries {
                self.fill_grid(map, rc, w);
                let (lr, lc) = (rc.0 - w.r0, rc.1 - w.c0);
                let options = FmmOptions {
                    order,
                    early_stop: early.then_some(EarlyStop {
                        cell: (lr, lc),
                        margin,
                    }),
                };
                self.fmm.solve(
                    w.rows,
                    w.cols,
                    &self.grid,
                    &[(gc.0 - w.r0, gc.1 - w.c0)],
                    &options,
                )?;
                let d = self.fmm.distance(lr, lc);
                // A route found in the window is kept only if no route leaving the window
                // can be shorter; otherwise (or if the window has none) plan on the map.
                if d.is_finite() && (w == full || f64::from(d) <= w.exit_bound(rc, gc, rows, cols))
                {
                    self.descend((lr, lc));
                    let mut plan = self.finish(map, robot, goal, goal, true, f64::from(d));
                    if let Some(last) = plan.path.last_mut() {
                        *last = goal;
                    }
                    return Ok(plan);
                }
            }
        }

        // Unreachable: march from the robot and take the reachable cell nearest the goal —
        // in the local window first (kept if it gets within half the margin of the goal),
        // else over the whole map.
        let (gr, gc) = map.world_to_cell_signed(goal);
        let clamp = |v: i64, n: usize| v.clamp(0, n.saturating_sub(1) as i64) as usize;
        let m = self.config.window_margin_cells;
        let win = Window::around(rc, (clamp(gr, rows), clamp(gc, cols)), m, rows, cols);
        let tries = if win == full {
            vec![full]
        } else {
            vec![win, full]
        };
        let mut best = (f64::INFINITY, f32::INFINITY, (0, 0));
        for w in tries {
            self.fill_grid(map, rc, w);
            self.fmm.solve(
                w.rows,
                w.cols,
                &self.grid,
                &[(rc.0 - w.r0, rc.1 - w.c0)],
                &FmmOptions {
                    order,
                    early_stop: None,
                },
            )?;
            best = (f64::INFINITY, f32::INFINITY, (rc.0 - w.r0, rc.1 - w.c0));
            for r in 0..w.rows {
                for c in 0..w.cols {
                    let d = self.fmm.distance(r, c);
                    if d.is_finite() {
                        let dr = (r + w.r0) as f64 - gr as f64;
                        let dc = (c + w.c0) as f64 - gc as f64;
                        let e = (dr * dr + dc * dc).sqrt();
                        if e < best.0 || (e == best.0 && d < best.1) {
                            best = (e, d, (r, c));
                        }
                    }
                }
            }
            if w == full || best.0 <= m as f64 / 2.0 {
                break;
            }
        }
        let target = best.2;
        // Path: descent from the chosen cell to the robot, reversed.
        self.descend(target);
        self.cells.reverse();
        let planned = self.world_of(map, target);
        Ok(self.finish(map, robot, goal, planned, false, f64::from(best.1)))
    }

    /// Fills `self.cells` with the steepest-descent path from `start` on the current field.
    fn descend(&mut self, start: (usize, usize)) {
        let (rows, cols) = (self.win.rows, self.win.cols);
        self.cells.clear();
        self.cells.push(start);
        let mut cur = start;
        let mut value = self.fmm.distance(cur.0, cur.1);
        for _ in 0..rows * cols {
            if value <= 0.0 {
                break;
            }
            let mut best: Option<((usize, usize), f32)> = None;
            for (dr, dc) in NEIGHBOURS {
                let (r, c) = (cur.0 as i64 + dr, cur.1 as i64 + dc);
                let v = self.fmm.distance_at(r, c);
                if !v.is_finite() {
                    continue;
                }
                if dr != 0 && dc != 0 {
                    // No corner cutting between two blocked orthogonal cells.
                    let a = self.fmm.distance_at(cur.0 as i64 + dr, cur.1 as i64);
                    let b = self.fmm.distance_at(cur.0 as i64, cur.1 as i64 + dc);
                    if !a.is_finite() || !b.is_finite() {
                        continue;
                    }
                }
                // Steepest: largest drop per unit length.
                let len = if dr != 0 && dc != 0 {
                    std::f32::consts::SQRT_2
                } else {
                    1.0
                };
                let slope = (value - v) / len;
                if slope > 0.0 && best.is_none_or(|(_, s)| slope > s) {
                    best = Some(((r as usize, c as usize), slope));
                }
            }
            let Some((next, _)) = best else { break };
            cur = next;
            value = self.fmm.distance(cur.0, cur.1);
            self.cells.push(cur);
        }
    }

    /// Builds the plan from `self.cells` (robot → goal).
    fn finish(
        &self,
        map: &OccupancyMap,
        robot: &Pose2,
        requested: [f64; 2],
        planned: [f64; 2],
        reachable: bool,
        geodesic_cells: f64,
    ) -> Plan {
        let rc = self.cells.first().copied().unwrap_or((0, 0));
        let ring = self.config.ring_cells;
        let stg_cell = self
            .cells
            .iter()
            .find(|&&(r, c)| {
                ((r as f64 - rc.0 as f64).powi(2) + (c as f64 - rc.1 as f64).powi(2)).sqrt() >= ring
            })
            .or(self.cells.last())
            .copied()
            .unwrap_or(rc);
        let short_term_goal = if self.cells.last() == Some(&stg_cell) {
            planned
        } else {
            self.world_of(map, stg_cell)
        };
        let path = self.simplify(map, robot, planned);
        Plan {
            reachable,
            requested_goal: requested,
            planned_goal: planned,
            short_term_goal,
            path,
            geodesic_distance: geodesic_cells * map.cell_size(),
        }
    }

    /// World centre of a cell of the current window.
    fn world_of(&self, map: &OccupancyMap, (r, c): (usize, usize)) -> [f64; 2] {
        map.cell_to_world(r + self.win.r0, c + self.win.c0)
    }

    /// Whether the segment a→b crosses only traversable cells of the planning grid
    /// (sampled every quarter cell); outside the window counts as blocked.
    pub(crate) fn line_free(&self, map: &OccupancyMap, a: [f64; 2], b: [f64; 2]) -> bool {
        let len = (b[0] - a[0]).hypot(b[1] - a[1]);
        let n = (len / (map.cell_size() / 4.0)).ceil().max(1.0) as usize;
        let w = self.win;
        (0..=n).all(|k| {
            let t = k as f64 / n as f64;
            let p = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
            let (r, c) = map.world_to_cell_signed(p);
            cell_index(r - w.r0 as i64, c - w.c0 as i64, w.rows, w.cols)
                .and_then(|i| self.grid.get(i))
                .is_some_and(|&g| g != 0)
        })
    }

    /// Line-of-sight shortening of the cell path; starts at the robot's exact position.
    fn simplify(&self, map: &OccupancyMap, robot: &Pose2, planned: [f64; 2]) -> Vec<[f64; 2]> {
        let pts: Vec<[f64; 2]> = self
            .cells
            .iter()
            .map(|&cell| self.world_of(map, cell))
            .collect();
        let mut out = vec![[robot.x, robot.y]];
        if pts.len() <= 1 {
            if robot.distance_to(planned) > 1e-9 {
                out.push(planned);
            }
            return out;
        }
        let mut anchor = [robot.x, robot.y];
        let mut i = 1;
        while i < pts.len() {
            // Extend as far as the straight segment stays on free cells.
            let mut j = i;
            while j + 1 < pts.len()
                && pts
                    .get(j + 1)
                    .is_some_and(|&p| self.line_free(map, anchor, p))
            {
                j += 1;
            }
            if let Some(&p) = pts.get(j) {
                out.push(p);
                anchor = p;
            }
            i = j + 1;
        }
        if let Some(last) = out.last_mut() {
            *last = planned;
        }
        out
    }
}

fn cell_index(r: i64, c: i64, rows: usize, cols: usize) -> Option<usize> {
    (r >= 0 && c >= 0 && (r as usize) < rows && (c as usize) < cols)
        .then(|| r as usize * cols + c as usize)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use crate::robot_action::mapping::MapConfig;

    fn map_with_wall() -> OccupancyMap {
        let cfg = MapConfig {
            initial_cells: 200,
            edge_margin: 1.0,
            ..MapConfig::default()
        };
        let mut map = OccupancyMap::new(cfg, [0.0, 0.0]).unwrap();
        // Wall along world x = 0 (col 100) from y = -5 to y = 2.5 m.
        for r in 0..150 {
            map.set_obstacle(r, 100);
        }
        map
    }

    #[test]
    fn plans_around_a_wall() {
        let map = map_with_wall();
        let mut p = Planner::new(PlannerConfig::default());
        let robot = Pose2::new(-1.0, 0.0, 0.0);
        let goal = [1.0, 0.0];
        let plan = p.plan_in_buffers(&map, &robot, goal).unwrap(); // grid kept for the checks below
        assert!(plan.reachable);
        // Must go around the wall end at y = 2.5 (+ dilation): ≥ 2·√(1² + 2.65²).
        let around = 2.0 * (1.0f64 + 2.65f64.powi(2)).sqrt();
        assert!(
            plan.geodesic_distance > around * 0.98,
            "{}",
            plan.geodesic_distance
        );
        assert!(
            plan.geodesic_distance < around * 1.1,
            "{}",
            plan.geodesic_distance
        );
        // Every path segment stays on free cells.
        for w in plan.path.windows(2) {
            assert!(p.line_free(&map, w[0], w[1]));
        }
        // The short-term goal is ~5 cells away, heading up (toward the gap).
        let d = robot.distance_to(plan.short_term_goal);
        assert!((0.2..0.4).contains(&d), "stg at {d}");
        assert!(plan.short_term_goal[1] > 0.1);
        assert_eq!(plan.path.last(), Some(&goal));
    }

    #[test]
    fn a_shorter_route_outside_the_window_wins_over_a_detour_inside() {
        let cfg = MapConfig {
            initial_cells: 200,
            edge_margin: 1.0,
            ..MapConfig::default()
        };
        let mut map = OccupancyMap::new(cfg, [0.0, 0.0]).unwrap();
        // Robot (row 100, col 80) and goal (100, 120) give the window rows 60..=140,
        // cols 40..=160. A wall at col 100 is open at rows 40..52 (above the window) and
        // rows 126..138 (inside it); walls along row 115 leave the inside gap reachable
        // only by a long detour through cols 40..44 and 156..160.
        for r in (0..40).chain(52..126).chain(138..200) {
            map.set_obstacle(r, 100);
        }
        for c in 48..=152 {
            map.set_obstacle(115, c);
        }
        let robot = Pose2::new(-1.0, 0.0, 0.0);
        let goal = [1.0, 0.0];
        let mut p = Planner::new(PlannerConfig::default());
        // In the planner's own buffers, so its grid can be checked afterwards.
        let plan = p.plan_in_buffers(&map, &robot, goal).unwrap();
        assert!(plan.reachable);
        // Over the top: about 2·√(54² + 20²) cells = 5.8 m; the inside detour is > 9 m.
        assert!(
            (5.5..6.5).contains(&plan.geodesic_distance),
            "{}",
            plan.geodesic_distance
        );
        assert!(plan.path.iter().any(|q| q[1] < -2.0), "{:?}", plan.path);
        for w in plan.path.windows(2) {
            assert!(p.line_free(&map, w[0], w[1]));
        }
        // The window alone finds only the detour.
        let rc = map.world_to_cell([robot.x, robot.y]).unwrap();
        let gc = map.world_to_cell(goal).unwrap();
        let win = Window::around(rc, gc, 40, map.rows(), map.cols());
        let mut local = Planner::new(PlannerConfig::default());
        local.fill_grid(&map, rc, win);
        local
            .fmm
            .solve(
                win.rows,
                win.cols,
                &local.grid,
                &[(gc.0 - win.r0, gc.1 - win.c0)],
                &FmmOptions::default(),
            )
            .unwrap();
        let inside = f64::from(local.fmm.distance(rc.0 - win.r0, rc.1 - win.c0));
        assert!(inside * map.cell_size() > 9.0, "{inside}");
        assert!(inside > win.exit_bound(rc, gc, map.rows(), map.cols()));
    }

    #[test]
    fn exit_bound_is_the_mirrored_distance_and_infinite_for_the_whole_map() {
        let w = Window::around((100, 80), (100, 120), 40, 200, 200);
        assert_eq!((w.r0, w.c0, w.rows, w.cols), (60, 40, 81, 121));
        // Top side at row 59.5: goal mirrored to row 19 → √(81² + 40²).
        let b = w.exit_bound((100, 80), (100, 120), 200, 200);
        assert!(
            (b - (81.0f64.powi(2) + 40.0f64.powi(2)).sqrt()).abs() < 1e-9,
            "{b}"
        );
        let whole = Window::around((10, 10), (20, 20), 40, 50, 50);
        assert_eq!(whole.exit_bound((10, 10), (20, 20), 50, 50), f64::INFINITY);
    }

    #[test]
    fn unreachable_goal_gives_the_nearest_reachable_cell() {
        let cfg = MapConfig {
            initial_cells: 200,
            edge_margin: 1.0,
            ..MapConfig::default()
        };
        let mut map = OccupancyMap::new(cfg, [0.0, 0.0]).unwrap();
        // A closed box around (2, -1).
        for k in 70..=90 {
            map.set_obstacle(k, 130);
            map.set_obstacle(k, 150);
            map.set_obstacle(70, k + 60);
            map.set_obstacle(90, k + 60);
        }
        let mut p = Planner::new(PlannerConfig::default());
        let plan = p
            .plan(&map, &Pose2::new(-1.0, -0.5, 0.0), [2.0, -1.0])
            .unwrap();
        assert!(!plan.reachable);
        // Nearest reachable is just outside the box's dilated wall, left of it.
        let pg = plan.planned_goal;
        assert!(pg[0] < 1.5 - 0.15 + 0.06 && pg[0] > 1.2, "{pg:?}");
        assert!(map.traversable_at(pg));
        assert!(plan.geodesic_distance > 2.0);
    }

    #[test]
    fn goal_outside_the_map_is_unreachable_not_an_error() {
        let map = map_with_wall();
        let mut p = Planner::new(PlannerConfig::default());
        let plan = p
            .plan(&map, &Pose2::new(-1.0, 0.0, 0.0), [-100.0, 0.0])
            .unwrap();
        assert!(!plan.reachable);
        assert!(plan.planned_goal[0] < -4.8);
        assert!(
            p.plan(&map, &Pose2::new(100.0, 0.0, 0.0), [0.0, 0.0])
                .is_err()
        );
        assert!(
            p.plan(&map, &Pose2::new(0.0, 0.0, 0.0), [f64::NAN, 0.0])
                .is_err()
        );
    }

    /// 200 × 200 cells (10 m) around the origin, obstacles dilated by the episode default
    /// robot radius, 0.18 m = 4 cells.
    fn map_r18() -> OccupancyMap {
        let cfg = MapConfig {
            initial_cells: 200,
            edge_margin: 1.0,
            robot_radius: 0.18,
            ..MapConfig::default()
        };
        OccupancyMap::new(cfg, [0.0, 0.0]).unwrap()
    }

    /// Distance to the goal from the robot's cell on the grid planning used before the
    /// footprint and visited cells were opened: the mask with only the robot's 3×3 free.
    fn distance_on_the_mask_alone(map: &OccupancyMap, robot: [f64; 2], goal: [f64; 2]) -> f32 {
        let (rr, rc) = map.world_to_cell(robot).unwrap();
        let (gr, gc) = map.world_to_cell(goal).unwrap();
        let mut grid: Vec<u8> = map
            .blocked_layer()
            .iter()
            .map(|&b| u8::from(b == 0))
            .collect();
        for r in rr - 1..=rr + 1 {
            for c in rc - 1..=rc + 1 {
                grid[r * map.cols() + c] = 1;
            }
        }
        let mut fmm = FmmSolver::new();
        fmm.solve(
            map.rows(),
            map.cols(),
            &grid,
            &[(gr, gc)],
            &FmmOptions::default(),
        )
        .unwrap();
        fmm.distance(rr, rc)
    }

    #[test]
    fn a_robot_beside_a_newly_mapped_wall_plans_away_from_it() {
        let mut map = map_r18();
        // The robot stands at the centre of cell (100, 100) when the wall is first seen:
        // 4 m along column 102, 0.1 m (2 cells) to its east, so the dilation covers
        // columns 98..=106 beside the robot.
        let robot = Pose2::new(0.025, 0.025, 0.0);
        map.update(&robot, &[]).unwrap();
        for r in 60..140 {
            map.set_obstacle(r, 102);
        }
        let goal = [0.125 - 2.0, 0.025]; // 2 m west of the wall
        let (r0, c0) = map.world_to_cell([robot.x, robot.y]).unwrap();
        assert!(map.blocked(r0, c0) && map.blocked(r0, c0 - 2));
        // Before: the robot's 3×3 cells were an island in the inflation, the goal was
        // unreachable, the nearest reachable cell was the robot's own, and the target
        // ended at once as "closest reached".
        assert!(distance_on_the_mask_alone(&map, [robot.x, robot.y], goal).is_infinite());
        let mut p = Planner::new(PlannerConfig::default());
        let plan = p.plan_in_buffers(&map, &robot, goal).unwrap();
        assert!(plan.reachable, "{plan:?}");
        assert!(
            (1.85..2.1).contains(&plan.geodesic_distance),
            "{}",
            plan.geodesic_distance
        );
        // The first move leaves the wall, along a path the grid allows.
        let first = plan.path[1];
        assert!(first[0] < robot.x - 0.1, "{:?}", plan.path);
        assert!(plan.short_term_goal[0] < robot.x - 0.2, "{plan:?}");
        for w in plan.path.windows(2) {
            assert!(p.line_free(&map, w[0], w[1]));
        }
        // The wall itself stays shut, even under the footprint.
        assert!(p.grid[(r0 - p.win.r0) * p.win.cols + (c0 + 2 - p.win.c0)] == 0);
        // Target selection still sees the strict mask beside the robot.
        assert!(!map.traversable_at([robot.x - 0.1, robot.y]));
    }

    #[test]
    fn visited_cells_open_a_door_the_inflation_closed() {
        let mut map = map_r18();
        // A wall across the whole map along column 100 with a 0.3 m door (rows 98..=103):
        // the 4-cell dilation closes it, though the robot drove through along row 100.
        for r in (0..98).chain(104..200) {
            map.set_obstacle(r, 100);
        }
        let y = 0.025;
        let mut prev = None;
        for k in 0..=8 {
            let p = [-1.0 + 0.25 * f64::from(k), y];
            map.update(&Pose2::new(p[0], p[1], 0.0), &[]).unwrap();
            map.mark_visited(prev, p);
            prev = Some(p);
        }
        let robot = Pose2::new(1.0, y, std::f64::consts::PI);
        let goal = [-1.0, y];
        let mut p = Planner::new(PlannerConfig::default());
        let plan = p.plan(&map, &robot, goal).unwrap();
        assert!(plan.reachable, "{plan:?}");
        assert!((1.95..2.1).contains(&plan.geodesic_distance), "{plan:?}");
        // Without the trail the door is shut.
        let mut unvisited = map_r18();
        for r in (0..98).chain(104..200) {
            unvisited.set_obstacle(r, 100);
        }
        assert!(!p.plan(&unvisited, &robot, goal).unwrap().reachable);
        // A goal on the trail beside the door counts as reachable too (a backtrack target).
        let (dr, dc) = map.world_to_cell([0.0, y]).unwrap();
        assert!(map.blocked(dr, dc - 1) && map.visited(dr, dc - 1));
        let on_trail = map.cell_to_world(dr, dc - 1);
        assert!(p.plan(&map, &robot, on_trail).unwrap().reachable);
    }

    #[test]
    fn early_stop_gives_the_same_plan() {
        let map = map_with_wall();
        let robot = Pose2::new(-1.0, 0.0, 0.0);
        let mut a = Planner::new(PlannerConfig::default());
        let mut b = Planner::new(PlannerConfig {
            early_stop: false,
            ..PlannerConfig::default()
        });
        let pa = a.plan(&map, &robot, [1.0, 0.0]).unwrap();
        let pb = b.plan(&map, &robot, [1.0, 0.0]).unwrap();
        assert_eq!(pa, pb);
    }
}
