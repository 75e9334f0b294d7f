//! Decoding and validation of uploaded observations. Everything is checked before the episode
//! is touched, so a rejected upload leaves no trace.
use crate::episode_config::{EpisodeConfig, ViewSpec};
use crate::error::ServiceError;
use lavira_proto::v1 as pb;

/// Depth values above this are taken as a unit mistake (millimetres sent as metres).
pub const MAX_PLAUSIBLE_DEPTH_M: f32 = 100.0;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// An RGB image kept in the encoding it arrived in (what goes to the model), plus its size.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub encoding: RgbEncoding,
    pub bytes: Vec<u8>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RgbEncoding {
    Jpeg,
    Png,
    Raw,
}

impl RgbImage {
    /// The pixels as packed rgb8.
    pub fn to_rgb8(&self) -> Result<Vec<u8>, String> {
        match self.encoding {
            RgbEncoding::Raw => Ok(self.bytes.clone()),
            RgbEncoding::Jpeg | RgbEncoding::Png => image::load_from_memory(&self.bytes)
                .map(|img| img.to_rgb8().into_raw())
                .map_err(|e| e.to_string()),
        }
    }
}

/// Depth in metres, row-major; 0 means no valid return.
#[derive(Debug, Clone, PartialEq)]
pub struct Depth {
    pub width: u32,
    pub height: u32,
    pub metres: Vec<f32>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ViewObservation {
    pub name: String,
    pub rgb: RgbImage,
    pub depth: Depth,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    pub pose: Pose,
    pub timestamp_s: f64,
    pub views: Vec<ViewObservation>,
    pub sequence: Option<u64>,
}

fn finite(field: &str, v: f64) -> Result<f64, ServiceError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(ServiceError::invalid(
            field,
            format!("must be finite, got {v}"),
        ))
    }
}

/// Validates a request against the episode's rig and decodes its images.
/// Takes the request by value: the image bytes move into the observation, uncopied.
pub fn decode(req: pb::ObserveRequest, cfg: &EpisodeConfig) -> Result<Observation, ServiceError> {
    let pose = req
        .pose
        .as_ref()
        .ok_or_else(|| ServiceError::invalid("pose", "is required"))?;
    let pose = Pose {
        x: finite("pose.x", pose.x)?,
        y: finite("pose.y", pose.y)?,
        yaw: finite("pose.yaw", pose.yaw)?,
    };
    if pose.x.abs() > 1e5 || pose.y.abs() > 1e5 {
        return Err(ServiceError::invalid(
            "pose",
            "position is more than 100 km from the origin",
        ));
    }
    let timestamp_s = finite("timestamp_s", req.timestamp_s)?;
    if req.views.is_empty() {
        return Err(ServiceError::invalid(
            "views",
            "at least one view is required",
        ));
    }
    let mut views: Vec<ViewObservation> = Vec::with_capacity(req.views.len());
    for (i, v) in req.views.into_iter().enumerate() {
        let spec = cfg.view(&v.name).ok_or_else(|| {
            ServiceError::invalid(
                format!("views[{i}].name"),
                format!(
                    "unknown view {:?}; the rig has {}",
                    v.name,
                    cfg.views
                        .iter()
                        .map(|v| v.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            )
        })?;
        if views.iter().any(|w| w.name == v.name) {
            return Err(ServiceError::invalid(
                format!("views[{i}].name"),
                format!("view {:?} given twice", v.name),
            ));
        }
        let rgb = v
            .rgb
            .ok_or_else(|| ServiceError::invalid(format!("views[{i}].rgb"), "is required"))?;
        let depth = v
            .depth
            .ok_or_else(|| ServiceError::invalid(format!("views[{i}].depth"), "is required"))?;
        if (rgb.width, rgb.height) != (depth.width, depth.height) {
            return Err(ServiceError::invalid(
                format!("views[{i}].depth"),
                format!(
                    "RGB is {}x{} but depth is {}x{}",
                    rgb.width, rgb.height, depth.width, depth.height
                ),
            ));
        }
        let rgb = decode_rgb(&format!("views[{i}].rgb"), rgb, spec)?;
        let depth = decode_depth(&format!("views[{i}].depth"), &depth, spec)?;
        views.push(ViewObservation {
            name: v.name,
            rgb,
            depth,
        });
    }
    Ok(Observation {
        pose,
        timestamp_s,
        views,
        sequence: req.sequence,
    })
}

fn check_declared(field: &str, img: &pb::Image, spec: &ViewSpec) -> Result<(), ServiceError> {
    if (img.width, img.height) != (spec.width, spec.height) {
        return Err(ServiceError::invalid(
            format!("{field}.width"),
            format!(
                "declared {}x{} but view {:?} is {}x{}",
                img.width, img.height, spec.name, spec.width, spec.height
            ),
        ));
    }
    Ok(())
}

fn check_decoded(field: &str, img: &pb::Image, w: u32, h: u32) -> Result<(), ServiceError> {
    if (w, h) != (img.width, img.height) {
        return Err(ServiceError::invalid(
            format!("{field}.data"),
            format!(
                "decodes to {w}x{h} but {}x{} was declared",
                img.width, img.height
            ),
        ));
    }
    Ok(())
}

fn expect_len(field: &str, img: &pb::Image, bytes_per_px: usize) -> Result<(), ServiceError> {
    let want = img.width as usize * img.height as usize * bytes_per_px;
    if img.data.len() != want {
        return Err(ServiceError::invalid(
            format!("{field}.data"),
            format!(
                "has {} bytes; {}x{} at {bytes_per_px} bytes per pixel needs {want}",
                img.data.len(),
                img.width,
                img.height
            ),
        ));
    }
    Ok(())
}

fn decode_rgb(field: &str, img: pb::Image, spec: &ViewSpec) -> Result<RgbImage, ServiceError> {
    check_declared(field, &img, spec)?;
    let encoding = match pb::ImageEncoding::try_from(img.encoding) {
        Ok(pb::ImageEncoding::Jpeg) => RgbEncoding::Jpeg,
        Ok(pb::ImageEncoding::Png) => RgbEncoding::Png,
        Ok(pb::ImageEncoding::Rgb8) => RgbEncoding::Raw,
        _ => {
            return Err(ServiceError::invalid(
                format!("{field}.encoding"),
                "RGB must be JPEG, PNG or RGB8",
            ));
        }
    };
    match encoding {
        RgbEncoding::Raw => expect_len(field, &img, 3)?,
        RgbEncoding::Jpeg | RgbEncoding::Png => {
            let format = if encoding == RgbEncoding::Jpeg {
                image::ImageFormat::Jpeg
            } else {
                image::ImageFormat::Png
            };
            // A full decode: a truncated file must be refused now, not at decision time.
            let decoded = image::load_from_memory_with_format(&img.data, format).map_err(|e| {
                ServiceError::invalid(format!("{field}.data"), format!("cannot decode image: {e}"))
            })?;
            check_decoded(field, &img, decoded.width(), decoded.height())?;
        }
    }
    Ok(RgbImage {
        width: img.width,
        height: img.height,
        encoding,
        bytes: img.data,
    })
}

fn decode_depth(field: &str, img: &pb::Image, spec: &ViewSpec) -> Result<Depth, ServiceError> {
    check_declared(field, img, spec)?;
    // Millimetre encodings cannot hold a negative, NaN or implausible (> 65.5 m) value, so
    // only float32 needs the per-pixel checks.
    let mm_to_m = |mm: u16| f32::from(mm) * 0.001;
    let metres: Vec<f32> = match pb::ImageEncoding::try_from(img.encoding) {
        Ok(pb::ImageEncoding::DepthF32) => {
            expect_len(field, img, 4)?;
            let mut out = Vec::with_capacity(img.data.len() / 4);
            for (i, c) in img.data.chunks_exact(4).enumerate() {
                let d = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                out.push(checked_depth(field, i, d)?);
            }
            out
        }
        Ok(pb::ImageEncoding::DepthU16) => {
            expect_len(field, img, 2)?;
            img.data
                .chunks_exact(2)
                .map(|c| mm_to_m(u16::from_le_bytes([c[0], c[1]])))
                .collect()
        }
        Ok(pb::ImageEncoding::Png) => {
            let decoded = image::load_from_memory_with_format(&img.data, image::ImageFormat::Png)
                .map_err(|e| {
                ServiceError::invalid(format!("{field}.data"), format!("cannot decode PNG: {e}"))
            })?;
            check_decoded(field, img, decoded.width(), decoded.height())?;
            match decoded {
                image::DynamicImage::ImageLuma16(buf) => {
                    buf.into_raw().into_iter().map(mm_to_m).collect()
                }
                other => {
                    return Err(ServiceError::invalid(
                        format!("{field}.data"),
                        format!(
                            "depth PNG must be 16-bit greyscale (millimetres), got {:?}",
                            other.color()
                        ),
                    ));
                }
            }
        }
        _ => {
            return Err(ServiceError::invalid(
                format!("{field}.encoding"),
                "depth must be DEPTH_F32, DEPTH_U16 or 16-bit PNG",
            ));
        }
    };
    Ok(Depth {
        width: img.width,
        height: img.height,
        metres,
    })
}

/// A float32 depth value as stored: metres, 0 for no return (+inf is a common "no
/// return" and is stored as 0 like the other invalid values); negative, NaN and
/// implausibly large values are refused with the pixel named.
#[inline(always)]
fn checked_depth(field: &str, i: usize, d: f32) -> Result<f32, ServiceError> {
    if (0.0..=MAX_PLAUSIBLE_DEPTH_M).contains(&d) {
        return Ok(d);
    }
    if d == f32::INFINITY {
        return Ok(0.0);
    }
    if d.is_nan() || d < 0.0 {
        return Err(ServiceError::invalid(
            format!("{field}.data"),
            format!("depth value {d} at pixel {i} is out of range (negative or NaN)"),
        ));
    }
    Err(ServiceError::invalid(
        format!("{field}.data"),
        format!(
            "depth value {d} m at pixel {i} is out of range (> {MAX_PLAUSIBLE_DEPTH_M} m; \
             millimetres must use DEPTH_U16)"
        ),
    ))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::config::EpisodeDefaults;

    fn cfg() -> EpisodeConfig {
        let mut req = pb::CreateEpisodeRequest {
            instruction: "go".into(),
            ..Default::default()
        };
        req.rig = Some(pb::CameraRig {
            views: vec![pb::CameraView {
                name: "front".into(),
                width: Some(4),
                height: Some(2),
                ..Default::default()
            }],
            can_rotate_in_place: None,
            look_around: None,
            directions: vec![],
            look_around_return: None,
        });
        crate::episode_config::resolve(req, &EpisodeDefaults::default())
            .unwrap()
            .1
    }

    fn raw_view(depth: &[f32]) -> pb::ViewImages {
        pb::ViewImages {
            name: "front".into(),
            rgb: Some(pb::Image {
                encoding: pb::ImageEncoding::Rgb8 as i32,
                width: 4,
                height: 2,
                data: vec![7; 24],
            }),
            depth: Some(pb::Image {
                encoding: pb::ImageEncoding::DepthF32 as i32,
                width: 4,
                height: 2,
                data: depth.iter().flat_map(|d| d.to_le_bytes()).collect(),
            }),
        }
    }

    fn request(view: pb::ViewImages) -> pb::ObserveRequest {
        pb::ObserveRequest {
            episode_id: "e".into(),
            pose: Some(pb::Pose {
                x: 1.0,
                y: 2.0,
                yaw: 0.5,
            }),
            timestamp_s: 1.0,
            views: vec![view],
            sequence: None,
        }
    }

    #[test]
    fn good_raw_observation_decodes() {
        let obs = decode(
            request(raw_view(&[
                1.0,
                2.0,
                0.0,
                f32::INFINITY,
                1.0,
                1.0,
                1.0,
                1.0,
            ])),
            &cfg(),
        )
        .unwrap();
        assert_eq!(obs.views[0].depth.metres[1], 2.0);
        assert_eq!(obs.views[0].depth.metres[3], 0.0);
    }

    #[test]
    fn bad_observations_name_the_field() {
        let c = cfg();
        let field = |r: pb::ObserveRequest| decode(r, &c).unwrap_err().field().unwrap().to_string();
        let mut r = request(raw_view(&[1.0; 8]));
        r.pose = Some(pb::Pose {
            x: f64::NAN,
            y: 0.0,
            yaw: 0.0,
        });
        assert_eq!(field(r), "pose.x");
        let mut v = raw_view(&[1.0; 8]);
        v.name = "left".into();
        assert_eq!(field(request(v)), "views[0].name");
        assert_eq!(field(request(raw_view(&[-1.0; 8]))), "views[0].depth.data");
        assert_eq!(
            field(request(raw_view(&[1500.0; 8]))),
            "views[0].depth.data"
        );
        let mut v = raw_view(&[1.0; 8]);
        v.rgb.as_mut().unwrap().encoding = pb::ImageEncoding::Jpeg as i32;
        assert_eq!(field(request(v)), "views[0].rgb.data");
        let mut v = raw_view(&[1.0; 8]);
        v.depth.as_mut().unwrap().width = 2;
        assert_eq!(field(request(v)), "views[0].depth");
        let mut v = raw_view(&[1.0; 8]);
        v.rgb.as_mut().unwrap().width = 8;
        v.depth.as_mut().unwrap().width = 8;
        assert_eq!(field(request(v)), "views[0].rgb.width");
    }
}
