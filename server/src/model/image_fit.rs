//! Fitting an image to a profile's size policy before it is sent.
//!
//! The layer hashes and sends image bytes as given; stage code that may receive large
//! frames calls [`fit_image`] first, so the cache key covers the bytes actually sent.
//! Images already within the policy are returned untouched (no re-encoding).

use std::io::Cursor;

use image::ImageFormat;
use image::imageops::FilterType;

use super::error::ModelError;
use super::profile::ImagePolicy;
use super::request::ImagePart;

/// The size an image of `width × height` is scaled down to (aspect kept) so that its
/// longest side is at most `max_side` and its area at most `max_pixels`.
pub fn fitted_size(width: u32, height: u32, policy: &ImagePolicy) -> (u32, u32) {
    let (w, h) = (f64::from(width.max(1)), f64::from(height.max(1)));
    let mut scale: f64 = 1.0;
    if let Some(side) = policy.max_side.filter(|s| *s > 0) {
        scale = scale.min(f64::from(side) / w.max(h));
    }
    if let Some(px) = policy.max_pixels.filter(|p| *p > 0) {
        scale = scale.min((px as f64 / (w * h)).sqrt());
    }
    if scale >= 1.0 {
        return (width, height);
    }
    let fit = |v: f64| ((v * scale).floor() as u32).max(1);
    (fit(w), fit(h))
}

/// Returns `img` scaled down to the policy (re-encoded as JPEG, or PNG when it was
/// PNG), or unchanged when it already fits.
pub fn fit_image(img: &ImagePart, policy: &ImagePolicy) -> Result<ImagePart, ModelError> {
    let (w, h) = fitted_size(img.width, img.height, policy);
    if (w, h) == (img.width, img.height) {
        return Ok(img.clone());
    }
    let bad = |why: String| ModelError::InvalidRequest {
        field: "image".to_owned(),
        reason: why,
    };
    let decoded =
        image::load_from_memory(&img.bytes).map_err(|e| bad(format!("cannot decode: {e}")))?;
    if (decoded.width(), decoded.height()) != (img.width, img.height) {
        return Err(bad(format!(
            "declared {}x{} but the image is {}x{}",
            img.width,
            img.height,
            decoded.width(),
            decoded.height()
        )));
    }
    let resized = decoded.resize_exact(w, h, FilterType::Triangle);
    let png = img.mime == "image/png";
    let mut out = Cursor::new(Vec::new());
    let encoded = if png {
        resized.write_to(&mut out, ImageFormat::Png)
    } else {
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
            .encode_image(&resized.to_rgb8())
    };
    encoded.map_err(|e| bad(format!("cannot re-encode: {e}")))?;
    Ok(ImagePart {
        bytes: out.into_inner().into(),
        mime: if png { "image/png" } else { "image/jpeg" }.to_owned(),
        width: w,
        height: h,
        detail: img.detail,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use image::{Rgb, RgbImage};

    fn jpeg(w: u32, h: u32) -> ImagePart {
        let img = RgbImage::from_fn(w, h, |x, y| Rgb([(x % 256) as u8, (y % 256) as u8, 128]));
        let mut out = Cursor::new(Vec::new());
        image::DynamicImage::ImageRgb8(img)
            .write_to(&mut out, ImageFormat::Jpeg)
            .unwrap();
        ImagePart {
            bytes: out.into_inner().into(),
            mime: "image/jpeg".into(),
            width: w,
            height: h,
            detail: None,
        }
    }

    #[test]
    fn sizes() {
        let p = ImagePolicy {
            max_side: Some(512),
            ..Default::default()
        };
        assert_eq!(fitted_size(640, 480, &p), (512, 384));
        assert_eq!(fitted_size(320, 240, &p), (320, 240));
        let p = ImagePolicy {
            max_pixels: Some(640 * 480 / 4),
            ..Default::default()
        };
        assert_eq!(fitted_size(640, 480, &p), (320, 240));
    }

    #[test]
    fn fits_and_leaves_small_images_alone() {
        let img = jpeg(640, 480);
        let p = ImagePolicy {
            max_side: Some(320),
            ..Default::default()
        };
        let out = fit_image(&img, &p).unwrap();
        assert_eq!((out.width, out.height), (320, 240));
        let decoded = image::load_from_memory(&out.bytes).unwrap();
        assert_eq!((decoded.width(), decoded.height()), (320, 240));
        let same = fit_image(&img, &ImagePolicy::default()).unwrap();
        assert_eq!(same.bytes, img.bytes);
    }

    #[test]
    fn wrong_declared_size_is_an_error() {
        let mut img = jpeg(64, 48);
        img.width = 640;
        img.height = 480;
        let p = ImagePolicy {
            max_side: Some(100),
            ..Default::default()
        };
        assert!(
            fit_image(&img, &p)
                .unwrap_err()
                .to_string()
                .contains("declared 640x480")
        );
    }
}
