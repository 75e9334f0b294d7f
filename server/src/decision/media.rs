//! Images for the models: shrinking, JPEG encoding, the history thumbnails.
use super::DecisionError;
use crate::observation::{RgbEncoding, RgbImage};
use std::borrow::Cow;

/// Side of the history thumbnails sent to the planner.
pub(super) const THUMB_W: u32 = 160;
pub(super) const THUMB_H: u32 = 120;

/// An image ready for a model: JPEG bytes and size.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelImage {
    pub jpeg: bytes::Bytes,
    pub width: u32,
    pub height: u32,
}

/// The pixels as packed rgb8: borrowed when they arrived raw, decoded otherwise.
fn rgb8(rgb: &RgbImage) -> Result<Cow<'_, [u8]>, String> {
    match rgb.encoding {
        RgbEncoding::Raw => Ok(Cow::Borrowed(&rgb.bytes)),
        _ => rgb.to_rgb8().map(Cow::Owned),
    }
}

/// JPEG for the model, resized so its longest side is at most `max_side`.
pub fn model_image(rgb: &RgbImage, max_side: Option<u32>) -> Result<ModelImage, String> {
    let fits = max_side.is_none_or(|m| rgb.width.max(rgb.height) <= m);
    if rgb.encoding == RgbEncoding::Jpeg && fits {
        return Ok(ModelImage {
            jpeg: bytes::Bytes::from(rgb.bytes.clone()),
            width: rgb.width,
            height: rgb.height,
        });
    }
    let pixels = rgb8(rgb)?;
    match max_side {
        Some(m) if rgb.width.max(rgb.height) > m => {
            let scale = f64::from(m) / f64::from(rgb.width.max(rgb.height));
            let w = ((f64::from(rgb.width) * scale).round() as u32).max(1);
            let h = ((f64::from(rgb.height) * scale).round() as u32).max(1);
            let small = shrink(&pixels, rgb.width, rgb.height, w, h)?;
            encode_jpeg(&small, w, h)
        }
        _ => encode_jpeg(&pixels, rgb.width, rgb.height),
    }
}

/// An image as a model stage was sent it, kept with the decision when the episode's
/// `keep_decision_images` is on (the viewer's "what the model saw").
#[derive(Debug, Clone, PartialEq)]
pub struct SentView {
    /// The planner's direction (`front`, …) or `grounding`.
    pub name: String,
    pub stage: crate::model::Stage,
    pub image: ModelImage,
}

/// Resizes packed rgb8 to `w`×`h`: an exact box average when the sides divide evenly (the
/// thumbnails: a few additions per pixel), a triangle filter otherwise.
fn shrink(pixels: &[u8], width: u32, height: u32, w: u32, h: u32) -> Result<Vec<u8>, String> {
    let too_short = || "RGB buffer does not match its size".to_string();
    if pixels.len() < width as usize * height as usize * 3 {
        return Err(too_short());
    }
    if w > 0 && h > 0 && width.is_multiple_of(w) && height.is_multiple_of(h) {
        let (fx, fy) = ((width / w) as usize, (height / h) as usize);
        let (width, w) = (width as usize, w as usize);
        let mut sums = vec![0u32; w * 3];
        let mut out = Vec::with_capacity(w * h as usize * 3);
        for row in pixels
            .chunks_exact(width * 3)
            .collect::<Vec<_>>()
            .chunks_exact(fy)
        {
            sums.iter_mut().for_each(|s| *s = 0);
            for line in row {
                for (sum, block) in sums.chunks_exact_mut(3).zip(line.chunks_exact(fx * 3)) {
                    for px in block.chunks_exact(3) {
                        if let ([sr, sg, sb], [r, g, b]) = (&mut *sum, px) {
                            *sr += u32::from(*r);
                            *sg += u32::from(*g);
                            *sb += u32::from(*b);
                        }
                    }
                }
            }
            let n = (fx * fy) as u32;
            out.extend(sums.iter().map(|s| ((s + n / 2) / n) as u8));
        }
        return Ok(out);
    }
    let img = image::ImageBuffer::<image::Rgb<u8>, &[u8]>::from_raw(width, height, pixels)
        .ok_or_else(too_short)?;
    Ok(image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle).into_raw())
}

/// JPEG at quality 85. `jpeg-encoder` (with its AVX2 path) is several times faster than
/// `image`'s encoder, which dominated the server time of a decision.
fn encode_jpeg(pixels: &[u8], w: u32, h: u32) -> Result<ModelImage, String> {
    let (w16, h16) = (
        u16::try_from(w).map_err(|_| "image too wide for JPEG".to_string())?,
        u16::try_from(h).map_err(|_| "image too tall for JPEG".to_string())?,
    );
    let mut out = Vec::with_capacity((w * h / 4) as usize);
    jpeg_encoder::Encoder::new(&mut out, 85)
        .encode(pixels, w16, h16, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| e.to_string())?;
    Ok(ModelImage {
        jpeg: bytes::Bytes::from(out),
        width: w,
        height: h,
    })
}

/// The small JPEG of a view kept in the planner's history.
pub fn thumbnail(rgb: &RgbImage) -> Option<ModelImage> {
    let pixels = rgb8(rgb).ok()?;
    let small = shrink(&pixels, rgb.width, rgb.height, THUMB_W, THUMB_H).ok()?;
    encode_jpeg(&small, THUMB_W, THUMB_H).ok()
}

/// The history images of one decision as stored with its row: a bare JPEG is the front
/// view's thumbnail (what every server before the paper preset wrote); several labelled
/// images are framed as `LVH1`, then per image: label length (u8), label, width and height
/// (u16 LE each), JPEG length (u32 LE), JPEG. A JPEG never starts with `LVH1`.
const HISTORY_MAGIC: &[u8; 4] = b"LVH1";

pub fn pack_history_images(images: &[(String, ModelImage)]) -> Vec<u8> {
    let mut out = HISTORY_MAGIC.to_vec();
    for (label, img) in images {
        let label = &label.as_bytes()[..label.len().min(255)];
        out.push(label.len() as u8);
        out.extend_from_slice(label);
        out.extend_from_slice(&(img.width.min(u32::from(u16::MAX)) as u16).to_le_bytes());
        out.extend_from_slice(&(img.height.min(u32::from(u16::MAX)) as u16).to_le_bytes());
        out.extend_from_slice(&(img.jpeg.len() as u32).to_le_bytes());
        out.extend_from_slice(&img.jpeg);
    }
    out
}

/// Reads what [`pack_history_images`] wrote, or a bare thumbnail JPEG. A damaged frame
/// yields the images before it.
pub fn unpack_history_images(blob: &bytes::Bytes) -> Vec<(String, ModelImage)> {
    if !blob.starts_with(HISTORY_MAGIC) {
        let thumb = ModelImage {
            jpeg: blob.clone(),
            width: THUMB_W,
            height: THUMB_H,
        };
        return vec![("front view".to_string(), thumb)];
    }
    let mut out = Vec::new();
    let mut at = HISTORY_MAGIC.len();
    let take = |at: &mut usize, n: usize| -> Option<std::ops::Range<usize>> {
        let r = *at..at.checked_add(n)?;
        (r.end <= blob.len()).then(|| {
            *at = r.end;
            r
        })
    };
    while at < blob.len() {
        let Some(frame) = (|| {
            let n = usize::from(*blob.get(take(&mut at, 1)?.start)?);
            let label = String::from_utf8_lossy(&blob[take(&mut at, n)?]).into_owned();
            let dims = &blob[take(&mut at, 4)?];
            let (w, h) = (
                u16::from_le_bytes([dims[0], dims[1]]),
                u16::from_le_bytes([dims[2], dims[3]]),
            );
            let len = &blob[take(&mut at, 4)?];
            let len = u32::from_le_bytes([len[0], len[1], len[2], len[3]]) as usize;
            let jpeg = blob.slice(take(&mut at, len)?);
            Some((
                label,
                ModelImage {
                    jpeg,
                    width: u32::from(w),
                    height: u32::from(h),
                },
            ))
        })() else {
            break;
        };
        out.push(frame);
    }
    out
}

/// Runs CPU-heavy image work (JPEG encoding: milliseconds per view) on the blocking pool,
/// so other episodes' requests are not held up behind it on the async workers.
pub(super) async fn off_runtime<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, String> + Send + 'static,
) -> Result<T, DecisionError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| DecisionError::internal("image task failed", e))?
        .map_err(|e| DecisionError::internal("encoding an image", e))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    fn raw(width: u32, height: u32, f: impl Fn(u32, u32) -> [u8; 3]) -> RgbImage {
        RgbImage {
            width,
            height,
            encoding: RgbEncoding::Raw,
            bytes: (0..height)
                .flat_map(|y| (0..width).map(move |x| (x, y)))
                .flat_map(|(x, y)| f(x, y))
                .collect(),
        }
    }

    #[test]
    fn shrink_averages_whole_blocks() {
        // 4x2 → 2x1: each output pixel is the rounded mean of a 2x2 block.
        let px: Vec<u8> = [
            [0, 10, 255],
            [2, 10, 255],
            [100, 0, 0],
            [101, 0, 0],
            [0, 11, 255],
            [1, 11, 255],
            [100, 0, 0],
            [102, 0, 1],
        ]
        .concat();
        assert_eq!(
            shrink(&px, 4, 2, 2, 1).unwrap(),
            vec![1, 11, 255, 101, 0, 0]
        );
        assert!(shrink(&px[..5], 4, 2, 2, 1).is_err(), "short buffer");
        // Sides that do not divide evenly take the filtered path, at the asked size.
        assert_eq!(shrink(&px, 4, 2, 3, 1).unwrap().len(), 9);
    }

    #[test]
    fn history_images_round_trip_and_a_bare_jpeg_is_the_thumbnail() {
        let img = |b: &'static [u8], w| ModelImage {
            jpeg: bytes::Bytes::from_static(b),
            width: w,
            height: 480,
        };
        let images = vec![
            ("view on arrival".to_string(), img(b"\xff\xd8one", 640)),
            ("chosen view (left)".to_string(), img(b"\xff\xd8two!", 320)),
        ];
        let blob = bytes::Bytes::from(pack_history_images(&images));
        assert_eq!(unpack_history_images(&blob), images);
        // Cut anywhere: the whole frames before the cut survive.
        let cut = blob.slice(..blob.len() - 2);
        assert_eq!(unpack_history_images(&cut), images[..1].to_vec());
        let bare = bytes::Bytes::from_static(b"\xff\xd8jpeg");
        let thumb = unpack_history_images(&bare);
        assert_eq!(thumb.len(), 1);
        assert_eq!((thumb[0].1.width, thumb[0].1.height), (THUMB_W, THUMB_H));
    }

    #[test]
    fn thumbnail_is_a_small_jpeg_of_the_view() {
        let img = raw(
            640,
            480,
            |x, _| if x < 320 { [250, 0, 0] } else { [0, 0, 250] },
        );
        let t = thumbnail(&img).unwrap();
        assert_eq!((t.width, t.height), (THUMB_W, THUMB_H));
        let back = image::load_from_memory(&t.jpeg).unwrap().to_rgb8();
        assert_eq!(back.dimensions(), (THUMB_W, THUMB_H));
        let left = back.get_pixel(20, 60).0;
        let right = back.get_pixel(140, 60).0;
        assert!(left[0] > 200 && left[2] < 50, "{left:?}");
        assert!(right[2] > 200 && right[0] < 50, "{right:?}");
    }

    #[test]
    fn model_image_resizes_to_the_longest_side() {
        let img = raw(640, 480, |x, y| [(x % 256) as u8, (y % 256) as u8, 7]);
        let full = model_image(&img, None).unwrap();
        assert_eq!((full.width, full.height), (640, 480));
        let small = model_image(&img, Some(320)).unwrap();
        assert_eq!((small.width, small.height), (320, 240));
        let decoded = image::load_from_memory(&small.jpeg).unwrap();
        assert_eq!((decoded.width(), decoded.height()), (320, 240));
    }
}
