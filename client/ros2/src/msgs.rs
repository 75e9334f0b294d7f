//! The ROS 2 messages the bridge reads and writes, field for field as their `.msg` files
//! define them in Humble and Jazzy (the layouts are the same in both): CDR serialises a
//! struct's fields in order, so the order here is the wire format. Each message names its
//! ROS type, from which the DDS type name follows (`sensor_msgs/Image` is
//! `sensor_msgs::msg::dds_::Image_` on the wire).

use serde::{Deserialize, Serialize};

/// `uint8[]` fields as one block of bytes: CDR writes a byte sequence as its length and the
/// bytes, which serde's byte methods read and write at once instead of element by element
/// (a 640×480 image is 921 600 of them).
mod byte_seq {
    use serde::de::{Error, SeqAccess, Visitor};
    use serde::{Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &[u8], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(v)
    }

    struct Bytes;

    impl<'de> Visitor<'de> for Bytes {
        type Value = Vec<u8>;

        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("a byte sequence")
        }

        fn visit_bytes<E: Error>(self, v: &[u8]) -> Result<Vec<u8>, E> {
            Ok(v.to_vec())
        }

        fn visit_byte_buf<E: Error>(self, v: Vec<u8>) -> Result<Vec<u8>, E> {
            Ok(v)
        }

        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<u8>, A::Error> {
            let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(1 << 24));
            while let Some(b) = seq.next_element()? {
                out.push(b);
            }
            Ok(out)
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        d.deserialize_byte_buf(Bytes)
    }
}

/// A ROS message type: its package and name.
pub trait RosType {
    const PACKAGE: &'static str;
    const NAME: &'static str;
}

macro_rules! ros_type {
    ($t:ty, $pkg:literal, $name:literal) => {
        impl RosType for $t {
            const PACKAGE: &'static str = $pkg;
            const NAME: &'static str = $name;
        }
        impl ros2_client::Message for $t {}
    };
}

/// `builtin_interfaces/Time`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// Seconds as a float (the service's `timestamp_s`).
    pub fn seconds(self) -> f64 {
        f64::from(self.sec) + f64::from(self.nanosec) * 1e-9
    }

    pub fn from_seconds(s: f64) -> Time {
        let sec = s.floor();
        let nanosec = ((s - sec) * 1e9).round().min(999_999_999.0) as u32;
        Time {
            sec: sec as i32,
            nanosec,
        }
    }
}

/// `builtin_interfaces/Duration`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct RosDuration {
    pub sec: i32,
    pub nanosec: u32,
}

/// `std_msgs/Header`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `std_msgs/String`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StringMsg {
    pub data: String,
}
ros_type!(StringMsg, "std_msgs", "String");

/// `std_msgs/ColorRGBA`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ColorRgba {
    pub r: f32,
    pub g: f32,
    pub b: f32,
    pub a: f32,
}

/// `sensor_msgs/Image`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    /// Bytes per row (at least `width` × bytes per pixel).
    pub step: u32,
    #[serde(with = "byte_seq")]
    pub data: Vec<u8>,
}
ros_type!(Image, "sensor_msgs", "Image");

/// `sensor_msgs/CompressedImage`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    /// `jpeg` or `png`, possibly with the pixel format before it (`rgb8; jpeg compressed bgr8`).
    pub format: String,
    #[serde(with = "byte_seq")]
    pub data: Vec<u8>,
}
ros_type!(CompressedImage, "sensor_msgs", "CompressedImage");

/// `sensor_msgs/RegionOfInterest`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// `sensor_msgs/CameraInfo`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    /// Row-major 3×3 intrinsics: fx 0 cx / 0 fy cy / 0 0 1.
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}
ros_type!(CameraInfo, "sensor_msgs", "CameraInfo");

/// `geometry_msgs/Vector3`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/Point`.
pub type Point = Vector3;

/// `geometry_msgs/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Quaternion::from_yaw(0.0)
    }
}

impl Quaternion {
    /// A rotation by `yaw` about +z (REP 103: counter-clockwise from +x).
    pub fn from_yaw(yaw: f64) -> Quaternion {
        let (s, c) = (yaw / 2.0).sin_cos();
        Quaternion {
            x: 0.0,
            y: 0.0,
            z: s,
            w: c,
        }
    }

    /// The heading of the rotation: the yaw of the rotated +x axis projected on the floor.
    pub fn yaw(self) -> f64 {
        let Quaternion { x, y, z, w } = self;
        (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
    }
}

/// `geometry_msgs/Pose`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}

/// A 6×6 row-major covariance (`float64[36]`; nested arrays serialise as the same 36
/// doubles, and serde's arrays stop at 32 elements).
pub type Covariance = [[f64; 6]; 6];

/// `geometry_msgs/PoseWithCovariance`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    pub pose: Pose,
    pub covariance: Covariance,
}

/// `geometry_msgs/Twist`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}
ros_type!(Twist, "geometry_msgs", "Twist");

impl Twist {
    /// The planar twist of a differential-drive base: forward speed and yaw rate.
    pub fn planar(linear_mps: f64, angular_radps: f64) -> Twist {
        Twist {
            linear: Vector3 {
                x: linear_mps,
                ..Vector3::default()
            },
            angular: Vector3 {
                z: angular_radps,
                ..Vector3::default()
            },
        }
    }

    pub fn is_zero(&self) -> bool {
        *self == Twist::default()
    }
}

/// `geometry_msgs/TwistWithCovariance`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    pub twist: Twist,
    pub covariance: Covariance,
}

/// `geometry_msgs/PoseStamped`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}
ros_type!(PoseStamped, "geometry_msgs", "PoseStamped");

/// `geometry_msgs/Transform`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// `geometry_msgs/TransformStamped`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

/// `tf2_msgs/TFMessage`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TfMessage {
    pub transforms: Vec<TransformStamped>,
}
ros_type!(TfMessage, "tf2_msgs", "TFMessage");

/// `nav_msgs/Odometry`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    pub header: Header,
    pub child_frame_id: String,
    pub pose: PoseWithCovariance,
    pub twist: TwistWithCovariance,
}
ros_type!(Odometry, "nav_msgs", "Odometry");

/// `nav_msgs/MapMetaData`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MapMetaData {
    pub map_load_time: Time,
    pub resolution: f32,
    pub width: u32,
    pub height: u32,
    pub origin: Pose,
}

/// `nav_msgs/OccupancyGrid`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct OccupancyGrid {
    pub header: Header,
    pub info: MapMetaData,
    /// Row-major from the origin cell: 0–100 occupancy probability, -1 unknown.
    pub data: Vec<i8>,
}
ros_type!(OccupancyGrid, "nav_msgs", "OccupancyGrid");

/// `nav_msgs/Path`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Path {
    pub header: Header,
    pub poses: Vec<PoseStamped>,
}
ros_type!(Path, "nav_msgs", "Path");

/// `visualization_msgs/UVCoordinate`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct UvCoordinate {
    pub u: f32,
    pub v: f32,
}

/// `visualization_msgs/MeshFile`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MeshFile {
    pub filename: String,
    #[serde(with = "byte_seq")]
    pub data: Vec<u8>,
}

/// `visualization_msgs/Marker`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Marker {
    pub header: Header,
    pub ns: String,
    pub id: i32,
    pub r#type: i32,
    pub action: i32,
    pub pose: Pose,
    pub scale: Vector3,
    pub color: ColorRgba,
    pub lifetime: RosDuration,
    pub frame_locked: bool,
    pub points: Vec<Point>,
    pub colors: Vec<ColorRgba>,
    pub texture_resource: String,
    pub texture: CompressedImage,
    pub uv_coordinates: Vec<UvCoordinate>,
    pub text: String,
    pub mesh_resource: String,
    pub mesh_file: MeshFile,
    pub mesh_use_embedded_materials: bool,
}

impl Marker {
    pub const SPHERE: i32 = 2;
    pub const CYLINDER: i32 = 3;
    pub const TEXT_VIEW_FACING: i32 = 9;
    pub const ADD: i32 = 0;
    pub const DELETEALL: i32 = 3;
}

/// `visualization_msgs/MarkerArray`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MarkerArray {
    pub markers: Vec<Marker>,
}
ros_type!(MarkerArray, "visualization_msgs", "MarkerArray");

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    #[test]
    fn yaw_survives_a_quaternion() {
        for yaw in [-3.0, -1.0, 0.0, 0.5, std::f64::consts::FRAC_PI_2, 3.1] {
            assert!(
                (Quaternion::from_yaw(yaw).yaw() - yaw).abs() < 1e-12,
                "{yaw}"
            );
        }
    }

    fn cdr<T: serde::Serialize>(v: &T) -> Vec<u8> {
        ros2_client::dds::rustdds::cdr_encoding::to_vec::<T, byteorder::LittleEndian>(v).unwrap()
    }

    fn from_cdr<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> T {
        ros2_client::dds::rustdds::cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(bytes)
            .unwrap()
            .0
    }

    #[test]
    fn an_image_has_ros_wire_layout_and_round_trips() {
        let img = Image {
            header: Header {
                stamp: Time { sec: 1, nanosec: 2 },
                frame_id: "a".into(),
            },
            height: 1,
            width: 2,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 6,
            data: vec![9, 8, 7, 6, 5, 4],
        };
        let bytes = cdr(&img);
        let mut want = vec![1, 0, 0, 0, 2, 0, 0, 0];
        want.extend([2, 0, 0, 0, b'a', 0, 0, 0]); // string: length with its NUL, padding
        want.extend([1, 0, 0, 0, 2, 0, 0, 0]);
        want.extend([5, 0, 0, 0, b'r', b'g', b'b', b'8', 0]);
        want.extend([0, 0, 0]); // is_bigendian, padding to the step's 4 bytes
        want.extend([6, 0, 0, 0, 6, 0, 0, 0, 9, 8, 7, 6, 5, 4]);
        assert_eq!(bytes, want);
        let back: Image = from_cdr(&bytes);
        assert_eq!(back, img);
    }

    #[test]
    fn odometry_covariances_are_36_doubles() {
        let odom = Odometry {
            header: Header::default(),
            child_frame_id: String::new(),
            pose: PoseWithCovariance {
                pose: Pose::default(),
                covariance: [[0.5; 6]; 6],
            },
            twist: TwistWithCovariance {
                twist: Twist::default(),
                covariance: [[0.0; 6]; 6],
            },
        };
        let bytes = cdr(&odom);
        // Header 4+4+4+1 (+3 pad), child id 4+1 (+3 pad), pose 7 doubles, 36, twist 6, 36.
        assert_eq!(bytes.len(), 24 + 8 * (7 + 36 + 6 + 36));
        let back: Odometry = from_cdr(&bytes);
        assert_eq!(back, odom);
    }

    #[test]
    fn time_converts_both_ways() {
        let t = Time::from_seconds(12.25);
        assert_eq!(
            t,
            Time {
                sec: 12,
                nanosec: 250_000_000
            }
        );
        assert!((t.seconds() - 12.25).abs() < 1e-9);
    }
}
