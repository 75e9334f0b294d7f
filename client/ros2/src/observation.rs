//! The sensor side of the bridge: the last messages of every configured stream, and the
//! observation put together from them — one colour and one depth image per view and the
//! pose, paired by stamp (`pairing`), converted to the service's encodings (`convert`).
//! Subscriptions write here as messages arrive; the driver reads an observation at its rate.

use std::time::{Duration, Instant};

use lavira_proto::v1 as pb;

use crate::config::Config;
use crate::convert::{self, ImageError};
use crate::msgs;
use crate::pairing::{self, Missing, Stream};

/// A colour message as it came: raw or compressed.
#[derive(Debug, Clone)]
pub enum Colour {
    Raw(msgs::Image),
    Compressed(msgs::CompressedImage),
}

pub struct ViewStreams {
    pub name: String,
    pub colour: Stream<Colour>,
    pub depth: Stream<msgs::Image>,
    pub info: Option<msgs::CameraInfo>,
    pub needs_info: bool,
}

/// Everything received, per stream.
pub struct Sensors {
    pub views: Vec<ViewStreams>,
    pub pose: Stream<pb::Pose>,
    tolerance_s: f64,
    stale_after: Duration,
}

/// Why an observation could not be sent now.
#[derive(Debug, Clone, PartialEq)]
pub enum NotReady {
    /// Nothing newer than what was sent (the reference stream has no new frame).
    NoNewFrame,
    /// A stream is missing or stale: the robot is held.
    Missing(Missing),
    /// A message could not be converted: nothing is sent.
    BadInput(ImageError),
}

impl std::fmt::Display for NotReady {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            NotReady::NoNewFrame => write!(f, "no new frame"),
            NotReady::Missing(m) => m.fmt(f),
            NotReady::BadInput(e) => e.fmt(f),
        }
    }
}

/// A paired observation: the stamp of its reference frame and the request without an
/// episode or sequence.
#[derive(Debug, Clone)]
pub struct Paired {
    pub stamp: f64,
    pub pose: pb::Pose,
    pub views: Vec<pb::ViewImages>,
}

impl Sensors {
    pub fn new(cfg: &Config) -> Sensors {
        let views = cfg
            .views
            .iter()
            .map(|v| ViewStreams {
                name: v.name.clone(),
                colour: Stream::new(format!("view {} colour ({})", v.name, v.colour_topic)),
                depth: Stream::new(format!("view {} depth ({})", v.name, v.depth_topic)),
                info: None,
                needs_info: v.camera_info_topic.is_some(),
            })
            .collect();
        Sensors {
            views,
            pose: Stream::new(format!("pose ({})", cfg.pose.topic)),
            tolerance_s: cfg.pairing.tolerance_s,
            stale_after: Duration::try_from_secs_f64(cfg.pairing.stale_after_s)
                .unwrap_or(Duration::from_secs(1)),
        }
    }

    /// The views still waiting for their first camera info, by name.
    pub fn missing_camera_info(&self) -> Vec<String> {
        self.views
            .iter()
            .filter(|v| v.needs_info && v.info.is_none())
            .map(|v| v.name.clone())
            .collect()
    }

    /// The rig of the episode: every view with its camera info's intrinsics.
    pub fn rig(&self, cfg: &Config) -> pb::CameraRig {
        pb::CameraRig {
            views: cfg
                .views
                .iter()
                .zip(&self.views)
                .map(|(vc, vs)| convert::camera_view(vc, vs.info.as_ref()))
                .collect(),
            ..Default::default()
        }
    }

    /// The newest complete observation whose reference frame is newer than `after`. A set
    /// whose other messages have not all arrived yet is waited for (`NoNewFrame`) until its
    /// reference frame is `stale_after` old; then the stream that never paired is named.
    pub fn pair(&self, cfg: &Config, after: Option<f64>, now: Instant) -> Result<Paired, NotReady> {
        let (tol, stale) = (self.tolerance_s, self.stale_after);
        let Some(first) = self.views.first() else {
            return Err(NotReady::NoNewFrame);
        };
        // Every stream must be fresh, whether or not the reference is new: a dropped topic
        // is reported even while the other cameras keep streaming.
        for v in &self.views {
            pairing::check(&v.colour, None, tol, stale, now).map_err(NotReady::Missing)?;
            pairing::check(&v.depth, None, tol, stale, now).map_err(NotReady::Missing)?;
        }
        pairing::check(&self.pose, None, tol, stale, now).map_err(NotReady::Missing)?;
        let mut unpaired = None;
        for reference in first.colour.newest_first() {
            if after.is_some_and(|a| reference.stamp <= a) {
                break;
            }
            match self.pair_at(cfg, reference.stamp, now) {
                Ok(p) => return Ok(p),
                Err(NotReady::Missing(m)) => {
                    if unpaired.is_none()
                        && now.saturating_duration_since(reference.received) > stale
                    {
                        unpaired = Some(m);
                    }
                }
                Err(e) => return Err(e),
            }
        }
        Err(unpaired.map_or(NotReady::NoNewFrame, NotReady::Missing))
    }

    fn pair_at(&self, cfg: &Config, reference: f64, now: Instant) -> Result<Paired, NotReady> {
        let (tol, stale) = (self.tolerance_s, self.stale_after);
        let pose = pairing::check(&self.pose, Some(reference), tol, stale, now)
            .map_err(NotReady::Missing)?
            .value;
        let mut pairs = Vec::with_capacity(self.views.len());
        for vs in &self.views {
            let colour = pairing::check(&vs.colour, Some(reference), tol, stale, now)
                .map_err(NotReady::Missing)?;
            let depth = pairing::check(&vs.depth, Some(reference), tol, stale, now)
                .map_err(NotReady::Missing)?;
            pairs.push((colour, depth));
        }
        let mut views = Vec::with_capacity(self.views.len());
        for ((vs, vc), (colour, depth)) in self.views.iter().zip(&cfg.views).zip(pairs) {
            let rgb = match &colour.value {
                Colour::Raw(img) => convert::colour_image(&vs.name, img),
                Colour::Compressed(img) => convert::compressed_image(
                    &vs.name,
                    img,
                    convert::view_size(vc, vs.info.as_ref()),
                ),
            }
            .map_err(NotReady::BadInput)?;
            let depth = convert::depth_image(&vs.name, &depth.value).map_err(NotReady::BadInput)?;
            views.push(pb::ViewImages {
                name: vs.name.clone(),
                rgb: Some(rgb),
                depth: Some(depth),
            });
        }
        Ok(Paired {
            stamp: reference,
            pose,
            views,
        })
    }

    /// The stamp of the newest reference frame (frames up to it belong to the past).
    pub fn newest_reference(&self) -> Option<f64> {
        self.views
            .first()
            .and_then(|v| v.colour.newest())
            .map(|s| s.stamp)
    }
}

impl Paired {
    pub fn request(self, episode_id: &str, sequence: u64) -> pb::ObserveRequest {
        pb::ObserveRequest {
            episode_id: episode_id.to_string(),
            pose: Some(self.pose),
            timestamp_s: self.stamp,
            views: self.views,
            sequence: Some(sequence),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    fn cfg() -> Config {
        Config::parse(
            r#"
[[views]]
name = "front"
colour_topic = "/f/c"
depth_topic = "/f/d"
width = 4
height = 2
[[views]]
name = "back"
colour_topic = "/b/c"
depth_topic = "/b/d"
width = 4
height = 2
"#,
            "test",
        )
        .unwrap()
    }

    fn colour(encoding: &str) -> Colour {
        Colour::Raw(msgs::Image {
            width: 4,
            height: 2,
            encoding: encoding.into(),
            step: 12,
            data: vec![7; 24],
            ..Default::default()
        })
    }

    fn depth() -> msgs::Image {
        msgs::Image {
            width: 4,
            height: 2,
            encoding: "16UC1".into(),
            step: 8,
            data: vec![1; 16],
            ..Default::default()
        }
    }

    fn feed(s: &mut Sensors, stamp: f64, now: Instant, skip_back_depth: bool) {
        for (i, v) in s.views.iter_mut().enumerate() {
            v.colour.push(stamp, now, colour("rgb8"));
            if !(skip_back_depth && i == 1) {
                v.depth.push(stamp + 0.01, now, depth());
            }
        }
        s.pose.push(
            stamp - 0.02,
            now,
            pb::Pose {
                x: stamp,
                y: 0.0,
                yaw: 0.0,
            },
        );
    }

    #[test]
    fn a_complete_set_pairs_once() {
        let cfg = cfg();
        let mut s = Sensors::new(&cfg);
        let now = Instant::now();
        feed(&mut s, 1.0, now, false);
        let p = s.pair(&cfg, None, now).unwrap();
        assert_eq!(p.stamp, 1.0);
        assert_eq!(p.views.len(), 2);
        assert_eq!(p.views[1].name, "back");
        assert_eq!(p.pose.x, 1.0);
        let req = p.request("ep", 7);
        assert_eq!(req.sequence, Some(7));
        assert_eq!(req.timestamp_s, 1.0);
        assert_eq!(
            s.pair(&cfg, Some(1.0), now).unwrap_err(),
            NotReady::NoNewFrame
        );
    }

    #[test]
    fn a_set_still_arriving_is_waited_for_then_named() {
        let cfg = cfg();
        let mut s = Sensors::new(&cfg);
        let t0 = Instant::now();
        feed(&mut s, 1.0, t0, false);
        // The next reference frame is in, its odometry not yet: the older set pairs... but
        // it was sent, so there is nothing new to send.
        s.views[0].colour.push(1.2, t0, colour("rgb8"));
        assert_eq!(
            s.pair(&cfg, Some(1.0), t0).unwrap_err(),
            NotReady::NoNewFrame
        );
        // Half a second on, the rest of the set still missing but everything fresh: waiting.
        let t1 = t0 + Duration::from_millis(500);
        for v in &mut s.views {
            v.colour.push(1.4, t1, colour("rgb8"));
            v.depth.push(1.4, t1, depth());
        }
        s.pose.push(1.0, t1, pb::Pose::default());
        assert_eq!(
            s.pair(&cfg, Some(1.0), t1).unwrap_err(),
            NotReady::NoNewFrame
        );
        // A frame that never pairs in `stale_after` is reported, naming the stream.
        let t2 = t0 + Duration::from_millis(1300);
        s.pose.push(1.0, t2, pb::Pose::default());
        let e = s.pair(&cfg, Some(1.0), t2).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("pose (/odom): no message within the pairing"),
            "{e}"
        );
    }

    #[test]
    fn a_silent_depth_topic_is_named() {
        let cfg = cfg();
        let mut s = Sensors::new(&cfg);
        let t0 = Instant::now();
        feed(&mut s, 1.0, t0, false);
        let later = t0 + Duration::from_secs(2);
        feed(&mut s, 3.0, later, true);
        let e = s.pair(&cfg, Some(1.0), later).unwrap_err();
        assert_eq!(
            e.to_string(),
            "view back depth (/b/d): stale, last message 2.0 s ago"
        );
    }

    #[test]
    fn a_wrong_encoding_sends_nothing() {
        let cfg = cfg();
        let mut s = Sensors::new(&cfg);
        let now = Instant::now();
        feed(&mut s, 1.0, now, false);
        s.views[0].colour.push(2.0, now, colour("yuv422"));
        for v in &mut s.views[1..] {
            v.colour.push(2.0, now, colour("rgb8"));
        }
        for v in &mut s.views {
            v.depth.push(2.0, now, depth());
        }
        s.pose.push(2.0, now, pb::Pose::default());
        let NotReady::BadInput(e) = s.pair(&cfg, Some(1.0), now).unwrap_err() else {
            panic!("not bad input")
        };
        assert_eq!(e.view, "front");
        assert!(e.to_string().contains("\"yuv422\""), "{e}");
    }
}
