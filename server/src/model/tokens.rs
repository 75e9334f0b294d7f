//! Token estimates before a call, for budget reservations.
//!
//! Text: tiktoken's `o200k_base` (the GPT-4o encoding; its vocabulary ships inside the
//! `tiktoken-rs` crate, so this works offline). The same encoding is used as the
//! estimate for Qwen and Gemini models, whose own tokenizers are not bundled: their
//! vocabularies are of similar size and an estimate only has to be close, the ledger
//! records the provider's real figure.
//!
//! Images: each family's formula.

use std::sync::OnceLock;

use tiktoken_rs::CoreBPE;

use super::error::ModelError;
use super::profile::{Detail, ImagePolicy, QWEN_MAX_PIXELS, QWEN_MIN_PIXELS, TokenFamily};
use super::request::{ChatRequest, Part};
use crate::error::{BoxError, Cause};

/// Per-message framing tokens of the chat format (role markers), and the reply priming.
const TOKENS_PER_MESSAGE: u64 = 3;
const REPLY_PRIMING: u64 = 3;

/// The o200k_base vocabulary, parsed on first use (~100 ms and ~30 MB): a server whose calls
/// are all answered from the cache, and the many short-lived servers of the tests, never pay
/// for it.
static BPE: OnceLock<Result<CoreBPE, Cause>> = OnceLock::new();

const LOADING: &str = "loading the o200k_base tokenizer";

fn vocabulary() -> Result<&'static CoreBPE, ModelError> {
    BPE.get_or_init(|| tiktoken_rs::o200k_base().map_err(|e| Cause::from(BoxError::from(e))))
        .as_ref()
        .map_err(|e| ModelError::Config {
            context: LOADING.to_owned(),
            source: Some(e.clone()),
        })
}

/// The o200k_base tokenizer; a handle onto the one vocabulary of the process.
#[derive(Clone, Copy, Debug, Default)]
pub struct Tokenizer;

impl Tokenizer {
    /// Parses the vocabulary on the blocking pool unless it is there already, so the first
    /// estimate does not stall an async worker.
    pub async fn ready(self) -> Result<(), ModelError> {
        if BPE.get().is_none() {
            tokio::task::spawn_blocking(vocabulary)
                .await
                .map_err(|e| ModelError::config_from(LOADING, e))??;
        }
        vocabulary().map(|_| ())
    }

    pub fn count(self, text: &str) -> Result<u64, ModelError> {
        Ok(vocabulary()?.encode_ordinary(text).len() as u64)
    }

    /// Estimated prompt tokens of a request: text, image and framing tokens.
    pub fn estimate_input(
        self,
        req: &ChatRequest,
        policy: &ImagePolicy,
    ) -> Result<u64, ModelError> {
        let mut total = REPLY_PRIMING;
        for m in &req.messages {
            total += TOKENS_PER_MESSAGE;
            for p in &m.parts {
                total += match p {
                    Part::Text(t) => self.count(t)?,
                    Part::Image(img) => image_tokens(
                        policy.token_family,
                        img.detail.unwrap_or(policy.detail),
                        img.width,
                        img.height,
                        policy,
                    ),
                };
            }
        }
        Ok(total)
    }
}

/// Image tokens of one `width × height` image for a model family.
pub fn image_tokens(
    family: TokenFamily,
    detail: Detail,
    width: u32,
    height: u32,
    policy: &ImagePolicy,
) -> u64 {
    match family {
        TokenFamily::Gpt4o | TokenFamily::Other => gpt4o_image_tokens(detail, width, height),
        TokenFamily::Qwen25Vl => {
            let (w, h) = qwen2_5_vl_resize(
                width,
                height,
                policy.min_pixels.unwrap_or(QWEN_MIN_PIXELS),
                policy.max_pixels.unwrap_or(QWEN_MAX_PIXELS),
            );
            (u64::from(w) / 28) * (u64::from(h) / 28)
        }
        TokenFamily::Gemini => gemini_image_tokens(width, height),
    }
}

/// GPT-4o: low detail 85; high (and auto) 85 + 170 per 512-px tile after fitting in
/// 2048² and scaling the short side down to at most 768.
pub fn gpt4o_image_tokens(detail: Detail, width: u32, height: u32) -> u64 {
    if detail == Detail::Low || width == 0 || height == 0 {
        return 85;
    }
    let (mut w, mut h) = (f64::from(width), f64::from(height));
    let fit = (2048.0 / w.max(h)).min(1.0);
    w *= fit;
    h *= fit;
    let short = (768.0 / w.min(h)).min(1.0);
    w *= short;
    h *= short;
    let tiles = (w / 512.0).ceil() as u64 * (h / 512.0).ceil() as u64;
    85 + 170 * tiles
}

/// Gemini 2.x: 258 for an image with both sides ≤ 384 px, else 258 per 768-px tile.
pub fn gemini_image_tokens(width: u32, height: u32) -> u64 {
    if width <= 384 && height <= 384 {
        return 258;
    }
    let tiles = u64::from(width.div_ceil(768)) * u64::from(height.div_ceil(768));
    258 * tiles.max(1)
}

/// Qwen2.5-VL's `smart_resize`: sides rounded to multiples of 28, total pixels clamped
/// to `[min_pixels, max_pixels]`. Returns `(width, height)`; 640×480 → 644×476.
pub fn qwen2_5_vl_resize(width: u32, height: u32, min_pixels: u64, max_pixels: u64) -> (u32, u32) {
    const F: f64 = 28.0;
    let (w, h) = (f64::from(width.max(1)), f64::from(height.max(1)));
    let mut h_bar = (round_half_even(h / F) * F).max(F);
    let mut w_bar = (round_half_even(w / F) * F).max(F);
    if h_bar * w_bar > max_pixels as f64 {
        let beta = ((h * w) / max_pixels as f64).sqrt();
        h_bar = ((h / beta / F).floor() * F).max(F);
        w_bar = ((w / beta / F).floor() * F).max(F);
    } else if h_bar * w_bar < min_pixels as f64 {
        let beta = (min_pixels as f64 / (h * w)).sqrt();
        h_bar = (h * beta / F).ceil() * F;
        w_bar = (w * beta / F).ceil() * F;
    }
    (w_bar as u32, h_bar as u32)
}

/// Python's `round` (ties to even), which the Qwen processor uses.
fn round_half_even(x: f64) -> f64 {
    let r = x.round();
    if (x - x.trunc()).abs() == 0.5 && r % 2.0 != 0.0 {
        r - x.signum()
    } else {
        r
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use crate::model::request::{Message, Role};

    #[test]
    fn gpt4o_examples() {
        assert_eq!(gpt4o_image_tokens(Detail::Low, 640, 480), 85);
        assert_eq!(gpt4o_image_tokens(Detail::High, 640, 480), 425);
        // OpenAI's worked example: 2048×4096 → 768×1536 → 6 tiles → 1105.
        assert_eq!(gpt4o_image_tokens(Detail::High, 2048, 4096), 1105);
        // 1024×1024 → 768×768 → 4 tiles → 765.
        assert_eq!(gpt4o_image_tokens(Detail::High, 1024, 1024), 765);
    }

    #[test]
    fn qwen_resize_and_tokens() {
        assert_eq!(
            qwen2_5_vl_resize(640, 480, QWEN_MIN_PIXELS, QWEN_MAX_PIXELS),
            (644, 476)
        );
        let policy = ImagePolicy::default();
        assert_eq!(
            image_tokens(TokenFamily::Qwen25Vl, Detail::Auto, 640, 480, &policy),
            391
        );
        // A tight max_pixels shrinks the image.
        let (w, h) = qwen2_5_vl_resize(640, 480, QWEN_MIN_PIXELS, 100_000);
        assert!(u64::from(w) * u64::from(h) <= 100_000, "{w}x{h}");
        assert_eq!((w % 28, h % 28), (0, 0));
        // A tiny image is grown to min_pixels.
        let (w, h) = qwen2_5_vl_resize(10, 10, QWEN_MIN_PIXELS, QWEN_MAX_PIXELS);
        assert!(u64::from(w) * u64::from(h) >= QWEN_MIN_PIXELS);
    }

    #[test]
    fn gemini_tiles() {
        assert_eq!(gemini_image_tokens(384, 384), 258);
        assert_eq!(gemini_image_tokens(640, 480), 258);
        assert_eq!(gemini_image_tokens(1000, 800), 258 * 4);
    }

    #[test]
    fn o200k_counts_offline() {
        let t = Tokenizer;
        assert_eq!(t.count("hello world").unwrap(), 2);
        let req = ChatRequest {
            messages: vec![Message::text(Role::User, "hello world")],
            ..Default::default()
        };
        assert_eq!(
            t.estimate_input(&req, &ImagePolicy::default()).unwrap(),
            2 + 3 + 3
        );
    }
}
