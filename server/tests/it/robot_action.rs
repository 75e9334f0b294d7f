//! Integration tests of Robot Action: scikit-fmm fixtures, and a simulated point robot
//! driven to a goal in every command form from synthetic depth views.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::f64::consts::{FRAC_PI_2, PI};

use lavira_server::robot_action::geometry::Intrinsics;
use lavira_server::robot_action::*;

/// Fixtures are `.npy` files, read with the `fmm` command's reader: run with
/// `--features fmm-cli` (`.ci/run` does).
#[cfg(feature = "fmm-cli")]
mod scikit_fmm {
    use std::path::PathBuf;

    use lavira_server::robot_action::fmm::command::{read_field, read_grid};
    use lavira_server::robot_action::{FmmOptions, FmmOrder, FmmSolver};

    fn fixture(name: &str) -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/fmm")
            .join(name)
    }

    /// A fixture grid: (rows, cols, traversability).
    fn load_grid(name: &str) -> (usize, usize, Vec<u8>) {
        read_grid(&fixture(name)).unwrap()
    }

    /// A fixture field (float32), row-major.
    fn load_field(name: &str) -> Vec<f32> {
        read_field(&fixture(name)).unwrap().2
    }

    #[test]
    fn matches_scikit_fmm_fixtures_within_one_percent() {
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(fixture("cases.json")).unwrap()).unwrap();
        let cases = meta["cases"].as_array().unwrap();
        assert!(cases.len() >= 3);
        for case in cases {
            let name = case["name"].as_str().unwrap();
            let goal = (
                case["goal"][0].as_u64().unwrap() as usize,
                case["goal"][1].as_u64().unwrap() as usize,
            );
            let (rows, cols, grid) = load_grid(&format!("{name}_grid.npy"));
            for (order, tag) in [(FmmOrder::First, 1), (FmmOrder::Second, 2)] {
                let reference = load_field(&format!("{name}_order{tag}.npy"));
                assert_eq!(reference.len(), rows * cols);
                let mut solver = FmmSolver::new();
                solver
                    .solve(
                        rows,
                        cols,
                        &grid,
                        &[goal],
                        &FmmOptions {
                            order,
                            early_stop: None,
                        },
                    )
                    .unwrap();
                let ours = solver.field();
                let mut worst = 0.0f64;
                let mut compared = 0;
                for (k, (&a, &b)) in ours.iter().zip(&reference).enumerate() {
                    if b.is_infinite() {
                        assert!(
                            a.is_infinite(),
                            "{name} order {tag}: cell {k} should be unreachable"
                        );
                        continue;
                    }
                    assert!(
                        a.is_finite(),
                        "{name} order {tag}: cell {k} unreachable, ref {b}"
                    );
                    compared += 1;
                    if b > 0.0 {
                        worst = worst.max(f64::from((a - b).abs() / b));
                    } else {
                        assert_eq!(a, 0.0);
                    }
                }
                assert!(
                    compared > rows * cols / 2,
                    "{name}: too few reachable cells"
                );
                eprintln!(
                    "{name} order {tag}: worst relative difference to scikit-fmm {worst:.2e}"
                );
                assert!(
                    worst <= 0.01,
                    "{name} order {tag}: worst relative difference {worst}"
                );
            }
        }
    }

    #[test]
    fn rust_grid_generator_matches_the_python_one() {
        // The benches and `skfmm_side_by_side.py` rely on both producing identical grids.
        for (name, rows, cols, seed) in [("rects64", 64, 64, 7), ("rects96x128", 96, 128, 11)] {
            let (r, c, grid) = load_grid(&format!("{name}_grid.npy"));
            assert_eq!((r, c), (rows, cols));
            let ours =
                lavira_server::robot_action::fmm::rectangle_obstacle_grid(rows, cols, 0.2, seed);
            assert_eq!(ours, grid, "{name}");
        }
    }
}

// ---------------------------------------------------------------------------------------
// Simulated world: a 5 cm ground-truth grid of 1 m tall obstacles, rendered to depth.

struct World {
    origin: [f64; 2],
    cell: f64,
    rows: usize,
    cols: usize,
    blocked: Vec<bool>,
}

impl World {
    /// 9 m × 7 m room, an inner wall with a door, and a pillar.
    fn rooms() -> Self {
        let cell = 0.05;
        let (rows, cols) = (140, 180);
        let mut w = World {
            origin: [-1.0, -3.5],
            cell,
            rows,
            cols,
            blocked: vec![false; rows * cols],
        };
        w.rect([-1.0, -3.5], [8.0, -3.4]);
        w.rect([-1.0, 3.4], [8.0, 3.5]);
        w.rect([-1.0, -3.5], [-0.9, 3.5]);
        w.rect([7.9, -3.5], [8.0, 3.5]);
        // Inner wall at x = 3 with a 1 m door at y ∈ [1.8, 2.8].
        w.rect([2.9, -3.5], [3.1, 1.8]);
        w.rect([2.9, 2.8], [3.1, 3.5]);
        // Pillar in the second room.
        w.rect([5.0, -0.4], [5.5, 0.4]);
        w
    }

    fn rect(&mut self, a: [f64; 2], b: [f64; 2]) {
        for r in 0..self.rows {
            for c in 0..self.cols {
                let x = self.origin[0] + (c as f64 + 0.5) * self.cell;
                let y = self.origin[1] + (r as f64 + 0.5) * self.cell;
                if x >= a[0] && x <= b[0] && y >= a[1] && y <= b[1] {
                    self.blocked[r * self.cols + c] = true;
                }
            }
        }
    }

    fn occupied(&self, x: f64, y: f64) -> bool {
        let c = ((x - self.origin[0]) / self.cell).floor();
        let r = ((y - self.origin[1]) / self.cell).floor();
        if r < 0.0 || c < 0.0 || r as usize >= self.rows || c as usize >= self.cols {
            return true;
        }
        self.blocked[r as usize * self.cols + c as usize]
    }

    /// z-depth image of `cam` at `pose` by marching each pixel's ray.
    fn render(&self, cam: &CameraModel, pose: &Pose2) -> DepthImage {
        let iso = cam.world_from_camera(pose);
        let mut data = vec![0.0f32; (cam.width * cam.height) as usize];
        for v in 0..cam.height {
            for u in 0..cam.width {
                let pc = cam.unproject_camera(f64::from(u) + 0.5, f64::from(v) + 0.5, 1.0);
                let dir_c = pc.coords / pc.coords.norm();
                let dir = iso.rotation * dir_c;
                let o = iso.translation.vector;
                let mut t = 0.0;
                let mut hit = None;
                while t < 6.0 {
                    t += 0.02;
                    let p = o + dir * t;
                    if p.z <= 0.0 || (p.z <= 1.0 && self.occupied(p.x, p.y)) {
                        hit = Some(t);
                        break;
                    }
                }
                if let Some(t) = hit {
                    let z = t * dir_c.z; // z-depth
                    data[(v * cam.width + u) as usize] = z as f32;
                }
            }
        }
        DepthImage::new(cam.width, cam.height, data).unwrap()
    }
}

fn cameras() -> Vec<CameraModel> {
    [0.0, FRAC_PI_2, PI, -FRAC_PI_2]
        .iter()
        .map(|&yaw| CameraModel {
            intrinsics: Intrinsics::from_hfov(90f64.to_radians(), 64, 48),
            width: 64,
            height: 48,
            mount_height: 0.88,
            mount_offset: [0.0, 0.0],
            yaw_offset: yaw,
            pitch: 0.0,
            depth: DepthSemantics::ZDepth,
            min_depth: 0.1,
            max_depth: 5.0,
        })
        .collect()
}

/// Moves the point robot along a straight line in 1 cm steps; stops before an obstacle.
/// Returns whether it tried to enter one.
fn translate(world: &World, pose: &mut Pose2, dist: f64) -> bool {
    let n = (dist.abs() / 0.01).ceil() as usize;
    let step = if n == 0 { 0.0 } else { dist / n as f64 };
    for _ in 0..n {
        let nx = pose.x + step * pose.yaw.cos();
        let ny = pose.y + step * pose.yaw.sin();
        if world.occupied(nx, ny) {
            return true;
        }
        pose.x = nx;
        pose.y = ny;
    }
    false
}

/// Executes a command; returns whether the robot tried to enter an obstacle cell.
fn execute(world: &World, pose: &mut Pose2, cmd: &Command, turn: f64, step: f64) -> bool {
    match cmd {
        Command::Discrete { action } => match action {
            DiscreteAction::Forward => translate(world, pose, step),
            DiscreteAction::TurnLeft => {
                pose.yaw += turn;
                false
            }
            DiscreteAction::TurnRight => {
                pose.yaw -= turn;
                false
            }
            DiscreteAction::Stop => false,
        },
        Command::Velocity {
            linear,
            angular,
            valid_for,
        } => {
            let n = (valid_for / 0.01).ceil().max(1.0) as usize;
            let dt = valid_for / n as f64;
            for _ in 0..n {
                pose.yaw += angular * dt;
                if translate(world, pose, linear * dt) {
                    return true;
                }
            }
            false
        }
        Command::Waypoints { poses, .. } => {
            // The robot's own local planner: straight lines between waypoints, at most
            // 1 m of travel per command.
            let mut budget: f64 = 1.0;
            for wp in poses {
                let d = pose.distance_to([wp.x, wp.y]);
                if d > 1e-9 {
                    pose.yaw = (wp.y - pose.y).atan2(wp.x - pose.x);
                }
                let go = d.min(budget);
                if translate(world, pose, go) {
                    return true;
                }
                budget -= go;
                if budget <= 1e-9 {
                    break;
                }
            }
            false
        }
        Command::Primitive { rotate, advance } => {
            pose.yaw += rotate;
            translate(world, pose, *advance)
        }
        Command::Hold | Command::Stop => false,
    }
}

fn drive(form: CommandForm, max_steps: usize) -> (usize, f64) {
    let world = World::rooms();
    let cams = cameras();
    let config = RobotActionConfig::with_form(form);
    let (turn, step) = (config.controller.turn_angle, config.controller.forward_step);
    let mut ra = RobotAction::new(config);
    let mut pose = Pose2::new(0.5, -1.5, 0.0);
    let goal = [6.5, 1.0];
    ra.set_target(goal, TargetSource::Vision).unwrap();
    let mut reached = None;
    for k in 0..max_steps {
        let images: Vec<DepthImage> = cams.iter().map(|c| world.render(c, &pose)).collect();
        let views: Vec<(CameraModel, &DepthImage)> =
            cams.iter().copied().zip(images.iter()).collect();
        let out = ra.observe(&pose, &views).unwrap();
        match out.target_status {
            TargetStatus::Ended { outcome, .. } => match outcome {
                TargetOutcome::Reached => {
                    reached = Some(k);
                    break;
                }
                // The orchestration would ask for a new decision; here it re-issues the
                // same target.
                _ => ra.set_target(goal, TargetSource::Vision).unwrap(),
            },
            TargetStatus::Active { .. } => {}
            other => panic!("unexpected status {other:?}"),
        }
        assert!(
            !execute(&world, &mut pose, &out.command, turn, step),
            "{form:?}: step {k}: command {:?} from {pose:?} ran into an obstacle",
            out.command
        );
        assert!(!world.occupied(pose.x, pose.y));
    }
    let k = reached.unwrap_or_else(|| panic!("{form:?}: goal not reached, robot at {pose:?}"));
    (k, pose.distance_to(goal))
}

#[test]
fn discrete_commands_reach_the_goal_through_the_door() {
    let (steps, d) = drive(CommandForm::Discrete, 400);
    assert!(d <= 0.75);
    assert!(steps > 20);
}

#[test]
fn velocity_commands_reach_the_goal_through_the_door() {
    let (_, d) = drive(CommandForm::Velocity, 400);
    assert!(d <= 0.75);
}

#[test]
fn waypoint_commands_reach_the_goal_through_the_door() {
    let (_, d) = drive(CommandForm::Waypoints, 100);
    assert!(d <= 0.75);
}

#[test]
fn primitive_commands_reach_the_goal_through_the_door() {
    let (_, d) = drive(CommandForm::Primitive, 150);
    assert!(d <= 0.75);
}

#[test]
fn projected_box_lands_on_the_floor_point_and_pulls_back_from_walls() {
    let world = World::rooms();
    let cams = cameras();
    let mut ra = RobotAction::new(RobotActionConfig::default());
    let pose = Pose2::new(0.5, -1.5, 0.0);
    let images: Vec<DepthImage> = cams.iter().map(|c| world.render(c, &pose)).collect();
    let views: Vec<(CameraModel, &DepthImage)> = cams.iter().copied().zip(images.iter()).collect();
    ra.observe(&pose, &views).unwrap();
    // A box whose bottom edge is at the wall base straight ahead (x = 2.9): its bottom
    // centre projects onto the wall, which is blocked → pulled back toward the robot.
    let front = &cams[0];
    let wall = nalgebra::Point3::new(2.9, -1.5, 0.02);
    let (u, v, _) = front.project(&pose, &wall).unwrap();
    let bbox = BoundingBox::new(u - 5.0, v - 10.0, u + 5.0, v);
    let t = ra
        .project_target(front, &pose, &bbox, None, &images[0])
        .unwrap();
    assert!((t.raw_world[0] - 2.9).abs() < 0.25, "{t:?}");
    assert!(t.pulled_back && t.free);
    assert!(t.world[0] < t.raw_world[0] && t.world[0] > 2.2, "{t:?}");
    assert!(ra.map().unwrap().traversable_at(t.world));
    // A floor point in the open: no pull-back, lands within 2 cm·depth of the truth.
    let floor = nalgebra::Point3::new(1.8, -1.2, 0.0);
    let (u, v, _) = front.project(&pose, &floor).unwrap();
    let bbox = BoundingBox::new(u - 4.0, v - 8.0, u + 4.0, v + 0.5);
    let t = ra
        .project_target(front, &pose, &bbox, None, &images[0])
        .unwrap();
    assert!(!t.pulled_back);
    assert!(
        (t.world[0] - 1.8).abs() < 0.1 && (t.world[1] + 1.2).abs() < 0.1,
        "{t:?}"
    );
}

#[test]
fn snapshot_restores_the_episode() {
    let world = World::rooms();
    let cams = cameras();
    let mut ra = RobotAction::new(RobotActionConfig::with_form(CommandForm::Velocity));
    let pose = Pose2::new(0.5, -1.5, 0.3);
    let images: Vec<DepthImage> = cams.iter().map(|c| world.render(c, &pose)).collect();
    let views: Vec<(CameraModel, &DepthImage)> = cams.iter().copied().zip(images.iter()).collect();
    ra.set_target([6.5, 1.0], TargetSource::VisionStop).unwrap();
    ra.observe(&pose, &views).unwrap();
    let snap = ra.snapshot().unwrap();
    let json = serde_json::to_string(&snap).unwrap();
    let back: RobotActionSnapshot = serde_json::from_str(&json).unwrap();
    let mut restored = RobotAction::restore(back).unwrap();
    assert_eq!(restored.map().unwrap().cells(), ra.map().unwrap().cells());
    let a = ra.observe(&pose, &views).unwrap();
    let b = restored.observe(&pose, &views).unwrap();
    assert_eq!(a, b);
    // Bad input is rejected without touching the episode.
    let bad = DepthImage {
        width: 64,
        height: 48,
        data: vec![1.0; 5],
    };
    let before = restored.snapshot().unwrap();
    assert!(restored.observe(&pose, &[(cams[0], &bad)]).is_err());
    assert!(
        restored
            .observe(&Pose2::new(f64::NAN, 0.0, 0.0), &views)
            .is_err()
    );
    assert_eq!(restored.snapshot().unwrap(), before);
}

#[test]
fn blocked_forward_marks_a_collision_and_stuck_ends_the_target() {
    let outcome = drive_into_an_invisible_obstacle(true);
    assert_eq!(outcome, TargetOutcome::Stuck);
}

#[test]
fn without_giving_up_when_stuck_the_timeout_ends_the_target() {
    let outcome = drive_into_an_invisible_obstacle(false);
    assert_eq!(outcome, TargetOutcome::TimedOut);
}

/// An invisible obstacle (nothing in the depth) stops every FORWARD: the rules must mark
/// collision cells ahead, try a recovery, and finally give the target up.
fn drive_into_an_invisible_obstacle(give_up_when_stuck: bool) -> TargetOutcome {
    let cams = cameras();
    let empty: Vec<DepthImage> = cams
        .iter()
        .map(|c| {
            DepthImage::new(c.width, c.height, vec![0.0; (c.width * c.height) as usize]).unwrap()
        })
        .collect();
    let views: Vec<(CameraModel, &DepthImage)> = cams.iter().copied().zip(empty.iter()).collect();
    let mut config = RobotActionConfig::with_form(CommandForm::Discrete);
    config.rules.give_up_when_stuck = give_up_when_stuck;
    // Long enough for the stuck rule to act first when it may.
    config.rules.timeout_steps = 100;
    let mut ra = RobotAction::new(config);
    let mut pose = Pose2::new(0.0, 0.0, 0.0);
    ra.set_target([3.0, 0.0], TargetSource::Vision).unwrap();
    let mut collisions = 0;
    let mut outcome = None;
    for _ in 0..150 {
        let out = ra.observe(&pose, &views).unwrap();
        collisions += out.collision_cells;
        if let TargetStatus::Ended { outcome: o, .. } = out.target_status {
            outcome = Some(o);
            break;
        }
        // Turns happen; forward steps do not move at all.
        if let Command::Discrete { action } = out.command {
            match action {
                DiscreteAction::TurnLeft => pose.yaw += 15f64.to_radians(),
                DiscreteAction::TurnRight => pose.yaw -= 15f64.to_radians(),
                _ => {}
            }
        }
    }
    assert!(collisions > 0, "no collision cells marked");
    let map = ra.map().unwrap();
    assert!(map.count(lavira_server::robot_action::mapping::COLLISION) > 0);
    assert_eq!(ra.target(), None);
    outcome.expect("the target did not end")
}

#[test]
fn a_robot_next_to_a_newly_mapped_wall_still_plans_out() {
    // A 6 m room (outside the world grid counts as occupied) and a 6 m wall whose face
    // is 0.1 m from the robot's centre (y = 0.1, robot at y = 0.025), not seen until the
    // robot stands beside it: the first views have no returns.
    let mut world = World {
        origin: [-3.0, -3.0],
        cell: 0.05,
        rows: 120,
        cols: 120,
        blocked: vec![false; 120 * 120],
    };
    world.rect([-2.0, 0.1], [2.9, 0.15]);
    let cams = cameras();
    let mut config = RobotActionConfig::with_form(CommandForm::Discrete);
    // The episode default (robot.radius_m): obstacles dilated by 4 cells.
    config.map.robot_radius = 0.18;
    let (turn, step) = (config.controller.turn_angle, config.controller.forward_step);
    let mut ra = RobotAction::new(config);
    let mut pose = Pose2::new(0.025, 0.025, 0.0);
    let blank: Vec<DepthImage> = cams
        .iter()
        .map(|c| {
            DepthImage::new(c.width, c.height, vec![0.0; (c.width * c.height) as usize]).unwrap()
        })
        .collect();
    let views: Vec<(CameraModel, &DepthImage)> = cams.iter().copied().zip(blank.iter()).collect();
    ra.observe(&pose, &views).unwrap();
    let goal = [1.5, -2.0]; // 2.1 m from the wall
    ra.set_target(goal, TargetSource::Vision).unwrap();
    let wall_y = 0.1;
    let mut reached = None;
    for k in 0..120 {
        let images: Vec<DepthImage> = cams.iter().map(|c| world.render(c, &pose)).collect();
        let views: Vec<(CameraModel, &DepthImage)> =
            cams.iter().copied().zip(images.iter()).collect();
        let out = ra.observe(&pose, &views).unwrap();
        if k == 0 {
            // The wall is mapped now and its inflation covers the robot's cell and the
            // ring around its 3×3 cells. Before the footprint and visited cells were
            // opened for planning, that ring walled the robot in: the goal was
            // unreachable, the nearest reachable cell was the robot's own, and the
            // target ended here as "closest reached".
            let map = ra.map().unwrap();
            let (r, c) = map.world_to_cell([pose.x, pose.y]).unwrap();
            let (wr, wc) = map.world_to_cell([pose.x, wall_y + 0.01]).unwrap();
            let near = (wc - 10..=wc + 10).filter(|&c| map.obstacle(wr, c)).count();
            assert!(near >= 10, "wall not mapped beside the robot: {near} cells");
            assert!(map.blocked(r, c) && map.blocked(r - 2, c));
            let TargetStatus::Active { reachable, .. } = out.target_status else {
                panic!("target ended beside the wall: {:?}", out.target_status);
            };
            assert!(reachable);
            // The plan's first move leaves the wall.
            let plan = out.plan.as_ref().unwrap();
            assert!(plan.path[1][1] < pose.y - 0.1, "{:?}", plan.path);
            assert!(plan.short_term_goal[1] < pose.y - 0.1, "{plan:?}");
        }
        match out.target_status {
            TargetStatus::Ended {
                outcome: TargetOutcome::Reached,
                ..
            } => {
                reached = Some(k);
                break;
            }
            TargetStatus::Active { .. } => {}
            other => panic!("step {k}: {other:?} at {pose:?}"),
        }
        assert!(
            !execute(&world, &mut pose, &out.command, turn, step),
            "step {k}: {:?} from {pose:?} ran into the wall",
            out.command
        );
        assert!(pose.y < wall_y);
    }
    assert!(reached.is_some(), "goal not reached, robot at {pose:?}");
    // The robot's trail is on the map.
    let map = ra.map().unwrap();
    let (r, c) = map.world_to_cell([0.025, 0.025]).unwrap();
    assert!(map.visited(r, c));
    assert!(map.count(lavira_server::robot_action::mapping::VISITED) > 20);
}
