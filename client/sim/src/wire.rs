//! Conversions between the simulator's types and the `lavira.v1` wire messages, for the
//! evaluation harness and the demo.

use lavira_proto::v1;

use super::motion::{DiscreteAction, Motion};
use super::render::{CameraSpec, Frame, Rig};
use super::{Episode, Point2, Pose};

pub fn pose_to_proto(p: Pose) -> v1::Pose {
    v1::Pose {
        x: p.x,
        y: p.y,
        yaw: p.yaw,
    }
}

pub fn pose_from_proto(p: &v1::Pose) -> Pose {
    Pose::new(p.x, p.y, p.yaw)
}

pub fn point_to_proto(p: Point2) -> v1::Point2 {
    v1::Point2 { x: p.x, y: p.y }
}

/// `profile` for both stages; None leaves the server's `[stages]`.
pub fn stage_profiles(profile: Option<&str>) -> Option<v1::StageProfiles> {
    profile.map(|p| v1::StageProfiles {
        language_action: Some(p.to_string()),
        vision_action: Some(p.to_string()),
    })
}

pub fn camera_to_proto(c: &CameraSpec) -> v1::CameraView {
    v1::CameraView {
        name: c.name.clone(),
        width: Some(c.width),
        height: Some(c.height),
        hfov_deg: Some(c.hfov_rad.to_degrees()),
        mount_height_m: Some(c.mount_height_m),
        yaw_offset_rad: Some(c.yaw_offset_rad),
        pitch_rad: Some(c.pitch_rad),
        depth_semantics: v1::DepthSemantics::ZDepth as i32,
        // The simulated camera sees to 10 m; the service's default range (5 m, the
        // method's) is kept, so farther returns count as "beyond range" as on a robot.
        ..v1::CameraView::default()
    }
}

pub fn rig_to_proto(rig: &Rig) -> v1::CameraRig {
    v1::CameraRig {
        views: rig.views.iter().map(camera_to_proto).collect(),
        can_rotate_in_place: Some(true),
        // Unset: the service looks around when the rig lacks directions.
        look_around: None,
        directions: vec![],
        look_around_return: None,
    }
}

/// A rendered view as raw rgb8 and little-endian uint16 millimetres depth (0 = no return).
pub fn frame_to_view(name: &str, frame: &Frame) -> v1::ViewImages {
    v1::ViewImages {
        name: name.to_string(),
        rgb: Some(v1::Image {
            encoding: v1::ImageEncoding::Rgb8 as i32,
            width: frame.width,
            height: frame.height,
            data: frame.rgb.clone(),
        }),
        depth: Some(v1::Image {
            encoding: v1::ImageEncoding::DepthU16 as i32,
            width: frame.width,
            height: frame.height,
            data: frame.depth_mm_le_bytes(),
        }),
    }
}

pub fn ground_truth(ep: &Episode) -> v1::GroundTruth {
    v1::GroundTruth {
        goal: Some(point_to_proto(ep.goal)),
        reference_path: ep
            .reference_path
            .iter()
            .copied()
            .map(point_to_proto)
            .collect(),
        geodesic_start_distance_m: Some(ep.geodesic_start_m),
    }
}

/// The motion a command asks for; None for HOLD and STOP (nothing to move: HOLD means send
/// the next observation unmoved, STOP ends the episode) and for bodies that do not match.
pub fn command_motion(cmd: &v1::Command) -> Option<Motion> {
    use v1::command::Body;
    if lavira_client::api::command_kind(cmd) != v1::CommandKind::Move {
        return None;
    }
    match cmd.body.as_ref()? {
        Body::Discrete(a) => Some(Motion::Discrete(
            match v1::DiscreteAction::try_from(*a).ok()? {
                v1::DiscreteAction::Stop => DiscreteAction::Stop,
                v1::DiscreteAction::MoveForward => DiscreteAction::MoveForward,
                v1::DiscreteAction::TurnLeft => DiscreteAction::TurnLeft,
                v1::DiscreteAction::TurnRight => DiscreteAction::TurnRight,
            },
        )),
        Body::Velocity(v) => Some(Motion::Velocity {
            linear_mps: v.linear_mps,
            angular_radps: v.angular_radps,
            valid_for_s: v.valid_for_s,
        }),
        Body::Waypoints(w) => Some(Motion::Waypoints(
            w.poses.iter().map(pose_from_proto).collect(),
        )),
        Body::Primitive(p) => Some(Motion::Primitive {
            rotate_rad: p.rotate_rad,
            advance_m: p.advance_m,
        }),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    #[test]
    fn commands_map_to_motions() {
        let fwd = v1::Command {
            kind: v1::CommandKind::Move as i32,
            body: Some(v1::command::Body::Discrete(
                v1::DiscreteAction::MoveForward as i32,
            )),
            reason: String::new(),
        };
        assert_eq!(
            command_motion(&fwd),
            Some(Motion::Discrete(DiscreteAction::MoveForward))
        );
        let hold = v1::Command {
            kind: v1::CommandKind::Hold as i32,
            body: None,
            reason: String::new(),
        };
        assert_eq!(command_motion(&hold), None);
        let prim = v1::Command {
            kind: v1::CommandKind::Move as i32,
            body: Some(v1::command::Body::Primitive(v1::PrimitiveCommand {
                rotate_rad: 0.5,
                advance_m: 1.0,
            })),
            reason: String::new(),
        };
        assert_eq!(
            command_motion(&prim),
            Some(Motion::Primitive {
                rotate_rad: 0.5,
                advance_m: 1.0
            })
        );
        let mut frame = Frame::new(4, 3);
        frame.depth[1] = 2.3456;
        let v = frame_to_view("front", &frame);
        let depth = v.depth.unwrap().data;
        assert_eq!(depth.len(), 4 * 3 * 2);
        assert_eq!(u16::from_le_bytes([depth[2], depth[3]]), 2346);
        assert_eq!(v.rgb.unwrap().data.len(), 4 * 3 * 3);
        let stop = v1::Command {
            kind: v1::CommandKind::Stop as i32,
            body: None,
            reason: String::new(),
        };
        assert_eq!(command_motion(&stop), None);
        let rig = rig_to_proto(&Rig::four_views());
        assert_eq!(rig.views.len(), 4);
        assert_eq!(rig.views[0].max_depth_m, None);
        assert!((rig.views[1].hfov_deg.unwrap() - 90.0).abs() < 1e-9);
    }
}
