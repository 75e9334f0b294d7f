//! ROS messages into the service's wire messages: colour and depth images into `Image`s of
//! the encodings the service takes (ARCHITECTURE.md §3: raw rgb8, JPEG, PNG; depth as uint16
//! millimetres or float32 metres), camera info into a rig view, odometry and TF into a pose.
//! Frames map directly: REP 103's base frame is the service's robot frame and REP 105's
//! `odom` its world frame, so a pose is the planar part of `odom → base_link`.

use lavira_proto::v1 as pb;

use crate::config::{DepthSemantics, ViewConfig};
use crate::msgs;

/// An image the bridge cannot send, naming the view and the stream.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("view {view} {stream} image: {message}")]
pub struct ImageError {
    pub view: String,
    /// `colour` or `depth`.
    pub stream: &'static str,
    pub message: String,
}

const COLOUR_ENCODINGS: &str = "rgb8, bgr8, rgba8, bgra8 or mono8";
const DEPTH_ENCODINGS: &str = "16UC1, mono16 (millimetres) or 32FC1 (metres)";

fn rows<'a>(
    img: &'a msgs::Image,
    bytes_per_pixel: usize,
    err: &dyn Fn(String) -> ImageError,
) -> Result<impl Iterator<Item = &'a [u8]>, ImageError> {
    let (w, h) = (img.width as usize, img.height as usize);
    if w == 0 || h == 0 {
        return Err(err(format!("empty image ({w}×{h})")));
    }
    let row = w * bytes_per_pixel;
    let step = img.step as usize;
    if step < row {
        return Err(err(format!(
            "step {step} is less than width × {bytes_per_pixel} bytes ({row})"
        )));
    }
    let need = step * (h - 1) + row;
    if img.data.len() < need {
        return Err(err(format!(
            "{} bytes of data for {w}×{h} at step {step} (need {need})",
            img.data.len()
        )));
    }
    Ok(img.data.chunks(step).take(h).map(move |r| &r[..row]))
}

/// A colour `sensor_msgs/Image` as raw rgb8.
pub fn colour_image(view: &str, img: &msgs::Image) -> Result<pb::Image, ImageError> {
    let err = |message: String| ImageError {
        view: view.to_string(),
        stream: "colour",
        message,
    };
    let (bpp, order): (usize, [usize; 3]) = match img.encoding.as_str() {
        "rgb8" => (3, [0, 1, 2]),
        "bgr8" => (3, [2, 1, 0]),
        "rgba8" => (4, [0, 1, 2]),
        "bgra8" => (4, [2, 1, 0]),
        "mono8" | "8UC1" => (1, [0, 0, 0]),
        other => {
            return Err(err(format!(
                "encoding {other:?} is not a colour encoding the bridge takes ({COLOUR_ENCODINGS})"
            )));
        }
    };
    let (w, h) = (img.width, img.height);
    let mut data = Vec::with_capacity(w as usize * h as usize * 3);
    let packed = img.step as usize == w as usize * bpp && img.encoding == "rgb8";
    if packed && img.data.len() >= (w * h * 3) as usize {
        // The common case: the bytes are already what the service takes.
        data.extend_from_slice(&img.data[..(w * h * 3) as usize]);
    } else {
        for row in rows(img, bpp, &err)? {
            for px in row.chunks_exact(bpp) {
                data.extend_from_slice(&[px[order[0]], px[order[1]], px[order[2]]]);
            }
        }
    }
    Ok(pb::Image {
        encoding: pb::ImageEncoding::Rgb8 as i32,
        width: w,
        height: h,
        data,
    })
}

/// A `sensor_msgs/CompressedImage` passed through as JPEG or PNG, declared at the view's
/// size (the service checks the file's own header against it before decoding).
pub fn compressed_image(
    view: &str,
    img: &msgs::CompressedImage,
    size: (u32, u32),
) -> Result<pb::Image, ImageError> {
    let err = |message: String| ImageError {
        view: view.to_string(),
        stream: "colour",
        message,
    };
    let format = img.format.to_ascii_lowercase();
    let encoding = if img.data.starts_with(&[0xFF, 0xD8]) {
        pb::ImageEncoding::Jpeg
    } else if img.data.starts_with(b"\x89PNG") {
        pb::ImageEncoding::Png
    } else {
        return Err(err(format!(
            "compressed format {:?} with data that is neither JPEG nor PNG",
            img.format
        )));
    };
    let says_png = format.contains("png");
    let says_jpeg = format.contains("jpeg") || format.contains("jpg");
    if (says_png && encoding != pb::ImageEncoding::Png)
        || (says_jpeg && encoding != pb::ImageEncoding::Jpeg)
    {
        return Err(err(format!(
            "format {:?} does not match the data ({})",
            img.format,
            encoding.as_str_name()
        )));
    }
    Ok(pb::Image {
        encoding: encoding as i32,
        width: size.0,
        height: size.1,
        data: img.data.clone(),
    })
}

/// A depth `sensor_msgs/Image` as little-endian uint16 millimetres or float32 metres.
pub fn depth_image(view: &str, img: &msgs::Image) -> Result<pb::Image, ImageError> {
    let err = |message: String| ImageError {
        view: view.to_string(),
        stream: "depth",
        message,
    };
    let (bpp, encoding) = match img.encoding.as_str() {
        "16UC1" | "mono16" => (2, pb::ImageEncoding::DepthU16),
        "32FC1" => (4, pb::ImageEncoding::DepthF32),
        other => {
            return Err(err(format!(
                "encoding {other:?} is not a depth encoding the bridge takes ({DEPTH_ENCODINGS})"
            )));
        }
    };
    let (w, h) = (img.width, img.height);
    let size = w as usize * h as usize * bpp;
    let mut data = Vec::with_capacity(size);
    if img.is_bigendian == 0 && img.step as usize == w as usize * bpp && img.data.len() >= size {
        data.extend_from_slice(&img.data[..size]);
    } else {
        for row in rows(img, bpp, &err)? {
            if img.is_bigendian == 0 {
                data.extend_from_slice(row);
            } else {
                for px in row.chunks_exact(bpp) {
                    data.extend(px.iter().rev());
                }
            }
        }
    }
    Ok(pb::Image {
        encoding: encoding as i32,
        width: w,
        height: h,
        data,
    })
}

/// The rig view of a configured camera, with the intrinsics of its `CameraInfo` when it has
/// one (the rectified `K`, pixels).
pub fn camera_view(view: &ViewConfig, info: Option<&msgs::CameraInfo>) -> pb::CameraView {
    let mut v = pb::CameraView {
        name: view.name.clone(),
        width: view.width,
        height: view.height,
        hfov_deg: view.hfov_deg,
        mount_height_m: view.mount_height_m,
        yaw_offset_rad: view.yaw_offset_rad,
        pitch_rad: view.pitch_rad,
        depth_semantics: match view.depth_semantics {
            DepthSemantics::ZDepth => pb::DepthSemantics::ZDepth,
            DepthSemantics::RayDistance => pb::DepthSemantics::RayDistance,
        } as i32,
        min_depth_m: view.min_depth_m,
        max_depth_m: view.max_depth_m,
        ..Default::default()
    };
    if let Some(info) = info {
        v.width = Some(info.width);
        v.height = Some(info.height);
        let k = info.k;
        if k[0] > 0.0 && k[4] > 0.0 {
            v.fx = Some(k[0]);
            v.fy = Some(k[4]);
            v.cx = Some(k[2]);
            v.cy = Some(k[5]);
            v.hfov_deg = None;
        }
    }
    v
}

/// The view's image size: its camera info's, else the configured one.
pub fn view_size(view: &ViewConfig, info: Option<&msgs::CameraInfo>) -> (u32, u32) {
    match info {
        Some(i) => (i.width, i.height),
        None => (view.width.unwrap_or(640), view.height.unwrap_or(480)),
    }
}

/// The planar pose of an `odom → base_link` transform or odometry pose.
pub fn planar_pose(p: &msgs::Pose) -> pb::Pose {
    pb::Pose {
        x: p.position.x,
        y: p.position.y,
        yaw: p.orientation.yaw(),
    }
}

/// The pose in a TF message: the transform from `parent` to `child`, if the message has it.
pub fn tf_pose(msg: &msgs::TfMessage, parent: &str, child: &str) -> Option<(msgs::Time, pb::Pose)> {
    let trim = |s: &str| s.trim_start_matches('/').to_string();
    let (parent, child) = (trim(parent), trim(child));
    msg.transforms
        .iter()
        .find(|t| trim(&t.header.frame_id) == parent && trim(&t.child_frame_id) == child)
        .map(|t| {
            let tr = &t.transform;
            (
                t.header.stamp,
                planar_pose(&msgs::Pose {
                    position: tr.translation,
                    orientation: tr.rotation,
                }),
            )
        })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    fn image(encoding: &str, w: u32, h: u32, bpp: u32, pad: u32) -> msgs::Image {
        let step = w * bpp + pad;
        msgs::Image {
            height: h,
            width: w,
            encoding: encoding.into(),
            step,
            data: (0..step * h).map(|i| (i % 251) as u8).collect(),
            ..Default::default()
        }
    }

    #[test]
    fn rgb8_passes_through_and_bgr_is_reordered() {
        let img = image("rgb8", 4, 2, 3, 0);
        let out = colour_image("front", &img).unwrap();
        assert_eq!(out.data, img.data);
        assert_eq!(out.encoding, pb::ImageEncoding::Rgb8 as i32);
        let img = image("bgra8", 2, 2, 4, 3);
        let out = colour_image("front", &img).unwrap();
        assert_eq!(out.data.len(), 2 * 2 * 3);
        // First pixel B G R A = 0 1 2 3 -> R G B = 2 1 0; second row starts at step 11.
        assert_eq!(&out.data[..3], &[2, 1, 0]);
        assert_eq!(&out.data[6..9], &[13, 12, 11]);
    }

    #[test]
    fn a_wrong_encoding_names_view_stream_and_encoding() {
        let e = colour_image("left", &image("16UC1", 2, 2, 2, 0)).unwrap_err();
        assert_eq!(e.view, "left");
        assert!(
            e.to_string()
                .starts_with("view left colour image: encoding \"16UC1\"")
        );
        let e = depth_image("left", &image("rgb8", 2, 2, 3, 0)).unwrap_err();
        assert!(e.to_string().contains("not a depth encoding"), "{e}");
        let mut short = image("rgb8", 4, 4, 3, 2);
        short.data.truncate(10);
        let e = colour_image("front", &short).unwrap_err();
        assert!(e.to_string().contains("bytes of data"), "{e}");
    }

    #[test]
    fn depth_keeps_its_units_and_swaps_big_endian() {
        let img = image("32FC1", 3, 2, 4, 0);
        let out = depth_image("front", &img).unwrap();
        assert_eq!(out.encoding, pb::ImageEncoding::DepthF32 as i32);
        assert_eq!(out.data, img.data);
        let mut be = image("16UC1", 2, 1, 2, 0);
        be.is_bigendian = 1;
        be.data = vec![0x01, 0x02, 0x03, 0x04];
        let out = depth_image("front", &be).unwrap();
        assert_eq!(out.data, vec![0x02, 0x01, 0x04, 0x03]);
        assert_eq!(out.encoding, pb::ImageEncoding::DepthU16 as i32);
    }

    #[test]
    fn compressed_images_are_checked_against_their_format() {
        let jpeg = msgs::CompressedImage {
            format: "rgb8; jpeg compressed bgr8".into(),
            data: vec![0xFF, 0xD8, 0xFF, 0xE0],
            ..Default::default()
        };
        let out = compressed_image("front", &jpeg, (640, 480)).unwrap();
        assert_eq!(out.encoding, pb::ImageEncoding::Jpeg as i32);
        assert_eq!((out.width, out.height), (640, 480));
        let lying = msgs::CompressedImage {
            format: "png".into(),
            ..jpeg
        };
        assert!(compressed_image("front", &lying, (640, 480)).is_err());
    }

    #[test]
    fn camera_info_gives_the_intrinsics() {
        let view: ViewConfig = toml::from_str(
            "name = \"left\"\ncolour_topic = \"/c\"\ndepth_topic = \"/d\"\nyaw_offset_rad = 1.5\n",
        )
        .unwrap();
        let info = msgs::CameraInfo {
            width: 640,
            height: 480,
            k: [320.0, 0.0, 319.5, 0.0, 321.0, 239.5, 0.0, 0.0, 1.0],
            ..Default::default()
        };
        let v = camera_view(&view, Some(&info));
        assert_eq!(
            (v.fx, v.fy, v.cx, v.cy),
            (Some(320.0), Some(321.0), Some(319.5), Some(239.5))
        );
        assert_eq!((v.width, v.height), (Some(640), Some(480)));
        assert_eq!(v.yaw_offset_rad, Some(1.5));
    }

    #[test]
    fn tf_finds_odom_to_base_link() {
        let msg = msgs::TfMessage {
            transforms: vec![
                msgs::TransformStamped {
                    header: msgs::Header {
                        frame_id: "map".into(),
                        ..Default::default()
                    },
                    child_frame_id: "odom".into(),
                    ..Default::default()
                },
                msgs::TransformStamped {
                    header: msgs::Header {
                        frame_id: "odom".into(),
                        stamp: msgs::Time { sec: 3, nanosec: 0 },
                    },
                    child_frame_id: "/base_link".into(),
                    transform: msgs::Transform {
                        translation: msgs::Vector3 {
                            x: 1.0,
                            y: 2.0,
                            z: 0.0,
                        },
                        rotation: msgs::Quaternion::from_yaw(0.7),
                    },
                },
            ],
        };
        let (t, p) = tf_pose(&msg, "odom", "base_link").unwrap();
        assert_eq!(t.sec, 3);
        assert!((p.x - 1.0).abs() < 1e-12 && (p.y - 2.0).abs() < 1e-12);
        assert!((p.yaw - 0.7).abs() < 1e-12);
        assert!(tf_pose(&msg, "odom", "camera").is_none());
    }
}
