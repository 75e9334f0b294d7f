//! Shared synthetic scene for the mapping and robot benches: a 6 m × 8 m box room seen by
//! four 640×480 z-depth cameras (R2R-CE mounting), depth from ray–plane intersections.
use lavira_server::robot_action::geometry::{CameraModel, DepthImage, Pose2};

pub fn cameras() -> Vec<CameraModel> {
    [0.0, 90f64, 180.0, -90.0]
        .iter()
        .map(|d: &f64| CameraModel::r2r(d.to_radians()))
        .collect()
}

/// Depth of the room walls (x ∈ [-2, 4], y ∈ [-3, 5], 1.2 m tall box at x = 2.5) and floor.
pub fn render(cam: &CameraModel, pose: &Pose2) -> DepthImage {
    let iso = cam.world_from_camera(pose);
    let o = iso.translation.vector;
    let mut data = vec![0.0f32; (cam.width * cam.height) as usize];
    for v in 0..cam.height {
        for u in 0..cam.width {
            let pc = cam.unproject_camera(f64::from(u) + 0.5, f64::from(v) + 0.5, 1.0);
            let d = iso.rotation * pc.coords; // per unit z-depth
            let mut best = f64::INFINITY;
            // Floor z = 0.
            if d.z < -1e-9 {
                best = best.min(-o.z / d.z);
            }
            for (axis, plane) in [(0usize, -2.0f64), (0, 4.0), (1, -3.0), (1, 5.0)] {
                let dv = d[axis];
                if dv.abs() > 1e-9 {
                    let t = (plane - o[axis]) / dv;
                    if t > 0.0 {
                        best = best.min(t);
                    }
                }
            }
            // A box obstacle: face x = 2.5, y ∈ [-0.5, 0.5], z ≤ 1.2.
            if d.x.abs() > 1e-9 {
                let t = (2.5 - o.x) / d.x;
                let p = o + d * t;
                if t > 0.0 && p.y.abs() <= 0.5 && p.z <= 1.2 {
                    best = best.min(t);
                }
            }
            if best.is_finite() {
                data[(v * cam.width + u) as usize] = best as f32;
            }
        }
    }
    DepthImage {
        width: cam.width,
        height: cam.height,
        data,
    }
}
