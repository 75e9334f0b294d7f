//! One simulated episode in progress: the robot's pose, its trajectory and step count,
//! observations on demand, metrics at the end. The evaluation harness drives one per
//! episode.

use std::sync::Arc;

use super::geodesic::resample;
use super::metrics::{EpisodeMetrics, evaluate_episode};
use super::motion::{Motion, MotionConfig, MotionOutcome};
use super::render::{Frame, Renderer, Rig};
use super::{DistanceField, Episode, Point2, Pose, Scene};

pub struct SimRun {
    pub scene: Arc<Scene>,
    pub episode: Episode,
    pub rig: Rig,
    pub motion: MotionConfig,
    pub pose: Pose,
    /// Every position occupied, start first (for path length, OSR and nDTW).
    pub trajectory: Vec<Point2>,
    /// Commands applied (STOP included).
    pub steps: u32,
    pub collisions: u32,
    pub stopped: bool,
    field: Option<DistanceField>,
    renderer: Renderer,
}

impl SimRun {
    pub fn new(scene: Arc<Scene>, episode: Episode, rig: Rig, motion: MotionConfig) -> SimRun {
        let field = episode.distance_field(&scene);
        SimRun {
            pose: episode.start,
            trajectory: vec![episode.start.position()],
            scene,
            episode,
            rig,
            motion,
            steps: 0,
            collisions: 0,
            stopped: false,
            field,
            renderer: Renderer::new(),
        }
    }

    /// Renders every view of the rig at the current pose.
    pub fn observe(&mut self) -> Vec<(String, Frame)> {
        let pose = self.pose;
        let mut out = Vec::with_capacity(self.rig.views.len());
        for cam in &self.rig.views {
            out.push((
                cam.name.clone(),
                self.renderer.render(&self.scene, pose, cam),
            ));
        }
        out
    }

    /// Applies one command; STOP ends the episode.
    pub fn apply(&mut self, motion: &Motion) -> MotionOutcome {
        let out = self.scene.apply_motion(self.pose, motion, &self.motion);
        self.steps += 1;
        self.collisions += u32::from(out.collided);
        self.stopped |= out.stopped;
        // Densify to at most 0.25 m between points, like VLN-CE's per-step positions, so
        // path length and nDTW do not depend on the command form.
        let mut last = self.pose.position();
        for &p in &out.path {
            for q in resample(&[last, p], 0.25).into_iter().skip(1) {
                self.trajectory.push(q);
            }
            last = p;
        }
        self.pose = out.pose;
        out
    }

    /// Geodesic distance from the robot to the goal (infinite if unreachable).
    pub fn distance_to_goal(&self) -> f64 {
        self.field
            .as_ref()
            .map(|f| f.distance(self.pose.position()))
            .unwrap_or(f64::INFINITY)
    }

    /// VLN-CE metrics of the trajectory so far; None when the goal has no distance field.
    pub fn metrics(&self) -> Option<EpisodeMetrics> {
        let field = self.field.as_ref()?;
        Some(evaluate_episode(
            field,
            &self.trajectory,
            self.stopped,
            &self.episode.reference_path,
            self.episode.geodesic_start_m,
        ))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use crate::motion::DiscreteAction;
    use crate::{EpisodeConfig, SceneConfig, generate_episodes};

    #[test]
    fn a_run_tracks_steps_trajectory_and_metrics() {
        let (scene, ep) =
            generate_episodes(2, 1, &SceneConfig::default(), &EpisodeConfig::default())
                .into_iter()
                .next()
                .unwrap();
        let mut run = SimRun::new(
            Arc::new(scene),
            ep.clone(),
            Rig::four_views(),
            MotionConfig::default(),
        );
        assert_eq!(run.observe().len(), 4);
        let d0 = run.distance_to_goal();
        assert!((d0 - ep.geodesic_start_m).abs() < 0.1 * ep.geodesic_start_m + 0.1);
        // Drive the taut shortest path (the 0.25 m resampled reference cuts its corners by
        // a few centimetres, so it is for metrics, not for driving).
        let poses: Vec<Pose> = ep
            .route_corners
            .iter()
            .skip(1)
            .map(|p| Pose::new(p.x, p.y, f64::NAN))
            .collect();
        run.apply(&Motion::Waypoints(poses));
        run.apply(&Motion::Discrete(DiscreteAction::Stop));
        assert_eq!(run.steps, 2);
        assert!(run.stopped);
        let m = run.metrics().unwrap();
        assert!(m.success, "{m:?}");
        assert!(m.spl > 0.9 && m.ndtw > 0.9, "{m:?}");
    }
}
