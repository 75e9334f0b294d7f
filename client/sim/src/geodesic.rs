//! Ground-truth geodesics on the free-space grid.
//!
//! The distance field is an 8-connected Dijkstra over navigable cells (steps of 1 and √2
//! cells, no corner cutting past blocked cells). It overestimates the true Euclidean
//! geodesic by at most ≈ 8 % (4 % on average over directions); the shortest path extracted
//! from it is then pulled taut by line-of-sight shortcuts on the grid, and the geodesic
//! distance reported for an episode is that taut path's length, which is within a cell or
//! two of the true value.

use super::Point2;
use super::scene::FreeSpaceGrid;
use std::cmp::Reverse;
use std::collections::BinaryHeap;

/// Integer step costs keep Dijkstra's ordering exact and deterministic.
const ORTHO: u32 = 1000;
const DIAG: u32 = 1414;

/// Geodesic distance (metres) from every navigable cell to a goal.
#[derive(Debug, Clone, PartialEq)]
pub struct DistanceField {
    pub width: usize,
    pub height: usize,
    pub origin_x: f64,
    pub origin_y: f64,
    pub cell: f64,
    /// Metres; `f64::INFINITY` where unreachable or not navigable.
    pub dist: Vec<f64>,
    /// The goal cell the field was grown from.
    pub goal_cell: (usize, usize),
}

impl DistanceField {
    /// Grows the field from `goal` (snapped to the nearest navigable cell within 1 m).
    /// None when no navigable cell is near the goal.
    pub fn from_goal(grid: &FreeSpaceGrid, goal: Point2) -> Option<DistanceField> {
        let goal_cell = grid.nearest_navigable(goal, 1.0)?;
        let (w, h) = (grid.width, grid.height);
        let mut units = vec![u32::MAX; w * h];
        let mut heap = BinaryHeap::new();
        let g = grid.index(goal_cell.0, goal_cell.1);
        units[g] = 0;
        heap.push(Reverse((0u32, g)));
        let nav = |i: i64, j: i64| -> bool {
            i >= 0
                && j >= 0
                && (i as usize) < w
                && (j as usize) < h
                && grid.navigable[(j as usize) * w + i as usize]
        };
        while let Some(Reverse((du, idx))) = heap.pop() {
            if du > units[idx] {
                continue;
            }
            let (i, j) = ((idx % w) as i64, (idx / w) as i64);
            for (di, dj) in NEIGHBOURS {
                let (ni, nj) = (i + di, j + dj);
                if !nav(ni, nj) {
                    continue;
                }
                let diagonal = di != 0 && dj != 0;
                if diagonal && (!nav(i + di, j) || !nav(i, j + dj)) {
                    continue;
                }
                let nd = du.saturating_add(if diagonal { DIAG } else { ORTHO });
                let nidx = (nj as usize) * w + ni as usize;
                if nd < units[nidx] {
                    units[nidx] = nd;
                    heap.push(Reverse((nd, nidx)));
                }
            }
        }
        let cell = grid.cell;
        Some(DistanceField {
            width: w,
            height: h,
            origin_x: grid.origin_x,
            origin_y: grid.origin_y,
            cell,
            dist: units
                .iter()
                .map(|&u| {
                    if u == u32::MAX {
                        f64::INFINITY
                    } else {
                        u as f64 / ORTHO as f64 * cell
                    }
                })
                .collect(),
            goal_cell,
        })
    }

    fn cell_of(&self, p: Point2) -> Option<(usize, usize)> {
        let fx = (p.x - self.origin_x) / self.cell;
        let fy = (p.y - self.origin_y) / self.cell;
        if !(fx >= 0.0 && fy >= 0.0) {
            return None;
        }
        let (i, j) = (fx as usize, fy as usize);
        (i < self.width && j < self.height).then_some((i, j))
    }

    fn at(&self, i: usize, j: usize) -> f64 {
        self.dist
            .get(j * self.width + i)
            .copied()
            .unwrap_or(f64::INFINITY)
    }

    fn center(&self, i: usize, j: usize) -> Point2 {
        Point2::new(
            self.origin_x + (i as f64 + 0.5) * self.cell,
            self.origin_y + (j as f64 + 0.5) * self.cell,
        )
    }

    /// Geodesic distance from `p` to the goal: the field at `p`'s cell, or — when `p` sits
    /// in a non-navigable cell (against an obstacle) — the best neighbour within 0.3 m plus
    /// the straight distance to it. Infinite when unreachable.
    pub fn distance(&self, p: Point2) -> f64 {
        let Some((ci, cj)) = self.cell_of(p) else {
            return f64::INFINITY;
        };
        let d = self.at(ci, cj);
        if d.is_finite() {
            return d;
        }
        let reach = (0.3 / self.cell).ceil() as i64;
        let mut best = f64::INFINITY;
        for dj in -reach..=reach {
            for di in -reach..=reach {
                let (i, j) = (ci as i64 + di, cj as i64 + dj);
                if i < 0 || j < 0 || i as usize >= self.width || j as usize >= self.height {
                    continue;
                }
                let (i, j) = (i as usize, j as usize);
                let v = self.at(i, j) + self.center(i, j).distance(p);
                if v < best {
                    best = v;
                }
            }
        }
        best
    }

    /// The shortest path from `start` to the goal, as cell centres descending the field
    /// (start and goal cells included). None when unreachable.
    pub fn descend(&self, start: Point2) -> Option<Vec<Point2>> {
        let (mut i, mut j) = self.cell_of(start)?;
        if !self.at(i, j).is_finite() {
            // Step onto the nearest reachable cell first.
            let reach = (0.3 / self.cell).ceil() as i64;
            let mut best: Option<((usize, usize), f64)> = None;
            for dj in -reach..=reach {
                for di in -reach..=reach {
                    let (ni, nj) = (i as i64 + di, j as i64 + dj);
                    if ni < 0 || nj < 0 || ni as usize >= self.width || nj as usize >= self.height {
                        continue;
                    }
                    let (ni, nj) = (ni as usize, nj as usize);
                    let v = self.at(ni, nj) + self.center(ni, nj).distance(start);
                    if v.is_finite() && best.is_none_or(|(_, b)| v < b) {
                        best = Some(((ni, nj), v));
                    }
                }
            }
            (i, j) = best?.0;
        }
        let mut path = vec![self.center(i, j)];
        let limit = self.width * self.height;
        while (i, j) != self.goal_cell && path.len() < limit {
            let here = self.at(i, j);
            let mut next = None;
            let mut best = here;
            for (di, dj) in NEIGHBOURS {
                let (ni, nj) = (i as i64 + di, j as i64 + dj);
                if ni < 0 || nj < 0 || ni as usize >= self.width || nj as usize >= self.height {
                    continue;
                }
                // No corner cutting, as in the field's own growth.
                if di != 0
                    && dj != 0
                    && (!self.at(ni as usize, j).is_finite()
                        || !self.at(i, nj as usize).is_finite())
                {
                    continue;
                }
                let v = self.at(ni as usize, nj as usize);
                if v < best {
                    best = v;
                    next = Some((ni as usize, nj as usize));
                }
            }
            let Some(n) = next else { break };
            (i, j) = n;
            path.push(self.center(i, j));
        }
        ((i, j) == self.goal_cell).then_some(path)
    }
}

const NEIGHBOURS: [(i64, i64); 8] = [
    (1, 0),
    (-1, 0),
    (0, 1),
    (0, -1),
    (1, 1),
    (1, -1),
    (-1, 1),
    (-1, -1),
];

/// A shortest path with its length.
#[derive(Debug, Clone, PartialEq)]
pub struct GeodesicPath {
    /// Taut polyline from start to goal (corners only).
    pub corners: Vec<Point2>,
    /// Length of `corners`, metres: the reported geodesic distance.
    pub length: f64,
}

impl GeodesicPath {
    /// Shortest path from `start` to `goal` on the grid. None when unreachable.
    pub fn shortest(
        grid: &FreeSpaceGrid,
        field: &DistanceField,
        start: Point2,
        goal: Point2,
    ) -> Option<GeodesicPath> {
        let cells = field.descend(start)?;
        let mut pts = Vec::with_capacity(cells.len() + 2);
        pts.push(start);
        pts.extend(cells);
        pts.push(goal);
        let corners = string_pull(grid, &pts);
        let length = polyline_length(&corners);
        Some(GeodesicPath { corners, length })
    }

    /// The path resampled every `spacing` metres (start and goal included).
    pub fn resampled(&self, spacing: f64) -> Vec<Point2> {
        resample(&self.corners, spacing)
    }
}

/// Drops intermediate points while the straight segment stays navigable.
fn string_pull(grid: &FreeSpaceGrid, pts: &[Point2]) -> Vec<Point2> {
    let Some(&first) = pts.first() else {
        return vec![];
    };
    let mut out = vec![first];
    let mut anchor = 0;
    while anchor + 1 < pts.len() {
        // Farthest point visible from the anchor. The first and last points may sit just
        // off the navigable layer (a goal beside furniture); then their neighbours stand in.
        let proxy = |k: usize| -> Point2 {
            let p = pts[k];
            if grid.is_navigable(p) {
                p
            } else if k == 0 {
                pts.get(1).copied().unwrap_or(p)
            } else if k + 1 == pts.len() {
                pts[k - 1]
            } else {
                p
            }
        };
        let mut best = anchor + 1;
        let mut k = anchor + 2;
        while k < pts.len() {
            if grid.segment_navigable(proxy(anchor), proxy(k)) {
                best = k;
            }
            k += 1;
        }
        out.push(pts[best]);
        anchor = best;
    }
    out
}

pub fn polyline_length(pts: &[Point2]) -> f64 {
    pts.windows(2).map(|w| w[0].distance(w[1])).sum()
}

/// Points every `spacing` metres along a polyline (its first and last points included).
pub fn resample(pts: &[Point2], spacing: f64) -> Vec<Point2> {
    let Some(&first) = pts.first() else {
        return vec![];
    };
    let spacing = spacing.max(1e-3);
    let mut out = vec![first];
    let mut carry = 0.0;
    for w in pts.windows(2) {
        let (a, b) = (w[0], w[1]);
        let len = a.distance(b);
        if len < 1e-12 {
            continue;
        }
        let mut s = spacing - carry;
        while s <= len {
            let t = s / len;
            out.push(Point2::new(a.x + (b.x - a.x) * t, a.y + (b.y - a.y) * t));
            s += spacing;
        }
        carry = len - (s - spacing);
    }
    if let Some(&last) = pts.last()
        && out.last().is_none_or(|p| p.distance(last) > 1e-9)
    {
        out.push(last);
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use crate::geometry::Shape;
    use crate::scene::{ObjectKind, SceneConfig, ScenePlan};

    #[test]
    fn geodesic_equals_straight_line_in_an_empty_room() {
        let scene = ScenePlan::empty_room("office", 10.0, 8.0).build(0, &SceneConfig::default());
        let start = Point2::new(1.0, 1.0);
        let goal = Point2::new(8.5, 6.0);
        let field = DistanceField::from_goal(&scene.grid, goal).unwrap();
        let path = GeodesicPath::shortest(&scene.grid, &field, start, goal).unwrap();
        let straight = start.distance(goal);
        assert!(
            (path.length - straight).abs() < 0.02,
            "{} vs {straight}",
            path.length
        );
        // The raw 8-connected field stays within its bound above the straight line.
        let d = field.distance(start);
        assert!(
            d >= straight - 0.1 && d <= straight * 1.083 + 0.1,
            "{d} vs {straight}"
        );
    }

    #[test]
    fn a_wall_makes_the_geodesic_longer_than_the_straight_line() {
        let mut plan = ScenePlan::empty_room("office", 10.0, 8.0);
        // A wall across x = 5 from y = 0 to y = 6: go around its end at y = 6..8.
        plan.add_object(
            "wall",
            "beige",
            ObjectKind::Wall,
            None,
            Shape::aabb(4.95, 0.0, 5.05, 6.0),
            0.0,
            2.5,
            [200; 3],
        );
        let scene = plan.build(0, &SceneConfig::default());
        let start = Point2::new(2.0, 2.0);
        let goal = Point2::new(8.0, 2.0);
        let field = DistanceField::from_goal(&scene.grid, goal).unwrap();
        let path = GeodesicPath::shortest(&scene.grid, &field, start, goal).unwrap();
        // Around the wall's end (5, 6) plus clearance: at least 2·hypot(3, 4) = 10.
        assert!(path.length > 10.0 && path.length < 11.0, "{}", path.length);
        assert!(path.corners.iter().any(|p| p.y > 6.0));
        for w in path.corners.windows(2) {
            assert!(scene.grid.segment_navigable(w[0], w[1]) || w[0] == start || w[1] == goal);
        }
    }

    #[test]
    fn unreachable_goal_is_infinite() {
        let mut plan = ScenePlan::empty_room("office", 10.0, 8.0);
        plan.add_object(
            "wall",
            "beige",
            ObjectKind::Wall,
            None,
            Shape::aabb(4.95, 0.0, 5.05, 8.0),
            0.0,
            2.5,
            [200; 3],
        );
        let scene = plan.build(0, &SceneConfig::default());
        let field = DistanceField::from_goal(&scene.grid, Point2::new(8.0, 2.0)).unwrap();
        assert!(field.distance(Point2::new(2.0, 2.0)).is_infinite());
        assert!(field.descend(Point2::new(2.0, 2.0)).is_none());
    }

    #[test]
    fn resample_spacing() {
        let pts = resample(
            &[
                Point2::new(0.0, 0.0),
                Point2::new(1.0, 0.0),
                Point2::new(1.0, 0.6),
            ],
            0.25,
        );
        assert_eq!(pts.len(), 8); // 0, .25, .5, .75, 1.0, (1,.25), (1,.5), (1,.6)
        assert!((pts[5].y - 0.25).abs() < 1e-9);
    }
}
