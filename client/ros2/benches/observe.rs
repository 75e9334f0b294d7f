//! What the bridge adds per observation over a robot that calls the gRPC client itself:
//! from the CDR payloads of one set of messages as RustDDS hands them over (four 640×480
//! colour images, four depth images, odometry) to the `ObserveRequest` ready for the Drive
//! stream — deserialising, pairing by stamp and converting to the service's encodings.
//! `observe/encode` adds the protobuf encoding the gRPC client does in either case, for
//! scale.
//!
//! `cargo bench -p lavira-ros2 --bench observe`
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::time::Instant;

use criterion::{Criterion, criterion_group, criterion_main};
use lavira_ros2::Config;
use lavira_ros2::msgs;
use lavira_ros2::observation::{Colour, Sensors};
use prost::Message;

const W: u32 = 640;
const H: u32 = 480;
const VIEWS: [&str; 4] = ["front", "left", "right", "back"];

fn config() -> Config {
    let mut text = String::new();
    for v in VIEWS {
        text.push_str(&format!(
            "[[views]]\nname = \"{v}\"\ncolour_topic = \"/{v}/c\"\ndepth_topic = \"/{v}/d\"\nwidth = {W}\nheight = {H}\n"
        ));
    }
    Config::parse(&text, "bench").unwrap()
}

fn cdr<T: serde::Serialize>(v: &T) -> Vec<u8> {
    ros2_client::dds::rustdds::cdr_encoding::to_vec::<T, byteorder::LittleEndian>(v).unwrap()
}

fn from_cdr<T: serde::de::DeserializeOwned>(b: &[u8]) -> T {
    ros2_client::dds::rustdds::cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(b)
        .unwrap()
        .0
}

struct Payloads {
    colour: Vec<Vec<u8>>,
    depth: Vec<Vec<u8>>,
    odom: Vec<u8>,
}

fn payloads(encoding: &str, stamp: msgs::Time) -> Payloads {
    let header = msgs::Header {
        stamp,
        frame_id: "camera".into(),
    };
    let colour = VIEWS
        .iter()
        .map(|_| {
            cdr(&msgs::Image {
                header: header.clone(),
                height: H,
                width: W,
                encoding: encoding.into(),
                is_bigendian: 0,
                step: W * 3,
                data: (0..W * H * 3).map(|i| (i % 251) as u8).collect(),
            })
        })
        .collect();
    let depth = VIEWS
        .iter()
        .map(|_| {
            cdr(&msgs::Image {
                header: header.clone(),
                height: H,
                width: W,
                encoding: "16UC1".into(),
                is_bigendian: 0,
                step: W * 2,
                data: (0..W * H * 2).map(|i| (i % 253) as u8).collect(),
            })
        })
        .collect();
    let odom = cdr(&msgs::Odometry {
        header,
        child_frame_id: "base_link".into(),
        pose: msgs::PoseWithCovariance {
            pose: msgs::Pose::default(),
            covariance: [[0.0; 6]; 6],
        },
        twist: msgs::TwistWithCovariance {
            twist: msgs::Twist::default(),
            covariance: [[0.0; 6]; 6],
        },
    });
    Payloads {
        colour,
        depth,
        odom,
    }
}

/// The bridge's work for one observation: messages in, request out.
fn observe(
    cfg: &Config,
    sensors: &mut Sensors,
    p: &Payloads,
    seq: u64,
) -> lavira_proto::v1::ObserveRequest {
    let now = Instant::now();
    for (i, (c, d)) in p.colour.iter().zip(&p.depth).enumerate() {
        let c: msgs::Image = from_cdr(c);
        let d: msgs::Image = from_cdr(d);
        let v = &mut sensors.views[i];
        v.colour.push(c.header.stamp.seconds(), now, Colour::Raw(c));
        v.depth.push(d.header.stamp.seconds(), now, d);
    }
    let o: msgs::Odometry = from_cdr(&p.odom);
    sensors.pose.push(
        o.header.stamp.seconds(),
        now,
        lavira_ros2::convert::planar_pose(&o.pose.pose),
    );
    sensors
        .pair(cfg, None, now)
        .unwrap()
        .request("0123456789abcdef0123456789abcdef", seq)
}

fn bench(c: &mut Criterion) {
    let cfg = config();
    let mut g = c.benchmark_group("observe");
    g.sample_size(30);
    for encoding in ["rgb8", "bgr8"] {
        let p = payloads(
            encoding,
            msgs::Time {
                sec: 10,
                nanosec: 0,
            },
        );
        let mut sensors = Sensors::new(&cfg);
        let req = observe(&cfg, &mut sensors, &p, 0);
        assert_eq!(req.views.len(), 4);
        g.bench_function(format!("bridge_{encoding}_640x480x4"), |b| {
            b.iter(|| observe(&cfg, &mut sensors, &p, 1))
        });
    }
    let p = payloads(
        "rgb8",
        msgs::Time {
            sec: 10,
            nanosec: 0,
        },
    );
    let mut sensors = Sensors::new(&cfg);
    g.bench_function("encode_640x480x4", |b| {
        b.iter(|| observe(&cfg, &mut sensors, &p, 1).encode_to_vec())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
