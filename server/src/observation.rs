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
    // One entry per rig view at most, so nothing below walks an unbounded list.
    crate::field_limits::check_count("views", req.views.len(), cfg.views.len())?;
    let mut views: Vec<ViewObservation> = Vec::with_capacity(req.views.len());
    for (i, v) in req.views.into_iter().enumerate() {
        let spec = cfg.view(&v.name).ok_or_else(|| {
            ServiceError::invalid(
                format!("views[{i}].name"),
                format!(
                    "unknown view {:?}; the rig has {}",
                    crate::field_limits::echo(&v.name),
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

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Container {
    Jpeg,
    Png,
}

/// The bytes a decoder may allocate for a `w`×`h` image: 16-bit RGBA (the widest layout a
/// PNG decodes to) plus a margin for the decoder's own buffers.
fn decoder_alloc_cap(w: u32, h: u32) -> u64 {
    u64::from(w) * u64::from(h) * 8 + (1 << 20)
}

/// Decodes a JPEG or PNG whose declared size already matched the view. The size in the
/// file's header is compared with the view before a pixel is decoded, and the decoder's
/// memory is capped at what an image of the view's size needs: a small file declaring a huge
/// image (a decompression bomb) is refused after reading a few header bytes. Truncated files
/// and bytes after the end of the image are refused too: decoders fill missing rows in grey
/// rather than fail, which would hand the model a half-blank picture.
fn decode_bounded(
    field: &str,
    img: &pb::Image,
    container: Container,
    spec: &ViewSpec,
) -> Result<image::DynamicImage, ServiceError> {
    use image::ImageDecoder;
    let data_field = format!("{field}.data");
    let bad = |message: String| ServiceError::invalid(data_field.clone(), message);
    let (format, name) = match container {
        Container::Jpeg => (image::ImageFormat::Jpeg, "JPEG"),
        Container::Png => (image::ImageFormat::Png, "PNG"),
    };
    // Reading the decoder's header allocates nothing in proportion to the image.
    let mut decoder = image::ImageReader::with_format(std::io::Cursor::new(&img.data), format)
        .into_decoder()
        .map_err(|e| bad(format!("cannot read the {name} header: {e}")))?;
    let (w, h) = decoder.dimensions();
    if (w, h) != (img.width, img.height) {
        return Err(bad(format!(
            "the {name} header says {w}x{h} but {}x{} was declared",
            img.width, img.height
        )));
    }
    // Only after the size check: the JPEG walk visits every block of the declared size.
    check_complete(&img.data, container).map_err(|m| bad(format!("{name} {m}")))?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(spec.width);
    limits.max_image_height = Some(spec.height);
    limits.max_alloc = Some(decoder_alloc_cap(spec.width, spec.height));
    decoder
        .set_limits(limits)
        .map_err(|e| bad(format!("{name} exceeds the decoder's limits: {e}")))?;
    #[cfg(test)]
    decode_counter::bump();
    image::DynamicImage::from_decoder(decoder)
        .map_err(|e| bad(format!("cannot decode {name}: {e}")))
}

/// Whether `data` holds the whole image: a JPEG every block of its frame coded before its
/// end-of-image marker, and nothing after it (`whole_image`); a PNG ending with its `IEND`
/// chunk (image data that ends early is the PNG decoder's own error).
fn check_complete(data: &[u8], container: Container) -> Result<(), String> {
    const PNG_IEND: [u8; 12] = [0, 0, 0, 0, b'I', b'E', b'N', b'D', 0xAE, 0x42, 0x60, 0x82];
    match container {
        Container::Jpeg => crate::whole_image::check_jpeg(data),
        Container::Png if data.ends_with(&PNG_IEND) => Ok(()),
        Container::Png => Err("is truncated or has bytes after its end".into()),
    }
}

/// Counts full decodes on this thread, so tests can tell a header refusal from a decode.
#[cfg(test)]
pub(crate) mod decode_counter {
    use std::cell::Cell;
    thread_local!(static DECODES: Cell<u64> = const { Cell::new(0) });
    pub fn bump() {
        DECODES.with(|c| c.set(c.get() + 1));
    }
    pub fn get() -> u64 {
        DECODES.with(Cell::get)
    }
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
                Container::Jpeg
            } else {
                Container::Png
            };
            // A full decode: a truncated file must be refused now, not at decision time.
            decode_bounded(field, &img, format, spec)?;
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
            let decoded = decode_bounded(field, img, Container::Png, spec)?;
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
        cfg_sized(4, 2)
    }

    fn cfg_sized(width: u32, height: u32) -> EpisodeConfig {
        let mut req = pb::CreateEpisodeRequest {
            instruction: "go".into(),
            ..Default::default()
        };
        req.rig = Some(pb::CameraRig {
            views: vec![pb::CameraView {
                name: "front".into(),
                width: Some(width),
                height: Some(height),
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

    /// A PNG chunk: length, type, data, CRC over type and data.
    fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        let mut crc = flate2::Crc::new();
        crc.update(kind);
        crc.update(data);
        out.extend_from_slice(&crc.sum().to_be_bytes());
    }

    /// A well-formed all-zero PNG of `w`×`h` (`colour` 2 = RGB8, 0 = grey), built row by row
    /// so the test itself never holds the decoded image.
    fn zero_png(w: u32, h: u32, colour: u8, depth_bits: u8) -> Vec<u8> {
        use std::io::Write;
        let channels = if colour == 2 { 3 } else { 1 };
        let row = vec![0u8; 1 + w as usize * channels * usize::from(depth_bits / 8)];
        let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::best());
        for _ in 0..h {
            z.write_all(&row).unwrap();
        }
        let idat = z.finish().unwrap();
        let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
        let mut ihdr = Vec::new();
        ihdr.extend_from_slice(&w.to_be_bytes());
        ihdr.extend_from_slice(&h.to_be_bytes());
        ihdr.extend_from_slice(&[depth_bits, colour, 0, 0, 0]);
        chunk(&mut out, b"IHDR", &ihdr);
        chunk(&mut out, b"IDAT", &idat);
        chunk(&mut out, b"IEND", &[]);
        out
    }

    fn encoded_view(rgb: pb::Image, depth: pb::Image) -> pb::ViewImages {
        pb::ViewImages {
            name: "front".into(),
            rgb: Some(rgb),
            depth: Some(depth),
        }
    }

    fn image(encoding: pb::ImageEncoding, w: u32, h: u32, data: Vec<u8>) -> pb::Image {
        pb::Image {
            encoding: encoding as i32,
            width: w,
            height: h,
            data,
        }
    }

    fn depth_u16(w: u32, h: u32) -> pb::Image {
        image(
            pb::ImageEncoding::DepthU16,
            w,
            h,
            vec![0x10; (w * h * 2) as usize],
        )
    }

    /// A noisy JPEG (so it is not all header) of the rig's 128×96.
    fn jpeg(w: u32, h: u32) -> Vec<u8> {
        let px: Vec<u8> = (0..w * h * 3)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
            .collect();
        let img = image::RgbImage::from_raw(w, h, px).unwrap();
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
        out.into_inner()
    }

    #[test]
    fn a_png_declaring_a_huge_image_is_refused_from_its_header() {
        let c = cfg_sized(128, 96);
        let bomb = zero_png(12_000, 12_000, 2, 8);
        assert!(bomb.len() < 1 << 20, "a small file: {} bytes", bomb.len());
        let before = decode_counter::get();
        let started = std::time::Instant::now();
        let view = encoded_view(
            image(pb::ImageEncoding::Png, 128, 96, bomb),
            depth_u16(128, 96),
        );
        let err = decode(request(view), &c).unwrap_err();
        let elapsed = started.elapsed();
        assert_eq!(err.code(), "INVALID_ARGUMENT");
        assert!(err.field().unwrap().starts_with("views[0].rgb"), "{err}");
        assert!(err.to_string().contains("12000x12000"), "{err}");
        assert_eq!(decode_counter::get(), before, "no pixel was decoded");
        eprintln!("12000x12000 PNG refused in {elapsed:?}");
    }

    #[test]
    fn a_depth_png_gets_the_same_header_checks() {
        let c = cfg_sized(128, 96);
        let before = decode_counter::get();
        let rgb = image(pb::ImageEncoding::Rgb8, 128, 96, vec![1; 128 * 96 * 3]);
        let bomb = image(
            pb::ImageEncoding::Png,
            128,
            96,
            zero_png(8_000, 8_000, 0, 16),
        );
        let err = decode(request(encoded_view(rgb.clone(), bomb)), &c).unwrap_err();
        assert_eq!(err.field(), Some("views[0].depth.data"), "{err}");
        assert_eq!(decode_counter::get(), before);
        // A well-formed 16-bit PNG of the right size decodes.
        let good = image(pb::ImageEncoding::Png, 128, 96, zero_png(128, 96, 0, 16));
        let obs = decode(request(encoded_view(rgb.clone(), good)), &c).unwrap();
        assert_eq!(obs.views[0].depth.metres.len(), 128 * 96);
        let mut cut = zero_png(128, 96, 0, 16);
        cut.truncate(cut.len() - 12);
        let err = decode(
            request(encoded_view(
                rgb,
                image(pb::ImageEncoding::Png, 128, 96, cut),
            )),
            &c,
        )
        .unwrap_err();
        assert_eq!(err.field(), Some("views[0].depth.data"), "{err}");
    }

    #[test]
    fn truncated_or_padded_images_are_refused() {
        let c = cfg_sized(128, 96);
        let full = jpeg(128, 96);
        let good = encoded_view(
            image(pb::ImageEncoding::Jpeg, 128, 96, full.clone()),
            depth_u16(128, 96),
        );
        decode(request(good), &c).unwrap();
        // Cut, and cut with the end-of-image marker appended (which decoders take as the
        // end and paint the rest grey).
        for percent in (50..=95).step_by(5) {
            for tail in [&[][..], &[0xFF, 0xD9]] {
                let mut cut = full[..full.len() * percent / 100].to_vec();
                cut.extend_from_slice(tail);
                let view = encoded_view(
                    image(pb::ImageEncoding::Jpeg, 128, 96, cut),
                    depth_u16(128, 96),
                );
                let err = decode(request(view), &c).unwrap_err();
                assert_eq!(err.field(), Some("views[0].rgb.data"), "{percent} %: {err}");
                assert!(err.to_string().contains("JPEG"), "{err}");
            }
        }
        let mut padded = full.clone();
        padded.extend_from_slice(b"trailing");
        let png = zero_png(128, 96, 2, 8);
        let mut png_padded = png.clone();
        png_padded.push(0);
        // A PNG whose image data ends early, with its IEND chunk appended.
        let mut png_cut = png[..png.len() / 2].to_vec();
        png_cut.extend_from_slice(&png[png.len() - 12..]);
        for (encoding, data) in [
            (pb::ImageEncoding::Jpeg, padded),
            (pb::ImageEncoding::Png, png[..png.len() / 2].to_vec()),
            (pb::ImageEncoding::Png, png_cut),
            (pb::ImageEncoding::Png, png_padded),
        ] {
            let view = encoded_view(image(encoding, 128, 96, data), depth_u16(128, 96));
            let err = decode(request(view), &c).unwrap_err();
            assert_eq!(err.field(), Some("views[0].rgb.data"), "{err}");
        }
        let view = encoded_view(
            image(pb::ImageEncoding::Png, 128, 96, png),
            depth_u16(128, 96),
        );
        decode(request(view), &c).unwrap();
    }
}
