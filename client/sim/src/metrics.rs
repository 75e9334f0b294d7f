//! VLN-CE episode metrics (ARCHITECTURE.md §5; habitat-lab `nav.py`, VLN-CE `measures.py`).
//!
//! - NE: geodesic distance from the stop position to the goal.
//! - SR: the agent called STOP and NE < 3 m. OSR: some trajectory point came within 3 m
//!   (geodesic) of the goal.
//! - SPL: success · d_start / max(d_start, path length), path length Euclidean along the
//!   trajectory, d_start the geodesic start-to-goal distance.
//! - nDTW: exp(−DTW(trajectory, reference) / (|reference| · 3 m)) with Euclidean point
//!   distances and |reference| the number of reference points (VLN-CE uses the dense
//!   ground-truth locations; the episode generator's reference path is sampled every
//!   0.25 m, one forward step, to match). SDTW = success · nDTW.
//!
//! Unreachable goals (infinite or NaN geodesics) are flagged `valid = false` and left out
//! of the means, with their count reported, never averaged in silently.

use super::Point2;
use super::geodesic::{DistanceField, polyline_length};
use serde::{Deserialize, Serialize};

pub const SUCCESS_DISTANCE_M: f64 = 3.0;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    /// Navigation error, metres (None when the stop position cannot reach the goal).
    pub ne: Option<f64>,
    pub success: bool,
    pub oracle_success: bool,
    pub spl: f64,
    pub ndtw: f64,
    pub sdtw: f64,
    pub path_length_m: f64,
    pub geodesic_start_m: f64,
    /// False when a geodesic was infinite or NaN: excluded from the summary means.
    pub valid: bool,
}

/// Computes the metrics of one episode. `trajectory` is every position the robot occupied,
/// start first; `stopped` whether it called STOP (rather than running out of steps).
pub fn evaluate_episode(
    field: &DistanceField,
    trajectory: &[Point2],
    stopped: bool,
    reference: &[Point2],
    geodesic_start_m: f64,
) -> EpisodeMetrics {
    let path_length_m = polyline_length(trajectory);
    let last = trajectory.last().copied();
    let ne = last.map(|p| field.distance(p)).filter(|d| d.is_finite());
    let start_ok = geodesic_start_m.is_finite() && geodesic_start_m > 0.0;
    let success = stopped && ne.is_some_and(|d| d < SUCCESS_DISTANCE_M);
    let oracle_success = trajectory
        .iter()
        .any(|&p| field.distance(p) < SUCCESS_DISTANCE_M);
    let spl = if success && start_ok {
        geodesic_start_m / geodesic_start_m.max(path_length_m)
    } else {
        0.0
    };
    let ndtw = if reference.is_empty() || trajectory.is_empty() {
        0.0
    } else {
        (-dtw(trajectory, reference) / (reference.len() as f64 * SUCCESS_DISTANCE_M)).exp()
    };
    EpisodeMetrics {
        ne,
        success,
        oracle_success,
        spl,
        ndtw,
        sdtw: if success { ndtw } else { 0.0 },
        path_length_m,
        geodesic_start_m,
        valid: ne.is_some() && start_ok,
    }
}

/// Exact dynamic time warping with Euclidean point distances, O(n·m) time, O(m) memory.
pub fn dtw(a: &[Point2], b: &[Point2]) -> f64 {
    if a.is_empty() || b.is_empty() {
        return f64::INFINITY;
    }
    let m = b.len();
    let mut prev = vec![f64::INFINITY; m + 1];
    let mut cur = vec![f64::INFINITY; m + 1];
    prev[0] = 0.0;
    for &p in a {
        cur[0] = f64::INFINITY;
        for (j, &q) in b.iter().enumerate() {
            let best = prev[j].min(prev[j + 1]).min(cur[j]);
            cur[j + 1] = p.distance(q) + best;
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    prev[m]
}

/// Means over the valid episodes of a run.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct MetricsSummary {
    pub episodes: usize,
    /// Episodes left out of the means (unreachable goal or stop position).
    pub invalid: usize,
    pub ne: f64,
    pub sr: f64,
    pub osr: f64,
    pub spl: f64,
    pub ndtw: f64,
    pub sdtw: f64,
    pub path_length_m: f64,
}

impl MetricsSummary {
    pub fn from_episodes(all: &[EpisodeMetrics]) -> MetricsSummary {
        let valid: Vec<&EpisodeMetrics> = all.iter().filter(|m| m.valid).collect();
        let n = valid.len().max(1) as f64;
        let mean = |f: &dyn Fn(&EpisodeMetrics) -> f64| valid.iter().map(|m| f(m)).sum::<f64>() / n;
        MetricsSummary {
            episodes: all.len(),
            invalid: all.len() - valid.len(),
            ne: mean(&|m| m.ne.unwrap_or(0.0)),
            sr: mean(&|m| f64::from(u8::from(m.success))),
            osr: mean(&|m| f64::from(u8::from(m.oracle_success))),
            spl: mean(&|m| m.spl),
            ndtw: mean(&|m| m.ndtw),
            sdtw: mean(&|m| m.sdtw),
            path_length_m: mean(&|m| m.path_length_m),
        }
    }
}

/// Mean and sample standard deviation (0 for fewer than two values).
pub fn mean_std(values: &[f64]) -> (f64, f64) {
    if values.is_empty() {
        return (0.0, 0.0);
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    if values.len() < 2 {
        return (mean, 0.0);
    }
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use crate::geodesic::resample;
    use crate::scene::{SceneConfig, ScenePlan};

    #[test]
    fn following_the_reference_scores_one_and_stopping_far_fails() {
        let scene = ScenePlan::empty_room("office", 10.0, 4.0).build(0, &SceneConfig::default());
        let start = Point2::new(1.0, 2.0);
        let goal = Point2::new(9.0, 2.0);
        let field = DistanceField::from_goal(&scene.grid, goal).unwrap();
        let reference = resample(&[start, goal], 0.25);
        let m = evaluate_episode(&field, &reference, true, &reference, 8.0);
        assert!(m.success && m.oracle_success && m.valid);
        assert!((m.spl - 1.0).abs() < 1e-9 && (m.ndtw - 1.0).abs() < 1e-9);
        assert!(m.ne.unwrap() < 0.1);
        // Stopping halfway: NE ≈ 4 m, no success, but nDTW still partial.
        let half = resample(&[start, Point2::new(5.0, 2.0)], 0.25);
        let m2 = evaluate_episode(&field, &half, true, &reference, 8.0);
        assert!(!m2.success && !m2.oracle_success && m2.spl == 0.0);
        assert!((m2.ne.unwrap() - 4.0).abs() < 0.1);
        assert!(m2.ndtw > 0.0 && m2.ndtw < 1.0);
        // Not calling STOP near the goal: OSR but no SR.
        let m3 = evaluate_episode(&field, &reference, false, &reference, 8.0);
        assert!(!m3.success && m3.oracle_success);
        // A detour halves SPL.
        let detour = resample(
            &[start, Point2::new(5.0, 3.5), Point2::new(1.0, 2.0), goal],
            0.25,
        );
        let m4 = evaluate_episode(&field, &detour, true, &reference, 8.0);
        assert!(m4.success && m4.spl < 0.6 && m4.spl > 0.4, "{}", m4.spl);
    }

    #[test]
    fn infinite_geodesics_are_flagged_and_excluded() {
        let scene = ScenePlan::empty_room("office", 10.0, 4.0).build(0, &SceneConfig::default());
        let field = DistanceField::from_goal(&scene.grid, Point2::new(9.0, 2.0)).unwrap();
        let ok = evaluate_episode(
            &field,
            &[Point2::new(8.0, 2.0)],
            true,
            &[Point2::new(8.0, 2.0)],
            1.0,
        );
        let bad = evaluate_episode(
            &field,
            &[Point2::new(8.0, 2.0)],
            true,
            &[Point2::new(8.0, 2.0)],
            f64::NAN,
        );
        let outside = evaluate_episode(
            &field,
            &[Point2::new(50.0, 2.0)],
            true,
            &[Point2::new(8.0, 2.0)],
            1.0,
        );
        assert!(ok.valid && !bad.valid && !outside.valid && !outside.success);
        let s = MetricsSummary::from_episodes(&[ok, bad, outside]);
        assert_eq!((s.episodes, s.invalid), (3, 2));
        assert!((s.sr - 1.0).abs() < 1e-9);
    }

    #[test]
    fn dtw_of_shifted_paths() {
        let a = [Point2::new(0.0, 0.0), Point2::new(1.0, 0.0)];
        let b = [Point2::new(0.0, 1.0), Point2::new(1.0, 1.0)];
        assert!((dtw(&a, &b) - 2.0).abs() < 1e-9);
        assert_eq!(mean_std(&[1.0, 3.0]), (2.0, 2f64.sqrt()));
    }
}
